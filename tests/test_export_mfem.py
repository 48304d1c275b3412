"""MFEM export, proven with the real solver (PyMFEM from PyPI).

* The exact cylinder (aortaiga.splines.construct) loads, has the right area and inlet/outlet
  boundary attributes, and a Laplace–Beltrami problem whose solution's flux crosses the patch
  seams converges with L2 rate p+1 and H1 rate p (p = 2, 3) under uniform h-refinement done by
  aortaiga.splines.refine *and* by MFEM (the two give the same discrete space, hence the same
  errors).
* A non-trivial closed tube (torus sector with random control-point perturbations and weights,
  cubic): MFEM's integrated area equals ours to 1e-8 and a Laplace–Beltrami solve converges.
* Cutting a periodic surface into patches is exact (random periodic surfaces, scipy reference).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

mfem = pytest.importorskip("mfem.ser")

from aortaiga.errors import ExportError  # noqa: E402
from aortaiga.iga.export import export  # noqa: E402
from aortaiga.iga.export_common import split_into_patches  # noqa: E402
from aortaiga.iga.export_mfem import BOUNDARY_ATTRIBUTES, mfem_mesh_text  # noqa: E402
from aortaiga.splines import NURBS, construct  # noqa: E402
from aortaiga.splines.refine import h_refine, refine  # noqa: E402
from aortaiga.splines.knots import open_uniform_knot_vector, periodic_knot_vector  # noqa: E402

from mfem_support import basis_matrix as _basis_matrix  # noqa: E402,F401
from mfem_support import eval_surface as _eval  # noqa: E402
from mfem_support import gauss_area as _our_area  # noqa: E402
from mfem_support import mfem_area as _mfem_area  # noqa: E402
from mfem_support import solve_laplace_beltrami as _solve  # noqa: E402

R_CYL, L_CYL = 1.5, 4.0


# --- helpers -------------------------------------------------------------------------------
def _load(spline, tmp_path, name="s.mesh"):
    path = export(spline, "mfem", tmp_path / name)
    return mfem.Mesh(str(path), 1, 1)


def _cylinder(p: int) -> NURBS:
    s = construct.cylinder(R_CYL, L_CYL, periodic=True, n_arcs=4)  # degrees (2, 1)
    return refine(s, elevate=[p - 2, p - 1])


# manufactured Laplace–Beltrami solution on the cylinder x = (R cos t, R sin t, z):
# u = cos(t - a) sin(pi z / L), -Lap_G u = (1/R^2 + pi^2/L^2) u; the phase a puts the flux
# across the patch seams (t = 0, pi/2, 3pi/2 for the 4-arc circle cut into 3 patches).
_A = 0.4


class _Exact(mfem.PyCoefficient):
    def EvalValue(self, x):
        t = math.atan2(x[1], x[0])
        return math.cos(t - _A) * math.sin(math.pi * x[2] / L_CYL)


class _Rhs(mfem.PyCoefficient):
    def EvalValue(self, x):
        t = math.atan2(x[1], x[0])
        k2 = 1 / R_CYL**2 + (math.pi / L_CYL) ** 2
        return k2 * math.cos(t - _A) * math.sin(math.pi * x[2] / L_CYL)


class _Grad(mfem.VectorPyCoefficient):
    def __init__(self):
        super().__init__(3)

    def EvalValue(self, x):
        t = math.atan2(x[1], x[0])
        s, c = math.sin(math.pi * x[2] / L_CYL), math.cos(math.pi * x[2] / L_CYL)
        gt = -math.sin(t - _A) * s / R_CYL
        gz = math.cos(t - _A) * math.pi / L_CYL * c
        return [-math.sin(t) * gt, math.cos(t) * gt, gz]


def _errors(mesh, p: int):
    x, fes, _ = _solve(mesh, p, _Rhs(), dirichlet=True)
    order = 2 * p + 4
    irs = [mfem.IntRules.Get(i, order) for i in range(mfem.Geometry.NumGeom)]
    return x.ComputeL2Error(_Exact(), irs), x.ComputeGradError(_Grad(), irs)


def _rates(errs):
    e = np.asarray(errs)
    return np.log2(e[:-1] / e[1:])


# --- tests ---------------------------------------------------------------------------------
def test_cylinder_loads_with_exact_area_and_tagged_ends(tmp_path):
    s = _cylinder(2)
    mesh = _load(s, tmp_path)
    assert mesh.Dimension() == 2 and mesh.SpaceDimension() == 3
    assert mesh.GetNE() == 4  # the 4 knot spans of the circle; 3 patches
    text = (tmp_path / "s.mesh").read_text()
    assert text.startswith("MFEM NURBS mesh v1.0")
    assert "controlpoints_cartesian" in text and text.count("knotvectors") == 3
    area = _mfem_area(mesh)
    assert abs(area / (2 * np.pi * R_CYL * L_CYL) - 1) < 1e-12
    # boundary attribute 1 (inlet) is the v-start end z = 0, 2 (outlet) the v-end z = L
    seen = {}
    for i in range(mesh.GetNBE()):
        T = mesh.GetBdrElementTransformation(i)
        ip = mfem.IntegrationPoint()
        ip.Set1w(0.5, 1.0)
        seen.setdefault(mesh.GetBdrAttribute(i), []).append(np.array(T.Transform(ip)))
    assert set(seen) == {BOUNDARY_ATTRIBUTES["v_start"], BOUNDARY_ATTRIBUTES["v_end"]}
    z_in = np.array(seen[BOUNDARY_ATTRIBUTES["v_start"]])[:, 2]
    z_out = np.array(seen[BOUNDARY_ATTRIBUTES["v_end"]])[:, 2]
    assert np.allclose(z_in, 0, atol=1e-12) and np.allclose(z_out, L_CYL, atol=1e-12)
    np.testing.assert_allclose(np.hypot(*np.array(seen[1])[:, :2].T), R_CYL, rtol=1e-13)


@pytest.mark.parametrize("p", [2, 3])
def test_laplace_beltrami_rates_our_refine_and_mfem_refine(tmp_path, p):
    coarse = h_refine(_cylinder(p), [4, 4])  # 16 x 4 elements
    ours, theirs = [], []
    mesh_mfem = _load(coarse, tmp_path, "coarse.mesh")
    for level in range(3):
        s = h_refine(coarse, 2**level) if level else coarse
        mesh = _load(s, tmp_path, f"l{level}.mesh")
        assert mesh.GetNE() == 64 * 4**level
        ours.append(_errors(mesh, p))
        if level:
            mesh_mfem.UniformRefinement()
        theirs.append(_errors(mesh_mfem, p))
    ours, theirs = np.array(ours), np.array(theirs)
    # the same spline space either way
    np.testing.assert_allclose(ours, theirs, rtol=1e-6)
    l2, h1 = _rates(ours[:, 0]), _rates(ours[:, 1])
    print(f"p={p} L2 errors {ours[:, 0]} rates {l2}; H1 errors {ours[:, 1]} rates {h1}")
    assert abs(l2[-1] - (p + 1)) < 0.15, l2
    assert abs(h1[-1] - p) < 0.15, h1
    assert np.all(np.diff(ours, axis=0) < 0)


def _lofted_tube(seed: int = 3) -> NURBS:
    """A closed, curved, non-circular cubic tube: an exact torus sector, elevated to cubic,
    refined, then every unique control point moved and every weight scaled at random."""
    rng = np.random.default_rng(seed)
    s = construct.torus_sector(30.0, 8.0, np.deg2rad(150), periodic=True, n_arcs=4)
    s = refine(s, elevate=[1, 1], h=[1, 2], order="k")
    cp = np.array(s.control_points)
    w = np.array(s.weights)
    m = cp.shape[0] - s.degrees[0]
    cp[:m] += rng.normal(scale=0.8, size=cp[:m].shape)
    w[:m] *= rng.uniform(0.8, 1.25, size=w[:m].shape)
    cp[m:], w[m:] = cp[: s.degrees[0]], w[: s.degrees[0]]
    return s.replace(control_points=cp, weights=w)


def test_tube_area_matches_ours_and_laplace_beltrami_converges(tmp_path):
    s = _lofted_tube()
    mesh = _load(s, tmp_path)
    ours = _our_area(s, 14)
    theirs = _mfem_area(mesh, 28)
    assert abs(theirs / ours - 1) < 1e-8, (ours, theirs)

    # -Lap u + u = f, natural boundary conditions; no closed form, so check that the energy
    # J_h = -1/2 (f, u_h) converges at the optimal rate 2p: successive differences shrink by
    # ~2^(2p) = 64 once asymptotic (measured ~37 at 256 -> 1024 elements)
    class F(mfem.PyCoefficient):
        def EvalValue(self, x):
            return math.sin(x[0] / 7.0) * math.cos(x[1] / 9.0) + x[2] / 20.0

    energies = []
    for level in range(4):
        if level:
            mesh.UniformRefinement()
        x, fes, b = _solve(mesh, 3, F(), dirichlet=False, mass=1.0)
        energies.append(-0.5 * float(np.dot(b.GetDataArray(), x.GetDataArray())))
    d = np.abs(np.diff(energies))
    ratio = d[-2] / d[-1]
    print(f"tube: area ours {ours!r} MFEM {theirs!r}; energies {energies}, ratio {ratio}")
    assert ratio > 2 ** (2 * 3 - 1.5), ratio


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1))
def test_split_into_patches_is_exact(seed):
    """Random rational periodic surfaces (degree 1..4, random breakpoints): every patch of
    the cut equals the source on its parameter box (scipy evaluation), patches are clamped
    and consecutive patches share their seam control points."""
    from scipy.interpolate import BSpline

    rng = np.random.default_rng(seed)
    p, q = int(rng.integers(1, 5)), int(rng.integers(1, 4))
    m_seg = int(rng.integers(max(3, p), 9))
    br = np.sort(np.concatenate([[0.0, 2.5], rng.uniform(0, 2.5, m_seg - 1)]))
    U = periodic_knot_vector(br, p)
    m = U.size - 2 * p - 1
    nv = int(rng.integers(q + 1, q + 5))
    V = open_uniform_knot_vector(nv, q)
    cp = rng.normal(size=(m + p, nv, 3))
    w = rng.uniform(0.5, 2.0, size=(m + p, nv))
    for k in range(p):
        cp[m + k], w[m + k] = cp[k], w[k]
    s = NURBS((U, V), cp, (p, q), weights=w, periodic=(True, False))
    grid = split_into_patches(s, min_segments=3 + seed % 2)
    assert grid.shape == (3 + seed % 2, 1)
    # consecutive patches meet: last u-column of one == first of the next (C0 seam)
    flat = grid.flat()
    for a, b in zip(flat, flat[1:] + flat[:1]):
        np.testing.assert_allclose(a.control_points[-1], b.control_points[0], atol=1e-12)
    for patch in flat:
        (u0, u1), (v0, v1) = patch.source_bounds
        uu, vv = rng.uniform(u0, u1, 300), rng.uniform(v0, v1, 300)
        (PU, PV), (pp, qq) = patch.knots, patch.degrees
        assert PU[0] == PU[pp] and PU[-1] == PU[-pp - 1]  # clamped
        Bu = BSpline.design_matrix(uu, PU, pp).toarray()
        Bv = BSpline.design_matrix(vv, PV, qq).toarray()
        h = np.concatenate([patch.control_points * patch.weights[..., None],
                            patch.weights[..., None]], -1)
        H = np.einsum("mi,mj,ijk->mk", Bu, Bv, h)
        np.testing.assert_allclose(H[:, :3] / H[:, 3:], _eval(s, uu, vv), atol=1e-12, rtol=0)


def test_open_surface_single_patch_and_bad_input(tmp_path):
    roof = construct.scordelis_lo_roof()
    text = mfem_mesh_text(roof)
    assert text.count("knotvectors") == 1
    mesh = mfem.Mesh(str(export(roof, "mfem", tmp_path / "roof.mesh")), 1, 1)
    assert sorted(mesh.bdr_attributes.ToList()) == [1, 2, 3, 4]
    exact = 25.0 * np.deg2rad(80) * 50.0
    assert abs(_mfem_area(mesh) / exact - 1) < 1e-12
    with pytest.raises(ExportError, match="at least 3"):
        mfem_mesh_text(_cylinder(2), min_segments=2)
    with pytest.raises(ExportError, match="surface"):
        export(construct.circle(1.0), "mfem", tmp_path / "c.mesh")
    with pytest.raises(ExportError, match="unknown export format"):
        export(roof, "abaqus", tmp_path / "x.inp")
    assert not (tmp_path / "c.mesh").exists()
