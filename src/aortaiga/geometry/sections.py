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
* a **surface mesh** (:func:`sections_from_mesh`): the plane is intersected with the triangles
  and the segments are chained into loops; the loop enclosing the centerline point is kept.

Each contour then goes through the reference's steps (thesis §4.2.1): circle-like ordering
(``atan2`` about the centroid, or the contour's own order), an optional convex hull
(``convex_hull=True``; wrong for a non-convex lumen, hence off by default), a circular spline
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
from collections.abc import Sequence

import numpy as np
from scipy import interpolate as _si
from scipy import ndimage as _ndi
from scipy.spatial import ConvexHull, QhullError
from scipy.spatial.distance import pdist as _pdist

from ..errors import FittingError, GeometryError
from .centerline import Centerline, fit_centerline

__all__ = [
    "Sections",
    "sample_sections",
    "sections_from_mesh",
    "refine_centerline",
    "label_segments",
    "estimate_lumen_level",
    "process_contour",
    "process_contours",
    "default_contour_control_points",
    "ContourResult",
    "FLAG_BORDER",
    "FLAG_CURVATURE",
    "FLAG_NEIGHBOUR",
    "FLAG_INTERSECTS",
    "FLAG_NOT_STAR",
    "FLAG_OUTSIDE",
    "FLAG_NAMES",
]

#: The contour reached the edge of the sampling plane at its largest allowed size.
FLAG_BORDER = 1
#: The contour reaches the blanked half-plane beyond the local centre of curvature.
FLAG_CURVATURE = 2
#: Area jumps against the neighbouring sections (a neighbouring vessel merged in or a bad cut).
FLAG_NEIGHBOUR = 4
#: The section crosses the plane of an adjacent section (a loft through them would fold).
FLAG_INTERSECTS = 8
#: The contour is not star-shaped about its centroid (a polar ray meets it more than once).
FLAG_NOT_STAR = 16
#: The contour touches the part of the plane outside the image volume.
FLAG_OUTSIDE = 32

FLAG_NAMES = {
    FLAG_BORDER: "border",
    FLAG_CURVATURE: "curvature",
    FLAG_NEIGHBOUR: "neighbour",
    FLAG_INTERSECTS: "intersects",
    FLAG_NOT_STAR: "not_star_shaped",
    FLAG_OUTSIDE: "outside_volume",
}


# ------------------------------------------------------------------------------------------
# Result container
# ------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True, eq=False)
class Sections:
    """Perpendicular lumen sections along a centerline (all LPS mm).

    Attributes:
        stations_mm: arclength stations, shape ``(S,)``, increasing (root -> distal).
        centres: centerline points (plane origins), shape ``(S, 3)``.
        frames: rotation-minimizing frames, shape ``(S, 3, 3)``, columns ``(e1, e2, t)``.
        angles_rad: polar angles of the resampled points in the frame, shape ``(N,)``.
        points: resampled contour points, shape ``(S, N, 3)``: ``points[i, k]`` lies on the
            wall of section ``i`` on the ray from ``centroids[i]`` at polar angle
            ``angles_rad[k]``; counter-clockwise about ``t`` (right-hand rule).
        centroids: area centroids of the sections, shape ``(S, 3)``.
        d_min_mm: minimum caliper (Feret) width, shape ``(S,)``.
        d_max_mm: maximum caliper (Feret) diameter, shape ``(S,)``.
        areas_mm2: enclosed areas, shape ``(S,)``.
        flags: bit set of ``FLAG_*`` per section, shape ``(S,)`` (0 = clean).
        segments: anatomical label per section (``"ascending"``, ``"arch"``,
            ``"descending"`` or ``""``), shape ``(S,)``.
        contours: the raw wall contours before regression, one ``(M_i, 3)`` array each.
        warnings: human-readable notes on dropped or flagged stations.
    """

    stations_mm: np.ndarray
    centres: np.ndarray
    frames: np.ndarray
    angles_rad: np.ndarray
    points: np.ndarray
    centroids: np.ndarray
    d_min_mm: np.ndarray
    d_max_mm: np.ndarray
    areas_mm2: np.ndarray
    flags: np.ndarray
    segments: np.ndarray
    contours: tuple = ()
    warnings: tuple = ()

    def __len__(self) -> int:
        return int(self.stations_mm.shape[0])

    @property
    def n_points(self) -> int:
        """Points per section ``N``."""
        return int(self.points.shape[1])

    @property
    def ok(self) -> np.ndarray:
        """Boolean mask of unflagged sections, shape ``(S,)``."""
        return self.flags == 0

    def flag_names(self, i: int) -> list[str]:
        """Names of the flags set on section ``i``."""
        return [name for bit, name in FLAG_NAMES.items() if int(self.flags[i]) & bit]

    def select(self, keep) -> "Sections":
        """The sections where boolean/index array ``keep`` selects, in order."""
        idx = np.arange(len(self))[np.asarray(keep)]
        pick = lambda a: np.asarray(a)[idx]  # noqa: E731
        return dataclasses.replace(
            self,
            stations_mm=pick(self.stations_mm), centres=pick(self.centres),
            frames=pick(self.frames), points=pick(self.points), centroids=pick(self.centroids),
            d_min_mm=pick(self.d_min_mm), d_max_mm=pick(self.d_max_mm),
            areas_mm2=pick(self.areas_mm2), flags=pick(self.flags), segments=pick(self.segments),
            contours=tuple(self.contours[i] for i in idx) if self.contours else (),
        )

    def without_bumps(self, tolerance: float = 0.35 / 3.0, window: int = 2) -> "Sections":
        """The sections with outward bumps taken back: a point of a ``FLAG_NEIGHBOUR`` section
        whose polar radius (from its centroid) exceeds the median radius at the same angle of
        the ``window`` sections on each side by more than ``tolerance`` times its section's
        median radius is moved, along its ray, to that median radius plus the tolerance. A
        branch base or a touching vessel the mask let in on a few sections is cut back to the
        tube instead of leaving the loft a gap to bridge. Areas are not recomputed (they are
        the sections' measurements)."""
        pts = np.array(self.points, dtype=np.float64)
        cen = np.asarray(self.centroids, dtype=np.float64)
        ray = pts - cen[:, None, :]
        rad = np.linalg.norm(ray, axis=-1)
        unit = ray / np.maximum(rad, 1e-12)[..., None]
        S = len(self)
        out = pts.copy()
        for j in np.flatnonzero(np.asarray(self.flags) & FLAG_NEIGHBOUR):
            nb = [k for k in range(max(0, j - window), min(S, j + window + 1)) if k != j]
            if len(nb) < 2:
                continue
            ref = np.median(rad[nb], axis=0)
            cap = ref + tolerance * float(np.median(rad[j]))
            over = rad[j] > cap
            out[j, over] = cen[j] + unit[j, over] * cap[over, None]
        return dataclasses.replace(self, points=out)

    def rows(self) -> list[dict]:
        """One dict per section with the ``sections.csv`` columns
        ``s_mm, x_mm, y_mm, z_mm, d_min_mm, d_max_mm, area_mm2, segment`` (x, y, z = the
        centerline point) plus ``flags``."""
        out = []
        for i in range(len(self)):
            out.append({
                "s_mm": float(self.stations_mm[i]),
                "x_mm": float(self.centres[i, 0]),
                "y_mm": float(self.centres[i, 1]),
                "z_mm": float(self.centres[i, 2]),
                "d_min_mm": float(self.d_min_mm[i]),
                "d_max_mm": float(self.d_max_mm[i]),
                "area_mm2": float(self.areas_mm2[i]),
                "segment": str(self.segments[i]),
                "flags": "|".join(self.flag_names(i)),
            })
        return out


# ------------------------------------------------------------------------------------------
# Per-contour processing (thesis §4.2.1, steps 2-4)
# ------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class ContourResult:
    """One processed planar contour (in-plane mm coordinates ``(a, b)``).

    Attributes:
        points: resampled points at the polar angles, shape ``(N, 2)``.
        centroid: area centroid, shape ``(2,)``.
        area_mm2: enclosed area.
        d_min_mm, d_max_mm: minimum and maximum caliper widths.
        dense: the regression spline sampled densely (counter-clockwise), shape ``(K, 2)``.
        star_shaped: every polar ray met the spline once.
        knots: periodic knot vector of the regression curve, shape ``(n + 2p + 1,)``.
        control_points: its wrapped control net, shape ``(n + p, 2)`` (mm).
        degree: its degree ``p``.
    """

    points: np.ndarray
    centroid: np.ndarray
    area_mm2: float
    d_min_mm: float
    d_max_mm: float
    dense: np.ndarray
    star_shaped: bool
    knots: np.ndarray
    control_points: np.ndarray
    degree: int

    def spline(self):
        """The periodic regression curve as an :class:`aortaiga.splines.NURBS` (2D, mm)."""
        from ..splines import NURBS

        return NURBS((self.knots,), self.control_points, (self.degree,), periodic=(True,))


def _polygon_area_centroid(p: np.ndarray) -> tuple[float, np.ndarray]:
    """Signed area (positive counter-clockwise) and area centroid of a closed polygon (K, 2)."""
    x, y = p[:, 0], p[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cross = x * yn - xn * y
    a = 0.5 * np.sum(cross)
    if abs(a) < 1e-300:
        return 0.0, p.mean(axis=0)
    cx = np.sum((x + xn) * cross) / (6 * a)
    cy = np.sum((y + yn) * cross) / (6 * a)
    return float(a), np.array([cx, cy])


def _caliper_widths(p: np.ndarray) -> tuple[float, float]:
    """(minimum width, maximum diameter) of a planar point set (exact on its convex hull):
    the minimum width is attained with a hull edge flush with one caliper (rotating calipers,
    Toussaint 1983); the maximum is the largest pairwise distance of hull vertices."""
    try:
        hull = p[ConvexHull(p).vertices]
    except QhullError:
        return 0.0, float(np.max(_pdist(p)))
    edges = np.roll(hull, -1, axis=0) - hull
    normals = np.stack([-edges[:, 1], edges[:, 0]], axis=1)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    proj = hull @ normals.T  # (V, E)
    widths = proj.max(axis=0) - proj.min(axis=0)
    return float(np.min(widths)), float(np.max(_pdist(hull)))


def _closed_bspline(knots, control_points, degree) -> tuple[_si.BSpline, float, float]:
    """A scipy evaluator of a periodic B-spline (wrapped net, unclamped periodic knots)."""
    knots = np.asarray(knots, dtype=np.float64)
    cp = np.asarray(control_points, dtype=np.float64)
    n = cp.shape[0]
    return _si.BSpline(knots, cp, degree, extrapolate="periodic"), float(knots[degree]), float(knots[n])


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def _prepare_contour(points2d, ordering: str, convex_hull: bool) -> np.ndarray:
    """Steps 2-3: distinct points, circle-like order, counter-clockwise, optional hull."""
    p = np.asarray(points2d, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or not np.all(np.isfinite(p)):
        raise GeometryError(f"a section contour must be finite (M, 2) points, got {p.shape}")
    if p.shape[0] > 1 and np.allclose(p[0], p[-1]):
        p = p[:-1]
    if p.shape[0]:
        keep = np.concatenate([[True], np.linalg.norm(np.diff(p, axis=0), axis=1) > 1e-9])
        p = p[keep]
    if ordering == "atan2":
        m = p.mean(axis=0)
        p = p[np.argsort(np.arctan2(p[:, 1] - m[1], p[:, 0] - m[0]), kind="stable")]
    elif ordering != "contour":
        raise GeometryError(f"ordering must be 'contour' or 'atan2', got {ordering!r}")
    if p.shape[0] < 8:
        raise GeometryError(f"a section contour has only {p.shape[0]} distinct points (need 8)")
    area, _ = _polygon_area_centroid(p)
    if area < 0:
        p = p[::-1]
    if convex_hull:
        try:
            p = p[np.sort(ConvexHull(p).vertices)]
        except QhullError:
            raise GeometryError("a section contour is degenerate (collinear points)") from None
        area, _ = _polygon_area_centroid(p)
        if area < 0:
            p = p[::-1]
        if p.shape[0] < 8:
            raise GeometryError(f"the convex hull of a section has only {p.shape[0]} vertices (need 8)")
    if not abs(area) > 0:
        raise GeometryError("a section contour encloses no area")
    # Start the data at the smallest polar angle so that the spline's seam is reproducible.
    m = p.mean(axis=0)
    return np.roll(p, -int(np.argmin(np.abs(np.arctan2(p[:, 1] - m[1], p[:, 0] - m[0])))), axis=0)


def _perimeter(p: np.ndarray) -> float:
    return float(np.sum(np.linalg.norm(np.roll(p, -1, axis=0) - p, axis=1)))


def _resample_polyline(p: np.ndarray, m: int) -> np.ndarray:
    """``m`` points equally spaced in arclength along the closed polygon ``p`` (K, 2), starting
    at ``p[0]`` (the polygon is the marching-squares contour itself, so this loses nothing)."""
    q = np.vstack([p, p[:1]])
    seg = np.linalg.norm(np.diff(q, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    t = np.linspace(0.0, cum[-1], m, endpoint=False)
    return np.stack([np.interp(t, cum, q[:, 0]), np.interp(t, cum, q[:, 1])], axis=1)


def _fit_closed_batch(contours: list, n_control: int, degree: int):
    """Step 4a: one batched periodic least-squares fit (aortaiga.fitting.approximate_closed;
    uniform knots shared by all sections). Returns (knots (S, K), control points (S, n + p, 2)).

    JAX compiles the fit once per array shape, so the shapes are bucketed: every contour is
    resampled to ``4 n`` points equally spaced in arclength (``n`` = control points, a
    multiple of 4) and the batch is padded to a power of two (at least 8) with copies of the
    last contour. Repeated calls (centerline refinement, final sections, other patients) then
    reuse the compiled fit.
    """
    from ..fitting import FitOptions, approximate_closed

    m = 4 * int(n_control)
    batch = [_resample_polyline(c, m) for c in contours]
    size = max(8, 1 << (len(batch) - 1).bit_length())
    stack = np.stack(batch + [batch[-1]] * (size - len(batch)))
    try:
        fit = approximate_closed(stack, int(n_control), degree=int(degree),
                                 options=FitOptions(n_project=0, bucket=True))
    except FittingError as exc:
        raise GeometryError(f"circular spline regression of the sections failed: {exc}") from None
    return np.asarray(fit.knots)[: len(batch)], np.asarray(fit.control_points)[: len(batch)]


def _resample_polar(knots, cp, degree, n_points, start_angle_rad) -> ContourResult:
    """Step 4b: dense samples, area, centroid, caliper widths and the polar resampling."""
    bs, lo, hi = _closed_bspline(knots, cp, degree)
    n_unique = cp.shape[0] - degree
    k = max(400, 24 * n_unique)
    u = np.linspace(lo, hi, k, endpoint=False)
    dense = bs(u)
    area, centroid = _polygon_area_centroid(dense)
    if area < 0:  # the fit reversed orientation (data were counter-clockwise): keep ccw
        dense, u = dense[::-1], u[::-1]
        area = -area
    if not area > 0:
        raise GeometryError("a section's regression spline encloses no area")
    d_min, d_max = _caliper_widths(dense)
    theta = start_angle_rad + 2 * np.pi * np.arange(int(n_points)) / int(n_points)
    rel = dense - centroid
    phi = np.arctan2(rel[:, 1], rel[:, 0])
    nxt = np.roll(np.arange(k), -1)
    dphi = _wrap(phi[nxt] - phi)
    star = bool(np.all(dphi > 0))
    out = np.empty((theta.size, 2))
    period = hi - lo
    for j, th in enumerate(theta):
        f0 = _wrap(phi - th)
        # Sign change of the wrapped angle between consecutive samples (not at the +-pi jump).
        cross = np.flatnonzero((f0 <= 0) & (f0[nxt] > 0) & (np.abs(dphi) < np.pi / 2))
        if cross.size == 0:
            raise GeometryError("a polar ray misses the section contour (degenerate contour)")
        if cross.size > 1:
            star = False
            # The outermost crossing: the lumen's outline seen from the centroid.
            cross = cross[[int(np.argmax(np.linalg.norm(rel[cross], axis=1)))]]
        i0 = int(cross[0])
        du = (u[nxt[i0]] - u[i0] + 0.5 * period) % period - 0.5 * period
        uu = u[i0] + (-f0[i0] / dphi[i0]) * du
        for _ in range(8):  # Newton on wrap(phi(u) - theta) = 0
            q = bs(uu) - centroid
            dq = bs(uu, nu=1)
            g = _wrap(math.atan2(q[1], q[0]) - th)
            dg = (q[0] * dq[1] - q[1] * dq[0]) / (q @ q)
            if dg == 0:
                break
            step = g / dg
            uu -= step
            if abs(step) < 1e-13 * period:
                break
        out[j] = bs(uu)
    return ContourResult(out, centroid, float(area), d_min, d_max, dense, star,
                         np.asarray(knots), np.asarray(cp), int(degree))


def default_contour_control_points(contours: Sequence, knot_spacing_mm: float) -> int:
    """Control points of the circular regression shared by all sections: the median
    perimeter over ``knot_spacing_mm``, rounded up to a multiple of 4 (few compiled shapes),
    at least 12."""
    per = float(np.median([_perimeter(np.asarray(c)) for c in contours]))
    n = max(12, int(math.ceil(per / float(knot_spacing_mm))))
    return 4 * int(math.ceil(n / 4))


def process_contours(
    contours: Sequence,
    *,
    n_points: int = 20,
    start_angle_rad: float = 0.0,
    ordering: str = "contour",
    convex_hull: bool = False,
    n_control: int | None = None,
    knot_spacing_mm: float = 2.0,
    degree: int = 3,
) -> list[ContourResult]:
    """The reference's per-section steps (thesis §4.2.1) on planar wall contours, batched.

    Args:
        contours: wall points in plane coordinates (mm), each ``(M_i, 2)``; for
            ``ordering="contour"`` in polygon order (either orientation), for ``"atan2"`` any
            order.
        n_points: number ``N`` of resampled points (default 20, every 18 degrees).
        start_angle_rad: polar angle of point 0 in the plane's frame.
        ordering: ``"atan2"`` sorts the points by their polar angle about their mean (the
            reference's circle-like sorting; scrambles a non-star-shaped contour);
            ``"contour"`` keeps the polygon order (the same on a star-shaped contour).
        convex_hull: keep only the convex hull's vertices (the reference's step 3: drops the
            staircase corners of a binary mask, but cuts across a non-convex lumen).
        n_control: control points of the circular regression, one for all sections (so that
            they share a knot vector); default :func:`default_contour_control_points`. The
            contours are resampled to ``4 n_control`` points equally spaced in arclength.
        knot_spacing_mm: arclength per control point of the default.
        degree: degree of the regression spline.

    Returns:
        One :class:`ContourResult` per contour, in order.

    Raises:
        GeometryError: a contour with fewer than 8 distinct points or no area, or a failed
            regression.
    """
    if int(n_points) < 3:
        raise GeometryError(f"n_points must be at least 3, got {n_points}")
    prepared = [_prepare_contour(c, ordering, convex_hull) for c in contours]
    if not prepared:
        return []
    if n_control is None:
        n_control = default_contour_control_points(prepared, knot_spacing_mm)
    if int(n_control) < int(degree) + 1:
        raise GeometryError(f"n_control must be at least degree + 1 = {int(degree) + 1}")
    knots, cps = _fit_closed_batch(prepared, int(n_control), int(degree))
    return [_resample_polar(knots[i], cps[i], int(degree), n_points, start_angle_rad)
            for i in range(len(prepared))]


def process_contour(points2d, **kwargs) -> ContourResult:
    """:func:`process_contours` on one contour (same keyword arguments)."""
    return process_contours([points2d], **kwargs)[0]


# ------------------------------------------------------------------------------------------
# Image sampling
# ------------------------------------------------------------------------------------------
def _as_image(image, affine):
    if image is None:
        return None, affine
    if hasattr(image, "array") and hasattr(image, "affine"):
        arr, aff = np.asarray(image.array), np.asarray(image.affine, dtype=np.float64)
        if affine is not None and not np.allclose(aff, np.asarray(affine, dtype=np.float64)):
            raise GeometryError("the image's own affine differs from the affine given")
        return arr, aff
    return np.asarray(image), (None if affine is None else np.asarray(affine, dtype=np.float64))


def estimate_lumen_level(image, mask, affine=None) -> float:
    """The lumen wall's iso-intensity: half-way between the median intensity of the mask's
    interior (eroded by one voxel) and that of a shell two to four voxels outside it.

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
    inner = _ndi.binary_erosion(m)
    if not inner.any():
        inner = m
    d2 = _ndi.binary_dilation(m, iterations=2)
    d4 = _ndi.binary_dilation(d2, iterations=2)
    shell = d4 & ~d2
    if not shell.any():
        raise GeometryError("the lumen mask fills the volume; no background to compare with")
    return float(0.5 * (np.median(img[inner]) + np.median(img[shell])))


@dataclasses.dataclass
class _Sampler:
    """Crop of the image (and mask) around the centerline, indexed in LPS mm."""

    image: np.ndarray | None  # crop (a view at order <= 1; spline coefficients above) or None
    mask: np.ndarray | None  # uint8 crop (a view of the boolean mask) or None
    inv: np.ndarray  # 4x4: LPS -> crop index
    order: int
    shape: tuple

    def sample(self, arr, pts, order):
        idx = pts @ self.inv[:3, :3].T + self.inv[:3, 3]
        # ndimage interpolates in double whatever the input type: asking for float64 output
        # gives the same values as a float64 copy of the crop would, without the copy.
        vals = _ndi.map_coordinates(arr, idx.reshape(-1, 3).T, order=order, mode="constant",
                                    cval=np.nan, prefilter=False, output=np.float64)
        return vals.reshape(pts.shape[:-1])


def _make_sampler(image, mask, affine, centres, radius_bound, order) -> _Sampler:
    """Crop around the centres. At ``order <= 1`` the image and mask are sampled in place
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
    return _Sampler(img, msk, inv, order, img.shape if img is not None else msk.shape)


def _point_in_polygon(pt, poly) -> bool:
    x, y = pt
    xs, ys = poly[:, 0], poly[:, 1]
    xn, yn = np.roll(xs, -1), np.roll(ys, -1)
    cond = (ys > y) != (yn > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xint = xs + (y - ys) * (xn - xs) / (yn - ys)
    return bool(np.count_nonzero(cond & (x < xint)) % 2)


def _plane_contour(sampler, centre, frame, half_mm, pixel_mm, level, curvature_normal,
                   curvature_radius, mask_margin_mm):
    """Wall contour (plane mm coords, (M, 2)) of the component enclosing the plane origin, and
    flags. Returns (None, flags, why) when no enclosing contour exists."""
    from skimage import measure

    n = int(math.ceil(half_mm / pixel_mm))
    g = np.arange(-n, n + 1) * pixel_mm
    aa, bb = np.meshgrid(g, g, indexing="ij")
    pts = centre + aa[..., None] * frame[:, 0] + bb[..., None] * frame[:, 1]
    flags = 0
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
        far = dist > mask_margin_mm
        # Bright pixels beyond the margin belong to something else (a touching vessel). Split
        # the rim between it and the mask at the midline (a Voronoi split, like a watershed),
        # so that the contour runs through the gap and not along the margin.
        foreign = far & (field > lev)
        if np.any(foreign):
            dist_foreign = _ndi.distance_transform_edt(~foreign) * pixel_mm
            far |= ~inside & (dist_foreign < dist)
        blank |= far
    if curvature_normal is not None and np.isfinite(curvature_radius):
        beyond = (aa * (curvature_normal @ frame[:, 0]) + bb * (curvature_normal @ frame[:, 1])
                  ) >= curvature_radius
        blank_curv = beyond
        blank |= beyond
    else:
        blank_curv = np.zeros_like(blank)
    f = np.where(blank, low, field)
    f = np.pad(f, 1, constant_values=low)
    if not f[n + 1, n + 1] > lev:
        return None, flags, "the centerline point is not inside the lumen in this plane"
    best, best_area = None, np.inf
    for c in measure.find_contours(f, lev):
        if c.shape[0] < 4 or not np.allclose(c[0], c[-1]):
            continue
        poly = (c - (n + 1)) * pixel_mm  # (row -> a, col -> b)
        if not _point_in_polygon((0.0, 0.0), poly):
            continue
        area = abs(_polygon_area_centroid(poly)[0])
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


def _resolve_stations(centerline, stations, n_sections, spacing_mm):
    if stations is not None:
        s = np.asarray(stations, dtype=np.float64).reshape(-1)
        if s.size < 2 or np.any(np.diff(s) <= 0):
            raise GeometryError("stations must be at least 2 strictly increasing arclengths (mm)")
        centerline.parameter(s)  # validates the range
        return s
    if n_sections is not None:
        return centerline.stations(count=int(n_sections))
    if spacing_mm is not None:
        return centerline.stations(spacing_mm=float(spacing_mm))
    raise GeometryError("give stations, n_sections or spacing_mm")


def _initial_radius(sampler, centre, frame, level, pixel_mm, limit_mm):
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


def sample_sections(
    centerline: Centerline,
    image=None,
    affine=None,
    *,
    level: float | None = None,
    mask=None,
    stations=None,
    n_sections: int | None = None,
    spacing_mm: float | None = None,
    n_points: int = 20,
    start_angle_deg: float = 0.0,
    reference=None,
    plane_radius_mm: float | None = None,
    max_plane_radius_mm: float | None = None,
    pixel_mm: float | None = None,
    order: int = 1,
    mask_margin_mm: float | None = None,
    ordering: str = "contour",
    convex_hull: bool = False,
    contour_knot_spacing_mm: float | None = None,
    contour_control_points: int | None = None,
    neighbour_tolerance: float = 0.35,
    segments=None,
    on_failure: str = "drop",
    frames=None,
) -> Sections:
    """Lumen sections perpendicular to ``centerline`` from the intensity image and/or mask.

    Args:
        centerline: the :class:`Centerline` (root -> distal).
        image: intensity volume ``(n0, n1, n2)`` (array index in axis order -> LPS by
            ``affine``) or an object with ``.array`` and ``.affine`` (e.g. a
            :class:`aortaiga.imaging.Volume`). ``None``: contour the mask instead.
        affine: ``(4, 4)`` index -> LPS mm (taken from ``image``/``mask`` objects if omitted).
        level: intensity of the lumen wall (e.g. the tracker's ``lumen_level``, or
            :func:`estimate_lumen_level`); required with ``image``. A callable ``level(s)``
            (arclength mm ``(S,)`` -> ``(S,)``) gives each station its own level: MR coil
            sensitivity and the tissue around the aorta change along it.
        mask: boolean lumen mask on the same grid (optional with ``image``: pixels farther than
            ``mask_margin_mm`` from it are ignored, which keeps touching neighbours out).
        stations, n_sections, spacing_mm: the stations (mm), or their count, or their spacing
            over ``[0, L]`` (exactly one).
        n_points: points per section ``N`` (default 20, i.e. every 18 degrees).
        start_angle_deg: polar angle of point 0 in the frame (degrees).
        reference: root reference direction of the frames (see
            :meth:`Centerline.frames`).
        plane_radius_mm: half-width of the sampling plane; default twice a ray-cast estimate
            of the local radius, doubled while the contour touches the plane's edge.
        max_plane_radius_mm: cap on the half-width (default 8 times the first estimate).
        pixel_mm: in-plane sampling step (default half the smallest voxel spacing).
        order: interpolation order of the intensity (1 trilinear, 3 cubic spline).
        mask_margin_mm: how far outside the mask the wall may lie (default: half the sum of
            the voxel's edges projected on the section plane, the partial-volume rim; the
            interpolated mask already reaches half a voxel out).
        ordering, convex_hull: see :func:`process_contour`.
        contour_knot_spacing_mm: arclength per control point of the circular regression
            (default three times the largest voxel spacing: the iso-contour of a sampled image
            carries a ripple at the voxel scale, up to ~0.1 mm, which a spline with knots
            farther apart than the voxels averages out).
        contour_control_points: the regression's control points per section, overriding the
            knot spacing (the same for every section; see
            :func:`default_contour_control_points`).
        neighbour_tolerance: ``FLAG_NEIGHBOUR`` when a section's area deviates from the median
            of the sections within a quarter of the count on either side by more than this
            fraction, or when its solidity (area / convex-hull area) is below
            ``1 - neighbour_tolerance / 4`` (default 0.35: solidity 0.9125), or when the
            polar radius at some angle departs from the median of the neighbouring sections'
            radii at that angle by more than ``neighbour_tolerance / 3`` of its median radius
            (a bump: branch origin, touching vessel).
        segments: labels passed through: a sequence of ``S`` strings, or a callable
            ``f(stations_mm) -> S strings``; default all ``""`` (see :func:`label_segments`).
        on_failure: ``"drop"`` a station whose contour cannot be found (recorded in
            ``warnings``) or ``"raise"`` :class:`GeometryError`.
        frames: ``(S, 3, 3)`` orthonormal frames of the stations (columns: in-plane x, y and
            the plane's normal) overriding the centerline's rotation-minimizing frames, e.g.
            planes tilted away from the perpendicular so that neighbours do not cut each other.

    Returns:
        :class:`Sections` of the stations that produced a contour.

    Raises:
        GeometryError: no image and no mask, a missing level, a bad station, fewer than two
            sections left, or (``on_failure="raise"``) a station without a contour.
    """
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
    if img is not None and (level is None or (not callable(level) and not math.isfinite(float(level)))):
        raise GeometryError("an intensity image needs the lumen level (e.g. the tracker's "
                            "lumen_level or estimate_lumen_level(image, mask))")
    if on_failure not in ("drop", "raise"):
        raise GeometryError(f"on_failure must be 'drop' or 'raise', got {on_failure!r}")
    if order not in (0, 1, 2, 3, 4, 5):
        raise GeometryError(f"order must be 0..5, got {order!r}")
    spacing = np.linalg.norm(aff[:3, :3], axis=0)
    pixel = float(pixel_mm) if pixel_mm is not None else 0.5 * float(np.min(spacing))
    margin = None if mask_margin_mm is None else float(mask_margin_mm)
    axes_unit = aff[:3, :3] / spacing
    knot_len = (float(contour_knot_spacing_mm) if contour_knot_spacing_mm is not None
                else 3.0 * float(np.max(spacing)))

    s = _resolve_stations(centerline, stations, n_sections, spacing_mm)
    levels = _station_levels(level, s)
    level = None if levels is None else float(np.median(levels))
    centres = centerline.points(s)
    if frames is None:
        frames = centerline.frames(s, reference=reference)
    else:
        frames = np.asarray(frames, dtype=np.float64)
        if frames.shape != (len(s), 3, 3):
            raise GeometryError(f"frames must have shape ({len(s)}, 3, 3), got {frames.shape}")
    kappa = centerline.curvature(s)
    # Principal normal (towards the centre of curvature) for the curvature guard.
    u = centerline.parameter(s)
    d1 = centerline._bspline(u, nu=1)
    d2 = centerline._bspline(u, nu=2)
    tang = frames[:, :, 2]
    acc = d2 - np.einsum("ij,ij->i", d2, tang)[:, None] * tang
    acc_n = np.linalg.norm(acc, axis=1)
    normals = np.where(acc_n[:, None] > 1e-12, acc / np.maximum(acc_n, 1e-300)[:, None], 0.0)
    rho = np.where(kappa > 1e-9, 1.0 / np.maximum(kappa, 1e-300), np.inf)
    del d1

    cap_default = max_plane_radius_mm
    bound = float(max_plane_radius_mm) if max_plane_radius_mm is not None else (
        float(plane_radius_mm) * 2 if plane_radius_mm is not None else 0.0)
    # Crop bound: estimate from a coarse ray-cast on the full arrays at the middle station.
    probe = _make_sampler(img, msk, aff, centres, 0.0 if bound else 60.0, 1)
    if not bound:
        est = [
            _initial_radius(probe, centres[i], frames[i], level, pixel, 60.0)
            for i in np.linspace(0, len(s) - 1, min(len(s), 7)).astype(int)
        ]
        bound = 8.0 * max(max(est), 2 * pixel)
    sampler = _make_sampler(img, msk, aff, centres, bound, order)

    found, warns = [], []
    start = math.radians(float(start_angle_deg))
    r_prev = None
    for i in range(len(s)):
        c, fr = centres[i], frames[i]
        if plane_radius_mm is not None:
            half = float(plane_radius_mm)
            cap = float(cap_default) if cap_default is not None else half
        else:
            r0 = _initial_radius(sampler, c, fr, levels[i] if levels is not None else None, pixel, bound / 2)
            if r_prev is not None:
                r0 = max(r0, 0.5 * r_prev)
            half = 2.0 * max(r0, 2 * pixel)
            cap = float(cap_default) if cap_default is not None else bound
        if margin is None:
            # The voxel's extent within this plane: the partial-volume rim of the wall.
            cosines = np.abs(fr[:, 2] @ axes_unit)
            margin_i = 0.5 * float(np.sum(spacing * np.sqrt(np.clip(1 - cosines**2, 0, 1))))
        else:
            margin_i = margin
        why = ""
        while True:
            poly, fl, why = _plane_contour(sampler, c, fr, half, pixel, levels[i] if levels is not None else None,
                                           normals[i] if acc_n[i] > 1e-12 else None, rho[i],
                                           margin_i)
            if poly is None or not (fl & FLAG_BORDER) or half >= cap:
                break
            half = min(2 * half, cap)
        if poly is None:
            msg = f"station s = {s[i]:.2f} mm: {why}"
            if on_failure == "raise":
                raise GeometryError(msg + "; check the centerline and the lumen level")
            warns.append(msg + " (dropped)")
            continue
        r_prev = float(np.max(np.linalg.norm(poly, axis=1)))
        found.append((i, poly, fl))
    return _finish(centerline, s, centres, frames, found, warns, n_points, start, ordering,
                   convex_hull, knot_len, contour_control_points, neighbour_tolerance, segments,
                   on_failure)


def _finish(centerline, s, centres, frames, found, warns, n_points, start, ordering, convex_hull,
            knot_len, n_control, neighbour_tolerance, segments, on_failure) -> Sections:
    """Per-contour steps for the found contours (batched regression), then assembly."""
    prepared = []
    for i, poly, fl in found:
        try:
            prepared.append((i, poly, fl, _prepare_contour(poly, ordering, convex_hull)))
        except GeometryError as exc:
            if on_failure == "raise":
                raise GeometryError(f"station s = {s[i]:.2f} mm: {exc}") from None
            warns.append(f"station s = {s[i]:.2f} mm: {exc} (dropped)")
    results, keep, flags, contours3d = [], [], [], []
    if prepared:
        cons = [x[3] for x in prepared]
        nc = int(n_control) if n_control is not None else default_contour_control_points(cons, knot_len)
        res_all = process_contours(cons, n_points=n_points, start_angle_rad=start,
                                   ordering="contour", convex_hull=False, n_control=nc)
        for (i, poly, fl, _), res in zip(prepared, res_all):
            if not res.star_shaped:
                fl |= FLAG_NOT_STAR
            results.append(res)
            keep.append(i)
            flags.append(fl)
            contours3d.append(centres[i] + poly @ frames[i][:, :2].T)
    return _assemble(centerline, s, centres, frames, keep, results, flags, warns, contours3d,
                     n_points, start, neighbour_tolerance, segments)


def _assemble(centerline, s, centres, frames, keep, results, flags, warns, contours3d,
              n_points, start, neighbour_tolerance, segments) -> Sections:
    if len(keep) < 2:
        raise GeometryError(
            f"only {len(keep)} of {len(s)} sections produced a lumen contour; "
            + ("; ".join(warns[:3]) if warns else "check the centerline, mask and lumen level")
        )
    keep = np.asarray(keep)
    s_k, c_k, f_k = s[keep], centres[keep], frames[keep]
    pts = np.stack([c_k[j] + r.points @ f_k[j][:, :2].T for j, r in enumerate(results)])
    cen = np.stack([c_k[j] + r.centroid @ f_k[j][:, :2].T for j, r in enumerate(results)])
    area = np.array([r.area_mm2 for r in results])
    dmin = np.array([r.d_min_mm for r in results])
    dmax = np.array([r.d_max_mm for r in results])
    fl = np.asarray(flags, dtype=np.int64)
    # Neighbour test. (a) The area deviates from the median of the three sections on each
    # side (a real aorta widens and narrows along its length -- the ascending aorta is often
    # much wider than the arch --, so the window is local); (b) the solidity (area /
    # convex-hull area) is low: two round lumina joined by partial volume have a waist (two
    # touching equal circles: 0.79; a lumen with a 4 mm dent: 0.96).
    S = len(keep)
    half = 3
    for j in range(S):
        nb = [area[k] for k in range(max(0, j - half), min(S, j + half + 1)) if k != j]
        if len(nb) >= 2:
            med = float(np.median(nb))
            if abs(area[j] - med) > neighbour_tolerance * med:
                fl[j] |= FLAG_NEIGHBOUR
        try:
            hull_area = ConvexHull(results[j].dense).volume
        except QhullError:
            hull_area = area[j]
        if area[j] < (1.0 - 0.25 * neighbour_tolerance) * hull_area:
            fl[j] |= FLAG_NEIGHBOUR
    # (c) A bump on one side (a branch origin, a touching vessel cut obliquely): the polar
    # radius of point k departs from the median of the same angle over the neighbouring
    # sections by more than neighbour_tolerance / 3 of the section's median radius.
    rad = np.linalg.norm(pts - cen[:, None, :], axis=-1)  # (S, N)
    for j in range(S):
        nb = [k for k in range(max(0, j - 2), min(S, j + 3)) if k != j]
        if len(nb) >= 2:
            ref = np.median(rad[nb], axis=0)
            if np.max(np.abs(rad[j] - ref)) > (neighbour_tolerance / 3.0) * np.median(rad[j]):
                fl[j] |= FLAG_NEIGHBOUR
    # Adjacent planes must not cut each other's section (a loft would fold there).
    dense3d = [c_k[j] + r.dense @ f_k[j][:, :2].T for j, r in enumerate(results)]
    for j in range(S - 1):
        t0, t1 = f_k[j][:, 2], f_k[j + 1][:, 2]
        ahead = (dense3d[j + 1] - c_k[j]) @ t0
        behind = (dense3d[j] - c_k[j + 1]) @ t1
        if np.min(ahead) <= 0 or np.max(behind) >= 0:
            fl[j] |= FLAG_INTERSECTS
            fl[j + 1] |= FLAG_INTERSECTS
    if segments is None:
        seg = np.array([""] * S, dtype=object)
    elif callable(segments):
        seg = np.asarray(list(segments(s_k)), dtype=object)
    else:
        seg_all = np.asarray(list(segments), dtype=object)
        if seg_all.shape[0] != s.shape[0]:
            raise GeometryError(f"{seg_all.shape[0]} segment labels for {s.shape[0]} stations")
        seg = seg_all[keep]
    if seg.shape != (S,):
        raise GeometryError(f"segment labels must be one per section ({S}), got {seg.shape}")
    for j in range(S):
        if fl[j]:
            names = [n for b, n in FLAG_NAMES.items() if fl[j] & b]
            warns.append(f"station s = {s_k[j]:.2f} mm flagged: {', '.join(names)}")
    angles = start + 2 * np.pi * np.arange(int(n_points)) / int(n_points)
    return Sections(s_k, c_k, f_k, angles, pts, cen, dmin, dmax, area, fl, seg,
                    tuple(contours3d), tuple(warns))


# ------------------------------------------------------------------------------------------
# Mesh source
# ------------------------------------------------------------------------------------------
def _mesh_plane_loops(vertices, faces, centre, normal):
    """Closed loops (lists of 3D points) of the plane through ``centre`` with ``normal``."""
    d = (vertices - centre) @ normal
    pos = d >= 0  # a vertex on the plane counts as positive (consistent, avoids degeneracy)
    fpos = pos[faces]
    cut = np.flatnonzero(fpos.any(axis=1) & ~fpos.all(axis=1))
    if cut.size == 0:
        return []
    segs = []
    for fi in cut:
        tri = faces[fi]
        ends = []
        for a, b in ((tri[0], tri[1]), (tri[1], tri[2]), (tri[2], tri[0])):
            if pos[a] != pos[b]:
                ends.append((min(a, b), max(a, b)))
        if len(ends) == 2:
            segs.append(ends)
    adj: dict = {}
    for e0, e1 in segs:
        adj.setdefault(e0, []).append(e1)
        adj.setdefault(e1, []).append(e0)

    def point(e):
        a, b = e
        t = d[a] / (d[a] - d[b])
        return vertices[a] + t * (vertices[b] - vertices[a])

    seen, loops = set(), []
    for e in adj:
        if e in seen:
            continue
        loop, prev, cur = [e], None, e
        seen.add(e)
        closed = False
        while True:
            nxt = [x for x in adj[cur] if x != prev]
            if not nxt:
                break
            n_ = nxt[0]
            if n_ == e:
                closed = True
                break
            if n_ in seen:
                break
            seen.add(n_)
            loop.append(n_)
            prev, cur = cur, n_
        if closed and len(loop) >= 3:
            loops.append(np.array([point(x) for x in loop]))
    return loops


def sections_from_mesh(
    centerline: Centerline,
    vertices,
    faces,
    *,
    stations=None,
    n_sections: int | None = None,
    spacing_mm: float | None = None,
    n_points: int = 20,
    start_angle_deg: float = 0.0,
    reference=None,
    ordering: str = "contour",
    convex_hull: bool = False,
    contour_knot_spacing_mm: float | None = None,
    contour_control_points: int | None = None,
    neighbour_tolerance: float = 0.35,
    segments=None,
    on_failure: str = "drop",
) -> Sections:
    """Lumen sections perpendicular to ``centerline`` from a closed lumen surface mesh.

    Args:
        vertices: mesh vertices, LPS mm, shape ``(V, 3)``.
        faces: triangles, vertex indices, shape ``(F, 3)``.
        contour_knot_spacing_mm: arclength per control point of the regression (default
            three times the median mesh edge length).
        contour_control_points: as :func:`sample_sections`.
        Others as :func:`sample_sections`.

    Returns:
        :class:`Sections` (the loop enclosing the centerline point, smallest such loop).
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise GeometryError(f"a mesh needs vertices (V, 3) and triangles (F, 3), got {v.shape}, {f.shape}")
    if f.size and (f.min() < 0 or f.max() >= v.shape[0]):
        raise GeometryError("mesh faces index vertices that do not exist")
    if on_failure not in ("drop", "raise"):
        raise GeometryError(f"on_failure must be 'drop' or 'raise', got {on_failure!r}")
    f = f.astype(np.int64)
    if contour_knot_spacing_mm is None:
        e = np.linalg.norm(v[f[:, 0]] - v[f[:, 1]], axis=1)
        knot_len = 3.0 * float(np.median(e)) if e.size else 3.0
    else:
        knot_len = float(contour_knot_spacing_mm)
    s = _resolve_stations(centerline, stations, n_sections, spacing_mm)
    centres = centerline.points(s)
    frames = centerline.frames(s, reference=reference)
    start = math.radians(float(start_angle_deg))
    found, warns = [], []
    for i in range(len(s)):
        c, fr = centres[i], frames[i]
        best, best_area = None, np.inf
        for loop in _mesh_plane_loops(v, f, c, fr[:, 2]):
            poly = (loop - c) @ fr[:, :2]
            if not _point_in_polygon((0.0, 0.0), poly):
                continue
            a = abs(_polygon_area_centroid(poly)[0])
            if a < best_area:
                best, best_area = poly, a
        if best is None:
            msg = f"station s = {s[i]:.2f} mm: no closed mesh loop encloses the centerline point"
            if on_failure == "raise":
                raise GeometryError(msg + "; is the mesh closed and the centerline inside it?")
            warns.append(msg + " (dropped)")
            continue
        found.append((i, best, 0))
    return _finish(centerline, s, centres, frames, found, warns, n_points, start, ordering,
                   convex_hull, knot_len, contour_control_points, neighbour_tolerance, segments,
                   on_failure)


# ------------------------------------------------------------------------------------------
# Centerline refinement and segment labels
# ------------------------------------------------------------------------------------------
def refine_centerline(
    centerline: Centerline,
    image=None,
    affine=None,
    *,
    level: float | None = None,
    mask=None,
    spacing_mm: float | None = None,
    iterations: int = 2,
    tolerance_mm: float = 0.01,
    **section_kwargs,
) -> tuple[Centerline, list[float]]:
    """Refit the centerline to the area centroids of its own perpendicular sections.

    Axial-slice centroids lie off the centerline wherever the vessel is oblique to the slices
    (most of all in the arch, where an axial slice cuts the vessel lengthwise). The centroid of
    a section perpendicular to the centerline does not have this bias, so a few rounds of
    "sections -> centroids -> least-squares refit" converge to the lumen's axis.

    Args:
        centerline: the first fit (e.g. :func:`fit_centerline` on the tracker's centroids).
        image, affine, level, mask, section_kwargs: as :func:`sample_sections`.
        spacing_mm: station spacing (default a third of the knot spacing, or 3 mm).
        iterations: at most this many refits.
        tolerance_mm: stop when the centerline moves less than this (max over stations).

    Returns:
        ``(centerline, moves)``: the refined centerline and the maximum displacement (mm) of
        each round.
    """
    h = centerline.knot_spacing_mm
    step = float(spacing_mm) if spacing_mm is not None else (h / 3 if math.isfinite(h) else 3.0)
    moves = []
    cl = centerline
    # One station count and one control-point count for every round: the same array shapes,
    # so the JAX fits compile once.
    count = max(2, int(math.floor(cl.length_mm / step)) + 1)
    n_control = None
    for _ in range(int(iterations)):
        sec = sample_sections(cl, image, affine, level=level, mask=mask, n_sections=count,
                              n_points=8, **section_kwargs)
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


def label_segments(centerline: Centerline, stations, radius_mm) -> np.ndarray:
    """Label stations ``"ascending"``, ``"arch"`` or ``"descending"`` from the geometry.

    A station belongs to the arch when the axial plane (constant LPS ``z``) through it cuts
    the aorta in one piece, i.e. the centerline's other limb at that height is closer
    (horizontally) than the sum of the two radii or does not exist below the top; before the
    arch's highest point it is otherwise ascending, after it descending. This is the
    tracker's and the reference's definition (the first axial slice with one aortic contour).

    Args:
        stations: ``(S,)`` mm; radius_mm: ``(S,)`` lumen radii there (e.g. ``d_max / 2``),
            or a scalar.

    Returns:
        ``(S,)`` array of str.
    """
    s = np.asarray(stations, dtype=np.float64).reshape(-1)
    r = np.broadcast_to(np.asarray(radius_mm, dtype=np.float64), s.shape)
    grid, pts = centerline.sample(0.5)
    z = pts[:, 2]
    top = int(np.argmax(z))
    s_top = grid[top]
    rr = np.interp(grid, s, r)
    out = np.empty(s.shape, dtype=object)
    p_s = centerline.points(s)
    for i, (si, pi) in enumerate(zip(s, p_s)):
        other = slice(top, None) if si <= s_top else slice(0, top + 1)
        zz, gg, pp = z[other], grid[other], pts[other]
        sign = np.sign(zz - pi[2])
        cross = np.flatnonzero(sign[:-1] * sign[1:] <= 0)
        if cross.size == 0:
            out[i] = "ascending" if si <= s_top else "descending"
            continue
        # The crossing nearest to the top along the other limb.
        j = cross[0] if si <= s_top else cross[-1]
        w = (pi[2] - zz[j]) / (zz[j + 1] - zz[j]) if zz[j + 1] != zz[j] else 0.0
        q = pp[j] + w * (pp[j + 1] - pp[j])
        rq = np.interp(gg[j] + w * (gg[j + 1] - gg[j]), grid, rr)
        horiz = float(np.linalg.norm((q - pi)[:2]))
        if horiz < r[i] + rq:
            out[i] = "arch"
        else:
            out[i] = "ascending" if si <= s_top else "descending"
    return out
