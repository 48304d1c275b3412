"""The cohort driver: :func:`run_cohort` finds the studies, runs each on a Dask worker
(:func:`aortaiga.batch._study.run_study`), and keeps ``OUT/cohort.csv``, ``cohort.json`` and
``cohort.html`` up to date as they finish."""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import hashlib
import json
import logging
import math
import os
import secrets
import shutil
import time
from collections.abc import Callable
from pathlib import Path

import dask
from dask.utils import parse_bytes
from distributed import Client, LocalCluster, wait
from distributed.scheduler import KilledWorker

from .. import __version__
from .._atomic import atomic_write_text
from .._resources import parse_size
from ..errors import InputError, OutputFolderError
from ..reconstruct_options import ReconstructOptions
from ._discover import Study, discover_studies
from ._page import write_page
from ._study import (BATCH_FOLDER, StudyJob, failed_record, limits_folder, read_record, records_folder, run_study,
                     staging_folder, study_fingerprint, warm_worker, write_record)
from ._table import COLUMNS, CohortTable, complete

__all__ = ["CohortOptions", "CohortProgress", "CohortResult", "run_cohort"]

#: reconstruct's options that belong to each study, not to the cohort
_PER_STUDY = {"seed_lps", "seed_voxel", "series"}
#: the least time between two rewrites of cohort.json while studies finish
_JSON_PERIOD_S = 5.0
#: the task keys name only the study (the dashboard shows them)
_KEY_PREFIX = "aortaiga-study-"


@dataclasses.dataclass(frozen=True)
class CohortOptions:
    """How a cohort is run.

    Attributes:
        reconstruct: fields of :class:`aortaiga.ReconstructOptions` shared by every study (e.g.
            ``{"degree": 3, "partial": True}``); not the per-study ones (seed, series).
        workers: worker processes of the local cluster (ignored with a ``client`` or ``scheduler``).
        threads_per_worker: studies one worker runs at once (1: each worker process runs one
            study at a time, the time and memory limits then apply to that study alone).
        scheduler: ``"local"`` (a :class:`dask.distributed.LocalCluster`) or the address of a
            running scheduler (``"tcp://host:8786"``).
        worker_memory: memory limit of each local worker (Dask's, e.g. ``"4GB"``; ``"auto"``:
            the machine's memory shared among the workers).
        time_limit_s: wall-clock limit of one study; past it the study is failed and its worker
            replaced.
        memory_limit: limit (bytes, or ``"4G"``) of a worker's resident memory while it runs a
            study; past it the same; also the memory each study's up-front estimate may use.
        resume: keep the studies whose outputs in OUT are complete and valid (same options),
            run the others.
    """

    reconstruct: dict = dataclasses.field(default_factory=dict)
    workers: int = 2
    threads_per_worker: int = 1
    scheduler: str = "local"
    worker_memory: str = "auto"
    time_limit_s: float | None = None
    memory_limit: int | str | None = None
    resume: bool = False


@dataclasses.dataclass(frozen=True)
class CohortProgress:
    """Where a cohort run stands (given to the ``progress`` callback as studies finish, and at
    least every second while they run)."""

    total: int
    done: int
    failed: int
    skipped: int
    running: int
    elapsed_s: float
    eta_s: float | None
    last: dict | None = None  # the record of the study that just finished, if any


@dataclasses.dataclass(frozen=True)
class CohortResult:
    """What :func:`run_cohort` produced.

    Attributes:
        records: one dict per study, in the order of discovery (the rows of cohort.csv and more).
        out: the output folder.
        timing: ``wall_s`` (the cohort), ``sum_study_s`` (the studies' own times, summed),
            ``ratio`` (wall / sum: below 1 the workers ran in parallel), ``workers``.
    """

    records: list
    out: Path
    timing: dict

    def dataframe(self):
        """The records as a :class:`pandas.DataFrame` (needs pandas)."""
        try:
            import pandas as pd
        except ImportError:
            raise ImportError("CohortResult.dataframe needs pandas: pip install pandas") from None
        return pd.DataFrame([{c: r.get(c) for c in COLUMNS} for r in self.records], columns=list(COLUMNS))


