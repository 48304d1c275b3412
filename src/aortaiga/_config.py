"""Numerical precision: float64 JAX, and the host/device array helpers built on it.

Leaf module (imports nothing of aortaiga's but :mod:`aortaiga.errors`).

**The one place where aortaiga decides float64.** aortaiga computes all geometry in float64
(millimetres, DICOM patient coordinates LPS); JAX defaults to float32. Importing this module
switches JAX to 64-bit mode (``jax.config.update("jax_enable_x64", True)``, process-wide), and
every aortaiga module that uses JAX imports it before its first array, so the first use of any
computing part of aortaiga (``aortaiga.NURBS``, ``aortaiga.reconstruct``, ``aortaiga.splines``,
``fitting``, ``geometry``, ``iga``, ``imaging.image_field``) switches x64 on. ``import aortaiga``
alone does not (it is lazy and imports no JAX). Arrays a caller made in float32 before that stay
float32. If somebody turns x64 off again afterwards, :func:`require_x64` (called by the
numerical entry points) raises :class:`aortaiga.errors.PrecisionError` instead of silently
computing in float32.

The persistent compilation cache is in :mod:`aortaiga._cache`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .errors import PrecisionError

jax.config.update("jax_enable_x64", True)

__all__ = ["require_x64", "float_dtype", "device_array", "host_or_traced", "is_traced"]


def require_x64() -> None:
    """Raise :class:`PrecisionError` unless JAX computes in float64."""
    if not jax.config.read("jax_enable_x64"):
        raise PrecisionError(
            "JAX is in 32-bit mode (jax_enable_x64 is False); aortaiga needs float64. "
            "Do not disable x64 after importing aortaiga, or call "
            "jax.config.update('jax_enable_x64', True)."
        )


def is_traced(x) -> bool:
    """Whether ``x`` is a JAX tracer (an abstract value under ``jit``/``grad``/``vmap``), i.e.
    has no concrete value that NumPy could read."""
    return isinstance(x, jax.core.Tracer)


def float_dtype():
    """The floating dtype used for geometry (always float64)."""
    require_x64()
    return jnp.float64


def device_array(x, dtype=None) -> jax.Array:
    """``x`` as a JAX array, without compiling anything for host data.

    ``jnp.asarray`` of a NumPy array (or ``jnp.ones``, or an eager reshape or slice of a JAX
    array) runs a small jitted program, compiled once per shape and dtype, which a cold start
    pays for each. Host data (NumPy arrays, lists, scalars) is therefore copied with
    ``jax.device_put``; JAX arrays and tracers go through ``jnp.asarray`` (a no-op when the
    dtype already matches).
    """
    if isinstance(x, jax.Array) or is_traced(x) or (
            isinstance(x, (list, tuple))
            and any(isinstance(e, jax.Array) or is_traced(e) for e in jax.tree_util.tree_leaves(x))):
        return jnp.asarray(x, dtype=dtype)  # (lists of traced arrays cannot go through NumPy)
    return jax.device_put(np.asarray(x, dtype=dtype))


def host_or_traced(x, fn):
    """``fn`` applied on the host (NumPy) to a concrete array, then put back on the device;
    applied as it is to a tracer. For eager reshapes, transposes and slices, which would
    otherwise compile one small program per shape (see :func:`device_array`)."""
    if is_traced(x):
        return fn(x)
    return jax.device_put(np.asarray(fn(np.asarray(x)), order="C"))  # (ascontiguousarray makes 0-d 1-d)
