"""Lumen sections perpendicular to the centerline from a closed lumen surface mesh.

Each station's plane is intersected with the triangles; the cut edges are chained into closed
loops and the smallest loop enclosing the centerline point is the section's wall contour, which
then goes through the same per-contour steps as the image source.
"""

from __future__ import annotations

import numpy as np
from jaxtyping import ArrayLike, Float, Int

from ..errors import GeometryError
from ._assemble import SectionCandidate, drop_station, finish_sections, station_planes
from ._contour import encloses_origin, polygon_area_centroid
from ._result import Sections
from .centerline import Centerline
from .flags import SectionFlag
from .options import SectionOptions

__all__ = ["sections_from_mesh"]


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



def _mesh_arrays(vertices, faces) -> tuple[np.ndarray, np.ndarray]:
    """Vertices ``(V, 3)`` float64 and triangles ``(F, 3)`` int64, checked."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise GeometryError(f"a mesh needs vertices (V, 3) and triangles (F, 3), got {v.shape}, {f.shape}")
    if f.size and (f.min() < 0 or f.max() >= v.shape[0]):
        raise GeometryError("mesh faces index vertices that do not exist")
    return v, f.astype(np.int64)


def _enclosing_loop(v, f, centre, frame):
    """The smallest plane loop (plane mm ``(M, 2)``) enclosing ``centre``, or ``None``."""
    best, best_area = None, np.inf
    for loop in _mesh_plane_loops(v, f, centre, frame[:, 2]):
        poly = (loop - centre) @ frame[:, :2]
        if not encloses_origin(poly):
            continue
        a = abs(polygon_area_centroid(poly)[0])
        if a < best_area:
            best, best_area = poly, a
    return best


def sections_from_mesh(
    centerline: Centerline,
    vertices: Float[ArrayLike, "V 3"],
    faces: Int[ArrayLike, "F 3"],
    *,
    options: SectionOptions = SectionOptions(),

) -> Sections:
    """Lumen sections perpendicular to ``centerline`` from a closed lumen surface mesh.

    Args:
        centerline: the :class:`Centerline` (root -> distal).
        vertices: mesh vertices, LPS mm, shape ``(V, 3)``.
        faces: triangles, vertex indices, shape ``(F, 3)``.
        options: as :func:`aortaiga.geometry.sample_sections` (its image-only fields are
            ignored); ``contour_knot_spacing_mm`` defaults to three times the median mesh edge
            length.

    Returns:
        :class:`Sections` (the loop enclosing the centerline point, smallest such loop).

    Raises:
        GeometryError: a malformed mesh, a bad station, fewer than two sections left, or
            (``on_failure="raise"``) a station without an enclosing loop.
    """
    v, f = _mesh_arrays(vertices, faces)
    if options.contour_knot_spacing_mm is None:
        e = np.linalg.norm(v[f[:, 0]] - v[f[:, 1]], axis=1)
        knot_len = 3.0 * float(np.median(e)) if e.size else 3.0
    else:
        knot_len = float(options.contour_knot_spacing_mm)
    planes = station_planes(centerline, options)
    s = planes.stations_mm
    candidates, warns = [], []
    for i in range(len(s)):
        best = _enclosing_loop(v, f, planes.centres[i], planes.frames[i])
        if best is None:
            drop_station(options, warns,
                         f"station s = {s[i]:.2f} mm: no closed mesh loop encloses the centerline point",
                         "; is the mesh closed and the centerline inside it?")
            continue
        candidates.append(SectionCandidate(i, best, SectionFlag(0)))
    return finish_sections(planes, candidates, warns, options, knot_len)
