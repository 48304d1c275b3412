"""STL triangulation of a NURBS surface at a given chordal tolerance (binary STL via meshio).

The triangulation is a tensor grid in the parameter domain, conforming by construction: each
knot span of each direction is split into ``n`` equal parts, ``n`` chosen per span by
doubling until the chordal deviation estimate is below ``tolerance`` everywhere in that span
(column of the grid). The estimate compares the surface at the midpoint of every grid edge and
at the centre of every grid cell with the straight edge / the triangle diagonal through it —
the usual midpoint chord-height test (for a curve of curvature ``k`` and chord ``h`` the height
is ``k h^2 / 8``; the midpoint is where it is attained for a circle). A periodic direction
does not repeat its seam line: the triangles wrap around, so a closed tube is watertight
except at its open ends. Triangles are ordered so that their normals point along
``S_u x S_v`` (outward for aortaiga's tubes).

The grid is bounded by the memory available: from the first (coarsest) grid's deviations the
final grid is predicted (the chord height falls with the square of the step), and a tolerance
whose grid would not fit is refused before the refinement, with the tolerance that would fit
(:class:`aortaiga.errors.ResourceLimitError`); each doubling is checked again.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .._atomic import atomic_path
from .._resources import available_memory, check_memory
from ..errors import ExportError
from .export_common import bezier_data, check_surface, export_options

__all__ = ["triangulate", "write_stl"]


def _fine_grid(ex, counts, bern_u, bern_v, fine: int) -> np.ndarray:
    """Surface points at half the grid spacing (``2 counts[s]`` steps in span ``s``), from the
    elements' rational Bézier points and Bernstein values tabulated once on ``2 fine`` steps."""
    pts, wts = ex.bezier_points()
    hom = np.concatenate([pts * wts[..., None], wts[..., None]], axis=-1)  # (E, n_loc, 4)
    p, q = ex.degrees
    off_u = np.concatenate([[0], np.cumsum(2 * counts[0])])
    off_v = np.concatenate([[0], np.cumsum(2 * counts[1])])
    G = np.zeros((off_u[-1] + 1, off_v[-1] + 1, 3))
    for e in range(hom.shape[0]):
        iu, iv = ex.element_grid[e]
        cu, cv = counts[0][iu], counts[1][iv]
        Bu = bern_u[:: fine // cu]  # (2 cu + 1, p + 1)
        Bv = bern_v[:: fine // cv]
        Q = hom[e].reshape(q + 1, p + 1, 4)  # [j, i]: local index i + (p+1) j
        H = np.einsum("ai,bj,jik->abk", Bu, Bv, Q)
        G[off_u[iu] : off_u[iu + 1] + 1, off_v[iv] : off_v[iv + 1] + 1] = H[..., :3] / H[..., 3:]
    return G


#: Per cell of the triangulation grid: its points at half spacing, the deviation tables, two
#: triangles and their vertices, and the STL writer's copies.
_CELL_BYTES = 600.0


def _check_grid_memory(cells: int, tol: float, hint: str) -> None:
    """Refuse a grid of ``cells`` cells that would not fit; ``hint`` says which tolerance does."""
    check_memory(cells * _CELL_BYTES, f"an STL within tolerance {tol:g} ({cells:,} grid cells)",
                 f"ask for a larger tolerance (--tolerance): {hint}")


def _fitting_tolerance(counts, dev_u, dev_v, tol: float, fine: int) -> float:
    """The smallest tolerance (to a few per cent) whose predicted grid fits in memory."""
    budget_cells = available_memory()[0] / _CELL_BYTES
    lo, hi = np.log(tol), np.log(max(float(dev_u.max(initial=0.0)), float(dev_v.max(initial=0.0)), tol))
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if _predicted_cells(counts, dev_u, dev_v, float(np.exp(mid)), fine) > budget_cells:
            lo = mid
        else:
            hi = mid
    return float(np.exp(hi))


def _predicted_cells(counts, dev_u, dev_v, tol: float, fine: int) -> int:
    """Grid cells once every span is split finely enough, from the deviations ``dev_u`` /
    ``dev_v`` of each span on the current grid: the chord height falls as the square of the
    step, and each span's count doubles up to ``fine``."""
    cells = []
    for c, dev in ((counts[0], dev_u), (counts[1], dev_v)):
        factor = np.sqrt(np.maximum(dev, 0.0) / tol)
        doublings = np.ceil(np.log2(np.maximum(factor, 1.0)))
        cells.append(int(np.minimum(c * 2.0 ** doublings, fine).sum()))
    return cells[0] * cells[1]


def triangulate(spline, tolerance: float, max_subdivisions: int = 1024):
    """Vertices and triangles of a surface within ``tolerance`` (chordal, units of the spline).

    Points come from the Bézier extraction (:func:`aortaiga.splines.bezier.bezier_extraction`)
    and :func:`aortaiga.splines.bezier.bernstein`, tabulated once at a fixed size so that no
    new JAX shape (compilation) appears while the grid is refined.

    Args:
        spline: NURBS surface in 3-D.
        tolerance: largest allowed distance between the surface and the triangles (> 0).
        max_subdivisions: cap on the parts of one knot span (rounded up to a power of 2).

    Returns:
        ``(vertices (N, 3) float64, triangles (M, 3) int64, deviation)``: ``deviation`` is the
        largest midpoint chord height measured on the final grid (``<= tolerance``).

    Raises:
        ExportError: bad tolerance, or the tolerance needs more than ``max_subdivisions`` parts
            per knot span.
        ResourceLimitError: the grid for the tolerance would not fit in the memory available.
    """
    from ..splines.bezier import bernstein

    check_surface(spline, "the STL exporter")
    tol = float(tolerance)
    if not np.isfinite(tol) or tol <= 0:
        raise ExportError(f"STL tolerance must be a positive number (units of the spline), got {tolerance!r}")
    fine = 1 << max(1, int(np.ceil(np.log2(max(2, int(max_subdivisions))))))
    ex = bezier_data(spline)
    p, q = ex.degrees
    t = np.linspace(0.0, 1.0, 2 * fine + 1)
    bern_u = np.asarray(bernstein(p, t))[0]
    bern_v = np.asarray(bernstein(q, t))[0]
    counts = [np.ones(n, dtype=int) for n in ex.grid_shape]
    first = True
    while True:
        X, du, dv, dc = _chord_heights(_fine_grid(ex, counts, bern_u, bern_v, fine))
        dev = max(float(du.max()), float(dv.max()), float(dc.max()))
        if first:  # refuse up front a tolerance whose final grid cannot fit
            _check_final_grid(counts, (du, dv, dc), tol, fine)
            first = False
        bad_u, bad_v = _spans_to_refine(counts, du, dv, dc, tol)
        if not (bad_u.any() or bad_v.any()):
            break
        if max(counts[0][bad_u].max(initial=0), counts[1][bad_v].max(initial=0)) >= fine:
            raise ExportError(
                f"STL tolerance {tol:g} needs more than {fine} parts per knot span; ask for a larger "
                f"tolerance (--tolerance): the finest grid reaches {dev:.2g}"
            )
        counts[0][bad_u] *= 2
        counts[1][bad_v] *= 2
        _check_grid_memory(int(counts[0].sum()) * int(counts[1].sum()), tol, f"the grid in hand reaches {dev:.2g}")
    verts, tris = _grid_triangles(X, spline.periodic)
    return verts, tris, dev


def _chord_heights(G: np.ndarray):
    """``(X, du, dv, dc)``: the grid points ``X`` (every other point of the half-spacing grid
    ``G``) and the distances of ``G``'s midpoints from the chords along u, along v and across
    each cell's diagonal."""
    X = G[::2, ::2]
    du = np.linalg.norm(G[1::2, ::2] - 0.5 * (X[:-1] + X[1:]), axis=-1)  # (nu-1, nv)
    dv = np.linalg.norm(G[::2, 1::2] - 0.5 * (X[:, :-1] + X[:, 1:]), axis=-1)  # (nu, nv-1)
    dc = np.linalg.norm(G[1::2, 1::2] - 0.5 * (X[:-1, :-1] + X[1:, 1:]), axis=-1)
    return X, du, dv, dc


def _cell_spans(counts):
    """The knot span of every grid cell along u and along v."""
    return (np.repeat(np.arange(counts[0].size), counts[0]),
            np.repeat(np.arange(counts[1].size), counts[1]))


def _spans_to_refine(counts, du, dv, dc, tol: float):
    """Boolean ``(bad_u, bad_v)`` per knot span: a span is refined if any cell in its column
    (row) is too far from its chords; when every edge is fine but a cell's centre is off its
    diagonal (twist), those spans are split both ways."""
    span_u, span_v = _cell_spans(counts)
    bad_u = np.zeros(counts[0].size, bool)
    bad_v = np.zeros(counts[1].size, bool)
    np.logical_or.at(bad_u, span_u, (du > tol).any(axis=1))
    np.logical_or.at(bad_v, span_v, (dv > tol).any(axis=0))
    if not (bad_u.any() or bad_v.any()):
        np.logical_or.at(bad_u, span_u, (dc > tol).any(axis=1))
        np.logical_or.at(bad_v, span_v, (dc > tol).any(axis=0))
    return bad_u, bad_v


def _check_final_grid(counts, heights, tol: float, fine: int) -> None:
    """Refuse (``ResourceLimitError``) a tolerance whose final grid, predicted from the chord
    heights ``(du, dv, dc)`` of the first grid, would not fit in memory."""
    du, dv, dc = heights
    span_u, span_v = _cell_spans(counts)
    dev_u = np.zeros(counts[0].size)
    dev_v = np.zeros(counts[1].size)
    np.maximum.at(dev_u, span_u, np.maximum(du.max(axis=1), dc.max(axis=1)))
    np.maximum.at(dev_v, span_v, np.maximum(dv.max(axis=0), dc.max(axis=0)))
    cells = _predicted_cells(counts, dev_u, dev_v, tol, fine)
    if cells * _CELL_BYTES > available_memory()[0]:
        fits = _fitting_tolerance(counts, dev_u, dev_v, tol, fine)
        _check_grid_memory(cells, tol, f"about {fits:.2g} fits")


def _grid_triangles(X: np.ndarray, periodic) -> tuple[np.ndarray, np.ndarray]:
    """Vertices ``(N, 3)`` and triangles ``(M, 3)`` int64 of the point grid ``X`` (two per
    cell); a periodic direction's last row of points is its first, so it is not repeated."""
    nu, nv = X.shape[:2]
    per_u, per_v = periodic
    iu = np.arange(nu - 1 if per_u else nu)
    iv = np.arange(nv - 1 if per_v else nv)
    verts = X[np.ix_(iu, iv)].reshape(-1, 3)
    mu, mv = iu.size, iv.size

    def vid(i, j):
        return (i % mu) * mv + (j % mv)

    I, J = np.meshgrid(np.arange(nu - 1), np.arange(nv - 1), indexing="ij")
    I, J = I.ravel(), J.ravel()
    a, b, c, d = vid(I, J), vid(I + 1, J), vid(I + 1, J + 1), vid(I, J + 1)
    tris = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return verts, tris.astype(np.int64)


@export_options("tolerance", "max_subdivisions")
def write_stl(spline, path: str | os.PathLike, *, tolerance: float | None = None,
              max_subdivisions: int = 1024) -> Path:
    """Write a binary STL triangulation of ``spline`` (atomically); returns the path.

    ``tolerance`` defaults to 1/1000 of the diagonal of the control net's bounding box
    (0.1 mm for a 10 cm part in mm).
    """
    import meshio

    check_surface(spline, "the STL exporter")
    if tolerance is None:
        cp = np.asarray(spline.control_points).reshape(-1, 3)
        tolerance = 1e-3 * float(np.linalg.norm(cp.max(0) - cp.min(0)))
    verts, tris, _ = triangulate(spline, tolerance, max_subdivisions)
    mesh = meshio.Mesh(verts, [("triangle", tris)])
    with atomic_path(path, suffix=".stl") as tmp:
        meshio.write(tmp, mesh, file_format="stl", binary=True)
    return Path(path)
