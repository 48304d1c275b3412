"""Branch ostia beside the tracked aorta (:mod:`aortaiga.imaging.branches`): a synthetic tube
with a side branch and a touching parallel tube, the analytic phantom's three supra-aortic
branches (with the pulmonary trunk pressed on the ascending aorta), and the label-driven
CTA/MRA phantoms (a real patient's arch), each against its truth."""

from __future__ import annotations

import json

import numpy as np
import pytest

from aortaiga.errors import InputError
from aortaiga.imaging.branches import SUPRA_AORTIC_NAMES, BranchOptions, BranchOstium, _candidates, find_branch_ostia
from aortaiga.imaging.phantom import make_phantom
from aortaiga.imaging.track import SectionRecord, track_aorta
from aortaiga.imaging.volume import Volume


def _angle_deg(a, b) -> float:
    return float(np.degrees(np.arccos(np.clip(np.dot(a, b) / np.linalg.norm(a) / np.linalg.norm(b), -1.0, 1.0))))


# ---------------------------------------------------------------------------------------------
# a synthetic scene: a straight aorta, one side branch, one vessel touching it
# ---------------------------------------------------------------------------------------------
def _segment_distance(p, o, d, length):
    t = np.clip((p - o) @ d, 0.0, length)
    return np.linalg.norm(p - o - t[..., None] * d, axis=-1)


def _tube_scene(*, gap_mm=0.5, angle_deg=60.0, branch_radius=3.5, branch_value=100.0, noise=0.05, seed=0):
    """A straight aorta (radius 10 mm, along +z, blood 100, background 0) on a 1 mm axial grid,
    with a side branch leaving it at ``angle_deg`` to its axis (towards +x) and a parallel tube
    (radius 6 mm, 50 mm long) whose wall runs ``gap_mm`` from the aortic wall (-x side). Each
    voxel is the fraction of it inside the lumen (a one-voxel ramp: the box point spread of a
    plane wall); the touching tube's fraction adds to the aorta's (clipped to 1), as two
    lumina straddling a voxel do. The aortic mask and the records are what the tracker returns
    for such a tube (mask: the lumen plus 0.35 voxel, between the end planes)."""
    R, rt, h = 10.0, 6.0, 1.0
    x = np.arange(-28.0, 42.0 + 1e-9, h)
    y = np.arange(-18.0, 18.0 + 1e-9, h)
    z = np.arange(0.0, 80.0 + 1e-9, h)
    Z, Y, X = np.meshgrid(z, y, x, indexing="ij")
    P = np.stack([X, Y, Z], axis=-1)
    a = np.radians(angle_deg)
    d = np.array([np.sin(a), 0.0, np.cos(a)])
    origin = np.array([0.0, 0.0, 30.0])
    r_axis = np.hypot(X, Y)
    f_aorta = np.clip(0.5 - (r_axis - R) / h, 0.0, 1.0)
    f_branch = np.clip(0.5 - (_segment_distance(P, origin, d, 60.0) - branch_radius) / h, 0.0, 1.0)
    f_touch = np.clip(0.5 - (_segment_distance(P, np.array([-(R + gap_mm + rt), 0.0, 15.0]), np.array([0.0, 0.0, 1.0]),
                                               50.0) - rt) / h, 0.0, 1.0)
    rng = np.random.default_rng(seed)
    img = 100.0 * np.clip(np.maximum(f_aorta, 0.0) + f_touch, 0.0, 1.0)
    img = np.where(f_branch > f_aorta, np.maximum(img, branch_value * f_branch), img)
    img = (img + rng.normal(0.0, noise * 100.0, img.shape)).astype(np.float32)
    affine = np.eye(4)
    affine[:3, :3] = [[0, 0, h], [0, h, 0], [h, 0, 0]]  # axial stack: slice z, row y, column x
    affine[:3, 3] = [x[0], y[0], z[0]]
    vol = Volume(img, affine, modality="CT")
    zs = np.arange(3.0, 77.0 + 1e-9, 1.0)
    mask = (r_axis <= R + 0.35 * h) & (Z >= zs[0] - 0.5) & (Z <= zs[-1] + 0.5)
    records = tuple(
        SectionRecord(i, "descending", np.array([0.0, 0.0, zz]), np.array([0.0, 0.0, 1.0]), np.pi * R * R, 2 * R, 2 * R,
                      100.0, 0.0, float(zz))
        for i, zz in enumerate(zs)
    )
    path = np.array([r.centroid_lps for r in records])
    exit_point = origin + R / np.sin(a) * d  # where the branch axis crosses the aortic wall
    truth = dict(position=exit_point, direction=d, diameter=2 * branch_radius, s=exit_point[2] - zs[0],
                 touch=np.array([-R, 0.0, 40.0]))
    return vol, mask, path, records, truth


