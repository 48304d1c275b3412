"""Fitting the lofted surface to the image (aortaiga.fitting.refine_to_image) and the image
field it samples (aortaiga.imaging.image_field).

The tube phantom here is drawn by supersampling each voxel's box (the scanner's point-spread
function), with a 2 mm wall and fat beyond it, Gaussian noise, on an oblique grid: the edge
model of :meth:`LumenImage.boundary` is checked against a picture it was not derived from.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import aortaiga  # noqa: F401  (float64)
from aortaiga.errors import FittingError, InputError
from aortaiga.fitting import RefineOptions, interpolate_closed, loft, refine_problem, refine_to_image
from aortaiga.imaging import Volume, lumen_image, noise_sigma
from aortaiga.splines.host import evaluate_host


def _rotation(seed: int) -> np.ndarray:
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def _tube_volume(radius=9.0, spacing=(1.2, 0.9, 0.9), noise=20.0, seed=0, tilt_seed=3, sub=4, ripple=0.0):
    """A straight tube along the LPS direction ``axis`` drawn on an oblique grid: blood 400
    inside ``radius`` (plus ``ripple * cos(2 pi z / 5 mm)`` along the axis), a 2 mm wall of 40,
    fat -100 beyond, each voxel the mean over ``sub^3`` points of its box, plus Gaussian
    noise. Returns ``(volume, axis, centre)``."""
    R = _rotation(tilt_seed)
    shape = (44, 44, 44)
    spacing = np.asarray(spacing)
    centre = np.array([10.0, -20.0, 30.0])
    affine = np.eye(4)
    affine[:3, :3] = R * spacing
    affine[:3, 3] = centre - affine[:3, :3] @ ((np.asarray(shape) - 1) / 2.0)
    axis = np.array([0.3, 0.2, 1.0])
    axis /= np.linalg.norm(axis)
    idx = np.stack(np.meshgrid(*[np.arange(n, dtype=float) for n in shape], indexing="ij"), -1).reshape(-1, 3)
    offsets = (np.arange(sub) + 0.5) / sub - 0.5
    acc = np.zeros(len(idx))
    for o in np.stack(np.meshgrid(offsets, offsets, offsets, indexing="ij"), -1).reshape(-1, 3):
        p = (idx + o) @ affine[:3, :3].T + affine[:3, 3] - centre
        r = np.linalg.norm(p - np.outer(p @ axis, axis), axis=1)
        wall = radius + ripple * np.cos(2.0 * np.pi * (p @ axis) / 5.0)
        acc += np.where(r < wall, 400.0, np.where(r < wall + 2.0, 40.0, -100.0))
    img = acc / sub**3 + np.random.default_rng(seed).normal(0.0, noise, len(idx)) if noise else acc / sub**3
    return Volume(img.reshape(shape), affine, modality="CT"), axis, centre


def _tube_surface(axis, centre, radius, length=24.0, n_sections=9, wobble=0.0, seed=0):
    """A lofted cubic surface through circles of ``radius`` (plus a random ``wobble`` mm per
    point) about the tube's axis, periodic around, open along."""
    rng = np.random.default_rng(seed)
    e1 = np.cross(axis, [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    th = np.linspace(0.0, 2 * np.pi, 20, endpoint=False)
    secs = []
    for z in np.linspace(-length / 2, length / 2, n_sections):
        r = radius + wobble * rng.standard_normal(th.size)
        secs.append(centre + z * axis + r[:, None] * (np.cos(th)[:, None] * e1 + np.sin(th)[:, None] * e2))
    return loft(interpolate_closed(np.asarray(secs), parametrization="uniform"), align="none")


def _radial_error(surface, axis, centre, radius, n=60):
    (u0, u1), (v0, v1) = surface.domain
    U, V = np.meshgrid(np.linspace(u0, u1, n, endpoint=False), np.linspace(v0, v1, n)[5:-5], indexing="ij")
    p = np.asarray(evaluate_host(surface, U, V)).reshape(-1, 3) - centre
    return np.linalg.norm(p - np.outer(p @ axis, axis), axis=1) - radius


# --- the image field ---------------------------------------------------------------------


def test_field_matches_scipy_trilinear_and_its_gradient_finite_differences():
    vol, _, centre = _tube_volume(noise=5.0, sub=1)
    img = lumen_image(vol, centre[None] + np.array([[-12.0, -12, -12], [12, 12, 12]]))
    field = img.field()
    pts = centre + np.random.default_rng(1).uniform(-9.0, 9.0, (200, 3))
    ref = img.sample(pts)  # scipy.ndimage.map_coordinates, order 1
    assert np.allclose(np.asarray(field(jnp.asarray(pts))), ref, rtol=0, atol=1e-9)
    g = np.asarray(jax.vmap(jax.grad(field))(jnp.asarray(pts)))
    h = 1e-6
    fd = np.stack([(img.sample(pts + h * e) - img.sample(pts - h * e)) / (2 * h) for e in np.eye(3)], -1)
    assert np.allclose(g, fd, rtol=1e-6, atol=1e-6 * np.abs(fd).max())
    # and the same as JAX's own derivative of the interpolation (the hand-written JVP's check)
    plain = jax.vmap(jax.grad(lambda p: _plain_trilinear(field, p)))(jnp.asarray(pts))
    assert np.allclose(g, np.asarray(plain), rtol=1e-12, atol=1e-12 * np.abs(fd).max())


def test_interpolation_bias_against_a_rendered_edge_and_the_1d_formula():
    """:meth:`LumenImage.interpolation_bias_mm` against (a) the closed form along a voxel axis,
    ``h t (1/2 - t) / (t + 1/2)`` for an edge at ``t h`` past a voxel centre, and (b) a
    planar edge rendered into voxels by supersampling each box (independent of the box-spline
    formula), read back by scipy's trilinear interpolation and bisected along the normal, on an
    oblique anisotropic grid."""
    from aortaiga.imaging.image_field import LumenImage

    h = 1.6
    img = LumenImage(np.zeros((2, 2, 2)), np.diag([2.0, h, h, 1.0]), 1.0, 1.0, 0.0)
    t = np.linspace(0.02, 0.48, 12)
    p = np.stack([np.zeros_like(t), np.zeros_like(t), t * h], axis=-1) + 5 * h
    got = img.interpolation_bias_mm(p, np.tile([0.0, 0.0, 1.0], (t.size, 1)))
    assert np.allclose(got, h * t * (0.5 - t) / (t + 0.5), rtol=0, atol=1e-7)

    rng = np.random.default_rng(5)
    affine = np.eye(4)
    affine[:3, :3] = _rotation(4) @ np.diag([2.5, 0.9, 1.2])
    shape, sub = (9, 15, 13), 6
    centre_idx = (np.asarray(shape) - 1) / 2.0
    grid = np.stack(np.meshgrid(*[np.arange(k) for k in shape], indexing="ij"), -1).reshape(-1, 3)
    offs = (np.stack(np.meshgrid(*[(np.arange(sub) + 0.5) / sub - 0.5] * 3, indexing="ij"), -1).reshape(-1, 3))
    biases = []
    for _ in range(6):
        n = rng.normal(size=3)
        n /= np.linalg.norm(n)
        p0 = affine[:3, :3] @ (centre_idx + rng.uniform(-0.5, 0.5, 3)) + affine[:3, 3]
        # each voxel: the fraction of its box's sub-samples on the inside of the plane
        pts = (grid[:, None, :] + offs[None]) @ affine[:3, :3].T + affine[:3, 3]
        frac = ((pts - p0) @ n <= 0).mean(axis=1).reshape(shape)
        pic = LumenImage(frac, affine, 1.0, 1.0, 0.0)
        lo, hi = -1.5, 1.5
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            inside = pic.sample(p0 + mid * n) > 0.5
            lo, hi = (mid, hi) if inside else (lo, mid)
        expect = 0.5 * (lo + hi)
        assert pic.interpolation_bias_mm(p0[None], n[None])[0] == pytest.approx(expect, abs=0.01)
        biases.append(expect)
    # the rendering's own sub-sampling error is ~1/sub^3 of a voxel's fraction; the biases
    # themselves are several times that (a zero prediction fails)
    assert np.max(np.abs(biases)) > 0.04, biases


def _plain_trilinear(field, p):
    idx = jnp.clip(field.index_of_lps[:, :3] @ p + field.index_of_lps[:, 3], 0.0, field.upper)
    base = jnp.clip(jnp.floor(idx), 0.0, field.upper - 1.0)
    f = idx - base
    b = base.astype(jnp.int32)
    out = 0.0
    for c in range(8):
        o = np.array([(c >> 2) & 1, (c >> 1) & 1, c & 1])
        out = out + jnp.prod(jnp.where(o == 1, f, 1.0 - f)) * field.values[jnp.sum((b + o) * field.strides)]
    return out


def test_noise_sigma_ignores_edges():
    rng = np.random.default_rng(0)
    z, y, x = np.meshgrid(np.arange(30), np.arange(40), np.arange(40), indexing="ij")
    edges = np.where((y - 20) ** 2 + (x - 20) ** 2 < 100, 400.0, 0.0) + 3.0 * z
    for sigma in (10.0, 40.0):
        est = noise_sigma(edges + rng.normal(0.0, sigma, edges.shape))
        assert abs(est / sigma - 1.0) < 0.1


def test_boundary_finds_the_tube_edge_and_refuses_a_touching_vessel():
    vol, axis, centre = _tube_volume(noise=0.0)
    img = lumen_image(vol, centre[None] + np.array([[-12.0, -12, -12], [12, 12, 12]]))
    e1 = np.cross(axis, [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    th = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    n = np.cos(th)[:, None] * e1 + np.sin(th)[:, None] * e2
    pts = centre + 9.0 * n
    est = img.boundary(pts, n, np.full(len(pts), 4.5))
    assert np.all(est.weight == 1.0)
    # the wall's 2 mm are about one blurred edge wide: the model reads it to +-50 of its 40
    assert np.allclose(est.inside, 400.0, atol=15.0) and np.allclose(est.outside, 40.0, atol=50.0)
    # the image at the true edge is the level, to a few percent of the contrast (one point's
    # trilinear value of a sampled step depends on its offset to the voxel centres)
    miss = img.sample(pts) - est.level
    assert abs(np.mean(miss)) < 0.02 * 360.0 and np.median(np.abs(miss)) < 0.04 * 360.0
    assert np.max(np.abs(miss)) < 0.15 * 360.0  # one profile; the fit averages levels over an element
    # a bright vessel 1 mm outside: the level read there would pull the wall; weight 0
    bright = vol.with_array(np.where(_distance_to(vol, centre + 13.0 * e1, axis) < 3.0, 380.0, vol.array))
    img2 = lumen_image(bright, centre[None] + np.array([[-12.0, -12, -12], [12, 12, 12]]))
    est2 = img2.boundary(pts, n, np.full(len(pts), 4.5))
    facing = np.cos(th) > 0.98
    assert np.all(est2.weight[facing] == 0.0) and np.all(est2.weight[np.cos(th) < 0] == 1.0)


def _distance_to(vol, point, axis):
    idx = np.stack(np.meshgrid(*[np.arange(n, dtype=float) for n in vol.shape], indexing="ij"), -1)
    p = vol.index_to_lps(idx) - point
    return np.linalg.norm(p - (p @ axis)[..., None] * axis, axis=-1)


# --- the fit -------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tube():
    vol, axis, centre = _tube_volume()
    return vol, axis, centre


def test_objective_gradient_matches_central_differences(tube):
    vol, axis, centre = tube
    surface = _tube_surface(axis, centre, 9.3, wobble=0.2)
    img = lumen_image(vol, np.asarray(evaluate_host(surface, *np.meshgrid([0.0, 0.5], [0.0, 1.0]))).reshape(-1, 3), margin_mm=12.0)
    problem, _ = refine_problem(surface, img)
    rng = np.random.default_rng(2)
    a = jnp.asarray(rng.uniform(-0.3, 0.3, problem.start.shape[:2])) * problem.v_mask
    loss = eqx.filter_jit(lambda q, a: q.loss(a))
    g = np.asarray(jax.grad(problem.loss)(a))
    h = 1e-5
    for i, j in [(0, 0), (3, 2), (7, 5), (11, 8)]:
        e = np.zeros(a.shape)
        e[i, j] = h
        fd = (float(loss(problem, a + e)) - float(loss(problem, a - e))) / (2 * h)
        assert g[i, j] == pytest.approx(fd, rel=1e-6, abs=1e-6 * np.abs(g).max())


@pytest.mark.parametrize("start_radius", [8.6, 9.4])
def test_refined_tube_lies_on_the_edge_and_is_deterministic(tube, start_radius):
    vol, axis, centre = tube
    surface = _tube_surface(axis, centre, start_radius, wobble=0.15, seed=int(start_radius * 10))
    img = lumen_image(vol, np.asarray(evaluate_host(surface, *np.meshgrid([0.0, 0.5], [0.0, 1.0]))).reshape(-1, 3), margin_mm=12.0)
    before = np.abs(_radial_error(surface, axis, centre, 9.0))
    out = refine_to_image(surface, img)
    after = np.abs(_radial_error(out.surface, axis, centre, 9.0))
    # the levels are read where the surface is, so a start 0.4 mm off closes in pass by pass
    # (about half the offset each; measured 0.085 from inside, 0.102 from outside after two)
    assert np.median(after) < 0.11 and np.median(after) < 0.3 * np.median(before)
    assert np.percentile(after, 95) < np.percentile(before, 95)
    rep = out.report
    assert rep.min_jacobian_relative >= 0.3 and all(rep.converged)
    assert rep.edge_offset_after_mm < rep.edge_offset_before_mm
    # same knots, degrees, weights; only the control points moved
    for k0, k1 in zip(surface.knots, out.surface.knots):
        assert np.array_equal(np.asarray(k0), np.asarray(k1))
    assert np.array_equal(np.asarray(surface.weights), np.asarray(out.surface.weights))
    again = refine_to_image(surface, img)
    assert np.array_equal(np.asarray(again.surface.control_points), np.asarray(out.surface.control_points))


def test_subdivided_fit_keeps_the_finer_knots_and_lies_on_the_edge(tube):
    """``subdivide=2``: the fit runs on the lofted surface with every knot span split in two
    (exact, so the start is the same surface) and returns that finer surface, on the edge."""
    from aortaiga.splines.refine import refine

    vol, axis, centre = tube
    surface = _tube_surface(axis, centre, 9.4, wobble=0.15, seed=94)
    img = lumen_image(vol, np.asarray(evaluate_host(surface, *np.meshgrid([0.0, 0.5], [0.0, 1.0]))).reshape(-1, 3), margin_mm=12.0)
    out = refine_to_image(surface, img, RefineOptions(subdivide=2))
    finer = refine(surface, h=2)
    for k0, k1 in zip(finer.knots, out.surface.knots):
        assert np.array_equal(np.asarray(k0), np.asarray(k1))
    assert out.report.subdivide == 2
    assert np.asarray(out.surface.control_points).shape == np.asarray(finer.control_points).shape
    after = np.abs(_radial_error(out.surface, axis, centre, 9.0))
    before = np.abs(_radial_error(surface, axis, centre, 9.0))
    assert np.median(after) < 0.11 and np.median(after) < 0.3 * np.median(before)  # (as above: from outside)
    assert out.report.min_jacobian_relative >= 0.3


def test_subdivide_options_are_checked_and_reach_reconstruct():
    from aortaiga import cli
    from aortaiga.reconstruct_options import ReconstructOptions

    with pytest.raises(FittingError, match="subdivide"):
        RefineOptions(subdivide=5)
    with pytest.raises(FittingError, match="subdivide"):
        RefineOptions(subdivide=True)  # a flag is not a count
    assert RefineOptions().bending_weight == 0.05 and RefineOptions(subdivide=2).bending_weight == 0.01
    assert RefineOptions(subdivide=2, bending=0.1).bending_weight == 0.1
    with pytest.raises(InputError, match="--refine-to-image"):
        ReconstructOptions(refine_subdivide=2)
    with pytest.raises(InputError, match="between 1 and 4"):
        ReconstructOptions(refine_image=True, refine_subdivide=0)
    args = cli.build_parser().parse_args(["reconstruct", "x", "-o", "y", "--refine-to-image", "--refine-subdivide", "2"])
    assert cli._reconstruct_options(args)["refine_subdivide"] == 2
    for given in ([], ["--refine-subdivide", "auto"]):
        args = cli.build_parser().parse_args(["reconstruct", "x", "-o", "y", "--refine-to-image", *given])
        assert cli._reconstruct_options(args)["refine_subdivide"] is None
    assert ReconstructOptions().refine_subdivide is None  # automatic, harmless without the fit
    with pytest.raises(SystemExit):
        cli.build_parser().parse_args(["reconstruct", "x", "-o", "y", "--refine-subdivide", "two"])


def test_automatic_subdivision_follows_the_residual_against_the_noise(tube):
    """``subdivide=None``: the smooth tube is followed by the lofted net to within its noise
    (residual about the noise floor: no split); a tube with a ripple along it that the lofted
    net's 9 sections cannot follow leaves residuals well above the noise, and is split."""
    from aortaiga.fitting.image import SUBDIVIDE_ABOVE

    vol, axis, centre = tube
    surface = _tube_surface(axis, centre, 9.2, wobble=0.1, seed=5)
    img = lumen_image(vol, np.asarray(evaluate_host(surface, *np.meshgrid([0.0, 0.5], [0.0, 1.0]))).reshape(-1, 3), margin_mm=12.0)
    plain = refine_to_image(surface, img, RefineOptions(subdivide=1))
    auto = refine_to_image(surface, img, RefineOptions(subdivide=None))
    assert plain.report.residual_to_noise < SUBDIVIDE_ABOVE
    assert auto.report.subdivide == 1
    assert np.array_equal(np.asarray(auto.surface.control_points), np.asarray(plain.surface.control_points))
    rippled, _, _ = _tube_volume(ripple=0.5)
    img = lumen_image(rippled, np.asarray(evaluate_host(surface, *np.meshgrid([0.0, 0.5], [0.0, 1.0]))).reshape(-1, 3), margin_mm=12.0)
    auto = refine_to_image(surface, img, RefineOptions(subdivide=None))
    assert auto.report.residual_to_noise > SUBDIVIDE_ABOVE and auto.report.subdivide == 2


def test_refine_refuses_what_it_cannot_fit(tube):
    vol, axis, centre = tube
    img = lumen_image(vol, centre[None] + np.zeros((1, 3)), margin_mm=12.0)
    from aortaiga.splines.construct import circle

    with pytest.raises(FittingError, match="surface"):
        refine_to_image(circle(5.0), img)
    with pytest.raises(FittingError, match="bending"):
        RefineOptions(bending=-1.0)
    with pytest.raises(FittingError, match="method"):
        RefineOptions(method="newton")
    with pytest.raises(FittingError, match="wall_mm"):
        RefineOptions(wall_mm=0.0)
    with pytest.raises(FittingError, match="needs an image"):
        refine_to_image(_tube_surface(axis, centre, 9.0), vol)  # the Volume, not lumen_image(volume, ...)
    with pytest.raises(InputError, match="outside the image"):
        lumen_image(vol, centre[None] + 1000.0, margin_mm=1.0)


# --- in the pipeline ---------------------------------------------------------------------


@pytest.mark.parametrize("modality", ["MR", "CT"])
def test_reconstruct_refine_to_image_against_the_phantom_truth(tmp_path, modality):
    """``reconstruct(refine_image=True)`` on the analytic phantom (DICOM series, axial / coronal):
    the refined surface lies closer to the truth than the lofted one in every segment (its
    median measured 1.4-1.9x lower), p95 not worse, regular, with the solve in report.json
    and the before/after chart in report.html."""
    import json

    from aortaiga import cli
    from aortaiga.imaging.phantom import make_phantom
    from aortaiga.imaging.dicom_write import DicomWriteOptions, write_dicom_series
    from aortaiga.pipeline import reconstruct

    vol, truth = make_phantom(modality=modality, orientation="axial" if modality == "CT" else "coronal", seed=3)
    write_dicom_series(vol, tmp_path / "dicom", modality=modality, options=DicomWriteOptions(seed=1))
    res = reconstruct(tmp_path / "dicom", tmp_path / "out", truth=truth, refine_image=True)
    ref = res.report["refine_to_image"]
    assert ref["applied"] and ref["min_jacobian_relative"] >= 0.3
    assert ref["edge_offset_after_mm"] < ref["edge_offset_before_mm"]
    lofted = res.report["truth"]["lofted"]["surface_by_segment_mm"]
    refined = res.report["truth"]["surface_by_segment_mm"]
    for name in ("ascending", "arch", "descending"):
        assert refined[name]["median"] < 0.8 * lofted[name]["median"], (name, refined, lofted)
        assert refined[name]["p95"] <= 1.1 * lofted[name]["p95"], name
    assert res.report["quality"]["surface"]["regular"]
    saved = json.loads((tmp_path / "out" / "report.json").read_text())
    assert saved["refine_to_image"]["steps"] == ref["steps"]
    assert "Refinement to the image" in (tmp_path / "out" / "report.html").read_text()
    # the CLI's flag reaches the same code (without it, no refinement is reported)
    args = cli.build_parser().parse_args(["reconstruct", "x", "-o", "y", "--refine-to-image"])
    assert cli._reconstruct_options(args)["refine_image"] is True
    args = cli.build_parser().parse_args(["batch", "x", "-o", "y"])
    assert cli._reconstruct_options(args)["refine_image"] is False


def test_stored_program_gives_the_plain_result(tube, tmp_path):
    """With the compilation cache on (the CLI), the solve runs from a stored exported program
    (:mod:`aortaiga._exported`): read back from disk, it gives the plain call's surface."""
    from aortaiga import _exported

    vol, axis, centre = tube
    surface = _tube_surface(axis, centre, 9.2, wobble=0.1, seed=7)
    img = lumen_image(vol, np.asarray(evaluate_host(surface, *np.meshgrid([0.0, 0.5], [0.0, 1.0]))).reshape(-1, 3), margin_mm=12.0)
    plain = refine_to_image(surface, img)
    before = _exported.directory()
    try:
        _exported.set_directory(tmp_path)
        _exported._programs.clear()
        first = refine_to_image(surface, img)  # exports
        _exported._programs.clear()
        loaded = _exported.stats["loaded"]
        second = refine_to_image(surface, img)  # reads it back
        assert _exported.stats["loaded"] > loaded and list(tmp_path.glob("*.jaxexport"))
    finally:
        _exported.set_directory(before)
    for out in (first, second):
        assert np.allclose(np.asarray(out.surface.control_points), np.asarray(plain.surface.control_points),
                           rtol=0, atol=1e-9)
        assert out.report.steps == plain.report.steps
