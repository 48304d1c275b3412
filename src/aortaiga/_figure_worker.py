"""Draw the report's figures in a separate process (used by :mod:`aortaiga.pipeline`).

matplotlib spends most of its time in Python (ticks, layout, artists), so a drawing thread
holds the GIL against the quality stage it is meant to overlap and slows the run down. A
child process draws on the other core instead.

Protocol (parent: :class:`aortaiga._figure_job.FigureJob`):

1. The parent starts ``python -m aortaiga._figure_worker FOLDER`` early in the run (``FOLDER``
   is a private folder inside the run's staging folder); the child imports matplotlib and the
   figure code while a thread waits for one line on its standard input.
2. The parent writes the job, plain arrays only (:func:`draw`), to ``FOLDER/job.pickle`` and
   sends ``go``; closing standard input without it (or dying) cancels the child, which then
   exits at once with code 0, even in the middle of its imports.
3. The child reads and deletes the job, draws the PNGs into ``FOLDER`` and writes
   ``FOLDER/result.json``:
   ``{"figures": {title: file name}, "seconds": s, "peak_rss_mb": MB}``, or ``{"error": message}``
   (exit code 1).

The job holds image crops and maximum-intensity projections, never the DICOM header.
"""

from __future__ import annotations

import json
import os
import pickle
import sys
import threading
import time
from pathlib import Path

__all__ = ["draw"]


def draw(job: dict, folder) -> dict[str, Path]:
    """Draw the figures of ``job`` into ``folder``; returns ``{title: path}``.

    ``job["figures"]`` is a list of ``(kind, title, file name, data)``: ``"signals"`` (keyword
    arguments of :func:`aortaiga.report.signals_figure` without ``path``: ``sections``, and
    ``convergence`` where tracked), ``"overlay"``
    (:func:`aortaiga.report.sections_overlay_panels`), ``"views"``
    (:func:`aortaiga.report.orthogonal_views`) or ``"enhancement"`` (one 2-D slice for
    :func:`aortaiga.imaging.enhance.enhancement_figure`).
    """
    from . import report

    out = {}
    for kind, title, name, data in job["figures"]:
        path = Path(folder) / name
        if kind == "signals":
            report.signals_figure(**data, path=path)
        elif kind == "overlay":
            report.draw_sections_overlay(data, path)
        elif kind == "views":
            report.draw_orthogonal_views(data, path)
        elif kind == "enhancement":
            from .imaging.enhance import enhancement_figure

            enhancement_figure(data, path)
        else:
            raise ValueError(f"unknown figure kind {kind!r}")
        out[title] = path
    return out


def _warm_imports() -> None:
    from . import report
    from .imaging import enhance  # noqa: F401  (scikit-image's exposure module)

    report._pyplot()


def _listen_for_go() -> threading.Event:
    """Wait for the parent's ``go`` in a thread; anything else (end of input: the parent
    cancelled or died) ends this process at once, whatever the main thread is doing."""
    go = threading.Event()

    def listen() -> None:
        if sys.stdin.readline().strip() != "go":
            os._exit(0)  # cancelled: the reconstruction failed or finished without figures
        go.set()

    threading.Thread(target=listen, name="aortaiga-figures-go", daemon=True).start()
    return go


def _read_job(path: Path) -> dict:
    """Load the job and delete its file: the image data do not stay on disk while drawing."""
    try:
        with open(path, "rb") as f:
            return pickle.load(f)
    finally:
        path.unlink(missing_ok=True)


def main(argv: list[str] | None = None) -> int:
    folder = Path((sys.argv[1:] if argv is None else argv)[0])
    go = _listen_for_go()
    _warm_imports()
    go.wait()
    t0 = time.perf_counter()
    try:
        job = _read_job(folder / "job.pickle")
        figures = draw(job, folder)
        import resource

        result = {"figures": {title: p.name for title, p in figures.items()},
                  "seconds": time.perf_counter() - t0,
                  "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0}
        code = 0
    except Exception as exc:  # reported to the parent, which redraws in its own process
        result, code = {"error": f"{type(exc).__name__}: {exc}"}, 1
    tmp = folder / "result.json.tmp"
    tmp.write_text(json.dumps(result))
    tmp.replace(folder / "result.json")
    return code


if __name__ == "__main__":
    sys.exit(main())
