"""aortaiga.metrics against analytic answers (spheres, discs, lenses) and brute force."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from skimage.measure import marching_cubes

from aortaiga import metrics as M
from aortaiga.errors import EmptyMaskError, InputError, MetricError


# ---------------------------------------------------------------------------------------------
# overlap
# ---------------------------------------------------------------------------------------------
def test_reference_worked_example():
    """The thesis's slice: TP 199, FP 18, FN 2 -> precision 0.91, sensitivity 0.99, accuracy
    0.90 (no true negatives counted: the union region)."""
    ref = np.zeros(400, bool)
    pred = np.zeros(400, bool)
    ref[:201] = True  # 199 TP + 2 FN
    pred[2:219] = True  # 199 TP + 18 FP
    c = M.confusion(pred, ref, region="union")
    assert (c.tp, c.fp, c.fn, c.tn) == (199, 18, 2, 0)
    assert c.precision == pytest.approx(199 / 217)
    assert round(c.sensitivity, 2) == 0.99
    assert c.accuracy == pytest.approx(199 / 219)  # = Jaccard; the thesis prints 0.90
    assert c.accuracy == pytest.approx(c.jaccard)
    # over the whole array TN counts
    assert M.accuracy(pred, ref) == pytest.approx((199 + 400 - 219) / 400)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.floats(0.05, 0.95), st.floats(0.05, 0.95))
def test_overlap_identities(seed, fp, fr):
    rng = np.random.default_rng(seed)
    p = rng.random((7, 9, 11)) < fp
    r = rng.random((7, 9, 11)) < fr
    if not p.any() or not r.any():
        return
    c = M.confusion(p, r)
    assert c.tp + c.fp + c.fn + c.tn == p.size
    assert M.dice(p, r) == pytest.approx(2 * c.jaccard / (1 + c.jaccard))
    assert M.dice(p, r) == pytest.approx(M.dice(r, p))
    assert M.sensitivity(p, r) == pytest.approx(M.precision(r, p))
    assert M.accuracy(p, r) == pytest.approx(1 - (c.fp + c.fn) / p.size)
    region = rng.random(p.shape) < 0.5
    cr = M.confusion(p, r, region=region)
    assert cr.tp == np.count_nonzero(p & r & region)
    assert cr.tn == np.count_nonzero(~p & ~r & region)
    # independent count via Python sets
    P = set(map(tuple, np.argwhere(p)))
    R = set(map(tuple, np.argwhere(r)))
    assert c.tp == len(P & R) and c.fp == len(P - R) and c.fn == len(R - P)


def _lens_volume(R, d):
    return math.pi * (4 * R + d) * (2 * R - d) ** 2 / 12.0


def _lens_area(R, d):
    return 2 * R**2 * math.acos(d / (2 * R)) - 0.5 * d * math.sqrt(4 * R**2 - d**2)


def test_dice_of_offset_spheres_and_discs():
    R, d, h = 10.0, 4.0, 0.2
    g = np.arange(-16, 16 + 1e-9, h)
    X, Y, Z = np.meshgrid(g, g, g, indexing="ij")
    a = X**2 + Y**2 + Z**2 < R**2
    b = (X - d) ** 2 + Y**2 + Z**2 < R**2
    exact = 2 * _lens_volume(R, d) / (2 * 4 / 3 * math.pi * R**3)
    assert M.dice(a, b) == pytest.approx(exact, rel=3e-3)
    X2, Y2 = np.meshgrid(g, g, indexing="ij")
    a2 = X2**2 + Y2**2 < R**2
    b2 = (X2 - d) ** 2 + Y2**2 < R**2
    exact2 = 2 * _lens_area(R, d) / (2 * math.pi * R**2)
    assert M.dice(a2, b2) == pytest.approx(exact2, rel=3e-3)
    assert M.sensitivity(a2, b2) == pytest.approx(_lens_area(R, d) / (math.pi * R**2), rel=3e-3)


# ---------------------------------------------------------------------------------------------
# surfaces
# ---------------------------------------------------------------------------------------------
def _sphere_mesh(R, centre=(0.0, 0.0, 0.0), h=0.5):
    n = int(math.ceil((R + 2) / h))
    g = np.arange(-n, n + 1) * h
    X, Y, Z = np.meshgrid(g, g, g, indexing="ij")
    sdf = np.sqrt(X**2 + Y**2 + Z**2) - R
    v, f, _, _ = marching_cubes(sdf, 0.0, spacing=(h, h, h))
    return v - n * h + np.asarray(centre), f


def test_concentric_spheres_surface_distance():
    va, fa = _sphere_mesh(8.0)
    vb, fb = _sphere_mesh(9.5)
    sd = M.surface_distances((va, fa), (vb, fb), spacing_mm=1.0)
    # marching cubes on a 0.5 mm grid: facets within ~h^2/(8R) of the spheres
    assert sd.mean_symmetric == pytest.approx(1.5, abs=0.01)
    assert sd.hd95 == pytest.approx(1.5, abs=0.015)
    assert sd.hausdorff == pytest.approx(1.5, abs=0.03)
    same = M.surface_distances((va, fa), (va, fa), spacing_mm=1.0)
    assert same.hausdorff < 1e-9


def test_offset_spheres_mean_distance_against_quadrature():
    R, d = 6.0, 1.0
    va, fa = _sphere_mesh(R)
    vb, fb = _sphere_mesh(R, centre=(d, 0.0, 0.0))
    sd = M.surface_distances((va, fa), (vb, fb), spacing_mm=0.7)
    # analytic: a point of A at polar angle t (from +x) is | |p - cB| - R | from sphere B;
    # area-uniform mean = 1/2 int_0^pi f(t) sin t dt (Gauss-Legendre)
    x, w = np.polynomial.legendre.leggauss(400)
    t = 0.5 * math.pi * (x + 1)
    f = np.abs(np.sqrt(R**2 + d**2 - 2 * R * d * np.cos(t)) - R)
    mean = 0.5 * np.sum(w * f * np.sin(t)) * 0.5 * math.pi
    assert sd.mean_a_to_b == pytest.approx(mean, abs=0.01)
    assert sd.mean_b_to_a == pytest.approx(mean, abs=0.01)
    assert sd.hausdorff == pytest.approx(d, abs=0.02)


def test_mask_surface_distances_spheres_any_affine():
    h = 0.5
    g = np.arange(-14, 14 + 1e-9, h)
    X, Y, Z = np.meshgrid(g, g, g, indexing="ij")
    a = X**2 + Y**2 + Z**2 < 8.0**2
    b = X**2 + Y**2 + Z**2 < 10.0**2
    sd = M.mask_surface_distances(a, b, spacing=(h, h, h))
    # border voxel centres lie within one voxel inside each sphere
    assert sd.mean_symmetric == pytest.approx(2.0, abs=0.5 * h)
    assert M.mask_surface_distances(a, a, spacing=(h, h, h)).hausdorff == 0.0
    # an affine with rotation gives the same distances as plain spacing
    rot = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    aff = np.eye(4)
    aff[:3, :3] = rot * h
    aff[:3, 3] = (5.0, -3.0, 2.0)
    sd2 = M.mask_surface_distances(a, b, affine=aff)
    assert sd2.mean_symmetric == pytest.approx(sd.mean_symmetric, abs=1e-12)
    assert sd2.hd95 == pytest.approx(sd.hd95, abs=1e-12)


def _dense_triangle_min(p, A, B, C, m=200):
    u, v = np.meshgrid(np.linspace(0, 1, m), np.linspace(0, 1, m), indexing="ij")
    keep = u + v <= 1
    u, v = u[keep], v[keep]
    q = A + u[:, None] * (B - A) + v[:, None] * (C - A)
    return float(np.min(np.linalg.norm(q - p, axis=1)))


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_point_to_mesh_distance_against_dense_sampling(seed):
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(6, 3)) * 3
    f = np.array([[0, 1, 2], [2, 3, 4], [1, 4, 5], [0, 3, 5]])
    pts = rng.normal(size=(8, 3)) * 4
    d = M.points_to_mesh_distance(pts, v, f)
    for p, dp in zip(pts, d):
        approx = min(_dense_triangle_min(p, *v[tri]) for tri in f)
        # the exact distance never exceeds a sampled one, and sampling at 1/200 is close
        assert dp <= approx + 1e-12
        assert approx - dp < 0.06


def test_point_to_mesh_known_regions_and_degenerate_triangles():
    v = np.array([[0.0, 0, 0], [4, 0, 0], [0, 4, 0], [1, 1, 0], [1, 1, 0], [2, 2, 0]])
    f = np.array([[0, 1, 2], [3, 4, 5]])  # the second is degenerate (zero area)
    pts = np.array([[1.0, 1.0, 3.0], [-3.0, -4.0, 0.0], [3.0, 3.0, 0.0], [2.0, -1.0, 0.0]])
    d, q, tri = M.points_to_mesh_distance(pts, v, f, return_closest=True)
    assert d == pytest.approx([3.0, 5.0, math.sqrt(2.0), 1.0])
    assert np.allclose(q[0], [1, 1, 0]) and np.allclose(q[1], [0, 0, 0])


def test_polyline_distance():
    P = np.array([[0.0, 0, 0], [10, 0, 0], [10, 10, 0]])
    pts = np.array([[5.0, 3.0, 0.0], [12.0, 5.0, 4.0], [-3.0, 0.0, 4.0], [11.0, 12.0, 0.0]])
    d, s = M.points_to_polyline_distance(pts, P, return_parameter=True)
    assert d == pytest.approx([3.0, math.hypot(2, 4), 5.0, math.hypot(1, 2)])
    assert s == pytest.approx([5.0, 15.0, 0.0, 20.0])


def test_sample_mesh_area_and_weighted_percentile():
    va, fa = _sphere_mesh(6.0)
    pts, w = M.sample_mesh(va, fa, spacing_mm=0.3)
    A, B, C = va[fa[:, 0]], va[fa[:, 1]], va[fa[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(B - A, C - A), axis=1).sum()
    assert w.sum() == pytest.approx(area, rel=1e-12)
    assert area == pytest.approx(4 * math.pi * 36, rel=0.01)
    sd = M.SurfaceDistances(np.arange(10.0), np.arange(10.0, 20.0), np.ones(10), np.ones(10))
    assert sd.hd95 == pytest.approx(np.percentile(np.arange(20.0), 95))


def test_distances_to_phantom_truth():
    from aortaiga.imaging.phantom import make_phantom

    _, truth = make_phantom(shape=(64, 80, 80), spacing=(4.0, 3.2, 3.2), noise=0.0)
    pts, nrm, s = truth.surface_points(step_mm=1.5)
    td = M.distances_to_truth(pts + 0.3 * nrm, truth)
    summ = td.summary()
    assert summ["all"]["median"] == pytest.approx(0.3, abs=2e-3)
    for seg in ("ascending", "arch", "descending"):
        assert summ[seg]["n"] > 0
    assert summ["coverage"] == 1.0
    assert np.all(td.signed > 0)
    cl = M.centerline_distance(truth.aorta.points[::10] + [0.2, 0.0, 0.0], truth)
    assert cl["max"] <= 0.2 + 1e-9 and cl["mean"] > 0.1


def test_bad_input():
    a = np.zeros((5, 5, 5), bool)
    b = np.zeros((5, 5, 4), bool)
    with pytest.raises(MetricError, match="shape"):
        M.dice(a, b)
    with pytest.raises(EmptyMaskError):
        M.dice(a, a)
    with pytest.raises(EmptyMaskError, match="reference"):
        M.sensitivity(a, a)
    with pytest.raises(EmptyMaskError):
        M.mask_surface_distances(a, a)
    with pytest.raises(MetricError, match="boolean"):
        M.dice(np.full((2, 2), 0.5), np.ones((2, 2), bool))
    with pytest.raises(MetricError, match="faces"):
        M.points_to_mesh_distance(np.zeros((1, 3)), np.zeros((3, 3)), np.array([[0, 1, 5]]))
    with pytest.raises(MetricError, match="NaN"):
        M.points_to_mesh_distance(np.full((1, 3), np.nan), np.eye(3), np.array([[0, 1, 2]]))
    with pytest.raises(EmptyMaskError):
        M.points_to_mesh_distance(np.zeros((1, 3)), np.eye(3), np.zeros((0, 3), int))
    with pytest.raises(MetricError, match="region"):
        M.confusion(a, a, region="everything")
    assert issubclass(MetricError, InputError)
