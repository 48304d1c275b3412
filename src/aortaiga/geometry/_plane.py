"""A crop of the image (and mask) around the centerline, sampled at LPS mm points.

Self-contained (numpy, scipy.ndimage): the section sampler of :mod:`aortaiga.geometry.sections`
asks it for values at in-plane grid points and at ray points, nothing else.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy import ndimage as _ndi

from ..errors import GeometryError

__all__ = ["CropSampler", "make_crop_sampler"]


@dataclasses.dataclass(frozen=True, eq=False)
class CropSampler:
    """Crop of the image (and mask) around the centerline, indexed in LPS mm.

    Attributes:
        image: the intensity crop (a view at ``order <= 1``; its spline coefficients above),
            or ``None``.
        mask: the mask crop as ``uint8`` (a view of the boolean mask), or ``None``.
        inv: ``(4, 4)`` LPS mm -> crop index.
        order: interpolation order of ``image``.
        shape: the crop's shape.
    """

    image: np.ndarray | None
    mask: np.ndarray | None
    inv: np.ndarray
    order: int
    shape: tuple

    def sample(self, arr, pts, order):
        """``arr`` (``image`` or ``mask``) at the LPS mm points ``pts`` ``(..., 3)`` with
        interpolation ``order``; NaN outside the crop. Shape ``pts.shape[:-1]``, float64."""
        idx = pts @ self.inv[:3, :3].T + self.inv[:3, 3]
        # ndimage interpolates in double whatever the input type: asking for float64 output
        # gives the same values as a float64 copy of the crop would, without the copy.
        vals = _ndi.map_coordinates(arr, idx.reshape(-1, 3).T, order=order, mode="constant",
                                    cval=np.nan, prefilter=False, output=np.float64)
        return vals.reshape(pts.shape[:-1])


def make_crop_sampler(image, mask, affine, centres, radius_bound, order) -> CropSampler:
    """Crop of ``image`` and/or ``mask`` (3D arrays on the grid of the ``(4, 4)`` ``affine``)
    around the ``centres`` ``(S, 3)`` LPS mm, ``radius_bound`` mm plus 4 voxels wide. At ``order <= 1`` the image and mask are sampled in place
    (views of the crop: no copy of ~10^7 voxels); higher orders need the spline coefficients."""
    ref = image if image is not None else mask
    inv_full = np.linalg.inv(affine)
    idx = centres @ inv_full[:3, :3].T + inv_full[:3, 3]
    spacing = np.linalg.norm(affine[:3, :3], axis=0)
    pad = radius_bound / spacing + 4
    lo = np.maximum(np.floor(idx.min(axis=0) - pad).astype(int), 0)
    hi = np.minimum(np.ceil(idx.max(axis=0) + pad).astype(int) + 1, np.asarray(ref.shape))
    if np.any(hi <= lo):
        raise GeometryError("the centerline lies outside the image volume")
    sl = tuple(slice(a, b) for a, b in zip(lo, hi))
    shift = np.eye(4)
    shift[:3, 3] = -lo
    inv = shift @ inv_full
    img = None
    if image is not None:
        img = image[sl]
        if img.dtype == bool:
            img = img.view(np.uint8)
        elif img.dtype.kind not in "iuf" or img.dtype == np.float16:  # types ndimage refuses
            img = np.asarray(img, dtype=np.float64)
        if order > 1:
            img = _ndi.spline_filter(np.asarray(img, dtype=np.float64), order=order, mode="mirror")
    msk = None if mask is None else np.asarray(mask[sl], dtype=bool).view(np.uint8)
    return CropSampler(img, msk, inv, order, img.shape if img is not None else msk.shape)

