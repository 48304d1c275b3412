"""VTK XML UnstructuredGrid (``.vtu``) of rational Bézier cells for ParaView.

A NURBS **surface** becomes ``VTK_BEZIER_QUADRILATERAL`` cells (type 77), a NURBS **volume**
``VTK_BEZIER_HEXAHEDRON`` cells (type 79), one cell per Bézier element, with the element's
rational Bézier control points (from the extraction operators of Borden et al. 2011:
``Q^w_b = sum_a C^e[a][b] P^w_a`` in homogeneous coordinates), the point array
``RationalWeights`` and the cell arrays ``HigherOrderDegrees`` (``(p, q, 0)`` or ``(p, q, r)``),
``PatchIndex`` and ``ElementIndex`` (the element's index in
:func:`aortaiga.splines.bezier.bezier_extraction` of its patch) — what VTK >= 9 needs to draw
the exact NURBS geometry (Kitware, "Bézier cells in VTK", 2020). Several patches (a sequence of
NURBS, or an object with ``.patches`` such as a multi-patch solid) go into one file; all
surfaces or all volumes, each patch with its own degrees. meshio cannot write these cells, so
the XML is written here (ASCII, float64).

Point order inside a quadrilateral (``vtkHigherOrderQuadrilateral::PointIndexFromIJK``) for
Bernstein index ``(i, j)``, ``0 <= i <= p``, ``0 <= j <= q``: the corners ``(0,0) (p,0) (p,q)
(0,q)``, then the edge points ``j = 0`` (``i`` increasing), ``i = p`` (``j`` increasing),
``j = q`` (``i`` increasing), ``i = 0`` (``j`` increasing), then the interior, ``i`` fastest.

Point order inside a hexahedron (``vtkHigherOrderHexahedron::PointIndexFromIJK``) for
``(i, j, k)``: the 8 corners, those of ``k = 0`` then of ``k = r`` each in the quadrilateral's
order; the 12 edges' interior points, the four edges of ``k = 0`` as in the quadrilateral, the
four of ``k = r`` likewise, then the four ``k`` edges at ``(i, j) = (0,0) (p,0) (p,q) (0,q)``
(``k`` increasing) — every edge runs in the increasing direction of its own index, not around
the face; then the faces' interior points, faces ``i = 0, i = p`` (``j`` fastest, then ``k``),
``j = 0, j = q`` (``i`` fastest, then ``k``), ``k = 0, k = r`` (``i`` fastest, then ``j``);
then the interior, ``i`` fastest, then ``j``, then ``k``.

VTK 9.0 changed that hexahedron order (the ``k`` edges at ``(p,q)`` and ``(0,q)`` were swapped
before) and its XML reader converts files of format version < 2.1 from the old order, so files
with hexahedra say ``version="2.2"`` (what VTK 9.0 writes for them); files of surfaces keep
``version="1.0"``. meshio (5.3) reads neither: it has no point count for the Bézier
cell types and refuses format versions 2.x.

Each cell has its own points (element faces are not merged), so the file is a faithful
picture of the elements.
"""

from __future__ import annotations

import os
from collections import Counter
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .._atomic import atomic_write_text
from ..errors import ExportError
from ..splines.spline import NURBS
from .export_common import bezier_data, check_surface, export_options

__all__ = [
    "VTK_BEZIER_QUADRILATERAL",
    "VTK_BEZIER_HEXAHEDRON",
    "vtk_quad_order",
    "vtk_hex_order",
    "vtu_text",
    "write_vtu",
]

VTK_BEZIER_QUADRILATERAL = 77
VTK_BEZIER_HEXAHEDRON = 79


def vtk_quad_order(p: int, q: int) -> np.ndarray:
    """``perm`` with ``vtk_points[k] = bernstein_points[perm[k]]`` (Bernstein index
    ``i + (p+1) j``, ``u`` fastest) for a VTK Lagrange/Bézier quadrilateral of degrees
    ``(p, q)`` (module docstring)."""

    def b(i: int, j: int) -> int:
        return i + (p + 1) * j

    order = [b(0, 0), b(p, 0), b(p, q), b(0, q)]
    order += [b(i, 0) for i in range(1, p)]
    order += [b(p, j) for j in range(1, q)]
    order += [b(i, q) for i in range(1, p)]
    order += [b(0, j) for j in range(1, q)]
    order += [b(i, j) for j in range(1, q) for i in range(1, p)]
    return np.asarray(order, dtype=np.int64)


