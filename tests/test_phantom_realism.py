"""The phantom's real-anatomy options: each changes only what it should.

* ``pa_contact_mm``: the pulmonary trunk runs at ``pa_gap_mm`` from the ascending aorta over
  the requested length (checked against the aorta's exact distance), nowhere closer.
* ``branch_anatomy="realistic"``: ostial diameters and take-off angles as published (angles
  measured independently on a cubic spline of the aortic centerline).
* ``calcifications``: the lumen (fraction, mask) is bit-identical; plaques touch the lumen
  from outside; the image changes only around them, by their box-model occupancy
  (checked against brute-force supersampling), brighter in CT and darker in MR.
* ``dissection``: the lumen is bit-identical; labels split it into true lumen, false lumen
  and flap as ``truth.true_lumen``/``lumen_part`` say; false lumen darker than the true one by
  the factor, flap darker than both; the flap's box-model partial volume against supersampling.

Grids are small (60 x 80 x 80 at 4 x 3.2 x 3.2 mm, or 0.8 mm crops) so the default run stays
fast; the defaults are also checked bit-for-bit against the phantom module before these
options (from git history, where available).
"""

from __future__ import annotations

import math
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage
from scipy.interpolate import CubicSpline

from aortaiga.errors import InputError
from aortaiga.imaging import phantom as ph
from aortaiga.imaging.phantom import LABELS, LUMEN_LABELS, LUMEN_PARTS, PhantomAnatomy, make_phantom

SMALL = dict(shape=(60, 80, 80), spacing=(4.0, 3.2, 3.2), noise=0.0)
REPO = Path(__file__).resolve().parents[1]
BEFORE = "6230c63"  # the last commit before these options


@pytest.fixture(scope="module")
def base_ct():
    return make_phantom(modality="CT", **SMALL)


@pytest.fixture(scope="module")
def base_mr():
    return make_phantom(modality="MR", **SMALL)


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


_ACQUISITION = ("shape", "spacing", "orientation", "modality", "noise", "seed")


def _make(kw, **anatomy):
    """make_phantom with the flat keywords of the module before PhantomAnatomy (``kw``) plus
    more anatomy fields."""
    acq = {k: v for k, v in kw.items() if k in _ACQUISITION}
    anatomy.update({k: v for k, v in kw.items() if k not in _ACQUISITION})
    return make_phantom(**acq, anatomy=PhantomAnatomy(**anatomy))


# ---------------------------------------------------------------------------------------------
# defaults unchanged
# ---------------------------------------------------------------------------------------------
def _module_before():
    try:
        src = subprocess.run(
            ["git", "-C", str(REPO), "show", f"{BEFORE}:src/aortaiga/imaging/phantom.py"],
            capture_output=True, text=True, check=True, timeout=30,
        ).stdout
    except Exception:  # no git, a shallow clone, or a source distribution
        return None
    name = "aortaiga.imaging._phantom_before"
    mod = types.ModuleType(name)
    mod.__package__ = "aortaiga.imaging"
    mod.__file__ = "<phantom before the realism options>"
    sys.modules[name] = mod
    try:
        exec(compile(src, mod.__file__, "exec"), mod.__dict__)
    finally:
        sys.modules.pop(name, None)
    return mod


@pytest.mark.parametrize(
    "kw",
    [
        dict(modality="CT", noise=0.05, seed=3, shape=(40, 56, 56), spacing=(6.0, 4.6, 4.6)),
        dict(modality="MR", noise=0.05, seed=1, shape=(40, 56, 56), spacing=(6.0, 4.6, 4.6), orientation="oblique",
             geometry_jitter_mm=2.0),
    ],
)
def test_defaults_are_bit_identical_to_before(kw):
    old = _module_before()
    if old is None:
        pytest.skip(f"commit {BEFORE} not available")
    v0, t0 = old.make_phantom(**kw)
    v1, t1 = _make(kw)
    assert np.array_equal(v0.array, v1.array)
    assert np.array_equal(t0.labels, t1.labels)
    assert np.array_equal(t0.aorta_fraction, t1.aorta_fraction)
    assert np.array_equal(t0.path_mask, t1.path_mask)
    for name in t0.pulmonary:
        assert np.array_equal(t0.pulmonary[name].points, t1.pulmonary[name].points)
    # the new options at their defaults, spelled out, change nothing either
    v2, _ = _make(kw, pa_contact_mm=None, branch_anatomy="default", calcifications=0, dissection=False)
    assert np.array_equal(v2.array, v1.array)
    assert t1.pa_contact_range is None and t1.calcifications == () and t1.flap_range is None


