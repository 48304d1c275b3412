"""Tracking the aorta from one seed: the project's phantom (MR, CT, coronal + anisotropic
spacing) against its analytic truth, the real VMTK MRA against its reference surface, and bad
input. Targets are issue 4's."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from aortaiga.errors import SeedError, TrackingError
from aortaiga.imaging.phantom import LABELS, make_phantom
from aortaiga.imaging.surface import lumen_surface
from aortaiga.imaging.track import TrackingResult, track_aorta
from aortaiga.imaging.volume import Volume

CASES = {
    "mr_axial": dict(),
    "ct_axial": dict(modality="CT", seed=1),
    # coronal acquisition, anisotropic voxels (1.6 x 2.0 x 1.2 mm), another noise seed
    "mr_coronal": dict(orientation="coronal", shape=(160, 120, 200), spacing=(1.6, 2.0, 1.2), seed=2),
}


# Each case renders a phantom (~10-20 s): the MR axial case always runs, the others are slow.
@pytest.fixture(scope="module", params=[
    pytest.param(name, marks=() if name == "mr_axial" else pytest.mark.slow) for name in CASES
])
def tracked(request):
    vol, truth = make_phantom(**CASES[request.param])
    res = track_aorta(vol, seed_lps=truth.seed_lps)
    return request.param, vol, truth, res


def _on_path(vol, truth, mask):
    """``mask`` restricted to voxels whose closest aortic arclength lies on the evaluated path."""
    idx = np.argwhere(mask)
    _, s, _ = truth.closest(vol.index_to_lps(idx.astype(np.float64)))
    out = np.zeros(mask.shape, bool)
    out[tuple(idx[truth.in_path(s)].T)] = True
    return out


def test_result_contract(tracked):
    name, vol, truth, res = tracked
    assert isinstance(res, TrackingResult)
    assert res.mask.shape == vol.shape and res.mask.dtype == bool
    assert res.path_lps.shape == (len(res.records), 3)
    assert np.allclose(res.path_lps, [r.centroid_lps for r in res.records])
    assert [r.index for r in res.records] == list(range(len(res.records)))
    # ordered root -> arch -> distal: segments appear in that order, each at least once
    segs = [r.segment for r in res.records]
    first = [segs.index(k) for k in ("ascending", "arch", "descending")]
    last = [len(segs) - 1 - segs[::-1].index(k) for k in ("ascending", "arch", "descending")]
    assert first == sorted(first) and last[0] < first[1] and last[1] < first[2]
    # ascending root is anterior (-y) of the distal descending end; the arch is on top
    assert res.path_lps[0, 1] < res.path_lps[-1, 1]
    arch_z = [r.centroid_lps[2] for r in res.records if r.segment == "arch"]
    assert min(arch_z) > max(res.path_lps[0, 2], res.path_lps[-1, 2])
    assert res.arch_slice is not None and 0 < res.arch_slice < res.volume.shape[0]
    assert res.convergence.shape == res.convergence_slices.shape and res.convergence[0] == 0
    # lumen level between the tissue and blood values of the phantom
    iv = truth.intensities
    assert iv.soft_tissue < res.lumen_level < iv.blood
    # units: areas and diameters in mm agree with the truth radii (~10-16 mm)
    d_eq = 2 * res.radius_mm
    assert 18 < np.median(d_eq) < 34
    for r in res.records:
        assert np.isclose(np.linalg.norm(r.normal_lps), 1.0)
        assert r.d_min_mm <= r.d_max_mm


def test_dice_and_no_leak(tracked):
    name, vol, truth, res = tracked
    mask = _on_path(vol, truth, res.mask)
    t = truth.path_mask
    dice = 2 * np.sum(mask & t) / (mask.sum() + t.sum())
    assert dice >= 0.98, (name, dice)
    # Nothing of the heart, pulmonary arteries or branches beyond the partial-volume layer: every
    # mask voxel centred in one of them lies within one voxel diagonal of the aortic wall.
    labels = truth.labels
    for other in ("heart_blood", "pulmonary_artery", "branch", "lung", "bone", "myocardium"):
        idx = np.argwhere(res.mask & (labels == LABELS[other]))
        if len(idx):
            sd = truth.signed_distance(vol.index_to_lps(idx.astype(np.float64)))
            assert np.all(sd <= np.linalg.norm(vol.spacing)), (name, other, len(idx), float(sd.max()))
    # in volume terms: at most 0.5 % of the mask in other labels at all
    others = res.mask & ~np.isin(labels, [LABELS["aorta"], LABELS["vessel_wall"]])
    assert others.sum() <= 0.005 * res.mask.sum(), (name, int(others.sum()))


def test_centerline_and_coverage(tracked):
    name, vol, truth, res = tracked
    _, s, _ = truth.closest(res.path_lps)
    on = truth.in_path(s)
    dist, _ = cKDTree(truth.aorta.points).query(res.path_lps[on])
    assert np.mean(dist) <= 0.2, (name, np.mean(dist))
    assert np.percentile(dist, 90) <= 0.35, (name, np.percentile(dist, 90))
    # the whole ascending-arch-descending path from one seed: both ends of the evaluated path
    # are reached (within 1.5 radii at the heart end, 1 radius at the field's end)
    r0 = truth.aorta.radius_at(truth.path_range[0])
    assert s.min() <= truth.path_range[0] + 1.5 * r0, (name, s.min(), truth.path_range)
    assert s.max() >= truth.path_range[1] - truth.aorta.radius_at(truth.path_range[1]), (name, s.max())
    # equivalent radii follow the truth (sub-pixel, partial-volume weighted areas)
    err = res.radius_mm[on] - truth.aorta.radius_at(s[on])
    assert np.median(np.abs(err)) <= 0.15, (name, np.median(np.abs(err)))


def test_surface_distance(tracked):
    name, vol, truth, res = tracked
    verts, faces = lumen_surface(vol, res.mask, level=res.lumen_level)
    d, s, _ = truth.closest(verts)
    on = truth.in_path(s)
    assert on.sum() > 0.8 * len(verts)
    assert np.mean(np.abs(d[on])) <= 0.15, (name, np.mean(np.abs(d[on])))


# --------------------------------------------------------------------------------------------
# bad input
# --------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def small_phantom():
    return make_phantom(shape=(60, 80, 80), spacing=(4.0, 3.2, 3.2), noise=0.05, seed=3)


def test_seed_outside_volume(small_phantom):
    vol, truth = small_phantom
    with pytest.raises(SeedError, match="outside the volume"):
        track_aorta(vol, seed_lps=truth.seed_lps + np.array([0.0, 0.0, 1e4]))


def test_seed_outside_body_or_dark(small_phantom):
    vol, truth = small_phantom
    corner = vol.index_to_lps([vol.shape[0] // 2, 1, 1])  # air outside the body
    with pytest.raises(SeedError):
        track_aorta(vol, seed_lps=corner)
    lung = np.argwhere(truth.labels == LABELS["lung"])
    with pytest.raises(SeedError, match="not in a bright region"):
        track_aorta(vol, seed_index=lung[len(lung) // 2])


def test_seed_arguments(small_phantom):
    vol, truth = small_phantom
    with pytest.raises(SeedError):
        track_aorta(vol)
    with pytest.raises(SeedError):
        track_aorta(vol, seed_lps=truth.seed_lps, seed_index=truth.seed_index)
    with pytest.raises(SeedError):
        track_aorta(vol, seed_lps=[np.nan, 0, 0])


def test_options(small_phantom):
    from aortaiga.errors import InputError
    from aortaiga.imaging import TrackOptions

    vol, truth = small_phantom
    for bad in (dict(max_radius_mm=0.0), dict(max_radius_mm=float("nan")), dict(max_radius_mm="25"),
                dict(smoothing_mm=-1.0), dict(smoothing_mm=True)):
        with pytest.raises(InputError):
            TrackOptions(**bad)
    with pytest.raises(InputError, match="TrackOptions"):
        track_aorta(vol, seed_lps=truth.seed_lps, options={"max_radius_mm": 25.0})
    # the defaults spelled out track exactly as no options
    a = track_aorta(vol, seed_lps=truth.seed_lps)
    b = track_aorta(vol, seed_lps=truth.seed_lps, options=TrackOptions(max_radius_mm=25.0, smoothing_mm=None))
    np.testing.assert_array_equal(a.path_lps, b.path_lps)
    np.testing.assert_array_equal(a.mask, b.mask)


def test_volume_too_small():
    vol = Volume(np.ones((3, 40, 40), np.float32), np.eye(4))
    with pytest.raises(TrackingError, match="too small"):
        track_aorta(vol, seed_index=(1, 20, 20))


def test_progress_callback_and_slice_range(small_phantom):
    vol, truth = small_phantom
    seen = []
    k_seed = int(round(truth.seed_index[0]))
    res = track_aorta(vol, seed_lps=truth.seed_lps, last_slice=k_seed + 10,
                      progress=lambda step, c: seen.append(np.asarray(c)))
    assert seen and all(c.shape == (3,) for c in seen)
    k = np.array([r.slice_index for r in res.records])
    assert k.max() <= k_seed + 10.5


# --------------------------------------------------------------------------------------------
# real data: the VMTK abdominal MRA (coronal, header axes not LPS-aligned to the body)
# --------------------------------------------------------------------------------------------
def _read_vtp(path):
    vtk = pytest.importorskip("vtk")
    from vtk.util.numpy_support import vtk_to_numpy

    reader = vtk.vtkXMLPolyDataReader()
    reader.SetFileName(str(path))
    reader.Update()
    return reader.GetOutput(), vtk_to_numpy


def test_vmtk_mra_surface_distance(shared_data):
    from aortaiga.imaging.formats import load_volume

    folder = shared_data / "vmtk-aorta-mra"
    vol = load_volume(folder / "aorta.mha")
    ras_to_lps = np.array([-1.0, -1.0, 1.0])
    cl, to_np = _read_vtp(folder / "aorta-centerline.vtp")
    pts = to_np(cl.GetPoints().GetData()).astype(np.float64) * ras_to_lps
    conn = to_np(cl.GetLines().GetConnectivityArray())
    seed = pts[conn[20]]  # on the aortic part of the reference centerline (radius ~7 mm)
    res = track_aorta(vol, seed_lps=seed)
    verts, faces = lumen_surface(vol, res.mask, level=res.lumen_level)
    ref, _ = _read_vtp(folder / "aorta-surface.vtp")
    rp = to_np(ref.GetPoints().GetData()).astype(np.float64) * ras_to_lps
    tri = to_np(ref.GetPolys().GetConnectivityArray()).reshape(-1, 3)
    # distance of our vertices to the reference triangles (dense samples of each triangle)
    bary = np.array([(a, b, 1 - a - b) for a in np.linspace(0, 1, 7) for b in np.linspace(0, 1, 7) if a + b <= 1])
    samples = np.einsum("kj,fjc->fkc", bary, rp[tri]).reshape(-1, 3)
    d, _ = cKDTree(samples).query(verts)
    # compare where the reference exists, away from our two end caps
    lo, hi = rp.min(axis=0), rp.max(axis=0)
    inside = np.all((verts >= lo + 1.0) & (verts <= hi - 1.0), axis=1)
    for rec in (res.records[0], res.records[-1]):
        inside &= np.abs((verts - rec.centroid_lps) @ rec.normal_lps) > 1.0
    assert inside.sum() > 1000
    mean = float(d[inside].mean())
    print(f"VMTK MRA: mean distance of our lumen surface to the reference {mean:.3f} mm "
          f"({inside.sum()} vertices), median {np.median(d[inside]):.3f}")
    assert mean <= 0.5
    # tracked down to the bifurcation: the distal end is where the reference splits in two
    assert res.stop_reasons[0] in ("lost", "split", "size jump") or res.stop_reasons[1] in ("lost", "split", "size jump")


def test_reference_algorithm_is_beaten(tracked):
    """The thesis's axial algorithm on the same phantom: its descending pass, K and symmetry
    seed work, but its arch/ascending masks leak into the heart and neighbours (the failure the
    thesis admits) -- the oblique tracker's Dice and leak counts are better."""
    name, vol, truth, res = tracked
    if name != "mr_axial":
        pytest.skip("one modality is enough for the comparison")
    from aortaiga.imaging.track import track_aorta_reference

    ref = track_aorta_reference(vol, seed_lps=truth.seed_lps)
    assert isinstance(ref, TrackingResult) and ref.arch_slice is not None
    assert {r.segment for r in ref.records} >= {"descending"}
    t = truth.path_mask

    def dice(m):
        m = _on_path(vol, truth, m)
        return 2 * np.sum(m & t) / (m.sum() + t.sum())

    def leak(m):
        return int(np.sum(m & np.isin(truth.labels, [LABELS["heart_blood"], LABELS["pulmonary_artery"], LABELS["branch"]])))

    print(f"reference: Dice {dice(ref.mask):.3f}, leak {leak(ref.mask)} voxels; "
          f"oblique: Dice {dice(res.mask):.3f}, leak {leak(res.mask)} voxels")
    assert dice(res.mask) > dice(ref.mask)
    assert leak(res.mask) < leak(ref.mask)


@pytest.mark.slow
def test_given_axial_stack_of_an_oblique_series():
    """``axial=`` (the caller's ``to_axial``) is accepted for an oblique series, whose axial
    stack is resampled to another shape, and gives the same result as reformatting inside;
    ``mask_axial`` is the mask on that stack, a non-axial ``axial=`` is refused."""
    from aortaiga.errors import InputError
    from aortaiga.imaging.reformat import to_axial

    vol, truth = make_phantom(orientation="oblique", modality="MR", seed=3)
    ax = to_axial(vol)
    assert ax.shape != vol.shape
    inside = track_aorta(vol, seed_lps=truth.seed_lps)
    given = track_aorta(vol, seed_lps=truth.seed_lps, axial=ax)
    assert given.mask_axial.shape == ax.shape and given.mask.shape == vol.shape
    np.testing.assert_array_equal(given.mask, inside.mask)
    np.testing.assert_array_equal(given.mask_axial, inside.mask_axial)
    np.testing.assert_allclose(given.path_lps, inside.path_lps, rtol=0, atol=1e-12)
    with pytest.raises(InputError, match="axial stack"):
        track_aorta(vol, seed_lps=truth.seed_lps, axial=vol)