def test_synthetic_side_branch_found_touching_tube_not():
    vol, mask, path, records, truth = _tube_scene()
    ostia = find_branch_ostia(vol, mask, path, records)
    assert len(ostia) == 1
    o = ostia[0]
    assert isinstance(o, BranchOstium)
    assert o.name == "branch_1" and o.segment == "descending"
    assert np.linalg.norm(o.position_lps - truth["position"]) < 1.0
    assert abs(o.s_mm - truth["s"]) < 1.0
    assert np.isclose(np.linalg.norm(o.direction_lps), 1.0)
    assert _angle_deg(o.direction_lps, truth["direction"]) < 5.0
    assert abs(o.diameter_mm / truth["diameter"] - 1.0) < 0.15
    # the touching tube is seen (it touches the mask and reaches 12 mm out) and rejected, by
    # both signs of a vessel that merely touches: the dip through the contact and its run along
    # the aorta
    prm = BranchOptions(10.0, 30.0, 3.0, 0.9, 1 / 3, 0.75, 25.0, (5.0, 15.0), 8.0)
    cands = _candidates(vol, mask, path, records, prm)
    touch = [c for c in cands if c.contact_lps[0] < 0]
    assert len(touch) == 1 and touch[0].reason is not None
    t = touch[0]
    assert t.dip > 1 / 3, t
    assert t.elongation > 2.0 and t.axis_angle_deg < 25.0, t
    # either alone keeps it out
    assert len(find_branch_ostia(vol, mask, path, records, options=BranchOptions(max_dip_fraction=10.0))) == 1
    assert len(find_branch_ostia(vol, mask, path, records, options=BranchOptions(min_angle_deg=0.0))) == 1
    # JSON-ready
    d = json.loads(json.dumps(o.as_dict()))
    assert d["name"] == "branch_1" and len(d["position_lps"]) == 3


def test_synthetic_bone_and_thin_vessels_are_not_branches():
    # brighter than the lumen by more than 0.75 of the contrast: CT bone, not blood
    vol, mask, path, records, _ = _tube_scene(branch_value=200.0)
    assert find_branch_ostia(vol, mask, path, records) == ()
    # a 2 mm "branch" is below the 3 mm floor; with the floor lowered it is found, and thin
    vol, mask, path, records, _ = _tube_scene(branch_radius=1.0)
    assert find_branch_ostia(vol, mask, path, records) == ()
    (o,) = find_branch_ostia(vol, mask, path, records, options=BranchOptions(min_diameter_mm=1.0))
    assert 1.0 < o.diameter_mm < 3.0


def test_bad_input():
    vol, mask, path, records, _ = _tube_scene(noise=0.0)
    with pytest.raises(InputError):
        find_branch_ostia(vol, mask[:-1], path, records)
    with pytest.raises(InputError):
        find_branch_ostia(vol, mask, path[:-1], records)
    with pytest.raises(InputError):
        find_branch_ostia(vol, np.zeros_like(mask), path, records)
    with pytest.raises(InputError):
        find_branch_ostia(vol.array, mask, path, records)
    with pytest.raises(InputError):
        find_branch_ostia(vol, mask, path, records, options=BranchOptions(min_length_mm=40.0, reach_mm=30.0))
    with pytest.raises(InputError):
        find_branch_ostia(vol, mask, path, records, options={"min_length_mm": 10.0})
    with pytest.raises(InputError):
        find_branch_ostia(vol, mask, path, records, options=BranchOptions(reach_mm="far"))