@pytest.mark.slow
@pytest.mark.parametrize("kw", [dict(), dict(modality="CT", seed=7), dict(orientation="coronal", shape=(128, 150, 160),
                                                                          spacing=(1.9, 1.7, 1.6), seed=2)])
def test_default_size_images_are_bit_identical_to_before(kw):
    old = _module_before()
    if old is None:
        pytest.skip(f"commit {BEFORE} not available")
    v0, t0 = old.make_phantom(**kw)
    v1, t1 = _make(kw)
    assert np.array_equal(v0.array, v1.array)
    assert np.array_equal(t0.labels, t1.labels)
    assert np.array_equal(t0.aorta_fraction, t1.aorta_fraction)
    assert np.array_equal(t0.seed_lps, t1.seed_lps) and t0.path_range == t1.path_range


# ---------------------------------------------------------------------------------------------
# pulmonary trunk pressed against the ascending aorta
# ---------------------------------------------------------------------------------------------
def _trunk_gap(truth_or_anat):
    a = truth_or_anat.aorta
    pt = truth_or_anat.pulmonary["pulmonary_trunk"]
    heart = truth_or_anat.heart if isinstance(truth_or_anat, ph._Anatomy) else None
    if heart is None:
        out = truth_or_anat.heart_distance(pt.points) > 0
    else:
        out = heart.distance(pt.points) > 0
    d, s, _ = a.query(pt.points[out])
    return d - pt.radius[out], s


@pytest.mark.parametrize(
    "length,gap,scale,jitter,seed",
    [(20.0, 0.6, 1.0, 0.0, 0), (30.0, 2.0, 1.0, 0.0, 0), (40.0, 0.6, 1.0, 0.0, 0), (40.0, 0.6, 1.2, 0.0, 0),
     (30.0, 0.6, 1.0, 3.0, 2), (40.0, 1.0, 1.0, 3.0, 8), (30.0, 2.0, 0.8, 0.0, 0)],
)
def test_pa_contact_geometry(length, gap, scale, jitter, seed):
    anatomy = PhantomAnatomy(radius_scale=scale, geometry_jitter_mm=jitter, pa_gap_mm=gap, pa_contact_mm=length)
    anat = ph._build_anatomy(anatomy, np.random.default_rng([seed, 0]))
    s_a, s_b = anat.pa_contact_range
    assert s_b - s_a == pytest.approx(length, abs=1e-9)
    g, s = _trunk_gap(anat)
    on = (s >= s_a) & (s <= s_b)
    # the gap is pa_gap_mm along the whole contact ...
    assert np.max(np.abs(g[on] - gap)) < 0.01
    # ... every aortic station of the contact has trunk beside it ...
    covered = np.unique(np.floor(s[on]).astype(int))
    assert len(covered) >= int(length) - 1
    # ... and the contact (gap within 0.1 mm of pa_gap) is the requested length within 6 mm
    # (8 mm on a jittered aorta, which may leave the trunk more slowly)
    near = g < gap + 0.1
    extent = s[near].max() - s[near].min()
    assert length <= extent <= length + (6.0 if jitter == 0 else 8.0)
    # nothing of the pulmonary tree comes closer, and the left/right arteries keep clear
    for name, tube in anat.pulmonary.items():
        outside = anat.heart.distance(tube.points) > 0
        gmin = np.min(anat.aorta.query(tube.points[outside])[0] - tube.radius[outside])
        assert gmin >= gap - 1e-3
        if name != "pulmonary_trunk":
            assert gmin >= 2.5
    # on the ascending aorta, above the heart blood pool
    assert np.all(anat.aorta.segment_at(np.array([s_a, s_b])) == 0)
    c = anat.aorta.point_at(np.array([s_a]))
    assert anat.heart.distance(c)[0] >= anat.aorta.radius_at(s_a)
    # the trunk is a smooth tube from the heart to the bifurcation, where the left and right
    # pulmonary arteries start
    pt = anat.pulmonary["pulmonary_trunk"]
    assert anat.heart.distance(pt.points[:1])[0] < 0
    assert np.linalg.norm(pt.points[-1] - anat.pulmonary["left_pulmonary"].points[0]) < 1e-6
    chords = _unit(np.diff(pt.points, axis=0))
    assert np.min(np.sum(chords[1:] * chords[:-1], axis=1)) > math.cos(0.25 * 0.26)  # curvature < 0.25 / mm


