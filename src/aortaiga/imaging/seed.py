"""Automatic seed: find the descending aorta on a low axial slice when the user gives no seed.

The descending thoracic aorta is, on axial slices below the arch, a bright (contrast-filled),
round, homogeneous disc of 12-40 mm diameter that persists from slice to slice at almost the
same position, to the patient's left of the midline (+x in LPS) and beside the spine. The
candidate search below scores connected bright regions on several low slices by exactly these
properties; every size is in mm (derived from the voxel spacing), and the brightness threshold
comes from the slice's own histogram (the Otsu thresholds of the tissue within the body, each
examined), so it works for MR (blood bright, bone dark) and CT (bone brighter than blood: bone is rejected by
the brighter cortex around its marrow, not by a global threshold).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy import ndimage
from skimage.filters import threshold_otsu
from skimage.measure import label, regionprops

from ..errors import SeedError
from .volume import Volume

__all__ = ["find_descending_aorta_seed"]


class _Region(NamedTuple):
    """A candidate disc on one axial slice.

    Attributes:
        row, col: its centroid, pixel indices of the slice.
        diameter_mm: its area-equivalent diameter, mm.
        score: how aorta-like it is (solidity, roundness, homogeneity; higher is better).
    """

    row: float
    col: float
    diameter_mm: float
    score: float


def _bright_thresholds(img: np.ndarray) -> list[float]:
    """Thresholds that may separate blood from the tissue just darker than it, within the body
    (the pixels brighter than the slice's Otsu threshold, which leaves out air and lung): the
    body's two-class Otsu threshold and its two three-class ones. Which one does depends on
    the scan -- in CT two classes put soft tissue with the blood and the upper three-class
    threshold can separate bone from blood; in MR a large blood pool can make three classes
    split the blood itself -- so the candidates of each are examined."""
    from skimage.filters import threshold_multiotsu

    body = img > threshold_otsu(img)
    inside = img[body]
    if inside.size < 30 or float(inside.max()) == float(inside.min()):
        return []
    cuts = [float(threshold_otsu(inside))]
    try:
        cuts += [float(t) for t in threshold_multiotsu(inside, classes=3)]
    except ValueError:
        pass
    return sorted(set(cuts))


def _candidates(slice_img: np.ndarray, spacing_rc: np.ndarray, d_range_mm: tuple[float, float]):
    """Bright, compact, homogeneous regions on one axial slice that are not bone: list of
    :class:`_Region`.

    The region must be brighter than its surroundings all around (the median of a ring 2-6 mm
    beyond it below its own median; marrow is enclosed by a brighter cortex), compact
    (solidity >= 0.8; a dissected lumen is D-shaped, not round, so the eccentricity may reach
    0.85) and homogeneous (coefficient of variation of its intensity around its mean)."""
    sigma = 0.7 / spacing_rc  # ~0.7 mm of smoothing against noise, whatever the spacing
    img = ndimage.gaussian_filter(slice_img.astype(np.float64), sigma)
    out = []
    for level in _bright_thresholds(img):
        for cand in _regions(img, level, spacing_rc, d_range_mm):
            # the same region found at two thresholds counts once (the better-scored)
            same = [i for i, c in enumerate(out) if np.hypot(*((np.array(c[:2]) - cand[:2]) * spacing_rc)) < 0.5 * cand[2]]
            if not same:
                out.append(cand)
            elif cand[3] > out[same[0]][3]:
                out[same[0]] = cand
    return out


def _regions(img, level, spacing_rc, d_range_mm) -> list:
    """Candidates among the regions brighter than ``level`` (see :func:`_candidates`)."""
    bright = ndimage.binary_opening(img > level, iterations=1)
    lab = label(bright)
    out = []
    r_mm = 0.5 * np.asarray(d_range_mm)
    a_min, a_max = np.pi * r_mm[0] ** 2, np.pi * r_mm[1] ** 2
    yy, xx = np.mgrid[: img.shape[0], : img.shape[1]]
    # Shape measures in mm (pixels may be far from square after an axial reformat).
    for reg in regionprops(lab, intensity_image=img, spacing=tuple(float(v) for v in spacing_rc)):
        if not (a_min <= reg.area <= a_max):
            continue
        ecc, sol = float(reg.eccentricity), float(reg.solidity)
        if sol < 0.8 or ecc > 0.85:
            continue
        vals = img[tuple(reg.coords.T)]
        med = float(np.median(vals))
        r0, c0 = np.mean(reg.coords, axis=0)  # pixel indices (regionprops' centroid is in mm here)
        d_mm = 2.0 * np.sqrt(reg.area / np.pi)
        rho = np.hypot((yy - r0) * spacing_rc[0], (xx - c0) * spacing_rc[1])
        ring = (rho > 0.5 * d_mm + 2.0) & (rho <= 0.5 * d_mm + 6.0)
        ring_vals = img[ring]
        if ring_vals.size < 8 or np.median(ring_vals) >= med or np.mean(ring_vals > med) > 0.25:
            continue  # not brighter than all around it: bone marrow in its cortex, or a rim
        mad = float(np.median(np.abs(vals - med)))
        cv = 1.4826 * mad / max(med - float(np.median(ring_vals)), 1e-9)
        score = sol * (1.0 - 0.5 * ecc) / (1.0 + 5.0 * cv)
        out.append(_Region(r0, c0, d_mm, score))
    return out


def _chain(cand, i0, order, per_slice, sp) -> list:
    """``(slice, candidate)`` of ``cand`` and of the candidates linked to it on the probe slices
    above it (``order[i0 + 1:]``), following the tube; a missing slice is bridged, two end the
    chain."""
    chain = [(order[i0], cand)]
    last_k, (r0, c0, d0, _) = order[i0], cand
    i, misses = i0 + 1, 0
    while i < len(order) and misses < 2:
        k = order[i]
        dz = abs(k - last_k) * sp[0]
        tol = max(0.5 * d0, 1.0 * dz)
        near = [c for c in per_slice[k] if np.hypot((c[0] - r0) * sp[1], (c[1] - c0) * sp[2]) <= tol
                and 0.6 < c[2] / d0 < 1.6]
        if near:
            nxt = min(near, key=lambda c: np.hypot((c[0] - r0) * sp[1], (c[1] - c0) * sp[2]))
            chain.append((k, nxt))
            last_k, (r0, c0, d0, _) = k, nxt
            misses = 0
        else:
            misses += 1
        i += 1
    return chain


def find_descending_aorta_seed(
    volume: Volume,
    lower_fraction: float = 0.45,
    n_probe_slices: int = 9,
    diameter_range_mm: tuple[float, float] = (12.0, 40.0),
    *,
    above_edge: bool = False,
) -> np.ndarray:
    """Return an LPS point (mm) inside the descending aorta on a low axial slice.

    Args:
        volume: an axial stack (axis 0 inferior -> superior; see ``to_axial``).
        lower_fraction: search the slices in this lower fraction of the stack (then up to 0.6
            and 0.75 of it where the lower part shows no persistent region).
        n_probe_slices: how many slices of that range to examine.
        diameter_range_mm: plausible diameters of the descending aorta.
        above_edge: return the lowest point of the found tube at least one of its diameters above
            the stack's lower edge, instead of its lowest point (which may lie on the stack's
            second slice, where tracking can end at the field's edge both ways at once; the
            pipeline asks for this point when the lowest one gave no path).

    Raises:
        SeedError: when no slice shows a persistent bright round region (give ``--seed``).
    """
    arr = np.asarray(volume.array)
    n = arr.shape[0]
    if n < 3:
        raise SeedError("the volume has fewer than 3 axial slices: cannot look for a seed; give --seed")
    # A field that reaches far below the aorta's end in the image (a thoracic label drawn into
    # an abdominal field, a scan cut above the bifurcation) leaves too few low slices with the
    # aorta in them: look higher, up to three quarters of the stack (still below the arch in a
    # thoracic field), only when the lower part finds nothing.
    for fraction in sorted({lower_fraction, max(lower_fraction, 0.6), max(lower_fraction, 0.75)}):
        found = _seed_on_low_slices(volume, arr, fraction, n_probe_slices, diameter_range_mm, above_edge)
        if found is not None:
            return found
    raise SeedError(
        "could not find the descending aorta automatically (no persistent bright round region "
        "on the low axial slices); give a seed inside it with --seed X Y Z (LPS mm) or --seed-voxel"
    )


def _seed_on_low_slices(volume: Volume, arr: np.ndarray, lower_fraction: float, n_probe_slices: int,
                        diameter_range_mm, above_edge: bool) -> np.ndarray | None:
    """The best linked chain of candidates on probe slices of the lower ``lower_fraction`` of
    the stack: its lowest point (LPS mm), or None."""
    n = arr.shape[0]
    sp = volume.spacing
    hi = max(1, int(round(lower_fraction * (n - 1))))
    ks = np.unique(np.linspace(1, hi, min(n_probe_slices, hi)).round().astype(int))
    per_slice = {int(k): _candidates(arr[k], sp[1:], diameter_range_mm) for k in ks}
    order = sorted(per_slice)
    # Link candidates slice to slice: a tube appears on the next probe slice near the same
    # place (it may slant: up to 1 mm sideways per mm of height, the descending aorta of a
    # tortuous or rotated thorax) with a similar diameter; one probe slice may be missed.
    best = None
    for i0, k0 in enumerate(order):
        for cand in per_slice[k0]:
            chain = _chain(cand, i0, order, per_slice, sp)
            support = len(chain) - 1
            score = float(np.sum([c[3] for _, c in chain]))
            # Left of the midline (+x = larger column index in an LPS axial stack) is favoured.
            lateral = (cand[1] - arr.shape[2] / 2.0) * sp[2]
            total = (support + 1) * score * (1.5 if lateral > 0 else 1.0)
            if support >= max(1, len(per_slice) // 3) and (best is None or total > best[0]):
                best = (total, chain)
    if best is None:
        return None
    chain = best[1]
    if above_edge:  # the lowest point of the chain at least one diameter above the lower edge
        k, (r, c, _, _) = next(((k, cand) for k, cand in chain if k * sp[0] >= cand[2]), chain[-1])
    else:
        k, (r, c, _, _) = chain[0]
    return volume.index_to_lps([float(k), r, c])