# ---------------------------------------------------------------------------------------------
# the analytic phantom
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def analytic():
    vol, truth = make_phantom()
    res = track_aorta(vol, seed_lps=truth.seed_lps)
    ostia = find_branch_ostia(res.volume, res.mask_axial, res.path_lps, res.records)
    return truth, res, ostia


def _wall_exit(truth, tube):
    """Where a branch's centerline (from its origin on the aortic centerline) leaves the aortic
    lumen, its tangent and radius there."""
    dist, _, _ = truth.closest(tube.points)
    i = int(np.argmax(dist >= 0))
    return tube.points[i], tube.tangent[i], float(tube.radius[i])


def test_analytic_phantom_supra_aortic_ostia(analytic):
    truth, res, ostia = analytic
    assert [o.name for o in ostia] == list(SUPRA_AORTIC_NAMES)
    assert [o.s_mm for o in ostia] == sorted(o.s_mm for o in ostia)
    for o in ostia:
        p, t, r = _wall_exit(truth, truth.branches[o.name])
        assert np.linalg.norm(o.position_lps - p) < r, (o.name, o.position_lps, p)
        assert _angle_deg(o.direction_lps, t) < 25.0, o.name
        assert abs(o.diameter_mm / (2 * r) - 1.0) < 0.3, (o.name, o.diameter_mm, 2 * r)
        assert o.segment in ("ascending", "arch")
        assert 0.0 < o.s_mm < float(np.sum(np.linalg.norm(np.diff(res.path_lps, axis=0), axis=1)))


def test_analytic_phantom_no_ostium_on_the_pulmonary_contact(analytic):
    truth, res, ostia = analytic
    pt = truth.pulmonary["pulmonary_trunk"]
    dist, _, _ = truth.closest(pt.points)
    contact = pt.points[int(np.argmin(dist - pt.radius))]  # where the trunk presses on the aorta
    assert min(np.linalg.norm(o.position_lps - contact) for o in ostia) > 30.0


# ---------------------------------------------------------------------------------------------
# the label-driven phantoms (a real patient's aorta label)
# ---------------------------------------------------------------------------------------------
LABEL_CASES = {
    "ct": dict(modality="CT", spacing=(1.5, 1.5, 1.5), seed=1),
    "mr": dict(modality="MR", spacing=(1.5, 1.5, 1.5), seed=1),
}


# Each render takes ~30-60 s: the CT case runs by default, the MR case is slow.
@pytest.fixture(scope="module", params=[
    pytest.param(name, marks=() if name == "ct" else pytest.mark.slow) for name in LABEL_CASES
])
def label_case(request):
    from aortaiga.imaging.label_phantom import default_label_files, make_label_phantom

    if default_label_files() is None:
        pytest.skip("the aorta label (../shared/data/saitta-aorta-label) is not available")
    vol, truth = make_label_phantom(**LABEL_CASES[request.param])
    res = track_aorta(vol, seed_lps=truth.seed_lps)
    ostia = find_branch_ostia(res.volume, res.mask_axial, res.path_lps, res.records)
    return request.param, truth, res, ostia


def test_label_phantom_supra_aortic_ostia(label_case):
    name, truth, res, ostia = label_case
    assert [b.name for b in truth.branches] == list(SUPRA_AORTIC_NAMES)
    assert [o.name for o in ostia] == list(SUPRA_AORTIC_NAMES), (name, ostia)
    for o, b in zip(ostia, truth.branches):
        r = 0.5 * b.diameter_mm
        # (the truth's origin is the centre of the branch 1.5-4 mm beyond the wall of the aorta
        # proper; ours lies on the wall)
        assert np.linalg.norm(o.position_lps - b.origin) < r, (name, o.name, o.position_lps, b.origin)
        assert _angle_deg(o.direction_lps, b.direction) < 30.0, (name, o.name)
        assert abs(o.diameter_mm / b.diameter_mm - 1.0) < 0.3, (name, o.name, o.diameter_mm, b.diameter_mm)
