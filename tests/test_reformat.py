"""Axial reformatting (exact permutations, resampled oblique volumes) and 8-bit scaling."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from aortaiga.errors import InputError
from aortaiga.imaging import Volume, minmax_to_uint8, permute_axes, resample_to_grid, to_axial, uint8_to_intensity
from aortaiga.imaging.reformat import lps_permutation

SIGNED_PERMUTATIONS = [
    (perm, signs) for perm in itertools.permutations(range(3)) for signs in itertools.product((1.0, -1.0), repeat=3)
]


def _signed_permutation_volume(perm, signs, shape=(4, 5, 6), spacing=(0.7, 1.3, 2.9), origin=(12.5, -7.25, 100.0)):
    arr = np.random.default_rng(0).normal(size=shape)
    aff = np.eye(4)
    aff[:3, :3] = 0.0
    for axis in range(3):  # array axis `axis` runs along LPS axis perm[axis] with sign
        aff[perm[axis], axis] = signs[axis] * spacing[axis]
    aff[:3, 3] = origin
    return Volume(arr, aff)


@pytest.mark.parametrize("perm,signs", SIGNED_PERMUTATIONS)
def test_to_axial_of_any_signed_permutation_is_exact(perm, signs):
    """All 48 axis layouts: values moved without interpolation, each voxel keeps its LPS
    position, and the result's axes are +z, +y, +x."""
    vol = _signed_permutation_volume(perm, signs)
    ax = to_axial(vol)
    assert ax.meta["axial_reformat"] == "permutation"
    np.testing.assert_array_equal(ax.directions, [[0, 0, 1], [0, 1, 0], [1, 0, 0]])
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in ax.shape], indexing="ij"), axis=-1).reshape(-1, 3)
    src = vol.lps_to_index(ax.index_to_lps(idx))
    np.testing.assert_allclose(src, np.rint(src), atol=1e-9)  # lands exactly on source voxels
    src = np.rint(src).astype(int)
    np.testing.assert_array_equal(ax.array.reshape(-1), vol.array[tuple(src.T)])
    assert sorted(ax.shape) == sorted(vol.shape)


def test_permute_axes_keeps_positions_and_axial_stack_is_invariant():
    vol = _signed_permutation_volume((1, 2, 0), (1.0, -1.0, 1.0))
    p = permute_axes(vol, (2, 0, 1), (True, False, True))
    assert p.shape == (vol.shape[2], vol.shape[0], vol.shape[1])
    # voxel (i, j, k) of p is voxel (j, n1-1-k, n2-1-i) of vol ... at the same LPS position
    n = vol.shape
    for i, j, k in [(0, 0, 0), (1, 2, 3), (5, 3, 4)]:
        old = (j, n[1] - 1 - k, n[2] - 1 - i)
        assert p.array[i, j, k] == vol.array[old]
        np.testing.assert_allclose(p.index_to_lps([i, j, k]), vol.index_to_lps(old), atol=1e-12)
    a, b = to_axial(vol), to_axial(p)
    np.testing.assert_array_equal(a.array, b.array)
    np.testing.assert_allclose(a.affine, b.affine, atol=1e-12)
    with pytest.raises(InputError):
        permute_axes(vol, (0, 0, 1))


def test_near_aligned_volume_keeps_its_exact_affine():
    """Direction cosines a few 1e-6 off the axes (as DICOM decimal strings give) still count as a
    permutation; the affine is re-indexed, not snapped."""
    vol = _signed_permutation_volume((0, 1, 2), (1.0, 1.0, 1.0))
    aff = vol.affine.copy()
    aff[1, 0] = 3e-6
    vol = Volume(vol.array, aff)
    ax = to_axial(vol)
    assert ax.meta["axial_reformat"] == "permutation"
    np.testing.assert_allclose(ax.index_to_lps([[1, 2, 3]]), vol.index_to_lps([[3, 2, 1]]), atol=1e-12)
    assert lps_permutation(vol, tol=1e-7) is None


