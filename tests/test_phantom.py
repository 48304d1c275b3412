"""The synthetic thoracic phantom: its truth is self-consistent and independent checks agree.

References used here are independent of the phantom's own code paths: brute-force
supersampling of voxel boxes (for the partial-volume model), the B-spline centerline sampled
100 times finer (for the distance), scipy.ndimage for connectivity and interpolation, and a
DICOM round trip through pydicom files read back by ``load_series``.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import ndimage

from aortaiga.errors import InputError
from aortaiga.imaging.phantom import (
    LABELS,
    SEGMENTS,
    PhantomAnatomy,
    box_fraction,
    make_phantom,
    phantom_orientation,
)


@pytest.fixture(scope="module")
def mr():
    return make_phantom(noise=0.0)


@pytest.fixture(scope="module")
def ct():
    return make_phantom(modality="CT", noise=0.0)


# ---------------------------------------------------------------------------------------------
# partial-volume model
# ---------------------------------------------------------------------------------------------
def _brute_box_fraction(d, n, edges, m=48):
    """Midpoint-rule fraction of the box {E u, u in [-1/2,1/2]^3} with n . x <= -d."""
    g = (np.arange(m) + 0.5) / m - 0.5
    u = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    x = u @ edges.T
    return float(np.mean(x @ n <= -d))


@settings(max_examples=40, deadline=None)
@given(
    theta=st.floats(0.0, np.pi),
    phi=st.floats(0.0, 2 * np.pi),
    d=st.floats(-2.0, 2.0),
    sx=st.floats(0.3, 3.0),
    sy=st.floats(0.3, 3.0),
    sz=st.floats(0.3, 3.0),
)
def test_box_fraction_matches_brute_force(theta, phi, d, sx, sy, sz):
    n = np.array([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)])
    edges = phantom_orientation("oblique") * np.array([sx, sy, sz])
    f = box_fraction(np.array([d]), n[None], edges)[0]
    ref = _brute_box_fraction(d, n, edges)
    # midpoint rule on 48^3 points: error <~ 1/48 per axis in the worst (axis-aligned) case
    assert abs(f - ref) < 0.025
    # symmetry and complement
    assert abs(box_fraction(np.array([-d]), n[None], edges)[0] - (1.0 - f)) < 1e-12


def test_box_fraction_axis_aligned_limits():
    edges = np.diag([1.0, 2.0, 3.0])
    n = np.array([[0.0, 0.0, 1.0]])
    # plane normal along z: linear in d across the 3 mm box
    for d in (-1.5, -0.75, 0.0, 0.6, 1.5):
        assert box_fraction(np.array([d]), n, edges)[0] == pytest.approx(np.clip(0.5 - d / 3.0, 0, 1), abs=1e-12)


# ---------------------------------------------------------------------------------------------
# anatomy and truth
# ---------------------------------------------------------------------------------------------
def test_signed_distance_against_fine_bspline(mr):
    _, truth = mr
    a = truth.aorta
    rng = np.random.default_rng(3)
    s = rng.uniform(5, a.length - 5, 300)
    c, t = a.point_at(s), a.tangent_at(s)
    # random radial directions, points 0.5..6 mm outside the wall
    v = rng.normal(size=(300, 3))
    v -= np.sum(v * t, axis=1, keepdims=True) * t
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    p = c + v * (a.radius_at(s) + rng.uniform(0.5, 6.0, 300))[:, None]
    d = truth.signed_distance(p)
    # independent reference: union-of-balls distance over a 100x finer sampling
    fs = np.linspace(0, a.length, 200001)
    fc, fr = a.point_at(fs), a.radius_at(fs)
    from scipy.spatial import cKDTree

    tree = cKDTree(fc)
    ref = np.empty(len(p))
    for i, q in enumerate(p):
        idx = tree.query_ball_point(q, 40.0)
        ref[i] = np.min(np.linalg.norm(fc[idx] - q, axis=1) - fr[idx])
    assert np.max(np.abs(d - ref)) < 2e-3


def test_surface_points_lie_on_the_wall(mr):
    _, truth = mr
    pts, nrm, s = truth.surface_points(step_mm=2.0)
    d = truth.signed_distance(pts)
    assert np.max(np.abs(d)) < 2e-3
    assert np.all(truth.in_path(s))
    # normals point outward: a step along them increases the distance by the step
    d2 = truth.signed_distance(pts + 0.5 * nrm)
    assert np.allclose(d2, d + 0.5, atol=5e-3)


def test_diameters_and_segments(mr):
    _, truth = mr
    a = truth.aorta
    asc0, asc1 = truth.segment_ranges["ascending"]
    arch0, arch1 = truth.segment_ranges["arch"]
    assert asc1 == arch0 and arch1 == truth.segment_ranges["descending"][0]
    mid_asc = 0.5 * (truth.path_range[0] + asc1)
    assert 29.0 <= a.diameter_at(mid_asc) <= 31.0
    assert 23.5 <= a.diameter_at(arch1) <= 24.5
    # at the diaphragm ~21 mm
    s_dia = a.arclength[np.flatnonzero((a.points[:, 2] <= truth.diaphragm_z) & (a.segment == 2))[0]]
    assert 20.5 <= a.diameter_at(s_dia) <= 21.5
    # tapering along the descending aorta
    ds = np.linspace(arch1, s_dia, 50)
    assert np.all(np.diff(a.diameter_at(ds)) <= 1e-9)
    # segment order along the centerline
    assert list(np.unique(a.segment)) == [0, 1, 2]
    assert np.all(np.diff(a.segment) >= 0)
    assert SEGMENTS == ("ascending", "arch", "descending")
    # the arch is the highest part and the descending aorta is left-posterior of the ascending
    z = a.points[:, 2]
    assert a.segment[np.argmax(z)] == 1
    asc_c = a.point_at(mid_asc)
    desc_c = a.point_at(arch1 + 60.0)
    assert desc_c[0] > asc_c[0] + 20 and desc_c[1] > asc_c[1] + 40


def test_measured_cross_section_on_axial_slices(mr):
    """Fraction-weighted area on axial slices of the (vertical) descending aorta equals the
    analytic area of the oblique cut of the canal surface."""
    vol, truth = mr
    a = truth.aorta
    px = vol.spacing[1] * vol.spacing[2]
    checked = 0
    for k in range(5, vol.shape[0] - 5, 10):
        z = vol.index_to_lps([k, 0, 0])[2]
        # descending centerline crossing at that z
        m = (a.segment == 2) & (np.abs(a.points[:, 2] - z) < 0.2) & (a.points[:, 2] > truth.diaphragm_z)
        if not np.any(m):
            continue
        i = np.flatnonzero(m)[0]
        s, t = a.arclength[i], a.tangent[i]
        if not truth.in_path(s) or abs(t[2]) < 0.95:
            continue
        sl = truth.aorta_fraction[k]
        lab = ndimage.label(sl > 0)[0]
        ij = np.round(vol.lps_to_index(a.points[i])[1:]).astype(int)
        comp = lab == lab[tuple(ij)]
        area = float(sl[comp].sum()) * px
        r = a.diameter_at(s) / 2
        expected = np.pi * r**2 / abs(t[2])  # oblique cut of a cylinder: ellipse area
        assert area == pytest.approx(expected, rel=0.01)
        checked += 1
    assert checked >= 5


def test_fraction_against_supersampling(mr):
    """The box model's aortic occupancy vs brute-force supersampling of the exact distance."""
    vol, truth = mr
    f = truth.aorta_fraction
    edge = np.argwhere((f > 0.05) & (f < 0.95) & (truth.labels != LABELS["heart_blood"]))
    rng = np.random.default_rng(0)
    pick = edge[rng.choice(len(edge), 150, replace=False)]
    m = 8
    g = (np.arange(m) + 0.5) / m - 0.5
    sub = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    pts = (pick[:, None, :] + sub[None]).reshape(-1, 3)
    lps = vol.index_to_lps(pts)
    inside = (truth.signed_distance(lps) < 0) & (truth.heart_distance(lps) >= 0)
    occ = inside.reshape(len(pick), -1).mean(axis=1)
    model = f[tuple(pick.T)]
    err = np.abs(model - occ)
    # 8^3 midpoint samples: quantization up to ~1/16 across a plane, ~0.004 typical; the
    # largest model errors are where the aorta meets the heart (product rule there)
    assert np.mean(err) < 0.01
    assert np.max(err) < 0.08


