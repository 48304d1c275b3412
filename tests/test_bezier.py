"""Bézier extraction (aortaiga.splines.bezier): Borden et al. (2011)'s printed operators, and
C^e·B against scipy's direct B-spline evaluation on random open and periodic knot vectors."""

from __future__ import annotations

from fractions import Fraction as F
from math import comb

import jax
import numpy as np
import pytest
import scipy.interpolate as si
from hypothesis import given, settings
from hypothesis import strategies as st
from test_refine import random_knots, random_spline, scipy_eval

import aortaiga  # noqa: F401
from aortaiga import errors
from aortaiga.splines import bernstein, bezier_extraction, element_basis
from aortaiga.splines.bezier import extraction_operators, tensor_bernstein

# Borden, Scott, Evans & Hughes (2011), p = 3, Ξ = {0,0,0,0,1,2,3,4,4,4,4}: the four printed
# element extraction operators.
BORDEN = [
    [[1, 0, 0, 0], [0, 1, F(1, 2), F(1, 4)], [0, 0, F(1, 2), F(7, 12)], [0, 0, 0, F(1, 6)]],
    [[F(1, 4), 0, 0, 0], [F(7, 12), F(2, 3), F(1, 3), F(1, 6)], [F(1, 6), F(1, 3), F(2, 3), F(2, 3)], [0, 0, 0, F(1, 6)]],
    [[F(1, 6), 0, 0, 0], [F(2, 3), F(2, 3), F(1, 3), F(1, 6)], [F(1, 6), F(1, 3), F(2, 3), F(7, 12)], [0, 0, 0, F(1, 4)]],
    [[F(1, 6), 0, 0, 0], [F(7, 12), F(1, 2), 0, 0], [F(1, 4), F(1, 2), 1, 0], [0, 0, 0, 1]],
]


@pytest.mark.parametrize("method", ["borden", "blossom"])
def test_borden_2011_printed_operators(method):
    ops, ien, bounds = extraction_operators([0, 0, 0, 0, 1, 2, 3, 4, 4, 4, 4], 3, method=method)
    np.testing.assert_allclose(ops, np.array(BORDEN, dtype=float), rtol=0, atol=1e-15)
    np.testing.assert_array_equal(ien, [[0, 1, 2, 3], [1, 2, 3, 4], [2, 3, 4, 5], [3, 4, 5, 6]])
    np.testing.assert_array_equal(bounds, [[0, 1], [1, 2], [2, 3], [3, 4]])


def _bernstein_np(p, xi):
    return np.stack([comb(p, b) * xi**b * (1 - xi) ** (p - b) for b in range(p + 1)], axis=-1)


def _global_basis_from_extraction(u, p, periodic, x, method="auto"):
    """Global (unique) basis at x assembled from C^e B and the IEN."""
    ops, ien, bounds = extraction_operators(u, p, periodic, method)
    n_unique = ien.max() + 1
    out = np.zeros((x.size, n_unique))
    e = np.clip(np.searchsorted(bounds[:, 0], x, side="right") - 1, 0, len(bounds) - 1)
    xi = (x - bounds[e, 0]) / (bounds[e, 1] - bounds[e, 0])
    B = _bernstein_np(p, xi)
    N = np.einsum("mab,mb->ma", ops[e], B)
    np.add.at(out, (np.repeat(np.arange(x.size), p + 1), ien[e].ravel()), N.ravel())
    return out


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), periodic=st.booleans(), p=st.integers(1, 5), clamped=st.booleans())
def test_extraction_reproduces_scipy_basis(seed, periodic, p, clamped):
    rng = np.random.default_rng(seed)
    u = random_knots(rng, p, periodic, n_seg=int(rng.integers(1, 7)), clamped=clamped)
    n = u.size - p - 1
    lo, hi = u[p], u[n]
    x = np.concatenate([[lo], rng.uniform(lo, hi, 60), [] if periodic else [hi]])
    D = si.BSpline.design_matrix(x, u, p).toarray()
    if periodic:  # stored function i and i + (n - p) are one function
        D = _fold(D, n - p)
    N = _global_basis_from_extraction(u, p, periodic, x)
    np.testing.assert_allclose(N, D, rtol=0, atol=1e-13)
    if not periodic and clamped:  # Algorithm 1 and the blossom construction agree
        a = extraction_operators(u, p, method="borden")[0]
        b = extraction_operators(u, p, method="blossom")[0]
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-13)


def _fold(D, m):
    out = np.zeros((D.shape[0], m))
    for i in range(D.shape[1]):
        out[:, i % m] += D[:, i]
    return out


