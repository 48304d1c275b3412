"""Exact refinement (aortaiga.splines.refine) against independent references.

References: scipy.interpolate.BSpline.design_matrix on homogeneous coordinates (geometry),
scipy.interpolate.insert (FITPACK knot insertion, open and periodic: FITPACK's periodic splines
use the same wrapped-coefficient / unclamped-knot convention as aortaiga), The NURBS Book
Ex. 5.1.
"""

from __future__ import annotations

from fractions import Fraction

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.interpolate as si
from hypothesis import given, settings
from hypothesis import strategies as st

import aortaiga  # noqa: F401  (float64)
from aortaiga import errors
from aortaiga.splines import (
    NURBS,
    clamp,
    curve,
    elevate_degree,
    h_refine,
    insert_knot,
    insert_knots,
    open_knot_vector,
    periodic_knot_vector,
    refine,
    refinement_operator,
    refinement_plan,
    validate_knot_vector,
)

# --------------------------------------------------------------------------------------
# Independent reference evaluation and random splines (also used by the other test files)
# --------------------------------------------------------------------------------------


def scipy_eval(spline: NURBS, params) -> np.ndarray:
    """Points on a grid of parameters (one 1D array per direction) via scipy design matrices
    applied to the homogeneous control net. Shape ``(M_1, ..., M_d, dim)``."""
    w = np.asarray(spline.weights)[..., None]
    H = np.concatenate([np.asarray(spline.control_points) * w, w], axis=-1)
    for k in range(spline.pdim):
        D = si.BSpline.design_matrix(np.asarray(params[k]), np.asarray(spline.knots[k]),
                                     spline.degrees[k]).toarray()
        H = np.moveaxis(np.tensordot(D, np.moveaxis(H, k, 0), axes=1), 0, k)
    return H[..., :-1] / H[..., -1:]


def sample_params(spline: NURBS, rng, m: int = 13):
    """Random parameters in each domain (plus the left end; the right end for open ones)."""
    out = []
    for (lo, hi), per in zip(spline.domain, spline.periodic):
        x = np.sort(rng.uniform(lo, hi, m))
        x = np.concatenate([[lo], x] if per else [[lo], x, [hi]])
        out.append(x)
    return out


def random_knots(rng, p: int, periodic: bool, n_seg: int | None = None, clamped: bool = True):
    """Random knot vector of degree p with repeated knots (multiplicity <= p)."""
    n_seg = int(rng.integers(2, 5)) if n_seg is None else n_seg
    lo = float(rng.uniform(-2, 2))
    length = float(rng.uniform(0.5, 4))
    inner = np.sort(rng.uniform(lo, lo + length, n_seg - 1))
    mult = rng.integers(1, p + 1, inner.size) if p > 1 else np.ones(inner.size, int)
    inner = np.repeat(inner, mult)
    if periodic:
        return periodic_knot_vector(np.concatenate([[lo], inner, [lo + length]]), p)
    if clamped:
        return open_knot_vector(inner, p, lo, lo + length)
    # unclamped open: p+1 distinct knots on either side of the domain
    left = lo - np.cumsum(rng.uniform(0.2, 1, p))[::-1]
    right = lo + length + np.cumsum(rng.uniform(0.2, 1, p))
    return validate_knot_vector(np.concatenate([left, [lo], inner, [lo + length], right]), p)


def random_spline(rng, periodic, degrees=None, rational=True, dim=3, clamped=True) -> NURBS:
    """A random curve/surface/volume; periodic directions get a wrapped net."""
    d = len(periodic)
    if degrees is None:
        degrees = [int(rng.integers(1, 4)) for _ in range(d)]
    knots, uniq = [], []
    for p, per in zip(degrees, periodic):
        u = random_knots(rng, p, per, clamped=clamped)
        knots.append(u)
        n = u.size - p - 1
        uniq.append(n - p if per else n)
    P = rng.normal(scale=10.0, size=tuple(uniq) + (dim,))
    W = rng.uniform(0.5, 2.0, size=tuple(uniq))
    for k, (p, per) in enumerate(zip(degrees, periodic)):
        if per:
            idx = np.arange(uniq[k] + p) % uniq[k]
            P = np.take(P, idx, axis=k)
            W = np.take(W, idx, axis=k)
    return NURBS(tuple(knots), P, tuple(degrees), weights=W if rational else None, periodic=tuple(periodic))


def rel_err(a, b) -> float:
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b))) / max(1.0, np.max(np.abs(np.asarray(b)))))


