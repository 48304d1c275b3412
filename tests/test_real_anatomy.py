"""The analytic phantom with the difficulties of real anatomy: the pulmonary trunk against the
ascending aorta at sub-voxel gaps, CT noise of real scans, seeds in the wrong tissue, and a
tracking that stops early (``--partial``)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from aortaiga import cli
from aortaiga.errors import SeedError
from aortaiga.imaging.formats import write_nifti
from aortaiga.imaging.phantom import LABELS, PhantomAnatomy, make_phantom
from aortaiga.imaging.track import track_aorta


def _wall_coverage(surface, truth, segment: str, tol: float = 1.5) -> float:
    """Fraction of the true wall of one segment (on the evaluated path) within ``tol`` mm of
    the NURBS surface."""
    from aortaiga.metrics import points_to_mesh_distance
    from aortaiga.metrics import grid_mesh as _grid_mesh
    from aortaiga.pipeline import sample_surface as _sample_surface

    a, b = truth.segment_ranges[segment]
    lo, hi = max(a, truth.path_range[0]), min(b, truth.path_range[1])
    pts, _, _ = truth.surface_points(1.0, (lo, hi))
    V, F = _grid_mesh(np.asarray(_sample_surface(surface).S))
    return float(np.mean(points_to_mesh_distance(pts, V, F) <= tol))


CASES = {
    # CT at the noise of real scans (sigma = 0.13 x 310 HU = 40 HU), the trunk pressed against the
    # ascending aorta at 0.3 mm over 3 cm, branches at published sizes and take-off angles,
    # calcified plaques in the wall
    "ct_noisy_contact": dict(modality="CT", noise=0.13, seed=5, anatomy=PhantomAnatomy(
        pa_gap_mm=0.3, pa_contact_mm=30.0, branch_anatomy="realistic", calcifications=8)),
    # MR, the trunk at 0.4 mm, another shape
    "mr_contact_shape": dict(modality="MR", seed=7, anatomy=PhantomAnatomy(pa_gap_mm=0.4, geometry_jitter_mm=3.0,
                                                                             radius_scale=1.1)),
}


@pytest.mark.parametrize("name", list(CASES))
def test_ascending_aorta_through_the_pulmonary_contact(tmp_path, name):
    from aortaiga.pipeline import reconstruct

    vol, truth = make_phantom(**CASES[name])
    write_nifti(vol, tmp_path / "v.nii.gz")
    res = reconstruct(tmp_path / "v.nii.gz", tmp_path / "out", truth=truth, figures=False)
    t = res.report["truth"]
    assert _wall_coverage(res.surface, truth, "ascending") >= 0.97, name
    assert t["centerline_inside_lumen"] == 1.0, name
    assert t["surface_median_mm"] <= 0.15 and t["surface_p95_mm"] <= 0.6, (name, t["surface_median_mm"], t["surface_p95_mm"])
    # the distal end does not wander: every centerline point within 2 mm of the true centerline
    assert t["centerline_max_mm"] <= 2.0, name


@pytest.fixture(scope="module")
def ct_phantom():
    return make_phantom(shape=(80, 110, 110), spacing=(3.0, 2.3, 2.3), modality="CT", noise=0.13, seed=3)


def test_bright_seed_in_noisy_ct_is_accepted(ct_phantom):
    vol, truth = ct_phantom
    res = track_aorta(vol, seed_lps=truth.seed_lps)
    assert len(res.records) > 20


@pytest.mark.parametrize("tissue, message", [
    ("lung", "not in a bright region"),
    ("body", "not in a bright"),
    ("bone", "bone|not in a bright"),
    ("heart_blood", "wider than|larger than an aorta|heart|chamber"),
])
def test_seed_in_the_wrong_tissue_is_named(ct_phantom, tissue, message):
    vol, truth = ct_phantom
    vox = np.argwhere(truth.labels == LABELS[tissue])
    # a voxel deep inside that tissue (the median voxel of its largest depth)
    from scipy import ndimage

    m = truth.labels == LABELS[tissue]
    depth = ndimage.distance_transform_edt(m)
    deep = np.argwhere(depth >= 0.8 * depth.max())
    with pytest.raises(SeedError, match=message):
        track_aorta(vol, seed_index=deep[len(deep) // 2] if len(deep) else vox[len(vox) // 2])


def test_early_stop_names_the_place_and_partial_writes_it(tmp_path, capsys):
    """The descending aorta blanked over 3 cm (as a dissection's thrombosed lumen or a metal
    artefact would): tracking cannot follow it; the error says where, --partial writes."""
    vol, truth = make_phantom(shape=(80, 110, 110), spacing=(3.0, 2.3, 2.3), modality="MR", seed=4)
    img = np.array(vol.array)
    s0 = truth.segment_ranges["descending"][0] + 60.0
    gone = (truth.labels == LABELS["aorta"])
    idx = np.argwhere(gone)
    _, s, _ = truth.closest(vol.index_to_lps(idx.astype(float)))
    cut = idx[(s > s0) & (s < s0 + 30.0)]
    img[tuple(cut.T)] = truth.intensities.soft_tissue
    write_nifti(vol.with_array(img), tmp_path / "v.nii.gz")
    seed = truth.aorta.point_at(s0 - 40.0)  # in the descending aorta above the gap
    args = ["reconstruct", str(tmp_path / "v.nii.gz"), "--seed", *map(str, seed), "--quiet"]
    assert cli.main([*args, "-o", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "s = " in err[0] and "LPS" in err[0] and "--partial" in err[0]
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())
    assert cli.main([*args, "-o", str(tmp_path / "out2"), "--partial"]) == 0
    report = json.loads((tmp_path / "out2" / "report.json").read_text())
    assert report["partial"] is True
    early = [st for st in report["tracking"]["stops"] if not st["natural"]]
    assert len(early) == 1 and early[0]["end"] == "distal"
