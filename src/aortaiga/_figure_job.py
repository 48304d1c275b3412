"""The report's figures, drawn in a child process (:mod:`aortaiga._figure_worker`) while the
quality stage runs, or in this process where no child can be used.

:class:`FigureJob` is started right after loading, so that the child's imports (matplotlib)
overlap the tracking; :func:`figure_data` makes its job of plain arrays.
"""

from __future__ import annotations

import json
import os
import pickle
import shutil
import subprocess
import sys
import time
import weakref
from pathlib import Path

import numpy as np

from . import report
from ._figure_worker import draw

__all__ = ["FigureJob", "draw_figures_in_child", "figure_data"]

#: A child that has not delivered the figures by then is taken as hung (it needs seconds).
_FIGURE_TIMEOUT_S = 300.0
_FIGURES_IN_CHILD = True


def draw_figures_in_child(enabled: bool) -> None:
    """Where this process's runs draw their report figures: in a child process started at load
    time (``True``, the default: in a fresh process the child's matplotlib import
    overlaps the tracking on the other core), or in this process after the quality stage
    (``False``: for a long-lived process that runs many studies, such as a cohort's Dask
    worker, where matplotlib is imported once and the other cores are busy with other
    studies). The figures are the same either way."""
    global _FIGURES_IN_CHILD
    _FIGURES_IN_CHILD = bool(enabled)


# A cancelled child exits as soon as it runs (its listening thread); under heavy load starting
# its interpreter may take seconds. Only a child that has not exited by then is killed.
_CANCEL_TIMEOUT_S = 30.0


class FigureJob:
    """The report's figures, drawn by a child process (:mod:`aortaiga._figure_worker`) on the
    other core while the quality stage runs.

    Started early (``FigureJob()`` right after loading), so that the child's imports
    (matplotlib) overlap the tracking; :meth:`submit` hands it the plain-array job of
    :func:`figure_data`; :meth:`publish` waits and copies the PNGs into the staged outputs.
    Where the child cannot be started or does not deliver, the figures are drawn in this
    process instead (same code, :func:`aortaiga._figure_worker.draw`), so a drawing error is
    raised in the run. ``folder`` is the job's private working folder (in a run, one inside
    its staging folder: :meth:`aortaiga._atomic.StagedOutputs.scratch`); it is removed, and a
    still running child cancelled (killed after :data:`_CANCEL_TIMEOUT_S`), when the job is
    published or garbage-collected (a failed run).
    """

    def __init__(self, folder):
        self._dir = Path(folder)
        self._job: dict | None = None
        self.seconds = 0.0
        self.peak_rss_mb: float | None = None  # of the child process, when it drew them
        self._proc = None
        env = dict(os.environ)
        # the child must import this very aortaiga, wherever it was imported from
        root = str(Path(__file__).resolve().parent.parent)
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        if sys.executable and _FIGURES_IN_CHILD:  # else publish() draws here
            try:
                with open(self._dir / "stderr.txt", "wb") as err:
                    self._proc = subprocess.Popen(
                        [sys.executable, "-m", "aortaiga._figure_worker", str(self._dir)],
                        stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=err, env=env)
            except OSError:
                self._proc = None
        self._cleanup = weakref.finalize(self, FigureJob._remove, self._proc, self._dir)

    @staticmethod
    def _remove(proc, folder) -> None:
        if proc is not None:
            if proc.poll() is None:
                try:
                    proc.stdin.close()  # cancels a child still waiting for its job
                except OSError:
                    pass
                try:
                    proc.wait(timeout=_CANCEL_TIMEOUT_S)
                except Exception:
                    proc.kill()
                    proc.wait()
        shutil.rmtree(folder, ignore_errors=True)

    def submit(self, job: dict) -> None:
        self._job = job
        if self._proc is None or self._proc.poll() is not None:
            return
        with open(self._dir / "job.pickle", "wb") as f:
            pickle.dump(job, f, protocol=pickle.HIGHEST_PROTOCOL)
        try:
            self._proc.stdin.write(b"go\n")
            self._proc.stdin.close()
        except OSError:  # the child died: publish() draws here
            pass

    def publish(self, out) -> dict:
        try:
            drawn = None
            if self._proc is not None:
                try:
                    self._proc.wait(timeout=_FIGURE_TIMEOUT_S)
                except Exception:  # a hung child: give up on it and draw here
                    self._proc.kill()
                    self._proc.wait()
                try:
                    result = json.loads((self._dir / "result.json").read_text())
                except (OSError, ValueError):
                    result = {}
                if "figures" in result:
                    drawn = {t: self._dir / name for t, name in result["figures"].items()}
                    self.seconds = float(result.get("seconds", 0.0))
                    self.peak_rss_mb = result.get("peak_rss_mb")
            if drawn is None:
                t0 = time.perf_counter()
                drawn = draw(self._job, self._dir)
                self.seconds = time.perf_counter() - t0
            figs = {}
            for title, path in drawn.items():
                dst = out.path(Path(path).name)
                shutil.copyfile(path, dst)
                figs[title] = dst
            return figs
        finally:
            self._cleanup()


def figure_data(axial, track, sections, samples) -> dict:
    """The job of :func:`aortaiga._figure_worker.draw`: plain arrays for the report's figures
    (signals, sections over their slices, three MIPs with the surface, one slice's enhancement)."""
    conv = np.asarray(track.convergence)
    signals = {
        "sections": report.SectionSignals(
            s_mm=np.asarray(sections.stations_mm), d_min_mm=np.asarray(sections.d_min_mm),
            d_max_mm=np.asarray(sections.d_max_mm), centres_lps=np.asarray(sections.centres),
            segments=list(sections.segments)),
        "convergence": (report.ConvergenceSignal(conv, np.asarray(track.convergence_slices), track.arch_slice)
                        if conv.size else None),
    }
    image = np.asarray(axial.array)
    k = int(np.clip(np.median([r.slice_index for r in track.records]), 0, axial.shape[0] - 1))
    return {"figures": [
        ("signals", "Diameters, centres and convergence along the vessel", "signals.png", signals),
        ("overlay", "Sections over their axial slices", "sections.png",
         report.sections_overlay_panels(image, axial.affine, np.asarray(sections.points))),
        ("views", "Surface over the image (three orthogonal MIPs)", "views.png",
         report.orthogonal_views(image, axial.affine, samples.S[::2, ::2].reshape(-1, 3))),
        ("enhancement", "Enhancement histograms (one axial slice)", "enhancement.png", np.array(image[k])),
    ]}
