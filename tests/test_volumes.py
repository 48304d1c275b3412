"""Solid NURBS of the lumen (five-patch O-grid) and of the wall, checked against independent
references: exact volumes of exact rational tubes (pi R^2 L, Pappus for a torus sector), the
divergence theorem on random tubes, scipy's B-spline basis for the faces, exact thickness along
the normal; conformity of the patches (shared control points, topology), the multi-patch file,
the Bézier extraction over the global numbering, and MFEM loading both solids with the volume
we compute and solving Poisson at the optimal rates."""

from __future__ import annotations

import math

import numpy as np
import pytest

from aortaiga.errors import FileFormatError, GeometryError, InputError
from aortaiga.iga.jacobian import enclosed_volume, face_surface, jacobian_report
from aortaiga.iga.multipatch import (
    global_numbering,
    multipatch_bezier,
    patch_topology,
    side_net,
    split_periodic,
)
from aortaiga.iga.multipatch_files import read_multipatch, write_multipatch
from aortaiga.iga.solid import SolidOptions, solid_lumen
from aortaiga.iga.wall import WallOptions, solid_wall, thickness_along_normal
from aortaiga.splines import NURBS, construct
from aortaiga.splines.bezier import tensor_bernstein
from aortaiga.splines.host import evaluate_host
from aortaiga.splines.knots import open_uniform_knot_vector, uniform_periodic_knot_vector
from aortaiga.splines.refine import insert_knots, refine

from mfem_support import eval_surface  # scipy reference


def _random_tube(rng, m=12, nv=7, p=3, bend=0.004):
    """A cubic tube, periodic around (m functions), with random radii and a bent axis."""
    U = uniform_periodic_knot_vector(m, p)
    V = open_uniform_knot_vector(nv, p)
    th = 2 * np.pi * np.arange(m) / m
    cp = np.zeros((m + p, nv, 3))
    for j, z in enumerate(np.linspace(0, 60, nv)):
        r = 10 + rng.uniform(-1.5, 1.5, m)
        ring = np.stack([r * np.cos(th) + bend * z * z, r * np.sin(th), np.full(m, z)], 1)
        cp[:, j] = np.concatenate([ring, ring[:p]])
    return NURBS((U, V), cp, (p, p), periodic=(True, False))


def _conforming(mp):
    top = patch_topology(mp.patches)
    assert len(top.interfaces) == 8  # core-outer x4, outer-outer x4
    bfaces = {(i, s) for i, s in top.boundary_faces}
    named = {tuple(f) for faces in mp.boundaries.values() for f in faces}
    assert bfaces == named
    for a, sa, b, sb in top.interfaces:  # shared faces: the same control points, as a set
        pa = {tuple(x) for x in side_net(mp.patches[a], sa)[0].reshape(-1, 3)}
        pb = {tuple(x) for x in side_net(mp.patches[b], sb)[0].reshape(-1, 3)}
        assert pa == pb
    return top


def _wall_faces_are_the_surface(mp, surface, rng):
    """Each outer patch's wall face, evaluated by us, equals the surface evaluated by scipy."""
    for i, side in mp.boundaries["wall"]:
        face = face_surface(mp.patches[i], side)
        # the face keeps the surface's parameters around and along
        (a0, a1), (b0, b1) = face.domain
        s, t = rng.uniform(a0, a1, 50), rng.uniform(b0, b1, 50)
        ours = evaluate_host(face, s, t)
        ref = eval_surface(surface, s, t)  # the face's axes are (around, along) either way
        np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-12 * np.abs(ref).max())


def test_ogrid_of_exact_cylinder_has_volume_pi_r2_l(rng=np.random.default_rng(0)):
    R, L = 10.0, 40.0
    cyl = refine(construct.cylinder(R, L, periodic=True, n_arcs=4), elevate=[0, 1])
    mp = solid_lumen(cyl)
    assert mp.names == ("core", "outer_0", "outer_1", "outer_2", "outer_3")
    _conforming(mp)
    rep = jacobian_report(mp, n_gauss=10)
    assert rep.negative == 0 and rep.min_scaled > 0.5
    assert abs(rep.volume / (math.pi * R * R * L) - 1) < 1e-12
    _wall_faces_are_the_surface(mp, cyl, rng)
    # the inlet face lies in the plane z = 0, the outlet in z = L
    for label, z in (("inlet", 0.0), ("outlet", L)):
        for i, side in mp.boundaries[label]:
            np.testing.assert_allclose(side_net(mp.patches[i], side)[0][..., 2], z, atol=1e-12)