@settings(max_examples=25, deadline=None)
@given(
    angles=st.lists(st.floats(-170, 170), min_size=3, max_size=3).filter(lambda a: max(abs(x) for x in a) > 5),
    spacing=st.lists(st.floats(0.5, 3.0), min_size=3, max_size=3),
    coef=st.lists(st.floats(-3, 3), min_size=4, max_size=4),
)
def test_oblique_resampling_is_exact_for_linear_images_and_covers_the_volume(angles, spacing, coef):
    """Trilinear interpolation reproduces a linear intensity f(p) = c . p + d exactly, so every
    resampled voxel inside the source grid must equal f at its LPS position; the grid covers all
    source voxel centres with the native spacings."""
    rot = Rotation.from_euler("xyz", angles, degrees=True).as_matrix()
    aff = np.eye(4)
    aff[:3, :3] = rot @ np.diag(spacing)
    aff[:3, 3] = [5.0, -3.0, 40.0]
    shape = (7, 8, 9)
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), axis=-1)
    c, d = np.array(coef[:3]), coef[3]
    vol = Volume(idx @ (aff[:3, :3].T @ c) + (aff[:3, 3] @ c + d), aff)
    # whole right angles (hypothesis found 0, 0, 90) make a signed permutation of the axes,
    # which to_axial permutes instead of resampling (tested above)
    assume(lps_permutation(vol) is None)
    ax = to_axial(vol, order=1, fill=np.nan)
    assert ax.meta["axial_reformat"] == "resampled"
    np.testing.assert_array_equal(ax.directions, [[0, 0, 1], [0, 1, 0], [1, 0, 0]])
    out_idx = np.stack(np.meshgrid(*[np.arange(n) for n in ax.shape], indexing="ij"), axis=-1).reshape(-1, 3)
    lps = ax.index_to_lps(out_idx)
    inside = np.all((vol.lps_to_index(lps) >= 0) & (vol.lps_to_index(lps) <= np.array(shape) - 1), axis=1)
    # A thin box rotated inside its axis-aligned bounding box can fill as little as ~10% of it
    # (hypothesis found 10.0% exactly); what matters is that the exactness check is not vacuous.
    assert inside.sum() >= max(50, 0.03 * inside.size)
    np.testing.assert_allclose(ax.array.reshape(-1)[inside], lps[inside] @ c + d, atol=1e-8)
    # coverage: every source voxel centre lies inside the new grid's box
    corners = vol.index_to_lps(np.array(list(itertools.product(*[(0, n - 1) for n in shape]))))
    ci = ax.lps_to_index(corners)
    assert np.all(ci >= -1e-9) and np.all(ci <= np.array(ax.shape) - 1 + 1.0)
    # (compared to round-off: rounding to 12 digits split two equal spacings at a rounding edge)
    np.testing.assert_allclose(np.sort(ax.spacing), np.sort(spacing), rtol=1e-12, atol=0)


def test_resample_to_grid_cubic_and_slabs_agree_with_one_shot():
    rng = np.random.default_rng(2)
    vol = Volume(rng.normal(size=(10, 11, 12)), np.diag([1.0, 1.0, 1.0, 1.0]))
    target = np.eye(4)
    target[:3, :3] = Rotation.from_euler("z", 17, degrees=True).as_matrix() * 0.9
    target[:3, 3] = 2.0
    a = resample_to_grid(vol, target, (8, 9, 7), order=3, slab_voxels=50)
    b = resample_to_grid(vol, target, (8, 9, 7), order=3, slab_voxels=10**9)
    np.testing.assert_array_equal(a.array, b.array)
    from scipy import ndimage

    idx = np.stack(np.meshgrid(*[np.arange(n) for n in (8, 9, 7)], indexing="ij"), axis=0).reshape(3, -1)
    coords = target[:3, :3] @ idx + target[:3, 3:4]
    ref = ndimage.map_coordinates(vol.array, coords, order=3, mode="constant", cval=vol.array.min())
    np.testing.assert_allclose(a.array.reshape(-1), ref, atol=1e-12)


def test_vmtk_mra_axial_stack(shared_data):
    """The coronal VMTK MRA's header puts k along +z: its axial stack is a pure flip of i and j."""
    from aortaiga.imaging import load_volume

    vol = load_volume(shared_data / "vmtk-aorta-mra" / "aorta.mha")
    ax = to_axial(vol)
    assert ax.meta["axial_reformat"] == "permutation" and ax.shape == (34, 393, 157)
    np.testing.assert_array_equal(ax.array, vol.array[:, ::-1, ::-1])
    np.testing.assert_allclose(ax.index_to_lps([0, 0, 0]), vol.index_to_lps([0, 392, 156]), atol=1e-9)


def test_minmax_to_uint8_and_back():
    rng = np.random.default_rng(1)
    arr = rng.uniform(-1024, 3071, size=(3, 20, 20))
    arr[0, 0, 0], arr[0, 0, 1] = -1024.0, 3071.0
    vol = Volume(arr, np.eye(4))
    u8 = minmax_to_uint8(vol)
    assert u8.array.dtype == np.uint8 and u8.array.min() == 0 and u8.array.max() == 255
    np.testing.assert_array_equal(u8.affine, vol.affine)
    np.testing.assert_array_equal(u8.array, np.rint((arr + 1024) / 4095 * 255).astype(np.uint8))
    back = uint8_to_intensity(u8)
    assert np.max(np.abs(back.array - arr)) <= 0.5 * 4095 / 255 + 1e-3
    clipped = minmax_to_uint8(vol, lo=0, hi=1000)
    assert clipped.array[0, 0, 0] == 0 and clipped.array[0, 0, 1] == 255
    with pytest.raises(InputError, match="constant"):
        minmax_to_uint8(Volume(np.ones((2, 2, 2)), np.eye(4)))
    with pytest.raises(InputError, match="minmax_to_uint8"):
        uint8_to_intensity(vol)
