"""The C++ kernels' XLA FFI targets, and whether this process uses them.

Leaf module (imports nothing of aortaiga's): :mod:`aortaiga.splines.span_ops` lowers its
primitives to these targets, and :mod:`aortaiga._exported` ties stored programs to them.

The extension ``aortaiga.splines._span_kernels`` is optional (``setup.py``); it is registered
with XLA (CPU) on import unless

* ``AORTAIGA_DISABLE_KERNELS`` is set to anything but ``""``/``"0"`` (read once, here);
* it was not built (no C++ compiler, or no jaxlib, at install time);
* it was compiled against the FFI headers of a newer jaxlib than the one running (an FFI
  handler may run on the jaxlib it was built against or a newer one);
* XLA refuses the handler.

In each case the XLA code of :mod:`~aortaiga.splines.span_ops` runs instead, and
:data:`KERNEL` says which path runs and why.
"""

from __future__ import annotations

import os
import re

import jax
import jaxlib

__all__ = ["FFI_TARGETS", "KERNEL"]

#: XLA custom-call targets of the C++ kernels (CPU)
FFI_TARGETS = ("aortaiga_span_moments", "aortaiga_rational_moments")


def _version_tuple(version: str) -> tuple[int, ...]:
    return tuple(int(x) for x in re.findall(r"\d+", version)[:3])


def _jaxlib_mismatch(built_with: str) -> str | None:
    """Why a kernel built against ``built_with`` cannot run on this jaxlib, or ``None``."""
    running = getattr(jaxlib, "__version__", None) or jax.__version__
    if built_with == "unknown" or not _version_tuple(built_with):
        return None  # a build that did not record its headers' jaxlib: let XLA decide
    if _version_tuple(running) < _version_tuple(built_with):
        return (f"extension compiled against jaxlib {built_with}'s FFI headers, but jaxlib "
                f"{running} is running (reinstall aortaiga with --no-build-isolation)")
    return None


def _register_kernel() -> dict:
    """Register the C++ handlers with XLA (CPU) if they were built; say what happened."""
    if os.environ.get("AORTAIGA_DISABLE_KERNELS", "").strip() not in ("", "0"):
        return {"available": False, "reason": "disabled by AORTAIGA_DISABLE_KERNELS"}
    try:
        from . import _span_kernels
    except ImportError as exc:  # not built (no C++ compiler at install time)
        return {"available": False, "reason": f"extension not built ({exc})"}
    mismatch = _jaxlib_mismatch(getattr(_span_kernels, "built_with_jaxlib", "unknown"))
    if mismatch is not None:
        return {"available": False, "reason": mismatch}
    try:
        for name, capsule in zip(FFI_TARGETS, (_span_kernels.span_moments(),
                                               _span_kernels.rational_moments())):
            jax.ffi.register_ffi_target(name, capsule, platform="cpu")
    except Exception as exc:  # e.g. a jaxlib whose FFI API is older than the headers
        return {"available": False, "reason": f"XLA refused the handler ({exc})"}
    return {"available": True, "reason": "C++ kernel registered for the CPU"}


#: ``{"available": bool, "reason": str}``: whether :func:`~aortaiga.splines.span_ops.span_moments`
#: and :func:`~aortaiga.splines.span_ops.rational_moments` use the C++ kernels on the CPU.
KERNEL = _register_kernel()
