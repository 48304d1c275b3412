"""Host (NumPy) evaluation against scipy's BSpline / NdBSpline (an independent reference, on
homogeneous coordinates for NURBS), against the JAX path, and on exact conics."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.interpolate import BSpline, NdBSpline

import aortaiga  # noqa: F401
from aortaiga.errors import InputError, ShapeError
from aortaiga.splines import NURBS, derivatives, evaluate, torus_sector
from aortaiga.splines import knots as kn
from aortaiga.splines import design_matrix
from aortaiga.errors import KnotVectorError
from aortaiga.splines.host import HostSpline, derivatives_host, design_matrix_host, evaluate_host, host_spline

HYP = settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def random_open_knots(rng, n, p):
    vals = np.sort(rng.uniform(0.05, 0.95, n - p - 1))
    if vals.size >= 2 and p >= 2:
        vals[1] = vals[0]  # a double knot
    return kn.open_knot_vector(vals, p)


@HYP
@given(seed=st.integers(0, 2**31 - 1), p=st.integers(1, 4), q=st.integers(1, 4))
def test_surface_values_and_derivatives_match_scipy(seed, p, q):
    rng = np.random.default_rng(seed)
    nu, nv = p + 1 + int(rng.integers(0, 6)), q + 1 + int(rng.integers(0, 6))
    U, V = random_open_knots(rng, nu, p), random_open_knots(rng, nv, q)
    P = rng.normal(size=(nu, nv, 3)) * 50.0
    w = rng.uniform(0.5, 2.0, size=(nu, nv))
    s = NURBS((U, V), P, (p, q), weights=w)
    u, v = rng.uniform(0, 1, 200), rng.uniform(0, 1, 200)
    u[:3], v[:3] = [0.0, 1.0, U[p + 1]], [1.0, 0.0, V[q + 1]]  # ends and a knot
    H = np.concatenate([P * w[..., None], w[..., None]], axis=-1)
    ref = NdBSpline((U, V), H, (p, q))
    D = derivatives_host(s, u, v, order=1)
    A = np.stack([ref(np.stack([u, v], -1), nu=(a, b)) for a in (0, 1) for b in (0, 1)], 1).reshape(-1, 2, 2, 4)
    x = A[..., 0, 0, :3] / A[..., 0, 0, 3:]
    xu = (A[..., 1, 0, :3] - A[..., 1, 0, 3:] * x) / A[..., 0, 0, 3:]
    xv = (A[..., 0, 1, :3] - A[..., 0, 1, 3:] * x) / A[..., 0, 0, 3:]
    scale = np.abs(P).max()
    np.testing.assert_allclose(D[:, 0, 0], x, atol=1e-12 * scale)
    np.testing.assert_allclose(D[:, 1, 0], xu, atol=1e-10 * scale)
    np.testing.assert_allclose(D[:, 0, 1], xv, atol=1e-10 * scale)
    np.testing.assert_allclose(evaluate_host(s, u, v), x, atol=1e-12 * scale)


@HYP
@given(seed=st.integers(0, 2**31 - 1), p=st.integers(1, 5), order=st.integers(0, 3))
def test_curve_derivatives_match_scipy(seed, p, order):
    rng = np.random.default_rng(seed)
    n = p + 1 + int(rng.integers(0, 8))
    U = random_open_knots(rng, n, p)
    P = rng.normal(size=(n, 2)) * 10.0
    s = NURBS((U,), P, (p,))
    u = rng.uniform(-0.1, 1.1, 300)  # outside: the end pieces extrapolate, as scipy's
    D = derivatives_host(s, u, order=order)
    ref = BSpline(U, P, p, extrapolate=True)
    for k in range(order + 1):
        want = ref(u, nu=k) if k <= p else np.zeros((u.size, 2))
        np.testing.assert_allclose(D[:, k], want, atol=1e-9 * 10.0 ** k * max(1.0, np.abs(want).max()))


@HYP
@given(seed=st.integers(0, 2**31 - 1), p=st.integers(1, 3), q=st.integers(1, 3), r=st.integers(1, 3))
def test_volume_derivatives_match_scipy(seed, p, q, r):
    """The three-direction contraction against scipy's NdBSpline on the homogeneous net."""
    rng = np.random.default_rng(seed)
    ns = [d + 1 + int(rng.integers(0, 4)) for d in (p, q, r)]
    knots = [random_open_knots(rng, n, d) for n, d in zip(ns, (p, q, r))]
    P = rng.normal(size=(*ns, 3)) * 20.0
    w = rng.uniform(0.5, 2.0, size=ns)
    vol = NURBS(tuple(knots), P, (p, q, r), weights=w)
    x = rng.uniform(0, 1, (150, 3))
    D = host_spline(vol).derivatives(x[:, 0], x[:, 1], x[:, 2], order=1)
    ref = NdBSpline(tuple(knots), np.concatenate([P * w[..., None], w[..., None]], -1), (p, q, r))
    A = ref(x)
    pt = A[:, :3] / A[:, 3:]
    np.testing.assert_allclose(D[:, 0, 0, 0], pt, atol=1e-12 * np.abs(P).max())
    for axis, nu in enumerate([(1, 0, 0), (0, 1, 0), (0, 0, 1)]):
        Ad = ref(x, nu=nu)
        want = (Ad[:, :3] - Ad[:, 3:] * pt) / A[:, 3:]
        np.testing.assert_allclose(D[(slice(None),) + nu], want, atol=1e-10 * np.abs(P).max())


