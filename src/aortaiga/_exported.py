"""Lowered programs kept on disk (``jax.export``), so that a new process skips tracing.

JAX's persistent compilation cache saves the XLA compilation, but every new process still
traces the Python function and lowers it to StableHLO before it can look the compiled code
up, which for the command line's fits is a large part of a warm start (docs/performance.md).
:func:`call` keeps the exported program of a call next to the compilation cache and, in later
processes, runs it from there.

It is switched on together with the compilation cache
(:func:`aortaiga.enable_compilation_cache` in :mod:`aortaiga._cache`, which the CLI calls) and
off otherwise, so plain library calls are untouched. A stored program is found again only for
the same function, argument shapes and dtypes, the same static arguments, the same aortaiga
source files and the same jax/jaxlib/equinox/lineax/optimistix versions; any change gives a new
key. An unreadable or corrupt file is exported again. Exported programs have no host callbacks
(the fits use ``throw=False``). Serialization needs the ``flatbuffers`` package; without it, or
for static arguments that are not plain values (e.g. a solver object), :func:`call` is a plain
call.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import jax
import numpy as np

from ._config import device_array, is_traced

__all__ = ["call", "set_directory", "directory"]

_dir: Path | None = None
_programs: dict[str, object] = {}  # key -> jax.export.Exported, per process
_digest: str | None = None
stats = {"exported": 0, "loaded": 0}  # programs exported / read from disk by this process
_SIMPLE = (type(None), bool, int, float, str, np.integer, np.floating, np.bool_)


def set_directory(path: str | os.PathLike | None) -> None:
    """Keep exported programs in ``path`` (created when needed); ``None`` switches it off."""
    global _dir
    _dir = None if path is None else Path(path)


def directory() -> Path | None:
    return _dir


def _kernel_calls():
    # our own custom calls (aortaiga.splines.span_ops), which jax.export does not know as
    # stable; the key below ties a stored program to this build of them (imported here, not
    # on import of aortaiga, which does not need the splines)
    from .splines._ffi import FFI_TARGETS

    return [jax.export.DisabledSafetyCheck.custom_call(t) for t in FFI_TARGETS]


def _source_digest() -> str:
    """Digest of aortaiga's own source files and the versions of the libraries traced."""
    global _digest
    if _digest is None:
        import equinox
        import jaxlib
        import lineax
        import optimistix

        from .splines._ffi import KERNEL

        h = hashlib.sha256()
        root = Path(__file__).resolve().parent
        for f in sorted([*root.rglob("*.py"), *root.rglob("*.cc")]):
            h.update(str(f.relative_to(root)).encode())
            h.update(f.read_bytes())
        # a program lowered with the C++ kernels calls them: it is only for processes that
        # have them too
        h.update(f"kernels={KERNEL['available']};".encode())
        for mod in (jax, jaxlib, equinox, lineax, optimistix):
            h.update(f"{mod.__name__}={getattr(mod, '__version__', '?')};".encode())
        h.update(f"x64={jax.config.read('jax_enable_x64')};backend={jax.default_backend()}".encode())
        _digest = h.hexdigest()
    return _digest


def _is_array(x) -> bool:
    return isinstance(x, (jax.Array, np.ndarray))


def call(fn, args: tuple, template):
    """``fn(*args)``, through a stored exported program when the cache is on.

    Args:
        fn: a jittable function of positional arguments whose output is a pytree with the
            structure of ``template``.
        args: its arguments: arrays (JAX or NumPy; dynamic) and plain values (``None``,
            bools, ints, floats, strings; static, part of the key).
        template: a pytree with the output's structure (its leaves are not used).
    """
    if (_dir is None or any(is_traced(a) for a in args)
            or not all(_is_array(a) or isinstance(a, _SIMPLE) for a in args)):
        return fn(*args)  # off, under a transformation (jit/grad/vmap), or unkeyable statics
    try:
        import flatbuffers  # noqa: F401  (what jax.export's serialization needs)
    except ImportError:
        return fn(*args)

    dyn_at = [i for i, a in enumerate(args) if _is_array(a)]
    dyn = [device_array(args[i]) for i in dyn_at]
    static = [(i, type(a).__name__, repr(a)) for i, a in enumerate(args) if not _is_array(a)]
    spec = [(i, tuple(x.shape), str(x.dtype)) for i, x in zip(dyn_at, dyn)]
    key = hashlib.sha256(
        repr((fn.__module__, getattr(fn, "__qualname__", repr(fn)), _source_digest(), spec, static))
        .encode()).hexdigest()[:40]
    exp = _programs.get(key)
    if exp is None:
        path = _dir / f"{key}.jaxexport"
        try:
            exp = jax.export.deserialize(bytearray(path.read_bytes()))
            stats["loaded"] += 1
        except Exception:  # missing, unreadable or corrupt: export (again)
            exp = None
        if exp is None:
            def flat(*d):
                full = list(args)
                for i, x in zip(dyn_at, d):
                    full[i] = x
                return tuple(jax.tree_util.tree_leaves(fn(*full)))

            exp = jax.export.export(jax.jit(flat), disabled_checks=_kernel_calls())(
                *[jax.ShapeDtypeStruct(x.shape, x.dtype) for x in dyn])
            stats["exported"] += 1
            try:
                _dir.mkdir(parents=True, exist_ok=True)
                tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
                tmp.write_bytes(exp.serialize())
                tmp.replace(path)  # atomic: a concurrent reader sees all or nothing
            except OSError:
                pass  # a read-only cache still works for this process
        _programs[key] = exp
    leaves = exp.call(*dyn)
    return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(template), list(leaves))
