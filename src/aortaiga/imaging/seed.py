"""Automatic seed: find the descending aorta on a low axial slice when the user gives no seed.

The descending thoracic aorta is, on axial slices below the arch, a bright (contrast-filled),
round, homogeneous disc of 12-40 mm diameter that persists from slice to slice at almost the
same position, to the patient's left of the midline (+x in LPS) and beside the spine. The
candidate search below scores connected bright regions on several low slices by exactly these
properties; every size is in mm (derived from the voxel spacing), and the brightness threshold
comes from the slice's own histogram (Otsu), so it works for MR (blood bright, bone dark) and
CT (bone brighter than blood: bone is rejected by its inhomogeneity and shape, not by a
global threshold).
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage
from skimage.filters import threshold_otsu
from skimage.measure import label, regionprops

from ..errors import SeedError
from .volume import Volume

__all__ = ["find_descending_aorta_seed"]


def _candidates(slice_img: np.ndarray, spacing_rc: np.ndarray, d_range_mm: tuple[float, float]):
    """Bright round homogeneous discs on one axial slice: list of (row, col, d_mm, score)."""
    sigma = 0.7 / spacing_rc  # ~0.7 mm of smoothing against noise, whatever the spacing
    img = ndimage.gaussian_filter(slice_img.astype(np.float64), sigma)
    body = img > threshold_otsu(img)
    inside = img[body]
    if inside.size < 10:
        return []
    # Bright structures within the body: Otsu again on the body's intensities.
    level = threshold_otsu(inside)
    bright = img > level
    bright = ndimage.binary_opening(bright, iterations=1)
    lab = label(bright)
    out = []
    r_mm = 0.5 * np.asarray(d_range_mm)
    a_min, a_max = np.pi * r_mm[0] ** 2, np.pi * r_mm[1] ** 2
    # Shape measures in mm (pixels may be far from square after an axial reformat).
    for reg in regionprops(lab, intensity_image=img, spacing=tuple(float(v) for v in spacing_rc)):
        if not (a_min <= reg.area <= a_max):
            continue
        vals = img[tuple(reg.coords.T)]
        cv = float(np.std(vals) / max(abs(np.mean(vals)), 1e-9))
        ecc = float(reg.eccentricity)
        sol = float(reg.solidity)
        if sol < 0.85 or ecc > 0.75:
            continue
        d_mm = 2.0 * np.sqrt(reg.area / np.pi)
        score = sol * (1.0 - ecc) / (1.0 + 5.0 * cv)
        r0, c0 = np.mean(reg.coords, axis=0)  # pixel indices (regionprops' centroid is in mm here)
        out.append((r0, c0, d_mm, score))
    return out


def find_descending_aorta_seed(
    volume: Volume,
    lower_fraction: float = 0.45,
    n_probe_slices: int = 9,
    diameter_range_mm: tuple[float, float] = (12.0, 40.0),
) -> np.ndarray:
    """Return an LPS point (mm) inside the descending aorta on a low axial slice.

    Args:
        volume: an axial stack (axis 0 inferior -> superior; see ``to_axial``).
        lower_fraction: search the slices in this lower fraction of the stack.
        n_probe_slices: how many slices of that range to examine.
        diameter_range_mm: plausible diameters of the descending aorta.

    Raises:
        SeedError: when no slice shows a persistent bright round region (give ``--seed``).
    """
    arr = np.asarray(volume.array)
    n = arr.shape[0]
    if n < 3:
        raise SeedError("the volume has fewer than 3 axial slices: cannot look for a seed; give --seed")
    sp = volume.spacing
    hi = max(1, int(round(lower_fraction * (n - 1))))
    ks = np.unique(np.linspace(1, hi, min(n_probe_slices, hi)).round().astype(int))
    per_slice = {int(k): _candidates(arr[k], sp[1:], diameter_range_mm) for k in ks}
    # Link candidates across probe slices: a tube appears at nearly the same place on each.
    best = None
    all_cands = [(k, c) for k, cs in per_slice.items() for c in cs]
    for k0, c0 in all_cands:
        r0, c0c, d0, s0 = c0
        support, score = 0, s0
        for k, cs in per_slice.items():
            if k == k0:
                continue
            tol_mm = max(0.5 * d0, abs(k - k0) * sp[0] * 0.35)  # allow the aorta to slant
            for r, c, d, s in cs:
                dist = np.hypot((r - r0) * sp[1], (c - c0c) * sp[2])
                if dist <= tol_mm and 0.6 < d / d0 < 1.6:
                    support += 1
                    score += s
                    break
        # Left of the midline (+x = larger column index in an LPS axial stack) is favoured.
        lateral = (c0c - arr.shape[2] / 2.0) * sp[2]
        total = (support + 1) * score * (1.5 if lateral > 0 else 1.0)
        if support >= max(1, len(per_slice) // 3) and (best is None or total > best[0]):
            best = (total, k0, r0, c0c)
    if best is None:
        raise SeedError(
            "could not find the descending aorta automatically (no persistent bright round region "
            "on the low axial slices); give a seed inside it with --seed X Y Z (LPS mm) or --seed-voxel"
        )
    _, k, r, c = best
    return volume.index_to_lps([float(k), r, c])
