"""A crop of the image (and mask) around the centerline, sampled at LPS mm points.

The section sampler of :mod:`aortaiga.geometry.sections` asks it for values at in-plane grid
points and at ray points, nothing else. The crop and the interpolation are the shared
:class:`aortaiga._plane_sampling.PlaneSampler` (the tracker's too), set up as the sections have
always sampled: zero-order spline coefficients read in place, NaN outside the crop.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .._plane_sampling import PlaneSampler, crop_around, sampling_array

__all__ = ["CropSampler", "make_crop_sampler"]


@dataclasses.dataclass(frozen=True, eq=False)
class CropSampler:
    """Crop of the image (and mask) around the centerline, indexed in LPS mm.

    Attributes:
        image: the intensity crop (a view at ``order <= 1``; its spline coefficients above),
            or ``None``.
        mask: the mask crop as ``uint8`` (a view of the boolean mask), or ``None``.
        sampler: the :class:`PlaneSampler` over the crop (LPS mm -> crop index, NaN outside).
        order: interpolation order of ``image``.
        shape: the crop's shape.
    """

    image: np.ndarray | None
    mask: np.ndarray | None
    sampler: PlaneSampler
    order: int
    shape: tuple

    def sample(self, arr, pts, order):
        """``arr`` (``image`` or ``mask``) at the LPS mm points ``pts`` ``(..., 3)`` with
        interpolation ``order``; NaN outside the crop. Shape ``pts.shape[:-1]``, float64."""
        return self.sampler.sample(pts, arr, order)


def make_crop_sampler(image, mask, affine, centres, radius_bound, order) -> CropSampler:
    """Crop of ``image`` and/or ``mask`` (3D arrays on the grid of the ``(4, 4)`` ``affine``)
    around the ``centres`` ``(S, 3)`` LPS mm, ``radius_bound`` mm plus 4 voxels wide. At
    ``order <= 1`` the image and mask are sampled in place (views of the crop, no copy of the
    volume); higher orders need the spline coefficients.

    Raises:
        GeometryError: the centres lie outside the image.
    """
    ref = image if image is not None else mask
    sl, inv = crop_around(ref.shape, affine, centres, radius_bound)
    img = None if image is None else sampling_array(image[sl], order)
    msk = None if mask is None else np.asarray(mask[sl], dtype=bool).view(np.uint8)
    # ndimage interpolates in double whatever the input type: asking for float64 output gives
    # the same values as a float64 copy of the crop would, without the copy
    sampler = PlaneSampler(img if img is not None else msk, inv, order=order, mode="constant",
                           cval=np.nan, prefilter=False, output=np.float64, index_by_matmul=True)
    return CropSampler(img, msk, sampler, order, img.shape if img is not None else msk.shape)
