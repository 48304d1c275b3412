"""Enhancement: min-max scaling, gamma correction, histogram equalization, CLAHE and the
histogram figure."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from aortaiga.errors import InputError
from aortaiga.imaging.enhance import (
    enhancement_figure,
    equalize_adaptive,
    equalize_histogram,
    gamma_correction,
    minmax_scale,
)


def dark_slice(seed=0):
    """A dark MRA-like slice: most pixels in the lower quarter, a bright disc."""
    rng = np.random.default_rng(seed)
    img = rng.gamma(2.0, 120.0, size=(96, 128))
    rr, cc = np.mgrid[:96, :128]
    img[np.hypot(rr - 40, cc - 70) < 12] += 2500.0
    return np.clip(img, 0, 4095).astype(np.uint16)


@settings(max_examples=40, deadline=None)
@given(arrays(np.float64, (7, 9), elements=st.floats(-1e6, 1e6)), st.floats(-100, 100), st.floats(1, 500))
def test_minmax_scale_range_and_order(img, lo, width):
    out = minmax_scale(img, (lo, lo + width))
    if img.max() == img.min():
        assert np.all(out == lo)
        return
    assert np.isclose(out.min(), lo) and np.isclose(out.max(), lo + width)
    # affine: order and ratios of differences are kept
    i, j = np.unravel_index(np.argmax(img), img.shape), np.unravel_index(np.argmin(img), img.shape)
    assert out[i] >= out[j]
    expected = lo + (img - img.min()) / (img.max() - img.min()) * width
    assert np.allclose(out, expected, rtol=1e-12, atol=1e-9 * width)


def test_minmax_reference_8bit():
    img = dark_slice()
    out = minmax_scale(img)
    assert out.min() == 0 and out.max() == 255
    with pytest.raises(InputError):
        minmax_scale(img, (5, 5))


def test_gamma_formula_and_properties():
    x = np.arange(256, dtype=float).reshape(16, 16)
    # the reference's formula I' = 255 (I / 255)^gamma on an 8-bit image
    assert np.allclose(gamma_correction(x, 0.5, (0, 255)), 255 * (x / 255) ** 0.5, rtol=1e-14)
    assert np.allclose(gamma_correction(x, 1.0), x)
    img = dark_slice().astype(float)
    bright = gamma_correction(img, 0.5)
    assert bright.mean() > img.mean() and np.isclose(bright.min(), img.min()) and np.isclose(bright.max(), img.max())
    assert gamma_correction(img, 2.0).mean() < img.mean()
    with pytest.raises(InputError):
        gamma_correction(img, 0.0)
    with pytest.raises(InputError):
        gamma_correction(np.array([[np.nan, 1.0], [2.0, 3.0]]), 0.5)


def test_equalize_histogram_flattens():
    img = dark_slice()
    out = equalize_histogram(img)
    assert 0.0 <= out.min() and out.max() <= 1.0
    # the equalized CDF is close to the identity (T(k) = (L - 1) CDF(k) of §3.3.2)
    q = np.quantile(out, [0.1, 0.25, 0.5, 0.75, 0.9])
    assert np.allclose(q, [0.1, 0.25, 0.5, 0.75, 0.9], atol=0.05)
    # monotone: order of intensities is kept
    order = np.argsort(img.ravel(), kind="stable")
    assert np.all(np.diff(out.ravel()[order]) >= -1e-12)


def test_clahe_raises_local_contrast():
    rng = np.random.default_rng(1)
    img = np.full((128, 128), 100.0)
    img[:, 64:] = 1000.0  # a bright half
    img[20:40, 10:30] += 20.0  # a faint low-contrast square in the dark half
    img += rng.normal(0, 1, img.shape)
    glob = minmax_scale(img, (0, 1))
    out = equalize_adaptive(img, kernel_size=32, clip_limit=0.02)
    assert 0 <= out.min() and out.max() <= 1
    c_before = glob[20:40, 10:30].mean() - glob[45:65, 10:30].mean()
    c_after = out[20:40, 10:30].mean() - out[45:65, 10:30].mean()
    assert c_after > 2 * c_before
    with pytest.raises(InputError):
        equalize_adaptive(img, clip_limit=0)


def test_enhancement_figure(tmp_path):
    import matplotlib.image as mpimg

    path = tmp_path / "fig" / "enhance.png"
    enhancement_figure(dark_slice(), path, gamma=0.6)
    assert path.is_file()
    png = mpimg.imread(path)
    assert png.ndim == 3 and png.shape[0] > 400 and png.shape[1] > 400
    assert png.std() > 0.05  # not blank
    assert [p.name for p in path.parent.iterdir()] == ["enhance.png"]  # no temporary left
    with pytest.raises(InputError):
        enhancement_figure(np.zeros((3, 4, 5)), tmp_path / "x.png")
