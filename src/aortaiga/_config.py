"""Numerical configuration: float64 JAX and the persistent compilation cache.

aortaiga computes all geometry in float64 (millimetres, DICOM patient coordinates LPS).
JAX defaults to float32, so importing :mod:`aortaiga` switches JAX to 64-bit mode with
``jax.config.update("jax_enable_x64", True)``. This is a process-wide JAX setting; it is
done on import so that a user who calls aortaiga with no setup gets float64 results. If
somebody turns x64 off again afterwards, :func:`require_x64` (called by the numerical entry
points) raises :class:`aortaiga.errors.PrecisionError` instead of silently computing in
float32.

The persistent XLA compilation cache is *not* switched on by importing the library (it writes
to disk); the CLI switches it on, and library users may call :func:`enable_compilation_cache`.
It also keeps the fits' exported (traced and lowered) programs (:mod:`aortaiga._exported`).
"""

from __future__ import annotations

import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .errors import PrecisionError

jax.config.update("jax_enable_x64", True)

__all__ = ["require_x64", "enable_compilation_cache", "default_cache_dir"]


def require_x64() -> None:
    """Raise :class:`PrecisionError` unless JAX computes in float64."""
    if not jax.config.read("jax_enable_x64"):
        raise PrecisionError(
            "JAX is in 32-bit mode (jax_enable_x64 is False); aortaiga needs float64. "
            "Do not disable x64 after importing aortaiga, or call "
            "jax.config.update('jax_enable_x64', True)."
        )


def default_cache_dir() -> Path:
    """Where the persistent compilation cache lives (``$AORTAIGA_JAX_CACHE`` overrides)."""
    env = os.environ.get("AORTAIGA_JAX_CACHE")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(Path.home(), ".cache")
    return Path(base) / "aortaiga" / "jax"


def enable_compilation_cache(path: str | os.PathLike | None = None) -> Path | None:
    """Switch on JAX's persistent compilation cache so a cold start reuses compiled code.

    Every compiled function is cached (minimum compile time 0 s). Functions with host
    callbacks are never cached by JAX, which is why aortaiga's solver calls use
    ``throw=False`` and check the result themselves. Set ``AORTAIGA_JAX_CACHE=off`` to
    disable. Returns the cache directory, or ``None`` when disabled or not writable.
    """
    if os.environ.get("AORTAIGA_JAX_CACHE", "").lower() in {"off", "0", "none"}:
        return None
    directory = Path(path) if path is not None else default_cache_dir()
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    jax.config.update("jax_compilation_cache_dir", str(directory))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    # ... and the fits' lowered programs beside it, so a new process skips their tracing too
    from . import _exported

    _exported.set_directory(directory / "exported")
    return directory


def float_dtype():
    """The floating dtype used for geometry (always float64)."""
    require_x64()
    return jnp.float64


def device_array(x, dtype=None) -> jax.Array:
    """``x`` as a JAX array, without compiling anything for host data.

    ``jnp.asarray`` of a NumPy array (or ``jnp.ones``, or an eager reshape or slice of a JAX
    array) runs a small jitted program, compiled once per shape and dtype: 25-60 ms each on a
    cold start, and a ``reconstruct`` run paid about forty of them. Host data (NumPy arrays,
    lists, scalars) is therefore copied with ``jax.device_put``; JAX arrays and tracers go
    through ``jnp.asarray`` as before (a no-op when the dtype already matches).
    """
    if isinstance(x, (jax.Array, jax.core.Tracer)) or (
            isinstance(x, (list, tuple))
            and any(isinstance(e, (jax.Array, jax.core.Tracer)) for e in jax.tree_util.tree_leaves(x))):
        return jnp.asarray(x, dtype=dtype)  # (lists of traced arrays cannot go through NumPy)
    return jax.device_put(np.asarray(x, dtype=dtype))


def host_or_traced(x, fn):
    """``fn`` applied on the host (NumPy) to a concrete array, then put back on the device;
    applied as it is to a tracer. For eager reshapes, transposes and slices, which would
    otherwise compile one small program per shape (see :func:`device_array`)."""
    if isinstance(x, jax.core.Tracer):
        return fn(x)
    return jax.device_put(np.asarray(fn(np.asarray(x)), order="C"))  # (ascontiguousarray makes 0-d 1-d)
