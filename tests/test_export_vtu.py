"""VTU export of rational Bézier quadrilaterals, read back with the real VTK (``vtk`` package):
cell type 77, ``RationalWeights`` and ``HigherOrderDegrees`` present, and VTK's own evaluation
of every cell (vtkBezierQuadrilateral.EvaluateLocation) lands on our surface to 1e-12."""

from __future__ import annotations

import numpy as np
import pytest

vtk = pytest.importorskip("vtk")

from aortaiga.errors import ExportError  # noqa: E402
from aortaiga.iga.export import export  # noqa: E402
from aortaiga.iga.export_vtu import VTK_BEZIER_QUADRILATERAL, vtk_quad_order  # noqa: E402
from aortaiga.splines import construct  # noqa: E402
from aortaiga.splines.bezier import bezier_extraction  # noqa: E402
from aortaiga.splines.refine import refine  # noqa: E402
from test_export_iga import random_surface, reference_points  # noqa: E402


def _read(path):
    reader = vtk.vtkXMLUnstructuredGridReader()
    reader.SetFileName(str(path))
    reader.Update()
    return reader.GetOutput()


@pytest.mark.parametrize("case", ["torus", "random_open", "random_periodic"])
def test_vtk_reads_and_evaluates_our_cells(tmp_path, case):
    rng = np.random.default_rng(5)
    if case == "torus":
        s = refine(construct.torus_sector(20.0, 5.0, np.deg2rad(90), periodic=True), elevate=[1, 0])
    else:
        s = random_surface(rng, periodic_u=case == "random_periodic")
        if min(s.degrees) < 1:
            s = refine(s, elevate=[1, 1])
    grid = _read(export(s, "vtu", tmp_path / "s.vtu"))
    ex = bezier_extraction(s)
    p, q = s.degrees
    assert grid.GetNumberOfCells() == ex.ien.shape[0]
    assert grid.GetPointData().GetRationalWeights() is not None
    degs = grid.GetCellData().GetHigherOrderDegrees()
    assert degs is not None
    bounds = np.asarray(ex.param_bounds)
    for c in range(grid.GetNumberOfCells()):
        assert grid.GetCellType(c) == VTK_BEZIER_QUADRILATERAL
        assert tuple(degs.GetTuple3(c)) == (p, q, 0)
        cell = grid.GetCell(c)
        assert cell.GetNumberOfPoints() == (p + 1) * (q + 1)
        (u0, u1), (v0, v1) = bounds[c]
        for _ in range(6):
            xi, eta = rng.uniform(0, 1, 2)
            x = [0.0, 0.0, 0.0]
            weights = [0.0] * cell.GetNumberOfPoints()
            cell.EvaluateLocation(vtk.reference(0), [xi, eta, 0.0], x, weights)
            ref = reference_points(s, [u0 + (u1 - u0) * xi], [v0 + (v1 - v0) * eta])[0]
            np.testing.assert_allclose(x, ref, atol=1e-12 * (1 + np.abs(ref).max()), rtol=0)
    # one set of (p+1)(q+1) points per cell, element edges not merged
    assert grid.GetNumberOfPoints() == ex.ien.shape[0] * (p + 1) * (q + 1)


def test_vtk_point_order_is_vtks():
    """Our permutation against VTK's own index function for a few degree pairs."""
    for p, q in [(1, 1), (2, 2), (3, 2), (2, 4)]:
        perm = vtk_quad_order(p, q)
        cell = vtk.vtkBezierQuadrilateral()
        for k, b in enumerate(perm):
            i, j = b % (p + 1), b // (p + 1)
            assert cell.PointIndexFromIJK(i, j, [p, q]) == k


def test_bad_input(tmp_path):
    with pytest.raises(ExportError, match="surface"):
        export(construct.circle(2.0), "vtu", tmp_path / "c.vtu")
    assert not (tmp_path / "c.vtu").exists()
