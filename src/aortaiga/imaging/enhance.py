"""Contrast enhancement of slices (the reference's §3.3.2 / §4.1.1): min-max scaling, gamma
correction, global histogram equalization and adaptive equalization (CLAHE), and a figure that
puts each result's histogram beside the original's.

All functions take plain numpy arrays (any shape, any real dtype) and return float64 arrays;
nothing here knows about LPS coordinates. The reference scales its 12/16-bit data to [0, 255]
first (:func:`minmax_scale`) and then chooses gamma correction.
"""

from __future__ import annotations

import os

import numpy as np
import numpy.typing as npt
from jaxtyping import Float, Real

from .._atomic import atomic_path
from ..errors import InputError

__all__ = [
    "minmax_scale",
    "gamma_correction",
    "equalize_histogram",
    "equalize_adaptive",
    "enhancement_figure",
]


def _as_float_image(image, name: str = "image") -> np.ndarray:
    arr = np.asarray(image)
    if arr.size == 0 or arr.ndim < 2:
        raise InputError(f"{name} must be an array with at least 2 dimensions, got shape {arr.shape}")
    if not np.issubdtype(arr.dtype, np.number) or np.iscomplexobj(arr):
        raise InputError(f"{name} must hold real numbers, got dtype {arr.dtype}")
    arr = arr.astype(np.float64)
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name} holds NaN or infinite values; mask or replace them first")
    return arr


def minmax_scale(
    image: Real[npt.ArrayLike, " *shape"], out_range: tuple[float, float] = (0.0, 255.0)
) -> Float[np.ndarray, " *shape"]:
    """Linear min-max scaling ("normalization", reference §4.1.1): ``lo + (x - min)/(max - min)
    * (hi - lo)``.

    Args:
        image: array of any shape (>= 2D).
        out_range: ``(lo, hi)`` of the result; the reference uses ``(0, 255)``.

    Returns:
        float64 array of the same shape in ``[lo, hi]``; a constant image maps to ``lo``.
    """
    arr = _as_float_image(image)
    lo, hi = (float(v) for v in out_range)
    if not hi > lo:
        raise InputError(f"out_range must be (lo, hi) with hi > lo, got {out_range}")
    mn, mx = float(arr.min()), float(arr.max())
    if mx == mn:
        return np.full_like(arr, lo)
    return lo + (hi - lo) * ((arr - mn) / (mx - mn))  # x = max gives exactly hi


def gamma_correction(
    image: Real[npt.ArrayLike, " *shape"], gamma: float, in_range: tuple[float, float] | None = None
) -> Float[np.ndarray, " *shape"]:
    """Gamma correction ``I' = L * (I / L) ** gamma`` (reference §3.3.2, with ``L`` the top of
    the intensity range).

    ``gamma < 1`` brightens dark images (the reference's dark MRA histograms), ``gamma > 1``
    darkens; ``gamma = 1`` is the identity.

    Args:
        image: array (>= 2D).
        gamma: positive exponent.
        in_range: ``(lo, hi)`` intensity range mapped to ``[0, 1]`` before the power law and
            back afterwards; default ``(min, max)`` of the image, so the result stays in the
            input's range.

    Returns:
        float64 array of the same shape and range.
    """
    arr = _as_float_image(image)
    if not (np.isfinite(gamma) and gamma > 0):
        raise InputError(f"gamma must be a positive finite number, got {gamma}")
    lo, hi = (float(arr.min()), float(arr.max())) if in_range is None else map(float, in_range)
    if not hi > lo:
        return arr.copy()
    unit = np.clip((arr - lo) / (hi - lo), 0.0, 1.0)
    return lo + (hi - lo) * unit**gamma


def equalize_histogram(
    image: Real[npt.ArrayLike, " *shape"],
    nbins: int = 256,
) -> Float[np.ndarray, " *shape"]:
    """Global histogram equalization (reference §3.3.2: ``T(k) = (L-1) * CDF(k)``), via
    :func:`skimage.exposure.equalize_hist`.

    Returns:
        float64 array in ``[0, 1]`` of the same shape.
    """
    from skimage import exposure

    arr = _as_float_image(image)
    if int(nbins) < 2:
        raise InputError(f"nbins must be >= 2, got {nbins}")
    if arr.max() == arr.min():
        return np.zeros_like(arr)
    return np.asarray(exposure.equalize_hist(arr, nbins=int(nbins)), dtype=np.float64)


