"""Draw the report's figures in a separate process (used by :mod:`aortaiga.pipeline`).

matplotlib spends most of its time in Python (ticks, layout, artists), so a drawing thread
holds the GIL against the quality stage it is meant to overlap: measured on two cores, the
thread added ~3 s to a 12 s reconstruction. A child process draws on the other core instead.

Protocol (parent: :class:`aortaiga.pipeline._FigureJob`):

1. The parent starts ``python -m aortaiga._figure_worker FOLDER`` early in the run; the child
   imports matplotlib and the figure code, then waits for one line on its standard input.
2. The parent writes the job, plain arrays only (:func:`draw`), to ``FOLDER/job.pickle`` and
   sends ``go``; closing standard input without it cancels the child.
3. The child draws the PNGs into ``FOLDER`` and writes ``FOLDER/result.json``:
   ``{"figures": {title: file name}, "seconds": s, "peak_rss_mb": MB}``, or ``{"error": message}``
   (exit code 1).

The job holds image crops and maximum-intensity projections, never the DICOM header.
"""

from __future__ import annotations

import json
import pickle
import sys
import time
from pathlib import Path

__all__ = ["draw"]


def draw(job: dict, folder) -> dict[str, Path]:
    """Draw the figures of ``job`` into ``folder``; returns ``{title: path}``.

    ``job["figures"]`` is a list of ``(kind, title, file name, data)``: ``"signals"`` (keyword
    arguments of :func:`aortaiga.report.signals_figure` without ``path``), ``"overlay"``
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


def main(argv: list[str] | None = None) -> int:
    folder = Path((sys.argv[1:] if argv is None else argv)[0])
    _warm_imports()
    if sys.stdin.readline().strip() != "go":
        return 0  # cancelled: the reconstruction failed or finished without figures
    t0 = time.perf_counter()
    try:
        with open(folder / "job.pickle", "rb") as f:
            job = pickle.load(f)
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
