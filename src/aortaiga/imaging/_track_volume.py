"""The tracker's volume handling: the axial stack it runs on, and its mask back on the grid of
the volume that was given (see :mod:`aortaiga.imaging.track`)."""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from ..errors import InputError, SeedError, TrackingError
from .volume import Volume, apply_affine


def is_axial(volume: Volume) -> bool:
    """The volume is already an axial stack (as ``to_axial`` makes): array axes 0, 1, 2 run along
    LPS +S, +P, +L."""
    d = volume.directions
    return bool(
        np.allclose(d[:, 0], [0, 0, 1], atol=1e-6)
        and np.allclose(d[:, 1], [0, 1, 0], atol=1e-6)
        and np.allclose(d[:, 2], [1, 0, 0], atol=1e-6)
    )


def axial_stack(volume: Volume) -> Volume:
    """``volume`` itself when it is axial, else :func:`~aortaiga.imaging.reformat.to_axial` of it."""
    if is_axial(volume):
        return volume
    from .reformat import to_axial  # helper module of the loader stage

    return to_axial(volume)


def to_given_grid(mask_ax: np.ndarray, ax: Volume, given: Volume) -> np.ndarray:
    """The axial-grid mask on the given volume's grid: an exact axis permutation/flip when the
    two grids share voxel centres (``to_axial`` of axis-aligned data), else linear resampling."""
    if ax is given:
        return mask_ax
    M = np.linalg.inv(ax.affine) @ given.affine  # given index -> axial index
    R = M[:3, :3]
    P = np.rint(R)
    if np.allclose(R, P, atol=1e-6) and np.allclose(np.abs(P).sum(axis=0), 1) and np.allclose(
        M[:3, 3], np.rint(M[:3, 3]), atol=1e-6
    ):
        # axial axis i = sum_j P[i, j] * given axis j + offset_i
        order = [int(np.argmax(np.abs(P[:, j]))) for j in range(3)]  # given axis j -> axial axis
        out = np.transpose(mask_ax, order)
        for j in range(3):
            if P[order[j], j] < 0:
                out = np.flip(out, axis=j)
        if out.shape == given.shape:
            return np.ascontiguousarray(out)
    idx = np.indices(given.shape).reshape(3, -1).T.astype(np.float64)
    ax_idx = apply_affine(M, idx)
    out = ndimage.map_coordinates(mask_ax.astype(np.float32), ax_idx.T, order=1, mode="constant", cval=0.0)
    return (out >= 0.5).reshape(given.shape)


def checked_seed(volume: Volume, seed_lps, seed_index, caller: str) -> np.ndarray:
    """The seed given to ``caller`` (``seed_lps`` or ``seed_index``) as ``(3,)`` LPS mm.

    Raises:
        InputError: ``volume`` is no :class:`Volume`.
        SeedError: not exactly one of the two given, not 3 finite numbers, or outside the volume.
        TrackingError: the volume is too small to track a vessel.
    """
    if not isinstance(volume, Volume):
        raise InputError(f"{caller} needs an aortaiga Volume, got {type(volume).__name__}")
    if (seed_lps is None) == (seed_index is None):
        raise SeedError("give exactly one of seed_lps (LPS mm) or seed_index (array index)")
    if seed_lps is None:
        seed_lps = volume.index_to_lps(np.asarray(seed_index, np.float64).reshape(3))
    seed = np.asarray(seed_lps, np.float64).reshape(-1)
    if seed.shape != (3,) or not np.all(np.isfinite(seed)):
        raise SeedError(f"the seed must be 3 finite numbers, got {seed_lps!r}")
    if min(volume.shape) < 5:
        raise TrackingError(
            f"the volume {volume.shape} is too small to track a vessel (need >= 5 voxels along every "
            "axis); load the whole series"
        )
    if not volume.contains_index(volume.lps_to_index(seed)):
        raise SeedError(
            f"the seed {np.round(seed, 1).tolist()} (LPS mm) lies outside the volume; give a point inside "
            "the descending aorta"
        )
    return seed
