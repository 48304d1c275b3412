"""The reference's semi-automatic axial tracker (§4.1.3), as published, for comparison with
:func:`aortaiga.imaging.track.track_aorta`: per axial slice Canny -> edge linking -> region
growing inside the closed contour, seeded by the previous slice's centroid."""

from __future__ import annotations

import dataclasses
from typing import NamedTuple, Optional

import numpy as np
import numpy.typing as npt
from jaxtyping import Float
from scipy import ndimage

from ..errors import SeedError, SegmentationError, TrackingError
from ._track_volume import axial_stack, checked_seed, to_given_grid
from .segment import SectionProperties, canny_edges, link_edges, section_properties, segment_cross_section
from .track_result import SectionRecord, TrackingResult
from .volume import Volume

__all__ = ["track_aorta_reference"]


def _axial_section(image2d, seed_rc, spacing_rc, window_px):
    """The reference's per-slice pipeline (Canny -> linking -> fill) on a window around the
    seed; returns the section mask on the full slice, or None when the contour is open."""
    r0, c0 = (int(round(v)) for v in seed_rc)
    a0, b0 = max(r0 - window_px, 0), min(r0 + window_px + 1, image2d.shape[0])
    a1, b1 = max(c0 - window_px, 0), min(c0 + window_px + 1, image2d.shape[1])
    try:
        sub, _ = segment_cross_section(image2d[a0:b0, a1:b1], (r0 - a0, c0 - a1), spacing_rc)
    except (SegmentationError, SeedError):
        return None
    out = np.zeros(image2d.shape, bool)
    out[a0:b0, a1:b1] = sub
    return out


@dataclasses.dataclass(frozen=True, eq=False)
class _AxialStack:
    """The axial stack the reference runs on.

    Attributes:
        image: ``(K, R, C)`` float64 intensities.
        spacing_rc: ``(2,)`` in-slice spacing (row, column), mm.
        window_px: half width of the window each slice is segmented in, pixels.
        k_first, k_last: the slice range tracked.
    """

    image: np.ndarray
    spacing_rc: np.ndarray
    window_px: int
    k_first: int
    k_last: int

    def section(self, k: int, seed_rc):
        """The closed section of slice ``k`` around ``seed_rc`` (:func:`_axial_section`), or None."""
        return _axial_section(self.image[k], seed_rc, self.spacing_rc, self.window_px)


class _Sections:
    """The sections found so far: the mask, and per slice ``(segment, centroid_rc, area_mm2)``."""

    def __init__(self, shape, spacing_rc):
        self.mask = np.zeros(shape, bool)
        self.by_slice: dict[int, tuple[str, np.ndarray, float]] = {}
        self.spacing_rc = spacing_rc

    def record(self, k: int, sec: np.ndarray, segment: str) -> SectionProperties:
        p = section_properties(sec, self.spacing_rc)
        self.by_slice[k] = (segment, p.centroid_rc, p.area_mm2)
        self.mask[k] |= sec
        return p

    def order(self) -> list[int]:
        """Slices in path order: ascending from the lowest up, the arch, descending from K down."""
        cents = self.by_slice
        order = sorted(k for k in cents if cents[k][0] == "ascending")
        order += sorted(k for k in cents if cents[k][0] == "arch")
        order += sorted((k for k in cents if cents[k][0] == "descending"), reverse=True)
        return order


class _DescendingRun(NamedTuple):
    """The descending part (upwards from the seed slice): the convergence signal, the slices
    it was measured on, the arch slice K (or None), the last section's properties and seed."""

    convergence: list
    slices: list
    arch: Optional[int]
    last: Optional[SectionProperties]
    seed_rc: np.ndarray


def _descending(stack: _AxialStack, k0: int, seed_rc, sections: _Sections) -> _DescendingRun:
    """Upwards from slice ``k0``, each seed the previous centroid, until the contour opens or the
    centroid jumps (the first arch slice K)."""
    sp = stack.spacing_rc
    conv, conv_k, arch, prev = [0.0], [k0], None, None
    for k in range(k0, stack.k_last + 1):
        sec = stack.section(k, seed_rc)
        if sec is None:
            # the contour opened: the descending part ends here (the reference's K)
            arch = k if k > k0 + 4 else None
            break
        p = section_properties(sec, sp)
        if prev is not None:
            d = float(np.hypot(*((p.centroid_rc - prev.centroid_rc) * sp)))
            conv.append(d)
            conv_k.append(k)
            if len(conv) > 4 and d > 3.0 * float(np.median(conv[1:-1])) + 0.25 * np.sqrt(prev.area_mm2 / np.pi):
                arch = k
                break
        sections.record(k, sec, "descending")
        prev, seed_rc = p, p.centroid_rc
    return _DescendingRun(conv, conv_k, arch, prev, seed_rc)


def _band_centroid(stack: _AxialStack, arch: int, seed_rc) -> Optional[np.ndarray]:
    """Centroid (pixels) of the merged band on slice K: its closed section, or where that
    contour is open the largest closed region of the linked edges at the seed; None if none."""
    image = stack.image
    band = stack.section(arch, seed_rc)
    if band is None:  # open band contour: its centroid from the largest closed region near it
        band = ndimage.binary_fill_holes(link_edges(canny_edges(image[arch]), image[arch]))
        lab, nl = ndimage.label(band)
        band = lab == lab[int(round(seed_rc[0])), int(round(seed_rc[1]))] if nl else None
        if band is not None and not band.any():
            band = None
    return None if band is None else section_properties(band, stack.spacing_rc).centroid_rc