def same_geometry(old: NURBS, new: NURBS, rng) -> float:
    assert new.domain == old.domain
    x = sample_params(old, rng)
    return rel_err(scipy_eval(new, x), scipy_eval(old, x))


# --------------------------------------------------------------------------------------
# Textbook and scipy references
# --------------------------------------------------------------------------------------


def test_nurbs_book_example_5_1():
    # P&T Ex. 5.1: U = {0,0,0,0,1,2,3,4,5,5,5,5}, p = 3, insert u = 5/2 (span k = 5):
    # Q_3 = 5/6 P_3 + 1/6 P_2, Q_4 = 1/2 P_4 + 1/2 P_3, Q_5 = 1/6 P_5 + 5/6 P_4.
    U = np.array([0, 0, 0, 0, 1, 2, 3, 4, 5, 5, 5, 5], dtype=float)
    new = np.sort(np.append(U, 2.5))
    T = refinement_operator(U, 3, new, 3)
    expected = np.zeros((9, 8))
    for i in range(3):
        expected[i, i] = 1
    for i in range(6, 9):
        expected[i, i - 1] = 1
    expected[3, [2, 3]] = [Fraction(1, 6), Fraction(5, 6)]
    expected[4, [3, 4]] = [0.5, 0.5]
    expected[5, [4, 5]] = [Fraction(5, 6), Fraction(1, 6)]
    np.testing.assert_allclose(T, expected, rtol=0, atol=1e-15)
    P = np.random.default_rng(0).normal(size=(8, 3))
    c = insert_knot(curve(U, P, 3), "u", 2.5)
    np.testing.assert_array_equal(np.asarray(c.knots[0]), new)
    np.testing.assert_allclose(np.asarray(c.control_points), expected @ P, rtol=0, atol=1e-14)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), periodic=st.booleans(), times=st.integers(1, 2))
def test_insertion_matches_scipy_insert(seed, periodic, times):
    rng = np.random.default_rng(seed)
    p = int(rng.integers(times, 4))
    # FITPACK's periodic insertion needs >= k interior knots on one side: use enough segments
    u = random_knots(rng, p, periodic, n_seg=2 * p + 3)
    c = curve(u, _wrapped_points(rng, u, p, periodic), p, periodic=periodic)
    lo, hi = c.domain[0]
    x = float(rng.uniform(lo, hi))
    r = insert_knot(c, "u", x, times=times)
    t_ref, c_ref, _ = si.insert(x, (u, np.asarray(c.control_points).T, p), m=times, per=int(periodic))
    # Knots of the domain must agree, and so must every coefficient whose knots agree. (Outside
    # [U[p], U[n]] FITPACK does not always insert the periodic images of x, so its outer knots
    # are not periodic and some end coefficients compensate; the aortaiga convention inserts
    # every image and keeps the whole vector periodic. Both represent the same geometry.)
    n = r.shape[0]
    mine_t = np.asarray(r.knots[0])
    np.testing.assert_allclose(mine_t[p : n + 1], t_ref[p : n + 1], rtol=0, atol=1e-13)
    validate_knot_vector(mine_t, p, n, periodic=periodic)
    same = np.array([np.allclose(mine_t[j : j + p + 2], t_ref[j : j + p + 2], rtol=0, atol=1e-13)
                     for j in range(n)])
    assert same.sum() >= n - 2 * p
    np.testing.assert_allclose(np.asarray(r.control_points)[same], np.asarray(c_ref).T[:n][same],
                               rtol=0, atol=1e-12)
    assert same_geometry(c, r, rng) < 1e-13


def _wrapped_points(rng, u, p, periodic):
    n = u.size - p - 1
    if not periodic:
        return rng.normal(size=(n, 2))
    Pu = rng.normal(size=(n - p, 2))
    return np.concatenate([Pu, Pu[:p]])


# --------------------------------------------------------------------------------------
# Geometry is unchanged (hypothesis; rational surfaces and volumes, open and periodic)
# --------------------------------------------------------------------------------------


