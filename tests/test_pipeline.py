"""End to end: the CLI on real DICOM series written with pydicom; every output read back."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import meshio
import nibabel as nib
import numpy as np
import pydicom
import pytest

from aortaiga import cli
from aortaiga.iga.files import read_bezier, read_nurbs
from aortaiga.imaging.dicom_write import DicomWriteOptions, write_dicom_series
from aortaiga.imaging.phantom import make_phantom
from aortaiga.pipeline import reconstruct

PHI = {"PatientName": "PHITEST^JANE", "PatientID": "PHITEST-0042", "PatientBirthDate": "19510704",
       # free text that sites fill with identifiers: never copied unless --keep-descriptions
       "SeriesDescription": "CTA JANE PHITEST 0042", "Manufacturer": "PHITEST HOSPITAL"}
OUTPUTS = {"surface.json", "bezier.json", "centerline.csv", "sections.csv", "lumen.stl",
           "segmentation.nii.gz", "report.json", "report.html"}


def _write_series_with_phi(volume, folder, modality):
    paths = write_dicom_series(volume, folder, modality=modality,
                               options=DicomWriteOptions(patient_name=PHI["PatientName"], seed=1))
    for path in paths:  # a real export also carries an ID and a birth date
        ds = pydicom.dcmread(path)
        for key in ("PatientID", "PatientBirthDate", "SeriesDescription", "Manufacturer"):
            setattr(ds, key, PHI[key])
        ds.save_as(path)
    return paths


@pytest.fixture(scope="module")
def mr_run(tmp_path_factory):
    """The CLI on an axial MR phantom series carrying patient identifiers, with no seed."""
    root = tmp_path_factory.mktemp("mr")
    vol, truth = make_phantom(modality="MR", orientation="axial", seed=2)
    _write_series_with_phi(vol, root / "dicom", "MR")
    out = root / "out"
    rc = cli.main(["reconstruct", str(root / "dicom"), "-o", str(out), "--quiet", "--volumes"])
    return rc, out, vol, truth


def test_cli_writes_every_output(mr_run):
    rc, out, vol, truth = mr_run
    assert rc == 0
    names = {p.name for p in out.iterdir() if not p.name.startswith(".")}
    assert OUTPUTS <= names
    assert not [p for p in out.iterdir() if p.name.startswith(".aortaiga-staging")]


def test_surface_and_bezier_files(mr_run):
    _, out, vol, truth = mr_run
    surf = read_nurbs(out / "surface.json")
    assert surf.kind == "surface" and surf.periodic == (True, False)
    doc = json.loads((out / "surface.json").read_text())
    assert doc["units"] == "mm" and doc["frame"] == "LPS"
    # v runs from the ascending end to the descending end: its start is nearer the root.
    (u0, u1), (v0, v1) = surf.domain
    start = np.asarray(surf(np.linspace(u0, u1, 16), np.full(16, v0))).mean(axis=0)
    end = np.asarray(surf(np.linspace(u0, u1, 16), np.full(16, v1))).mean(axis=0)
    _, s_start, _ = truth.closest(start[None])
    _, s_end, _ = truth.closest(end[None])
    assert s_start[0] < s_end[0]
    ext = read_bezier(out / "bezier.json")
    assert ext.ien.shape[0] > 0 and ext.control_points.shape[1] == 3


def test_csv_outputs(mr_run):
    _, out, vol, truth = mr_run
    with open(out / "centerline.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0])[:4] == ["s_mm", "x_mm", "y_mm", "z_mm"]
    s = np.array([float(r["s_mm"]) for r in rows])
    assert s[0] == 0.0 and np.all(np.diff(s) > 0)
    pts = np.array([[float(r[k]) for k in ("x_mm", "y_mm", "z_mm")] for r in rows])
    _, s_true, _ = truth.closest(pts[[0, -1]])
    assert s_true[0] < s_true[1]  # root -> distal
    with open(out / "sections.csv") as fh:
        sec = list(csv.DictReader(fh))
    assert list(sec[0])[:8] == ["s_mm", "x_mm", "y_mm", "z_mm", "d_min_mm", "d_max_mm", "area_mm2", "segment"]
    assert {r["segment"] for r in sec} == {"ascending", "arch", "descending"}
    d = np.array([[float(r["d_min_mm"]), float(r["d_max_mm"])] for r in sec])
    assert np.all(d[:, 0] <= d[:, 1] + 1e-9) and 15 < np.median(d) < 35


def test_mesh_and_segmentation_files(mr_run):
    _, out, vol, truth = mr_run
    mesh = meshio.read(out / "lumen.stl")
    assert len(mesh.points) > 1000
    d, s, _ = truth.closest(mesh.points[:: max(1, len(mesh.points) // 4000)])
    sel = truth.in_path(s)
    assert np.median(np.abs(d[sel])) < 0.3
    img = nib.load(out / "segmentation.nii.gz")
    mask = np.asarray(img.dataobj)
    assert mask.shape == tuple(reversed(vol.shape)) or mask.shape == vol.shape
    # The mask overlays the scan: NIfTI voxel -> RAS, converted to LPS, lands in the lumen.
    ijk = np.argwhere(mask > 0)[::97]
    ras = ijk @ img.affine[:3, :3].T + img.affine[:3, 3]
    lps = ras * np.array([-1.0, -1.0, 1.0])
    assert np.mean(truth.signed_distance(lps) < 1.0) > 0.99


def test_report_and_privacy(mr_run):
    _, out, vol, truth = mr_run
    report = json.loads((out / "report.json").read_text())
    for key in ("timings_s", "sizes", "parameters", "software", "quality"):
        assert key in report
    q = report["quality"]
    assert q["surface"]["regular"] is True
    assert q["surface"]["min_jacobian_relative"] > 0
    assert q["sections_vs_segmentation"]["all"]["sensitivity"] > 0.9
    assert q["nurbs_to_marching_cubes_mm"]["p95"] < 1.0
    for path in out.rglob("*"):
        if path.is_file():
            data = path.read_bytes()
            for value in PHI.values():
                assert value.encode() not in data, (path.name, value)


def test_failed_run_leaves_no_files(tmp_path):
    vol, truth = make_phantom(shape=(40, 64, 64), spacing=(3.0, 3.0, 3.0), modality="MR", seed=0)
    write_dicom_series(vol, tmp_path / "dicom", modality="MR")
    out = tmp_path / "out"
    far = vol.index_to_lps([20, 2, 2])  # a corner of the field: air, not the aorta
    rc = cli.main(["reconstruct", str(tmp_path / "dicom"), "-o", str(out), "--quiet",
                   "--seed", *(str(v) for v in far)])
    assert rc == 2
    assert not out.exists() or [p.name for p in out.iterdir()] == []


@pytest.mark.slow
@pytest.mark.parametrize(
    "modality, orientation, shape, spacing",
    [("CT", "coronal", (150, 120, 150), (1.6, 2.2, 1.6))],
)
def test_acceptance_against_truth(tmp_path, modality, orientation, shape, spacing):
    """Issue 5's acceptance figures on a CT phantom acquired coronally with anisotropic voxels."""
    vol, truth = make_phantom(shape=shape, spacing=spacing, modality=modality, orientation=orientation, seed=5)
    write_dicom_series(vol, tmp_path / "dicom", modality=modality)
    res = reconstruct(tmp_path / "dicom", tmp_path / "out", truth=truth, figures=False)
    t = res.report["truth"]
    assert t["surface_median_mm"] <= 0.15
    assert t["surface_p95_mm"] <= 0.6
    assert t["path_coverage"] >= 0.97
    assert t["centerline_mean_mm"] <= 0.35
    assert t["diameter_mean_error_mm"] <= 0.35
    assert t["sections_vs_truth"]["all"]["sensitivity"] >= 0.97
    assert t["sections_vs_truth"]["all"]["precision"] >= 0.97