def test_ogrid_of_torus_sector_matches_pappus():
    R, r, sweep = 40.0, 10.0, np.pi / 2
    tube = construct.torus_sector(R, r, sweep, periodic=True, n_arcs=4)
    mp = solid_lumen(tube, SolidOptions(radial_elements=1))
    rep = jacobian_report(mp, n_gauss=12)
    assert rep.negative == 0
    assert abs(rep.volume / (math.pi * r * r * R * sweep) - 1) < 1e-11


@pytest.mark.parametrize("seed", range(3))
def test_ogrid_of_random_tube_is_conforming_and_fills_the_surface(seed):
    rng = np.random.default_rng(seed)
    tube = _random_tube(rng)
    # knots that make opposite quarters differ: the core must take the union of both
    tube = insert_knots(tube, 0, [0.5 + rng.uniform(0, 0.4), 7.3])
    tube = insert_knots(tube, 1, [0.13, 0.61])
    mp = solid_lumen(tube, SolidOptions(radial_elements=int(rng.integers(1, 4))))
    top = _conforming(mp)
    assert top.n_vertices == 16
    rep = jacobian_report(mp)
    assert rep.negative == 0, rep
    caps = {k: [face_surface(mp.patches[i], s) for i, s in mp.boundaries[k]] for k in ("inlet", "outlet")}
    enclosed = enclosed_volume(tube, caps["inlet"], caps["outlet"])
    assert abs(rep.volume / enclosed - 1) < 1e-10
    _wall_faces_are_the_surface(mp, tube, rng)
    num = global_numbering(mp.patches)
    total = sum(int(np.prod(p.shape)) for p in mp.patches)
    assert num.control_points.shape[0] < total  # interfaces merged


def test_ogrid_bad_input():
    with pytest.raises(InputError, match="periodic around"):
        solid_lumen(construct.cylinder(1.0, 2.0, periodic=False))
    with pytest.raises(InputError, match="core_fraction"):
        SolidOptions(core_fraction=1.2)
    quarter = split_periodic(construct.cylinder(1.0, 2.0, periodic=True), 0, 4)[0]
    with pytest.raises(InputError, match="periodic around"):
        solid_lumen(quarter)
    with pytest.raises(InputError, match="surface in 3-D"):
        solid_lumen(construct.circle(1.0, periodic=True))


def test_wall_of_torus_has_constant_thickness_and_its_inner_face_is_the_surface():
    R, r, sweep, t = 40.0, 10.0, np.pi / 2, 2.0
    tube = construct.torus_sector(R, r, sweep, periodic=True, n_arcs=4)
    res = solid_wall(tube, WallOptions(thickness_mm=t))
    wall = res.volume
    assert wall.periodic == (True, False, False) and wall.degrees[2] == 2
    inner = face_surface(wall, "w_start")
    rng = np.random.default_rng(1)
    (u0, u1), (v0, v1) = tube.domain
    u, v = rng.uniform(u0, u1, 300), rng.uniform(v0 + 0.05, v1 - 0.05, 300)
    ref = eval_surface(tube, u, v)
    np.testing.assert_allclose(evaluate_host(inner, u, v), ref, rtol=0, atol=1e-12 * np.abs(ref).max())
    th = thickness_along_normal(wall, u, v)
    assert np.max(np.abs(th / t - 1)) < 0.01, (th.min(), th.max())
    # the outer face of the exact torus offset is the torus of radius r + t: Pappus again
    rep = jacobian_report(wall, n_gauss=10)
    assert rep.negative == 0
    exact = math.pi * ((r + t) ** 2 - r ** 2) * R * sweep
    assert abs(rep.volume / exact - 1) < 1e-3
    # 1 - t / (R - r) on the inner equator of the bend (sampled, so a little above)
    assert 0 <= res.offset_factor - (1 - t / (R - r)) < 3e-3


def test_lumen_on_the_walls_inner_surface_is_nested_in_the_wall():
    tube = _random_tube(np.random.default_rng(7))
    res = solid_wall(tube, WallOptions(tolerance=0.0005))  # forces insertions
    assert res.refinements >= 1 and sum(res.inserted_knots) > 0
    lumen = solid_lumen(res.inner_surface)
    assert jacobian_report(lumen).negative == 0
    wall_u = np.asarray(res.volume.knots[0])
    rng = np.random.default_rng(8)
    for i, side in lumen.boundaries["wall"]:
        face = face_surface(lumen.patches[i], side)
        # every knot of the wall's inner face in this quarter is a knot of the lumen's face
        (a0, a1), (b0, b1) = face.domain
        inside = wall_u[(wall_u > a0 + 1e-12) & (wall_u < a1 - 1e-12)]
        assert np.all(np.isin(np.round(inside, 12), np.round(np.asarray(face.knots[0]), 12)))
        assert np.array_equal(np.asarray(face.knots[1]), np.asarray(res.volume.knots[1]))
        s_, t_ = rng.uniform(a0, a1, 40), rng.uniform(b0, b1, 40)
        ref = evaluate_host(face_surface(res.volume, "w_start"), s_, t_)
        np.testing.assert_allclose(evaluate_host(face, s_, t_), ref, rtol=0, atol=1e-12 * np.abs(ref).max())