def _check_options(options: CohortOptions) -> tuple[dict, int | None]:
    """The validated reconstruct arguments and the memory limit in bytes."""
    known = set(ReconstructOptions.field_names()) - _PER_STUDY
    unknown = sorted(set(options.reconstruct) - known)
    if unknown:
        raise InputError(f"unknown reconstruct option(s) {', '.join(unknown)} for a cohort; "
                         f"the shared options are: {', '.join(sorted(known))}")
    kw = dict(options.reconstruct)
    ReconstructOptions(**kw)  # checks the values
    if options.workers < 1 or options.threads_per_worker < 1:
        raise InputError(f"--workers and --threads-per-worker must be at least 1, got {options.workers} "
                         f"and {options.threads_per_worker}")
    if options.time_limit_s is not None and not (math.isfinite(options.time_limit_s) and options.time_limit_s > 0):
        raise InputError(f"--time-limit must be a positive, finite number of seconds, got {options.time_limit_s}")
    memory = options.memory_limit
    if isinstance(memory, str):
        try:
            memory = parse_size(memory)
        except InputError:
            raise InputError(f"--memory-limit {options.memory_limit!r} is not a size; give e.g. 4G or 512M") from None
    if memory is not None and memory <= 0:
        raise InputError(f"--memory-limit must be positive, got {options.memory_limit}")
    if options.worker_memory not in ("auto", None):
        try:
            parse_bytes(options.worker_memory)
        except (ValueError, TypeError):
            raise InputError(f"--worker-memory {options.worker_memory!r} is not a size; give e.g. 4GB, or auto") from None
    return kw, memory


