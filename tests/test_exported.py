"""The stored exported programs of the fits (aortaiga._exported)."""

from __future__ import annotations

import json
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from aortaiga import _exported
from aortaiga.fitting import (
    FitOptions,
    OpenFitOptions,
    approximate_closed,
    approximate_open,
    interpolate_closed,
    interpolate_open,
)


@pytest.fixture
def export_dir(tmp_path):
    before = _exported.directory()
    _exported.set_directory(tmp_path / "exported")
    _exported._programs.clear()
    yield tmp_path / "exported"
    _exported.set_directory(before)
    _exported._programs.clear()


def _sections(rng, b=5, m=20):
    th = np.linspace(0, 2 * np.pi, m, endpoint=False)
    r = 10 + rng.normal(0, 0.3, (b, m))
    return np.stack([r * np.cos(th), 0.8 * r * np.sin(th), np.linspace(0, 40, b)[:, None] + 0 * th], axis=-1)


def _fits(rng):
    secs = _sections(rng)
    line = np.cumsum(rng.normal(size=(90, 3)), axis=0)
    return [
        interpolate_closed(secs, 3, "uniform", options=FitOptions(bucket=True)),
        approximate_closed(secs, 8, options=FitOptions(bucket=True)),
        interpolate_open(line[:30], 3, options=FitOptions(bucket=True)),
        approximate_open(line, 12, smoothing=1e-3, options=OpenFitOptions(bucket=True)),
        approximate_open(line, 12),  # exact shapes
    ]


@pytest.mark.slow
def test_exported_programs_give_the_plain_results(export_dir):
    rng = np.random.default_rng(0)
    _exported.set_directory(None)
    plain = _fits(np.random.default_rng(0))
    _exported.set_directory(export_dir)
    n0 = dict(_exported.stats)
    stored = _fits(np.random.default_rng(0))
    assert _exported.stats["exported"] - n0["exported"] == 5
    assert len(list(export_dir.glob("*.jaxexport"))) == 5
    _exported._programs.clear()  # as a new process would: read them back from disk
    again = _fits(np.random.default_rng(0))
    assert _exported.stats["loaded"] - n0["loaded"] == 5
    for a, b, c in zip(plain, stored, again):
        for x, y, z in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), jax.tree_util.tree_leaves(c)):
            np.testing.assert_allclose(np.asarray(y), np.asarray(x), rtol=1e-12, atol=1e-12)
            np.testing.assert_array_equal(np.asarray(z), np.asarray(y))
        assert type(a) is type(b) and a.degree == b.degree and a.periodic == b.periodic
    del rng


def test_a_new_process_reads_the_stored_programs(tmp_path):
    code = (
        "import json, numpy as np; import aortaiga; aortaiga.enable_compilation_cache(%r);"
        "from aortaiga import _exported; from aortaiga.fitting import FitOptions, approximate_open;"
        "x = np.cumsum(np.random.default_rng(1).normal(size=(70, 3)), axis=0);"
        "f = approximate_open(x, 10, options=FitOptions(bucket=True));"
        "print(json.dumps([_exported.stats, float(np.asarray(f.control_points).sum())]))"
    ) % str(tmp_path / "cache")
    runs = [json.loads(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                                      check=True).stdout.strip().splitlines()[-1]) for _ in range(2)]
    assert runs[0][0] == {"exported": 1, "loaded": 0}
    assert runs[1][0] == {"exported": 0, "loaded": 1}
    assert runs[0][1] == runs[1][1]


def test_corrupt_or_stale_files_are_exported_again(export_dir):
    line = np.cumsum(np.random.default_rng(2).normal(size=(50, 3)), axis=0)
    ref = np.asarray(approximate_open(line, 9, options=OpenFitOptions(bucket=True)).control_points)
    (path,) = export_dir.glob("*.jaxexport")
    path.write_bytes(b"not a program")
    _exported._programs.clear()
    n = _exported.stats["exported"]
    np.testing.assert_array_equal(np.asarray(approximate_open(line, 9,
                                                              options=OpenFitOptions(bucket=True)).control_points), ref)
    assert _exported.stats["exported"] == n + 1
    # another source digest (aortaiga or a traced library changed): another key, another file
    digest = _exported._digest
    try:
        _exported._digest = "changed"
        _exported._programs.clear()
        approximate_open(line, 9, options=OpenFitOptions(bucket=True))
        assert len(list(export_dir.glob("*.jaxexport"))) == 2
    finally:
        _exported._digest = digest


def test_transformations_bypass_the_stored_programs(export_dir):
    secs = jnp.asarray(_sections(np.random.default_rng(3)))
    loss = lambda d: jnp.sum(interpolate_closed(d, 3, "uniform").control_points ** 2)  # noqa: E731
    g = jax.jit(jax.grad(loss))(secs)
    eps = 1e-6
    e = np.zeros(secs.shape)
    e[1, 3, 0] = eps
    fd = (loss(secs + e) - loss(secs - e)) / (2 * eps)
    np.testing.assert_allclose(float(g[1, 3, 0]), float(fd), rtol=1e-6)


def test_one_stored_program_serves_a_bucket(export_dir):
    rng = np.random.default_rng(4)
    before = len(_exported._programs)
    for m, n in ((100, 25), (113, 29), (127, 32)):  # one bucket of points and of control points
        approximate_open(np.cumsum(rng.normal(size=(m, 3)), axis=0), n,
                         options=OpenFitOptions(bucket=True))
    assert len(_exported._programs) == before + 1