def test_pa_contact_refuses_a_folding_trunk():
    # with this jittered aorta the bifurcation lies over a sharp bend: no smooth trunk fits
    with pytest.raises(InputError, match="fold"):
        ph._build_anatomy(PhantomAnatomy(geometry_jitter_mm=3.0, pa_gap_mm=0.6, pa_contact_mm=20.0),
                          np.random.default_rng([9, 0]))


def test_pa_contact_image(base_mr):
    vol, truth = make_phantom(modality="MR", **SMALL, anatomy=PhantomAnatomy(pa_contact_mm=30.0))
    v0, t0 = base_mr
    # the aorta is untouched
    assert np.array_equal(truth.aorta_fraction, t0.aorta_fraction)
    assert np.array_equal(truth.aorta_mask, t0.aorta_mask)
    assert truth.parameters["pa_contact_mm"] == 30.0
    s_a, s_b = truth.pa_contact_range
    assert truth.in_path(s_a) and truth.in_path(s_b)
    g, _ = _trunk_gap(truth)
    assert g.min() == pytest.approx(truth.pa_gap_mm, abs=1e-3)
    # along the contact the image does not resolve the gap: the line joining the two axes
    # never falls to the tissue level
    a, pt = truth.aorta, truth.pulmonary["pulmonary_trunk"]
    iv = truth.intensities
    for s in np.linspace(s_a + 2, s_b - 2, 6):
        c = a.point_at(s)
        d = np.linalg.norm(pt.points - c, axis=1)
        q = pt.points[int(np.argmin(d))]
        line = c + np.linspace(0, 1, 200)[:, None] * (q - c)
        vals = ndimage.map_coordinates(vol.array.astype(np.float64), vol.lps_to_index(line).T, order=1)
        assert (vals.min() - iv.soft_tissue) / (iv.blood - iv.soft_tissue) > 0.5
    # labels: pulmonary voxels beside the aorta all along the contact
    lab = truth.labels
    pa_vox = vol.index_to_lps(np.argwhere(lab == LABELS["pulmonary_artery"]))
    dd, ss, _ = a.query(pa_vox)
    close = dd < 3.0 * max(vol.spacing)
    assert np.ptp(ss[close]) >= 30.0 - 2 * max(vol.spacing)


