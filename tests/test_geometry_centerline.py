"""Centerline (least-squares B-spline by arclength) and rotation-minimizing frames.

References: a helix, whose rotation-minimizing frame turns against the Frenet frame at exactly
the torsion rate (Bishop 1975; Wang et al. 2008 §2), scipy.integrate.quad for arclength, and
scipy.interpolate.BSpline for evaluation.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy import integrate, interpolate

from aortaiga.errors import GeometryError
from aortaiga.geometry import (
    centerline_from_spline,
    default_reference_normal,
    double_reflection_frames,
    fit_centerline,
    frame_twist,
    parallel_transport_frames,
)
from aortaiga.splines import NURBS, open_uniform_knot_vector

A, B = 15.0, 6.0  # helix radius and pitch/2pi (mm)
C = np.hypot(A, B)
TAU = B / C**2  # torsion
KAPPA = A / C**2  # curvature


def helix(s):
    u = s / C
    return np.stack([A * np.cos(u), A * np.sin(u), B * u], -1)


def helix_tangent(s):
    u = s / C
    return np.stack([-A * np.sin(u), A * np.cos(u), np.full_like(u, B)], -1) / C


def helix_frenet(s):
    u = s / C
    n = -np.stack([np.cos(u), np.sin(u), np.zeros_like(u)], -1)
    b = np.cross(helix_tangent(s), n)
    return n, b


def _angle_in_frenet(frames, s):
    n, b = helix_frenet(s)
    e1 = frames[:, :, 0]
    return np.unwrap(np.arctan2(np.einsum("ij,ij->i", e1, b), np.einsum("ij,ij->i", e1, n)))


def test_double_reflection_turns_against_frenet_at_the_torsion_rate():
    s = np.linspace(0.0, 150.0, 301)  # 0.5 mm steps
    f = double_reflection_frames(helix(s), helix_tangent(s))
    # orthonormal, right-handed, third column the tangent
    assert np.allclose(np.einsum("sji,sjk->sik", f, f), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(f), 1.0, atol=1e-12)
    assert np.allclose(f[:, :, 2], helix_tangent(s), atol=1e-14)
    ang = _angle_in_frenet(f, s)
    expect = ang[0] - TAU * s
    assert np.abs(ang - expect).max() < 1e-8
    # The Frenet frame twists by tau ds per step; the RMF's residual "twist" against the
    # one-step minimal rotation is that measure's own O(h^3) error, 1e-4 of it.
    n, b = helix_frenet(s)
    frenet = np.stack([n, b, helix_tangent(s)], -1)
    assert np.allclose(frame_twist(frenet), -TAU * np.diff(s), rtol=1e-3)
    assert np.abs(frame_twist(f)).max() < 1e-4 * TAU * 0.5


def test_parallel_transport_converges_to_the_same_frame():
    s = np.linspace(0.0, 150.0, 3001)
    f_dr = double_reflection_frames(helix(s), helix_tangent(s))
    f_pt = parallel_transport_frames(helix(s), helix_tangent(s))
    coarse = np.linspace(0.0, 150.0, 31)
    f_dr_coarse = double_reflection_frames(helix(coarse), helix_tangent(coarse))
    assert np.abs(f_dr[::100] - f_pt[::100]).max() < 1e-5
    # Double reflection is O(h^4): even 5 mm steps agree with the fine solution to 1e-5.
    assert np.abs(f_dr_coarse - f_dr[::100]).max() < 1e-4


def test_reference_direction_fixes_the_root_frame():
    t = np.array([0.0, 0.0, 1.0])
    assert np.allclose(default_reference_normal(t), [0.0, -1.0, 0.0])  # anterior
    assert np.allclose(default_reference_normal(np.array([0.0, 1.0, 0.0])), [1.0, 0.0, 0.0])
    r = default_reference_normal(t, reference=[1.0, 0.0, 0.3])
    assert np.allclose(r, [1.0, 0.0, 0.0])
    with pytest.raises(GeometryError, match="parallel"):
        default_reference_normal(t, reference=[0.0, 0.0, 2.0])


@pytest.fixture(scope="module")
def noisy_helix_fit():
    rng = np.random.default_rng(3)
    s = np.linspace(0.0, 160.0, 161)
    data = helix(s) + rng.normal(0.0, 0.3, (s.size, 3))
    return fit_centerline(data, radius_mm=10.0), data


def test_fit_averages_noisy_centroids(noisy_helix_fit):
    cl, data = noisy_helix_fit
    s, p = cl.sample(0.5)
    # distance to the true helix: dense reference polyline
    ref = helix(np.linspace(-5.0, 165.0, 34001))
    d = np.min(np.linalg.norm(p[:, None, :] - ref[None, ::4, :], axis=-1), axis=1)
    print(f"helix fit from 0.3 mm noise: mean {d.mean():.3f} max {d.max():.3f} mm, "
          f"{cl.spline.shape[0]} control points, residual rms {np.sqrt(np.mean(cl.residuals_mm ** 2)):.3f}")
    interior = (s > cl.knot_spacing_mm) & (s < cl.length_mm - cl.knot_spacing_mm)
    print(f"  interior (one knot span from the ends) max {d[interior].max():.3f} mm")
    assert d.mean() < 0.15 and d[interior].max() < 0.3 and d.max() < 0.8
    assert abs(cl.length_mm - 160.0) < 1.0  # the free ends carry the end centroids' noise
    # root first: the first point is near the first centroid
    assert np.linalg.norm(cl.point(0.0) - data[0]) < 1.0
    assert np.linalg.norm(cl.point(cl.length_mm) - data[-1]) < 1.0
    # an interpolant would have zero residuals; a smooth fit leaves the noise (~0.3*sqrt(3))
    assert 0.3 < np.sqrt(np.mean(cl.residuals_mm ** 2)) < 0.6
    k = cl.curvature(np.linspace(10, cl.length_mm - 10, 50))
    assert np.abs(k / KAPPA - 1).mean() < 0.1 and np.abs(k / KAPPA - 1).max() < 0.4


def test_arclength_tables_match_the_exact_helix():
    s = np.linspace(0.0, 120.0, 241)
    # exact data, plain least squares: the tables, not the fit, are under test (the default
    # change-of-curvature energy would trade ~0.1 mm of the helix for a lower third derivative)
    cl = fit_centerline(helix(s), knot_spacing_mm=5.0, smoothing=0.0)
    assert abs(cl.length_mm - 120.0) < 1e-3
    st_ = np.linspace(0, cl.length_mm, 40)
    assert np.abs(cl.points(st_) - helix(st_)).max() < 2e-3
    assert np.abs(cl.tangents(st_) - helix_tangent(st_)).max() < 1e-3
    f = cl.frames(st_)
    ang = _angle_in_frenet(f, st_)
    assert np.abs(ang - (ang[0] - TAU * st_)).max() < 2e-3
    # frames of a subset equal the frames at the same stations of a larger call
    assert np.allclose(cl.frames(st_[[3, 17]]), f[[3, 17]], atol=1e-9)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000), st.integers(4, 9))
def test_arclength_inversion_against_scipy_quad(seed, n):
    rng = np.random.default_rng(seed)
    cp = np.cumsum(rng.normal(0.0, 10.0, (n, 3)) + [10.0, 0.0, 0.0], axis=0)
    knots = open_uniform_knot_vector(n, 3)
    cl = centerline_from_spline(NURBS((knots,), cp, (3,)))
    ref = interpolate.BSpline(knots, cp, 3)
    dref = ref.derivative()
    speed = lambda u: np.linalg.norm(dref(u))  # noqa: E731
    pts = np.unique(knots)
    total = sum(integrate.quad(speed, a, b, epsabs=1e-12, epsrel=1e-13, limit=200)[0]
                for a, b in zip(pts[:-1], pts[1:]))
    assert abs(cl.length_mm - total) <= 1e-9 * total
    s = rng.uniform(0, cl.length_mm, 5)
    u = cl.parameter(s)
    for si, ui in zip(s, u):
        sq = sum(integrate.quad(speed, a, min(b, ui), epsabs=1e-12, epsrel=1e-13, limit=200)[0]
                 for a, b in zip(pts[:-1], pts[1:]) if a < ui)
        assert abs(sq - si) <= 1e-8 * total
    assert np.allclose(cl.points(s), ref(u), atol=1e-12, rtol=0)


def test_closest_point_and_distance():
    s = np.linspace(0.0, 120.0, 241)
    cl = fit_centerline(helix(s), knot_spacing_mm=5.0, smoothing=0.0)  # the exact helix's arclength
    st_ = np.array([10.0, 50.0, 90.0])
    n, _ = helix_frenet(st_)
    off = cl.points(st_) - 2.5 * n  # 2.5 mm outward, along the principal normal
    s_found, dist = cl.closest(off)
    assert np.allclose(s_found, st_, atol=1e-3)
    assert np.allclose(dist, 2.5, atol=1e-3)
    near = cl.closest_points(off)  # the same points, without the arclength round trip
    np.testing.assert_allclose(near, cl.points(s_found), atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(near - off, axis=1), dist, atol=1e-12)


def test_bad_input_raises_geometry_error():
    with pytest.raises(GeometryError, match="at least 5 distinct"):
        fit_centerline(np.zeros((3, 3)) + np.arange(3)[:, None])
    with pytest.raises(GeometryError, match="NaN"):
        fit_centerline(np.array([[0, 0, 0], [1, 0, 0], [np.nan, 0, 0], [3, 0, 0], [4, 0, 0.]]))
    with pytest.raises(GeometryError, match="shape"):
        fit_centerline(np.zeros((10, 2)))
    with pytest.raises(GeometryError, match="distinct"):
        fit_centerline(np.ones((10, 3)))
    line = np.stack([np.linspace(0, 50, 20), np.zeros(20), np.zeros(20)], 1)
    with pytest.raises(GeometryError, match="n_control"):
        fit_centerline(line, n_control=40)
    cl = fit_centerline(line, radius_mm=10.0)
    with pytest.raises(GeometryError, match="stations must lie"):
        cl.points([-1.0, 10.0])
    with pytest.raises(GeometryError, match="stations must lie"):
        cl.points([cl.length_mm + 1.0])
    with pytest.raises(GeometryError):
        double_reflection_frames(np.zeros((3, 3)), np.zeros((3, 3)))


def _straight_path(seed: int, hook_mm: float = 0.0) -> np.ndarray:
    """Centroids every 2.5 mm along a straight 200 mm vessel (LPS z down), 0.3 mm noise; the
    last three drift sideways by up to ``hook_mm`` (a tracker's last, cut planes)."""
    rng = np.random.default_rng(seed)
    s = np.arange(0.0, 200.0, 2.5)
    path = np.c_[np.zeros_like(s), np.zeros_like(s), -s] + rng.normal(scale=0.3, size=(s.size, 3))
    path[-3:, 0] += hook_mm * np.array([1 / 3, 2 / 3, 1.0])
    return path


def _end_tilt_deg(cl) -> np.ndarray:
    t = cl.tangents(np.array([0.0, cl.length_mm]))
    return np.degrees(np.arccos(np.abs(t[:, 2])))


def test_smoothing_keeps_the_free_ends_from_hooking():
    """A least-squares cubic with free ends follows the last few noisy centroids (the end span
    has the highest leverage): 6-35 degrees of end tilt on a straight vessel with 0.3 mm noise.
    The change-of-curvature energy keeps it within a few degrees; unsmoothed is worse."""
    tilt = {sm: np.array([_end_tilt_deg(fit_centerline(_straight_path(k), radius_mm=12.0, smoothing=sm))
                          for k in range(6)]) for sm in (0.0, 1.0)}
    assert tilt[1.0].max() < 10.0 and np.median(tilt[1.0]) < 3.0, tilt[1.0]
    assert tilt[0.0].max() > 2 * tilt[1.0].max(), (tilt[0.0], tilt[1.0])
    hooked = [_end_tilt_deg(fit_centerline(_straight_path(k, hook_mm=1.5), radius_mm=12.0))[1] for k in range(3)]
    plain = [_end_tilt_deg(fit_centerline(_straight_path(k, hook_mm=1.5), radius_mm=12.0, smoothing=0.0))[1]
             for k in range(3)]
    assert max(hooked) < 0.6 * max(plain), (hooked, plain)
    with pytest.raises(GeometryError, match="smoothing"):
        fit_centerline(_straight_path(0), smoothing=-1.0)
    # below degree 3 the energy has nothing to act on: ignored, and the fit still runs
    quad = fit_centerline(_straight_path(0), radius_mm=12.0, degree=2)
    assert abs(quad.length_mm - 197.5) < 2.0


def test_smoothing_does_not_flatten_an_arch():
    """Third derivative, not curvature: a half circle of 35 mm radius between straight limbs
    (the arch's shape, 12 mm vessel radius) is followed within 0.05 mm of the fit without the
    energy (0.24 against 0.20 mm at most, with 0.2 mm noise)."""
    R = 35.0
    a = np.linspace(0.0, np.pi, 45)
    pts = np.vstack([np.c_[np.full(30, R), np.zeros(30), np.linspace(-75.0, -2.5, 30)],
                     np.c_[R * np.cos(a), np.zeros_like(a), R * np.sin(a)],
                     np.c_[np.full(30, -R), np.zeros(30), np.linspace(-2.5, -75.0, 30)]])
    noisy = pts + np.random.default_rng(1).normal(scale=0.2, size=pts.shape)
    dev = {sm: fit_centerline(noisy, radius_mm=12.0, smoothing=sm).distance_to(pts) for sm in (0.0, 1.0)}
    assert dev[1.0].max() < 0.35 and np.median(dev[1.0]) < 0.15, dev[1.0].max()
    assert dev[1.0].max() < dev[0.0].max() + 0.08
