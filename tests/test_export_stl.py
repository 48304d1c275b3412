"""STL export: read back with meshio; on exact shapes (cylinder, torus sector) every vertex is
on the surface and every point of every triangle within the requested chordal tolerance."""

from __future__ import annotations

import meshio
import numpy as np
import pytest

from aortaiga.errors import ExportError
from aortaiga.iga.export import export
from aortaiga.iga.export_stl import triangulate
from aortaiga.splines import construct
from aortaiga.splines.refine import refine


def _torus_distance(x, R, r):
    rho = np.hypot(x[..., 0], x[..., 1])
    return np.abs(np.hypot(rho - R, x[..., 2]) - r)


def _cylinder_distance(x, R):
    return np.abs(np.hypot(x[..., 0], x[..., 1]) - R)


@pytest.mark.parametrize("tol", [0.05, 0.005])
@pytest.mark.parametrize("shape", ["cylinder", "torus"])
def test_triangles_within_tolerance(tmp_path, shape, tol):
    if shape == "cylinder":
        s = construct.cylinder(12.0, 40.0, periodic=True)
        dist = lambda x: _cylinder_distance(x, 12.0)  # noqa: E731
    else:  # elevated and refined: the same exact torus in a richer basis
        s = refine(construct.torus_sector(30.0, 9.0, np.deg2rad(135), periodic=True), elevate=[1, 0], h=[1, 2])
        dist = lambda x: _torus_distance(x, 30.0, 9.0)  # noqa: E731
    path = export(s, "stl", tmp_path / "s.stl", tolerance=tol)
    assert path.read_bytes()[:5] != b"solid"  # binary STL
    mesh = meshio.read(path)
    pts = mesh.points.astype(np.float64)  # STL stores float32
    tris = mesh.cells_dict["triangle"]
    assert np.max(dist(pts)) < 1e-4 * 40  # float32 rounding only
    # exact float64 vertices from the triangulator: on the surface to round-off
    v, t, dev = triangulate(s, tol)
    assert np.max(dist(v)) < 1e-12 * 40
    assert dev <= tol and dev > tol / 8  # within tolerance, and not wastefully fine
    rng = np.random.default_rng(0)
    bary = rng.dirichlet(np.ones(3), size=40)
    inside = np.einsum("kc,tcd->tkd", bary, v[t])
    assert np.max(dist(inside)) <= tol * (1 + 1e-9)
    # outward normals (S_u x S_v for aortaiga's tubes) and a closed seam: no vertex repeated
    assert len(np.unique(np.round(v, 9), axis=0)) == len(v)
    assert tris.shape == t.shape


def test_bad_tolerance_and_input(tmp_path):
    s = construct.cylinder(1.0, 1.0, periodic=True)
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ExportError, match="tolerance"):
            export(s, "stl", tmp_path / "a.stl", tolerance=bad)
    with pytest.raises(ExportError, match="parts per knot span"):
        export(s, "stl", tmp_path / "a.stl", tolerance=1e-9, max_subdivisions=8)
    with pytest.raises(ExportError, match="surface"):
        export(construct.circle(1.0), "stl", tmp_path / "a.stl")
    assert not (tmp_path / "a.stl").exists()