# ---------------------------------------------------------------------------------------------
# supra-aortic branches at published sizes and angles
# ---------------------------------------------------------------------------------------------
def test_realistic_branches():
    vol, truth = make_phantom(**SMALL, anatomy=PhantomAnatomy(branch_anatomy="realistic"))
    a = truth.aorta
    c = CubicSpline(a.arclength, a.points)
    published = {"brachiocephalic": (12.50, 44.9), "left_common_carotid": (8.28, 25.7), "left_subclavian": (10.4, 28.8)}
    top = a.points[:, 2].max()
    for name, (diam, angle) in published.items():
        b = truth.branches[name]
        assert 2 * b.radius[0] == pytest.approx(diam, abs=0.05)
        _, s0, _ = a.query(b.points[:1])
        t = _unit(c(s0[0], 1))
        k = c(s0[0], 2)
        n_out = -_unit(k - (k @ t) * t)
        # the branch's axis where it leaves the aortic wall, against the arch's perpendicular
        i = np.flatnonzero(a.signed_distance(b.points) > 0)[0]
        assert math.degrees(math.acos(b.tangent[i] @ n_out)) == pytest.approx(angle, abs=1.0)
        assert truth.segment_ranges["arch"][0] - 1e-3 <= s0[0] <= truth.segment_ranges["arch"][1]
        assert b.points[-1, 2] > top + 60  # up to the neck / out to the arm
        assert b.tangent[i, 2] > 0.3  # leaves upwards
    # right to left, the brachiocephalic leaning right, the others left
    x0 = [truth.branches[n].points[0, 0] for n in published]
    assert x0[0] < x0[1] < x0[2]
    assert truth.branches["brachiocephalic"].points[-1, 0] < x0[0] - 20
    assert truth.branches["left_subclavian"].points[-1, 0] > x0[2] + 40
    # disjoint outside the aorta, and connected to it in the labels
    names = list(published)
    for i in range(3):
        bi = truth.branches[names[i]]
        out = a.signed_distance(bi.points) > 1.0
        for j in range(i + 1, 3):
            assert np.min(truth.branches[names[j]].query(bi.points[out])[0] - bi.radius[out]) > 3.0
    comps = ndimage.label(np.isin(truth.labels, [LABELS["aorta"], LABELS["branch"]]))[0]
    main = np.unique(comps[truth.path_mask])
    assert len(main) == 1
    assert np.count_nonzero((truth.labels == LABELS["branch"]) & (comps == main[0])) > 100


def test_default_branches_are_in_the_published_size_range():
    # the default table's diameters are within one SD of the published means (the angles are
    # not, which is why the realistic table exists)
    _, truth = make_phantom(shape=(24, 32, 32), spacing=(10.0, 8.0, 8.0), noise=0.0)
    for name, (mean, sd) in {"brachiocephalic": (12.5, 1.95), "left_common_carotid": (8.28, 1.51),
                             "left_subclavian": (10.41, 2.2)}.items():
        assert abs(2 * truth.branches[name].radius[0] - mean) <= sd


# ---------------------------------------------------------------------------------------------
# calcifications
# ---------------------------------------------------------------------------------------------
def _ball_occupancy_brute(vol, idx, centre, r, m=10):
    g = (np.arange(m) + 0.5) / m - 0.5
    sub = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    pts = vol.index_to_lps((idx[:, None, :] + sub[None]).reshape(-1, 3))
    return (np.linalg.norm(pts - centre, axis=1) < r).reshape(len(idx), -1).mean(axis=1)


