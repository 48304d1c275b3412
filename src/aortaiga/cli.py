"""Command-line interface: ``aortaiga <command> ...``.

This module only parses arguments, reports progress and turns errors into one-line messages
with a non-zero exit code; the work is done by library functions (:mod:`aortaiga.pipeline`,
:mod:`aortaiga.file_commands`, :mod:`aortaiga.batch`). The modules that import JAX, matplotlib
or the solvers are imported inside the command functions, so that ``--help``, a bad argument
and the checks made before any work answer at once. Exit codes: 0 success, 2 bad input (an
:class:`aortaiga.errors.AortaigaError`), 3 a feature that is not implemented yet, 1 anything
unexpected.

Each subcommand has an ``_add_<name>`` (parser) and a ``_run_<name>`` (handler) pair below.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time
import warnings
from pathlib import Path

from . import __version__
from .errors import AortaigaError
from .reconstruct_options import ReconstructOptions


def _progress(args):
    """A progress printer: ``print``-like, silent with ``--quiet``, timestamps on stderr."""
    t0 = time.perf_counter()
    quiet = getattr(args, "quiet", False)

    def report(message: str) -> None:
        if not quiet:
            print(f"[{time.perf_counter() - t0:7.2f} s] {message}", file=sys.stderr, flush=True)

    return report


def _floats(text: str) -> list[float]:
    """Parse ``"0.25,0.5"`` or ``"0.25 0.5"`` into floats."""
    parts = [t for t in text.replace(",", " ").split() if t]
    try:
        return [float(t) for t in parts]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected numbers separated by commas, got {text!r}") from None


# === refine / extract / info FILE (NURBS files) ============================================
def _add_refine(sub) -> None:
    p = sub.add_parser("refine", help="exact knot insertion / h-, p-, k-refinement of an aortaiga.nurbs file")
    p.add_argument("input", help="aortaiga.nurbs JSON file")
    p.add_argument("-o", "--output", required=True, help="output aortaiga.nurbs JSON file")
    for d in "uvw":
        p.add_argument(f"--insert-{d}", type=_floats, default=None, metavar="KNOTS",
                       help=f"knots to insert in direction {d} (comma separated; repeat a value to insert it several times)")
        p.add_argument(f"--elevate-{d}", type=int, default=0, metavar="K", help=f"raise the degree in direction {d} by K")
    p.add_argument("--h", type=int, default=1, metavar="N", help="uniform h-refinement: split every element into N")
    p.add_argument("--k-refine", action="store_true",
                   help="elevate first, then insert (k-refinement: higher continuity); the default is "
                        "insert first, then elevate (p-refinement)")


def _run_refine(args) -> int:
    from .file_commands import check_input, refine_file

    checked = check_input(args.input, args.output)  # the file's schema, before JAX is imported
    _prepare_to_compute()
    out = refine_file(
        checked,
        args.output,
        insert={d: getattr(args, f"insert_{d}") for d in "uvw"},
        elevate={d: getattr(args, f"elevate_{d}") for d in "uvw"},
        h=args.h,
        k_refine=args.k_refine,
    )
    print(out)
    return 0


def _add_extract(sub) -> None:
    p = sub.add_parser("extract", help="Bézier extraction of an aortaiga.nurbs file -> aortaiga.bezier JSON")
    p.add_argument("input")
    p.add_argument("-o", "--output", required=True)


def _run_extract(args) -> int:
    from .file_commands import check_input, extract_file

    checked = check_input(args.input, args.output)  # the file's schema, before JAX is imported
    _prepare_to_compute()
    print(extract_file(checked, args.output))
    return 0


# === info: a NURBS file or a DICOM folder ==================================================
def _add_info(sub) -> None:
    p = sub.add_parser("info", help="describe an aortaiga.nurbs file or a DICOM folder")
    p.add_argument("path", help="aortaiga.nurbs/bezier JSON file, or a folder of DICOM files (or one DICOM file)")
    _add_keep_descriptions(p)


def _add_keep_descriptions(p) -> None:
    p.add_argument("--keep-descriptions", action="store_true",
                   help="show/copy the free-text header fields SeriesDescription and Manufacturer (left out "
                        "by default: free text often carries identifiers)")


def _run_info(args) -> int:
    from .file_commands import describe

    print(describe(args.path, keep_descriptions=args.keep_descriptions))
    return 0


# === export ================================================================================
def _add_export(sub) -> None:
    p = sub.add_parser("export", help="write an aortaiga.nurbs surface in a solver's format")
    p.add_argument("input", help="aortaiga.nurbs JSON file")
    p.add_argument("--to", required=True, dest="format",
                   help="mfem | iga | gismo | kratos | vtu | iges | stl")
    p.add_argument("-o", "--output", required=True)
    p.add_argument("--tolerance", type=float, default=None, metavar="MM",
                   help="stl: largest distance between the surface and its triangles, in the units of "
                        "the file (default 1/1000 of the control net's diagonal)")


def _run_export(args) -> int:
    from .file_commands import EXPORT_INPUTS, check_input, export_file

    # the file's schema, before JAX is imported
    checked = check_input(args.input, args.output, formats=EXPORT_INPUTS)
    _prepare_to_compute()
    print(export_file(checked, args.format, args.output, tolerance=args.tolerance))
    return 0


# === reconstruct / demo ====================================================================
def _add_reconstruct(sub) -> None:
    p = sub.add_parser("reconstruct", help="DICOM series -> NURBS lumen surface and solver files")
    p.add_argument("dicom_dir")
    p.add_argument("-o", "--output", required=True, help="output folder")
    seed = p.add_mutually_exclusive_group()
    seed.add_argument("--seed", type=float, nargs=3, metavar=("X", "Y", "Z"),
                      help="a point inside the descending aorta, LPS mm")
    seed.add_argument("--seed-voxel", type=int, nargs=3, metavar=("I", "J", "K"),
                      help="a voxel inside the descending aorta (column, row, slice)")
    p.add_argument("--series", default=None, help="SeriesInstanceUID when the folder holds several")
    _add_reconstruct_options(p)
    p.add_argument("-q", "--quiet", action="store_true")


def _add_reconstruct_options(p) -> None:
    """The options of ``reconstruct`` that ``batch`` shares with it (all but the seed and series)."""
    p.add_argument("--first-slice", type=int, default=None,
                   help="first axial slice to track (index in the axial stack, inferior first)")
    p.add_argument("--last-slice", type=int, default=None, help="last axial slice to track")
    p.add_argument("--sections", type=int, default=None, help="number of perpendicular sections")
    p.add_argument("--points-per-section", type=int, default=20)
    p.add_argument("--degree", type=int, default=3)
    p.add_argument("--convex-hull", action="store_true",
                   help="apply the reference's convex hull to every section (wrong for a non-convex lumen)")
    p.add_argument("--start-angle", type=float, default=0.0, metavar="DEG",
                   help="polar angle of section point 0 in the rotation-minimizing frame")
    _add_keep_descriptions(p)
    p.add_argument("--allow-dicom-output", action="store_true",
                   help="write into the output folder even if it is the input folder or holds DICOM files")
    p.add_argument("--resample-uneven", action="store_true",
                   help="interpolate a series with missing slices or uneven spacing onto an even grid")
    p.add_argument("--partial", action="store_true",
                   help="write what was tracked when tracking stops before an end of the aorta "
                        "(marked partial in report.json, with where and why it stopped)")
    p.add_argument("--trust-orientation", action="store_true",
                   help="reconstruct even where the image strongly contradicts the header's orientation "
                        "(e.g. coronal slices labelled axial; refused by default), in the header's frame as "
                        "it is, with a warning")
    p.add_argument("--no-figures", action="store_true", help="write no report figures and no report.html")
    p.add_argument("--refine-to-image", action="store_true",
                   help="after the loft, fit the surface's control points to the image's lumen edge "
                        "(sub-voxel; aortaiga.fitting.refine_to_image; its solve goes to report.json)")
    p.add_argument("--refine-subdivide", type=_subdivide_arg, default=None, metavar="N",
                   help="with --refine-to-image: split every knot span of the lofted surface into N (1-4) "
                        "before the fit, so it can follow the wall's detail (N^2 times the control points); "
                        "default auto: 2 where the fit on the lofted net leaves residuals well above the "
                        "image's noise, else 1")
    p.add_argument("--volumes", action="store_true",
                   help="also write the lumen as a solid NURBS O-grid (lumen_volume.json) and the wall as a "
                        "2 mm solid (wall.json), with their Jacobian checks in report.json")


def _subdivide_arg(text: str) -> int | None:
    """``--refine-subdivide``: ``auto`` (None) or a whole number (checked by ReconstructOptions)."""
    if text.strip().lower() == "auto":
        return None
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"give auto or a whole number from 1 to 4, not {text!r}") from None


def _reconstruct_options(args) -> dict:
    """The fields of :class:`aortaiga.ReconstructOptions` from :func:`_add_reconstruct_options`'
    options (``batch`` shares them; the seed and series are each study's own)."""
    return dict(
        first_slice=args.first_slice,
        last_slice=args.last_slice,
        n_sections=args.sections,
        points_per_section=args.points_per_section,
        degree=args.degree,
        convex_hull=args.convex_hull,
        start_angle_deg=args.start_angle,
        keep_descriptions=args.keep_descriptions,
        allow_dicom_output=args.allow_dicom_output,
        resample_uneven=args.resample_uneven,
        partial=args.partial,
        trust_orientation=args.trust_orientation,
        figures=not args.no_figures,
        refine_image=args.refine_to_image,
        refine_subdivide=args.refine_subdivide,
        volumes=args.volumes,
    )


def _run_reconstruct(args) -> int:
    options = ReconstructOptions(seed_lps=args.seed, seed_voxel=args.seed_voxel, series=args.series,
                                 **_reconstruct_options(args))  # checked before anything heavy is imported
    _prepare_to_compute()
    from .pipeline import reconstruct

    result = reconstruct(args.dicom_dir, args.output, options, progress=_progress(args))
    print(result.summary())
    return 0


def _add_demo(sub) -> None:
    p = sub.add_parser("demo", help="write the synthetic thoracic phantom as DICOM and reconstruct it")
    p.add_argument("-o", "--output", default="demo-out", help="output folder (default: demo-out)")
    p.add_argument("-q", "--quiet", action="store_true")
    p.add_argument("--refine-subdivide", type=_subdivide_arg, default=None, metavar="N",
                   help="with --refine-to-image: split every knot span of the lofted surface into N (1-4) "
                        "before the fit, so it can follow the wall's detail (N^2 times the control points); "
                        "default auto: 2 where the fit on the lofted net leaves residuals well above the "
                        "image's noise, else 1")
    p.add_argument("--volumes", action="store_true",
                   help="also write the solid lumen (lumen_volume.json) and wall (wall.json)")


def _run_demo(args) -> int:
    _prepare_to_compute()
    from .pipeline import demo

    result = demo(args.output, progress=_progress(args), volumes=args.volumes)
    print(result.summary())
    return 0


# === batch: a cohort on Dask ===============================================================
def _add_batch(sub) -> None:
    p = sub.add_parser("batch", help="reconstruct every study of a folder tree or manifest on Dask")
    p.add_argument("input", help="a folder of studies (DICOM series found by SeriesInstanceUID, NIfTI/MetaImage/"
                                 "NRRD files), or a CSV manifest with a column 'input'")
    p.add_argument("-o", "--output", required=True, help="output folder: OUT/<study-id>/ per study, cohort.csv, "
                                                         "cohort.json, cohort.html")
    p.add_argument("--scheduler", default="local", metavar="local|ADDRESS",
                   help="'local' (a LocalCluster, the default) or a running scheduler's address, tcp://host:8786")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="worker processes of the local cluster (default: one per CPU core)")
    p.add_argument("--threads-per-worker", type=int, default=1, metavar="T",
                   help="studies a worker runs at once (default 1)")
    p.add_argument("--worker-memory", default="auto", metavar="SIZE",
                   help="Dask's memory limit of each local worker (default: the machine's memory shared)")
    p.add_argument("--time-limit", type=float, default=None, metavar="S",
                   help="fail a study that runs longer than S seconds (its worker is replaced)")
    p.add_argument("--memory-limit", default=None, metavar="SIZE",
                   help="fail a study while its worker holds more than SIZE (e.g. 4G); also the memory its "
                        "up-front estimate may use")
    p.add_argument("--seeds", default=None, metavar="CSV",
                   help="seeds per study: columns id (or input) and seed_x,seed_y,seed_z (LPS mm) or "
                        "seed_i,seed_j,seed_k (voxel)")
    p.add_argument("--resume", action="store_true",
                   help="keep the studies whose outputs in OUT are complete (same options); run the rest")
    p.add_argument("--list", action="store_true",
                   help="print each study's id and input path (identifiers included: the paths are yours) and exit")
    _add_reconstruct_options(p)
    p.add_argument("-q", "--quiet", action="store_true", help="a log line per finished study, no progress bar")


