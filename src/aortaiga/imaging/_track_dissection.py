"""Tracking through an aortic dissection: the pass follows the brighter (true) lumen where the
section holds two lumina (:func:`aortaiga.imaging.dissection.find_flap`), and sees the whole
aorta again where the flap ends (see :mod:`aortaiga.imaging.track`)."""

from __future__ import annotations

from typing import Optional

import numpy as np
from scipy import ndimage

from .._plane_sampling import PlaneSample, PlaneSampler
from ._track_path import axis_direction
from ._track_seed import seed_planes, _seed_levels
from ._track_state import Course, DissectionState, PlaneCut, TrackStart
from .dissection import ENHANCED_FRACTION, FlapSplit, find_flap
from .tube_section import _polygon_mask, segment_tube_section


def _find_split(sampler: PlaneSampler, course: Course, centre, normal=None):
    """:func:`~aortaiga.imaging.dissection.find_flap` in the plane through ``centre`` (the
    whole aorta's centre) perpendicular to ``normal`` (default the course's direction):
    ``(split or None, plane sample)``."""
    d = course.dissection
    r = d.whole_radius if d is not None else float(np.median(course.prior))
    bg = d.tissue[0] if d is not None else course.background
    plane = sampler.plane(centre, course.t if normal is None else normal, course.u_hint, 1.9 * r + 4 * sampler.step_mm)
    n = plane.half_width_px
    split = find_flap(plane.values, plane.outside, (n, n), r / sampler.step_mm, course.lumen, bg, sampler.step_mm)
    return split, plane


def _split_centres(split: FlapSplit, plane: PlaneSample) -> tuple[np.ndarray, np.ndarray]:
    """LPS centroids of the true lumen and of the two lumina together (the whole aorta)."""
    return plane.to_lps(split.centroids[0]), plane.to_lps(split.whole_centroid)


def _true_lumen_cut(sampler: PlaneSampler, course: Course, split: FlapSplit, plane: PlaneSample,
                    false_level: float) -> tuple[PlaneCut, np.ndarray]:
    """Segment the brighter lumen of ``split`` in a plane centred on it, its band bounded below
    midway to the false lumen: ``(cut, whole-centre offset)``."""
    q, whole = _split_centres(split, plane)
    s = sampler.plane(q, course.t, course.u_hint, 1.9 * float(split.profile_mm.max()) + 4 * sampler.step_mm)
    sec = segment_tube_section(s.values, s.outside, float(split.intensity[0]), false_level, sampler.step_mm,
                               split.profile_mm, band_background=false_level)
    sec.u, sec.w = s.u, s.w
    if sec.ok:
        sec.band_background = max(sec.band_background, false_level)
    return PlaneCut(sec, s), whole - q


def _in_lumen(lumen_mask: np.ndarray, plane: PlaneSample, q) -> bool:
    """Whether the LPS point ``q`` falls in ``lumen_mask`` of the plane ``plane``."""
    d = q - plane.centre
    n = plane.half_width_px
    i, j = (int(round(n + float(d @ a) / plane.step_mm)) for a in (plane.u, plane.w))
    return 0 <= i < lumen_mask.shape[0] and 0 <= j < lumen_mask.shape[1] and bool(lumen_mask[i, j])


def _flap_persists(sampler: PlaneSampler, course: Course, planes: list, split: FlapSplit, plane: PlaneSample) -> bool:
    """A flap runs for centimetres: the two lumina are seen again in two of the three planes
    half a radius apart further along the aorta (a branch base, a bifurcation or the root's
    outflow change the section within a few planes; noise or a thin flap hides it in one).
    Each plane further is centred on the whole aorta last seen, along the axis of the path
    before the last three planes (which may already have slid towards one lumen)."""
    h = 0.5 * float(np.median(course.prior))
    before = [pl.centre for pl in planes[:-3]]
    t = axis_direction(before, course.t, 3.0 * h, max_turn_deg=90.0) if len(before) >= 3 else course.t
    centre, seen = _split_centres(split, plane)[1], 0
    for _ in range(3):
        centre = centre + h * t
        found, at = _find_split(sampler, course, centre, t)
        if found is not None:
            centre, seen = _split_centres(found, at)[1], seen + 1
    return seen >= 2


def _bright_fraction(plane: PlaneSample, centre_rc, outline_px, level: float) -> float:
    """Fraction of the pixels inside ``outline_px`` about ``centre_rc`` (less its partial-volume
    rim of 1.5 pixels) at or above ``level`` after a 3 x 3 median."""
    vals = plane.values
    inside = _polygon_mask(vals.shape[0], vals.shape[1], np.asarray(centre_rc, float),
                           np.maximum(outline_px - 1.5, 1.0))
    inside &= ~plane.outside
    if not inside.any():
        return 0.0
    return float(np.mean(ndimage.median_filter(vals, size=3, mode="nearest")[inside] >= level))