@pytest.mark.parametrize("modality", ["CT", "MR"])
def test_calcifications(modality, base_ct, base_mr):
    v0, t0 = base_ct if modality == "CT" else base_mr
    vol, truth = make_phantom(modality=modality, **SMALL,
                              anatomy=PhantomAnatomy(calcifications=25, calcification_seed=4))
    # the lumen is unchanged, bit for bit
    assert np.array_equal(truth.aorta_fraction, t0.aorta_fraction)
    assert np.array_equal(truth.aorta_mask, t0.aorta_mask)
    assert np.array_equal(truth.path_mask, t0.path_mask)
    calcs = truth.calcifications
    assert len(calcs) == 25
    lo, hi = truth.intensities.calcification
    s_arch = truth.segment_ranges["arch"][0]
    for c in calcs:
        assert 0.8 <= c.radius <= 2.0 and lo <= c.value <= hi
        # touching the lumen from outside, on the arch or the descending aorta above the diaphragm
        assert truth.signed_distance(c.centre[None])[0] == pytest.approx(c.radius, abs=2e-3)
        d, s, seg = truth.closest(c.centre[None])
        assert seg[0] in (1, 2) and s[0] >= s_arch and c.centre[2] > truth.diaphragm_z - 5
    if modality == "CT":
        assert lo >= 600 and hi <= 1500
    else:
        assert hi < truth.intensities.soft_tissue  # signal voids, darker than the wall
    # labels change only to 'calcification', at voxel centres inside a plaque, never in the lumen
    changed = truth.labels != t0.labels
    assert np.all(truth.labels[changed] == LABELS["calcification"])
    assert not np.any(np.isin(t0.labels[changed], LUMEN_LABELS))
    cal = np.argwhere(truth.labels == LABELS["calcification"])
    p = vol.index_to_lps(cal)
    assert np.all(np.min([c.distance(p) for c in calcs], axis=0) < 0)
    # the image changes only within a voxel of a plaque ...
    diff = vol.array.astype(np.float64) - v0.array
    idx = np.argwhere(diff != 0)
    half_diag = 0.5 * np.linalg.norm(vol.spacing)
    p = vol.index_to_lps(idx)
    assert np.all(np.min([c.distance(p) for c in calcs], axis=0) < half_diag + 1e-6)
    # ... brighter in CT and darker in MR (where the background is soft tissue or blood) ...
    soft_or_blood = v0.array[tuple(idx.T)] > (-100 if modality == "CT" else 100)
    assert soft_or_blood.sum() > 20
    if modality == "CT":
        assert np.all(diff[tuple(idx[soft_or_blood].T)] > 0)
    else:
        assert np.all(diff[tuple(idx[soft_or_blood].T)] < 0)
    # ... by the plaque's box-model occupancy (vs brute-force supersampling) where no blood shares
    # the voxel: I = I0 (1 - f) + v f
    n_checked = 0
    for c in calcs:
        dist = c.distance(p)
        mine = dist < half_diag
        others = np.min([o.distance(p) for o in calcs if o is not c], axis=0) < half_diag
        sel = mine & ~others & (t0.aorta_fraction[tuple(idx.T)] == 0) & np.isin(
            t0.labels[tuple(idx.T)], [LABELS["vessel_wall"], LABELS["body"], LABELS["lung"]])
        if not np.any(sel):
            continue
        ii = idx[sel]
        i0 = v0.array[tuple(ii.T)].astype(np.float64)
        f_model = diff[tuple(ii.T)] / (c.value - i0)
        f_ref = _ball_occupancy_brute(vol, ii, c.centre, c.radius)
        assert np.max(np.abs(f_model - f_ref)) < 0.03
        n_checked += len(ii)
    assert n_checked > 15


# ---------------------------------------------------------------------------------------------
# dissection
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("modality", ["MR", "CT"])
def test_dissection_labels_and_lumen(modality, base_ct, base_mr):
    v0, t0 = base_ct if modality == "CT" else base_mr
    vol, truth = make_phantom(modality=modality, **SMALL, anatomy=PhantomAnatomy(
        dissection=True, false_lumen_factor=0.5, flap_thickness_mm=1.5, dissection_twist_deg=180.0))
    # the whole lumen stays the aortic lumen
    assert np.array_equal(truth.aorta_fraction, t0.aorta_fraction)
    assert np.array_equal(truth.aorta_mask, t0.aorta_mask)
    assert np.array_equal(truth.path_mask, t0.path_mask)
    assert np.array_equal(np.isin(truth.labels, LUMEN_LABELS), t0.labels == LABELS["aorta"])
    s1, s2 = truth.flap_range
    desc0 = truth.segment_ranges["descending"][0]
    assert (s1, s2) == pytest.approx((desc0 + 15.0, desc0 + 150.0))
    # labels agree with lumen_part / true_lumen at the voxel centres
    lum = np.argwhere(truth.aorta_mask)
    p = vol.index_to_lps(lum)
    part = truth.lumen_part(p)
    lab = truth.labels[tuple(lum.T)]
    assert np.array_equal(truth.true_lumen(p), lab == LABELS["aorta"])
    assert np.array_equal(part == LUMEN_PARTS["false_lumen"], lab == LABELS["false_lumen"])
    assert np.array_equal(part == LUMEN_PARTS["flap"], lab == LABELS["dissection_flap"])
    # false lumen and flap only within the flap's range, in the descending aorta
    _, s, seg = truth.closest(p[part >= 2])
    assert np.all((s >= s1 - 1e-6) & (s <= s2 + 1e-6) & (seg == 2))
    # the true lumen is the smaller one
    _, s_all, _ = truth.closest(p)
    within = (s_all > s1) & (s_all < s2)
    assert np.count_nonzero(part == 2) > 1.5 * np.count_nonzero((part == 1) & within)
    # outside the lumen nothing changed
    outside = ~truth.aorta_mask
    assert np.array_equal(truth.labels[outside], t0.labels[outside])
    # the image differs from the undissected one only near the flap's range
    diff = np.argwhere(vol.array != v0.array)
    _, s, _ = truth.closest(vol.index_to_lps(diff))
    assert np.all((s > s1 - 5.0) & (s < s2 + 5.0))
    # voxels wholly in one lumen: the true lumen at the blood value, the false one at the factor
    iv = truth.intensities
    core = ndimage.binary_erosion(truth.aorta_mask, iterations=1)
    for code, expect in ((LABELS["aorta"], 1.0), (LABELS["false_lumen"], 0.5)):
        m = core & (truth.labels == code) & ndimage.binary_erosion(truth.labels == code, iterations=1)
        ii = np.argwhere(m)
        _, s, _ = truth.closest(vol.index_to_lps(ii))
        ii = ii[(s > s1 + 5) & (s < s2 - 5)]
        assert len(ii) > 20
        rel = (vol.array[tuple(ii.T)] - iv.soft_tissue) / (iv.blood - iv.soft_tissue)
        assert np.median(rel) == pytest.approx(expect, abs=1e-4)
    # the flap is darker than both lumens
    flap = vol.array[truth.labels == LABELS["dissection_flap"]]
    false = vol.array[truth.labels == LABELS["false_lumen"]]
    true_ = vol.array[truth.labels == LABELS["aorta"]]
    assert len(flap) > 20
    assert np.median(flap) < np.median(false) < np.median(true_)


