"""Reformat volumes: exact axis permutations, LPS-aligned axial stacks, 8-bit scaling.

The axial stack of :func:`to_axial` has array axes ``(slice, row, column)`` =
``(+z inferior->superior, +y anterior->posterior, +x right->left)`` in LPS, the layout the
reference method works on (it segments axial slices even when the acquisition is coronal).

* A volume whose axes are already a signed permutation of the LPS axes (axial, coronal,
  sagittal acquisitions; NIfTI/MetaImage files in any axis order) is only transposed and
  flipped: no interpolation, voxel values identical, and the affine is the original one
  re-indexed (exact, not snapped to the axes).
* An oblique volume is resampled (``scipy.ndimage.map_coordinates``) onto an LPS-aligned grid
  that covers the volume's voxel centres, with each LPS axis taking the native spacing of the
  volume axis closest to it.
"""

from __future__ import annotations

import itertools
from typing import Sequence

import numpy as np
import numpy.typing as npt
from jaxtyping import Float

from ..errors import InputError
from .volume import Volume

__all__ = [
    "permute_axes",
    "lps_permutation",
    "to_axial",
    "resample_to_grid",
    "minmax_to_uint8",
    "uint8_to_intensity",
]

# Array axis a of an axial stack runs along LPS axis _AXIAL_LPS[a] (z, y, x).
_AXIAL_LPS = (2, 1, 0)
# Fractional-index tolerance for points on the boundary of a source grid.
_EDGE = 1e-6


def permute_axes(volume: Volume, axes: Sequence[int], flip: Sequence[bool] = (False, False, False)) -> Volume:
    """Exact re-indexing: new axis ``a`` is old axis ``axes[a]``, reversed where ``flip[a]``.

    The voxel values are moved, never interpolated, and the affine is updated so that every
    voxel keeps its LPS position exactly.

    Args:
        volume: any :class:`Volume`.
        axes: a permutation of ``(0, 1, 2)``.
        flip: per *new* axis, whether to reverse it.
    """
    axes = tuple(int(a) for a in axes)
    if sorted(axes) != [0, 1, 2]:
        raise InputError(f"axes must be a permutation of (0, 1, 2), got {axes}")
    flip = tuple(bool(f) for f in flip)
    if len(flip) != 3:
        raise InputError(f"flip needs 3 booleans, got {flip}")
    arr = np.transpose(volume.array, axes)
    slices = tuple(slice(None, None, -1) if f else slice(None) for f in flip)
    arr = arr[slices]
    # new index i -> old index j: j[axes[a]] = i[a] (or n_a - 1 - i[a] when flipped).
    m = np.zeros((4, 4))
    m[3, 3] = 1.0
    for a, (old, f) in enumerate(zip(axes, flip)):
        if f:
            m[old, a] = -1.0
            m[old, 3] = arr.shape[a] - 1
        else:
            m[old, a] = 1.0
    affine = volume.affine @ m
    return Volume(
        array=np.ascontiguousarray(arr),
        affine=affine,
        modality=volume.modality,
        manufacturer=volume.manufacturer,
        series_description=volume.series_description,
        series_uid=volume.series_uid,
        meta=dict(volume.meta),
    )


def lps_permutation(
    volume: Volume, target_lps: Sequence[int] = _AXIAL_LPS, tol: float = 1e-4
) -> tuple[tuple[int, int, int], tuple[bool, bool, bool]] | None:
    """``(axes, flip)`` for :func:`permute_axes` such that new axis ``a`` runs along
    ``+LPS[target_lps[a]]``, or ``None`` when the volume's axes are not within ``tol`` (in
    direction-cosine components) of a signed permutation of the LPS axes."""
    d = volume.directions  # columns: unit LPS direction of each array axis
    axes, flip = [], []
    for lps_axis in target_lps:
        old = int(np.argmax(np.abs(d[lps_axis])))
        unit = np.zeros(3)
        unit[lps_axis] = np.sign(d[lps_axis, old])
        if np.max(np.abs(d[:, old] - unit)) > tol:
            return None
        axes.append(old)
        flip.append(bool(d[lps_axis, old] < 0))
    if sorted(axes) != [0, 1, 2]:
        return None
    return tuple(axes), tuple(flip)


