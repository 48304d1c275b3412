"""A dissection's two lumina in one plane (imaging.dissection) and the tracker following the
brighter (true) lumen through the analytic phantom's dissection (imaging.track)."""

import numpy as np
import pytest

from aortaiga.imaging.dissection import find_flap

STEP = 0.8  # mm per pixel


def _plane(flap_at=0.25, false_factor=0.6, noise=0.05, radius_px=15.0, flap_px=2.0, seed=0, neighbour=False):
    """A plane through a round aorta (blood 1, tissue 0) cut by a straight flap at ``flap_at``
    radii from the centre, the smaller side (true lumen, +x) at full enhancement and the other
    at ``false_factor``; optional touching vessel beside it (as bright as the lumen)."""
    m = 71
    yy, xx = np.mgrid[:m, :m].astype(float)
    c = m // 2
    r = np.hypot(yy - c, xx - c)
    img = np.clip(radius_px + 0.5 - r, 0.0, 1.0)  # partial-volume rim of one pixel
    if flap_at is not None:
        x = xx - c - flap_at * radius_px
        false = np.clip(0.5 - x, 0, 1)  # beyond the flap towards -x
        img = img * (1.0 - (1.0 - false_factor) * false)
        img *= np.clip(np.abs(x) - 0.5 * flap_px + 0.5, 0.0, 1.0)  # the flap: soft tissue
    if neighbour:
        rn = np.hypot(yy - c, xx - (c + 2 * radius_px + 1.0))
        img = np.maximum(img, np.clip(radius_px + 0.5 - rn, 0.0, 1.0))
    rng = np.random.default_rng(seed)
    return img + noise * rng.standard_normal(img.shape), np.zeros_like(img, bool), (float(c), float(c))


@pytest.mark.parametrize("false_factor, flap_px, seed", [(0.6, 2.0, 0), (0.45, 1.0, 1), (0.75, 3.0, 2)])
def test_two_lumina_found_brighter_first(false_factor, flap_px, seed):
    vals, outside, c = _plane(false_factor=false_factor, flap_px=flap_px, seed=seed)
    split = find_flap(vals, outside, c, 15.0, 1.0, 0.0, STEP)
    assert split is not None
    # the brighter lumen is the true one, on the +x side of the flap
    assert split.intensity[0] > split.intensity[1] + 0.15
    assert split.centroids[0][1] > c[1] + 0.25 * 15.0
    assert split.centroids[1][1] < c[1]
    assert split.areas_mm2[0] < split.areas_mm2[1]
    # its profile is the true lumen's extent: short towards the flap, up to the wall beyond
    assert split.profile_mm.max() < 15.0 * STEP and split.profile_mm.min() > 0.5


@pytest.mark.parametrize("seed", range(4))
def test_one_lumen_is_not_split(seed):
    """Noise, a touching vessel or a dark rim do not make a dissection."""
    vals, outside, c = _plane(flap_at=None, noise=0.12, seed=seed)
    assert find_flap(vals, outside, c, 15.0, 1.0, 0.0, STEP) is None
    vals, outside, c = _plane(flap_at=None, noise=0.05, seed=seed, neighbour=True)
    assert find_flap(vals, outside, c, 15.0, 1.0, 0.0, STEP) is None


def test_unenhanced_false_lumen_is_one_lumen():
    """A false lumen below a third of the enhancement (thrombosed) is not a lumen to follow."""
    vals, outside, c = _plane(false_factor=0.1)
    assert find_flap(vals, outside, c, 15.0, 1.0, 0.0, STEP) is None


def test_tracker_follows_the_true_lumen_through_the_phantom_dissection():
    """Seed below the flap (analytic CT phantom): the path runs through the dissection in the
    brighter lumen, comes out where the flap ends and goes on over the arch to the root."""
    from aortaiga.imaging.phantom import PhantomAnatomy, make_phantom
    from aortaiga.imaging.track import track_aorta
    from aortaiga.imaging.volume import apply_affine

    vol, truth = make_phantom(modality="CT", seed=1, anatomy=PhantomAnatomy(dissection=True))
    res = track_aorta(vol, seed_lps=truth.seed_lps)
    assert res.complete, [st.describe() for st in res.stops]
    s1, s2 = truth.flap_range
    _, s_path, _ = truth.aorta.query(res.path_lps)
    inside = (s_path > s1 + 3.0) & (s_path < s2 - 3.0)
    assert inside.sum() > 20
    assert np.mean(truth.lumen_part(res.path_lps[inside]) == 1) >= 0.95  # in the true lumen
    assert all(rec.dissected for rec, k in zip(res.records, inside) if k)
    # the path reaches the root and is the whole aorta beyond the flap
    assert s_path.min() < truth.segment_ranges["ascending"][1] - 50.0
    above = s_path < s1 - 10.0
    assert not any(rec.dissected for rec, k in zip(res.records, above) if k)
    # the mask in the flap's range is the true lumen (the false lumen left out)
    idx = np.argwhere(res.mask_axial)
    pts = apply_affine(res.volume.affine, idx.astype(float))
    _, s_vox, _ = truth.aorta.query(pts)
    part = truth.lumen_part(pts[(s_vox > s1 + 3.0) & (s_vox < s2 - 3.0)])
    assert np.mean(part == 1) >= 0.8 and np.mean(part == 2) <= 0.2
    # reported: one range along the path covering the flap's interior
    (a, b), = res.dissection
    assert b - a >= 0.8 * (s2 - s1 - 6.0)


