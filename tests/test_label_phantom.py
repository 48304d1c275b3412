"""The label-driven CTA/MRA phantom (a real patient's aorta label, ../shared/data) and
``reconstruct`` on it: the generator's physics and truth, then the real-anatomy targets.

Skipped where the shared data are absent (CI on a clean clone)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from aortaiga.imaging.label_phantom import RESOLUTIONS, default_label_files, make_label_phantom

FILES = default_label_files()
pytestmark = pytest.mark.skipif(FILES is None, reason="../shared/data/saitta-aorta-label is absent")


@pytest.fixture(scope="module")
def anatomy():
    from aortaiga.imaging.label_model import load_label_anatomy

    return load_label_anatomy(str(FILES[0]), str(FILES[1]))


@pytest.fixture(scope="module")
def ct_case(anatomy):
    return make_label_phantom(anatomy, modality="CT", spacing=RESOLUTIONS["medium"], seed=3)


def test_label_anatomy(anatomy):
    a = anatomy
    assert 350 < a.arclength[-1] < 500  # root to the abdomen, mm
    assert [b.name for b in a.branches] == ["brachiocephalic", "left_common_carotid", "left_subclavian"]
    s = [b.s_mm for b in a.branches]
    assert s == sorted(s) and a.segment_ranges["ascending"][1] == pytest.approx(s[0])
    assert a.branches[0].diameter_mm > a.branches[1].diameter_mm  # the trunk is the widest
    assert all(b.direction[2] > 0.5 for b in a.branches)  # they leave the arch upwards
    assert 0 < a.path_start_mm < a.segment_ranges["ascending"][1]
    assert 8.0 < np.median(a.radius) < 18.0
    assert 0.1 < a.vertex_branch.mean() < 0.7
    # the centerline lies inside the label everywhere
    assert np.all(a.phi(a.centerline) > 0.5)


def test_warp_is_one_to_one_and_shapes_vary(anatomy):
    from aortaiga.imaging.label_phantom import LabelPhantomOptions, _make_warp

    w0 = _make_warp(np.random.default_rng([0, 0]), anatomy, LabelPhantomOptions(seed=0))
    w1 = _make_warp(np.random.default_rng([1, 0]), anatomy, LabelPhantomOptions(seed=1))
    x = anatomy.centerline[::50]
    assert np.allclose(w0(w0.inverse(x)), x, atol=1e-6)
    moved = np.linalg.norm(w0.inverse(x) - w1.inverse(x), axis=1)
    assert np.median(moved) > 5.0  # two shapes, not one


def test_image_physics_and_truth(ct_case):
    vol, truth = ct_case
    assert np.allclose(vol.spacing, RESOLUTIONS["medium"])
    assert truth.modality == "CT" and 25.0 <= truth.noise_sigma <= 60.0
    v = truth.scene.values
    # inside the lumen: the blood value and the noise (a homogeneous core, MAD estimate)
    inv = np.linalg.inv(vol.affine)
    core = truth.aorta.points[::40]
    core = core[truth.in_path(truth.aorta.arclength[::40])]
    idx = np.rint(core @ inv[:3, :3].T + inv[:3, 3]).astype(int)
    vals = np.asarray(vol.array)[tuple(idx.T)]
    assert abs(np.median(vals) - v["blood"]) < 0.1 * v["blood"]
    lum = (truth.labels == 9) & (ndimage.distance_transform_edt(truth.labels == 9) > 4)
    img = np.asarray(vol.array)
    hp = img - ndimage.median_filter(img, size=3)
    mad = 1.4826 * np.median(np.abs(hp[lum] - np.median(hp[lum]))) / 1.1
    assert mad == pytest.approx(truth.noise_sigma, rel=0.25)
    # the truth wall is the image's partial-volume boundary: 1.5 mm inside is blood, 1.5 mm
    # outside is below the midway level
    V = truth.mesh_vertices[~truth.vertex_branch & truth.in_path(truth.vertex_s)][::25]
    X = truth.warp(V)
    g = truth.anatomy.phi.gradient(X)
    n_label = -g / np.linalg.norm(g, axis=1, keepdims=True)
    pin, pout = truth.warp.inverse(X - 1.5 * n_label), truth.warp.inverse(X + 1.5 * n_label)

    def at(p):
        i = p @ inv[:3, :3].T + inv[:3, 3]
        return ndimage.map_coordinates(img, i.T, order=1)

    level = 0.5 * (v["blood"] + v["soft"])
    assert np.median(at(pin)) > level and np.median(at(pout)) < level
    # the pulmonary trunk is pressed against the ascending aorta at the drawn gap
    trunk = truth.scene.pulmonary["pulmonary_trunk"]
    from aortaiga.imaging.label_phantom import _aorta_distance

    gap = _aorta_distance(truth.anatomy, trunk.points) - trunk.radius
    assert np.min(gap) == pytest.approx(truth.pa_gap_mm, abs=0.6)
    contact = trunk.arclength[gap < truth.pa_gap_mm + 2.0]
    assert contact.max() - contact.min() >= 15.0


def test_leak_metric_counts_branches_not_the_distal_aorta(ct_case):
    """The label's lumen past its centerline's last (distal) station is the descending aorta,
    cut by the label's volume: not a leak (it was counted as a branch, up to 640 mm3 a run);
    the supra-aortic branches' lumen beyond 2 mm of the aorta proper is, and the ventricle."""
    vol, truth = ct_case
    idx = np.argwhere(np.isin(truth.labels, (8, 9)))
    pts = idx @ truth.affine[:3, :3].T + truth.affine[:3, 3]
    _, s, _ = truth.closest(pts)
    end = truth.aorta.arclength[-1]
    vox = abs(float(np.linalg.det(truth.affine[:3, :3])))

    def leaks(sel):
        m = np.zeros(truth.labels.shape, bool)
        m[tuple(idx[sel].T)] = True
        return truth.leaks(m, truth.affine), np.count_nonzero(sel) * vox

    distal, volume = leaks(s > end - 30.0)
    assert volume > 500.0 and distal["branch"] <= 0.05 * volume, (distal, volume)
    arch = (s > truth.segment_ranges["arch"][0]) & (s < truth.segment_ranges["arch"][1])
    branches, _ = leaks(arch & (truth.labels[tuple(idx.T)] == 8))
    assert branches["branch"] > 200.0, branches
    # the label's own distal lumen is coded aorta, its branches' lumen branch
    assert np.mean(truth.labels[tuple(idx[s > end - 30.0].T)] == 9) > 0.95
    # the ventricle's blood beyond 2 mm of the root counts as the ventricle
    heart = np.zeros(truth.labels.shape, bool)
    heart[truth.labels == 6] = True
    assert truth.leaks(heart, truth.affine)["ventricle"] > 1000.0


