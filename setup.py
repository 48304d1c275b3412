"""Build of aortaiga's one compiled part: the CPU kernel ``aortaiga.splines._span_kernels``.

Everything else is in ``pyproject.toml``. The kernel is optional (``optional=True``): without a
C++17 compiler, or without jaxlib in the build environment, the install still succeeds,
setuptools prints a warning, and the library falls back to the equivalent XLA code
(``aortaiga.splines.span_ops``), which is slower for the gradient of large evaluations but
gives the same numbers to round-off.

The XLA FFI headers are jaxlib's own (``jax.ffi.include_dir()``: ``<jaxlib>/include``;
``[build-system].requires`` brings jaxlib). The version of the jaxlib built against is compiled
into the extension (``_span_kernels.built_with_jaxlib``): a handler built against newer headers
than the running jaxlib is not registered (:mod:`aortaiga.splines._ffi` says so and the XLA
code runs). Under pip's build isolation the newest jaxlib is built against; to build against
the jaxlib of the target environment, install with ``--no-build-isolation``.
"""

import os

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

_KERNELS = "src/aortaiga/splines/_kernels"


def _jaxlib_headers() -> tuple[str, str] | None:
    """``(include_dir, version)`` of the build environment's jaxlib, or ``None`` without one.

    The same directory as ``jax.ffi.include_dir()``, found without importing jax (only jaxlib
    is a build requirement)."""
    try:
        import jaxlib
        from jaxlib.version import __version__
    except ImportError:
        return None
    root = os.path.dirname(os.path.abspath(jaxlib.__file__)) if jaxlib.__file__ else jaxlib.__path__[0]
    include = os.path.join(root, "include")
    if not os.path.isfile(os.path.join(include, "xla", "ffi", "api", "ffi.h")):
        return None
    return include, __version__


class _BuildExt(build_ext):
    def build_extensions(self):
        headers = _jaxlib_headers()
        if headers is None:
            print("warning: aortaiga: no jaxlib with XLA FFI headers in the build environment; "
                  "the C++ kernel is not built (the XLA code runs instead)")
            self.extensions = []
            return
        include, version = headers
        if self.compiler.compiler_type == "msvc":
            flags = ["/O2", "/std:c++17", "/EHsc"]
        else:
            flags = ["-O3", "-std=c++17", "-fvisibility=hidden", "-pthread"]
        for ext in self.extensions:
            ext.include_dirs.append(include)
            ext.define_macros.append(("AORTAIGA_JAXLIB_VERSION", f'"{version}"'))
            ext.extra_compile_args = flags
            if self.compiler.compiler_type != "msvc":
                ext.extra_link_args = ["-pthread"]
        super().build_extensions()


setup(
    ext_modules=[
        Extension(
            "aortaiga.splines._span_kernels",
            sources=[f"{_KERNELS}/span_moments.cc"],
            language="c++",
            optional=True,
        )
    ],
    cmdclass={"build_ext": _BuildExt},
)
