"""The image as a differentiable function of position, and the lumen boundary's local levels.

:class:`ImageField` is a scalar image sampled by trilinear interpolation at LPS mm points in
JAX (an ``equinox.Module``: its arrays are pytree leaves, so a jitted function that takes it
compiles once per padded size, not once per image); ``jax.grad`` flows from the sampled values
to the points. :class:`LumenImage` is the host side of the same region: the cropped,
lightly smoothed voxel values, the noise measured in them, and :meth:`LumenImage.boundary`,
the local intensities on both sides of a vessel wall along given normals, from which the
partial-volume 50 % level is taken (what :func:`aortaiga.fitting.refine_to_image` fits to).

Physics behind the constants (none is tuned to one scan): a scanner's voxel is a box average
(its point-spread function), so a straight lumen edge appears as a ramp whose half width is the
voxel's extent along the edge normal, ``sum_i |n . a_i| h_i`` (``a_i`` the array axes, ``h_i``
their spacings), plus what trilinear interpolation and the smoothing add; the ramp's midpoint,
halfway between the plateaus on both sides, is the edge (exactly for a symmetric PSF and a
planar edge). The plateaus are read on both sides beyond that half width. Noise is measured by
Immerkaer's Laplacian-difference estimator (median form, so edges do not count).
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import numpy.typing as npt
from jaxtyping import Array, ArrayLike, Bool, Float, Int, Real
from scipy import ndimage

from .. import _config  # noqa: F401  (float64 JAX before this module's first array)
from ..errors import InputError
from .partial_volume import box_fraction
from .volume import Volume

__all__ = ["ImageField", "LumenImage", "BoundaryEstimate", "lumen_image", "noise_sigma"]


class ImageField(eqx.Module):
    """A scalar image as a function of LPS mm position (trilinear; clamped at the region's faces).

    Attributes:
        values: the voxel values, C order, flattened and zero-padded, shape ``(N,)`` float64.
        index_of_lps: ``(3, 4)`` float64, LPS mm -> fractional array index of the region.
        upper: ``(3,)`` float64, the largest index along each axis (``shape - 1``).
        strides: ``(3,)`` int32, the flat strides of the region's array.
    """

    values: Float[Array, " N"]
    index_of_lps: Float[Array, "3 4"]
    upper: Float[Array, " 3"]
    strides: Int[Array, " 3"]

    def __call__(self, points: Float[ArrayLike, "*points 3"]) -> Float[Array, " *points"]:
        """Intensities at ``points`` ``(..., 3)`` LPS mm -> ``(...)``; differentiable in
        ``points`` (and in ``values``), with the exact gradient of the trilinear interpolant."""
        return _trilinear(self.values, self.index_of_lps, self.upper, self.strides, points)


def _corners(values, M, upper, strides, points):
    """The 8 corner values, the fractional offsets ``f`` ``(..., 3)``, the clip mask and the
    corner offsets of each point (shared by the value and the derivatives)."""
    idx = points @ M[:, :3].T + M[:, 3]
    free = (idx > 0.0) & (idx < upper)
    idx = jnp.clip(idx, 0.0, upper)
    base = jnp.clip(jnp.floor(idx), 0.0, jnp.maximum(upper - 1.0, 0.0))
    f = idx - base
    b = base.astype(jnp.int32)
    offsets = np.array([[(c >> 2) & 1, (c >> 1) & 1, c & 1] for c in range(8)])
    flat = [jnp.sum((b + o) * strides, axis=-1) for o in offsets]
    return flat, f, free, offsets


def _interpolate(values, flat, f, offsets):
    out = 0.0
    for o, k in zip(offsets, flat):
        out = out + jnp.prod(jnp.where(o == 1, f, 1.0 - f), axis=-1) * values[k]
    return out


@jax.custom_jvp
def _trilinear(values, M, upper, strides, points):
    flat, f, _, offsets = _corners(values, M, upper, strides, points)
    return _interpolate(values, flat, f, offsets)


def _trilinear_jvp(primals, tangents):
    # Written out so that the linearization holds the gradient (one pass over the corners)
    # and transposes elementwise; JAX's own derivative of the gathers scatters into the
    # whole image on every backward pass (measured several times slower; docs/performance.md).
    from jax.custom_derivatives import SymbolicZero

    values, M, upper, strides, points = primals
    d_values, d_M, _, _, d_points = tangents
    flat, f, free, offsets = _corners(values, M, upper, strides, points)
    value = _interpolate(values, flat, f, offsets)
    grad = []
    for axis in range(3):
        g = 0.0
        for o, k in zip(offsets, flat):
            w = jnp.ones(f.shape[:-1], f.dtype)
            for other in range(3):
                if other != axis:
                    w = w * jnp.where(o[other] == 1, f[..., other], 1.0 - f[..., other])
            g = g + (1.0 if o[axis] else -1.0) * w * values[k]
        grad.append(g)
    grad = jnp.stack(grad, axis=-1) * free  # d value / d index
    d_idx = 0.0
    if not isinstance(d_points, SymbolicZero):
        d_idx = d_idx + d_points @ M[:, :3].T
    if not isinstance(d_M, SymbolicZero):
        d_idx = d_idx + points @ d_M[:, :3].T + d_M[:, 3]
    tangent = jnp.sum(grad * d_idx, axis=-1) if not isinstance(d_idx, float) else jnp.zeros_like(value)
    if not isinstance(d_values, SymbolicZero):
        tangent = tangent + _interpolate(d_values, flat, f, offsets)
    return value, tangent


_trilinear.defjvp(_trilinear_jvp, symbolic_zeros=True)


@dataclasses.dataclass(frozen=True)
class BoundaryEstimate:
    """Local intensities across a lumen wall at ``M`` points (all arrays ``(M,)``).

    Attributes:
        inside, outside: the lumen's and its wall's intensity (the profile model's).
        level: ``(inside + outside) / 2``, the partial-volume 50 % level of the lumen's edge.
        contrast: ``inside - outside`` (positive for a bright lumen).
        half_width_mm: the edge ramp's half width along the normal (2.5 blur sigmas).
        weight: in ``[0, 1]``: 0 where the contrast is below 3 noise sigmas (a touching
            vessel, a branch's mouth, the ventricle, bone) or the step is not clean, 1 from 6
            sigmas up.
        misfit: RMS of the profile model's residual.
    """

    inside: Float[np.ndarray, " M"]
    outside: Float[np.ndarray, " M"]
    level: Float[np.ndarray, " M"]
    contrast: Float[np.ndarray, " M"]
    half_width_mm: Float[np.ndarray, " M"]
    weight: Float[np.ndarray, " M"]
    misfit: Float[np.ndarray, " M"]


def noise_sigma(array: Real[npt.ArrayLike, "n0 n1 n2"]) -> float:
    """Noise standard deviation of a 3D image, per slice of axis 0 (Immerkaer 1996, with the
    median of ``|I * N|`` in place of its mean so that edges and textures do not count):
    ``sigma = 1.4826 * median|I * N| / 6``, ``N`` the 3 x 3 Laplacian-difference kernel."""
    a = np.asarray(array, dtype=np.float64)
    if a.ndim != 3 or min(a.shape[1:]) < 3:
        raise InputError(f"noise_sigma needs a 3D array with slices of at least 3 x 3, got {a.shape}")
    kernel = np.array([[1.0, -2.0, 1.0], [-2.0, 4.0, -2.0], [1.0, -2.0, 1.0]])
    r = ndimage.convolve(a, kernel[None], mode="nearest")[:, 1:-1, 1:-1]
    return float(1.4826 * np.median(np.abs(r)) / 6.0)


def _two_step_fit(prof, t, sig, wall_mm: float, hw):
    """Least-squares fit of profiles ``prof`` ``(M, K)`` at positions ``t`` ``(M, K)`` (mm from
    the edge, outward) by lumen | wall of ``wall_mm`` | surroundings with a linear trend, each
    step blurred by ``sig`` ``(M,)``: ``(coefficients (M, 4), model (M, K), squared residual (M,))``."""
    from scipy.special import ndtr

    lumen = ndtr(-t / sig[:, None])
    beyond = ndtr((t - wall_mm) / sig[:, None])
    # beyond the wall a trend, not a plateau: fat gives way to lung within millimetres
    trend = beyond * (t - wall_mm) / hw[:, None]
    G = np.stack([lumen, 1.0 - lumen - beyond, beyond, trend], axis=-1)  # (M, K, 4)
    GtG = np.einsum("mki,mkj->mij", G, G) + 1e-6 * np.eye(4)
    coef = np.linalg.solve(GtG, np.einsum("mki,mk->mi", G, prof)[..., None])[..., 0]
    model = np.einsum("mki,mi->mk", G, coef)
    return coef, model, np.sum((prof - model) ** 2, axis=1)


def _padded_length(n: int) -> int:
    """Image sizes padded to ``2^k * {1, 1.25, 1.5, 1.75}`` (at most 25 % more): a jitted
    sampler then serves every region in a bucket without recompiling."""
    n = max(int(n), 8)
    top = 1 << (n - 1).bit_length()
    for f in (0.5, 0.625, 0.75, 0.875, 1.0):
        if int(top * f) >= n:
            return int(top * f)
    return top


@dataclasses.dataclass(frozen=True, eq=False)
class LumenImage:
    """A region of a volume, lightly smoothed, on the host (see :func:`lumen_image`).

    Attributes:
        array: the region's values, ``(n0, n1, n2)`` float64 (smoothed).
        affine: ``(4, 4)`` region index -> LPS mm.
        noise_sigma: noise of the unsmoothed voxels (the volume's units).
        smoothed_noise_sigma: noise left after the smoothing.
        smoothing_mm: the Gaussian's sigma in mm (0: none, the default).
    """

    array: Float[np.ndarray, "n0 n1 n2"]
    affine: Float[np.ndarray, "4 4"]
    noise_sigma: float
    smoothed_noise_sigma: float
    smoothing_mm: float

    @property
    def spacing(self) -> Float[np.ndarray, " 3"]:
        return np.linalg.norm(self.affine[:3, :3], axis=0)

    def field(self) -> ImageField:
        """The region as a JAX :class:`ImageField` (values padded to a bucketed length)."""
        flat = self.array.reshape(-1)
        values = np.zeros(_padded_length(flat.size))
        values[: flat.size] = flat
        inv = np.linalg.inv(self.affine)[:3]
        shape = np.asarray(self.array.shape)
        strides = np.array([shape[1] * shape[2], shape[2], 1], np.int32)
        return ImageField(jnp.asarray(values), jnp.asarray(inv), jnp.asarray(shape - 1.0),
                          jnp.asarray(strides))

    def sample(self, points: Float[npt.ArrayLike, "*points 3"]) -> Float[np.ndarray, " *points"]:
        """Trilinear intensities at ``points`` ``(..., 3)`` LPS mm on the host (the field's
        values to round-off; clamped at the region's faces)."""
        p = np.asarray(points, dtype=np.float64)
        inv = np.linalg.inv(self.affine)
        idx = p.reshape(-1, 3) @ inv[:3, :3].T + inv[:3, 3]
        idx = np.clip(idx, 0.0, np.asarray(self.array.shape) - 1.0)
        return ndimage.map_coordinates(self.array, idx.T, order=1, mode="nearest").reshape(p.shape[:-1])

    def in_grid(self, points: Float[npt.ArrayLike, "*points 3"]) -> Bool[np.ndarray, " *points"]:
        """Whether ``points`` ``(..., 3)`` LPS mm lie within the region's voxel centres (outside
        it :meth:`sample` repeats the face's values: no image)."""
        inv = np.linalg.inv(self.affine)
        idx = np.asarray(points, dtype=np.float64) @ inv[:3, :3].T + inv[:3, 3]
        return np.all((idx >= 0.0) & (idx <= np.asarray(self.array.shape) - 1.0), axis=-1)

    def blur_sigma_mm(
        self,
        normals: Float[npt.ArrayLike, "*points 3"],
    ) -> Float[np.ndarray, " *points"]:
        """The edge's blur (standard deviation, mm) along unit ``normals`` ``(..., 3)`` as the
        trilinear field shows it: the voxel box's variance ``sum_i (n . a_i)^2 / 12``, twice
        that for the interpolation between voxel centres (a hat of half width one voxel, at a
        random offset to the edge: variance ``h^2 / 6``), and the smoothing Gaussian's."""
        return np.sqrt(3.0 * self.blur_variance_mm2(normals) - 2.0 * self.smoothing_mm**2)

    def half_width_mm(
        self,
        normals: Float[npt.ArrayLike, "*points 3"],
    ) -> Float[np.ndarray, " *points"]:
        """The edge ramp's half width along unit ``normals`` (2.5 blur sigmas: 99 % of the step)."""
        return 2.5 * np.maximum(self.blur_sigma_mm(normals), 1e-3)

    def interpolation_bias_mm(
        self,
        points: Float[npt.ArrayLike, "M 3"],
        normals: Float[npt.ArrayLike, "M 3"],
        steps: int = 4,
    ) -> Float[np.ndarray, " M"]:
        """Where the trilinear image's 50 % level lies along unit outward ``normals`` ``(M, 3)``
        from a planar lumen edge through ``points`` ``(M, 3)`` LPS mm (mm, positive outward).

        A box point-spread function samples the step's ramp at the voxel centres only; the
        trilinear interpolant between them bends the ramp, and its midpoint moves with the
        edge's position within the voxel: up to 0.086 voxel along an axis (1D: ``h t (1/2 - t)
        / (t + 1/2)`` at offset ``t h``), 0.04 voxel median over random normals, repeating
        voxel by voxel. This is that offset for each point: the crossing of the trilinear
        interpolant of the exact box fractions (:func:`~aortaiga.imaging.partial_volume.box_fraction`)
        of the eight voxels around it, by Newton's method from the edge (``steps`` steps; three
        reach 1e-8 mm).
        Zero where the image was smoothed (the Gaussian removes most of it; not modelled).
        """
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        n = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
        if self.smoothing_mm > 0 or p.shape[0] == 0:
            return np.zeros(p.shape[0])
        A, b = self.affine[:3, :3], self.affine[:3, 3]
        A_inv = np.linalg.inv(A)
        width = np.abs(n @ A).sum(axis=-1)  # the box-blurred ramp's full width along n
        dn = n @ A_inv.T  # d(index) / dt
        corners = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], dtype=np.float64)
        t = np.zeros(p.shape[0])
        for _ in range(steps):
            idx = (p + t[:, None] * n - b) @ A_inv.T
            base = np.floor(idx)
            fr = idx - base
            g = np.zeros_like(t)
            dg = np.zeros_like(t)
            for c in corners:
                centre = (base + c) @ A.T + b
                f = box_fraction(np.einsum("ij,ij->i", centre - p, n), n, A)
                w = np.where(c > 0, fr, 1.0 - fr)  # (M, 3) trilinear factors
                dw = np.where(c > 0, 1.0, -1.0)
                g += f * w.prod(axis=-1)
                grad = np.stack([dw[0] * w[:, 1] * w[:, 2], w[:, 0] * dw[1] * w[:, 2], w[:, 0] * w[:, 1] * dw[2]], axis=-1)
                dg += f * np.einsum("ij,ij->i", grad, dn)
            step = np.where(dg < -1e-9, (g - 0.5) / np.where(dg < -1e-9, dg, -1.0), 0.0)
            t = np.clip(t - step, -0.5 * width, 0.5 * width)
        return t

    def blur_variance_mm2(
        self,
        directions: Float[npt.ArrayLike, "*points 3"],
    ) -> Float[np.ndarray, " *points"]:
        """The image's blur variance (mm^2) along unit ``directions`` ``(..., 3)``: the voxel
        box's (``sum_i (d . a_i)^2 / 12``) and the smoothing Gaussian's."""
        axes = self.affine[:3, :3]
        return ((np.asarray(directions) @ axes) ** 2).sum(axis=-1) / 12.0 + self.smoothing_mm**2

    def boundary(
        self,
        points: Float[npt.ArrayLike, "M 3"],
        normals: Float[npt.ArrayLike, "M 3"],
        inner_reach_mm: Float[npt.ArrayLike, " M"],
        wall_mm: float = 2.0,
    ) -> BoundaryEstimate:
        """The lumen's and its wall's intensities at ``points`` ``(M, 3)`` (LPS mm, on or near
        the lumen's edge) along outward unit ``normals`` ``(M, 3)``.

        Each profile, from ``inner_reach_mm`` ``(M,)`` inside (e.g. half the local radius, so
        a narrow lumen is not read across; at most 2.5 half widths) to 4 half widths outside,
        is fitted by least squares with a blurred two-step model: lumen, a wall of
        ``wall_mm`` (the thoracic aorta's is 1.5-2.5 mm), then whatever surrounds it (fat,
        lung, soft tissue), each step blurred by :meth:`blur_sigma_mm`. The wall is thinner
        than a blurred edge is wide at common resolutions, so a plateau read "just outside"
        would mix in the lung or fat beyond it; the model separates them. The lumen's edge is
        halfway between lumen and wall.

        The weight is 0 where the edge is not a clean step: where the contrast is below 3
        noise sigmas of the fit, or where something as bright as the 50 % level lies beyond
        the wall (a vessel touching or nearly touching the lumen, the rim of a branch's
        mouth, bone) or as dark inside (a flap, a calcification's shadow): the level read
        there would pull the surface off the wall; and where the profile leaves the image."""
        p = np.asarray(points, dtype=np.float64)
        n = np.asarray(normals, dtype=np.float64)
        sig = np.maximum(self.blur_sigma_mm(n), 1e-3)
        hw = self.half_width_mm(n)
        depth = np.clip(np.asarray(inner_reach_mm, dtype=np.float64), 0.5 * hw, 2.5 * hw)
        u = np.linspace(-1.0, 1.0, 24)  # profile positions: inside [-depth, 0], outside [0, W + 4 hw]
        t = np.where(u[None] < 0, u[None] * depth[:, None], u[None] * (wall_mm + 2.0 * hw[:, None]))
        where = p[:, None] + t[..., None] * n[:, None]
        prof = self.sample(where)
        # (the edge is taken where the surface is: a search for it along the profile made the
        # levels noisier and the fit worse; a start surface off by a fraction of the edge's
        # width is handled by the next pass, which reads the levels again there)
        coef, _, sq = _two_step_fit(prof, t, sig, wall_mm, hw)
        inside, wall = coef[:, 0], coef[:, 1]
        level = 0.5 * (inside + wall)
        contrast = inside - wall
        rms = np.sqrt(sq / t.shape[1])
        s = max(self.smoothed_noise_sigma, 1e-12)
        weight = np.clip((contrast - 3.0 * s) / (3.0 * s), 0.0, 1.0)
        # clean step: at most one sample in six on the wrong side of the level (noise allows that)
        out = t > wall_mm + 0.5 * hw[:, None]
        inn = t < -0.5 * hw[:, None]
        bright_out = np.sum((prof > level[:, None]) & out, axis=1) > np.sum(out, axis=1) / 6.0
        dark_in = np.sum((prof < level[:, None]) & inn, axis=1) > np.sum(inn, axis=1) / 6.0
        # a profile that leaves the image (the field's edge) reads repeated face values
        weight = np.where(bright_out | dark_in | ~np.all(self.in_grid(where), axis=1), 0.0, weight)
        return BoundaryEstimate(inside, wall, level, contrast, hw, weight, rms)


def lumen_image(
    volume: Volume,
    points_lps: Float[npt.ArrayLike, "M 3"],
    margin_mm: float = 10.0,
    smoothing_mm: float | None = None,
) -> LumenImage:

    """The region of ``volume`` around ``points_lps`` ``(M, 3)`` (their bounding box in the
    volume's index space, grown by ``margin_mm``), as float64, smoothed by a Gaussian of
    ``smoothing_mm`` (isotropic in mm; default 0: the fit averages the noise over many
    samples per element, and smoothing widens the edge ramp past the vessel wall's thickness).

    Raises:
        InputError: no point lies within the volume's grid (the region would be empty).
    """
    pts = np.asarray(points_lps, dtype=np.float64).reshape(-1, 3)
    idx = volume.lps_to_index(pts)
    spacing = volume.spacing
    grow = margin_mm / spacing
    shape = np.asarray(volume.shape)
    lo = np.clip(np.floor(idx.min(axis=0) - grow), 0, shape - 1).astype(int)
    hi = np.clip(np.ceil(idx.max(axis=0) + grow), 0, shape - 1).astype(int)
    if np.any(hi - lo < 1):
        raise InputError("the surface lies outside the image's grid: there is no image to fit it to")
    region = np.asarray(volume.array[lo[0]: hi[0] + 1, lo[1]: hi[1] + 1, lo[2]: hi[2] + 1], dtype=np.float64)
    sigma_raw = noise_sigma(region) if min(region.shape[1:]) >= 3 else 0.0
    s_mm = 0.0 if smoothing_mm is None else float(smoothing_mm)
    if s_mm < 0 or not np.isfinite(s_mm):
        raise InputError(f"smoothing_mm must be a non-negative number of mm, got {smoothing_mm}")
    sig_vox = s_mm / spacing
    smoothed = ndimage.gaussian_filter(region, sig_vox, mode="nearest") if s_mm > 0 else region
    # white noise through a Gaussian of sigma s voxels keeps 1 / sqrt(2 sqrt(pi) s) per axis
    factor = float(np.prod([1.0 / np.sqrt(2.0 * np.sqrt(np.pi) * max(s, 0.2821)) for s in sig_vox])) if s_mm > 0 else 1.0
    affine = volume.affine.copy()
    affine[:3, 3] = volume.index_to_lps(lo.astype(np.float64))
    return LumenImage(smoothed, affine, sigma_raw, sigma_raw * min(factor, 1.0), s_mm)