def vtk_hex_order(p: int, q: int, r: int) -> np.ndarray:
    """``perm`` with ``vtk_points[n] = bernstein_points[perm[n]]`` (Bernstein index
    ``i + (p+1) j + (p+1)(q+1) k``, ``u`` fastest), shape ``((p+1)(q+1)(r+1),)``, for a VTK
    Lagrange/Bézier hexahedron of degrees ``(p, q, r)``, all ``>= 1`` (module docstring)."""

    def b(i: int, j: int, k: int) -> int:
        return i + (p + 1) * (j + (q + 1) * k)

    ring = [(0, 0), (p, 0), (p, q), (0, q)]
    order = [b(i, j, k) for k in (0, r) for i, j in ring]
    for k in (0, r):  # the edges of the bottom, then of the top face
        order += [b(i, 0, k) for i in range(1, p)]
        order += [b(p, j, k) for j in range(1, q)]
        order += [b(i, q, k) for i in range(1, p)]
        order += [b(0, j, k) for j in range(1, q)]
    order += [b(i, j, k) for i, j in ring for k in range(1, r)]
    order += [b(i, j, k) for i in (0, p) for k in range(1, r) for j in range(1, q)]
    order += [b(i, j, k) for j in (0, q) for k in range(1, r) for i in range(1, p)]
    order += [b(i, j, k) for k in (0, r) for j in range(1, q) for i in range(1, p)]
    order += [b(i, j, k) for k in range(1, r) for j in range(1, q) for i in range(1, p)]
    return np.asarray(order, dtype=np.int64)


def _array(name: str, data: np.ndarray, dtype: str, ncomp: int | None = None) -> str:
    comp = f' NumberOfComponents="{ncomp}"' if ncomp else ""
    if dtype.startswith("Float"):
        body = " ".join(f"{float(x):.17g}" for x in np.ravel(data))
    else:
        body = " ".join(str(int(x)) for x in np.ravel(data))
    return f'        <DataArray type="{dtype}" Name="{name}"{comp} format="ascii">{body}</DataArray>'


def _as_patches(spline) -> list:
    """The patches to write: ``[spline]`` for one NURBS, the items of ``spline.patches`` (a
    multi-patch container) or of a list/tuple; each item checked later."""
    if isinstance(spline, NURBS):
        return [spline]
    items = getattr(spline, "patches", spline)
    if not isinstance(items, Sequence) or isinstance(items, (str, bytes)):
        raise ExportError(
            "the vtu exporter writes an aortaiga.splines.NURBS surface or volume, a sequence of "
            f"them or an object with .patches, got {type(spline).__name__}"
        )
    items = list(items)
    if not items:
        raise ExportError("the vtu exporter got no patches; nothing was written")
    for n, s in enumerate(items):
        if not isinstance(s, NURBS):
            raise ExportError(f"patch {n} is a {type(s).__name__}, not an aortaiga.splines.NURBS")
    return items


def _check_volume(spline: NURBS, what: str) -> None:
    """Raise :class:`ExportError` unless ``spline`` is a finite NURBS volume in 3-D with every
    degree ``>= 1``."""
    if spline.pdim != 3:
        raise ExportError(f"{what} must be a volume (3 parametric directions), got a {spline.kind}")
    if spline.dim != 3:
        raise ExportError(f"{what} must have 3-D control points, got dimension {spline.dim}")
    if min(spline.degrees) < 1:
        raise ExportError(
            f"VTK Bézier hexahedra need degree >= 1 in every direction; {what} has degrees "
            f"{tuple(spline.degrees)} (elevate with aortaiga.splines.refine.refine first)"
        )
    if not np.all(np.isfinite(np.asarray(spline.control_points))):
        raise ExportError(f"{what} has NaN or infinite control points; nothing was written")


#: one patch's cells: ``(points (E, n_loc, 3), weights (E, n_loc), degrees, VTK cell type)``
_Cells = tuple[np.ndarray, np.ndarray, tuple[int, int, int], int]


def _surface_cells(spline: NURBS) -> _Cells:
    """Cells of one surface, degrees ``(p, q, 0)``, ``n_loc = (p+1)(q+1)`` points per cell in
    VTK's order."""
    check_surface(spline, "the vtu exporter")
    ex = bezier_data(spline)
    p, q = ex.degrees
    if p < 1 or q < 1:
        raise ExportError(
            f"VTK Bézier quadrilaterals need degree >= 1 in both directions, got ({p}, {q})"
        )
    pts, w = ex.bezier_points()  # (E, n_loc, 3), (E, n_loc)
    perm = vtk_quad_order(p, q)
    return pts[:, perm], w[:, perm], (p, q, 0), VTK_BEZIER_QUADRILATERAL


