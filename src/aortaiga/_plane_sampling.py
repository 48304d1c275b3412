"""Sampling a 3-D image at LPS points (mm): single points, and square planes through a centre.

A leaf module (numpy, scipy and :mod:`aortaiga.errors` only) shared by the tracker
(:mod:`aortaiga.imaging.track`) and the geometry's section sampling: both resample the volume
in planes perpendicular to a path, and both must interpolate exactly as they always did (the
stored outputs are compared bit for bit), so every knob of ``scipy.ndimage.map_coordinates``
that they set is a field of :class:`PlaneSampler`, passed through unchanged.

Coordinates: points are LPS mm (DICOM patient coordinates); ``lps_to_index`` maps them to
array indices of ``image`` (axis order of the array).
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import numpy as np
from scipy import ndimage

from .errors import GeometryError

__all__ = ["PlaneSample", "PlaneSampler", "apply_affine", "crop_around", "in_plane_axes", "sampling_array"]


@dataclasses.dataclass(frozen=True, eq=False)
class PlaneSample:
    """One square plane sampled from the image.

    The plane's pixel ``[i, j]`` lies at ``centre + (i - n) * step_mm * u + (j - n) * step_mm * w``
    (LPS mm), ``n = half_width_px``.

    Attributes:
        values: ``(2n+1, 2n+1)`` interpolated image values (``[i_u, i_w]``).
        outside: ``(2n+1, 2n+1)`` bool, the pixel lies outside the image (more than half a voxel
            beyond its first or last voxel centre along some axis).
        centre: ``(3,)`` LPS mm, the plane's middle pixel ``[n, n]``.
        u, w: ``(3,)`` unit in-plane axes (LPS); ``normal x u = w``.
        half_width_px: ``n``.
        step_mm: pixel size (mm).
    """

    values: np.ndarray
    outside: np.ndarray
    centre: np.ndarray
    u: np.ndarray
    w: np.ndarray
    half_width_px: int
    step_mm: float

    def to_lps(self, rc) -> np.ndarray:
        """``(3,)`` LPS mm of the (fractional) pixel position ``rc = (i_u, i_w)``."""
        n = self.half_width_px
        return self.centre + (rc[0] - n) * self.step_mm * self.u + (rc[1] - n) * self.step_mm * self.w

    def radius_px(self) -> np.ndarray:
        """``(2n+1, 2n+1)`` distance of each pixel from the middle one, in pixels."""
        n = self.half_width_px
        yy, xx = np.ogrid[: self.values.shape[0], : self.values.shape[1]]
        return np.sqrt((yy - n) ** 2 + (xx - n) ** 2)


def in_plane_axes(normal, u_hint) -> tuple[np.ndarray, np.ndarray]:
    """Unit in-plane axes ``(u, w)`` of the plane with ``normal``: ``u`` is ``u_hint`` made
    perpendicular to the normal (any perpendicular where the hint is parallel to it),
    ``w = t x u`` with ``t`` the unit normal."""
    t = normal / np.linalg.norm(normal)
    u = u_hint - np.dot(u_hint, t) * t
    if np.linalg.norm(u) < 1e-6:
        u = np.cross(t, [1.0, 0.0, 0.0] if abs(t[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    return u, np.cross(t, u)


@dataclasses.dataclass(frozen=True, eq=False)
class PlaneSampler:
    """Interpolates ``image`` at LPS points with ``scipy.ndimage.map_coordinates``.

    Attributes:
        image: the 3-D array sampled (its dtype is the output dtype unless ``output`` is set).
        lps_to_index: ``(4, 4)`` affine from LPS mm to array indices of ``image``.
        step_mm: pixel size (mm) of the planes of :meth:`plane`.
        smoothing_mm: Gaussian in-plane smoothing (mm) of each plane of :meth:`plane`; 0 for none
            (smoothing the plane, not the volume, keeps the cost proportional to the plane).
        order: spline order of the interpolation (``image`` holds spline coefficients above 1
            when ``prefilter`` is False).
        mode, cval, prefilter, output: passed to ``map_coordinates`` as they are (``output=None``:
            the image's dtype).
        index_by_matmul: map points to indices by one matrix product (``points @ A.T + b``)
            instead of the three broadcast sums of :func:`apply_affine`; the two round
            differently in the last bit, and each user's outputs were recorded with one of them.
    """

    image: np.ndarray
    lps_to_index: np.ndarray
    step_mm: float = 1.0
    smoothing_mm: float = 0.0
    order: int = 1
    mode: str = "nearest"
    cval: float = 0.0
    prefilter: bool = True
    output: Optional[type] = None
    index_by_matmul: bool = False

    @property
    def shape(self) -> np.ndarray:
        """``(3,)`` the image's shape."""
        return np.asarray(self.image.shape)

    def with_step(self, step_mm: float) -> "PlaneSampler":
        """The same sampler with another plane pixel size."""
        return dataclasses.replace(self, step_mm=step_mm)

    def to_index(self, points) -> np.ndarray:
        """Array indices ``(..., 3)`` of LPS points ``(..., 3)``."""
        M = self.lps_to_index
        if self.index_by_matmul:
            return points @ M[:3, :3].T + M[:3, 3]
        return apply_affine(M, points.reshape(-1, 3)).reshape(points.shape)

    def sample_index(self, idx, image=None, order: Optional[int] = None) -> np.ndarray:
        """Values at array indices ``idx`` ``(..., 3)`` of ``image`` (default the sampler's),
        at spline ``order`` (default the sampler's): shape ``idx.shape[:-1]``."""
        vals = ndimage.map_coordinates(
            self.image if image is None else image, idx.reshape(-1, 3).T,
            order=self.order if order is None else order, mode=self.mode, cval=self.cval,
            prefilter=self.prefilter, output=self.output,
        )
        return vals.reshape(idx.shape[:-1])

    def sample(self, points, image=None, order: Optional[int] = None) -> np.ndarray:
        """Values at LPS points ``(..., 3)`` (see :meth:`sample_index`)."""
        return self.sample_index(self.to_index(points), image, order)

    def plane(self, centre, normal, u_hint, half_width_mm: float) -> PlaneSample:
        """The square plane through ``centre`` (LPS mm) perpendicular to ``normal``, of half
        width ``ceil(half_width_mm / step_mm)`` pixels, its ``u`` axis along ``u_hint`` (made
        perpendicular to the normal), smoothed by ``smoothing_mm``."""
        u, w = in_plane_axes(normal, u_hint)
        n = int(np.ceil(half_width_mm / self.step_mm))
        a = np.arange(-n, n + 1) * self.step_mm
        pts = centre + a[:, None, None] * u + a[None, :, None] * w  # (2n+1, 2n+1, 3): [i_u, i_w]
        idx = self.to_index(pts)
        outside = np.any((idx < -0.5) | (idx > self.shape - 0.5), axis=-1)
        vals = self.sample_index(idx)
        if self.smoothing_mm > 0:
            vals = ndimage.gaussian_filter(vals, self.smoothing_mm / self.step_mm, mode="nearest")
        return PlaneSample(vals, outside, centre, u, w, n, self.step_mm)


def apply_affine(M: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``points @ M[:3, :3].T + M[:3, 3]`` for ``(N, 3)`` points, by broadcasting: a tall
    (N, 3) x (3, 3) BLAS product is slow when BLAS threads compete for the cores."""
    p = np.asarray(points, dtype=np.float64)
    out = np.empty(p.shape, dtype=np.float64)
    for i in range(3):
        out[:, i] = p[:, 0] * M[i, 0] + p[:, 1] * M[i, 1] + p[:, 2] * M[i, 2] + M[i, 3]
    return out


def crop_around(shape, affine: np.ndarray, points_lps: np.ndarray, margin_mm: float):
    """The box of an image of ``shape`` (index -> LPS ``affine``) that holds ``points_lps``
    ``(N, 3)`` with ``margin_mm`` (+ 4 voxels) around them, clipped to the image.

    Returns:
        ``(slices, lps_to_crop_index)``: the box as a tuple of slices, and the ``(4, 4)``
        affine from LPS mm to indices of the cropped array.

    Raises:
        GeometryError: the points lie outside the image.
    """
    inv_full = np.linalg.inv(affine)
    idx = points_lps @ inv_full[:3, :3].T + inv_full[:3, 3]
    spacing = np.linalg.norm(affine[:3, :3], axis=0)
    pad = margin_mm / spacing + 4
    lo = np.maximum(np.floor(idx.min(axis=0) - pad).astype(int), 0)
    hi = np.minimum(np.ceil(idx.max(axis=0) + pad).astype(int) + 1, np.asarray(shape))
    if np.any(hi <= lo):
        raise GeometryError("the centerline lies outside the image volume")
    shift = np.eye(4)
    shift[:3, 3] = -lo
    return tuple(slice(a, b) for a, b in zip(lo, hi)), shift @ inv_full


def sampling_array(crop: np.ndarray, order: int) -> np.ndarray:
    """``crop`` as ``map_coordinates`` with ``prefilter=False`` samples it at spline ``order``:
    a view where possible (bool as uint8; at order <= 1 no copy of ~10^7 voxels), float64 for
    the types ndimage refuses (float16, non-numeric), and the spline coefficients (mode
    "mirror") above order 1."""
    if crop.dtype == bool:
        crop = crop.view(np.uint8)
    elif crop.dtype.kind not in "iuf" or crop.dtype == np.float16:
        crop = np.asarray(crop, dtype=np.float64)
    if order > 1:
        crop = ndimage.spline_filter(np.asarray(crop, dtype=np.float64), order=order, mode="mirror")
    return crop