def _whole_again(sampler: PlaneSampler, course: Course, centre) -> Optional[PlaneCut]:
    """The whole aorta's section near ``centre`` with the tissue levels of the dissection's
    entry, re-centred in three rounds, or None. Branch bases leak a few rays as anywhere on the
    arch; a chamber's leak fraction is not taken."""
    d = course.dissection
    prior = 1.2 * d.whole_radius
    for _ in range(3):
        s = sampler.plane(centre, course.t, course.u_hint, 1.9 * float(np.max(prior)) + 4 * sampler.step_mm)
        whole = segment_tube_section(s.values, s.outside, course.lumen, d.tissue[0], sampler.step_mm, prior,
                                     band_background=d.tissue[1])
        if not whole.ok:
            return None
        at, centre, prior = s, s.to_lps(whole.centroid), whole.profile
    area = np.pi * d.whole_radius**2
    if whole.leak_fraction > 0.35 or not 0.6 * area <= whole.area <= 1.6 * area:
        return None
    # one lumen: the bright (true-lumen) level fills the whole outline again -- here and half a
    # radius on -- where in the dissection it filled only the true lumen's part of it
    for k in (0.0, 0.5):
        c = at.centre + k * d.whole_radius * course.t
        s2 = sampler.plane(c, course.t, at.u, 1.9 * float(np.max(whole.profile)) + 4 * sampler.step_mm)
        if _bright_fraction(s2, whole.centroid - at.half_width_px + s2.half_width_px, whole.profile / sampler.step_mm,
                            0.5 * (course.lumen + d.false_level)) < 0.85:
            return None
    return PlaneCut(whole, at)


def dissection_step(sampler: PlaneSampler, course: Course, planes: list, cut: PlaneCut,
                    why: Optional[str]) -> Optional[PlaneCut]:
    """Follow a dissection's brighter (true) lumen: enter it where the tube's section shrinks
    or is rejected and the plane holds two lumina (:func:`find_flap`), keep to it, and leave
    it where the flap ends and the whole aorta is one lumen again. ``why``: why ``cut`` was
    rejected (None: it was not). Returns the cut that replaces ``cut`` (and is not rejected),
    or None (``cut`` stands, as judged)."""
    if course.dissection is None:
        return _enter_dissection(sampler, course, planes, cut, why)
    return _inside_dissection(sampler, course, planes, cut, why)


def _enter_dissection(sampler: PlaneSampler, course: Course, planes: list, cut: PlaneCut,
                      why: Optional[str]) -> Optional[PlaneCut]:
    """The true lumen's cut where a dissection begins at ``cut``, or None (it does not)."""
    # a flap shrinks the section (to one lumen, or to the brighter where it is unresolved)
    # within a few planes: against the median of the last two radii of path, not of three
    # planes, so a gradual shrink over the flap's oblique start counts too
    recent = float(np.median([pl.sec.area for pl in planes[-10:]]))
    if why is None and cut.section.area >= 0.8 * min(course.reference()[0], recent):
        return None
    split, plane = _find_split(sampler, course, cut.point)
    if split is None or not _flap_persists(sampler, course, planes, split, plane):
        return None
    true_cut, offset = _true_lumen_cut(sampler, course, split, plane, split.intensity[1])
    if not true_cut.section.ok:
        return None
    # the last planes may already have cut the flap (their section was the false lumen, or
    # both with the flap unresolved): give them up, as a pass gives up those that saw a junction
    for _ in range(3):
        if len(planes) <= 3 or _find_split(sampler, course, planes[-1].centre)[0] is None:
            break
        planes.pop()
    course.dissection = DissectionState(float(np.median(course.prior)), (course.background, course.band_background),
                                        offset, float(split.intensity[1]), [pl.centre for pl in planes[-3:]])
    course.background = course.band_background = float(split.intensity[1])
    course.lumen = float(split.intensity[0])
    course.restart(len(planes))
    return true_cut


def _inside_dissection(sampler: PlaneSampler, course: Course, planes: list, cut: PlaneCut,
                       why: Optional[str]) -> Optional[PlaneCut]:
    """Inside a dissection: keep to the true lumen where the flap is seen at ``cut``, else look
    on for the flap's end (:func:`_flap_end`)."""
    d = course.dissection
    split, plane = _find_split(sampler, course, cut.point + d.offset)
    if split is None:
        return None if why is None else _flap_end(sampler, course, planes, cut.point)
    d.false_level = 0.7 * d.false_level + 0.3 * float(split.intensity[1])
    q_true, q_whole = _split_centres(split, plane)
    d.offset = q_whole - q_true
    d.centres.append(q_whole)
    sec = cut.section
    if why is None and sec.ok:
        if _in_lumen(split.lumina[0], plane, cut.centroid_lps()):
            sec.band_background = max(sec.band_background, d.false_level)
            return cut
    true_cut, _ = _true_lumen_cut(sampler, course, split, plane, d.false_level)
    if not true_cut.section.ok:
        return None
    course.restart(len(planes))
    return true_cut


