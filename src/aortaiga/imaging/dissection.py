"""An aortic dissection in one cross-section: two lumina of one tube, parted by a flap.

In a dissection the intima tears and a flap of soft tissue (1--3 mm) divides the aortic lumen
into a true and a false lumen. In arterial-phase CT and MR angiograms the true lumen is the
brighter one (the false lumen fills late and slowly); both are enhanced, and together they fill
the aorta's round outline: two compact regions of different enhancement inside one section of
the tube's own size (a flap thinner than the voxels need not be resolved for that).

:func:`find_flap` looks for this in one plane perpendicular to the path. Plain arrays in, a
:class:`FlapSplit` (or ``None``) out; the tracker (:mod:`aortaiga.imaging.track`) decides when
the path enters and leaves the brighter lumen.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy import ndimage

from ..errors import InputError
from .tube_section import _THETA, N_RAYS, _polygon_mask

__all__ = ["FlapSplit", "find_flap", "ENHANCED_FRACTION", "MIN_STEP"]

#: A false lumen counts as lumen when its enhancement over the background is at least this
#: fraction of the true lumen's (below it, it is thrombosed or unenhanced: nothing to follow).
ENHANCED_FRACTION = 0.3
#: The two lumina's levels differ by at least this fraction of the contrast (the false lumen
#: fills later: in arterial-phase CTA it is typically 20-50 % less enhanced).
MIN_STEP = 0.2
#: The brighter lumen holds at least this fraction of the pair's area (a compressed true lumen
#: may be small) ...
MIN_SHARE = 0.08
#: ... and the dimmer at least this one (a smaller dim region inside the outline is the partial
#: volume of an off-centre outline, inflow or a chamber beyond the root, not a false lumen).
MIN_FALSE_SHARE = 0.25

#: Each lumen is at least this many pixels across somewhere (the rim that the partial volume
#: leaves along the wall is one or two).
MIN_THICKNESS_PX = 2.5


@dataclasses.dataclass(frozen=True, eq=False)
class FlapSplit:
    """Two lumina parted by a flap in one plane (pixel units are the plane's, mm where named).

    Attributes:
        lumina: ``(true, false)`` bool ``(m, m)`` masks: the brighter lumen first.
        centroids: ``(2, 2)`` fractional pixel (row, col) centroids, in the same order.
        whole_centroid: ``(2,)`` centroid of the whole aorta: the enhanced region holding both
            lumina, within 1.3 outline radii of the given centre.
        whole_area_mm2: that region's area.
        areas_mm2: ``(2,)`` pixel-counted areas.
        intensity: ``(2,)`` median intensity of each lumen's core.
        union_area_mm2: area of the enhanced pixels inside the outline (both lumina).
        flap_mm: the closest distance between the two lumina (mm): the flap, blurred.
        profile_mm: ``(48,)`` radii (mm) of the brighter lumen about its centroid along the
            tube-section rays (:mod:`aortaiga.imaging.tube_section` angles).
    """

    lumina: tuple
    centroids: np.ndarray
    whole_centroid: np.ndarray
    whole_area_mm2: float
    areas_mm2: np.ndarray
    intensity: np.ndarray
    union_area_mm2: float
    flap_mm: float
    profile_mm: np.ndarray


def _radial_profile(mask: np.ndarray, centre_rc, step_mm: float) -> np.ndarray:
    """Farthest extent (mm) of ``mask`` from ``centre_rc`` along each of the 48 rays, walking
    out until the ray leaves the mask."""
    r = np.arange(0.0, float(max(mask.shape)), 0.25)
    rr = centre_rc[0] + r[None, :] * np.cos(_THETA)[:, None]
    cc = centre_rc[1] + r[None, :] * np.sin(_THETA)[:, None]
    ri = np.clip(np.rint(rr).astype(int), 0, mask.shape[0] - 1)
    ci = np.clip(np.rint(cc).astype(int), 0, mask.shape[1] - 1)
    inside = mask[ri, ci] & (rr >= 0) & (rr <= mask.shape[0] - 1) & (cc >= 0) & (cc <= mask.shape[1] - 1)
    first_out = np.argmax(~inside, axis=1)
    first_out[inside.all(axis=1)] = len(r) - 1
    return np.maximum(r[np.maximum(first_out - 1, 0)] + 0.5, 0.5) * step_mm


def _class_pairs(sm, enhanced):
    """Candidate ``(brighter, dimmer)`` pixel classes of the enhanced pixels: Otsu's two classes
    (a flap the voxels do not resolve: true and false lumen), then the upper two of three
    multi-Otsu classes (a resolved flap, with the partial volume about it, is the third)."""
    from skimage.filters import threshold_multiotsu, threshold_otsu

    v = sm[enhanced]
    t = float(threshold_otsu(v))
    yield enhanced & (sm > t), enhanced & (sm <= t)
    try:
        t1, t2 = (float(x) for x in threshold_multiotsu(v, classes=3))
    except ValueError:  # too few distinct values
        return
    yield enhanced & (sm > t2), enhanced & (sm > t1) & (sm <= t2)


def _lumina(vals, hi_cls, lo_cls, n_all: int, contrast: float):
    """The two classes as lumina -- each one compact region (its largest connected part holds
    80 % of it, :data:`MIN_THICKNESS_PX` across somewhere) of :data:`MIN_SHARE` (the brighter)
    or :data:`MIN_FALSE_SHARE` (the dimmer) of the enhanced pixels, their levels
    :data:`MIN_STEP` of the contrast apart -- as
    ``([brighter, dimmer] masks, levels)``, or None."""
    parts = []
    for cls, share in ((hi_cls, MIN_SHARE), (lo_cls, MIN_FALSE_SHARE)):
        n = np.count_nonzero(cls)
        if n < share * n_all:
            return None
        lab, k = ndimage.label(cls)
        sizes = ndimage.sum(cls, lab, index=np.arange(1, k + 1))
        j = int(np.argmax(sizes))
        if sizes[j] < 0.8 * n:
            return None
        part = ndimage.binary_fill_holes(lab == j + 1)
        # a lumen is a region, not the partial-volume rim of an off-centre outline
        if ndimage.distance_transform_edt(part).max() < 0.5 * MIN_THICKNESS_PX:
            return None
        parts.append(part)
    level = np.array([float(np.median(vals[p])) for p in parts])
    if level[0] - level[1] < MIN_STEP * contrast:
        return None
    return parts, level


def find_flap(vals, outside, centre_rc, outline_px, lumen: float, background: float,
              step_mm: float) -> FlapSplit | None:
    """Find two lumina of one aorta in one plane, or ``None`` (one lumen).

    Inside the aorta's expected outline (``outline_px`` about ``centre_rc``, shrunk by 1.5
    pixels to leave the partial-volume rim out) the enhanced pixels (at least
    :data:`ENHANCED_FRACTION` of the lumen's contrast, after a 3 x 3 median and a one-pixel
    Gaussian against noise) are
    split in two classes by Otsu's threshold (or, where a resolved flap and the partial volume
    about it make a third, the upper two of three). They are two lumina when each class is one
    compact region (its largest connected part holds 80 % of it, :data:`MIN_THICKNESS_PX`
    across somewhere) of at least :data:`MIN_SHARE` (the brighter) or :data:`MIN_FALSE_SHARE`
    (the dimmer) of the pixels, and their levels differ by :data:`MIN_STEP` of the
    contrast -- the false lumen's slower filling, with or without a resolved flap. Noise
    splits one lumen into two speckled classes a few noise levels apart, never into two
    regions; a flap the voxels resolve parts them further.

    Args:
        vals: ``(m, m)`` plane intensities (image units).
        outside: ``(m, m)`` bool, pixels outside the volume.
        centre_rc: ``(2,)`` the predicted centre (pixels).
        outline_px: ``(48,)`` or scalar: the whole aorta's expected outline about ``centre_rc``
            (radii in pixels, :mod:`aortaiga.imaging.tube_section` ray angles).
        lumen, background: the tube's lumen and background levels (image units).
        step_mm: pixel size (mm).

    Returns:
        :class:`FlapSplit` (brighter lumen first) or ``None``.

    Raises:
        InputError: ``vals`` is not a 2-D plane, ``outside`` has another shape, or ``step_mm``
            is not a positive number.
    """
    vals = np.asarray(vals, dtype=np.float64)
    if vals.ndim != 2 or np.shape(outside) != vals.shape:
        raise InputError(f"find_flap needs a 2-D plane and an 'outside' mask of its shape, got {vals.shape} "
                         f"and {np.shape(outside)}")
    if not (np.isfinite(step_mm) and step_mm > 0):
        raise InputError(f"find_flap: step_mm must be a positive pixel size in mm, got {step_mm!r}")
    contrast = float(lumen) - float(background)
    if not np.isfinite(contrast) or contrast <= 0:
        return None
    outline = np.broadcast_to(np.asarray(outline_px, float), (N_RAYS,))
    inside = _polygon_mask(vals.shape[0], vals.shape[1], np.asarray(centre_rc, float), np.maximum(outline - 1.5, 1.0))
    inside &= ~np.asarray(outside, bool)
    # a 3 x 3 median, then a Gaussian of a pixel: the two lumina's regions, not the noise
    sm = ndimage.gaussian_filter(ndimage.median_filter(vals, size=3, mode="nearest"), 1.0, mode="nearest")
    enhanced = inside & (sm >= background + ENHANCED_FRACTION * contrast)
    if np.count_nonzero(enhanced) < 20 or np.count_nonzero(enhanced) < 0.5 * np.count_nonzero(inside):
        return None
    found = None
    for hi_cls, lo_cls in _class_pairs(sm, enhanced):
        found = _lumina(vals, hi_cls, lo_cls, np.count_nonzero(enhanced), contrast)
        if found is not None:
            break
    if found is None:
        return None
    parts, level = found
    cents = np.array([ndimage.center_of_mass(p) for p in parts])
    areas = np.array([np.count_nonzero(p) for p in parts], float) * step_mm**2
    gap = float(ndimage.distance_transform_edt(~parts[0])[parts[1]].min()) * step_mm
    # The whole aorta, not clipped by the expected outline (its centre moves from plane to plane).
    wide = _polygon_mask(vals.shape[0], vals.shape[1], np.asarray(centre_rc, float), 1.3 * outline + 1.0)
    lab, _ = ndimage.label(wide & ~np.asarray(outside, bool) & (sm >= background + ENHANCED_FRACTION * contrast))
    keep = np.unique(lab[parts[0] | parts[1]])
    whole = np.isin(lab, keep[keep > 0])
    return FlapSplit(
        lumina=tuple(parts),
        centroids=cents,
        whole_centroid=np.array(ndimage.center_of_mass(whole)),
        whole_area_mm2=float(np.count_nonzero(whole)) * step_mm**2,
        areas_mm2=areas,
        intensity=level,
        union_area_mm2=float(np.count_nonzero(enhanced)) * step_mm**2,
        flap_mm=gap,
        profile_mm=_radial_profile(parts[0], cents[0], step_mm),
    )
