"""From the contours found at the stations to :class:`Sections`: the per-contour steps
(batched circular regression and polar resampling), the checks against the neighbouring
sections, and the segment labels. Shared by the image and the mesh sources."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from ..errors import GeometryError
from ._contour import ContourResult, default_contour_control_points, prepare_contour, process_contours
from ._result import Sections
from .centerline import Centerline
from .flags import FLAG_INTERSECTS, FLAG_NEIGHBOUR, FLAG_NOT_STAR, SectionFlag, flag_names
from .options import SectionOptions

__all__ = [
    "SectionCandidate",
    "StationPlanes",
    "resolve_stations",
    "station_planes",
    "drop_station",
    "finish_sections",
]


class StationPlanes(NamedTuple):
    """The section planes: ``stations_mm`` ``(S,)`` arclengths, ``centres`` ``(S, 3)`` LPS mm
    (plane origins on the centerline), ``frames`` ``(S, 3, 3)`` with columns ``(e1, e2, t)``."""

    stations_mm: np.ndarray
    centres: np.ndarray
    frames: np.ndarray


class SectionCandidate(NamedTuple):
    """A wall contour found at a station: ``station`` the index into :class:`StationPlanes`,
    ``contour`` the raw contour in plane mm ``(M, 2)``, ``flags`` what the source noticed."""

    station: int
    contour: np.ndarray
    flags: SectionFlag


def resolve_stations(centerline: Centerline, options: SectionOptions) -> np.ndarray:
    """The stations ``(S,)`` (mm) of ``options``: given, or by count, or by spacing."""
    if options.stations is not None:
        s = np.asarray(options.stations, dtype=np.float64).reshape(-1)
        if s.size < 2 or np.any(np.diff(s) <= 0):
            raise GeometryError("stations must be at least 2 strictly increasing arclengths (mm)")
        centerline.parameter(s)  # validates the range
        return s
    if options.n_sections is not None:
        return centerline.stations(count=int(options.n_sections))
    if options.spacing_mm is not None:
        return centerline.stations(spacing_mm=float(options.spacing_mm))
    raise GeometryError("give stations, n_sections or spacing_mm")


def station_planes(centerline: Centerline, options: SectionOptions, frames=None) -> StationPlanes:
    """The planes at the stations of ``options``: the centerline's rotation-minimizing frames,
    or ``frames`` ``(S, 3, 3)`` given."""
    s = resolve_stations(centerline, options)
    centres = centerline.points(s)
    if frames is None:
        frames = centerline.frames(s, reference=options.reference)
    else:
        frames = np.asarray(frames, dtype=np.float64)
        if frames.shape != (len(s), 3, 3):
            raise GeometryError(f"frames must have shape ({len(s)}, 3, 3), got {frames.shape}")
    return StationPlanes(s, centres, frames)


def drop_station(options: SectionOptions, warns: list, message: str, hint: str) -> None:
    """A station without a contour: raise :class:`GeometryError` (``message`` and ``hint``)
    when ``options.on_failure`` is ``"raise"``, else note ``message`` in ``warns`` as dropped."""
    if options.on_failure == "raise":
        raise GeometryError(message + hint)
    warns.append(message + " (dropped)")


def finish_sections(planes: StationPlanes, candidates: list, warns: list, options: SectionOptions,
                    knot_spacing_mm: float) -> Sections:
    """Per-contour steps for the found contours (batched regression), then assembly.

    Args:
        planes: the stations' planes.
        candidates: the :class:`SectionCandidate` of each station with a contour, in order.
        warns: notes so far (appended to).
        options: ``ordering``, ``convex_hull``, ``contour_control_points``, ``n_points``,
            ``start_angle_deg``, ``on_failure``, ``neighbour_tolerance``, ``segments``.
        knot_spacing_mm: arclength per control point of the regression (when
            ``contour_control_points`` is not given).
    """
    s = planes.stations_mm
    prepared = []
    for cand in candidates:
        try:
            prepared.append((cand, prepare_contour(cand.contour, options.ordering, options.convex_hull)))
        except GeometryError as exc:
            if options.on_failure == "raise":
                raise GeometryError(f"station s = {s[cand.station]:.2f} mm: {exc}") from None
            warns.append(f"station s = {s[cand.station]:.2f} mm: {exc} (dropped)")
    results, kept = [], []
    if prepared:
        cons = [x[1] for x in prepared]
        n_control = options.contour_control_points
        nc = int(n_control) if n_control is not None else default_contour_control_points(cons, knot_spacing_mm)
        res_all = process_contours(cons, n_points=options.n_points,
                                   start_angle_rad=math.radians(float(options.start_angle_deg)),
                                   ordering="contour", convex_hull=False, n_control=nc)
        for (cand, _), res in zip(prepared, res_all):
            fl = cand.flags
            if not res.star_shaped:
                fl |= FLAG_NOT_STAR
            results.append(res)
            kept.append(cand._replace(flags=fl))
    return _assemble(planes, kept, results, warns, options)


def _assemble(planes: StationPlanes, kept: list, results: list, warns: list,
              options: SectionOptions) -> Sections:
    """The :class:`Sections` of the candidates ``kept`` with their processed contours."""
    s, centres, frames = planes
    if len(kept) < 2:
        raise GeometryError(
            f"only {len(kept)} of {len(s)} sections produced a lumen contour; "
            + ("; ".join(warns[:3]) if warns else "check the centerline, mask and lumen level")
        )
    keep = np.asarray([c.station for c in kept])
    s_k, c_k, f_k = s[keep], centres[keep], frames[keep]
    pts = np.stack([c_k[j] + r.points @ f_k[j][:, :2].T for j, r in enumerate(results)])
    cen = np.stack([c_k[j] + r.centroid @ f_k[j][:, :2].T for j, r in enumerate(results)])
    area = np.array([r.area_mm2 for r in results])
    dmin = np.array([r.d_min_mm for r in results])
    dmax = np.array([r.d_max_mm for r in results])
    fl = np.asarray([c.flags for c in kept], dtype=np.int64)
    _flag_neighbours(fl, area, results, pts, cen, float(options.neighbour_tolerance))
    _flag_intersections(fl, results, c_k, f_k)
    seg = _segment_labels(options.segments, s, keep)
    for j in range(len(keep)):
        if fl[j]:
            warns.append(f"station s = {s_k[j]:.2f} mm flagged: {', '.join(flag_names(fl[j]))}")
    n_points = int(options.n_points)
    start = math.radians(float(options.start_angle_deg))
    angles = start + 2 * np.pi * np.arange(n_points) / n_points
    contours3d = tuple(centres[c.station] + c.contour @ frames[c.station][:, :2].T for c in kept)
    return Sections(s_k, c_k, f_k, angles, pts, cen, dmin, dmax, area, fl, seg,
                    contours3d, tuple(warns))


def _flag_neighbours(fl: np.ndarray, area: np.ndarray, results: list[ContourResult],
                     pts: np.ndarray, cen: np.ndarray, neighbour_tolerance: float) -> None:
    """Set ``FLAG_NEIGHBOUR`` in ``fl`` ``(S,)`` where a section departs from its neighbours.

    (a) The area deviates from the median of the three sections on each side (a real aorta
    widens and narrows along its length -- the ascending aorta is often much wider than the
    arch --, so the window is local); (b) the solidity (area / convex-hull area) is low: two
    round lumina joined by partial volume have a waist (two touching equal circles: 0.79; a
    lumen with a 4 mm dent: 0.96); (c) a bump on one side (a branch origin, a touching vessel
    cut obliquely): the polar radius of point k departs from the median of the same angle over
    the neighbouring sections by more than ``neighbour_tolerance / 3`` of the section's median
    radius.
    """
    S = fl.shape[0]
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
    rad = np.linalg.norm(pts - cen[:, None, :], axis=-1)  # (S, N)
    for j in range(S):
        nb = [k for k in range(max(0, j - 2), min(S, j + 3)) if k != j]
        if len(nb) >= 2:
            ref = np.median(rad[nb], axis=0)
            if np.max(np.abs(rad[j] - ref)) > (neighbour_tolerance / 3.0) * np.median(rad[j]):
                fl[j] |= FLAG_NEIGHBOUR


def _flag_intersections(fl: np.ndarray, results: list[ContourResult], centres: np.ndarray,
                        frames: np.ndarray) -> None:
    """Set ``FLAG_INTERSECTS`` in ``fl`` ``(S,)`` on both of two adjacent sections when one
    plane cuts the other's section (a loft through them would fold there)."""
    dense3d = [centres[j] + r.dense @ frames[j][:, :2].T for j, r in enumerate(results)]
    for j in range(fl.shape[0] - 1):
        t0, t1 = frames[j][:, 2], frames[j + 1][:, 2]
        ahead = (dense3d[j + 1] - centres[j]) @ t0
        behind = (dense3d[j] - centres[j + 1]) @ t1
        if np.min(ahead) <= 0 or np.max(behind) >= 0:
            fl[j] |= FLAG_INTERSECTS
            fl[j + 1] |= FLAG_INTERSECTS


def _segment_labels(segments, s: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """The label of each kept section ``(K,)`` from ``segments`` (``None``, a sequence of one
    label per station ``s`` ``(S,)``, or a callable of the kept stations)."""
    S = keep.shape[0]
    if segments is None:
        seg = np.array([""] * S, dtype=object)
    elif callable(segments):
        seg = np.asarray(list(segments(s[keep])), dtype=object)
    else:
        seg_all = np.asarray(list(segments), dtype=object)
        if seg_all.shape[0] != s.shape[0]:
            raise GeometryError(f"{seg_all.shape[0]} segment labels for {s.shape[0]} stations")
        seg = seg_all[keep]
    if seg.shape != (S,):
        raise GeometryError(f"segment labels must be one per section ({S}), got {seg.shape}")
    return seg