def _cohort_progress(args):
    """A progress display for ``batch``: one redrawn line on a terminal, else (and with
    ``--quiet``) a line per finished study. Neither shows more than the study id."""
    t0 = time.perf_counter()
    bar = sys.stderr.isatty() and not args.quiet

    def show(p) -> None:
        if bar:
            eta = "" if p.eta_s is None else f", ETA {_duration(p.eta_s)}"
            width = 24
            filled = int(width * p.done / max(p.total, 1))
            print(f"\r[{'#' * filled}{'.' * (width - filled)}] {p.done}/{p.total} done, {p.failed} failed, "
                  f"{p.running} running{eta}   ", end="", file=sys.stderr, flush=True)
            if p.done == p.total and p.last is not None:
                print(file=sys.stderr)
        elif p.last is not None:
            r = p.last
            what = "ok" if r["status"] == "ok" else f"failed at {r.get('stage')}: {r.get('reason')}"
            print(f"[{time.perf_counter() - t0:7.1f} s] {p.done}/{p.total} {r['id']} {what}", file=sys.stderr,
                  flush=True)

    return show


def _duration(seconds: float) -> str:
    m, s = divmod(int(round(seconds)), 60)
    return f"{m} min {s:02d} s" if m else f"{s} s"


def _run_batch(args) -> int:
    _prepare_to_compute()
    from .batch import CohortOptions, cohort_salt, dashboard_link, discover_studies, run_cohort

    if args.list:  # the ids this output folder gives (the salt of id-less studies is the folder's)
        for study in discover_studies(args.input, args.seeds, salt=cohort_salt(Path(args.output))):
            extra = f" series {study.series}" if study.series else ""
            print(f"{study.id}\t{study.source}{extra}" + (f"\t({study.problem})" if study.problem else ""))
        return 0
    options = CohortOptions(
        reconstruct=_reconstruct_options(args),
        workers=args.workers if args.workers is not None else max((os.cpu_count() or 1) // max(args.threads_per_worker, 1), 1),
        threads_per_worker=args.threads_per_worker, scheduler=args.scheduler, worker_memory=args.worker_memory,
        time_limit_s=args.time_limit, memory_limit=args.memory_limit, resume=args.resume)

    def on_client(client) -> None:
        link = dashboard_link(client)
        print(f"aortaiga batch: Dask dashboard {link}" if link else
              "aortaiga batch: no Dask dashboard (pip install bokeh for one)", file=sys.stderr, flush=True)

    result = run_cohort(args.input, args.output, options=options, seeds=args.seeds,
                        progress=_cohort_progress(args), on_client=on_client)
    records, timing = result.records, result.timing
    ok = sum(r["status"] == "ok" for r in records)
    resumed = sum(bool(r.get("resumed")) for r in records)
    ratio = "" if timing["ratio"] is None else f" (ratio {timing['ratio']:.2f})"
    print(f"aortaiga batch: {len(records)} studies, {ok} reconstructed, {len(records) - ok} failed, "
          f"{resumed} kept from an earlier run\n"
          f"  wall {timing['wall_s']:.1f} s for {timing['sum_study_s']:.1f} s of study time on "
          f"{timing['workers']} workers{ratio}")
    for name in ("cohort.csv", "cohort.json", "cohort.html"):
        print(f"  {result.out / name}")
    return 0


def _prepare_to_compute() -> None:
    """For the commands that compute, before their work: JAX's persistent compilation cache
    (it imports JAX, which ``--help``, ``info`` and the checks before a command's work go
    without)."""
    from ._cache import enable_compilation_cache

    enable_compilation_cache()


# === main ==================================================================================
_COMMANDS = ["demo", "reconstruct", "batch", "refine", "extract", "export", "info"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="aortaiga",
        description="Thoracic-aorta DICOM series to analysis-ready NURBS (all geometry in mm, LPS).",
    )
    parser.add_argument("--version", action="store_true", help="print the version and exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in _COMMANDS:
        globals()[f"_add_{name}"](sub)
    return parser


def _no_numpy_hugepages() -> None:
    """Stop NumPy from asking for transparent huge pages for large arrays.

    NumPy ``madvise(MADV_HUGEPAGE)``s every array of 4 MiB or more. Where the kernel's THP
    ``defrag`` setting is ``madvise`` (a common default), each such first touch may compact
    memory synchronously, which made the copies of the volume many times slower (the numbers are
    in docs/performance.md); a short-lived command gains nothing from huge pages' fewer TLB
    misses. NumPy's own switch is the environment variable ``NUMPY_MADVISE_HUGEPAGE``, read when
    NumPy is imported: its default is set to ``0`` here, before anything imports NumPy (the
    console command's start imports none), and a value the user set is kept. Child processes
    (the figure process, local Dask workers) inherit it.
    """
    os.environ.setdefault("NUMPY_MADVISE_HUGEPAGE", "0")


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.version:
        print(__version__)
        return 0
    if not args.command:
        parser.print_help()
        return 2
    try:
        with _one_line_warnings(args.command):
            return globals()[f"_run_{args.command}"](args)
    except AortaigaError as exc:
        where = f" (stage: {exc.stage})" if exc.stage else ""
        print(f"aortaiga {args.command}: error: {exc}{where}", file=sys.stderr)
        return 2
    except NotImplementedError as exc:
        print(f"aortaiga {args.command}: not implemented yet: {exc}", file=sys.stderr)
        return 3
    except OSError as exc:  # missing, unreadable or unwritable files and folders
        print(f"aortaiga {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except MemoryError:  # an estimate fell short (see docs/errors.md): still the user's terms
        print(f"aortaiga {args.command}: error: the machine ran out of memory; ask for less work "
              "(fewer sections, points, splits) or free memory", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"aortaiga {args.command}: interrupted", file=sys.stderr)
        return 130


@contextlib.contextmanager
def _one_line_warnings(command: str):
    """Show warnings as one line each, ``aortaiga COMMAND: warning: ...``, without the source
    file and line that Python's default format adds (meaningless to a command-line user). The
    warning filters stay as they are; the previous display returns afterwards."""
    def show(message, category, filename, lineno, file=None, line=None):
        text = " ".join(str(message).split())
        print(f"aortaiga {command}: warning: {text}", file=sys.stderr)

    with warnings.catch_warnings():
        warnings.showwarning = show
        yield


def _quick_xla_compiles() -> None:
    """Compile this process's XLA programs without LLVM's optimization passes.

    The command line's programs are small fits that run for milliseconds, while compiling
    them costs seconds on a machine's first run (later runs load them from the persistent
    cache). At ``--xla_backend_optimization_level=0`` they compile markedly faster and run as
    fast (docs/performance.md, "Reconstruction"). Must run
    before JAX starts its backend; a level already given in ``XLA_FLAGS`` is kept.
    """
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_backend_optimization_level" not in flags:
        os.environ["XLA_FLAGS"] = (flags + " --xla_backend_optimization_level=0").strip()


def run() -> None:
    """The console entry point: :func:`main` in a process set up for a short command (quick
    XLA compiles, :func:`_quick_xla_compiles`; no NumPy huge pages, :func:`_no_numpy_hugepages`),
    then a quick exit after a successful command. Calling
    :func:`main` itself (e.g. from Python) changes none of these process-wide settings.

    Tearing down the interpreter after JAX has compiled and run something takes a noticeable
    part of a second (the XLA backend and its thread pools are destroyed one by one), a cost
    every CLI call would pay after its work is done. After success (every output already written and closed
    atomically, the figure process joined) the process ends with ``os._exit`` once its
    standard streams are flushed. After an error the normal exit runs, so that finalizers
    remove any temporary files of the failed run.
    """
    _no_numpy_hugepages()
    _quick_xla_compiles()
    code = main()
    if code == 0:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(0)
    sys.exit(code)


if __name__ == "__main__":  # pragma: no cover
    run()