def test_bernstein_against_scipy_bpoly():
    xi = np.linspace(0, 1, 17)
    for p in range(6):
        vals = np.asarray(bernstein(p, xi, order=3))
        for b in range(p + 1):
            c = np.zeros((p + 1, 1))
            c[b] = 1.0
            bp = si.BPoly(c, [0.0, 1.0])
            for r in range(4):
                np.testing.assert_allclose(vals[r, :, b], bp.derivative(r)(xi) if r else bp(xi),
                                           rtol=0, atol=1e-12 * 10**r)
    # partition of unity, non-negativity
    B = np.asarray(bernstein(4, xi))[0]
    np.testing.assert_allclose(B.sum(axis=1), 1.0, rtol=0, atol=1e-15)
    assert np.all(B >= 0)


@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), periodic=st.lists(st.booleans(), min_size=2, max_size=3))
def test_tensor_extraction_reproduces_rational_geometry(seed, periodic):
    rng = np.random.default_rng(seed)
    s = random_spline(rng, tuple(periodic), degrees=[int(rng.integers(1, 4)) for _ in periodic])
    ext = bezier_extraction(s)
    d = s.pdim
    E = ext.ien.shape[0]
    assert E == int(np.prod(ext.n_elements))
    n_unique = [n - p if per else n for n, p, per in zip(s.shape, s.degrees, s.periodic)]
    assert ext.control_points.shape == (int(np.prod(n_unique)), 3)
    assert ext.ien.shape[1] == ext.n_local == int(np.prod([p + 1 for p in s.degrees]))
    assert ext.ien.min() == 0 and ext.ien.max() == ext.control_points.shape[0] - 1
    scale = max(1.0, float(np.max(np.abs(np.asarray(s.control_points)))))
    for e in rng.choice(E, size=min(E, 6), replace=False):
        b = ext.param_bounds[e]
        x = b[:, 0] + rng.uniform(0.02, 0.98, (5, d)) * (b[:, 1] - b[:, 0])
        R, dR = element_basis(ext, int(e), x)
        R, dR = np.asarray(R), np.asarray(dR)
        np.testing.assert_allclose(R.sum(axis=1), 1.0, rtol=0, atol=1e-13)
        np.testing.assert_allclose(dR.sum(axis=1), 0.0, rtol=0, atol=1e-11)
        pts = R @ np.asarray(ext.control_points)[ext.ien[e]]
        ref = np.stack([scipy_eval(s, [[xi] for xi in row]).reshape(3) for row in x])
        assert np.max(np.abs(pts - ref)) / scale < 1e-13
        # parametric derivatives of the geometry against central differences of the reference
        h = 1e-6 * (b[:, 1] - b[:, 0])
        for k in range(d):
            xp, xm = x.copy(), x.copy()
            xp[:, k] += h[k]
            xm[:, k] -= h[k]
            fd = np.stack([(scipy_eval(s, [[v] for v in a]) - scipy_eval(s, [[v] for v in c])).reshape(3)
                           for a, c in zip(xp, xm)]) / (2 * h[k])
            np.testing.assert_allclose(dR[:, :, k] @ np.asarray(ext.control_points)[ext.ien[e]], fd,
                                       rtol=1e-5, atol=1e-5 * scale)


def test_periodic_ien_wraps_and_counts():
    rng = np.random.default_rng(2)
    s = random_spline(rng, (True, False), degrees=[3, 2])
    ext = bezier_extraction(s)
    m = s.shape[0] - 3
    assert ext.n_functions == (m, s.shape[1])
    # the last u-element uses the first unique functions again (wrapped)
    ops_u, ien_u, _ = extraction_operators(np.asarray(s.knots[0]), 3, True)
    assert set(ien_u[-1]) & {0, 1, 2}
    assert ien_u.max() == m - 1


def test_tensor_bernstein_order_is_u_fastest():
    xi = np.array([[0.3, 0.8]])
    B, dB = tensor_bernstein((1, 2), xi)
    bu = np.array([0.7, 0.3])
    bv = np.array([0.2**2, 2 * 0.2 * 0.8, 0.8**2])
    np.testing.assert_allclose(np.asarray(B)[0], np.kron(bv, bu), rtol=0, atol=1e-15)
    Jac = jax.jit(jax.jacfwd(lambda z: tensor_bernstein((1, 2), z)[0]))(xi)  # traced path
    np.testing.assert_allclose(np.asarray(dB)[0], np.asarray(Jac)[0, :, 0, :], rtol=0, atol=1e-14)


def test_bad_method():
    with pytest.raises(errors.InputError, match="clamped"):
        extraction_operators(random_knots(np.random.default_rng(0), 2, True), 2, True, method="borden")
    with pytest.raises(errors.InputError, match="method"):
        extraction_operators([0, 0, 1, 1], 1, method="x")