@settings(max_examples=20, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    periodic=st.lists(st.booleans(), min_size=2, max_size=3),
    h=st.integers(1, 3),
    elevate=st.integers(0, 2),
    n_insert=st.integers(0, 3),
    order=st.sampled_from(["p", "k"]),
)
def test_refine_keeps_geometry(seed, periodic, h, elevate, n_insert, order):
    rng = np.random.default_rng(seed)
    s = random_spline(rng, tuple(periodic), degrees=[int(rng.integers(1, 4)) for _ in periodic])
    if len(periodic) == 3 and h * (1 + elevate) > 4:
        h = 1  # keep volumes small
    k = int(rng.integers(0, s.pdim))
    lo, hi = s.domain[k]
    ins = [()] * s.pdim
    ins[k] = list(rng.uniform(lo, hi, n_insert))
    elev = [0] * s.pdim
    elev[int(rng.integers(0, s.pdim))] = elevate
    r = refine(s, insert=ins, h=h, elevate=elev, order=order)
    assert same_geometry(s, r, rng) < 1e-12
    for kk in range(s.pdim):
        assert r.degrees[kk] == s.degrees[kk] + elev[kk]
        validate_knot_vector(np.asarray(r.knots[kk]), r.degrees[kk], r.shape[kk], periodic=s.periodic[kk])
        if s.periodic[kk]:
            q = r.degrees[kk]
            cp = np.asarray(r.control_points)
            head = np.take(cp, np.arange(q), axis=kk)
            tail = np.take(cp, np.arange(r.shape[kk] - q, r.shape[kk]), axis=kk)
            np.testing.assert_array_equal(head, tail)  # wrapped duplicates bit-identical
    assert bool(np.all(np.asarray(r.weights) > 0))


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), periodic=st.booleans())
def test_refine_curves_open_unclamped_and_periodic(seed, periodic):
    rng = np.random.default_rng(seed)
    s = random_spline(rng, (periodic,), clamped=False)
    r = refine(s, h=2, elevate=[1], order="k")
    assert same_geometry(s, r, rng) < 1e-12
    if not periodic:
        c = clamp(s, "u")
        u = np.asarray(c.knots[0])
        p = c.degrees[0]
        assert np.all(u[: p + 1] == u[p]) and np.all(u[-(p + 1):] == u[-1])
        assert same_geometry(s, c, rng) < 1e-12


def test_periodic_insertion_at_the_seam_and_repeated():
    rng = np.random.default_rng(3)
    s = random_spline(rng, (True, False), degrees=[3, 2])
    lo, hi = s.domain[0]
    for x in (lo, hi):  # U[n] is the same point as U[p]
        r = insert_knots(s, "u", [x, x])
        assert same_geometry(s, r, rng) < 1e-12
        assert r.shape[0] == s.shape[0] + 2
        u = np.asarray(r.knots[0])
        validate_knot_vector(u, 3, r.shape[0], periodic=True)
        assert np.count_nonzero(u[3 : r.shape[0]] == lo) + np.count_nonzero(u[3 : r.shape[0]] == hi) >= 2
    # every periodic image is inserted: the number of unique functions grows by one
    x = lo + 0.37 * (hi - lo)
    r = insert_knot(s, 0, x)
    assert r.shape[0] - 3 == s.shape[0] - 3 + 1
    assert np.count_nonzero(np.isclose(np.asarray(r.knots[0]), x)) == 1


def test_p_versus_k_refinement():
    U = open_knot_vector([0.5], 2)  # two quadratic elements, C^1 at 0.5
    P = np.random.default_rng(5).normal(size=(4, 3))
    c = curve(U, P, 2, weights=[1, 0.7, 1.3, 1])
    k = refine(c, h=2, elevate=[1], order="k")
    p = refine(c, h=2, elevate=[1], order="p")
    # k-refinement: new knots simple (C^2), old knot 0.5 keeps C^1 (multiplicity 2)
    np.testing.assert_array_equal(np.asarray(k.knots[0]), [0, 0, 0, 0, 0.25, 0.5, 0.5, 0.75, 1, 1, 1, 1])
    # p-refinement: every knot (new ones too) gains one copy: C^1 everywhere
    np.testing.assert_array_equal(np.asarray(p.knots[0]),
                                  [0, 0, 0, 0, 0.25, 0.25, 0.5, 0.5, 0.75, 0.75, 1, 1, 1, 1])
    assert k.shape == (8,) and p.shape == (10,)
    rng = np.random.default_rng(0)
    assert same_geometry(c, k, rng) < 1e-13 and same_geometry(c, p, rng) < 1e-13
    # elevation keeps the continuity at every old knot (A5.9)
    e = elevate_degree(c, "u", 2)
    np.testing.assert_array_equal(np.asarray(e.knots[0]), [0] * 5 + [0.5] * 3 + [1] * 5)
    h = h_refine(c, 3)
    assert h.shape == (4 + 4,)


