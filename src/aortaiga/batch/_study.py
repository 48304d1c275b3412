"""One study of a cohort, run on a Dask worker: :func:`run_study` reconstructs it into a
staging folder ``OUT/.batch/staging/<id>-*`` and moves the finished folder to ``OUT/<id>/``
in one rename (a study's folder is either complete or absent), under a time and memory
watchdog, and writes its record ``OUT/.batch/records/<id>.json``.

Nothing here may let a patient identifier out: error messages and warnings are scrubbed of the
input's paths and file names (:mod:`aortaiga.batch._privacy`) before they reach a record, no
exception leaves :func:`run_study` (Dask would log the task's arguments), and the task's key
names only the study id.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import importlib
import json
import os
import shutil
import tempfile
import threading
import time
import warnings
from pathlib import Path

from .._atomic import atomic_write_text
from .._cache import enable_compilation_cache
from .._figure_job import draw_figures_in_child
from .._figure_worker import _warm_imports
from .._resources import format_bytes
from ..errors import AortaigaError
from ..reconstruct_options import ReconstructOptions
from ..report import _pyplot
from ._discover import Study
from ._privacy import Scrubber, names_under
from ._table import summarize

__all__ = ["StudyJob", "run_study", "records_folder", "limits_folder", "read_record", "write_record",
           "study_fingerprint"]

#: the cohort's own files under OUT (records of every study, markers of the limits' kills)
BATCH_FOLDER = ".batch"
#: how often the watchdog samples the worker's resident memory and the clock
_WATCH_PERIOD_S = 0.05
#: exit status of a worker the watchdog ends (its nanny starts a new one)
_KILLED_STATUS = 70


@dataclasses.dataclass(frozen=True)
class StudyJob:
    """What every study of a cohort shares.

    Attributes:
        reconstruct: fields of :class:`aortaiga.ReconstructOptions` (no seed, series,
            progress or truth: those are the study's).
        fingerprint: a hash of ``reconstruct`` and the aortaiga version (with the study's own
            inputs: :func:`study_fingerprint`); a study's outputs count as complete on
            ``--resume`` only when made with the same one.
        input_roots: absolute folders whose paths are scrubbed from every message (``<input>``).
        time_limit_s: wall-clock limit of one study (``None``: none).
        memory_limit_bytes: limit of the worker's resident memory while a study runs (``None``:
            none); also the memory the study's up-front estimate may use (``AORTAIGA_MAX_MEMORY``).
    """

    reconstruct: dict
    fingerprint: str
    input_roots: tuple[str, ...] = ()
    time_limit_s: float | None = None
    memory_limit_bytes: int | None = None


def study_fingerprint(job: StudyJob, study: Study) -> str:
    """The cohort's options and this study's own inputs (source, series, seed), hashed: a study
    whose seed or source changed since its outputs were made is run again on ``--resume``."""
    text = json.dumps([job.fingerprint, str(study.source), study.series, study.seed_lps, study.seed_voxel])
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def records_folder(out) -> Path:
    return Path(out) / BATCH_FOLDER / "records"


def limits_folder(out) -> Path:
    return Path(out) / BATCH_FOLDER / "limits"


def staging_folder(out) -> Path:
    return Path(out) / BATCH_FOLDER / "staging"


def write_record(out, record: dict) -> Path:
    folder = records_folder(out)
    folder.mkdir(parents=True, exist_ok=True)
    return atomic_write_text(folder / f"{record['id']}.json", json.dumps(record, indent=1, allow_nan=False))


def read_record(out, study_id: str) -> dict | None:
    try:
        return json.loads((records_folder(out) / f"{study_id}.json").read_text())
    except (OSError, ValueError):
        return None


def failed_record(study: Study, reason: str, stage: str, **extra) -> dict:
    return {"id": study.id, "status": "failed", "reason": reason, "stage": stage, **extra}


class _Watchdog:
    """Samples the process's resident memory while a study runs; past a limit it leaves a
    marker (why, at which stage) and ends the worker process, which its nanny replaces. Dask
    then gives the study to a worker again, which finds the marker and reports it failed.

    Without a nanny (a worker that would not come back, or the caller's own process) it never
    ends the process: the study runs on and is reported failed afterwards."""

    def __init__(self, marker: Path, job: StudyJob, killable: bool):
        import psutil

        self._proc = psutil.Process()
        self._marker, self._job, self._killable = marker, job, killable
        self.stage = "start"
        self.peak_rss = self._proc.memory_info().rss
        self.exceeded = ""
        self._t0 = time.perf_counter()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, name="aortaiga-watchdog", daemon=True)

    def __enter__(self) -> "_Watchdog":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()

    def _watch(self) -> None:
        job = self._job
        while not self._stop.wait(_WATCH_PERIOD_S):
            rss = self._proc.memory_info().rss
            self.peak_rss = max(self.peak_rss, rss)
            elapsed = time.perf_counter() - self._t0
            if job.time_limit_s is not None and elapsed > job.time_limit_s and not self.exceeded:
                self._exceeded(f"exceeded the time limit of {job.time_limit_s:g} s")
            if job.memory_limit_bytes is not None and rss > job.memory_limit_bytes and not self.exceeded:
                self._exceeded(f"exceeded the memory limit of {format_bytes(job.memory_limit_bytes)} "
                               f"(the worker held {format_bytes(rss)})")

    def _exceeded(self, reason: str) -> None:
        self.exceeded = reason
        if not self._killable:
            return
        self._marker.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(self._marker, json.dumps({
            "reason": reason, "stage": self.stage, "time_s": round(time.perf_counter() - self._t0, 3),
            "peak_rss_mb": round(self.peak_rss / 2**20, 1)}))
        os._exit(_KILLED_STATUS)


def _killable() -> bool:
    """Whether this process is a Dask worker under a nanny (which replaces it when it ends)."""
    try:
        from distributed import get_worker

        return get_worker().nanny is not None
    except (ImportError, ValueError):
        return False


_CACHE_ON = False


def _set_up_worker(nthreads: int | None = None) -> None:
    """Each study, on its worker: the persistent compilation cache (and the fits' exported
    programs) once, so that a worker compiles only what no earlier run on this machine did;
    and where the report figures are drawn (:func:`_figures_in_child`)."""
    global _CACHE_ON
    if not _CACHE_ON:
        enable_compilation_cache()
        _CACHE_ON = True
    draw_figures_in_child(_figures_in_child(nthreads))


def _figures_in_child(nthreads: int | None = None) -> bool:
    """Whether this worker's studies draw their figures in a child process: only where the
    worker runs several studies at once (pyplot is not thread-safe); a worker that runs one at
    a time draws them itself, importing matplotlib once instead of once per study."""
    if nthreads is None:
        try:
            from distributed import get_worker

            nthreads = get_worker().state.nthreads
        except (ImportError, ValueError, AttributeError):
            return True
    return nthreads > 1


def warm_worker(dask_worker=None) -> bool:
    """Switch on the compilation cache and import what a reconstruction imports (run on each
    worker up front by ``client.run``, which passes the worker: otherwise the first study on
    each worker pays the imports, and matplotlib's on top where it draws the figures)."""
    nthreads = getattr(getattr(dask_worker, "state", None), "nthreads", None)
    _set_up_worker(nthreads)
    for name in ("pipeline", "fitting", "geometry", "iga.files", "imaging.formats", "imaging.reformat",
                 "imaging.surface", "imaging.track", "splines.bezier", "batch._table"):
        importlib.import_module(f"aortaiga.{name}")
    if not _figures_in_child(nthreads):
        _warm_imports()  # the figures' imports: scikit-image's exposure module, ...
        _pyplot()  # ... and matplotlib's
    return True


def run_study(study: Study, out: str, job: StudyJob) -> dict:
    """Reconstruct ``study`` into ``OUT/<id>/`` and return its record (also written to
    ``OUT/.batch/records/<id>.json``). Never raises: a bad study's record says ``"failed"``,
    the reason (paths scrubbed) and the stage it reached."""
    t0 = time.perf_counter()
    out = Path(out)
    marker = limits_folder(out) / f"{study.id}.json"
    try:
        if marker.exists():  # a watchdog ended an earlier attempt at this study
            record = _killed(study, marker, out / study.id)
        elif study.problem:
            record = failed_record(study, study.problem, "discover", error="InputError")
        else:
            (records_folder(out) / f"{study.id}.json").unlink(missing_ok=True)
            record = _reconstruct_study(study, out, job, marker)
        record.setdefault("time_s", round(time.perf_counter() - t0, 3))
        record["fingerprint"] = study_fingerprint(job, study)
        write_record(out, record)
    except Exception as exc:  # the record itself could not be written (a full disk, ...)
        record = failed_record(study, _scrubber(job, study)(f"could not write its record: {type(exc).__name__}: {exc}"),
                               "record", error="OSError", time_s=round(time.perf_counter() - t0, 3))
    return record


def _killed(study: Study, marker: Path, folder: Path) -> dict:
    """The record of a study whose watchdog ended its worker; what that attempt left (its
    staging folder) goes, and so does an older ``folder`` of the study (it is failed now)."""
    try:
        killed = json.loads(marker.read_text())
    except (OSError, ValueError):
        killed = {}
    shutil.rmtree(folder, ignore_errors=True)
    return failed_record(study, killed.get("reason", "exceeded a limit"), killed.get("stage", "unknown"),
                         error="LimitExceeded", time_s=killed.get("time_s"), peak_rss_mb=killed.get("peak_rss_mb"))


@functools.lru_cache(maxsize=16)
def _root_names(root: str) -> frozenset:
    """The names of a cohort root's entries (the patients' folders and files), read once per worker."""
    try:
        return frozenset(os.listdir(root))
    except OSError:
        return frozenset()


def _scrubber(job: StudyJob, study: Study):
    names = set(names_under(study.source))
    for root in job.input_roots:
        names |= _root_names(root)
    names |= {p.name for p in study.source.parents}
    if not study.source.is_dir():
        names |= {p.name for p in study.source.parent.iterdir()} if study.source.parent.is_dir() else set()
    return Scrubber([*job.input_roots, study.source, study.source.parent], names)


class _Warnings:
    """Warnings of the studies running in this worker, each to its own study's record.

    ``warnings.catch_warnings`` swaps process-wide state and is no use with several studies
    running at once; this hook is installed once per worker and routes a warning to the study
    of the thread that raised it, or, from another thread (reconstruct's helpers), to the one
    study running, and otherwise drops it (a warning names files: never to the worker's stderr).
    """

    _lock = threading.Lock()
    _running: dict[int, list] = {}
    _installed = False

    @classmethod
    @contextlib.contextmanager
    def collect(cls):
        caught: list[str] = []
        with cls._lock:
            if not cls._installed:
                warnings.simplefilter("always")
                warnings.showwarning = cls._show
                cls._installed = True
            cls._running[threading.get_ident()] = caught
        try:
            yield caught
        finally:
            with cls._lock:
                cls._running.pop(threading.get_ident(), None)

    @classmethod
    def _show(cls, message, category, filename, lineno, file=None, line=None):
        with cls._lock:
            caught = cls._running.get(threading.get_ident())
            if caught is None and len(cls._running) == 1:
                caught = next(iter(cls._running.values()))
        if caught is not None:
            caught.append(" ".join(str(message).split()))


def _reconstruct_study(study: Study, out: Path, job: StudyJob, marker: Path) -> dict:
    scrub = _scrubber(job, study)
    watchdog = _Watchdog(marker, job, _killable())
    with _Warnings.collect() as caught, watchdog:
        try:
            record = _reconstruct_into(study, out, job, watchdog)
        except Exception as exc:
            record = _failure(study, exc, watchdog.stage, scrub)
    if watchdog.exceeded and record["status"] == "ok":
        shutil.rmtree(out / study.id, ignore_errors=True)
        record = failed_record(study, watchdog.exceeded, "done", error="LimitExceeded")
    record["peak_rss_mb"] = round(watchdog.peak_rss / 2**20, 1)
    record["warnings"] = sorted({scrub(w) for w in caught})
    return record


def _reconstruct_into(study: Study, out: Path, job: StudyJob, watchdog: _Watchdog) -> dict:
    """The reconstruction, in a staging folder renamed to ``OUT/<id>`` once it is complete."""
    from ..pipeline import reconstruct  # here: a driver that only discovers studies never imports it

    def progress(message: str) -> None:
        if message.endswith(" ..."):
            watchdog.stage = message[:-4]

    _set_up_worker()
    staging_folder(out).mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=f"{study.id}-", dir=staging_folder(out)))
    try:
        options = ReconstructOptions(seed_lps=study.seed_lps, seed_voxel=study.seed_voxel, series=study.series,
                                     **job.reconstruct)
        result = reconstruct(study.source, stage / "out", options, progress=progress)
        try:
            summary = summarize(result.report, result.files, stage / "out")
        except Exception as exc:  # the study is done; only its table figures are missing
            summary = {"files": {}, "summary_error": type(exc).__name__}
        final = out / study.id
        shutil.rmtree(final, ignore_errors=True)  # an older, incomplete or outdated attempt
        os.rename(stage / "out", final)
        return {"id": study.id, "status": "ok", "reason": "", "stage": "done", **summary}
    finally:
        shutil.rmtree(stage, ignore_errors=True)


def _failure(study: Study, exc: Exception, stage: str, scrub) -> dict:
    if isinstance(exc, AortaigaError):
        return failed_record(study, scrub(str(exc)), stage, error=type(exc).__name__)
    if isinstance(exc, MemoryError):
        return failed_record(study, "ran out of memory", stage, error="MemoryError")
    if isinstance(exc, OSError):
        return failed_record(study, scrub(f"{exc.strerror or exc}"), stage, error="OSError")
    # a bug: reported as such, the cohort goes on
    return failed_record(study, scrub(f"internal error: {type(exc).__name__}: {exc}"), stage, error="InternalError")