def test_image_equals_fraction_model_in_noise_free_mr(mr):
    vol, truth = mr
    iv = truth.intensities
    f = truth.aorta_fraction
    m = (f > 0.02) & (f < 0.98)
    pred = iv.soft_tissue + (iv.blood - iv.soft_tissue) * f[m]
    # away from other structures the voxel value is exactly the two-tissue mix
    err = np.abs(vol.array[m] - pred)
    assert np.percentile(err, 90) < 1e-3
    # the 50% iso level of the image reproduces the true mask at voxel centres
    thr = 0.5 * (iv.blood + iv.soft_tissue)
    near = ndimage.binary_dilation(truth.aorta_mask, iterations=2) & np.isin(
        truth.labels, [LABELS["aorta"], LABELS["vessel_wall"], LABELS["body"]]
    )
    bright = vol.array > thr
    disagree = np.count_nonzero(bright[near] != truth.aorta_mask[near])
    assert disagree < 0.01 * truth.aorta_mask.sum()


def test_pulmonary_trunk_touches_ascending_aorta_by_partial_volume(mr):
    vol, truth = mr
    a = truth.aorta
    pt = truth.pulmonary["pulmonary_trunk"]
    out = truth.heart_distance(pt.points) > 0
    d, s, foot = a.query(pt.points[out])
    g = d - pt.radius[out]
    k = int(np.argmin(g))
    assert g[k] == pytest.approx(truth.pa_gap_mm, abs=1e-3)  # disjoint lumina...
    assert truth.pa_gap_mm < vol.spacing.min()  # ...closer than a voxel
    assert a.segment_at(s[k]) == 0 and truth.in_path(s[k])  # along the ascending aorta
    # ... so that the image does not resolve the gap: the intensity along the line joining
    # the two centerlines never falls to the tissue level
    c_ao, c_pt = foot[k], pt.points[out][k]
    line = c_ao + np.linspace(0, 1, 400)[:, None] * (c_pt - c_ao)
    vals = ndimage.map_coordinates(vol.array.astype(np.float64), vol.lps_to_index(line).T, order=1)
    iv = truth.intensities
    assert (vals.min() - iv.soft_tissue) / (iv.blood - iv.soft_tissue) > 0.5
    # and the label map has no voxel that is both
    assert np.all(a.signed_distance(pt.points[out]) > pt.radius[out])