def _ascending(stack: _AxialStack, arch: int, seed_rc, sections: _Sections) -> None:
    """Downwards from below K to ``k_first`` while the section holds its seed."""
    s_rc = seed_rc
    for k in range(arch - 1, stack.k_first - 1, -1):
        sec = stack.section(k, s_rc)
        if sec is None or not sec[int(round(s_rc[0])), int(round(s_rc[1]))]:
            break
        s_rc = sections.record(k, sec, "ascending").centroid_rc


def _arch(stack: _AxialStack, arch: int, n_arch: int, axis_rc, max_radius_mm: float, sections: _Sections) -> None:
    """On ``n_arch`` slices from K up: label the closed contours, keep the one closest to the
    aortic axis ``axis_rc`` (the centroid on slice K) and smaller than a disc of twice
    ``max_radius_mm``."""
    sp, image = stack.spacing_rc, stack.image
    for k in range(arch, min(stack.k_last, arch + n_arch) + 1):
        e = link_edges(canny_edges(image[k]), image[k])
        lab, nl = ndimage.label(~e)
        best, best_d = None, np.inf
        for j in range(1, nl + 1):
            reg = lab == j
            if reg[0].any() or reg[-1].any() or reg[:, 0].any() or reg[:, -1].any():
                continue
            c = np.argwhere(reg).mean(axis=0)
            d = float(np.hypot(*((c - axis_rc) * sp)))
            if d < best_d and reg.sum() * sp[0] * sp[1] < np.pi * (2 * max_radius_mm) ** 2:
                best, best_d = reg, d
        if best is None:
            break
        sections.record(k, best | (ndimage.binary_dilation(best, np.ones((3, 3))) & e), "arch")


def track_aorta_reference(
    volume: Volume,
    seed_lps: Float[npt.ArrayLike, " 3"] | None = None,
    seed_index: Float[npt.ArrayLike, " 3"] | None = None,
    first_slice: int | None = None,
    last_slice: int | None = None,
    max_radius_mm: float = 25.0,

    arch_fraction: float = 0.17,
) -> TrackingResult:
    """The reference's semi-automatic axial algorithm (§4.1.3), for comparison with
    :func:`~aortaiga.imaging.track.track_aorta`.

    Descending part upwards from the seed slice (each seed = the previous centroid; per slice
    Canny -> edge linking -> region growing inside the closed contour); the first arch slice
    ``K`` where the distance between consecutive centroids jumps; the ascending seed by the
    symmetry construction (the previous centroid reflected through the centroid on slice K);
    the ascending part downwards from K to ``first_slice``; the arch: on ``arch_fraction`` of
    the slices above K (the reference's 17 %), the closed contours are labelled and the one
    whose centroid is closest to the aortic axis (the centroid on slice K) is kept.

    Returns:
        :class:`~aortaiga.imaging.track_result.TrackingResult` (``path_lps``: ascending
        centroids from the lowest slice up, then the arch and the descending centroids from K
        down to the seed; ``lumen_level``: estimated from the mask).

    Raises:
        InputError, SeedError, TrackingError: as :func:`~aortaiga.imaging.track.track_aorta`.
    """
    seed = checked_seed(volume, seed_lps, seed_index, "track_aorta_reference")
    ax = axial_stack(volume)
    arr = np.asarray(ax.array, np.float64)
    sp = ax.spacing
    n = ax.shape[0]
    k_first = 0 if first_slice is None else max(0, int(first_slice))
    k_last = n - 1 if last_slice is None else min(n - 1, int(last_slice))
    stack = _AxialStack(arr, sp[1:], int(np.ceil(2.0 * max_radius_mm / min(sp[1:]))), k_first, k_last)
    k0, r0, c0 = ax.lps_to_index(seed)
    sections = _Sections(arr.shape, sp[1:])
    run = _descending(stack, int(round(k0)), np.array([r0, c0]), sections)
    if run.last is None:
        raise TrackingError("the reference pipeline found no closed contour at the seed")
    if run.arch is not None:
        # K: the merged band; the ascending seed by the symmetry construction
        cK = _band_centroid(stack, run.arch, run.seed_rc)
        if cK is not None:
            _ascending(stack, run.arch, 2.0 * cK - run.last.centroid_rc, sections)
            _arch(stack, run.arch, int(np.ceil(arch_fraction * n)), cK, max_radius_mm, sections)
    return _reference_result(volume, ax, arr, sections, run)


def _reference_result(volume: Volume, ax: Volume, image: np.ndarray, sections: _Sections,
                      run: _DescendingRun) -> TrackingResult:
    """The :class:`TrackingResult` of the sections found (records in path order)."""
    records, path = [], []
    for i, k in enumerate(sections.order()):
        segment, c_rc, area = sections.by_slice[k]
        c = ax.index_to_lps([float(k), c_rc[0], c_rc[1]])
        path.append(c)
        records.append(SectionRecord(i, segment, c, np.array([0.0, 0.0, 1.0]), area, 0.0, 0.0, 0.0, 0.0, float(k)))
    from .surface import estimate_lumen_level

    try:
        level = estimate_lumen_level(image, sections.mask)
    except Exception:  # noqa: BLE001 - a degenerate mask has no level; report NaN
        level = float("nan")
    return TrackingResult(
        mask=to_given_grid(sections.mask, ax, volume),
        records=tuple(records),
        path_lps=np.array(path),
        radius_mm=np.sqrt(np.array([r.area_mm2 for r in records]) / np.pi),
        convergence=np.asarray(run.convergence),
        convergence_slices=np.asarray(run.slices),
        arch_slice=run.arch,
        lumen_level=level,
        volume=ax,
        stop_reasons=("reference", "reference"),
    )
