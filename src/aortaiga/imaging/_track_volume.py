"""The tracker's volume handling: the axial stack it runs on, and its mask back on the grid of
the volume that was given (see :mod:`aortaiga.imaging.track`)."""

from __future__ import annotations

import numpy as np
from scipy import ndimage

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
