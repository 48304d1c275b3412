"""Planar contour processing, the reference's per-section steps (thesis §4.2.1, steps 2-4).

A wall contour in plane coordinates ``(a, b)`` (mm along the frame's ``(e1, e2)``) is put in a
circle-like order (the contour's own, or ``atan2`` about its mean), optionally replaced by its
convex hull, fitted by a periodic cubic least-squares B-spline shared in shape by all sections
(:func:`aortaiga.fitting.approximate_closed`, batched) and resampled at fixed polar angles about
its area centroid. The polygon helpers (area and centroid, caliper widths, point in polygon)
live here too, as every contour source uses them.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np
from jaxtyping import ArrayLike, Float
from scipy.spatial import ConvexHull, QhullError
from scipy.spatial.distance import pdist as _pdist

from ..errors import FittingError, GeometryError
from ..splines.host import HostSpline

__all__ = [
    "ContourResult",
    "process_contour",
    "process_contours",
    "default_contour_control_points",
    "prepare_contour",
    "polygon_area_centroid",
    "encloses_origin",
]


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

    points: Float[np.ndarray, "N 2"]
    centroid: Float[np.ndarray, " 2"]
    area_mm2: float
    d_min_mm: float
    d_max_mm: float
    dense: Float[np.ndarray, "K 2"]
    star_shaped: bool
    knots: Float[np.ndarray, " knots"]
    control_points: Float[np.ndarray, "n_plus_p 2"]
    degree: int

    def spline(self):
        """The periodic regression curve as an :class:`aortaiga.splines.NURBS` (2D, mm)."""
        from ..splines import NURBS

        return NURBS((self.knots,), self.control_points, (self.degree,), periodic=(True,))


def polygon_area_centroid(p: np.ndarray) -> tuple[float, np.ndarray]:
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


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def prepare_contour(points2d, ordering: str, convex_hull: bool) -> np.ndarray:
    """Steps 2-3 on one contour ``(M, 2)``: distinct points, circle-like order,
    counter-clockwise, optional hull; the result starts at its smallest polar angle."""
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
    area, _ = polygon_area_centroid(p)
    if area < 0:
        p = p[::-1]
    if convex_hull:
        try:
            p = p[np.sort(ConvexHull(p).vertices)]
        except QhullError:
            raise GeometryError("a section contour is degenerate (collinear points)") from None
        area, _ = polygon_area_centroid(p)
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
    multiple of 4) and the fit pads the batch to a power of two, at least 8
    (``FitOptions(bucket=True, coarse_batches=True)``). Repeated calls (centerline refinement,
    final sections, other patients) then reuse the compiled fit.
    """
    from ..fitting import FitOptions, approximate_closed

    m = 4 * int(n_control)
    stack = np.stack([_resample_polyline(c, m) for c in contours])
    try:
        fit = approximate_closed(stack, int(n_control), degree=int(degree),
                                 options=FitOptions(n_project=0, bucket=True, coarse_batches=True))
    except FittingError as exc:
        raise GeometryError(f"circular spline regression of the sections failed: {exc}") from None
    return np.asarray(fit.knots), np.asarray(fit.control_points)


def _resample_polar(knots, cp, degree, n_points, start_angle_rad) -> ContourResult:
    """Step 4b: dense samples, area, centroid, caliper widths and the polar resampling."""
    knots, cp = np.asarray(knots, dtype=np.float64), np.asarray(cp, dtype=np.float64)
    curve = HostSpline.curve(knots, cp, int(degree), periodic=True)
    lo, hi = float(knots[degree]), float(knots[cp.shape[0]])
    n_unique = cp.shape[0] - degree
    k = max(400, 24 * n_unique)
    u = np.linspace(lo, hi, k, endpoint=False)
    dense = curve.evaluate(u)
    area, centroid = polygon_area_centroid(dense)
    if area < 0:  # the fit reversed orientation (data were counter-clockwise): keep ccw
        dense, u = dense[::-1], u[::-1]
        area = -area
    if not area > 0:
        raise GeometryError("a section's regression spline encloses no area")
    d_min, d_max = _caliper_widths(dense)
    theta = start_angle_rad + 2 * np.pi * np.arange(int(n_points)) / int(n_points)
    start, star = _polar_starts(u, dense - centroid, theta, hi - lo)
    out = _polar_newton(curve, centroid, theta, start, hi - lo)
    return ContourResult(out, centroid, float(area), d_min, d_max, dense, star,
                         knots, cp, int(degree))


