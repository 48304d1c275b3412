"""The persistent compilation cache, and the exported programs kept beside it.

It is *not* switched on by importing the library (it writes to disk); the CLI switches it on,
and library users may call :func:`enable_compilation_cache`. Besides XLA's compilations it
keeps the fits' exported (traced and lowered) programs (:mod:`aortaiga._exported`), so a new
process skips their tracing too.

This layer sits above :mod:`aortaiga._config` (precision) and
:mod:`aortaiga.splines._ffi` (the kernels' FFI targets, which stored programs call).
"""

from __future__ import annotations

import os
from pathlib import Path

import jax

from . import _exported

__all__ = ["enable_compilation_cache", "default_cache_dir"]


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
    _exported.set_directory(directory / "exported")
    return directory