def _native_spacing_per_lps(volume: Volume) -> np.ndarray:
    """Spacing for LPS axes x, y, z: the spacing of the volume axis assigned to each, choosing
    the assignment (a permutation) that maximises the product of |direction cosines|."""
    d = np.abs(volume.directions)
    best, best_score = None, -1.0
    for perm in itertools.permutations(range(3)):  # perm[lps] = volume axis
        score = float(np.prod([d[lps, perm[lps]] for lps in range(3)]))
        if score > best_score:
            best, best_score = perm, score
    return np.array([volume.spacing[best[lps]] for lps in range(3)])


def resample_to_grid(
    volume: Volume,
    affine: Float[npt.ArrayLike, "4 4"],
    shape: Sequence[int],

    order: int = 1,
    fill: float | None = None,
    slab_voxels: int = 4_000_000,
) -> Volume:
    """Resample ``volume`` onto the grid ``(affine, shape)`` (index -> LPS mm).

    Uses ``scipy.ndimage.map_coordinates`` (spline order ``order``; the spline prefilter is
    applied once for ``order > 1``) in slabs of about ``slab_voxels`` target voxels to bound
    memory. Points outside the source grid get ``fill`` (default: the volume minimum).
    """
    from scipy import ndimage

    shape = tuple(int(s) for s in shape)
    affine = np.asarray(affine, dtype=np.float64)
    src = np.asarray(volume.array, dtype=np.float64)
    if fill is None:
        fill = float(np.min(src))
    if order > 1:
        src = ndimage.spline_filter(src, order=order, output=np.float64)
    to_src = np.linalg.inv(volume.affine) @ affine  # target index -> source index
    out = np.empty(shape, dtype=np.float64)
    per_slice = max(1, shape[1] * shape[2])
    step = max(1, slab_voxels // per_slice)
    j, k = np.meshgrid(np.arange(shape[1], dtype=np.float64), np.arange(shape[2], dtype=np.float64), indexing="ij")
    for start in range(0, shape[0], step):
        i = np.arange(start, min(shape[0], start + step), dtype=np.float64)
        idx = np.stack(np.broadcast_arrays(i[:, None, None], j[None], k[None]), axis=0).reshape(3, -1)
        coords = to_src[:3, :3] @ idx + to_src[:3, 3:4]
        # Target points on the source's boundary voxel centres may fall 1e-15 outside by
        # round-off; snap them in so they are interpolated rather than filled.
        upper = np.asarray(volume.shape, dtype=np.float64)[:, None] - 1.0
        coords = np.where((coords < 0) & (coords > -_EDGE), 0.0, coords)
        coords = np.where((coords > upper) & (coords < upper + _EDGE), upper, coords)
        out[start : start + len(i)] = ndimage.map_coordinates(
            src, coords, order=order, mode="constant", cval=fill, prefilter=False
        ).reshape(len(i), shape[1], shape[2])
    dtype = volume.array.dtype if np.issubdtype(volume.array.dtype, np.floating) else np.float32
    return Volume(
        array=out.astype(dtype, copy=False),
        affine=affine,
        modality=volume.modality,
        manufacturer=volume.manufacturer,
        series_description=volume.series_description,
        series_uid=volume.series_uid,
        meta={**volume.meta, "resampled_from_affine": volume.affine.tolist(), "interpolation_order": order},
    )


def to_axial(volume: Volume, order: int = 1, *, fill: float | None = None, tol: float = 1e-4) -> Volume:
    """The volume as an LPS-aligned axial stack: array ``(z, y, x)`` = (slice inferior ->
    superior, row anterior -> posterior, column right -> left).

    Args:
        volume: any :class:`Volume`.
        order: spline order for oblique volumes (1 = trilinear); unused for permutations.
        fill: value outside the source grid for oblique volumes (default: the minimum).
        tol: how far (direction-cosine components) axes may be from the LPS axes to be treated
            as a permutation (transpose/flip only, exact).

    Returns:
        A :class:`Volume`; ``meta["axial_reformat"]`` is ``"permutation"`` (values untouched,
        affine exact) or ``"resampled"`` (interpolated onto a grid with the native spacings that
        covers every voxel centre of the source).
    """
    perm = lps_permutation(volume, _AXIAL_LPS, tol)
    if perm is not None:
        out = permute_axes(volume, *perm)
        out.meta["axial_reformat"] = "permutation"
        return out
    if order < 0 or order > 5:
        raise InputError(f"interpolation order must be 0..5, got {order}")
    spacing_xyz = _native_spacing_per_lps(volume)
    n = np.asarray(volume.shape) - 1
    corners = np.array(list(itertools.product(*[(0, m) for m in n])), dtype=np.float64)
    lps = volume.index_to_lps(corners)
    lo, hi = lps.min(axis=0), lps.max(axis=0)
    counts = np.floor((hi - lo) / spacing_xyz + 1e-9).astype(int) + 1  # x, y, z
    affine = np.zeros((4, 4))
    affine[3, 3] = 1.0
    for a, lps_axis in enumerate(_AXIAL_LPS):
        affine[lps_axis, a] = spacing_xyz[lps_axis]
    affine[:3, 3] = lo
    shape = tuple(int(counts[lps_axis]) for lps_axis in _AXIAL_LPS)
    out = resample_to_grid(volume, affine, shape, order=order, fill=fill)
    out.meta["axial_reformat"] = "resampled"
    return out


def minmax_to_uint8(volume: Volume, lo: float | None = None, hi: float | None = None) -> Volume:
    """Linear min-max scaling to 8 bit, ``round(255 (v - lo) / (hi - lo))`` clipped to 0..255
    (the reference scales 12/16-bit data to [0, 255]).

    ``lo``/``hi`` default to the volume's minimum/maximum; they are stored in
    ``meta["uint8_range"]`` so that :func:`uint8_to_intensity` can map back.
    """
    arr = np.asarray(volume.array, dtype=np.float64)
    lo = float(np.min(arr)) if lo is None else float(lo)
    hi = float(np.max(arr)) if hi is None else float(hi)
    if not (np.isfinite(lo) and np.isfinite(hi)) or hi <= lo:
        raise InputError(
            f"cannot min-max scale: the intensity range [{lo}, {hi}] is empty (a constant image?); "
            "give lo < hi explicitly"
        )
    scaled = np.clip(np.rint((arr - lo) * (255.0 / (hi - lo))), 0, 255).astype(np.uint8)
    return volume.with_array(scaled, uint8_range=(lo, hi))


def uint8_to_intensity(volume: Volume) -> Volume:
    """Inverse of :func:`minmax_to_uint8` (to within half a gray step): ``lo + v (hi - lo) / 255``
    as float32, using ``meta["uint8_range"]``."""
    if "uint8_range" not in volume.meta:
        raise InputError("this volume was not made by minmax_to_uint8 (no meta['uint8_range'])")
    lo, hi = volume.meta["uint8_range"]
    arr = lo + np.asarray(volume.array, dtype=np.float64) * ((hi - lo) / 255.0)
    meta = {k: v for k, v in volume.meta.items() if k != "uint8_range"}
    return Volume(
        array=arr.astype(np.float32),
        affine=volume.affine,
        modality=volume.modality,
        manufacturer=volume.manufacturer,
        series_description=volume.series_description,
        series_uid=volume.series_uid,
        meta=meta,
    )
