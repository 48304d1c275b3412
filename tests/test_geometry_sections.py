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
    fit_centerline,
    label_segments,
    process_contour,
    refine_centerline,
    sample_sections,
    sections_from_mesh,
    wall_level_from_mask,
    SectionOptions,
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
    sec = sample_sections(cl, img, aff, level=LEVEL, options=SectionOptions(n_sections=24))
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
    sec = sample_sections(cl, img, aff, level=LEVEL,
                          options=SectionOptions(n_sections=12, n_points=16, start_angle_deg=10.0))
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


# --- straight tubes: kidney-shaped (non-convex) section, touching neighbour, mask only ---------
def kidney_radius(phi):
    """Polar outline r(phi) = 10 - 6 cos(phi) (mm): a dent on the +x side (non-convex there)."""
    return 10.0 - 6.0 * np.cos(phi)


def _extruded_volume(inside_fn, spacing=(2.0, 0.8, 0.8), half=(18.0, 18.0), length=24.0, sub=4):
    """A straight z-aligned tube with the cross-section ``inside_fn(x, y)``; voxel values are
    the in-plane occupancy of each voxel (``sub x sub`` sub-samples: the box model in-plane)."""
    shape = (int(length / spacing[0]) + 1, int(2 * half[1] / spacing[1]) + 1,
             int(2 * half[0] / spacing[2]) + 1)
    aff, _ = _grid(spacing, shape, (-half[0], -half[1], 0.0))
    off = (np.arange(sub) + 0.5) / sub - 0.5
    xs = -half[0] + (np.arange(shape[2])[:, None] + off[None]).ravel() * spacing[2]
    ys = -half[1] + (np.arange(shape[1])[:, None] + off[None]).ravel() * spacing[1]
    Y, X = np.meshgrid(ys, xs, indexing="ij")
    frac = inside_fn(X, Y).astype(float).reshape(shape[1], sub, shape[2], sub).mean(axis=(1, 3))
    img = BACKGROUND + (LUMEN - BACKGROUND) * np.broadcast_to(frac, shape)
    return np.ascontiguousarray(img), aff


def _straight_centerline(length=24.0, x=0.0, y=0.0):
    z = np.linspace(2.0, length - 2.0, 30)
    return fit_centerline(np.stack([np.full_like(z, x), np.full_like(z, y), z], 1), knot_spacing_mm=6.0)


def _distance_to_polar_curve(pts2d, rfun, centre=(0.0, 0.0)):
    phi = np.linspace(0, 2 * np.pi, 20000, endpoint=False)
    curve = np.stack([centre[0] + rfun(phi) * np.cos(phi), centre[1] + rfun(phi) * np.sin(phi)], 1)
    return np.min(np.linalg.norm(pts2d[:, None, :] - curve[None], axis=-1), axis=1)


KIDNEY_R, BITE_R, BITE_X = 12.0, 6.0, 14.0  # a disk with a round bite: a 4 mm deep dent


def kidney_sdf(x, y):
    return np.maximum(np.hypot(x, y) - KIDNEY_R, BITE_R - np.hypot(x - BITE_X, y))


def kidney_area():
    r1, r2, d = KIDNEY_R, BITE_R, BITE_X
    lens = (r1**2 * np.arccos((d**2 + r1**2 - r2**2) / (2 * d * r1))
            + r2**2 * np.arccos((d**2 + r2**2 - r1**2) / (2 * d * r2))
            - 0.5 * np.sqrt((-d + r1 + r2) * (d + r1 - r2) * (d - r1 + r2) * (d + r1 + r2)))
    return np.pi * r1**2 - lens


def test_convex_hull_is_wrong_for_a_non_convex_section():
    img, aff = _extruded_volume(lambda x, y: kidney_sdf(x, y) <= 0)
    cl = _straight_centerline()
    out = {}
    for hull in (False, True):
        sec = sample_sections(cl, img, aff, level=LEVEL,
                              options=SectionOptions(n_sections=4, convex_hull=hull, n_points=36))
        d = np.abs(kidney_sdf(sec.points[..., 0], sec.points[..., 1]))
        out[hull] = (round(float(d.mean()), 3), round(float(d.max()), 3),
                     round(float(np.abs(sec.areas_mm2 / kidney_area() - 1).max()), 4))
    print(f"kidney section (4 mm dent), wall distance mean/max (mm) and relative area error: "
          f"no hull {out[False]}, hull {out[True]}")
    # Without the hull the dent is kept (its sharp corners are rounded by the regression).
    assert out[False][0] < 0.15 and out[False][2] < 0.01
    # The hull bridges the dent: millimetres off and a too-large area.
    assert out[True][1] > 2.0 and out[True][2] > 0.03