def test_reconstruct_reports_the_dissection(tmp_path):
    """reconstruct on a DICOM series of the dissected CT phantom (coronal, 45 HU noise, a
    darker false lumen and a faster spiral): a whole model, and report.json says the path
    followed the true lumen, over the flap's range."""
    import json

    from aortaiga.imaging.phantom import PhantomAnatomy, write_phantom_series
    from aortaiga.pipeline import reconstruct

    _, truth = write_phantom_series(tmp_path / "dicom", modality="CT", seed=3, noise=0.13, orientation="coronal",
                                    anatomy=PhantomAnatomy(dissection=True, false_lumen_factor=0.45,
                                                           dissection_twist_deg=200.0))
    res = reconstruct(tmp_path / "dicom", tmp_path / "out", seed_lps=truth.seed_lps, figures=False)
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["partial"] is False
    d = report["tracking"]["dissection"]
    assert d["followed"] == "true lumen" and len(d["ranges_mm"]) == 1
    a, b = d["ranges_mm"][0]
    s1, s2 = truth.flap_range
    assert b - a >= 0.8 * (s2 - s1 - 6.0)
    # the sections in that range are the true lumen's: well under half the aorta's section
    _, s_path, _ = truth.aorta.query(res.tracking.path_lps)
    inside = (s_path > s1 + 3.0) & (s_path < s2 - 3.0)
    r = truth.aorta.radius_at(s_path[inside])
    assert np.median(res.tracking.radius_mm[inside] ** 2 / r**2) < 0.5


def _lumen_point(truth, s, part):
    """The centroid of the true (1) or false (2) lumen in the normal plane at arclength s."""
    a = truth.aorta
    c, t, r = a.point_at(s), a.tangent_at(s), float(a.radius_at(s))
    e1 = np.cross(t, [0.0, 0.0, 1.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(t, e1)
    g = np.linspace(-r, r, 61)
    p = (c + g[:, None, None] * e1 + g[None, :, None] * e2).reshape(-1, 3)
    return p[truth.lumen_part(p) == part].mean(axis=0)


@pytest.mark.parametrize("s, part", [(200.0, 1), (250.0, 1), (290.0, 2)])
def test_seed_inside_the_dissection(s, part):
    """A seed in the true lumen (the usual clinical click), or in the false one: the path runs in
    the true lumen both ways out of the flap and on to the root and the distal end."""
    from aortaiga.imaging.phantom import PhantomAnatomy, make_phantom
    from aortaiga.imaging.track import track_aorta

    vol, truth = make_phantom(modality="CT", seed=1, anatomy=PhantomAnatomy(dissection=True))
    seed = _lumen_point(truth, s, part)
    assert truth.lumen_part(seed[None])[0] == part
    res = track_aorta(vol, seed_lps=seed)
    assert res.complete, [st.describe() for st in res.stops]
    s1, s2 = truth.flap_range
    _, s_path, _ = truth.aorta.query(res.path_lps)
    assert s_path.min() < s1 - 100.0 and s_path.max() > s2 + 30.0
    inside = (s_path > s1 + 3.0) & (s_path < s2 - 3.0)
    assert np.mean(truth.lumen_part(res.path_lps[inside]) == 1) >= 0.95
    (a, b), = res.dissection
    assert b - a >= 0.8 * (s2 - s1 - 6.0)


def test_bad_planes_get_a_typed_error():
    from aortaiga.errors import InputError

    vals, outside, c = _plane()
    with pytest.raises(InputError, match="2-D plane"):
        find_flap(vals[None], outside, c, 15.0, 1.0, 0.0, STEP)
    with pytest.raises(InputError, match="2-D plane"):
        find_flap(vals, outside[:-1], c, 15.0, 1.0, 0.0, STEP)
    with pytest.raises(InputError, match="step_mm"):
        find_flap(vals, outside, c, 15.0, 1.0, 0.0, 0.0)
    # no contrast (lumen not above the background): one lumen, not an error
    assert find_flap(vals, outside, c, 15.0, 0.0, 1.0, STEP) is None
