"""VTK XML UnstructuredGrid (``.vtu``) of rational Bézier quadrilaterals for ParaView.

One ``VTK_BEZIER_QUADRILATERAL`` (cell type 77) per Bézier element of the spline, with the
element's rational Bézier control points (from the extraction operators of Borden et al. 2011:
``Q^w_b = sum_a C^e[a][b] P^w_a`` in homogeneous coordinates), the point array
``RationalWeights`` and the cell array ``HigherOrderDegrees`` ``(p, q, 0)`` — what VTK >= 9
needs to draw the exact NURBS geometry (Kitware, "Bézier cells in VTK", 2020). meshio cannot
write these cells, so the XML is written here (ASCII, float64).

Point order inside a cell (``vtkHigherOrderQuadrilateral::PointIndexFromIJK``) for Bernstein
index ``(i, j)``, ``0 <= i <= p``, ``0 <= j <= q``: the corners ``(0,0) (p,0) (p,q) (0,q)``, then
the edge points ``j = 0`` (``i`` increasing), ``i = p`` (``j`` increasing), ``j = q`` (``i``
increasing), ``i = 0`` (``j`` increasing), then the interior, ``i`` fastest. Each cell has its
own points (element edges are not merged), so the file is a faithful picture of the elements.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .._atomic import atomic_write_text
from ..errors import ExportError
from .export_common import bezier_data, check_surface

__all__ = ["VTK_BEZIER_QUADRILATERAL", "vtk_quad_order", "vtu_text", "write_vtu"]

VTK_BEZIER_QUADRILATERAL = 77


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


def _array(name: str, data: np.ndarray, dtype: str, ncomp: int | None = None) -> str:
    comp = f' NumberOfComponents="{ncomp}"' if ncomp else ""
    if dtype.startswith("Float"):
        body = " ".join(f"{float(x):.17g}" for x in np.ravel(data))
    else:
        body = " ".join(str(int(x)) for x in np.ravel(data))
    return f'        <DataArray type="{dtype}" Name="{name}"{comp} format="ascii">{body}</DataArray>'


def vtu_text(spline) -> str:
    """The ``.vtu`` XML of a NURBS surface as rational Bézier cells (module docstring).

    Raises:
        ExportError: not a NURBS surface in 3-D.
    """
    check_surface(spline, "the vtu exporter")
    ex = bezier_data(spline)
    p, q = ex.degrees
    if p < 1 or q < 1:
        raise ExportError(
            f"VTK Bézier quadrilaterals need degree >= 1 in both directions, got ({p}, {q})"
        )
    pts, w = ex.bezier_points()  # (E, n_loc, 3), (E, n_loc)
    perm = vtk_quad_order(p, q)
    pts, w = pts[:, perm], w[:, perm]
    n_el, n_loc = w.shape
    conn = np.arange(n_el * n_loc)
    offsets = np.arange(1, n_el + 1) * n_loc
    types = np.full(n_el, VTK_BEZIER_QUADRILATERAL)
    degrees = np.tile([p, q, 0], (n_el, 1))
    lines = [
        '<?xml version="1.0"?>',
        '<VTKFile type="UnstructuredGrid" version="1.0" byte_order="LittleEndian" '
        'header_type="UInt64">',
        "  <UnstructuredGrid>",
        f'    <Piece NumberOfPoints="{n_el * n_loc}" NumberOfCells="{n_el}">',
        '      <PointData RationalWeights="RationalWeights">',
        _array("RationalWeights", w, "Float64"),
        "      </PointData>",
        '      <CellData HigherOrderDegrees="HigherOrderDegrees">',
        _array("HigherOrderDegrees", degrees, "Int32", 3),
        _array("ElementIndex", np.arange(n_el), "Int64"),
        "      </CellData>",
        "      <Points>",
        _array("Points", pts.reshape(-1, 3), "Float64", 3),
        "      </Points>",
        "      <Cells>",
        _array("connectivity", conn, "Int64"),
        _array("offsets", offsets, "Int64"),
        _array("types", types, "UInt8"),
        "      </Cells>",
        "    </Piece>",
        "  </UnstructuredGrid>",
        "</VTKFile>",
    ]
    return "\n".join(lines) + "\n"


def write_vtu(spline, path: str | os.PathLike) -> Path:
    """Write :func:`vtu_text` to ``path`` atomically; returns the path."""
    return atomic_write_text(path, vtu_text(spline))