def test_atan2_ordering_equals_contour_order_on_a_star_shaped_section():
    phi = np.linspace(0, 2 * np.pi, 300, endpoint=False)
    pts = np.stack([kidney_radius(phi) * np.cos(phi), kidney_radius(phi) * np.sin(phi)], 1)
    rng = np.random.default_rng(0)
    shuffled = pts[rng.permutation(pts.shape[0])]
    a = process_contour(shuffled, ordering="atan2", n_control=40)
    b = process_contour(pts[::-1], ordering="contour", n_control=40)
    assert np.abs(a.points - b.points).max() < 1e-6
    assert a.star_shaped
    d = _distance_to_polar_curve(a.points, kidney_radius)
    assert d.max() < 0.02
    assert abs(a.area_mm2 / (0.5 * (2 * np.pi * 100.0 + 36.0 * np.pi)) - 1) < 1e-3


def test_touching_neighbour_is_kept_out_by_the_mask_and_flagged_without_it():
    r_main, r_nb, gap = 9.0, 7.0, 0.2  # a fifth of a voxel: partial volume joins the lumina
    cx_nb = r_main + gap + r_nb

    def main(x, y):
        return np.hypot(x, y) <= r_main

    def nb_at(z):
        # a neighbouring vessel only over part of the length (so the area jumps)
        return 9.0 <= z <= 15.0

    spacing = (2.0, 0.8, 0.8)
    img_main, aff = _extruded_volume(main, spacing=spacing, half=(28.0, 18.0))
    img_both, _ = _extruded_volume(lambda x, y: main(x, y) | (np.hypot(x - cx_nb, y) <= r_nb),
                                   spacing=spacing, half=(28.0, 18.0))
    z = np.arange(img_main.shape[0]) * spacing[0]
    img = np.where(np.array([nb_at(zz) for zz in z])[:, None, None], img_both, img_main)
    mask = img_main > LEVEL  # the tracker's aorta mask: the neighbour is not in it
    cl = _straight_centerline()
    sec = sample_sections(cl, img, aff, level=LEVEL,
                          options=SectionOptions(n_sections=12, contour_control_points=16))
    hit = (sec.centres[:, 2] > 9.5) & (sec.centres[:, 2] < 14.5)
    print("without mask, flags:", sec.flags.tolist())
    assert np.all(sec.flags[hit] & 4)  # FLAG_NEIGHBOUR
    assert np.all(sec.flags[~hit & (np.abs(sec.centres[:, 2] - 12) > 6)] == 0)
    sec_m = sample_sections(cl, img, aff, level=LEVEL, mask=mask,
                            options=SectionOptions(n_sections=12, contour_control_points=16))
    assert np.all(sec_m.flags == 0), sec_m.warnings
    err = np.abs(np.linalg.norm(sec_m.points[..., :2], axis=-1) - r_main)
    dd = np.abs(np.concatenate([sec_m.d_min_mm, sec_m.d_max_mm]) - 2 * r_main)
    print(f"with mask: wall error max {err.max():.3f}, diameter error max {dd.max():.3f} mm")
    # At the 0.2 mm contact the wall is split at the midline of the bright rim: <= ~0.7 mm.
    assert err.max() < 0.8 and np.median(err) < 0.05 and dd.max() < 1.0


def test_mask_only_sections_and_level_estimate():
    def main(x, y):
        return np.hypot(x, y) <= 9.0

    img, aff = _extruded_volume(main)
    mask = img > LEVEL
    assert abs(wall_level_from_mask(img, mask) - LEVEL) < 1.0
    cl = _straight_centerline()
    sec = sample_sections(cl, None, aff, mask=mask,
                          options=SectionOptions(n_sections=5, contour_control_points=16))
    dd = np.concatenate([sec.d_min_mm, sec.d_max_mm]) - 18.0
    print(f"mask-only diameters error {np.abs(dd).max():.3f} mm (binary staircase)")
    assert np.abs(dd).max() < 0.8
    with pytest.raises(GeometryError, match="lumen level"):
        sample_sections(cl, img, aff, options=SectionOptions(n_sections=5))
    with pytest.raises(GeometryError, match="image or a mask"):
        sample_sections(cl, None, aff, options=SectionOptions(n_sections=5))


def test_station_outside_the_lumen_is_dropped_or_raises():
    def main(x, y):
        return np.hypot(x, y) <= 6.0

    img, aff = _extruded_volume(main)
    z = np.linspace(2.0, 22.0, 30)
    # a centerline that leaves the lumen sideways in its second half
    x = np.where(z > 14.0, (z - 14.0) * 2.0, 0.0)
    cl = fit_centerline(np.stack([x, np.zeros_like(z), z], 1), knot_spacing_mm=4.0)
    sec = sample_sections(cl, img, aff, level=LEVEL,
                          options=SectionOptions(n_sections=10, contour_control_points=16))
    assert len(sec) < 10 and any("dropped" in w for w in sec.warnings)
    with pytest.raises(GeometryError, match="station s ="):
        sample_sections(cl, img, aff, level=LEVEL,
                        options=SectionOptions(n_sections=10, on_failure="raise",
                                               contour_control_points=16))


