"""Cross-sections of the lumen perpendicular to the centerline, resampled at fixed polar angles.

For every station ``s`` (mm of arclength) the plane through the centerline point ``C(s)`` normal
to the tangent is spanned by the rotation-minimizing frame ``(e1, e2)`` of
:meth:`aortaiga.geometry.Centerline.frames` (fixed at the root, so the polar angle 0 does not
twist along the vessel). The lumen contour in that plane comes from one of two sources:

* the **image** (:func:`sample_sections`): the intensity is resampled on a square grid in the
  plane (``scipy.ndimage.map_coordinates``, trilinear or cubic) and the lumen wall is the
  sub-voxel iso-line at the lumen level (marching squares, ``skimage.measure.find_contours``).
  The component enclosing the centerline point is kept; an aorta mask, if given, blanks
  everything farther than a margin from it (the pulmonary trunk, the branches), and the part of
  the plane beyond the local centre of curvature is blanked (in the arch the plane would cut
  the vessel a second time there). Without an intensity image, the mask itself is contoured at
  0.5 after trilinear interpolation.
* a **surface mesh** (:func:`aortaiga.geometry.sections_from_mesh`, :mod:`.mesh_sections`): the plane is intersected with the triangles
  and the segments are chained into loops; the loop enclosing the centerline point is kept.

Each contour then goes through the reference's steps (:mod:`._contour`) (thesis §4.2.1): circle-like ordering
(``atan2`` about the centroid, or the contour's own order), an optional convex hull
(``SectionOptions(convex_hull=True)``; wrong for a non-convex lumen, hence off by default), a circular spline
regression (a periodic cubic least-squares B-spline, :func:`aortaiga.fitting.approximate_closed`)
and a resampling at ``n_points`` fixed polar angles ``theta_k = theta_0 + 2 pi k / n_points``
about the contour's area centroid in the common frame, so that point ``k`` of every section sits
at the same polar angle — ready for :func:`aortaiga.fitting.interpolate_closed` and
:func:`aortaiga.fitting.loft`.

All coordinates are LPS mm; in-plane coordinates ``(a, b)`` are mm along ``(e1, e2)``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import NamedTuple

import numpy as np
from jaxtyping import ArrayLike, Float
from scipy import ndimage as _ndi

from .. import _levels
from ..errors import GeometryError
from ._assemble import SectionCandidate, StationPlanes, drop_station, finish_sections, station_planes
from ._contour import encloses_origin, polygon_area_centroid
from ._plane import CropSampler, make_crop_sampler
from ._result import Sections
from .centerline import Centerline, fit_centerline
from .flags import FLAG_BORDER, FLAG_CURVATURE, FLAG_NOT_STAR, FLAG_OUTSIDE, SectionFlag
from .options import SectionOptions

__all__ = ["Sections", "SectionOptions", "sample_sections", "refine_centerline", "wall_level_from_mask"]


class _Plane(NamedTuple):
    """One station's sampling plane: ``centre`` ``(3,)`` LPS mm, ``frame`` ``(3, 3)`` with
    columns ``(e1, e2, t)``, the unit principal normal ``curvature_normal`` ``(3,)`` towards
    the centre of curvature (``None`` on a straight piece) at ``curvature_radius`` mm, and
    ``mask_margin_mm``, how far outside the mask the wall may lie."""

    centre: np.ndarray
    frame: np.ndarray
    curvature_normal: np.ndarray | None
    curvature_radius: float
    mask_margin_mm: float


class _CurvatureGuard(NamedTuple):
    """Per station: unit principal normals ``(S, 3)`` (0 where the curve is straight),
    ``curved`` ``(S,)`` whether there is one, and the radius of curvature ``(S,)`` mm
    (``inf`` where straight)."""

    normals: np.ndarray
    curved: np.ndarray
    radius_mm: np.ndarray


def _as_image(image, affine):
    """``(array or None, affine or None)`` of an array or an ``.array``/``.affine`` object."""
    if image is None:
        return None, affine
    if hasattr(image, "array") and hasattr(image, "affine"):
        arr, aff = np.asarray(image.array), np.asarray(image.affine, dtype=np.float64)
        if affine is not None and not np.allclose(aff, np.asarray(affine, dtype=np.float64)):
            raise GeometryError("the image's own affine differs from the affine given")
        return arr, aff
    return np.asarray(image), (None if affine is None else np.asarray(affine, dtype=np.float64))


def _image_mask_affine(image, affine, mask):
    """``(image or None, boolean mask or None, float64 (4, 4) affine)``, checked."""
    img, aff = _as_image(image, affine)
    msk = None
    if mask is not None:
        if hasattr(mask, "array"):
            if aff is None:
                aff = np.asarray(mask.affine, dtype=np.float64)
            mask = mask.array
        msk = np.asarray(mask, dtype=bool)
    if img is None and msk is None:
        raise GeometryError("sample_sections needs an intensity image or a mask")
    if aff is None:
        raise GeometryError("sample_sections needs the 4 x 4 affine (index -> LPS mm)")
    aff = np.asarray(aff, dtype=np.float64)
    if aff.shape != (4, 4):
        raise GeometryError(f"the affine must be 4 x 4, got {aff.shape}")
    if img is not None and msk is not None and img.shape != msk.shape:
        raise GeometryError(f"image {img.shape} and mask {msk.shape} differ in shape")
    return img, msk, aff


def wall_level_from_mask(image, mask, affine: Float[ArrayLike, "4 4"] | None = None) -> float:
    """The lumen wall's iso-intensity from a lumen mask: half-way between the median intensity
    of the mask's interior (eroded by one voxel; the whole mask when that leaves nothing) and
    that of a shell of the voxels three and four dilation steps outside it. Farther out than
    :func:`aortaiga.imaging.estimate_lumen_level`'s shell (two and three steps), and it accepts
    a mask too thin to erode.

    Args:
        image: intensity, shape ``(n0, n1, n2)`` (or an object with ``.array``).
        mask: the lumen mask on the same grid (bool).

    Raises:
        GeometryError: empty mask or shapes that differ.
    """
    img, _ = _as_image(image, affine)
    m = np.asarray(mask.array if hasattr(mask, "array") else mask, dtype=bool)
    if img.shape != m.shape:
        raise GeometryError(f"image {img.shape} and mask {m.shape} differ in shape")
    if not m.any():
        raise GeometryError("the lumen mask is empty; no level can be estimated")
    inner = _levels.interior(m)
    if not inner.any():
        inner = m
    shell = _levels.shell(m, 2, 4)
    if not shell.any():
        raise GeometryError("the lumen mask fills the volume; no background to compare with")
    return _levels.midpoint_level(img, inner, shell)


def _curvature_guard(centerline: Centerline, planes: StationPlanes) -> _CurvatureGuard:
    """Principal normals (towards the centre of curvature, orthogonal to the planes'
    normals) and radii of curvature at the stations, for blanking the far side of the arch."""
    s = planes.stations_mm
    kappa = centerline.curvature(s)
    u = centerline.parameter(s)
    d2 = centerline._derivatives(u, 2)[:, 2]
    tang = planes.frames[:, :, 2]
    acc = d2 - np.einsum("ij,ij->i", d2, tang)[:, None] * tang
    acc_n = np.linalg.norm(acc, axis=1)
    normals = np.where(acc_n[:, None] > 1e-12, acc / np.maximum(acc_n, 1e-300)[:, None], 0.0)
    rho = np.where(kappa > 1e-9, 1.0 / np.maximum(kappa, 1e-300), np.inf)
    return _CurvatureGuard(normals, acc_n > 1e-12, rho)


def _station_levels(level, s: np.ndarray) -> np.ndarray | None:
    """The lumen level at each station (``None`` without one)."""
    if level is None:
        return None
    if callable(level):
        out = np.asarray(level(np.asarray(s, dtype=np.float64)), dtype=np.float64).reshape(-1)
        if out.shape != np.shape(s) or not np.all(np.isfinite(out)):
            raise GeometryError("level(s) must return one finite level per station")
        return out
    return np.full(len(s), float(level))


def _initial_radius(sampler: CropSampler, centre, frame, level, pixel_mm, limit_mm):
    """Largest distance along 16 in-plane rays to the first drop below the level (mm)."""
    ang = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    r = np.arange(0.0, limit_mm, pixel_mm)
    dirs = np.cos(ang)[:, None] * frame[:, 0] + np.sin(ang)[:, None] * frame[:, 1]
    pts = centre + r[None, :, None] * dirs[:, None, :]
    if sampler.image is not None:
        v = sampler.sample(sampler.image, pts, sampler.order)
        lev = level
    else:
        v = sampler.sample(sampler.mask, pts, 1)
        lev = 0.5
    below = ~(v > lev)
    first = np.where(below.any(axis=1), below.argmax(axis=1), r.size - 1)
    return float(np.median(r[first])) if first.size else limit_mm


def _crop_radius(img, msk, aff, planes: StationPlanes, level, pixel: float,
                 options: SectionOptions) -> float:
    """The largest plane half-width the crop must hold (mm): the cap given, twice the plane
    radius given, or 8 times the largest ray-cast radius at up to 7 stations (on the full
    arrays, at ``level``, the median lumen level)."""
    bound = float(options.max_plane_radius_mm) if options.max_plane_radius_mm is not None else (
        float(options.plane_radius_mm) * 2 if options.plane_radius_mm is not None else 0.0)
    centres, frames = planes.centres, planes.frames
    # Built even with a bound given: it checks that the centerline crosses the volume.
    probe = make_crop_sampler(img, msk, aff, centres, 0.0 if bound else 60.0, 1)
    if bound:
        return bound
    n = len(planes.stations_mm)
    est = [
        _initial_radius(probe, centres[i], frames[i], level, pixel, 60.0)
        for i in np.linspace(0, n - 1, min(n, 7)).astype(int)
    ]
    return 8.0 * max(max(est), 2 * pixel)


def _mask_margin(frame: np.ndarray, aff: np.ndarray) -> float:
    """The voxel's extent within the plane of ``frame``: the partial-volume rim of the wall
    (half the sum of the voxel's edges projected on the plane, mm)."""
    spacing = np.linalg.norm(aff[:3, :3], axis=0)
    axes_unit = aff[:3, :3] / spacing
    cosines = np.abs(frame[:, 2] @ axes_unit)
    return 0.5 * float(np.sum(spacing * np.sqrt(np.clip(1 - cosines**2, 0, 1))))


def _blanked_field(sampler: CropSampler, plane: _Plane, aa, bb, pixel_mm, level):
    """The field ``(2n + 1, 2n + 1)`` on the plane grid ``(aa, bb)`` (mm), its iso-level, and
    the masks ``outside`` (beyond the volume), ``blank`` (every pixel set below the level) and
    ``blank_curv`` (beyond the centre of curvature)."""
    centre, frame = plane.centre, plane.frame
    pts = centre + aa[..., None] * frame[:, 0] + bb[..., None] * frame[:, 1]
    if sampler.image is not None:
        field = sampler.sample(sampler.image, pts, sampler.order)
        lev = float(level)
    else:
        field = sampler.sample(sampler.mask, pts, 1)
        lev = 0.5
    outside = ~np.isfinite(field)
    low = np.nanmin(field) if np.any(~outside) else 0.0
    low = min(low, lev) - 1.0
    blank = outside.copy()
    if sampler.image is not None and sampler.mask is not None:
        inside = sampler.sample(sampler.mask, pts, 1) >= 0.5
        dist = _ndi.distance_transform_edt(~inside) * pixel_mm
        far = dist > plane.mask_margin_mm
        # Bright pixels beyond the margin belong to something else (a touching vessel). Split
        # the rim between it and the mask at the midline (a Voronoi split, like a watershed),
        # so that the contour runs through the gap and not along the margin.
        foreign = far & (field > lev)
        if np.any(foreign):
            dist_foreign = _ndi.distance_transform_edt(~foreign) * pixel_mm
            far |= ~inside & (dist_foreign < dist)
        blank |= far
    normal = plane.curvature_normal
    if normal is not None and np.isfinite(plane.curvature_radius):
        beyond = (aa * (normal @ frame[:, 0]) + bb * (normal @ frame[:, 1])) >= plane.curvature_radius
        blank_curv = beyond
        blank |= beyond
    else:
        blank_curv = np.zeros_like(blank)
    return np.where(blank, low, field), lev, low, outside, blank, blank_curv


def _plane_contour(sampler: CropSampler, plane: _Plane, half_mm: float, pixel_mm: float, level):
    """Wall contour (plane mm coords, (M, 2)) of the component enclosing the plane origin, and
    flags. Returns (None, flags, why) when no enclosing contour exists."""
    from skimage import measure

    n = int(math.ceil(half_mm / pixel_mm))
    g = np.arange(-n, n + 1) * pixel_mm
    aa, bb = np.meshgrid(g, g, indexing="ij")
    flags = SectionFlag(0)
    f, lev, low, outside, blank, blank_curv = _blanked_field(sampler, plane, aa, bb, pixel_mm, level)
    f = np.pad(f, 1, constant_values=low)
    if not f[n + 1, n + 1] > lev:
        return None, flags, "the centerline point is not inside the lumen in this plane"
    best, best_area = None, np.inf
    for c in measure.find_contours(f, lev):
        if c.shape[0] < 4 or not np.allclose(c[0], c[-1]):
            continue
        poly = (c - (n + 1)) * pixel_mm  # (row -> a, col -> b)
        if not encloses_origin(poly):
            continue
        area = abs(polygon_area_centroid(poly)[0])
        if area < best_area:
            best, best_area = poly, area
    if best is None:
        return None, flags, "no closed wall contour encloses the centerline point"
    # Which blanked or border pixels does the contour touch?
    ij = np.rint(best / pixel_mm + n).astype(int)
    ij = np.clip(ij, 0, 2 * n)
    near = np.zeros_like(blank)
    near[ij[:, 0], ij[:, 1]] = True
    near = _ndi.binary_dilation(near, iterations=1)
    edge = np.zeros_like(blank)
    edge[[0, -1], :] = True
    edge[:, [0, -1]] = True
    if np.any(near & edge):
        flags |= FLAG_BORDER
    if np.any(near & outside):
        flags |= FLAG_OUTSIDE
    if np.any(near & blank_curv):
        flags |= FLAG_CURVATURE
    return best, flags, ""


def _station_contour(sampler: CropSampler, plane: _Plane, half_mm: float, cap_mm: float,
                     pixel_mm: float, level):
    """:func:`_plane_contour` with the plane's half-width doubled, up to ``cap_mm``, while
    the contour reaches the plane's border: ``(contour or None, flags, why)``."""
    half = half_mm
    while True:
        poly, fl, why = _plane_contour(sampler, plane, half, pixel_mm, level)
        if poly is None or not (fl & FLAG_BORDER) or half >= cap_mm:
            return poly, fl, why
        half = min(2 * half, cap_mm)


def _find_contours(sampler: CropSampler, planes: StationPlanes, guard: _CurvatureGuard, levels,
                   bound: float, pixel: float, aff: np.ndarray, options: SectionOptions):
    """The wall contour at every station: ``(candidates, warnings)``; each plane starts at
    twice the ray-cast radius (at least half the previous section's) unless
    ``options.plane_radius_mm`` fixes it."""
    s = planes.stations_mm
    cap_default = options.max_plane_radius_mm
    candidates, warns = [], []
    r_prev = None
    for i in range(len(s)):
        c, fr = planes.centres[i], planes.frames[i]
        level_i = levels[i] if levels is not None else None
        if options.plane_radius_mm is not None:
            half = float(options.plane_radius_mm)
            cap = float(cap_default) if cap_default is not None else half
        else:
            r0 = _initial_radius(sampler, c, fr, level_i, pixel, bound / 2)
            if r_prev is not None:
                r0 = max(r0, 0.5 * r_prev)
            half = 2.0 * max(r0, 2 * pixel)
            cap = float(cap_default) if cap_default is not None else bound
        margin = (_mask_margin(fr, aff) if options.mask_margin_mm is None
                  else float(options.mask_margin_mm))
        plane = _Plane(c, fr, guard.normals[i] if guard.curved[i] else None, guard.radius_mm[i],
                       margin)
        poly, fl, why = _station_contour(sampler, plane, half, cap, pixel, level_i)
        if poly is None:
            drop_station(options, warns, f"station s = {s[i]:.2f} mm: {why}",
                         "; check the centerline and the lumen level")
            continue
        r_prev = float(np.max(np.linalg.norm(poly, axis=1)))
        candidates.append(SectionCandidate(i, poly, fl))
    return candidates, warns


def sample_sections(
    centerline: Centerline,
    image=None,
    affine: Float[ArrayLike, "4 4"] | None = None,
    *,
    level: float | Callable[[Float[np.ndarray, " S"]], Float[ArrayLike, " S"]] | None = None,
    mask=None,
    frames: Float[ArrayLike, "S 3 3"] | None = None,
    options: SectionOptions = SectionOptions(),
) -> Sections:
    """Lumen sections perpendicular to ``centerline`` from the intensity image and/or mask.

    Args:
        centerline: the :class:`Centerline` (root -> distal).
        image: intensity volume ``(n0, n1, n2)`` (array index in axis order -> LPS by
            ``affine``) or an object with ``.array`` and ``.affine`` (e.g. a
            :class:`aortaiga.imaging.Volume`). ``None``: contour the mask instead.
        affine: ``(4, 4)`` index -> LPS mm (taken from ``image``/``mask`` objects if omitted).
        level: intensity of the lumen wall (e.g. the tracker's ``lumen_level``, or
            :func:`wall_level_from_mask`); required with ``image``. A callable ``level(s)``
            (arclength mm ``(S,)`` -> ``(S,)``) gives each station its own level: MR coil
            sensitivity and the tissue around the aorta change along it.
        mask: boolean lumen mask on the same grid (optional with ``image``: pixels farther than
            ``options.mask_margin_mm`` from it are ignored, which keeps touching neighbours
            out).
        frames: ``(S, 3, 3)`` orthonormal frames of the stations (columns: in-plane x, y and
            the plane's normal) overriding the centerline's rotation-minimizing frames, e.g.
            planes tilted away from the perpendicular so that neighbours do not cut each other.
        options: the stations, sampling and processing (:class:`SectionOptions`; one of
            ``stations``, ``n_sections``, ``spacing_mm`` is required).

    Returns:
        :class:`Sections` of the stations that produced a contour.

    Raises:
        GeometryError: no image and no mask, a missing level, a bad station, fewer than two
            sections left, or (``on_failure="raise"``) a station without a contour.
    """
    img, msk, aff = _image_mask_affine(image, affine, mask)
    if img is not None and (level is None or (not callable(level) and not math.isfinite(float(level)))):
        raise GeometryError("an intensity image needs the lumen level (e.g. the tracker's "
                            "lumen_level or wall_level_from_mask(image, mask))")
    spacing = np.linalg.norm(aff[:3, :3], axis=0)
    pixel = float(options.pixel_mm) if options.pixel_mm is not None else 0.5 * float(np.min(spacing))
    knot_len = (float(options.contour_knot_spacing_mm) if options.contour_knot_spacing_mm is not None
                else 3.0 * float(np.max(spacing)))
    planes = station_planes(centerline, options, frames)
    levels = _station_levels(level, planes.stations_mm)
    median_level = None if levels is None else float(np.median(levels))
    guard = _curvature_guard(centerline, planes)
    bound = _crop_radius(img, msk, aff, planes, median_level, pixel, options)
    sampler = make_crop_sampler(img, msk, aff, planes.centres, bound, options.order)
    candidates, warns = _find_contours(sampler, planes, guard, levels, bound, pixel, aff, options)
    return finish_sections(planes, candidates, warns, options, knot_len)


def refine_centerline(
    centerline: Centerline,
    image=None,
    affine: Float[ArrayLike, "4 4"] | None = None,
    *,
    level: float | Callable[[Float[np.ndarray, " S"]], Float[ArrayLike, " S"]] | None = None,
    mask=None,

    iterations: int = 2,
    tolerance_mm: float = 0.01,
    options: SectionOptions = SectionOptions(),
) -> tuple[Centerline, list[float]]:
    """Refit the centerline to the area centroids of its own perpendicular sections.

    Axial-slice centroids lie off the centerline wherever the vessel is oblique to the slices
    (most of all in the arch, where an axial slice cuts the vessel lengthwise). The centroid of
    a section perpendicular to the centerline does not have this bias, so a few rounds of
    "sections -> centroids -> least-squares refit" converge to the lumen's axis.

    Args:
        centerline: the first fit (e.g. :func:`fit_centerline` on the tracker's centroids).
        image, affine, level, mask: as :func:`sample_sections`.
        iterations: at most this many refits.
        tolerance_mm: stop when the centerline moves less than this (max over stations).
        options: as :func:`sample_sections`; ``spacing_mm`` is the station spacing (default a
            third of the knot spacing, or 3 mm), kept as a station count for every round;
            ``n_points`` is 8 here.

    Returns:
        ``(centerline, moves)``: the refined centerline and the maximum displacement (mm) of
        each round.
    """
    h = centerline.knot_spacing_mm
    spacing_mm = options.spacing_mm
    step = float(spacing_mm) if spacing_mm is not None else (h / 3 if math.isfinite(h) else 3.0)
    moves = []
    cl = centerline
    # One station count and one control-point count for every round: the same array shapes,
    # so the JAX fits compile once.
    count = max(2, int(math.floor(cl.length_mm / step)) + 1)
    round_options = dataclasses.replace(options, n_sections=count, spacing_mm=None, n_points=8)
    n_control = None
    for _ in range(int(iterations)):
        sec = sample_sections(cl, image, affine, level=level, mask=mask, options=round_options)
        good = sec.ok | (sec.flags == FLAG_NOT_STAR)
        if np.count_nonzero(good) < 6:
            break
        # Flagged sections (neighbour merged, plane cut by curvature) are left out.
        cen = sec.centroids[good]
        if n_control is None:
            kwargs = {"knot_spacing_mm": h} if math.isfinite(h) else {}
        else:
            kwargs = {"n_control": min(n_control, cen.shape[0])}
        new = fit_centerline(cen, **kwargs)
        if n_control is not None:
            new = dataclasses.replace(new, knot_spacing_mm=h)
        n_control = int(new.spline.shape[0])
        probe = new.sample(step)[1]
        move = float(np.max(cl.distance_to(probe)))
        moves.append(move)
        cl = new
        if move < tolerance_mm:
            break
    return cl, moves