def test_wall_as_a_fraction_of_the_diameter():
    tube = refine(construct.cylinder(10.0, 40.0, periodic=True, n_arcs=4), elevate=[0, 1])
    res = solid_wall(tube, WallOptions(diameter_fraction=0.1))
    assert res.thickness_mm == pytest.approx((2.0, 2.0, 2.0), rel=1e-3)


def test_wall_that_would_fold_names_the_place():
    tube = construct.torus_sector(12.0, 10.0, np.pi / 2, periodic=True, n_arcs=4)  # inner arch radius 2 mm
    with pytest.raises(GeometryError, match=r"fold at LPS \(.*\) mm \(v = .*\).*radius of 2\.\d\d mm.*thinner than 1\.\d\d mm"):
        solid_wall(tube, WallOptions(thickness_mm=2.5))


def test_multipatch_file_round_trip_and_strict_reading(tmp_path):
    mp = solid_lumen(_random_tube(np.random.default_rng(3)))
    path = write_multipatch(tmp_path / "lumen_volume.json", mp, meta={"note": "test"})
    back = read_multipatch(path)
    assert back.names == mp.names and back.boundaries == mp.boundaries
    for a, b in zip(mp.patches, back.patches):
        assert np.array_equal(np.asarray(a.control_points), np.asarray(b.control_points))
        assert all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(a.knots, b.knots))
    text = path.read_text()
    for broken, message in (
        (text.replace('"aortaiga.multipatch"', '"aortaiga.nurbs"'), "format"),
        (text.replace('"w_start"', '"x_start"', 1), "bad face"),
        (text.replace('"core"', '"outer_0"'), "distinct"),
    ):
        bad = tmp_path / "bad.json"
        bad.write_text(broken)
        with pytest.raises(FileFormatError, match=message):
            read_multipatch(bad)


def test_multipatch_bezier_evaluates_every_element_and_shares_interfaces():
    mp = solid_lumen(_random_tube(np.random.default_rng(4), m=8, nv=5))
    mx = multipatch_bezier(mp)
    ex = mx.extraction
    rng = np.random.default_rng(5)
    P = np.concatenate([ex.control_points * ex.weights[:, None], ex.weights[:, None]], 1)
    for e in rng.choice(ex.ien.shape[0], 25, replace=False):
        xi = rng.uniform(0, 1, (4, 3))
        B = np.asarray(tensor_bernstein(ex.degrees, xi)[0])  # (4, n_loc), u fastest
        H = (B @ ex.operators[e].T) @ P[ex.ien[e]]
        lo, hi = ex.param_bounds[e, :, 0], ex.param_bounds[e, :, 1]
        params = lo + xi * (hi - lo)
        ref = evaluate_host(mp.patches[mx.element_patch[e]], *params.T)
        np.testing.assert_allclose(H[:, :3] / H[:, 3:], ref, rtol=0, atol=1e-10)
    counts = np.bincount(ex.ien.ravel(), minlength=ex.control_points.shape[0])
    assert counts.min() >= 1  # every global function is used


# --- MFEM --------------------------------------------------------------------------------------
def test_mfem_loads_lumen_and_wall_with_our_volume(tmp_path):
    mfem = pytest.importorskip("mfem.ser")
    from aortaiga.iga.export import export
    from aortaiga.iga.export_mfem import VOLUME_BOUNDARY_ATTRIBUTES
    from mfem_support import mfem_area  # sum of w det J: the volume of a solid

    tube = _random_tube(np.random.default_rng(6))
    tube = insert_knots(tube, 1, [0.05, 0.051, 0.3])  # a non-symmetric knot vector along
    mp = solid_lumen(tube)
    mesh = mfem.Mesh(str(export(mp, "mfem", tmp_path / "lumen.mesh")), 1, 1)
    assert mesh.Dimension() == 3 and mesh.GetNE() == sum(
        int(np.prod([np.unique(np.asarray(k)).size - 1 for k in p.knots])) for p in mp.patches)
    assert abs(mfem_area(mesh, 12) / jacobian_report(mp).volume - 1) < 1e-12
    assert set(mesh.bdr_attributes.ToList()) == {VOLUME_BOUNDARY_ATTRIBUTES[k] for k in ("inlet", "outlet", "wall")}
    wall = solid_wall(tube).volume
    mesh = mfem.Mesh(str(export(wall, "mfem", tmp_path / "wall.mesh")), 1, 1)
    assert abs(mfem_area(mesh, 12) / jacobian_report(wall).volume - 1) < 1e-12
    assert set(mesh.bdr_attributes.ToList()) == {1, 2, 3, 4}


