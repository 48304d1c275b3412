"""Perpendicular sections (aortaiga.geometry.sections) on analytic tubes rendered with partial
volume: a straight oblique cylinder, a torus arc with a varying radius, a kidney-shaped
(non-convex) section, and a triangulated tube surface for the mesh source.

The intensity volumes use the box point-spread model of the project's phantom
(:func:`aortaiga.imaging.phantom.box_fraction`, exact for planar walls): each voxel holds the
fraction of its box inside the lumen, so the 0.5 iso-surface is the true wall up to the
curvature of the wall within one voxel.
"""

from __future__ import annotations

import numpy as np
import pytest

from aortaiga.errors import GeometryError
from aortaiga.geometry import (
    FLAG_NOT_STAR,
    fit_centerline,
    label_segments,
    process_contour,
    refine_centerline,
    sample_sections,
    sections_from_mesh,
    estimate_lumen_level,
)
from aortaiga.imaging.phantom import box_fraction

LUMEN, BACKGROUND = 400.0, 100.0
LEVEL = 0.5 * (LUMEN + BACKGROUND)


def _grid(spacing, shape, origin, rotation=None):
    """Affine (index in axis order -> LPS) with axis 0 along z, 1 along y, 2 along x, rotated."""
    cols = np.zeros((3, 3))
    cols[2, 0], cols[1, 1], cols[0, 2] = spacing
    if rotation is not None:
        cols = rotation @ cols
    aff = np.eye(4)
    aff[:3, :3] = cols
    aff[:3, 3] = origin
    idx = np.indices(shape).reshape(3, -1).T.astype(np.float64)
    return aff, idx @ cols.T + aff[:3, 3]


def _render(d, normals, aff, shape):
    f = box_fraction(d, normals, aff[:3, :3])
    return (BACKGROUND + (LUMEN - BACKGROUND) * f).reshape(shape)


# --- analytic tubes ---------------------------------------------------------------------------
class Torus:
    """Tube of radius r(theta) = r0 + slope * R * theta around the circle of radius R in the
    x-z plane (centre at the origin); theta measured from +x towards +z."""

    def __init__(self, R=32.0, r0=9.0, slope=0.0):
        self.R, self.r0, self.slope = R, r0, slope

    def theta(self, p):
        return np.arctan2(p[..., 2], p[..., 0])

    def radius(self, theta):
        return self.r0 + self.slope * self.R * theta

    def centre(self, theta):
        return np.stack([self.R * np.cos(theta), np.zeros_like(theta), self.R * np.sin(theta)], -1)

    def signed_distance(self, p):
        th = self.theta(p)
        v = p - self.centre(th)
        return np.linalg.norm(v, axis=-1) - self.radius(th), v / np.linalg.norm(v, axis=-1, keepdims=True)


def torus_volume(torus, spacing=(1.4, 0.9, 0.9)):
    lo = np.array([-torus.R - 14, -14.0, -6.0])
    hi = np.array([torus.R + 14, 14.0, torus.R + 14])
    shape = tuple(int(np.ceil((hi[k] - lo[k]) / spacing[i])) + 1 for i, k in enumerate((2, 1, 0)))
    aff, pts = _grid(spacing, shape, lo)
    d, n = torus.signed_distance(pts)
    return _render(d, n, aff, shape), aff


def torus_centroids(torus, thetas, noise_mm, rng):
    return torus.centre(thetas) + rng.normal(0, noise_mm, (thetas.size, 3))


def _wall_error_torus(torus, pts):
    d, _ = torus.signed_distance(pts.reshape(-1, 3))
    return np.abs(d)


@pytest.fixture(scope="module")
def torus_case():
    torus = Torus(R=32.0, r0=9.0, slope=0.02)
    img, aff = torus_volume(torus)
    th = np.linspace(0.25, np.pi - 0.25, 70)
    rng = np.random.default_rng(7)
    path = torus_centroids(torus, th, 0.3, rng)
    cl0 = fit_centerline(path, radius_mm=9.0)
    cl, moves = refine_centerline(cl0, img, aff, level=LEVEL)
    return torus, img, aff, cl0, cl, moves


