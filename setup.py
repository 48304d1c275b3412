"""Build of aortaiga's one compiled part: the CPU kernel ``aortaiga.splines._span_kernels``.

Everything else is in ``pyproject.toml``. The kernel is optional (``optional=True``): without a
C++17 compiler the install still succeeds, setuptools prints a warning, and the library falls
back to the equivalent XLA code (``aortaiga.splines.span_ops``), which is slower for the
gradient of large evaluations but gives the same numbers to round-off. The XLA FFI headers it
needs are vendored under ``src/aortaiga/splines/_kernels/include`` (from jaxlib 0.10.2,
Apache-2.0), so the build needs neither jax nor jaxlib.
"""

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

_KERNELS = "src/aortaiga/splines/_kernels"


class _BuildExt(build_ext):
    def build_extensions(self):
        if self.compiler.compiler_type == "msvc":
            flags = ["/O2", "/std:c++17", "/EHsc"]
        else:
            flags = ["-O3", "-std=c++17", "-fvisibility=hidden", "-pthread"]
        for ext in self.extensions:
            ext.extra_compile_args = flags
            if self.compiler.compiler_type != "msvc":
                ext.extra_link_args = ["-pthread"]
        super().build_extensions()


setup(
    ext_modules=[
        Extension(
            "aortaiga.splines._span_kernels",
            sources=[f"{_KERNELS}/span_moments.cc"],
            include_dirs=[f"{_KERNELS}/include"],
            language="c++",
            optional=True,
        )
    ],
    cmdclass={"build_ext": _BuildExt},
)