@pytest.mark.slow
def test_reconstructed_aorta_in_mfem(mr_run, tmp_path):
    """Issue 6: MFEM loads our export of the reconstructed phantom aorta unchanged; the area it
    integrates equals ours, and a Laplace-Beltrami (+ mass) solve converges under refinement."""
    mfem = pytest.importorskip("mfem.ser")
    from mfem_support import gauss_area, mfem_area, solve_laplace_beltrami

    _, out, vol, truth = mr_run
    mesh_file = tmp_path / "aorta.mesh"
    assert cli.main(["export", str(out / "surface.json"), "--to", "mfem", "-o", str(mesh_file)]) == 0
    mesh = mfem.Mesh(str(mesh_file), 1, 1)
    ours = gauss_area(read_nurbs(out / "surface.json"), 10)  # scipy-evaluated, independent
    assert abs(mfem_area(mesh, 20) / ours - 1) < 1e-8
    assert set(mesh.bdr_attributes.ToList()) >= {1, 2}  # inlet (ascending end), outlet

    # -Lap_G u + u = f with f = z / 20 (z in mm): no closed form; the discrete energy must
    # converge (successive differences shrink) under MFEM's uniform refinement.
    class F(mfem.PyCoefficient):
        def EvalValue(self, x):
            return x[2] / 20.0

    energies = []
    for level in range(3):
        if level:
            mesh.UniformRefinement()
        x, _, b = solve_laplace_beltrami(mesh, 3, F(), dirichlet=False, mass=1.0)
        energies.append(-0.5 * float(np.dot(b.GetDataArray(), x.GetDataArray())))
    d = np.abs(np.diff(energies))
    assert d[1] < 0.5 * d[0], energies  # measured: the differences shrink ~3.7x (pre-asymptotic)