def _targets(report, truth, track):
    t = report["truth"]
    wall = t["wall_within_1_5mm"]
    # the ascending aorta from the sinotubular junction; the root below it is reported apart
    assert min(wall["ascending"], wall["arch"], wall["descending"]) >= 0.95, wall
    assert wall["root"] is not None
    assert t["surface_median_mm"] <= 0.25 and t["surface_p95_mm"] <= 0.8, t
    assert t["centerline_inside_lumen"] >= 0.995
    leaks = truth.leaks(track.mask_axial, track.volume.affine)
    assert leaks["branch"] <= 300.0 and leaks["pulmonary_artery"] <= 50.0 and leaks["heart"] <= 50.0, leaks


def test_reconstruct_real_shape_ct(ct_case, tmp_path):
    """The real-anatomy targets on a CT drawn around the real aorta (seed from the label)."""
    from aortaiga.imaging.formats import write_nifti
    from aortaiga.pipeline import reconstruct

    vol, truth = ct_case
    write_nifti(vol, tmp_path / "ct.nii.gz")
    res = reconstruct(tmp_path / "ct.nii.gz", tmp_path / "out", seed_lps=truth.seed_lps, truth=truth, figures=False)
    _targets(res.report, truth, res.tracking)
    assert res.report["partial"] is False


@pytest.mark.slow
@pytest.mark.parametrize("modality, resolution, orientation, seed", [
    ("MR", "medium", "coronal", 4), ("CT", "thick", "oblique", 5), ("MR", "fine", "axial", 6),
])
def test_reconstruct_real_shape_more(anatomy, tmp_path, modality, resolution, orientation, seed):
    """More shapes, modalities, resolutions and orientations, with the automatic seed."""
    from aortaiga.imaging.label_phantom import write_label_phantom_series
    from aortaiga.pipeline import reconstruct

    _, truth = write_label_phantom_series(tmp_path / "dicom", anatomy=anatomy, modality=modality,
                                          spacing=RESOLUTIONS[resolution], orientation=orientation, seed=seed)
    res = reconstruct(tmp_path / "dicom", tmp_path / "out", truth=truth, figures=False)
    _targets(res.report, truth, res.tracking)


def test_automatic_seed_when_the_field_reaches_far_below_the_aorta(anatomy):
    """A CT whose field reaches far below the aorta's end (shape 9: the aorta is in none of the
    lowest 45 % of the slices but three): the automatic seed looks higher and lands inside the
    descending aorta (before: 'no persistent bright round region')."""
    from aortaiga.imaging.reformat import to_axial
    from aortaiga.imaging.seed import find_descending_aorta_seed

    vol, truth = make_label_phantom(anatomy, modality="CT", spacing=RESOLUTIONS["medium"], seed=9)
    seed = find_descending_aorta_seed(to_axial(vol))
    assert truth.signed_distance(seed[None])[0] < -3.0
    _, s, _ = truth.closest(seed[None])
    assert s[0] > truth.anatomy.segment_ranges["descending"][0]
    assert np.linalg.norm(seed - truth.seed_lps) < 60.0