# --- mesh source, intersection flag, segment labels --------------------------------------------
def tube_mesh(points, tangents, radius, n_around=48):
    """Triangulated tube (open ends) around a polyline, with rotation-minimizing rings."""
    from aortaiga.geometry import double_reflection_frames

    f = double_reflection_frames(points, tangents)
    phi = np.linspace(0, 2 * np.pi, n_around, endpoint=False)
    ring = np.cos(phi)[:, None, None] * f[None, :, :, 0] + np.sin(phi)[:, None, None] * f[None, :, :, 1]
    v = (points[None] + radius * ring).transpose(1, 0, 2).reshape(-1, 3)
    faces = []
    m = n_around
    for i in range(points.shape[0] - 1):
        for j in range(m):
            a, b = i * m + j, i * m + (j + 1) % m
            c, d = a + m, b + m
            faces += [(a, b, d), (a, d, c)]
    return v, np.array(faces)


def test_mesh_sections_of_a_torus_tube():
    torus = Torus(R=30.0, r0=8.0)
    th = np.linspace(0.2, 2.8, 400)
    pts = torus.centre(th)
    tan = np.stack([-np.sin(th), np.zeros_like(th), np.cos(th)], 1)
    v, f = tube_mesh(pts, tan, 8.0, n_around=96)
    cl = fit_centerline(torus.centre(np.linspace(0.3, 2.7, 60)), knot_spacing_mm=8.0)
    sec = sections_from_mesh(cl, v, f, options=SectionOptions(n_sections=10, contour_control_points=16))
    assert len(sec) == 10 and np.all(sec.flags == 0), sec.warnings
    err = np.abs(torus.signed_distance(sec.points.reshape(-1, 3))[0])
    # the mesh's chords sit inside the circle by at most r (1 - cos(pi / 96)) = 4e-3 mm
    assert err.max() < 0.01
    assert np.abs(sec.d_max_mm - 16.0).max() < 0.02
    with pytest.raises(GeometryError, match="vertices"):
        sections_from_mesh(cl, v[:, :2], f, options=SectionOptions(n_sections=4))


def test_sections_crossing_each_other_are_flagged():
    z = np.linspace(0.0, 40.0, 200)
    pts = np.stack([np.zeros_like(z), np.zeros_like(z), z], 1)
    v, f = tube_mesh(pts, np.tile([0.0, 0.0, 1.0], (z.size, 1)), 9.0)
    # a centerline wiggling inside the wide tube: its planes tilt and cut each other
    zc = np.linspace(5.0, 35.0, 150)
    wig = np.stack([4.0 * np.sin(2 * np.pi * zc / 12.0), np.zeros_like(zc), zc], 1)
    cl = fit_centerline(wig, knot_spacing_mm=2.0)
    sec = sections_from_mesh(cl, v, f, options=SectionOptions(spacing_mm=2.0, contour_control_points=16))
    assert np.any(sec.flags & 8)  # FLAG_INTERSECTS
    straight = fit_centerline(np.stack([np.zeros_like(zc), np.zeros_like(zc), zc], 1), knot_spacing_mm=10.0)
    sec2 = sections_from_mesh(straight, v, f,
                              options=SectionOptions(spacing_mm=5.0, contour_control_points=16))
    assert np.all(sec2.flags == 0)


def test_segment_labels_of_a_candy_cane():
    Rc, r = 30.0, 10.0
    leg = np.linspace(-80.0, 0.0, 81)
    ang = np.linspace(np.pi, 0.0, 95)[1:-1]
    pts = np.concatenate([
        np.stack([np.full_like(leg, -Rc), np.zeros_like(leg), leg], 1),
        np.stack([Rc * np.cos(ang), np.zeros_like(ang), Rc * np.sin(ang)], 1),
        np.stack([np.full_like(leg, Rc), np.zeros_like(leg), leg[::-1]], 1),
    ])
    cl = fit_centerline(pts, knot_spacing_mm=5.0)
    s = cl.stations(count=120)
    lab = label_segments(cl, s, r)
    order = {"ascending": 0, "arch": 1, "descending": 2}
    seq = np.array([order[x] for x in lab])
    assert np.all(np.diff(seq) >= 0) and set(lab) == set(order)
    # analytic: arch where the two limbs at that height are closer than 2 r, i.e. where the
    # point on the half circle has |x| < r
    p = cl.points(s)
    expect_arch = (p[:, 2] > 0) & (np.abs(p[:, 0]) < r)
    mismatch = np.flatnonzero(expect_arch != (lab == "arch"))
    assert mismatch.size <= 2  # at the boundary stations only


def test_section_options_validate_and_flags_keep_their_values():
    import json

    from aortaiga.geometry import FLAG_NAMES, SectionFlag

    for bad in (dict(on_failure="skip"), dict(order=7), dict(ordering="polar"), dict(n_points=2),
                dict(pixel_mm=0.0), dict(spacing_mm=-1.0), dict(mask_margin_mm=-0.5)):
        with pytest.raises(GeometryError):
            SectionOptions(**bad)
    assert [int(f) for f in SectionFlag] == [1, 2, 4, 8, 16, 32]
    assert list(FLAG_NAMES.values()) == ["border", "curvature", "neighbour", "intersects",
                                         "not_star_shaped", "outside_volume"]
    both = SectionFlag.BORDER | SectionFlag.NOT_STAR
    assert json.dumps({"flags": both}) == json.dumps({"flags": 17})