def equalize_adaptive(
    image: Real[npt.ArrayLike, " *shape"],
    kernel_size: int | tuple[int, ...] | None = None,
    clip_limit: float = 0.01,
    nbins: int = 256,
) -> Float[np.ndarray, " *shape"]:
    """Contrast-limited adaptive histogram equalization (CLAHE; Zuiderveld 1994) via
    :func:`skimage.exposure.equalize_adapthist`.

    Args:
        image: 2D or 3D array.
        kernel_size: size in pixels of the contextual regions; default 1/8 of each dimension
            (scikit-image's default), i.e. derived from the image size.
        clip_limit: histogram clip limit in ``(0, 1]`` (higher = more contrast).
        nbins: number of histogram bins.

    Returns:
        float64 array in ``[0, 1]`` of the same shape.
    """
    from skimage import exposure

    arr = _as_float_image(image)
    if arr.ndim not in (2, 3):
        raise InputError(f"CLAHE works on 2D or 3D images, got shape {arr.shape}")
    if not (0 < clip_limit <= 1):
        raise InputError(f"clip_limit must lie in (0, 1], got {clip_limit}")
    unit = minmax_scale(arr, (0.0, 1.0))
    return np.asarray(
        exposure.equalize_adapthist(unit, kernel_size=kernel_size, clip_limit=clip_limit, nbins=int(nbins)),
        dtype=np.float64,
    )


def enhancement_figure(
    image: Real[npt.ArrayLike, "rows cols"],
    path: str | os.PathLike,
    gamma: float = 0.6,
    title: str | None = None,
    dpi: int = 110,
) -> os.PathLike:

    """Write a figure (PNG/PDF/SVG by extension) with the original slice and its gamma-corrected,
    globally equalized and CLAHE-equalized versions, each with its histogram beside the
    original's histogram (reference Figs. 4.2-4.5). Written atomically.

    Args:
        image: one 2D slice.
        path: output file; the format follows the extension.
        gamma: the gamma of the gamma-corrected panel.
        title: optional figure title (never put patient identifiers here).
        dpi: resolution.

    Returns:
        ``path``.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    arr = _as_float_image(image)
    if arr.ndim != 2:
        raise InputError(f"enhancement_figure needs one 2D slice, got shape {arr.shape}")
    base = minmax_scale(arr, (0.0, 1.0))
    results = [
        ("original (min-max scaled)", base),
        (f"gamma correction (gamma={gamma:g})", gamma_correction(base, gamma, (0.0, 1.0))),
        ("histogram equalization", equalize_histogram(base)),
        ("adaptive equalization (CLAHE)", equalize_adaptive(base)),
    ]
    fig = Figure(figsize=(9.0, 2.6 * len(results)))
    bins = np.linspace(0.0, 1.0, 65)
    h0, _ = np.histogram(base, bins=bins)
    for i, (name, img) in enumerate(results):
        ax_img = fig.add_subplot(len(results), 2, 2 * i + 1)
        ax_img.imshow(img, cmap="gray", vmin=0.0, vmax=1.0, interpolation="nearest")
        ax_img.set_title(name, fontsize=9)
        ax_img.set_axis_off()
        ax_h = fig.add_subplot(len(results), 2, 2 * i + 2)
        h, _ = np.histogram(img, bins=bins)
        centres = 0.5 * (bins[1:] + bins[:-1])
        ax_h.bar(centres, h, width=bins[1] - bins[0], color="tab:blue", alpha=0.7, label="result")
        ax_h.step(centres, h0, where="mid", color="k", lw=1.0, label="original")
        ax_h.set_xlim(0.0, 1.0)
        ax_h.set_xlabel("intensity (scaled to [0, 1])", fontsize=8)
        ax_h.set_ylabel("pixels", fontsize=8)
        ax_h.tick_params(labelsize=7)
        ax_h.legend(fontsize=7)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format=os.path.splitext(os.fspath(path))[1].lstrip(".") or "png")
    return path