def test_refinement_is_differentiable_and_linear():
    rng = np.random.default_rng(7)
    U = open_knot_vector([0.3, 0.6, 0.6], 3)
    P = jnp.asarray(rng.normal(size=(7, 3)))
    W = jnp.asarray(rng.uniform(0.5, 2, 7))
    base = curve(U, P, 3)

    plan = refinement_plan(base, h=2, elevate=[1])
    J = jax.jit(jax.jacfwd(lambda cp: plan.apply(cp)[0]))(P)  # (n_new, 3, 7, 3), jit-able plan
    r = refine(base, h=2, elevate=[1])
    T = refinement_operator(U, 3, np.asarray(r.knots[0]), 4)
    np.testing.assert_allclose(np.asarray(J[:, 0, :, 0]), T, rtol=0, atol=1e-15)
    assert np.all(T >= -1e-15)
    np.testing.assert_allclose(T.sum(axis=1), 1.0, rtol=0, atol=1e-14)

    # rational: gradient with respect to the weights against central differences
    def f(w):
        s = NURBS((U,), P, (3,), weights=w, rational=True)
        return jnp.sum(refine(s, insert=[[0.45]], elevate=[1]).control_points ** 2)

    g = jax.grad(f)(W)
    eps = 1e-6
    fd = np.array([(f(W.at[i].add(eps)) - f(W.at[i].add(-eps))) / (2 * eps) for i in range(7)])
    # the jitted plan (jnp) and the host path (NumPy) give the same refined spline
    s = NURBS((U,), P, (3,), weights=W, rational=True)
    plan = refinement_plan(s, insert=[[0.45]], elevate=[1])
    cp_j, w_j = jax.jit(plan.apply)(P, W)
    host = refine(s, insert=[[0.45]], elevate=[1])
    np.testing.assert_allclose(np.asarray(cp_j), np.asarray(host.control_points), rtol=0, atol=1e-13)
    np.testing.assert_allclose(np.asarray(w_j), np.asarray(host.weights), rtol=0, atol=1e-15)
    np.testing.assert_array_equal(np.asarray(plan(s).control_points), np.asarray(host.control_points))
    np.testing.assert_allclose(np.asarray(g), fd, rtol=1e-6, atol=1e-6)


def test_refinement_operator_checks_nesting():
    U = open_knot_vector([0.5], 2)
    with pytest.raises(errors.KnotVectorError, match="does not contain"):
        refinement_operator(U, 2, open_knot_vector([0.25], 2), 2)
    with pytest.raises(errors.KnotVectorError, match="does not contain"):
        refinement_operator(U, 2, open_knot_vector([0.5], 3), 3)  # 0.5 must gain a copy
    T = refinement_operator(U, 2, open_knot_vector([0.5, 0.5], 3), 3)
    assert T.shape == (6, 4)


def test_bad_refinement_requests():
    c = curve(open_knot_vector([0.5], 2), np.zeros((4, 3)), 2)
    with pytest.raises(errors.KnotVectorError, match="strictly inside"):
        insert_knot(c, "u", 1.0)
    with pytest.raises(errors.KnotVectorError, match="multiplicity"):
        insert_knots(c, "u", [0.5, 0.5])  # 0.5 would have multiplicity 3 > p
    with pytest.raises(errors.InputError, match="does not exist"):
        insert_knot(c, "v", 0.2)
    with pytest.raises(errors.InputError, match="lower"):
        elevate_degree(c, "u", -1)
    with pytest.raises(errors.InputError, match="order"):
        refine(c, h=2, order="x")
    with pytest.raises(errors.InputError, match="n >= 1"):
        refine(c, h=0)
    with pytest.raises(errors.KnotVectorError, match="finite"):
        insert_knot(c, "u", float("nan"))


def test_refinement_operator_to_a_differently_aligned_periodic_vector():
    # The exact periodic circle stores one copy of the seam knot before U[p]; the same closed
    # space built by periodic_knot_vector stores none. The operator between them (here with a
    # knot inserted too) must still reproduce the geometry.
    from aortaiga.splines import circle

    c = circle(2.0, center=(1, 0, 0), periodic=True)
    U = np.asarray(c.knots[0])
    new = periodic_knot_vector([0, 0, 0.25, 0.25, 0.4, 0.5, 0.5, 0.75, 0.75, 1], 2)
    assert new[1] < 0 and U[1] == 0  # different seam alignment
    T = refinement_operator(U, 2, new, 2, periodic=True)
    w = np.asarray(c.weights)
    H = T @ np.concatenate([np.asarray(c.control_points) * w[:, None], w[:, None]], axis=1)
    r = NURBS((new,), H[:, :3] / H[:, 3:], (2,), weights=H[:, 3], periodic=(True,))
    assert same_geometry(c, r, np.random.default_rng(1)) < 1e-14