def test_solid_lumen_and_wall_of_the_reconstruction(mr_run, tmp_path, capsys):
    """Issue 14: --volumes writes the O-grid lumen and the wall; both read back, fill what they
    should (divergence theorem), have det J > 0 at every Gauss point, load in MFEM with the same
    volume, and export to VTK Bézier hexahedra."""
    from aortaiga.iga.jacobian import face_surface, jacobian_report
    from aortaiga.iga.multipatch_files import read_multipatch

    _, out, vol, truth = mr_run
    report = json.loads((out / "report.json").read_text())["volumes"]
    lumen = read_multipatch(out / "lumen_volume.json")
    wall = read_nurbs(out / "wall.json")
    surface = read_nurbs(out / "surface.json")
    assert len(lumen.patches) == 5 and wall.kind == "volume"
    assert report["lumen"]["jacobian"]["negative"] == 0 and report["lumen"]["jacobian"]["min_scaled"] > 0.2
    assert report["lumen"]["volume_relative_difference"] < 1e-8
    assert report["wall"]["written"] and report["wall"]["jacobian"]["negative"] == 0
    assert report["wall"]["thickness_error"] < 0.01
    assert jacobian_report(lumen).volume == pytest.approx(report["lumen"]["volume_mm3"], rel=1e-12)
    # the wall's inner face is the lumen surface (the wall may carry extra knots: evaluate)
    rng = np.random.default_rng(0)
    (u0, u1), (v0, v1) = surface.domain
    u, v = rng.uniform(u0, u1, 200), rng.uniform(v0, v1, 200)
    from aortaiga.splines.host import evaluate_host

    ref = evaluate_host(surface, u, v)
    np.testing.assert_allclose(evaluate_host(face_surface(wall, "w_start"), u, v), ref, rtol=0,
                               atol=1e-12 * np.abs(ref).max())
    mfem = pytest.importorskip("mfem.ser")
    assert cli.main(["export", str(out / "lumen_volume.json"), "--to", "mfem", "-o", str(tmp_path / "l.mesh")]) == 0
    mesh = mfem.Mesh(str(tmp_path / "l.mesh"), 1, 1)
    assert mesh.Dimension() == 3 and set(mesh.bdr_attributes.ToList()) == {1, 2, 3}
    assert cli.main(["export", str(out / "wall.json"), "--to", "vtu", "-o", str(tmp_path / "w.vtu")]) == 0
    assert cli.main(["export", str(out / "lumen_volume.json"), "--to", "stl", "-o", str(tmp_path / "x.stl")]) != 0
    capsys.readouterr()
    assert cli.main(["info", str(out / "lumen_volume.json")]) == 0
    text = capsys.readouterr().out
    assert "5 patches" in text and "8 shared faces" in text and "boundary wall:" in text


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--degree", "0"], "--degree"),
        (["--points-per-section", "3"], "--points-per-section"),
        (["--sections", "2"], "--sections"),
        (["--first-slice", "-5"], "--first-slice"),
        (["--last-slice", "100000"], "--last-slice"),
    ],
)
def test_bad_parameters_fail_fast(tmp_path, capsys, extra, message):
    vol, _ = make_phantom(shape=(24, 32, 32), spacing=(8.0, 8.0, 8.0), modality="MR", seed=0)
    write_dicom_series(vol, tmp_path / "dicom", modality="MR")
    out = tmp_path / "out"
    assert cli.main(["reconstruct", str(tmp_path / "dicom"), "-o", str(out), "-q", *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]
    assert not out.exists() or not any(out.iterdir())


def test_output_path_that_is_a_file(tmp_path):
    target = tmp_path / "taken"
    target.write_text("x")
    assert cli.main(["reconstruct", str(tmp_path), "-o", str(target), "-q"]) == 2
    assert target.read_text() == "x"


@pytest.mark.slow
def test_demo_command(tmp_path, capsys):
    """The README's first Quick-start command: phantom as DICOM, reconstruction, truth figures."""
    out = tmp_path / "demo"
    assert cli.main(["demo", "-o", str(out), "-q"]) == 0
    printed = capsys.readouterr().out
    assert str(out) in printed
    names = {p.name for p in out.iterdir()}
    assert OUTPUTS | {"phantom-dicom"} <= names
    assert not [n for n in names if n.startswith(".")]  # no staging folders left behind
    assert len(list((out / "phantom-dicom").glob("*.dcm"))) > 50
    truth = json.loads((out / "report.json").read_text())["truth"]
    assert truth["surface_median_mm"] <= 0.15 and truth["surface_p95_mm"] <= 0.6
    assert truth["path_coverage"] >= 0.97


def test_sections_too_close_to_a_neighbour_are_tilted_to_the_neighbours_mean_normal():
    """pipeline._untangled_frames: a section whose plane comes within 0.3 of the spacing of its
    neighbour's section (here tilted 60 degrees in a straight tube of radius 10 mm, 8 mm apart)
    gets the mean normal of its kept neighbours, and so does the next one, whose pair with the
    tilted one is too close as well (the next round sees the corrected planes); the others keep
    the centerline's frames; a tube with no such pair gives None (nothing is sampled again)."""
    from types import SimpleNamespace

    from aortaiga.pipeline import _crossing_pairs, _untangled_frames

    S, R, ds = 7, 10.0, 8.0
    st = np.arange(S) * ds
    base = np.repeat(np.eye(3)[None], S, axis=0)  # columns x, y, normal = z

    def make(frames):
        th = np.linspace(0, 2 * np.pi, 20, endpoint=False)
        ring = np.stack([R * np.cos(th), R * np.sin(th), 0 * th], 1)
        cen = np.stack([np.zeros(S), np.zeros(S), st], 1)
        pts = cen[:, None, :] + np.einsum("sij,nj->sni", frames, ring)
        sec = SimpleNamespace(flags=np.zeros(S, int), points=pts, centres=cen, frames=frames, stations_mm=st)
        sec.without_bumps = lambda: sec
        return sec

    centerline = SimpleNamespace(frames=lambda s: np.repeat(np.eye(3)[None], len(s), axis=0))
    assert _untangled_frames(centerline, st, make(base), 0) is None
    a = np.radians(60)
    tilted = base.copy()
    tilted[3] = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    sec = make(tilted)
    assert _crossing_pairs(sec.points, sec.centres, tilted[:, :, 2], np.arange(S)) != []
    frames = _untangled_frames(centerline, st, sec, 0)
    assert frames is not None
    np.testing.assert_allclose(frames[3], np.eye(3), atol=1e-12)  # its neighbours' mean: z
    n4 = tilted[3][:, 2] + np.array([0, 0, 1.0])
    np.testing.assert_allclose(frames[4][:, 2], n4 / np.linalg.norm(n4), atol=1e-12)
    for j in (0, 1, 2, 5, 6):
        np.testing.assert_allclose(frames[j], np.eye(3), atol=1e-12)
    np.testing.assert_allclose(frames[4].T @ frames[4], np.eye(3), atol=1e-12)


def test_a_long_run_of_left_out_sections_is_refused():
    """The loft bridges a few left-out sections, not a vessel's length of them (a label-driven
    CT once lost its whole descending aorta's sections and the net reached a metre off). The
    gap is measured in radii, so denser sections (--sections) may leave more out in a row."""
    from aortaiga.errors import GeometryError
    from aortaiga.pipeline import _MAX_BRIDGED_RADII, _check_bridged

    radius = 15.0
    stations = np.arange(40) * 0.5 * radius  # the default spacing, half a radius
    few = np.zeros(40, bool)
    few[[3, 4, 5, 20]] = True
    few[10:18] = True  # eight in a row: 4.5 radii between the kept neighbours
    _check_bridged(few, stations, radius)
    many = np.zeros(40, bool)
    many[12:21] = True  # nine in a row: 5 radii
    with pytest.raises(GeometryError, match=r"s = 90.0 to 150.0 mm \(9 in a row\)"):
        _check_bridged(many, stations, radius)
    # the same nine at a quarter-radius spacing bridge 2.5 radii
    _check_bridged(many, np.arange(40) * 0.25 * radius, radius)
    assert _MAX_BRIDGED_RADII == pytest.approx(4.5)
