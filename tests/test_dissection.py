"""A dissection's two lumina in one plane (imaging.dissection): found with the brighter (true)
lumen first, and not found in one lumen with noise, beside a touching vessel, or beside an
unenhanced (thrombosed) false lumen."""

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