@pytest.fixture(scope="module")
def dissection_crop():
    """0.8 mm crop of the mid descending aorta with the flap (MR, noise free)."""
    anat = ph._build_anatomy(PhantomAnatomy(), np.random.default_rng([0, 0]))
    desc0 = anat.segment_ranges["descending"][0]
    centre = anat.aorta.point_at(desc0 + 80.0)
    kw = dict(shape=(40, 48, 48), spacing=(0.8, 0.8, 0.8), noise=0.0, centre_lps=tuple(centre))
    return _make(kw), _make(kw, dissection=True, flap_thickness_mm=1.5, false_lumen_factor=0.6)


def test_dissection_flap_at_fine_resolution(dissection_crop):
    (v0, t0), (vol, truth) = dissection_crop
    assert np.array_equal(truth.aorta_fraction, t0.aorta_fraction)
    iv = truth.intensities
    v_false = iv.soft_tissue + 0.6 * (iv.blood - iv.soft_tissue)
    flap = vol.array[truth.labels == LABELS["dissection_flap"]]
    assert len(flap) > 200
    # at 0.8 mm every flap voxel (centre in the 1.5 mm flap) is darker than the false lumen
    # and the true lumen
    assert np.max(flap) < v_false < iv.blood
    # the flap is a thin sheet across the lumen: in each axial slice, a band joining the wall
    lab = truth.labels
    k = lab.shape[0] // 2
    sl = lab[k]
    assert np.count_nonzero(sl == LABELS["false_lumen"]) > np.count_nonzero(sl == LABELS["aorta"]) > 30
    fl = ndimage.label(sl == LABELS["dissection_flap"], structure=np.ones((3, 3)))[0]
    assert fl.max() == 1
    assert np.any(ndimage.binary_dilation(sl == LABELS["dissection_flap"]) & (sl == LABELS["vessel_wall"]))