@pytest.mark.parametrize("p, levels", [(2, 4), pytest.param(3, 5, marks=pytest.mark.slow)])
def test_poisson_on_the_solid_bent_tube_converges_at_optimal_rates(tmp_path, p, levels):
    """-Lap u + u = f, du/dn = g (pure Neumann data from the exact solution, so no boundary
    projection enters), on the O-grid of an exact torus sector, uniform h-refinement by MFEM."""
    pytest.importorskip("mfem.ser")
    from mfem_support import poisson_rates

    tube = construct.torus_sector(40.0, 10.0, np.pi / 2, periodic=True, n_arcs=(4, 2))
    mp = solid_lumen(tube, SolidOptions(radial_elements=1))
    # p = 3 at five levels (61 309 dofs): CG, where the direct solve took 15 minutes
    l2, h1 = poisson_rates(mp, p, levels, tmp_path, solver="direct" if p == 2 else "cg")
    print(f"p = {p}: L2 rates {np.round(l2, 3)}, H1 rates {np.round(h1, 3)}")
    # measured: p = 2 3.08 / 2.08 (1496 -> 8056 dofs), p = 3 4.09 / 3.04 (10 941 -> 61 309)
    assert abs(l2[-1] - (p + 1)) < 0.15 and abs(h1[-1] - p) < 0.15


def test_reconstruct_volumes_refuses_a_folded_lumen_and_says_where():
    """A ring of the control net tilted 85 degrees crosses its neighbour: the O-grid folds near
    the wall there. reconstruct(volumes=True)'s solids stage does not keep that solid and names
    the place (LPS) and the count of bad Gauss points."""
    from aortaiga.pipeline import _solids

    tube = _random_tube(np.random.default_rng(0), bend=0.0)
    cp = np.asarray(tube.control_points).copy()
    c, a = cp[:, 3].mean(0), np.radians(85.0)
    rot = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    cp[:, 3] = (cp[:, 3] - c) @ rot.T + c
    folded = NURBS(tube.knots, cp, tube.degrees, periodic=tube.periodic)
    solids = _solids(folded)
    assert solids.lumen is None and not solids.report["lumen"]["written"]
    assert solids.report["lumen"]["jacobian"]["negative"] > 0
    assert any("solid lumen folds" in w and "LPS (" in w for w in solids.warnings())
    # the wall is judged on its own (here the surface itself does not crease: it is kept)
    assert solids.report["wall"]["written"] == (solids.wall is not None)
    good = _solids(tube)
    assert good.lumen is not None and good.wall is not None and good.warnings() == []


@pytest.mark.slow
@pytest.mark.parametrize("p, levels", [(2, 6), (3, 4)])
def test_poisson_on_the_solid_of_a_reconstructed_phantom_aorta(tmp_path, p, levels):
    """The phantom aorta reconstructed from its DICOM series, its surface refitted coarsely
    (quadratic, 8 x 8 functions: arch, branches' bumps smoothed), its O-grid (72 elements for the
    whole thoracic aorta) in MFEM, solved by CG: the optimal rates within 0.15. p = 3 reaches
    them from 13 056 dofs on (L2 2.64, 3.91, 4.01; H1 2.08, 3.09, 3.02). p = 2 comes down to
    them from above and needs six levels, 2 509 584 dofs at the last: 13 GB of memory and
    20-35 minutes on two cores (L2 2.78, 3.52, 3.38, 3.21, 3.11; H1 2.18, 2.48, 2.24, 2.09, 2.04)."""
    pytest.importorskip("mfem.ser")
    from mfem_support import phantom_aorta_solid, poisson_rates

    mp = phantom_aorta_solid(tmp_path)
    assert jacobian_report(mp).negative == 0
    l2, h1 = poisson_rates(mp, p, levels, tmp_path, solver="cg")
    print(f"phantom aorta, p = {p}: L2 rates {np.round(l2, 3)}, H1 rates {np.round(h1, 3)}")
    assert abs(l2[-1] - (p + 1)) < 0.15 and abs(h1[-1] - p) < 0.15
