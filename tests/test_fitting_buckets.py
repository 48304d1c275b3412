"""Bucketed shapes (aortaiga.fitting._bucket): an eager fit pads its batch, point and
control-point counts, and must give exactly the fit of the exact shapes (which a traced call
computes), while different sizes in one bucket share one compilation."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from scipy.interpolate import make_lsq_spline

import aortaiga  # noqa: F401
from aortaiga.fitting import (
    FitOptions,
    OpenFitOptions,
    approximate_closed,
    approximate_open,
    interpolate_closed,
    interpolate_open,
)
from aortaiga.fitting import closed as closed_mod
from aortaiga.fitting import open as open_mod
from aortaiga.fitting._bucket import batch_bucket, bucket_size

FIELDS = ("control_points", "knots", "parameters", "residual_max", "residual_rms")


def _path(rng, m):
    """A noisy helix-like open path, LPS mm."""
    s = np.linspace(0.0, 1.0, m)
    x = np.stack([60 * np.cos(3 * s), 60 * np.sin(3 * s), 200 * s], axis=1)
    return x + rng.normal(0.0, 0.3, x.shape)


def _same(eager, traced, rtol=1e-12):
    """Equal to ``rtol`` of the geometry's size: the residuals are lengths of the same geometry
    as the control points (mm), so they are held to the same absolute bound; the knots and
    parameters (in [0, 1]) to ``rtol``."""
    size = max(1.0, float(np.abs(np.asarray(traced.control_points)).max()))
    for f in FIELDS:
        a, b = np.asarray(getattr(eager, f)), np.asarray(getattr(traced, f))
        assert a.shape == b.shape, f
        scale = size if f in ("control_points", "residual_max", "residual_rms") else max(1.0, np.abs(b).max())
        np.testing.assert_allclose(a, b, rtol=0, atol=rtol * scale, err_msg=f)


@given(n=st.integers(1, 5000))
def test_bucket_sizes(n):
    b = bucket_size(n)
    assert b >= n and b >= 8
    assert n < 8 or b <= 1.5 * n + 1e-9
    assert bucket_size(n, minimum=1) >= n
    bb = batch_bucket(n)
    assert bb == n if n <= 8 else (bb % 8 == 0 and n <= bb < n + 8)


@settings(max_examples=4, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), m=st.integers(20, 90), fix_ends=st.booleans(),
       smooth=st.booleans(), given_params=st.booleans())
@example(seed=1, m=87, fix_ends=False, smooth=True, given_params=False)  # 1.3e-12 of the path's size
def test_padded_open_least_squares_equals_exact_shapes(seed, m, fix_ends, smooth, given_params):
    rng = np.random.default_rng(seed)
    x = _path(rng, m)
    n = int(rng.integers(5, m // 2))
    prm = np.r_[0.0, np.sort(rng.uniform(0.01, 0.99, m - 2)), 1.0] if given_params else None
    w = rng.uniform(0.5, 2.0, m)
    kw = dict(parameters=prm, weights=w, smoothing=1e-3 if smooth else None)
    eager = approximate_open(x, n, 3, **kw, options=OpenFitOptions(fix_ends=fix_ends, bucket=True))
    traced = jax.jit(lambda pts: approximate_open(pts, n, 3, **kw,
                                                  options=OpenFitOptions(fix_ends=fix_ends)))(x)
    # Padding changes only the order of the sums in the normal equations, so the two solutions
    # differ by about cond * eps; the smoothing term raises the condition to ~1e4 (a few 1e-12
    # of the path's size were seen), the plain least squares stay well below 1e-12.
    _same(eager, traced, rtol=1e-11 if smooth else 1e-12)
    if not (fix_ends or smooth):  # and against scipy, an independent reference
        # scipy weights the residual, not its square
        ref = make_lsq_spline(np.asarray(eager.parameters), x, np.asarray(eager.knots), k=3, w=np.sqrt(w))
        np.testing.assert_allclose(eager.control_points, ref.c, rtol=0, atol=1e-9)


@settings(max_examples=3, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), m=st.integers(4, 70), b=st.integers(1, 5),
       parametrization=st.sampled_from(["uniform", "chord", "centripetal"]))
def test_padded_open_interpolation_equals_exact_shapes(seed, m, b, parametrization):
    rng = np.random.default_rng(seed)
    x = np.stack([_path(rng, m) for _ in range(b)])
    eager = interpolate_open(x, 3, parametrization, options=FitOptions(bucket=True))
    traced = jax.jit(lambda pts: interpolate_open(pts, 3, parametrization))(x)
    _same(eager, traced, rtol=1e-10)
    assert float(np.max(eager.residual_max)) < 1e-9


@pytest.mark.slow
@settings(max_examples=3, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), b=st.integers(1, 40))
def test_padded_closed_batches_equal_exact_shapes(seed, b):
    rng = np.random.default_rng(seed)
    th = np.linspace(0, 2 * np.pi, 20, endpoint=False)
    r = rng.uniform(8, 16, (b, 1))
    D = np.stack([r * np.cos(th), 0.8 * r * np.sin(th), np.zeros((b, 20))], axis=-1)
    D = D + rng.normal(0, 0.05, D.shape)
    _same(interpolate_closed(D, 3, "chord",
                             options=FitOptions(bucket=True)), jax.jit(lambda d: interpolate_closed(d,
                                                3, "chord"))(D), 1e-10)
    _same(approximate_closed(D, 12,
                             options=FitOptions(bucket=True)), jax.jit(lambda d: approximate_closed(d,
                                                12))(D))


def test_one_compilation_serves_a_bucket(monkeypatch):
    """Different point counts, control-point counts and batch sizes inside one bucket reuse one
    compiled fit (the point of bucketing: a new scan hits the persistent cache)."""
    from aortaiga import _exported

    monkeypatch.setattr(_exported, "_dir", None)  # count the jit's own compilations
    rng = np.random.default_rng(1)
    before = open_mod._approx_batch._cached._cache_size()
    # m in (96, 128] and n in (24, 32]: one bucket each (the helix is a fresh shape here)
    for m, n in ((100, 25), (113, 29), (127, 32)):
        approximate_open(_path(rng, m), n, 3, options=OpenFitOptions(fix_ends=False, bucket=True))
    assert open_mod._approx_batch._cached._cache_size() == before + 1
    before = closed_mod._interp_batch._cached._cache_size()
    th = np.linspace(0, 2 * np.pi, 17, endpoint=False)
    for b in (57, 60, 64):  # batch sizes in (56, 64]
        ring = np.stack([np.cos(th), np.sin(th), np.zeros(17)], -1) * 10.0
        interpolate_closed(np.broadcast_to(ring, (b, 17, 3)) + rng.normal(0, 0.01, (b, 17, 3)), 3,
                           options=FitOptions(bucket=True))
    assert closed_mod._interp_batch._cached._cache_size() == before + 1


def test_padding_does_not_hide_a_failed_fit():
    """Data that leave basis functions without weight still fail (the padding, weight 0 and
    fixed by identity rows, must not make a rank-deficient fit look full rank)."""
    from aortaiga.errors import FittingError

    rng = np.random.default_rng(2)
    x = _path(rng, 40)
    w = np.r_[np.ones(8), np.zeros(24), np.ones(8)]
    with pytest.raises(FittingError, match="solve failed"):
        approximate_open(x, 20, 3, weights=w, options=OpenFitOptions(fix_ends=False, bucket=True))


@pytest.mark.parametrize("b", [3, 9, 37, 70])
def test_coarse_batches_pad_to_a_power_of_two_inside_the_fit(b):
    # the same numbers as padding the batch by hand to a power of two (copies of the last
    # member) and fitting that: what the section regression did before it asked the fit
    assert [batch_bucket(n, coarse=True) for n in (1, 8, 9, 37, 64, 70)] == [8, 8, 16, 64, 64, 128]
    rng = np.random.default_rng(b)
    t = np.linspace(0.0, 2 * np.pi, 48, endpoint=False)
    radii = 10.0 + rng.normal(0.0, 0.3, (b, 48))
    stack = np.stack([radii * np.cos(t), 0.8 * radii * np.sin(t)], axis=-1)
    size = max(8, 1 << (b - 1).bit_length())
    by_hand = np.concatenate([stack, np.repeat(stack[-1:], size - b, axis=0)])
    ref = approximate_closed(by_hand, 12, options=FitOptions(bucket=True))
    fit = approximate_closed(stack, 12, options=FitOptions(bucket=True, coarse_batches=True))
    assert np.asarray(fit.control_points).shape[0] == b
    assert np.array_equal(np.asarray(fit.control_points), np.asarray(ref.control_points)[:b])
    assert np.array_equal(np.asarray(fit.knots), np.asarray(ref.knots)[:b])