def test_branches_leave_the_top_of_the_arch(mr):
    vol, truth = mr
    a = truth.aorta
    top = a.points[:, 2].max()
    arch = truth.segment_ranges["arch"]
    for name in ("brachiocephalic", "left_common_carotid", "left_subclavian"):
        b = truth.branches[name]
        d0, s0, _ = truth.closest(b.points[:1])
        assert d0[0] < -b.radius[0]  # starts inside the aorta...
        assert arch[0] <= s0[0] <= arch[1]  # ...at the arch
        assert b.points[-1, 2] > top + 60  # and runs up to the neck
        # leaves the aortic wall upwards
        out = a.signed_distance(b.points) > 0
        first_out = np.flatnonzero(out)[0]
        assert b.tangent[first_out, 2] > 0.8
    # labelled branch voxels exist above the arch, connected to the aorta
    lab = truth.labels
    both = np.isin(lab, [LABELS["aorta"], LABELS["branch"]])
    comps = ndimage.label(both)[0]
    br = lab == LABELS["branch"]
    aorta_comp = np.unique(comps[truth.path_mask])
    assert len(aorta_comp) == 1
    assert np.count_nonzero(br & (comps == aorta_comp[0])) > 100
    # ordering from right to left: brachiocephalic, carotid, subclavian
    xs = [truth.branches[n].points[0, 0] for n in ("brachiocephalic", "left_common_carotid", "left_subclavian")]
    assert xs[0] < xs[1] < xs[2]


def test_path_seed_and_labels(mr):
    vol, truth = mr
    a = truth.aorta
    s0, s1 = truth.path_range
    # path starts where the ascending section clears the heart and ends in the descending aorta
    assert a.segment_at(s0) == 0 and a.segment_at(s1) == 2
    assert truth.heart_distance(a.point_at(s0)[None])[0] >= a.radius_at(s0) - 1e-6
    assert truth.heart_distance(a.point_at(s0 - 1.0)[None])[0] < a.radius_at(s0 - 1.0)
    # seed inside the descending aorta on a low slice
    d, s, seg = truth.closest(truth.seed_lps[None])
    assert d[0] < -0.9 * a.radius_at(s[0]) and seg[0] == 2
    assert np.allclose(vol.index_to_lps(truth.seed_index), truth.seed_lps)
    assert truth.seed_index[0] < 0.3 * vol.shape[0]
    assert abs(truth.seed_index[0] - round(truth.seed_index[0])) < 1e-9  # on an axial slice
    k = tuple(np.round(truth.seed_index).astype(int))
    assert truth.labels[k] == LABELS["aorta"]
    # masks consistent with labels and the path
    assert np.array_equal(truth.aorta_mask, truth.labels == LABELS["aorta"])
    assert np.all(truth.aorta_mask[truth.path_mask])
    assert truth.path_mask.sum() > 0.8 * truth.aorta_mask.sum()
    # nothing of the aorta mask inside the heart blood pool
    idx = np.argwhere(truth.aorta_mask)
    assert np.all(truth.heart_distance(vol.index_to_lps(idx)) >= 0)


