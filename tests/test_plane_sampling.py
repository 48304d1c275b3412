"""aortaiga._plane_sampling: the one plane sampler of the tracker and the geometry's sections
gives, bit for bit, what each of them computed with its own sampler before."""

import numpy as np
import pytest
from scipy import ndimage

from aortaiga._plane_sampling import PlaneSampler, crop_around, sampling_array
from aortaiga.errors import GeometryError


def _affine():
    rng = np.random.default_rng(3)
    A = np.diag([0.8, 0.9, 1.7]) @ np.linalg.qr(rng.normal(size=(3, 3)))[0]
    M = np.eye(4)
    M[:3, :3] = A
    M[:3, 3] = [-40.0, 12.5, 300.0]
    return M


def _image(dtype=np.float32):
    rng = np.random.default_rng(7)
    return ndimage.gaussian_filter(rng.normal(size=(30, 34, 26)), 2.0).astype(dtype)


def test_tracker_plane_as_before():
    # the tracker's own sampler: broadcast affine, order 1, mode "nearest", the image's dtype
    img, M = _image(), _affine()
    inv = np.linalg.inv(M)
    sampler = PlaneSampler(img, inv, step_mm=0.7, smoothing_mm=0.4)
    centre = M[:3, :3] @ np.array([15.0, 17.0, 13.0]) + M[:3, 3]
    normal, u_hint = np.array([0.2, -0.3, 1.0]), np.array([0.0, 1.0, 0.0])
    s = sampler.plane(centre, normal, u_hint, 9.0)

    t = normal / np.linalg.norm(normal)
    u = u_hint - np.dot(u_hint, t) * t
    u /= np.linalg.norm(u)
    w = np.cross(t, u)
    n = int(np.ceil(9.0 / 0.7))
    a = np.arange(-n, n + 1) * 0.7
    pts = (centre + a[:, None, None] * u + a[None, :, None] * w).reshape(-1, 3)
    idx = np.empty(pts.shape)
    for i in range(3):
        idx[:, i] = pts[:, 0] * inv[i, 0] + pts[:, 1] * inv[i, 1] + pts[:, 2] * inv[i, 2] + inv[i, 3]
    vals = ndimage.map_coordinates(img, idx.T, order=1, mode="nearest").reshape(2 * n + 1, 2 * n + 1)
    vals = ndimage.gaussian_filter(vals, 0.4 / 0.7, mode="nearest")
    out = np.any((idx < -0.5) | (idx > np.asarray(img.shape) - 0.5), axis=-1).reshape(vals.shape)

    assert s.values.dtype == np.float32 and s.half_width_px == n
    np.testing.assert_array_equal(s.values, vals)
    np.testing.assert_array_equal(s.outside, out)
    np.testing.assert_array_equal(s.u, u)
    np.testing.assert_array_equal(s.w, w)
    rc = np.array([3.25, 20.5])
    np.testing.assert_array_equal(s.to_lps(rc), centre + (rc[0] - n) * 0.7 * u + (rc[1] - n) * 0.7 * w)


@pytest.mark.parametrize("order", [1, 3])
def test_geometry_crop_sampling_as_before(order):
    # the geometry's sampler: a crop around the centres, matmul affine, NaN outside, float64
    img, M = _image(np.float32), _affine()
    centres = (M[:3, :3] @ np.array([[10.0, 12, 8], [18, 20, 15]]).T).T + M[:3, 3]
    sl, inv = crop_around(img.shape, M, centres, 6.0)
    crop = img[sl] if order <= 1 else ndimage.spline_filter(np.asarray(img[sl], np.float64), order=order, mode="mirror")
    sampler = PlaneSampler(crop, inv, order=order, mode="constant", cval=np.nan, prefilter=False,
                           output=np.float64, index_by_matmul=True)
    pts = centres[0] + np.random.default_rng(1).normal(scale=8.0, size=(5, 7, 3))
    got = sampler.sample(pts)

    inv_full = np.linalg.inv(M)
    idx = centres @ inv_full[:3, :3].T + inv_full[:3, 3]
    pad = 6.0 / np.linalg.norm(M[:3, :3], axis=0) + 4
    lo = np.maximum(np.floor(idx.min(axis=0) - pad).astype(int), 0)
    shift = np.eye(4)
    shift[:3, 3] = -lo
    ref_inv = shift @ inv_full
    ix = pts @ ref_inv[:3, :3].T + ref_inv[:3, 3]
    ref = ndimage.map_coordinates(crop, ix.reshape(-1, 3).T, order=order, mode="constant", cval=np.nan,
                                  prefilter=False, output=np.float64).reshape(pts.shape[:-1])
    np.testing.assert_array_equal(inv, ref_inv)
    np.testing.assert_array_equal(got, ref)
    assert got.dtype == np.float64 and np.isnan(got).any() and np.isfinite(got).any()
    # a second array (the mask) through the same crop, at its own order
    mask = (img[sl] > 0).view(np.uint8)
    np.testing.assert_array_equal(sampler.sample(pts, mask, 1), ndimage.map_coordinates(
        mask, ix.reshape(-1, 3).T, order=1, mode="constant", cval=np.nan, prefilter=False,
        output=np.float64).reshape(pts.shape[:-1]))


def test_crop_outside_the_image():
    M = _affine()
    with pytest.raises(GeometryError):
        crop_around((30, 34, 26), M, np.array([[1e5, 1e5, 1e5]]), 5.0)


def test_with_step_keeps_the_rest():
    s = PlaneSampler(_image(), np.eye(4), step_mm=1.0, smoothing_mm=0.5)
    t = s.with_step(2.0)
    assert t.step_mm == 2.0 and t.smoothing_mm == 0.5 and t.image is s.image and s.step_mm == 1.0


@pytest.mark.parametrize("dtype, order", [(bool, 1), (np.float16, 1), (np.int16, 1), (np.float32, 1), (np.float32, 3)])
def test_sampling_array_as_before(dtype, order):
    img = _image(np.float32)
    crop = (img > 0) if dtype is bool else img.astype(dtype)
    ref = crop
    if ref.dtype == bool:
        ref = ref.view(np.uint8)
    elif ref.dtype.kind not in "iuf" or ref.dtype == np.float16:
        ref = np.asarray(ref, dtype=np.float64)
    if order > 1:
        ref = ndimage.spline_filter(np.asarray(ref, dtype=np.float64), order=order, mode="mirror")
    got = sampling_array(crop, order)
    assert got.dtype == ref.dtype
    np.testing.assert_array_equal(got, ref)
    if order <= 1 and dtype in (bool, np.float32):
        assert np.shares_memory(got, crop)  # a view, not a copy