def _volume_cells(spline: NURBS, what: str) -> _Cells:
    """Cells of one volume (periodic directions included), as :func:`_surface_cells`, with
    ``n_loc = (p+1)(q+1)(r+1)`` and degrees ``(p, q, r)``."""
    from ..splines.bezier import bezier_extraction

    _check_volume(spline, what)
    ex = bezier_extraction(spline)
    cp = np.asarray(ex.control_points, dtype=np.float64).reshape(-1, 3)
    w = np.asarray(ex.weights, dtype=np.float64).reshape(-1)
    ien = np.asarray(ex.ien, dtype=np.int64)
    ops = np.asarray(ex.operators, dtype=np.float64)
    n_loc = int(np.prod([d + 1 for d in spline.degrees]))
    if ien.shape[1:] != (n_loc,) or ops.shape != (ien.shape[0], n_loc, n_loc):
        raise ExportError(
            f"internal error: Bézier extraction of {what} has ien {ien.shape} / operators "
            f"{ops.shape} for {n_loc} functions per element"
        )
    hom = np.concatenate([cp * w[:, None], w[:, None]], axis=1)  # P^w = (w P, w)
    hb = np.einsum("eab,eak->ebk", ops, hom[ien])  # Q^w_b = sum_a C[e, a, b] P^w_a
    hb = hb[:, vtk_hex_order(*spline.degrees)]
    return hb[..., :3] / hb[..., 3:], hb[..., 3], tuple(spline.degrees), VTK_BEZIER_HEXAHEDRON


def _all_cells(spline) -> tuple[list, int]:
    """``(blocks, pdim)``: one :func:`_surface_cells` / :func:`_volume_cells` tuple per patch,
    and 2 (surfaces) or 3 (volumes)."""
    patches = _as_patches(spline)
    kinds = sorted({s.pdim for s in patches})
    if len(kinds) > 1:
        counts = Counter(s.kind for s in patches)
        kinds_given = ", ".join(f"{n} {kind}(s)" for kind, n in sorted(counts.items()))
        raise ExportError(f"one .vtu holds surfaces or volumes, not both; got {kinds_given}")
    if kinds[0] not in (2, 3):
        raise ExportError(
            f"the vtu exporter writes NURBS surfaces or volumes, got a {patches[0].kind}"
        )
    if kinds[0] == 2:
        return [_surface_cells(s) for s in patches], 2
    whats = ["the volume"] if len(patches) == 1 else [f"patch {n}" for n in range(len(patches))]
    return [_volume_cells(s, what) for s, what in zip(patches, whats)], 3


def vtu_text(spline) -> str:
    """The ``.vtu`` XML of NURBS surfaces or volumes as rational Bézier cells (module docstring).

    Args:
        spline: a :class:`~aortaiga.splines.NURBS` surface or volume in 3-D (periodic
            directions allowed), a sequence of them (all surfaces or all volumes), or an object
            whose ``.patches`` is such a sequence. Patch ``n`` gets ``PatchIndex = n``.

    Returns:
        The XML text: ``sum_e n_loc(e)`` points (each cell its own), one cell per element,
        patches in order, each patch's elements in its Bézier extraction's order (``u``
        fastest).

    Raises:
        ExportError: not NURBS, surfaces and volumes mixed, not in 3-D, a degree below 1,
            non-finite control points, no patches.
    """
    blocks, pdim = _all_cells(spline)
    pts = np.concatenate([b[0].reshape(-1, 3) for b in blocks])
    w = np.concatenate([b[1].ravel() for b in blocks])
    n_loc = np.concatenate([np.full(b[1].shape[0], b[1].shape[1]) for b in blocks])
    types = np.concatenate([np.full(b[1].shape[0], b[3]) for b in blocks])
    degrees = np.concatenate([np.tile(b[2], (b[1].shape[0], 1)) for b in blocks])
    patch = np.concatenate([np.full(b[1].shape[0], n) for n, b in enumerate(blocks)])
    element = np.concatenate([np.arange(b[1].shape[0]) for b in blocks])
    n_cells = types.size
    # 2.2 marks the hexahedron point order of VTK >= 9.0: older files are reordered on reading
    version = "2.2" if pdim == 3 else "1.0"
    lines = [
        '<?xml version="1.0"?>',
        f'<VTKFile type="UnstructuredGrid" version="{version}" byte_order="LittleEndian" '
        'header_type="UInt64">',
        "  <UnstructuredGrid>",
        f'    <Piece NumberOfPoints="{w.size}" NumberOfCells="{n_cells}">',
        '      <PointData RationalWeights="RationalWeights">',
        _array("RationalWeights", w, "Float64"),
        "      </PointData>",
        '      <CellData HigherOrderDegrees="HigherOrderDegrees">',
        _array("HigherOrderDegrees", degrees, "Int32", 3),
        _array("PatchIndex", patch, "Int64"),
        _array("ElementIndex", element, "Int64"),
        "      </CellData>",
        "      <Points>",
        _array("Points", pts, "Float64", 3),
        "      </Points>",
        "      <Cells>",
        _array("connectivity", np.arange(w.size), "Int64"),
        _array("offsets", np.cumsum(n_loc), "Int64"),
        _array("types", types, "UInt8"),
        "      </Cells>",
        "    </Piece>",
        "  </UnstructuredGrid>",
        "</VTKFile>",
    ]
    return "\n".join(lines) + "\n"


@export_options()
def write_vtu(spline, path: str | os.PathLike) -> Path:
    """Write :func:`vtu_text` of ``spline`` (a surface, a volume, or patches of either) to
    ``path`` atomically; returns the path. Nothing is written when it raises."""
    return atomic_write_text(path, vtu_text(spline))
