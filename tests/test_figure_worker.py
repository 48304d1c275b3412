"""The report figures' child process (aortaiga._figure_worker) and its in-process fallback."""

from __future__ import annotations

import sys

import numpy as np
import pytest

import aortaiga._figure_job as figure_job_module
from aortaiga._figure_job import FigureJob
from aortaiga._figure_worker import _read_job
from aortaiga.report import SectionSignals


class _Out:
    def __init__(self, folder):
        self.folder = folder

    def path(self, name):
        return self.folder / name


def _job():
    s = np.linspace(0.0, 100.0, 12)
    signals = {"sections": SectionSignals(
        s_mm=s, d_min_mm=20 + np.sin(s / 10), d_max_mm=24 + np.cos(s / 10), centres_lps=np.c_[s, 0.5 * s, -s],
        segments=["ascending"] * 4 + ["arch"] * 4 + ["descending"] * 4)}
    rng = np.random.default_rng(0)
    return {"figures": [
        ("signals", "signals", "signals.png", signals),
        ("enhancement", "enhancement", "enhancement.png", rng.random((40, 50))),
    ]}


def _folder(tmp_path):
    folder = tmp_path / "figures"
    folder.mkdir(mode=0o700)
    return folder


def _is_png(path) -> bool:
    return path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_child_process_draws_the_figures(tmp_path):
    job = FigureJob(_folder(tmp_path))
    assert job._proc is not None
    job.submit(_job())
    figs = job.publish(_Out(tmp_path))
    assert job._proc.returncode == 0  # drawn by the child, not by the fallback
    assert sorted(p.name for p in figs.values()) == ["enhancement.png", "signals.png"]
    assert all(_is_png(p) for p in figs.values())
    assert job.seconds > 0
    assert not job._dir.exists()  # the private folder is removed


def test_cancelled_child_exits_and_leaves_nothing(tmp_path, monkeypatch):
    # However loaded the machine, the child must exit by itself (code 0), never be killed: the
    # finalizer's grace period is made longer than any start-up could take.
    monkeypatch.setattr(figure_job_module, "_CANCEL_TIMEOUT_S", 600.0)
    job = FigureJob(_folder(tmp_path))
    proc, folder = job._proc, job._dir
    del job  # a run that failed before its figures: the finalizer cancels the child
    assert proc.wait(timeout=600) == 0
    assert not folder.exists()


def test_the_child_deletes_the_job_file_once_read(tmp_path):
    import pickle

    path = tmp_path / "job.pickle"
    path.write_bytes(pickle.dumps(_job()))
    assert _read_job(path)["figures"][0][0] == "signals"
    assert not path.exists()  # the image data do not stay on disk while the child draws


def test_without_a_child_the_figures_are_drawn_here(tmp_path, monkeypatch):
    monkeypatch.setattr(sys, "executable", str(tmp_path / "no-such-python"))
    job = FigureJob(_folder(tmp_path))
    assert job._proc is None
    job.submit(_job())
    figs = job.publish(_Out(tmp_path))
    assert all(_is_png(p) for p in figs.values())


def test_a_drawing_error_in_the_child_is_raised_here(tmp_path):
    job = FigureJob(_folder(tmp_path))
    bad = _job()
    bad["figures"].append(("histogram", "bad", "bad.png", None))
    job.submit(bad)
    with pytest.raises(ValueError, match="unknown figure kind"):
        job.publish(_Out(tmp_path))
    assert job._proc.returncode == 1
    assert not job._dir.exists()


def test_a_hung_child_is_killed_and_the_figures_drawn_here(tmp_path, monkeypatch):
    monkeypatch.setattr(figure_job_module, "_FIGURE_TIMEOUT_S", 0.5)
    job = FigureJob(_folder(tmp_path))
    job._job = _job()  # submitted without the "go" line: the child waits forever
    figs = job.publish(_Out(tmp_path))
    assert job._proc.returncode != 0  # killed
    assert all(_is_png(p) for p in figs.values())
    assert not job._dir.exists()