def test_refined_centerline_on_torus_is_within_a_tenth_of_a_millimetre(torus_case):
    torus, img, aff, cl0, cl, moves = torus_case
    s, p = cl.sample(0.5)
    err = np.linalg.norm(p - torus.centre(torus.theta(p)), axis=1)
    s0, p0 = cl0.sample(0.5)
    err0 = np.linalg.norm(p0 - torus.centre(torus.theta(p0)), axis=1)
    print(f"centerline error: noisy-centroid fit mean {err0.mean():.3f} max {err0.max():.3f}; "
          f"refined mean {err.mean():.3f} max {err.max():.3f} mm; moves {moves}")
    assert err.mean() < 0.1 and err.max() < 0.2
    assert err.mean() < err0.mean()


def test_sections_lie_on_the_true_wall_with_true_diameters(torus_case):
    torus, img, aff, _, cl, _ = torus_case
    sec = sample_sections(cl, img, aff, level=LEVEL, n_sections=24)
    assert len(sec) == 24 and sec.points.shape == (24, 20, 3)
    assert np.all(sec.flags == 0), sec.warnings
    err = _wall_error_torus(torus, sec.points)
    th = torus.theta(sec.centres)
    d_true = 2 * torus.radius(th)
    dd = np.concatenate([sec.d_min_mm - d_true, sec.d_max_mm - d_true])
    area_rel = sec.areas_mm2 / (np.pi * torus.radius(th) ** 2) - 1
    print(f"wall error mean {err.mean():.4f} max {err.max():.4f} mm; diameter error mean "
          f"{np.abs(dd).mean():.4f} max {np.abs(dd).max():.4f} mm; area rel max {np.abs(area_rel).max():.4f}")
    # The image's own iso-surface (trilinear interpolation of box-averaged voxels) lies up to
    # ~0.1 mm off the true wall; the regression spline averages that ripple.
    assert err.mean() < 0.05 and err.max() < 0.16
    assert np.abs(dd).mean() < 0.1 and np.abs(dd).max() < 0.25
    assert np.abs(area_rel).max() < 0.01
    # The section planes contain the torus axis: the centroid is the tube centre.
    cen_err = np.linalg.norm(sec.centroids - torus.centre(torus.theta(sec.centroids)), axis=1)
    assert cen_err.max() < 0.08


def test_point_k_sits_at_the_same_polar_angle_in_the_rotation_minimizing_frame(torus_case):
    torus, img, aff, _, cl, _ = torus_case
    sec = sample_sections(cl, img, aff, level=LEVEL, n_sections=12, n_points=16,
                          start_angle_deg=10.0)
    rel = sec.points - sec.centroids[:, None, :]
    a = np.einsum("skj,sj->sk", rel, sec.frames[:, :, 0])
    b = np.einsum("skj,sj->sk", rel, sec.frames[:, :, 1])
    ang = np.arctan2(b, a)
    expect = np.deg2rad(10.0) + 2 * np.pi * np.arange(16) / 16
    diff = (ang - expect[None] + np.pi) % (2 * np.pi) - np.pi
    assert np.abs(diff).max() < 1e-9
    # A planar arc: the frame vector normal to the arc's plane
    # (+-y) is constant along a planar curve (no twist).
    e1, e2 = sec.frames[:, :, 0], sec.frames[:, :, 1]
    ny = np.abs(np.stack([e1[:, 1], e2[:, 1]], 1))
    k = int(np.argmax(ny[0]))
    assert np.all(ny[:, k] > 1 - 1e-4)
    # Points are in the plane of their section.
    off = np.einsum("skj,sj->sk", sec.points - sec.centres[:, None], sec.frames[:, :, 2])
    assert np.abs(off).max() < 1e-9