def _fingerprint(kw: dict) -> str:
    text = json.dumps({"aortaiga": __version__, "reconstruct": kw}, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _check_out(out: Path, inputs, resume: bool) -> None:
    """Refuse an output folder inside the input, or one holding another cohort (unless resuming)."""
    out_real = os.path.realpath(out)
    if isinstance(inputs, (str, Path)):
        if not Path(inputs).exists():
            raise InputError(f"the cohort input {str(inputs)!r} does not exist; give a folder of studies or a CSV manifest")
        root = os.path.realpath(inputs if Path(inputs).is_dir() else Path(inputs).parent)
        if out_real == root or out_real.startswith(root.rstrip(os.sep) + os.sep):
            raise OutputFolderError("the output folder lies inside the cohort's input folder; give another folder with -o")
    if out.exists() and not out.is_dir():
        raise OutputFolderError(f"the output {str(out)!r} exists and is not a folder; give a folder with -o")
    if records_folder(out).exists() and not resume:
        raise OutputFolderError(f"{str(out)!r} holds a cohort run already; pass --resume to go on with it, "
                                "or give another folder with -o")


@contextlib.contextmanager
def _claimed(out: Path):
    """Hold ``OUT/.batch/lock`` for the run (a second driver on the same folder is refused) and
    clear what a killed run left in ``OUT/.batch/staging``."""
    try:
        (out / BATCH_FOLDER).mkdir(parents=True, exist_ok=True)
        lock = open(out / BATCH_FOLDER / "lock", "a")
    except OSError as exc:
        raise OutputFolderError(f"cannot write the output folder {str(out)!r} ({exc.strerror or exc})") from None
    with lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise OutputFolderError(f"another `aortaiga batch` is running on {str(out)!r}; wait for it, or give "
                                    "another folder with -o") from None
        shutil.rmtree(staging_folder(out), ignore_errors=True)
        yield


def cohort_salt(out: Path) -> str:
    """The output folder's secret (``OUT/.batch/salt``, made on first use): it salts the ids of
    studies that have neither a UID nor a file to hash, so that they cannot be traced back to
    a folder's name by trying names."""
    path = Path(out) / BATCH_FOLDER / "salt"
    try:
        return path.read_text().strip()
    except OSError:
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(path, secrets.token_hex(16))
        return path.read_text().strip()


def _worker_env() -> dict:
    """The environment of local workers: the CLI's process settings (quick XLA compiles, no
    NumPy huge pages; see :func:`aortaiga.cli.run`), so a worker computes what ``aortaiga
    reconstruct`` computes."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_backend_optimization_level" not in flags:
        flags = (flags + " --xla_backend_optimization_level=0").strip()
    return {"XLA_FLAGS": flags, "NUMPY_MADVISE_HUGEPAGE": os.environ.get("NUMPY_MADVISE_HUGEPAGE", "0")}


@contextlib.contextmanager
def _connected(client, options: CohortOptions, memory: int | None):
    """A Dask client: the caller's, one of a running scheduler, or of a new LocalCluster."""
    if client is not None:
        yield client
        return
    if options.scheduler not in ("", "local"):
        try:
            c = Client(options.scheduler, timeout="30s")
        except (OSError, TimeoutError, ValueError) as exc:
            raise InputError(f"cannot connect to the Dask scheduler at {options.scheduler} ({exc})") from None
        with c:
            yield c
        return
    env = _worker_env()
    if memory is not None:
        env["AORTAIGA_MAX_MEMORY"] = str(memory)
    # Dask starts workers with MALLOC_TRIM_THRESHOLD_=65536, which also pins glibc's mmap
    # threshold at 128 KiB: every array above it is mapped and unmapped afresh, and a study's
    # NumPy stages run markedly slower than in `aortaiga reconstruct` (docs/performance.md).
    spawn_env = {k: v for k, v in dask.config.get("distributed.nanny.pre-spawn-environ").items()
                 if k != "MALLOC_TRIM_THRESHOLD_"}
    # a free dashboard port: several cohorts (or test processes) may run on one machine
    with dask.config.set({"distributed.nanny.pre-spawn-environ": spawn_env}), LocalCluster(n_workers=options.workers, threads_per_worker=options.threads_per_worker, processes=True,
                      memory_limit=options.worker_memory, dashboard_address=":0",
                      silence_logs=logging.ERROR, env=env) as cluster, Client(cluster) as c:
        yield c


def dashboard_link(client) -> str | None:
    """The Dask dashboard's address, or ``None`` where it would show nothing (the dashboard's
    pages need bokeh, an optional dependency of Dask, on the scheduler's machine: checked here)."""
    try:
        import bokeh  # noqa: F401
    except ImportError:
        return None
    try:
        return client.dashboard_link
    except Exception:
        return None


class _Run:
    """The bookkeeping of one cohort run: records, table, progress."""

    def __init__(self, out: Path, studies: list[Study], job: StudyJob, options: CohortOptions,
                 progress: Callable[[CohortProgress], None] | None):
        self.out, self.studies, self.job, self.options = out, studies, job, options
        self.progress = progress
        self.t0 = time.perf_counter()
        self.records: dict[str, dict] = {}
        self.skipped = 0
        self.table = CohortTable(out)
        self._json_at = 0.0
        self._running = 0
        self.workers = 0  # of the cluster, once connected

    def resume(self) -> list[Study]:
        """Keep the complete studies (``resume``); the rest are run (their old limit markers go)."""
        todo = []
        for s in self.studies:
            record = read_record(self.out, s.id) if self.options.resume else None
            if complete(record, self.out / s.id, study_fingerprint(self.job, s)):
                self.records[s.id] = {**record, "resumed": True}
                self.skipped += 1
            else:
                (limits_folder(self.out) / f"{s.id}.json").unlink(missing_ok=True)
                todo.append(s)
        self.table.start([self.records[s.id] for s in self.studies if s.id in self.records])
        return todo

    def finish(self, record: dict) -> None:
        record.setdefault("resumed", False)
        self.records[record["id"]] = record
        self.table.add(record)
        if time.perf_counter() - self._json_at > _JSON_PERIOD_S:
            self.write_json()
        self.report(record)

    def report(self, last: dict | None = None, running: int | None = None) -> None:
        if running is not None:
            self._running = running
        if self.progress is None:
            return
        done = len(self.records) - self.skipped
        failed = sum(r["status"] != "ok" for r in self.records.values())
        elapsed = time.perf_counter() - self.t0
        left = len(self.studies) - len(self.records)
        eta = elapsed / done * left if done else None
        self.progress(CohortProgress(total=len(self.studies), done=len(self.records), failed=failed,
                                     skipped=self.skipped, running=self._running, elapsed_s=elapsed,
                                     eta_s=eta, last=last))

    def ordered(self) -> list[dict]:
        return [self.records[s.id] for s in self.studies if s.id in self.records]

    def timing(self) -> dict:
        wall = time.perf_counter() - self.t0
        ran = [r for r in self.records.values() if not r.get("resumed")]
        total = sum(r.get("time_s") or 0.0 for r in ran)
        return {"wall_s": round(wall, 3), "sum_study_s": round(total, 3),
                "ratio": round(wall / total, 4) if total > 0 else None, "workers": self.workers,
                "studies_run": len(ran), "studies_resumed": self.skipped}

    def write_json(self) -> None:
        records = self.ordered()
        counts = {"ok": sum(r["status"] == "ok" for r in records),
                  "failed": sum(r["status"] != "ok" for r in records), "total": len(self.studies)}
        self.table.write_json({"format": "aortaiga.cohort", "version": 1, "fingerprint": self.job.fingerprint,
                               "reconstruct_options": self.job.reconstruct, "counts": counts,
                               "limits": {"time_s": self.job.time_limit_s, "memory_bytes": self.job.memory_limit_bytes},
                               "timing": self.timing(), "studies": records})
        self._json_at = time.perf_counter()


def _killed_record(study: Study, exc: BaseException) -> dict:
    """The record of a study whose task did not return: its worker died (or the task errored
    outside :func:`run_study`'s own handling)."""
    if isinstance(exc, KilledWorker):
        reason = ("its worker died while reconstructing it, on every try (a crash, or the worker's "
                  "memory limit)")
    elif exc is None:
        reason = "the cluster lost or cancelled its task"
    else:
        reason = f"the task failed: {type(exc).__name__}"
    return failed_record(study, reason, "unknown", error=type(exc).__name__ if exc is not None else "Cancelled")


def _slots(client) -> int:
    """The worker threads of the cluster now (it may grow or shrink: adaptive clusters)."""
    try:
        return max(sum(w.get("nthreads", 1) for w in client.scheduler_info()["workers"].values()), 1)
    except Exception:
        return 1


def _run_all(client, run: _Run, todo: list[Study], study_fn) -> None:
    """Run the studies, no more at once than the cluster has threads, recording each as it
    finishes. Holding the rest back (instead of submitting all) keeps a study that kills its
    worker from taking the studies queued behind it down too: the scheduler blames every task
    assigned to a dead worker."""
    queue = list(reversed(todo))
    running: dict = {}
    token = secrets.token_hex(4)  # keys of this run only: another cohort on a shared scheduler has its own
    slots, polled = _slots(client), time.perf_counter()
    while queue or running:
        while queue and len(running) < slots:
            study = queue.pop()
            future = client.submit(study_fn, study, str(run.out), run.job, key=f"{_KEY_PREFIX}{study.id}-{token}",
                                   pure=False)
            running[future] = study
        try:
            done, _ = wait(list(running), timeout=1.0, return_when="FIRST_COMPLETED")
        except TimeoutError:
            done = set()
        for future in done:
            study = running.pop(future)
            if future.status == "finished":
                record = future.result()
            else:
                record = _killed_record(study, future.exception() if future.status == "error" else None)
                record["fingerprint"] = study_fingerprint(run.job, study)
                write_record(run.out, record)
            future.release()
            run.finish(record)
        if time.perf_counter() - polled >= 1.0:
            slots, polled = _slots(client), time.perf_counter()
            run.report(running=len(running))


def run_cohort(inputs, out, client=None, options: CohortOptions | None = None, *, seeds=None,
               progress: Callable[[CohortProgress], None] | None = None,
               on_client: Callable[[object], None] | None = None, _study_fn=run_study) -> CohortResult:
    """Reconstruct every study of a cohort on Dask, each into ``OUT/<study-id>/``.

    Args:
        inputs: a folder tree of DICOM studies / volume files, a CSV manifest, or a list of
            folders and files (see :func:`aortaiga.batch.discover_studies`).
        out: the output folder: ``OUT/<id>/`` per study (as ``aortaiga reconstruct`` writes it),
            ``cohort.csv``, ``cohort.json``, ``cohort.html`` and the run's own ``.batch/``.
        client: a :class:`dask.distributed.Client` to run on; by default one of a new
            :class:`~dask.distributed.LocalCluster` (or of ``options.scheduler``).
        options: :class:`CohortOptions`.
        seeds: optional CSV of seeds per study.
        progress: called with a :class:`CohortProgress` as studies finish and every second.
        on_client: called once with the client before the studies are submitted (the CLI prints
            the dashboard's address).
        _study_fn: what a worker runs per study (:func:`aortaiga.batch._study.run_study`); the
            tests put a function there that kills its worker.

    Returns:
        :class:`CohortResult`. A study that fails (bad input, a limit, a dead worker) is a
        record with status ``"failed"`` and the cohort goes on.

    Raises:
        InputError: bad options, or inputs in which no study can be found.
        OutputFolderError: ``out`` lies inside the input, holds another cohort (without
            ``resume``), or is not writable.
    """
    options = options or CohortOptions()
    kw, memory = _check_options(options)
    out = Path(out).absolute()  # remote workers have other working folders
    _check_out(out, inputs, options.resume)
    with _claimed(out):
        studies = discover_studies(inputs, seeds, salt=cohort_salt(out))
        if isinstance(inputs, (str, Path)):  # the tree, or the manifest's folder (its paths are relative to it)
            root = Path(inputs).absolute()
            roots = (str(root.parent if root.is_file() else root),)
        else:
            roots = tuple(sorted({str(Path(p).absolute().parent) for p in inputs}))
        job = StudyJob(reconstruct=kw, fingerprint=_fingerprint(kw), input_roots=roots,
                       time_limit_s=options.time_limit_s, memory_limit_bytes=memory)
        return _run_cohort(_Run(out, studies, job, options, progress), client, memory, on_client, _study_fn)


def _run_cohort(run: _Run, client, memory: int | None, on_client, study_fn) -> CohortResult:
    """The studies of ``run`` on a cluster (made here unless ``client``), and the cohort's files."""
    out, job, options = run.out, run.job, run.options
    todo = run.resume()
    for s in [s for s in todo if s.problem]:  # found unusable while discovering: no worker needed
        run.finish(study_fn(s, str(out), job))
    todo = sorted((s for s in todo if not s.problem), key=lambda s: -s.size)  # largest first
    try:
        if todo:
            with _connected(client, options, memory) as c:
                run.workers = len(c.scheduler_info().get("workers", {}))
                if on_client is not None:
                    on_client(c)
                with contextlib.suppress(Exception):
                    c.run(warm_worker)
                _run_all(c, run, todo, study_fn)
    finally:
        run.table.close()
        run.write_json()
        write_page(out, run.ordered(), run.timing())
    return CohortResult(records=run.ordered(), out=out, timing=run.timing())
