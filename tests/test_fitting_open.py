"""Open-curve (centerline) interpolation and least squares against scipy and The NURBS Book."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.interpolate import BSpline, make_interp_spline, make_lsq_spline

import aortaiga  # noqa: F401
from aortaiga.errors import FittingError
from aortaiga.fitting import (
    OpenFitOptions,
    approximate_open,
    approximation_knots,
    averaging_knots,
    interpolate_open,
)

M = 16


def _centerline(rng, m=M):
    s = np.sort(rng.uniform(0, 1, m))
    s = (s + np.linspace(0, 1, m)) / 2  # no near-duplicates
    return np.c_[60 * np.cos(2.5 * s), 40 * np.sin(2 * s), 150 * s] + rng.normal(0, 0.5, (m, 3))


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), parametrization=st.sampled_from(["uniform", "chord", "centripetal"]))
def test_interpolation_matches_scipy(seed, parametrization):
    pts = _centerline(np.random.default_rng(seed))
    fit = interpolate_open(pts, 3, parametrization)
    t = np.asarray(fit.parameters)
    U = np.asarray(fit.knots)
    # eq. 9.8 by hand
    inner = [np.mean(t[j:j + 3]) for j in range(1, M - 3)]
    np.testing.assert_allclose(U, np.r_[[0.0] * 4, inner, [1.0] * 4], rtol=0, atol=1e-15)
    ref = make_interp_spline(t, pts, k=3, t=U)
    np.testing.assert_allclose(fit.control_points, ref.c, rtol=0, atol=1e-9)
    assert float(fit.residual_max) < 1e-10
    np.testing.assert_allclose(BSpline(U, np.asarray(fit.control_points), 3)(t), pts, rtol=0, atol=1e-10)


def test_least_squares_matches_scipy_and_book_knots():
    rng = np.random.default_rng(3)
    pts = _centerline(rng, m=2 * M)
    n = 9
    fit = approximate_open(pts, n, 3, options=OpenFitOptions(fix_ends=False))
    t = np.asarray(fit.parameters)
    U = np.asarray(fit.knots)
    # eqs. 9.68-9.69 by hand (0-based: d = m / (n - p))
    d = len(t) / (n - 3)
    inner = []
    for j in range(1, n - 3):
        i = int(j * d)
        a = j * d - i
        inner.append((1 - a) * t[i - 1] + a * t[i])
    np.testing.assert_allclose(U, np.r_[[0.0] * 4, inner, [1.0] * 4], rtol=0, atol=1e-15)
    ref = make_lsq_spline(t, pts, U, k=3)
    np.testing.assert_allclose(fit.control_points, ref.c, rtol=0, atol=1e-9)
    # fixed ends: exact end points, interior satisfies its normal equations
    fixed = approximate_open(pts, n, 3)
    P = np.asarray(fixed.control_points)
    np.testing.assert_allclose(P[0], pts[0], atol=1e-12)
    np.testing.assert_allclose(P[-1], pts[-1], atol=1e-12)
    A = BSpline.design_matrix(t, U, 3).toarray()
    g = A[:, 1:-1].T @ (A @ P - pts)
    assert np.max(np.abs(g)) < 1e-9 * np.max(np.abs(A.T @ pts))
    assert float(fixed.distance_max) <= float(fixed.residual_max) + 1e-15


def test_batch_and_given_parameters():
    rng = np.random.default_rng(4)
    batch = np.stack([_centerline(rng) for _ in range(3)])
    fit = interpolate_open(batch, 3)
    assert fit.control_points.shape == (3, M, 3)
    for i in range(3):
        np.testing.assert_allclose(fit.control_points[i], interpolate_open(batch[i], 3).control_points,
                                   rtol=0, atol=1e-10)
    v = np.linspace(0, 1, M) ** 1.2
    g = interpolate_open(batch, 3, parameters=v)
    np.testing.assert_allclose(g.parameters[1], v, atol=0)
    np.testing.assert_allclose(g.knots[0], averaging_knots(v, 3), atol=0)
    assert approximation_knots(v, 6, 3).shape == (10,)


def test_bad_input():
    pts = _centerline(np.random.default_rng(5))
    with pytest.raises(FittingError, match="too few"):
        interpolate_open(pts[:3], 3)
    dup = pts.copy()
    dup[4] = dup[3]
    with pytest.raises(FittingError, match="duplicates"):
        interpolate_open(dup)
    nan = pts.copy()
    nan[0, 0] = np.inf
    with pytest.raises(FittingError, match="NaN"):
        approximate_open(nan, 6)
    with pytest.raises(FittingError, match="cannot determine"):
        approximate_open(pts, M + 1)
    with pytest.raises(FittingError, match="parameters"):
        interpolate_open(pts, 3, parameters=np.linspace(1, 0, M))
    # a straight centerline is fine for an open curve
    line = np.c_[np.linspace(0, 100, 8), np.zeros(8), np.zeros(8)]
    assert float(interpolate_open(line, 3).residual_max) < 1e-10


@pytest.mark.parametrize("order", [2, 3])
@pytest.mark.parametrize("bucket", [False, True])
def test_smoothing_energy_matches_scipy_normal_equations(order, bucket):
    """The energy lambda int |C^(k)|^2 against normal equations built independently: scipy's
    B-spline derivatives, integrated exactly by Gauss-Legendre (numpy) on every span."""
    rng = np.random.default_rng(11 + order)
    pts = _centerline(rng, m=2 * M)
    n, lam = 10, 3e-7 if order == 3 else 1e-4
    fit = approximate_open(pts, n, 3, smoothing=lam,
                           options=OpenFitOptions(fix_ends=False, smoothing_order=order,
                                                  bucket=bucket))
    t, U = np.asarray(fit.parameters), np.asarray(fit.knots)
    A = BSpline.design_matrix(t, U, 3).toarray()
    x, w = np.polynomial.legendre.leggauss(3)
    br = np.unique(U)
    q = ((br[:-1, None] + br[1:, None]) / 2 + (br[1:, None] - br[:-1, None]) / 2 * x).ravel()
    wq = ((br[1:, None] - br[:-1, None]) / 2 * w).ravel()
    Bk = np.stack([BSpline(U, np.eye(n)[j], 3)(q, nu=order) for j in range(n)], axis=1)
    m = len(t)
    K = A.T @ A / m + lam * Bk.T @ (wq[:, None] * Bk)
    ref = np.linalg.solve(K, A.T @ pts / m)
    np.testing.assert_allclose(fit.control_points, ref, rtol=0, atol=1e-8 * np.abs(ref).max())


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 10_000), st.floats(1e-6, 1e-2))
def test_third_derivative_energy_leaves_quadratics_unbiased(seed, lam):
    """C''' of a quadratic is 0: whatever lambda, order 3 returns the quadratic (order 2 would
    flatten it); a cubic's fit moves towards lower jerk as lambda grows."""
    rng = np.random.default_rng(seed)
    t = np.sort(np.r_[0.0, rng.uniform(0, 1, 30), 1.0])
    coef = rng.normal(scale=20.0, size=(3, 3))
    pts = coef[0] + t[:, None] * coef[1] + t[:, None] ** 2 * coef[2]
    fit = approximate_open(pts, 8, 3, parameters=t, smoothing=lam,
                           options=OpenFitOptions(fix_ends=False, smoothing_order=3))
    ref = BSpline(np.asarray(fit.knots), np.asarray(fit.control_points), 3)(t)
    np.testing.assert_allclose(ref, pts, rtol=0, atol=1e-8 * (1 + np.abs(pts).max()))
    bent = approximate_open(pts, 8, 3, parameters=t, smoothing=lam,
                            options=OpenFitOptions(fix_ends=False, smoothing_order=2))
    assert float(bent.residual_max) > float(fit.residual_max)


def test_smoothing_order_checked():
    pts = _centerline(np.random.default_rng(6))
    with pytest.raises(FittingError, match="smoothing_order"):
        approximate_open(pts, 6, 3, smoothing=1.0, options=OpenFitOptions(smoothing_order=4))
    with pytest.raises(FittingError, match="smoothing_order"):
        approximate_open(pts, 6, 3, smoothing=1.0, options=OpenFitOptions(smoothing_order=0))