def _flap_end(sampler: PlaneSampler, course: Course, planes: list, p) -> Optional[PlaneCut]:
    """The true lumen was lost at ``p`` and no split seen. Further on (up to a radius) either
    the flap ended -- the whole aorta is one lumen again, with the tissue levels, its centre and
    outline found again (its size changed since the entry) -- or the two lumina are seen again
    (noise or the flap's turn hid them in this plane). Returns the cut there, or None."""
    d = course.dissection
    h = max(course.h, sampler.step_mm)
    for k in range(int(np.ceil(d.whole_radius / h)) + 1):
        c = p + d.offset + k * h * course.t
        found = _whole_again(sampler, course, c)
        if found is not None:
            break
        split, plane = _find_split(sampler, course, c) if k else (None, None)
        if split is not None:
            true_cut, offset = _true_lumen_cut(sampler, course, split, plane, d.false_level)
            if true_cut.section.ok:
                d.offset = offset
                d.centres.append(true_cut.point + offset)
                course.restart(len(planes))
                return true_cut
    else:
        return None
    whole, at = found
    whole.u, whole.w = at.u, at.w
    course.background, course.band_background = d.tissue
    course.dissection = None
    course.restart(len(planes))
    return found


def dissection_at_seed(sampler: PlaneSampler, seed_lps, axes, max_radius_mm: float) -> Optional[TrackStart]:
    """Whether the seed lies in a dissection: two lumina (:func:`find_flap`) in a plane through
    it, seen again one radius along the vessel on either side.

    The seed's own section may be the true lumen alone, the false one, or both where the flap
    is not resolved, and the axis chosen for it may be wrong (a narrow true lumen is no round
    tube), so every candidate axis is tried. In each plane the whole aorta is the enhanced
    region (a third of the contrast) that holds the seed, against the darkest background that
    :func:`~aortaiga.imaging._track_seed._seed_levels` measures in any of the planes (a plane
    along the vessel sees the false lumen beyond the flap, not tissue); of the planes that show
    a persistent flap, the one that cuts the whole aorta smallest is the vessel's
    cross-section. Returns the :class:`TrackStart` in the true lumen, or None."""
    planes = seed_planes(sampler, seed_lps, axes, 2.0 * max_radius_mm)
    levels = [_seed_levels(p.sample, max_radius_mm)[0] for p in planes]
    if not any(lv is not None for lv in levels):
        return None
    lumen = float(np.median([lv[0] for lv in levels if lv is not None]))
    bg = float(min(lv[1] for lv in levels if lv is not None))
    best = None
    for t, plane in planes:
        whole = _region_at(plane, bg + ENHANCED_FRACTION * (lumen - bg), max_radius_mm / sampler.step_mm)
        if whole is None:
            continue
        c_rc, r_px = whole
        split = find_flap(plane.values, plane.outside, c_rc, r_px, lumen, bg, sampler.step_mm)
        if split is None or (best is not None and split.whole_area_mm2 >= best[0].whole_area_mm2):
            continue
        q_true, q_whole = _split_centres(split, plane)
        r_whole = float(np.sqrt(split.whole_area_mm2 / np.pi))
        if r_whole > max_radius_mm or not any(
                find_flap(*_plane_args(sampler, q_whole + sign * r_whole * t, t, plane.u, r_whole), lumen, bg,
                          sampler.step_mm) is not None for sign in (1.0, -1.0)):
            continue
        best = (split, q_true, q_whole, r_whole, t)
    if best is None:
        return None
    split, q_true, q_whole, r_whole, t = best
    false_level = float(split.intensity[1])
    state = DissectionState(r_whole, (bg, bg), q_whole - q_true, false_level, [q_whole])
    r_true = float(np.sqrt(split.areas_mm2[0] / np.pi))
    return TrackStart(q_true, t, max(r_true, sampler.step_mm), float(split.intensity[0]),
                      (false_level, false_level), state)


def _region_at(plane: PlaneSample, level: float, max_radius_px: float):
    """Centre (pixel) and equivalent radius (pixels) of the region at or above ``level`` (after a
    3 x 3 median) that holds the plane's middle ``(n, n)``, within ``max_radius_px`` of it;
    None where the middle is below the level or the region is larger than that disc allows."""
    vals, n = plane.values, plane.half_width_px
    yy, xx = np.ogrid[: vals.shape[0], : vals.shape[1]]
    disc = ((yy - n) ** 2 + (xx - n) ** 2 <= max_radius_px**2) & ~plane.outside
    lab, _ = ndimage.label(disc & (ndimage.median_filter(vals, size=3, mode="nearest") >= level))
    k = lab[n, n]
    if k == 0:
        return None
    region = lab == k
    area = np.count_nonzero(region)
    if area >= 0.9 * np.pi * max_radius_px**2:
        return None
    return np.array(ndimage.center_of_mass(region)), float(np.sqrt(area / np.pi))


def _plane_args(sampler: PlaneSampler, centre, t, u_hint, radius: float):
    """``(vals, outside, centre_rc, outline_px)`` of the plane through ``centre`` for
    :func:`find_flap` with a circular outline of ``radius`` (mm) about the plane's middle."""
    s = sampler.plane(centre, t, u_hint, 1.9 * radius + 4 * sampler.step_mm)
    n = s.half_width_px
    return s.values, s.outside, (n, n), radius / sampler.step_mm
