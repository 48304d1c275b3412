"""Helpers of the reconstruct quality stage against independent references."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from matplotlib.path import Path

from aortaiga.metrics import (Confusion, PlaneGrid, SectionPlane, confusion_summary, distance_stats,
                              inside_polygon as _inside_polygon, section_overlap)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n_vertices=st.integers(3, 200), star=st.booleans(),
       offset=st.floats(-8.0, 8.0))
def test_inside_polygon_matches_matplotlib(seed, n_vertices, star, offset):
    # star-shaped sections like the reconstruct's, and arbitrary (self-intersecting) polygons,
    # with the origin inside or outside
    rng = np.random.default_rng(seed)
    if star:
        th = np.sort(rng.uniform(0, 2 * np.pi, n_vertices))
        r = rng.uniform(0.2, 1.5, n_vertices) * rng.uniform(1, 20)
        poly = np.c_[r * np.cos(th), r * np.sin(th)] + offset
    else:
        poly = rng.normal(size=(n_vertices, 2)) * 5 + offset
    xy = rng.uniform(-30, 30, (3000, 2))
    np.testing.assert_array_equal(_inside_polygon(poly, xy), Path(poly).contains_points(xy))


def _circle(radius, n=180):
    th = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.c_[radius * np.cos(th), radius * np.sin(th), np.zeros(n)]


def test_section_overlap_of_a_circle_against_a_smaller_disk():
    """A 10 mm circle in the z = 0 plane against a 9 mm disk: the disk lies inside, so precision
    is the area ratio and sensitivity 1, up to the pixel grid; with the band shortcut the same."""
    plane = SectionPlane(np.zeros(3), np.array([1.0, 0, 0]), np.array([0, 1.0, 0]))
    disk = lambda p: np.hypot(p[:, 0], p[:, 1]) < 9.0  # noqa: E731
    curve = _circle(10.0)
    full = section_overlap(curve, np.ones(len(curve), bool), plane, disk, PlaneGrid(0.1, 12.0))
    banded = section_overlap(curve, np.ones(len(curve), bool), plane, disk, PlaneGrid(0.1, 12.0), band_mm=1.0)
    assert isinstance(full, Confusion) and full == banded
    assert full.fn == 0 and abs(full.precision - 0.81) < 0.01
    assert full.tp + full.fp + full.fn + full.tn == 240 * 240


def test_confusion_summary_pools_and_takes_the_worst_per_segment():
    counts = [Confusion(90, 10, 0, 5), Confusion(50, 0, 50, 0), Confusion(10, 0, 0, 0)]
    out = confusion_summary(counts, ["ascending", "arch", "arch"])
    assert out["all"]["sections"] == 3 and set(out) == {"all", "ascending", "arch"}
    assert out["all"]["sensitivity"] == 150 / 200 and out["all"]["precision"] == 150 / 160
    assert out["arch"]["sensitivity_min"] == 0.5 and out["arch"]["accuracy"] == 60 / 110
    assert distance_stats([]) == {"mean": None, "median": None, "p95": None, "max": None, "n": 0}
    assert distance_stats([-3.0, 1.0])["max"] == 3.0


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_plane_sections_through_the_end_rings_are_valid(seed):
    """Planes through a surface's boundary rings (the end sections a loft interpolates) meet
    it along the whole ring, whatever the sign of the round-off in the plane distance: an
    oblique tube, cut at both ends and in between, is valid everywhere and on the planes."""
    from aortaiga.pipeline import plane_sections
    from aortaiga.splines import cylinder

    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    base = rng.uniform(-150, 150, 3)
    length = float(rng.uniform(20, 200))
    tube = cylinder(float(rng.uniform(5, 20)), length, base, axis, periodic=True)
    t = np.array([0.0, 0.3, 0.7, 1.0]) * length
    centres = base + t[:, None] * axis
    curves = plane_sections(tube, centres, np.broadcast_to(axis, centres.shape))
    assert curves.valid.all()
    np.testing.assert_allclose((curves.points - centres[:, None]) @ axis, 0.0, atol=1e-9)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), tilt_deg=st.floats(0.0, 55.0), two_cuts=st.booleans())
def test_end_sections_turn_towards_the_mask_end_cuts(seed, tilt_deg, two_cuts):
    """The end sections turn towards the bisector of the planes that cut the mask's ends (the
    tracker's end plane, tilted by ``tilt_deg``, and, with ``two_cuts``, the plane across the
    path) as far as keeps them clear of their neighbours, and the inset covers what is left
    against the farther cut: a straight vessel."""
    from types import SimpleNamespace

    from aortaiga.geometry import centerline_from_spline
    from aortaiga.pipeline import CenterlineStage, _end_planes, _end_tilted_frames
    from aortaiga.splines import NURBS

    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    length, radius, voxel = float(rng.uniform(60, 300)), float(rng.uniform(5, 18)), float(rng.uniform(0.5, 3))
    pts = np.linspace(0.0, length, 6)[:, None] * axis + rng.uniform(-100, 100, 3)
    knots = np.r_[0, 0, 0, 0, 1 / 3, 2 / 3, 1, 1, 1, 1]
    cl = centerline_from_spline(NURBS((knots,), pts, (3,)))
    side = np.cross(axis, rng.normal(size=3))
    side /= np.linalg.norm(side)
    t = np.radians(tilt_deg)
    n0 = np.cos(t) * axis + np.sin(t) * side  # the end planes, along the vessel
    n1 = np.cos(t) * axis - np.sin(t) * side
    if two_cuts:  # outward normals, as the tracker reports them
        cuts = np.array([[-n0, -axis], [n1, axis]])
        track = SimpleNamespace(mask_end_cuts=cuts)
        target = t / 2
    else:  # the end sections' planes, either orientation
        track = SimpleNamespace(mask_end_cuts=None, path_lps=pts,
                                records=[SimpleNamespace(normal_lps=n0), SimpleNamespace(normal_lps=-n1)])
        target = t
    n_sections = int(rng.integers(5, 80))
    ends = _end_planes(SimpleNamespace(spacing=np.full(3, voxel)), track,
                       CenterlineStage(cl, radius), n_sections)
    max_tilt = np.arctan(0.7 * length / (n_sections - 1) / radius)
    np.testing.assert_allclose(ends.max_tilt_rad, max_tilt)
    turned = min(target, max_tilt)
    left = max(t - turned, turned) if two_cuts else t - turned
    want = np.minimum(0.25 * length, radius * np.tan(left) + voxel)
    np.testing.assert_allclose(ends.margin_mm, want, rtol=1e-7, atol=1e-6)  # arccos near 1: ~1e-8 rad
    stations = cl.stations(count=n_sections, margin_mm=ends.margin_mm)
    frames = _end_tilted_frames(cl, stations, ends)
    plain = cl.frames(stations)
    np.testing.assert_allclose(frames[1:-1], plain[1:-1], atol=1e-12)
    for k, n in ((0, n0), (-1, n1)):
        F = frames[k]
        np.testing.assert_allclose(F.T @ F, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(np.arccos(np.clip(F[:, 2] @ plain[k][:, 2], -1, 1)), turned, atol=1e-7)
        np.testing.assert_allclose(np.arccos(np.clip(F[:, 2] @ n, -1, 1)), t - turned, atol=1e-7)