def _polar_starts(u: np.ndarray, rel: np.ndarray, theta: np.ndarray, period: float):
    """Where each polar ray ``theta`` (N,) leaves the dense samples ``rel`` (K, 2, about the
    centroid, at parameters ``u``): the parameter interpolated in the crossing interval,
    ``(N,)``, and whether every ray crossed once (star-shaped). A ray crossing more than once
    takes the outermost crossing, the lumen's outline seen from the centroid."""
    k = u.shape[0]
    phi = np.arctan2(rel[:, 1], rel[:, 0])
    nxt = np.roll(np.arange(k), -1)
    dphi = _wrap(phi[nxt] - phi)
    star = bool(np.all(dphi > 0))
    f0 = _wrap(phi[None, :] - theta[:, None])  # (N, K)
    # Sign change of the wrapped angle between consecutive samples (not at the +-pi jump).
    cross = (f0 <= 0) & (f0[:, nxt] > 0) & (np.abs(dphi) < np.pi / 2)[None, :]
    count = cross.sum(axis=1)
    if np.any(count == 0):
        raise GeometryError("a polar ray misses the section contour (degenerate contour)")
    star = star and bool(np.all(count == 1))
    radius = np.linalg.norm(rel, axis=1)
    i0 = np.argmax(np.where(cross, radius[None, :], -np.inf), axis=1)  # the first of the outermost
    du = (u[nxt[i0]] - u[i0] + 0.5 * period) % period - 0.5 * period
    f = f0[np.arange(theta.size), i0]
    return u[i0] + (-f / dphi[i0]) * du, star


def _polar_newton(curve: HostSpline, centroid, theta, u, period: float) -> np.ndarray:
    """Newton on ``wrap(phi(u) - theta) = 0`` for all rays at once (at most 8 steps, a ray
    stops when its step falls under ``1e-13`` of the period): the points, ``(N, 2)``."""
    u = np.array(u, dtype=np.float64)
    active = np.ones(u.shape, dtype=bool)
    for _ in range(8):
        d = curve.derivatives(u, order=1)
        q, dq = d[:, 0] - centroid, d[:, 1]
        g = _wrap(np.arctan2(q[:, 1], q[:, 0]) - theta)
        dg = (q[:, 0] * dq[:, 1] - q[:, 1] * dq[:, 0]) / np.einsum("ij,ij->i", q, q)
        active &= dg != 0
        step = np.where(active, g / np.where(dg != 0, dg, 1.0), 0.0)
        u -= step
        active &= ~(np.abs(step) < 1e-13 * period)
        if not np.any(active):
            break
    return curve.evaluate(u)


def default_contour_control_points(
    contours: Sequence[Float[ArrayLike, "M_i 2"]],
    knot_spacing_mm: float,
) -> int:
    """Control points of the circular regression shared by all sections: the median
    perimeter over ``knot_spacing_mm``, rounded up to a multiple of 4 (few compiled shapes),
    at least 12."""
    per = float(np.median([_perimeter(np.asarray(c)) for c in contours]))
    n = max(12, int(math.ceil(per / float(knot_spacing_mm))))
    return 4 * int(math.ceil(n / 4))


def process_contours(
    contours: Sequence[Float[ArrayLike, "M_i 2"]],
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
    prepared = [prepare_contour(c, ordering, convex_hull) for c in contours]
    if not prepared:
        return []
    if n_control is None:
        n_control = default_contour_control_points(prepared, knot_spacing_mm)
    if int(n_control) < int(degree) + 1:
        raise GeometryError(f"n_control must be at least degree + 1 = {int(degree) + 1}")
    knots, cps = _fit_closed_batch(prepared, int(n_control), int(degree))
    return [_resample_polar(knots[i], cps[i], int(degree), n_points, start_angle_rad)
            for i in range(len(prepared))]


def process_contour(points2d: Float[ArrayLike, "M 2"], **kwargs) -> ContourResult:

    """:func:`process_contours` on one contour (same keyword arguments)."""
    return process_contours([points2d], **kwargs)[0]


def encloses_origin(poly: np.ndarray) -> bool:
    """Whether the closed polygon ``poly`` ``(K, 2)`` encloses the plane origin (the
    centerline point): :func:`skimage.measure.points_in_poly`, even-odd rule, a point on the
    boundary counts as inside."""
    from skimage.measure import points_in_poly

    return bool(points_in_poly(_ORIGIN, poly)[0])


_ORIGIN = np.zeros((1, 2))
