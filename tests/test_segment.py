"""Per-slice segmentation: Canny, the reference's bridging rule, gradient-similarity edge
linking, region growing inside a closed contour, and cross-section properties in mm."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from aortaiga.errors import InputError, SeedError, SegmentationError
from aortaiga.imaging.segment import (
    bridge_gaps,
    canny_edges,
    fill_from_seed,
    link_edges,
    region_grow,
    section_properties,
    segment_cross_section,
)


def disc_image(shape=(96, 96), centre=(47.3, 50.6), radius_mm=12.0, spacing=(1.0, 1.0), noise=0.0, seed=0,
               inside=900.0, outside=200.0, supersample=4):
    """A bright disc (radius in mm, anisotropic pixels) with exact area-fraction partial volume."""
    rng = np.random.default_rng(seed)
    o = (np.arange(supersample) + 0.5) / supersample - 0.5
    rr, cc = np.mgrid[: shape[0], : shape[1]].astype(float)
    frac = np.zeros(shape)
    for a in o:
        for b in o:
            d = np.hypot((rr + a - centre[0]) * spacing[0], (cc + b - centre[1]) * spacing[1])
            frac += d <= radius_mm
    frac /= supersample**2
    return outside + (inside - outside) * frac + noise * rng.standard_normal(shape), frac


def test_bridge_rule_reference_example():
    # the reference's example (§3.3.3.2): the centre joins two unconnected pieces
    e = np.array([[1, 0, 0], [1, 0, 1], [0, 0, 1]], bool)
    out = bridge_gaps(e)
    assert out[1, 1]
    assert np.array_equal(out, np.array([[1, 1, 0], [1, 1, 1], [0, 1, 1]], bool))
    # a pixel beside a single connected piece is not set
    e2 = np.zeros((5, 5), bool)
    e2[1, 1:4] = True
    assert np.array_equal(bridge_gaps(e2), e2)


def test_canny_ring_on_the_wall():
    img, _ = disc_image(noise=20.0)
    edges = canny_edges(img, sigma=1.5)
    rr, cc = np.nonzero(edges)
    d = np.hypot(rr - 47.3, cc - 50.6)
    on_wall = np.abs(d - 12.0) <= 1.5
    assert on_wall.mean() > 0.95  # noise-derived thresholds: no noise edges
    assert on_wall.sum() > 0.8 * 2 * np.pi * 12  # the whole circumference


def test_linking_closes_gaps_and_region_growing_fills():
    img, frac = disc_image()
    edges = canny_edges(img, sigma=1.0)
    # cut three gaps of 2-3 pixels into the contour
    rr, cc = np.nonzero(edges)
    ang = np.arctan2(rr - 47.3, cc - 50.6)
    cut = edges.copy()
    for a0 in (0.3, 2.2, -1.9):
        cut[rr[np.abs(ang - a0) < 0.12], cc[np.abs(ang - a0) < 0.12]] = False
    with pytest.raises(SegmentationError, match="not closed"):
        fill_from_seed(cut, (47, 50))
    linked = link_edges(cut, img, sigma=1.0, max_gap=5.0)
    region = fill_from_seed(linked, (47, 50))
    area = region.sum()
    assert abs(area - np.pi * 12**2) < 0.12 * np.pi * 12**2
    # bridging alone cannot close multi-pixel gaps; similarity linking does
    assert not np.array_equal(bridge_gaps(cut), linked)


def test_fill_seed_errors():
    e = np.zeros((20, 20), bool)
    e[5, 5:15] = e[14, 5:15] = e[5:15, 5] = e[5:15, 14] = True
    assert fill_from_seed(e, (9, 9)).sum() == 100  # 8x8 inside + the 36 contour pixels
    with pytest.raises(SeedError):
        fill_from_seed(e, (5, 7))  # on the contour
    with pytest.raises(SeedError):
        fill_from_seed(e, (30, 3))
    with pytest.raises(SegmentationError):
        fill_from_seed(e, (1, 1))  # outside the contour: reaches the border


def test_region_grow_band_and_errors():
    img, frac = disc_image()
    reg = region_grow(img, (47, 50), low=550.0)
    assert np.array_equal(reg, img >= 550.0)
    with pytest.raises(SeedError, match="not in the bright region"):
        region_grow(img, (2, 2), low=550.0)
    with pytest.raises(SeedError):
        region_grow(img, (200, 2), low=550.0)
    vol = np.zeros((5, 6, 7))
    vol[1:4, 1:5, 1:6] = 1
    assert region_grow(vol, (2, 2, 2), 0.5).sum() == 3 * 4 * 5


@settings(max_examples=25, deadline=None)
@given(
    a=st.floats(6.0, 20.0),
    ratio=st.floats(1.0, 1.8),
    angle=st.floats(0.0, np.pi),
    sr=st.floats(0.5, 1.5),
    sc=st.floats(0.5, 1.5),
)
def test_section_properties_ellipse(a, ratio, angle, sr, sc):
    """Area, centroid and axes of digitised ellipses (anisotropic pixels) against the exact
    values: area within 3 % plus the pixel-counting error along the outline (a fraction of a
    pixel per pixel of perimeter: it dominates for small ellipses), axes within one pixel."""
    b = a / ratio
    n = int(np.ceil(2.6 * a / min(sr, sc))) + 4
    rr, cc = np.mgrid[:n, :n].astype(float)
    c0 = np.array([n / 2 + 0.3, n / 2 - 0.2])
    y, x = (rr - c0[0]) * sr, (cc - c0[1]) * sc
    u = x * np.cos(angle) + y * np.sin(angle)
    v = -x * np.sin(angle) + y * np.cos(angle)
    mask = (u / a) ** 2 + (v / b) ** 2 <= 1
    p = section_properties(mask, (sr, sc))
    perimeter = np.pi * (3 * (a + b) - np.sqrt((3 * a + b) * (a + 3 * b)))  # Ramanujan
    assert abs(p.area_mm2 - np.pi * a * b) <= 0.03 * np.pi * a * b + 0.15 * perimeter * max(sr, sc)
    assert np.allclose(p.centroid_rc, c0, atol=0.5)
    px = max(sr, sc)
    assert abs(p.d_max_mm - 2 * a) <= px and abs(p.d_min_mm - 2 * b) <= px
    # a digitised convex shape loses solidity along its outline: about a pixel per minor radius
    assert 0.9 - 0.5 * px / b <= p.solidity <= 1.0


def test_section_properties_errors():
    with pytest.raises(SegmentationError):
        section_properties(np.zeros((5, 5), bool))
    with pytest.raises(InputError):
        section_properties(np.ones((5, 5), bool), spacing=(0.0, 1.0))
    with pytest.raises(InputError):
        section_properties(np.ones((5, 5, 5), bool))


def test_two_touching_discs_solidity_low():
    m = np.zeros((60, 90), bool)
    rr, cc = np.mgrid[:60, :90]
    m |= np.hypot(rr - 30, cc - 25) <= 15
    m |= np.hypot(rr - 30, cc - 56) <= 15
    assert section_properties(m).solidity < 0.9


def test_segment_cross_section_pipeline_anisotropic():
    sp = (0.7, 1.1)
    img, frac = disc_image(spacing=sp, noise=15.0, radius_mm=12.5, shape=(110, 80), centre=(55.2, 40.4))
    mask, props = segment_cross_section(img, (55, 40), spacing=sp, sigma=1.5)
    true_area = np.pi * 12.5**2
    # contour pixels are included (the reference's output): up to ~one pixel ring too big
    assert true_area * 0.95 <= props.area_mm2 <= true_area * 1.15
    assert np.allclose(props.centroid_rc, (55.2, 40.4), atol=0.3)
    assert abs(props.d_max_mm - 25.0) < 1.6 and abs(props.d_min_mm - 25.0) < 1.6


def test_bad_slices():
    with pytest.raises(InputError):
        canny_edges(np.zeros((2, 2)))
    with pytest.raises(InputError):
        canny_edges(np.full((10, 10), np.nan))