def test_modalities_intensity_order(mr, ct):
    vmr, tmr = mr
    vct, tct = ct
    assert np.array_equal(tmr.labels, tct.labels)
    bone = tct.labels == LABELS["bone"]
    aorta_core = ndimage.binary_erosion(tct.aorta_mask, iterations=2)
    assert np.median(vct.array[bone]) > np.median(vct.array[aorta_core]) + 200  # CT: bone > blood
    assert np.median(vmr.array[bone]) < np.median(vmr.array[tmr.labels == LABELS["body"]])  # MR: dark
    lung = tct.labels == LABELS["lung"]
    assert np.median(vct.array[lung]) < -700 and np.median(vmr.array[lung]) < 50


def test_noise_models():
    small = dict(shape=(40, 80, 100), spacing=(6.0, 4.0, 4.0))  # coarse: noise statistics only
    v0, t = make_phantom(noise=0.0, modality="CT", **small)
    v1, t1 = make_phantom(noise=0.05, modality="CT", seed=5, **small)
    deep = ndimage.binary_erosion(t.labels == LABELS["body"], iterations=2)
    diff = (v1.array - v0.array)[deep]
    assert diff.size > 5000
    assert np.std(diff) == pytest.approx(t1.noise_sigma, rel=0.04)
    assert abs(np.mean(diff)) < 0.05 * t1.noise_sigma
    # MR magnitude noise in air: Rayleigh with mean sigma sqrt(pi/2)
    vm, tm = make_phantom(noise=0.05, modality="MR", seed=5, **small)
    air = ndimage.binary_erosion(tm.labels == LABELS["air"], iterations=2)
    assert air.sum() > 5000
    assert np.mean(vm.array[air]) == pytest.approx(tm.noise_sigma * np.sqrt(np.pi / 2), rel=0.04)
    # reproducible with a seed, different with another
    assert np.array_equal(make_phantom(noise=0.05, modality="CT", seed=5, **small)[0].array, v1.array)
    assert not np.array_equal(make_phantom(noise=0.05, modality="CT", seed=6, **small)[0].array, v1.array)


@pytest.mark.parametrize(
    "orientation,shape,spacing",
    [
        ("coronal", (128, 150, 160), (1.9, 1.7, 1.6)),
        ("sagittal", (120, 150, 128), (2.0, 1.7, 2.0)),
        ("oblique", (110, 150, 150), (2.2, 1.7, 1.7)),
    ],
)
def test_same_anatomy_in_any_orientation(mr, orientation, shape, spacing):
    vol_a, tr_a = mr
    vol_b, tr_b = make_phantom(shape, spacing, orientation=orientation, noise=0.0)
    # identical truth geometry in LPS
    assert np.array_equal(tr_a.aorta.points, tr_b.aorta.points)
    # fraction-weighted volume and centroid of the aorta in the same LPS slab agree
    zlo, zhi = -100.0, 20.0

    def stats(vol, tr):
        idx = np.argwhere(tr.aorta_fraction > 0)
        p = vol.index_to_lps(idx)
        w = tr.aorta_fraction[tuple(idx.T)].astype(np.float64)
        m = (p[:, 2] > zlo) & (p[:, 2] < zhi)
        vox = abs(np.linalg.det(vol.affine[:3, :3]))
        return w[m].sum() * vox, (w[m, None] * p[m]).sum(0) / w[m].sum()

    va, ca = stats(vol_a, tr_a)
    vb, cb = stats(vol_b, tr_b)
    assert vb == pytest.approx(va, rel=0.02)
    assert np.linalg.norm(ca - cb) < 0.3
    # the same label at the same LPS point (deep inside structures)
    rng = np.random.default_rng(1)
    idx = np.argwhere(tr_b.aorta_mask)
    pick = idx[rng.choice(len(idx), 200, replace=False)]
    p = vol_b.index_to_lps(pick)
    inner = (tr_a.signed_distance(p) < -3.0) & (tr_a.heart_distance(p) > 3.0)
    ia = np.round(vol_a.lps_to_index(p[inner])).astype(int)
    ok = np.all((ia >= 0) & (ia < np.asarray(vol_a.shape)), axis=1)
    assert np.all(tr_a.labels[tuple(ia[ok].T)] == LABELS["aorta"])


