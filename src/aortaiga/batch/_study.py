"""One study of a cohort, run on a Dask worker: :func:`run_study` reconstructs it into
``OUT/<id>/`` (the single-run contract: atomic, nothing partial), under a time and memory
watchdog, and writes its record ``OUT/.batch/records/<id>.json``.

Nothing here may let a patient identifier out: error messages and warnings are scrubbed of the
input's paths before they reach a record, and the task's key names only the study id.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import threading
import time
import warnings
from pathlib import Path

from ._discover import Study, _scrub

__all__ = ["StudyJob", "run_study", "records_folder", "limits_folder", "read_record", "write_record"]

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
        reconstruct: keyword arguments of :func:`aortaiga.pipeline.reconstruct` (no seed, series,
            progress or truth: those are the study's).
        fingerprint: a hash of ``reconstruct`` and the aortaiga version; a study's outputs count
            as complete on ``--resume`` only when made with the same fingerprint.
        input_roots: folders whose paths are scrubbed from every message (``<input>``).
        time_limit_s: wall-clock limit of one study (``None``: none).
        memory_limit_bytes: limit of the worker's resident memory while a study runs (``None``:
            none); also the memory the study's up-front estimate may use (``AORTAIGA_MAX_MEMORY``).
    """

    reconstruct: dict
    fingerprint: str
    input_roots: tuple[str, ...] = ()
    time_limit_s: float | None = None
    memory_limit_bytes: int | None = None


def records_folder(out) -> Path:
    return Path(out) / BATCH_FOLDER / "records"


def limits_folder(out) -> Path:
    return Path(out) / BATCH_FOLDER / "limits"


def write_record(out, record: dict) -> Path:
    from .._atomic import atomic_write_text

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
        from .._resources import format_bytes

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
        from .._atomic import atomic_write_text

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
    from ..pipeline import draw_figures_in_child

    if not _CACHE_ON:
        from .. import enable_compilation_cache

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
    each worker pays ~1.4 s of imports, and matplotlib's on top where it draws the figures)."""
    import importlib

    nthreads = getattr(getattr(dask_worker, "state", None), "nthreads", None)
    _set_up_worker(nthreads)
    for name in ("pipeline", "fitting", "geometry", "iga.files", "imaging.formats", "imaging.reformat",
                 "imaging.surface", "imaging.track", "splines.bezier", "batch._table"):
        importlib.import_module(f"aortaiga.{name}")
    if not _figures_in_child(nthreads):
        from .._figure_worker import _warm_imports
        from ..report import _pyplot

        _warm_imports()  # the figures' imports: scikit-image's exposure module, ...
        _pyplot()  # ... and matplotlib's
    return True


def run_study(study: Study, out: str, job: StudyJob) -> dict:
    """Reconstruct ``study`` into ``OUT/<id>/`` and return its record (also written to
    ``OUT/.batch/records/<id>.json``). Never raises for a bad study: its record says
    ``"failed"``, the reason (paths scrubbed) and the stage it reached."""
    t0 = time.perf_counter()
    marker = limits_folder(out) / f"{study.id}.json"
    if marker.exists():  # a watchdog ended an earlier attempt at this study
        record = _killed(study, marker, Path(out) / study.id)
    elif study.problem:
        record = failed_record(study, study.problem, "discover", error="InputError")
    else:
        record = _reconstruct_study(study, out, job, marker)
    record.setdefault("time_s", round(time.perf_counter() - t0, 3))
    record["fingerprint"] = job.fingerprint
    write_record(out, record)
    return record


def _killed(study: Study, marker: Path, folder: Path) -> dict:
    """The record of a study whose watchdog ended its worker; the staging folder that attempt
    left in ``folder`` goes (and ``folder`` too when nothing else is in it)."""
    from .._atomic import PHANTOM_PREFIX, STAGING_PREFIX, remove_abandoned

    try:
        killed = json.loads(marker.read_text())
    except (OSError, ValueError):
        killed = {}
    if folder.is_dir():
        remove_abandoned(folder, (STAGING_PREFIX, PHANTOM_PREFIX))
        with contextlib.suppress(OSError):
            folder.rmdir()
    return failed_record(study, killed.get("reason", "exceeded a limit"), killed.get("stage", "unknown"),
                         error="LimitExceeded", time_s=killed.get("time_s"), peak_rss_mb=killed.get("peak_rss_mb"))


def _reconstruct_study(study: Study, out: str, job: StudyJob, marker: Path) -> dict:
    from ..errors import AortaigaError
    from ..pipeline import reconstruct
    from ._table import summarize

    _set_up_worker()
    roots = tuple(Path(r) for r in job.input_roots) + (study.source,)
    watchdog = _Watchdog(marker, job, _killable())

    def progress(message: str) -> None:
        if message.endswith(" ..."):
            watchdog.stage = message[:-4]

    with warnings.catch_warnings(record=True) as caught, watchdog:
        warnings.simplefilter("always")
        try:
            result = reconstruct(study.source, Path(out) / study.id, seed_lps=study.seed_lps,
                                 seed_voxel=study.seed_voxel, series=study.series, progress=progress,
                                 **job.reconstruct)
            record = {"id": study.id, "status": "ok", "reason": "", "stage": "done",
                      **summarize(result.report, result.files, Path(out) / study.id)}
        except AortaigaError as exc:
            record = failed_record(study, _scrub(str(exc), *roots), watchdog.stage, error=type(exc).__name__)
        except MemoryError:
            record = failed_record(study, "ran out of memory", watchdog.stage, error="MemoryError")
        except OSError as exc:
            record = failed_record(study, _scrub(f"{exc.strerror or exc}", *roots), watchdog.stage, error="OSError")
        except Exception as exc:  # a bug: reported as such, the cohort goes on
            record = failed_record(study, _scrub(f"internal error: {type(exc).__name__}: {exc}", *roots),
                                   watchdog.stage, error="InternalError")
    if watchdog.exceeded and record["status"] == "ok":
        record = failed_record(study, watchdog.exceeded, "done", error="LimitExceeded")
    record["peak_rss_mb"] = round(watchdog.peak_rss / 2**20, 1)
    record["warnings"] = sorted({_scrub(" ".join(str(w.message).split()), *roots) for w in caught})
    return record