def test_dissection_partial_volume_against_supersampling(dissection_crop):
    """Box-model false-lumen and flap occupancies vs brute-force supersampling of
    :meth:`Dissection.classify` (voxels wholly inside the lumen)."""
    (_, _), (vol, truth) = dissection_crop
    dis = truth.dissection
    inner = np.argwhere(truth.aorta_fraction == 1.0)
    p = vol.index_to_lps(inner)
    _, _, eta, _, _ = dis._local(p)
    pick = inner[np.abs(eta) < 2.0]
    rng = np.random.default_rng(0)
    pick = pick[rng.choice(len(pick), min(250, len(pick)), replace=False)]
    ff, fl, part = dis.fractions(vol.index_to_lps(pick), vol.affine[:3, :3])
    m = 8
    g = (np.arange(m) + 0.5) / m - 0.5
    sub = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    cls = dis.classify(vol.index_to_lps((pick[:, None, :] + sub[None]).reshape(-1, 3))).reshape(len(pick), -1)
    ref_false = (cls == LUMEN_PARTS["false_lumen"]).mean(axis=1)
    ref_flap = (cls == LUMEN_PARTS["flap"]).mean(axis=1)
    assert np.mean(np.abs(ff - ref_false)) < 0.01 and np.max(np.abs(ff - ref_false)) < 0.07
    assert np.mean(np.abs(fl - ref_flap)) < 0.01 and np.max(np.abs(fl - ref_flap)) < 0.07
    # the labels at the centres are the classification at the centres
    assert np.array_equal(part, dis.classify(vol.index_to_lps(pick)))


# ---------------------------------------------------------------------------------------------
# all together, through the DICOM writer, and bad input
# ---------------------------------------------------------------------------------------------
def test_all_options_together_through_dicom(tmp_path):
    pytest.importorskip("aortaiga.imaging.dicom_write")
    from aortaiga.imaging import load_series
    from aortaiga.imaging.phantom import write_phantom_series

    kw = dict(shape=(24, 40, 40), spacing=(10.0, 6.4, 6.4), modality="CT", seed=2, anatomy=PhantomAnatomy(
        pa_contact_mm=25.0, branch_anatomy="realistic", calcifications=10, dissection=True))
    paths, truth = write_phantom_series(tmp_path / "s", **kw)
    assert len(paths) == 24
    assert truth.pa_contact_range is not None and len(truth.calcifications) == 10 and truth.flap_range is not None
    assert np.count_nonzero(truth.labels == LABELS["false_lumen"]) > 0
    ref, _ = make_phantom(**kw)
    assert np.max(np.abs(load_series(tmp_path / "s").array.astype(np.float64) - ref.array)) <= 1.0


def test_block_culling_changes_nothing_with_all_options(monkeypatch):
    """Plaques and the flap are evaluated in culled blocks too: rendering every voxel gives the
    same image (the plaques' voxels are added to those evaluated)."""
    kw = dict(shape=(32, 48, 48), spacing=(7.5, 5.4, 5.4), orientation="oblique", modality="CT", noise=0.0,
              anatomy=PhantomAnatomy(pa_contact_mm=30.0, branch_anatomy="realistic", calcifications=30,
                                     dissection=True))
    v1, t1 = ph.make_phantom(**kw)
    monkeypatch.setattr(ph, "_CULL_MM", 0.0)
    v0, t0 = ph.make_phantom(**kw)
    assert np.count_nonzero(t1.labels == LABELS["false_lumen"]) > 0
    assert np.array_equal(t1.labels, t0.labels)
    assert np.max(np.abs(v1.array - v0.array)) < 1e-3
    assert np.max(np.abs(t1.aorta_fraction - t0.aorta_fraction)) < 1e-6


@pytest.mark.parametrize(
    "kw,match",
    [
        (dict(pa_contact_mm=5.0), "pa_contact_mm"),
        (dict(branch_anatomy="bovine"), "branch_anatomy"),
        (dict(calcifications=-1), "calcifications"),
        (dict(dissection=True, flap_thickness_mm=5.0), "flap_thickness_mm"),
        (dict(dissection=True, false_lumen_factor=1.2), "false_lumen_factor"),
        (dict(dissection=True, dissection_extent_mm=(0.0, 500.0)), "dissection_extent_mm"),
        (dict(dissection=True, dissection_twist_deg=1000.0), "dissection_twist_deg"),
    ],
)
def test_bad_options(kw, match):
    with pytest.raises(InputError, match=match):
        make_phantom(shape=(16, 16, 16), spacing=(10.0, 10.0, 10.0), anatomy=PhantomAnatomy(**kw))