def test_geometry_variation_keeps_invariants(mr):
    vol, tr = make_phantom(noise=0.0, seed=11, anatomy=PhantomAnatomy(radius_scale=0.85, geometry_jitter_mm=3.0))
    a = tr.aorta
    ref = mr[1].aorta
    assert not np.allclose(a.points[:100], ref.points[:100])
    assert a.diameter_at(0.5 * (tr.path_range[0] + tr.segment_ranges["ascending"][1])) == pytest.approx(30 * 0.85, abs=1.0)
    pt = tr.pulmonary["pulmonary_trunk"]
    out = tr.heart_distance(pt.points) > 0
    g = a.query(pt.points[out])[0] - pt.radius[out]
    assert g.min() == pytest.approx(tr.pa_gap_mm, abs=1e-3)
    assert tr.path_mask.sum() > 0


def test_block_culling_changes_nothing(monkeypatch):
    """Rendering with culling blocks equals rendering every voxel (the Lipschitz bounds hold)."""
    import aortaiga.imaging.phantom as ph

    kw = dict(shape=(48, 72, 72), spacing=(5.0, 3.6, 3.6), orientation="oblique", modality="CT", noise=0.0)
    v1, t1 = ph.make_phantom(**kw)
    monkeypatch.setattr(ph, "_CULL_MM", 0.0)
    v0, t0 = ph.make_phantom(**kw)
    assert np.array_equal(t1.labels, t0.labels)
    assert np.max(np.abs(v1.array - v0.array)) < 1e-3
    assert np.max(np.abs(t1.aorta_fraction - t0.aorta_fraction)) < 1e-6


def test_bad_input():
    with pytest.raises(InputError, match="modality"):
        make_phantom(modality="PET")
    with pytest.raises(InputError, match="shape"):
        make_phantom(shape=(4, 100, 100))
    with pytest.raises(InputError, match="spacing"):
        make_phantom(spacing=(1.0, -1.0, 1.0))
    with pytest.raises(InputError, match="orientation"):
        make_phantom(orientation="diagonal")
    with pytest.raises(InputError, match="orthonormal"):
        make_phantom(orientation=np.ones((3, 3)))
    with pytest.raises(InputError, match="field of view"):
        make_phantom(shape=(16, 16, 16), anatomy=PhantomAnatomy(centre_lps=(400.0, 400.0, 400.0)))
    with pytest.raises(InputError, match="radius_scale"):
        make_phantom(anatomy=PhantomAnatomy(radius_scale=3.0))
    with pytest.raises(InputError, match="noise"):
        make_phantom(noise=-0.1)
    with pytest.raises(InputError, match="pa_gap_mm must be a number"):
        PhantomAnatomy(pa_gap_mm="close")
    with pytest.raises(InputError, match="PhantomAnatomy"):
        make_phantom(anatomy={"radius_scale": 1.2})


# ---------------------------------------------------------------------------------------------
# DICOM round trip
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("orientation,modality", [("coronal", "MR"), ("axial", "CT")])
def test_dicom_round_trip(tmp_path, orientation, modality):
    pytest.importorskip("aortaiga.imaging.dicom_write")
    from aortaiga.imaging import load_series
    from aortaiga.imaging.phantom import write_phantom_series

    shape = (40, 96, 80) if orientation == "coronal" else (48, 96, 96)
    spacing = (3.0, 1.5, 1.4) if orientation == "coronal" else (2.5, 1.3, 1.3)
    paths, truth = write_phantom_series(
        tmp_path / "series", shape=shape, spacing=spacing, orientation=orientation, modality=modality, seed=2,
    )
    assert len(paths) == shape[0]
    # shuffled names: the name order is not the slice order
    names = [p.name for p in paths]
    assert names != sorted(names)
    vol = load_series(tmp_path / "series")
    assert vol.modality == modality
    assert vol.shape == truth.shape
    assert np.allclose(vol.affine, truth.affine, atol=1e-4)
    ref, _ = make_phantom(shape=shape, spacing=spacing, orientation=orientation, modality=modality, seed=2)
    tol = 1.0 if modality == "CT" else 0.05 * truth.intensities.blood / 1000 + 0.05
    assert np.max(np.abs(vol.array.astype(np.float64) - ref.array)) <= tol