def test_host_spline_is_kept_and_equals_the_nurbs_path():
    """A HostSpline evaluates as its NURBS does; host_spline of one is itself; a periodic curve
    built from arrays (HostSpline.curve) equals scipy's periodic BSpline and is checked."""
    t = torus_sector(30.0, 8.0, 1.0, periodic=True)
    h = host_spline(t)
    assert host_spline(h) is h and h.pdim == 2 and h.dim == 3 and h.rational
    rng = np.random.default_rng(5)
    u, v = rng.uniform(0, 1, 50), rng.uniform(0, 1, 50)
    np.testing.assert_array_equal(h.derivatives(u, v, order=2), derivatives_host(t, u, v, order=2))
    np.testing.assert_array_equal(evaluate_host(h, u, v), evaluate_host(t, u, v))
    p, n = 3, 14
    U = kn.periodic_knot_vector(np.linspace(0.0, 1.0, n - p + 1), p)
    P = rng.normal(size=(n - p, 2)) * 10.0
    wrapped = np.concatenate([P, P[:p]])
    c = HostSpline.curve(U, wrapped, p, periodic=True)
    uu = rng.uniform(-2.0, 3.0, 200)  # any parameter, modulo the period
    ref = BSpline(U, wrapped, p, extrapolate="periodic")
    D = c.derivatives(uu, order=2)
    for k in range(3):
        np.testing.assert_allclose(D[:, k], ref(uu, nu=k), atol=1e-9 * 10.0 ** k)
    np.testing.assert_allclose(c.evaluate(uu), ref(uu), atol=1e-12 * 10.0)
    with pytest.raises(ShapeError, match="repeat"):
        HostSpline.curve(U, np.concatenate([P, P[:p] + 1.0]), p, periodic=True)
    with pytest.raises(KnotVectorError):
        HostSpline.curve(U[::-1], wrapped, p, periodic=True)
    with pytest.raises(ShapeError, match="control points"):
        HostSpline.curve(U, wrapped[:, 0], p)


def test_periodic_surface_equals_jax_path_and_wraps():
    """A periodic rational torus sector: host == JAX to round-off, wrapped parameters give the
    same points, and the exact surface stays on the torus."""
    t = torus_sector(40.0, 12.0, np.pi / 2, periodic=True)
    rng = np.random.default_rng(3)
    (u0, u1), (v0, v1) = t.domain
    u, v = rng.uniform(u0, u1, (7, 11)), rng.uniform(v0, v1, (7, 11))
    D = derivatives_host(t, u, v, order=2)
    J = np.asarray(derivatives(t, u, v, order=2))
    assert D.shape == J.shape == (7, 11, 3, 3, 3)
    np.testing.assert_allclose(D, J, rtol=0, atol=1e-11 * np.abs(J).max())
    np.testing.assert_allclose(evaluate_host(t, u + (u1 - u0), v), np.asarray(evaluate(t, u, v)), atol=1e-12)
    x = D[..., 0, 0, :]
    rho = np.hypot(x[..., 0], x[..., 1]) - 40.0
    np.testing.assert_allclose(np.hypot(rho, x[..., 2]), 12.0, atol=1e-12)


def test_large_input_is_blocked_consistently():
    t = torus_sector(30.0, 8.0, 1.0)
    (u0, u1), (v0, v1) = t.domain
    u = np.linspace(u0, u1, 70001)
    v = np.linspace(v0, v1, 70001)[::-1]
    np.testing.assert_allclose(evaluate_host(t, u, v), np.asarray(evaluate(t, u, v)), atol=1e-12)


def test_bad_input_is_refused():
    t = torus_sector(30.0, 8.0, 1.0)
    with pytest.raises(ShapeError, match="2 parameter arrays"):
        evaluate_host(t, np.zeros(3))
    with pytest.raises(ShapeError, match="broadcast"):
        evaluate_host(t, np.zeros(3), np.zeros(4))
    with pytest.raises(InputError, match="order"):
        derivatives_host(t, 0.1, 0.1, order=-1)
    with pytest.raises(InputError, match="NURBS"):
        evaluate_host("not a spline", 0.1)
    with pytest.raises(InputError, match="concrete"):
        jax.jit(lambda s: evaluate_host(s, 0.1, 0.1))(t)


@pytest.mark.slow
@HYP
@given(seed=st.integers(0, 2**31 - 1), p=st.integers(1, 4), periodic=st.booleans())
def test_design_matrix_host_matches_scipy_and_jax(seed, p, periodic):
    rng = np.random.default_rng(seed)
    if periodic:
        s = int(rng.integers(1, 7))
        bp = np.r_[0.0, np.sort(rng.uniform(0.05, 0.95, s - 1)), 1.0] if s > 1 else np.array([0.0, 1.0])
        U = kn.periodic_knot_vector(bp, p)
    else:
        U = random_open_knots(rng, p + 1 + int(rng.integers(0, 8)), p)
    u = rng.uniform(-0.5, 1.5, (5, 7))
    B = design_matrix_host(U, p, u, n_derivs=2, periodic=periodic)
    J = np.asarray(design_matrix(U, p, u, n_derivs=2, periodic=periodic))
    assert B.shape == J.shape
    np.testing.assert_allclose(B, J, rtol=0, atol=1e-12 * max(1.0, np.abs(J).max()))
    if not periodic:  # scipy, columns one at a time (extrapolating like ours)
        n = U.size - p - 1
        ref = np.stack([BSpline(U, np.eye(n)[i], p)(u, nu=1) for i in range(n)], -1)
        np.testing.assert_allclose(B[1], ref, rtol=0, atol=1e-10 * max(1.0, np.abs(ref).max()))
