"""Atomic file writing: write to a temporary name in the same folder, then rename.

A failed run therefore never leaves a half-written file under the final name.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import IO, Iterator


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _check_target(path: Path) -> None:
    if path.is_dir():
        from .errors import InputError

        raise InputError(f"the output {str(path)!r} is a folder; give a file name")


def _publish(tmp: str, path: Path) -> None:
    """Give the temporary file ordinary permissions (mkstemp makes it 0600), then rename."""
    os.chmod(tmp, 0o666 & ~_umask())
    os.replace(tmp, path)

__all__ = ["atomic_write", "atomic_write_text", "atomic_write_bytes", "atomic_path", "StagedOutputs"]


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "w", **open_kwargs) -> Iterator[IO]:
    """Open a temporary file beside ``path``; on success rename it to ``path``.

    On an exception the temporary file is removed and ``path`` is left untouched.
    ``mode`` is ``"w"`` (text, UTF-8 unless ``encoding`` is given) or ``"wb"``.
    """
    path = Path(path)
    _check_target(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if "b" not in mode:
        open_kwargs.setdefault("encoding", "utf-8")
        open_kwargs.setdefault("newline", "")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, mode, **open_kwargs) as handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        _publish(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically and return the path."""
    with atomic_write(path, "w") as handle:
        handle.write(text)
    return Path(path)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically and return the path."""
    with atomic_write(path, "wb") as handle:
        handle.write(data)
    return Path(path)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary *path* beside ``path`` for writers that want a file name (meshio,
    nibabel); rename it to ``path`` when the block succeeds, delete it otherwise.

    ``suffix`` defaults to the suffixes of ``path`` so that writers which pick a format from
    the extension (``.stl``, ``.nii.gz``) still work.
    """
    path = Path(path)
    _check_target(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if suffix is None:
        suffix = "".join(path.suffixes) or ".tmp"
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=suffix, dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        _publish(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


class StagedOutputs:
    """Collect a run's output files in a hidden staging folder inside ``out_dir`` and move them
    to their final names only when the whole run succeeded.

    Use as a context manager; ``path(name)`` gives the staging path for an output file. On an
    exception the staging folder is deleted and no output file appears in ``out_dir`` (files of
    an earlier successful run with the same names are left as they were).
    """

    def __init__(self, out_dir: str | os.PathLike):
        self.out_dir = Path(out_dir)
        self._stage: Path | None = None
        self.names: list[str] = []

    def __enter__(self) -> "StagedOutputs":
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self._stage = Path(tempfile.mkdtemp(prefix=".aortaiga-staging-", dir=self.out_dir))
        return self

    def path(self, name: str) -> Path:
        """Staging path of output ``name`` (a plain file name inside the output folder)."""
        if self._stage is None:
            raise RuntimeError("StagedOutputs used outside its with-block")
        if name not in self.names:
            self.names.append(name)
        return self._stage / name

    def final(self, name: str) -> Path:
        """Where output ``name`` will be once the run succeeds."""
        return self.out_dir / name

    def __exit__(self, exc_type, exc, tb) -> None:
        import shutil

        stage, self._stage = self._stage, None
        try:
            if exc_type is None:
                for name in self.names:
                    src = stage / name
                    if src.exists():
                        os.replace(src, self.out_dir / name)
        finally:
            shutil.rmtree(stage, ignore_errors=True)
