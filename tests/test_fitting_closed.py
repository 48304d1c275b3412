"""Closed (periodic) interpolation and least squares: against scipy, analytic shapes, the
normal equations, invariances, gradients and bad input."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
import pytest
from hypothesis import given, settings, strategies as st
from scipy.interpolate import BSpline, make_interp_spline

import aortaiga  # noqa: F401
from aortaiga.errors import FittingError
from aortaiga.fitting import FitOptions, approximate_closed, closed_lsq_system, interpolate_closed
from aortaiga.splines.basis import design_matrix
from aortaiga.splines.knots import uniform_periodic_knot_vector

M = 15  # one shape for the property tests, so they share compilations


def _section(rng, m=M, dim=3, noise=1.0):
    """A star-shaped closed section (mm) with uneven angular spacing."""
    th = np.sort(rng.uniform(0, 2 * np.pi, m))
    th += np.linspace(0, 0.5, m)  # keep neighbours apart
    th = np.sort(np.mod(th, 2 * np.pi))
    r = 14 + rng.uniform(-3, 3) + noise * rng.uniform(-1, 1, m)
    pts = np.c_[r * np.cos(th), 0.8 * r * np.sin(th)]
    if dim == 3:
        pts = np.c_[pts, rng.normal(0, 1, m)]
    return pts


def _eval(fit, u, derivative=0):
    """Curve points of a closed fit with the periodic design matrix (independent of the fit)."""
    n = fit.control_points.shape[-2] - fit.degree
    B = design_matrix(fit.knots, fit.degree, u, n_derivs=derivative, periodic=True)
    B = B if derivative == 0 else B[derivative]
    return np.asarray(B @ fit.control_points[:n])


@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), parametrization=st.sampled_from(["uniform", "chord"]))
def test_interpolation_matches_scipy_periodic_cubic(seed, parametrization):
    pts = _section(np.random.default_rng(seed))
    fit = interpolate_closed(pts, 3, parametrization)
    t = np.asarray(fit.parameters)
    ref = make_interp_spline(np.r_[t, M], np.r_[pts, pts[:1]], k=3, bc_type="periodic")
    s = np.linspace(0, M, 397)
    assert np.max(np.abs(_eval(fit, s) - ref(s))) < 1e-10
    assert float(fit.residual_max) < 1e-10
    assert np.max(np.linalg.norm(_eval(fit, t) - pts, axis=-1)) < 1e-10


@pytest.mark.parametrize("degree", [2, 5])
@pytest.mark.parametrize("parametrization", ["uniform", "chord"])
def test_interpolation_matches_scipy_any_degree(degree, parametrization):
    pts = _section(np.random.default_rng(degree), m=M)
    fit = interpolate_closed(pts, degree, parametrization)
    t = np.asarray(fit.parameters)
    ref = make_interp_spline(np.r_[t, M], np.r_[pts, pts[:1]], k=degree, bc_type="periodic")
    s = np.linspace(0, M, 301)
    assert np.max(np.abs(_eval(fit, s) - ref(s))) < 1e-10
    assert float(fit.residual_max) < 1e-10


def test_reference_formulation_uniform_cubic():
    """n + 1 points with D_0 = D_n, knots t_i = i - 3, P_{n+i} = P_i, C(k) = D_k, C^2 seam."""
    rng = np.random.default_rng(7)
    pts = _section(rng, m=20)
    closed = np.r_[pts, pts[:1]]  # the reference's D_0 .. D_n with D_n = D_0
    fit = interpolate_closed(closed, 3, "uniform")
    n = 20
    np.testing.assert_array_equal(np.asarray(fit.knots), np.arange(-3, n + 4, dtype=float))
    np.testing.assert_array_equal(np.asarray(fit.knots), uniform_periodic_knot_vector(n, 3))
    P = np.asarray(fit.control_points)
    assert P.shape == (n + 3, 3)
    np.testing.assert_array_equal(P[n:], P[:3])
    assert np.max(np.abs(_eval(fit, np.arange(n)) - pts)) < 1e-10
    # same as giving each point once
    fit1 = interpolate_closed(pts, 3, "uniform")
    np.testing.assert_allclose(fit1.control_points, fit.control_points, rtol=0, atol=1e-12)


@pytest.mark.parametrize("degree", [2, 3])
def test_seam_is_c_p_minus_1(degree):
    pts = _section(np.random.default_rng(3), m=M)
    fit = interpolate_closed(pts, degree, "chord")
    U = np.asarray(fit.knots)
    P = np.asarray(fit.control_points)
    T = float(U[P.shape[0]] - U[degree])
    lo = float(U[degree])
    for d in range(degree):  # right limit at the seam start vs left limit at its end
        right = BSpline(U, P, degree)(lo, nu=d)
        left = BSpline(U, P, degree)(lo + T - 1e-13, nu=d)
        scale = max(1.0, np.max(np.abs(right)))
        assert np.max(np.abs(right - left)) < 1e-8 * scale, d


def test_fitting_samples_of_a_periodic_spline_returns_it():
    rng = np.random.default_rng(11)
    n, p = M, 3
    P = rng.normal(0, 10, (n, 3))
    U = uniform_periodic_knot_vector(n, p)
    spl = BSpline(U, np.r_[P, P[:p]], p)
    # interpolation at the knots (the reference's parameters)
    fit = interpolate_closed(spl(np.arange(n)), p, "uniform")
    np.testing.assert_allclose(fit.control_points[:n], P, rtol=0, atol=1e-10)
    # least squares from 3n samples at uniform parameters
    m = 2 * n
    fit = approximate_closed(spl(np.arange(m) * n / m), n, p, parametrization="uniform")
    np.testing.assert_allclose(fit.control_points[:n], P, rtol=0, atol=1e-10)
    assert float(fit.residual_max) < 1e-10


def test_circle_and_ellipse_like_the_reference():
    th = np.arange(20) * np.pi / 10  # 20 points every 18 degrees
    s = np.linspace(0, 20, 4001)
    circle = np.c_[15 * np.cos(th), 15 * np.sin(th), np.zeros(20)]
    for par in ("uniform", "chord", "centripetal"):
        C = _eval(interpolate_closed(circle, 3, par), s)
        assert np.max(np.abs(C[:, 2])) < 1e-12
        assert np.max(np.abs(np.linalg.norm(C, axis=-1) - 15.0)) < 1e-3
    a, b = 15.0, 12.0  # ellipse 30 x 24 mm
    ellipse = np.c_[a * np.cos(th), b * np.sin(th), np.zeros(20)]
    for par in ("uniform", "chord", "centripetal"):
        C = _eval(interpolate_closed(ellipse, 3, par), s)
        # distance to the ellipse by dense nearest point
        ref = np.linspace(0, 2 * np.pi, 200001)
        E = np.c_[a * np.cos(ref), b * np.sin(ref)]
        from scipy.spatial import cKDTree

        assert np.max(cKDTree(E).query(C[:, :2])[0]) < 2e-3, par


def test_independent_of_first_point_and_rigid_motion():
    rng = np.random.default_rng(5)
    pts = _section(rng, m=M)
    for par in ("uniform", "chord", "centripetal"):
        fit = interpolate_closed(pts, 3, par)
        for k in (1, 6):
            shifted = interpolate_closed(np.roll(pts, -k, axis=0), 3, par)
            np.testing.assert_allclose(
                np.roll(np.asarray(fit.control_points[:M]), -k, axis=0),
                shifted.control_points[:M], rtol=0, atol=1e-10)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    shift = np.array([100.0, -50.0, 20.0])
    for par in ("uniform", "chord"):
        a = interpolate_closed(pts, 3, par)
        b = interpolate_closed(pts @ q.T + shift, 3, par)
        np.testing.assert_allclose(np.asarray(a.control_points) @ q.T + shift, b.control_points,
                                   rtol=0, atol=1e-10)
        la = approximate_closed(pts, 8, parametrization=par, smoothing=1e-6)
        lb = approximate_closed(pts @ q.T + shift, 8, parametrization=par, smoothing=1e-6)
        np.testing.assert_allclose(np.asarray(la.control_points) @ q.T + shift,
                                   lb.control_points, rtol=0, atol=1e-10)


def _scipy_periodic_design(U, p, n, t):
    """Independent periodic collocation matrix: scipy's design matrix with the last p columns
    folded onto the first p."""
    B = BSpline.design_matrix(np.mod(t, n), U, p).toarray()
    B[:, :p] += B[:, n:]
    return B[:, :n]


@pytest.mark.parametrize("smoothing", [None, 1e-5])
def test_least_squares_normal_equations(smoothing):
    rng = np.random.default_rng(2)
    pts = _section(rng, m=2 * M)
    n = 12
    fit = approximate_closed(pts, n, smoothing=smoothing)
    P = np.asarray(fit.control_points[:n])
    Mat, R, A = closed_lsq_system(jnp.asarray(pts), jnp.ones(2 * M), fit.parameters, fit.knots, 3,
                                  None if smoothing is None else jnp.asarray(smoothing), n)
    Mat, R = np.asarray(Mat), np.asarray(R)
    grad = Mat.T @ (Mat @ P - R)
    assert np.max(np.abs(grad)) < 1e-11 * np.max(np.abs(Mat.T @ R))
    # the data part against scipy's (independent) design matrix
    A_ref = _scipy_periodic_design(np.asarray(fit.knots), 3, n, np.asarray(fit.parameters))
    np.testing.assert_allclose(np.asarray(A), A_ref, rtol=0, atol=1e-13)
    if smoothing is None:
        X = np.linalg.lstsq(A_ref, pts, rcond=None)[0]
        np.testing.assert_allclose(P, X, rtol=0, atol=1e-10)
        r = np.linalg.norm(A_ref @ X - pts, axis=-1)
        assert abs(float(fit.residual_max) - r.max()) < 1e-12
        assert abs(float(fit.residual_rms) - np.sqrt(np.mean(r**2))) < 1e-12
    assert float(fit.distance_max) <= float(fit.residual_max) + 1e-15
    assert float(fit.distance_rms) <= float(fit.residual_rms) + 1e-15


def test_smoothing_lowers_bending_energy():
    pts = _section(np.random.default_rng(9), m=2 * M, noise=2.0)
    rough = approximate_closed(pts, 12)
    smooth = approximate_closed(pts, 12, smoothing=1e-4)
    s = np.linspace(0, 12, 801)
    e_rough = np.mean(np.sum(_eval(rough, s, 2) ** 2, axis=-1))
    e_smooth = np.mean(np.sum(_eval(smooth, s, 2) ** 2, axis=-1))
    assert e_smooth < 0.5 * e_rough
    assert float(smooth.residual_rms) > float(rough.residual_rms)


def test_optimistix_solvers_agree_with_direct_solve():
    pts = _section(np.random.default_rng(4), m=M)
    direct = approximate_closed(pts, 8, smoothing=1e-6)
    qr = approximate_closed(pts, 8, smoothing=1e-6, options=FitOptions(linear_solver=lx.QR()))
    gn = approximate_closed(pts, 8, smoothing=1e-6,
                            options=FitOptions(solver=optx.GaussNewton(rtol=1e-10, atol=1e-10)))
    lm = approximate_closed(pts, 8, smoothing=1e-6,
                            options=FitOptions(solver=optx.LevenbergMarquardt(rtol=1e-10, atol=1e-10)))
    for other in (qr, gn, lm):
        np.testing.assert_allclose(other.control_points, direct.control_points, rtol=0, atol=1e-8)
    assert int(gn.num_steps) >= 1 and int(direct.num_steps) == 0


def test_batches_equal_and_ragged():
    rng = np.random.default_rng(8)
    batch = np.stack([_section(rng, m=M) for _ in range(4)])
    fit = interpolate_closed(batch, 3, "chord")
    assert fit.control_points.shape == (4, M + 3, 3) and fit.residual_max.shape == (4,)
    for i in range(4):
        one = interpolate_closed(batch[i], 3, "chord")
        np.testing.assert_allclose(fit.control_points[i], one.control_points, rtol=0, atol=1e-12)
        assert fit.curve(i).shape == (M + 3,)
    # sections with different point counts: padded + masked, one call
    ragged = [_section(rng, m=m) for m in (13, 17, 22)]
    rfit = approximate_closed(ragged, 10)
    assert rfit.control_points.shape == (3, 13, 3)
    for i, sec in enumerate(ragged):
        one = approximate_closed(sec, 10)
        np.testing.assert_allclose(rfit.control_points[i], one.control_points, rtol=0, atol=1e-10)
        np.testing.assert_allclose(rfit.residual_max[i], one.residual_max, rtol=0, atol=1e-12)
        np.testing.assert_allclose(rfit.parameters[i, : len(sec)], one.parameters, rtol=0, atol=1e-12)


def _fd_check(loss, x, idx, h=1e-6, rtol=1e-5):
    g = np.asarray(jax.grad(loss)(jnp.asarray(x)))
    for i in idx:
        e = np.zeros_like(x)
        e[i] = h
        fd = (loss(jnp.asarray(x + e)) - loss(jnp.asarray(x - e))) / (2 * h)
        assert abs(g[i] - fd) <= rtol * max(1.0, abs(fd)), (i, g[i], fd)


@pytest.mark.slow
def test_gradients_through_the_solves_match_finite_differences():
    pts = _section(np.random.default_rng(6), m=M)
    s = jnp.linspace(0.0, 1.0, 37)
    idx = [(0, 0), (3, 1), (7, 2), (14, 0)]

    def loss_interp(x):  # chord parameters: knots depend on the points too
        f = interpolate_closed(x, 3, "chord")
        C = design_matrix(f.knots, 3, s * M, periodic=True) @ f.control_points[:M]
        return jnp.sum(C**2) / 1e3

    def loss_lsq(x):
        f = approximate_closed(x, 8, smoothing=1e-5)
        C = design_matrix(f.knots, 3, s * 8, periodic=True) @ f.control_points[:8]
        return jnp.sum(jnp.sin(C / 7.0))

    def loss_gn(x):  # optimistix Gauss-Newton with the implicit adjoint
        f = approximate_closed(x, 8,
                               options=FitOptions(solver=optx.GaussNewton(rtol=1e-10, atol=1e-10)))
        return jnp.sum(f.control_points**2) / 1e3

    _fd_check(loss_interp, pts, idx)
    _fd_check(loss_lsq, pts, idx)
    _fd_check(loss_gn, pts, idx)


def test_bad_input_raises_typed_errors():
    pts = _section(np.random.default_rng(1), m=M)
    with pytest.raises(FittingError, match="too few"):
        interpolate_closed(pts[:3], 3)
    dup = pts.copy()
    dup[5] = dup[4]
    with pytest.raises(FittingError, match="duplicates"):
        interpolate_closed(dup)
    nan = pts.copy()
    nan[2, 1] = np.nan
    with pytest.raises(FittingError, match="NaN"):
        approximate_closed(nan, 8)
    line = np.c_[np.linspace(0, 10, 12), 2 * np.linspace(0, 10, 12), np.zeros(12)]
    with pytest.raises(FittingError, match="collinear"):
        interpolate_closed(line)
    almost = np.r_[pts, pts[:1] + 1e-3]
    with pytest.raises(FittingError, match="ambiguous|almost"):
        interpolate_closed(almost)
    with pytest.raises(FittingError, match="repeated_first=True"):
        interpolate_closed(pts, repeated_first=True)
    with pytest.raises(FittingError):
        approximate_closed(pts, 2)  # fewer control points than degree + 1
    with pytest.raises(FittingError, match="cannot determine"):
        approximate_closed(pts, 20)
    with pytest.raises(FittingError, match="parametrization"):
        interpolate_closed(pts, 3, "arclength")
    with pytest.raises(FittingError, match="smoothing"):
        approximate_closed(pts, 8, smoothing=-1.0)
    # a gap that leaves knot spans without data and no smoothing: singular, reported
    gap = np.c_[15 * np.cos(np.linspace(0, 0.6, 14)), 15 * np.sin(np.linspace(0, 0.6, 14))]
    gap = np.r_[gap, [[-15.0, 0.0]]]
    with pytest.raises(FittingError, match="without points"):
        approximate_closed(gap, 12, parametrization="chord")
    assert np.isfinite(float(approximate_closed(gap, 12, smoothing=1e-6).residual_max))
