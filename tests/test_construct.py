"""Exact constructors (aortaiga.splines.construct): known answers evaluated with scipy."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_refine import scipy_eval

import aortaiga  # noqa: F401
from aortaiga import errors
from aortaiga.splines import (
    circle,
    circular_arc,
    cylinder,
    ellipse,
    refine,
    scordelis_lo_roof,
    torus_sector,
    validate_knot_vector,
)
from aortaiga.splines.construct import orthonormal_frame

vec = st.tuples(*[st.floats(-100, 100, allow_nan=False)] * 3)
direction = vec.filter(lambda v: np.linalg.norm(v) > 1e-3)


def _radius_error(c, center, r, x):
    """max | |P - c| - r | relative to the size of the numbers involved, max(r, |c|)."""
    P = scipy_eval(c, [x])
    scale = max(r, float(np.max(np.abs(center))))
    return np.max(np.abs(np.linalg.norm(P - center, axis=-1) - r)) / scale, P


@settings(max_examples=12, deadline=None)
@given(r=st.floats(1e-3, 1e3), center=st.one_of(st.just((0.0, 0.0, 0.0)), vec), normal=direction,
       periodic=st.booleans())
def test_circle_is_exact_and_stays_exact_after_refinement(r, center, normal, periodic):
    center = np.asarray(center)
    c = circle(r, center, normal, periodic=periodic)
    x = np.linspace(0, 1, 401)[:-1]  # the periodic right end is the left end
    err, P = _radius_error(c, center, r, x)
    assert err < 1e-14
    n = np.asarray(normal) / np.linalg.norm(normal)
    assert np.max(np.abs((P - center) @ n)) < 1e-14 * max(r, np.max(np.abs(center)))
    for kw in (dict(h=3), dict(elevate=[2]), dict(insert=[[0.1, 0.3, 0.3]], elevate=[1], order="p"),
               dict(h=2, elevate=[1], order="k")):
        rr = refine(c, **kw)
        assert _radius_error(rr, center, r, x)[0] < 1e-14
    scale = max(r, np.max(np.abs(center)))
    # both representations describe the same parametrisation
    other = circle(r, center, normal, periodic=not periodic)
    assert np.max(np.abs(scipy_eval(other, [x]) - P)) < 1e-13 * scale


def test_periodic_circle_structure():
    c = circle(2.0, periodic=True)
    u = np.asarray(c.knots[0])
    np.testing.assert_array_equal(u, [-0.25, 0, 0, 0.25, 0.25, 0.5, 0.5, 0.75, 0.75, 1, 1, 1.25, 1.25])
    validate_knot_vector(u, 2, 10, periodic=True)
    P = np.asarray(c.control_points)
    np.testing.assert_array_equal(P[:2], P[-2:])
    np.testing.assert_allclose(P[0], [2, 0, 0], atol=1e-15)
    w = np.asarray(c.weights)
    np.testing.assert_allclose(w[:8], [1, np.sqrt(0.5)] * 4, rtol=1e-15)
    o = circle(2.0)
    np.testing.assert_array_equal(np.asarray(o.knots[0]), [0, 0, 0, 0.25, 0.25, 0.5, 0.5, 0.75, 0.75, 1, 1, 1])


@settings(max_examples=10, deadline=None)
@given(a=st.floats(0.1, 50), b=st.floats(0.1, 50), center=vec, normal=direction, periodic=st.booleans())
def test_ellipse_is_exact(a, b, center, normal, periodic):
    e1, e2, n = orthonormal_frame(normal)
    c = ellipse(a, b, center, normal, periodic=periodic)
    x = np.linspace(0, 1, 301)[:-1]
    Q = scipy_eval(c, [x]) - np.asarray(center)
    X, Y = Q @ e1, Q @ e2
    # round-off of the translation, |c| eps, is amplified by 1/min(a, b) in the implicit form
    tol = 5e-14 * (1.0 + float(np.max(np.abs(center))) / min(a, b))
    assert np.max(np.abs((X / a) ** 2 + (Y / b) ** 2 - 1)) < tol
    np.testing.assert_allclose(Q[0], a * e1, atol=1e-13 * max(a, b))


def test_circular_arc_end_points_and_radius():
    c = circular_arc(3.0, np.pi / 6, 4 * np.pi / 3, center=(1, 2, 3), normal=(0, 0, 1), x_axis=(1, 0, 0))
    assert c.shape == (7,)  # 150° -> two 75° segments
    P = scipy_eval(c, [np.linspace(0, 1, 201)]) - [1, 2, 3]
    np.testing.assert_allclose(np.linalg.norm(P, axis=1), 3.0, rtol=1e-15)
    np.testing.assert_allclose(P[0], 3 * np.array([np.cos(np.pi / 6), np.sin(np.pi / 6), 0]), atol=1e-14)
    np.testing.assert_allclose(P[-1], 3 * np.array([np.cos(4 * np.pi / 3), np.sin(4 * np.pi / 3), 0]), atol=1e-14)


def _outward(s, u, v, centre_of):
    """dS/du x dS/dv (central differences) dotted with the direction away from the axis."""
    h = 1e-6
    f = lambda a, b: scipy_eval(s, [[a], [b]]).reshape(3)  # noqa: E731
    n = np.cross(f(u + h, v) - f(u - h, v), f(u, v + h) - f(u, v - h))
    p = f(u, v)
    return float(np.dot(n, p - centre_of(p)))


@pytest.mark.parametrize("periodic", [False, True])
def test_cylinder_and_torus_sector(periodic):
    rng = np.random.default_rng(0)
    axis = rng.normal(size=3)
    a = axis / np.linalg.norm(axis)
    base = rng.normal(size=3) * 10
    cyl = cylinder(4.0, 30.0, base, axis, periodic=periodic)
    u = np.linspace(0, 1, 61)[:-1]
    v = np.linspace(0, 1, 11)
    P = scipy_eval(cyl, [u, v]) - base
    t = P @ a
    radial = P - t[..., None] * a
    assert np.max(np.abs(np.linalg.norm(radial, axis=-1) - 4.0)) < 1e-14 * 30
    np.testing.assert_allclose(t[0], np.linspace(0, 30, 11), atol=1e-13)
    assert _outward(cyl, 0.3, 0.4, lambda p: base + np.dot(p - base, a) * a) > 0

    R, r, sweep = 20.0, 3.0, 1.2 * np.pi
    tor = torus_sector(R, r, sweep, base, axis, periodic=periodic)
    e1, e2, n = orthonormal_frame(axis)
    Q = scipy_eval(tor, [u, v]) - base
    z = Q @ n
    rho = np.hypot(Q @ e1, Q @ e2)
    assert np.max(np.abs(np.hypot(rho - R, z) - r)) < 1e-14 * (R + r)
    # the axis arc spans [0, sweep]
    phi = np.unwrap(np.arctan2(Q[0] @ e2, Q[0] @ e1))
    np.testing.assert_allclose([phi[0], phi[-1]], [0, sweep], atol=1e-13)

    def tube_centre(p):
        q = p - base
        d = q - np.dot(q, n) * n
        return base + R * d / np.linalg.norm(d)

    assert _outward(tor, 0.3, 0.4, tube_centre) > 0
    # exact after refinement in both directions
    ref = refine(tor, h=2, elevate=[1, 1])
    Q2 = scipy_eval(ref, [u, v]) - base
    assert np.max(np.abs(np.hypot(np.hypot(Q2 @ e1, Q2 @ e2) - R, Q2 @ n) - r)) < 1e-14 * (R + r)


def test_scordelis_lo_roof():
    s = scordelis_lo_roof()
    assert s.degrees == (2, 1) and s.shape == (3, 2)
    u = np.linspace(0, 1, 41)
    v = np.linspace(0, 1, 5)
    P = scipy_eval(s, [u, v])
    np.testing.assert_allclose(np.hypot(P[..., 1], P[..., 2]), 25.0, rtol=1e-15)
    np.testing.assert_allclose(P[0, :, 0], np.linspace(0, 50, 5), atol=1e-13)
    ang = np.degrees(np.arctan2(P[:, 0, 1], P[:, 0, 2]))
    np.testing.assert_allclose([ang[0], ang[-1]], [40, -40], atol=1e-12)
    assert np.all(np.diff(ang) < 0)
    assert _outward(s, 0.4, 0.5, lambda p: np.array([p[0], 0, 0])) > 0


def test_bad_constructor_input():
    with pytest.raises(errors.InputError, match="radius"):
        circle(0.0)
    with pytest.raises(errors.InputError, match="normal"):
        circle(1.0, normal=(0, 0, 0))
    with pytest.raises(errors.InputError, match="n_arcs"):
        circle(1.0, n_arcs=2)
    with pytest.raises(errors.InputError, match="parallel"):
        circle(1.0, normal=(0, 0, 1), x_axis=(0, 0, 2))
    with pytest.raises(errors.InputError, match="90 degrees"):
        circular_arc(1.0, 0, np.pi, n_arcs=1)
    with pytest.raises(errors.InputError, match="sweep"):
        torus_sector(5, 1, -1.0)
    with pytest.raises(errors.InputError, match="pair"):
        torus_sector(5, 1, 1.0, n_arcs=(4,))


def test_torus_sector_segments_around_and_along_the_axis():
    assert torus_sector(5.0, 1.0, np.pi / 2, n_arcs=(4, 2)).shape == (9, 5)
    assert torus_sector(5.0, 1.0, np.pi / 2, n_arcs=(4, None)).shape == (9, 3)  # fewest along
    assert torus_sector(5.0, 1.0, np.pi / 2, n_arcs=5).shape == (11, 3)


def test_refined_periodic_tube_with_the_library_evaluator():
    # H1's evaluator (NURBS.__call__) on the whole closed domain, seam included
    t = refine(torus_sector(10.0, 2.0, 2.0, periodic=True), h=2, elevate=[1, 0], order="k")
    u = np.linspace(0, 1, 41)
    v = np.linspace(0, 1, 5)
    Q = np.asarray(t(*np.meshgrid(u, v, indexing="ij")))
    assert np.max(np.abs(np.hypot(np.hypot(Q[..., 0], Q[..., 1]) - 10.0, Q[..., 2]) - 2.0)) < 1e-13
    np.testing.assert_allclose(Q[0], Q[-1], rtol=0, atol=1e-13)  # closed across the seam
    np.testing.assert_allclose(Q, scipy_eval(t, [np.r_[u[:-1], 0.0], v]), rtol=0, atol=1e-12)
