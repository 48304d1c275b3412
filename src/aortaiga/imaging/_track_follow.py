"""The tracking passes: the reference's axial pass (its convergence signal), the oblique-plane
pass that follows the tube in planes perpendicular to its running centerline, and the re-cut
of every plane perpendicular to the centred chord of its neighbours
(see :mod:`aortaiga.imaging.track`)."""

from __future__ import annotations

from typing import Callable, Optional

import numpy as np

from .._plane_sampling import PlaneSampler
from ._track_dissection import dissection_step
from ._track_path import axis_direction, predicted_direction, rejection
from ._track_state import AxialPass, Course, PlaneCut, TrackedPlane, TrackPass, TrackStart
from .tube_section import segment_tube_section
from .volume import Volume

#: Why a pass stops where no plane further on can bridge it (the field or the tube ends).
_FINAL_REASONS = ("field end", "chamber")


def descending_pass(sampler: PlaneSampler, vol: Volume, start: TrackStart, last_slice: int) -> AxialPass:
    """The reference's axial pass upwards: convergence signal and the first arch slice K."""
    centre, r, lumen, bg = start.centre, start.radius, start.lumen, start.tissue
    k0 = int(round(vol.lps_to_index(centre)[0]))
    slices, conv, areas = [k0], [0.0], []
    arch = None
    t = np.array([0.0, 0.0, 1.0])
    prev_xy = centre[:2].copy()
    prior = r
    for k in range(k0, last_slice + 1):
        z = vol.index_to_lps([k, 0.0, 0.0])[2]
        p = np.array([prev_xy[0], prev_xy[1], z])
        r_ref = float(np.max(prior))
        s = sampler.plane(p, t, np.array([0.0, 1.0, 0.0]), 2.0 * r_ref + 4 * sampler.step_mm)
        sec = segment_tube_section(s.values, s.outside, lumen, bg[0], sampler.step_mm, prior, band_background=bg[1])
        if not sec.ok:
            break
        q = s.to_lps(sec.centroid)
        d = float(np.hypot(*(q[:2] - prev_xy)))
        if k > k0:
            slices.append(k)
            conv.append(d)
        med_d = float(np.median(conv[1:-1])) if len(conv) > 3 else None
        med_a = float(np.median(areas)) if len(areas) >= 3 else None
        # K: the centroid jumps (the two limbs of the arch merge into one band) or the area does.
        if med_d is not None and (d > 3.0 * med_d + 0.25 * r or sec.area > 1.6 * med_a):
            arch = k
            break
        areas.append(sec.area)
        prev_xy = q[:2]
        prior = sec.profile
    return AxialPass(np.asarray(conv), np.asarray(slices), arch)


def _cut(sampler: PlaneSampler, course: Course, p) -> PlaneCut:
    """Segment the plane through ``p`` perpendicular to the course's direction."""
    r_ref = float(np.max(course.prior))
    s = sampler.plane(p, course.t, course.u_hint, 1.9 * r_ref + 4 * sampler.step_mm)
    sec = segment_tube_section(s.values, s.outside, course.lumen, course.background, sampler.step_mm, course.prior,
                               band_background=course.band_background)
    sec.u, sec.w = s.u, s.w
    return PlaneCut(sec, s)


def _accept(sampler: PlaneSampler, course: Course, planes: list, cut: PlaneCut) -> np.ndarray:
    """Append ``cut`` to ``planes`` and move the course on to it; returns its centroid (LPS)."""
    sec = cut.section
    q = cut.centroid_lps()
    normal = course.t.copy()
    if course.dissection is not None and len(course.dissection.centres) >= 2:
        course.t = axis_direction(course.dissection.centres, course.t, course.dissection.whole_radius)
    elif planes:
        since = planes[max(len(planes) - 4, course.anchor):]
        course.t = predicted_direction([pl.centre for pl in since] + [q], course.t, course.h)
    planes.append(TrackedPlane(q, normal, sec, course.dissection is not None))
    # the prior of the next section: the median of the last three profiles (one bad section
    # -- a branch base half taken in -- must not let the next creep further into the branch)
    course.profiles.append(sec.profile)
    course.centre, course.u_hint = q, cut.sample.u
    course.prior = np.median(np.array(course.profiles[-3:]), axis=0)
    course.radius = max(float(np.sqrt(sec.area / np.pi)), sampler.step_mm)
    course.areas.append(sec.area)
    course.elong.append(sec.d_max / max(sec.d_min, 1e-9))
    # running local levels (exponential average: slow MR coil-sensitivity drift is followed)
    course.lumen = 0.7 * course.lumen + 0.3 * sec.lumen
    course.background = 0.7 * course.background + 0.3 * sec.background
    course.band_background = 0.7 * course.band_background + 0.3 * sec.band_background
    return q


def _backwards(sampler: PlaneSampler, course: Course, cut: PlaneCut) -> bool:
    """The section's centre lies behind the last one along the course (a plane that slid
    into a neighbour, or a path turning back on itself)."""
    q = cut.centroid_lps()
    return float(np.dot(q - course.centre, course.t)) < 0.25 * max(course.h, sampler.step_mm)


def _sidestep(sampler: PlaneSampler, course: Course, cut: PlaneCut) -> float:
    """How far the section's centre lies from the predicted centre, in radii. A tube's next
    section lies on its predicted path (curving paths are predicted by
    :func:`~aortaiga.imaging._track_path.predicted_direction`) and a bridged branch ostium does
    not move it; at a bifurcation the section found is a daughter's, beside the path."""
    q = cut.centroid_lps()
    return float(np.linalg.norm(q - cut.point)) / max(course.radius, sampler.step_mm)


def _look_ahead(sampler: PlaneSampler, course: Course, reach_mm: float) -> Optional[PlaneCut]:
    """Planes further along the course's direction (up to ``reach_mm``), the first one that
    continues the tube, or None. A branch ostium, a contact with another vessel or a
    calcification spoils a few planes; the tube resumes beyond them."""
    ref_a, ref_e = course.reference()
    k_max = int(np.ceil(reach_mm / max(course.h, sampler.step_mm)))
    for k in range(2, k_max + 1):
        p = course.centre + k * max(course.h, sampler.step_mm) * course.t
        cut = _cut(sampler, course, p)
        # only a clean section on the course's line continues the tube (not a chamber beyond
        # the valve, not a neighbour beside the path)
        if rejection(cut.section, ref_a, ref_e) is not None or cut.section.leak_fraction > 0.2:
            continue
        if np.linalg.norm(cut.centroid_lps() - p) <= 0.35 * course.radius:
            return cut
    return None


def _judge(sampler: PlaneSampler, course: Course, planes: list, cut: PlaneCut) -> tuple[PlaneCut, Optional[str]]:
    """The cut that continues the tube at this step and why it is rejected (None: it is not):
    ``cut`` itself, the true lumen's where a dissection begins or goes on, or a plane further
    on that bridges a rejected one (:func:`_look_ahead`)."""
    sec = cut.section
    why = rejection(sec, *course.reference())
    if not planes and course.dissection is not None and sec.ok:
        why = None  # a true lumen is no round tube: its first section sets the references
    if why is None and planes and _backwards(sampler, course, cut):
        why = "lost"
    if why is None and planes and _sidestep(sampler, course, cut) > 0.4:
        why = "split"  # the section lies off the path: a daughter vessel of a bifurcation
    if planes:
        switched = dissection_step(sampler, course, planes, cut, why)
        if switched is not None:
            cut, why = switched, None
    if why is not None and why not in _FINAL_REASONS and len(planes) >= 3:
        ahead = _look_ahead(sampler, course, 1.5 * course.radius)
        if ahead is not None:
            cut, why = ahead, None
    return cut, why


def follow(sampler: PlaneSampler, start: TrackStart, direction, max_steps: int,
           progress: Optional[Callable[[int, np.ndarray], None]] = None) -> TrackPass:
    """Oblique-plane tracking from ``start`` along ``direction`` (:class:`TrackPass`), at most
    ``max_steps`` planes; ``progress(step, centre_lps)`` is called per accepted plane. A rejected
    plane is bridged when a plane within 1.5 radii further on continues the tube
    (:func:`_look_ahead`); a pass that starts in a dissection's true lumen follows it
    (:mod:`aortaiga.imaging._track_dissection`)."""
    course = start.course(direction)
    planes: list[TrackedPlane] = []
    reason, where = "steps", None
    for step in range(max_steps):
        p = course.centre + max(course.h, sampler.step_mm) * course.t if planes else course.centre
        cut, why = _judge(sampler, course, planes, _cut(sampler, course, p))
        if why is not None:
            reason, where = why, cut.point
            break
        q = _accept(sampler, course, planes, cut)
        if progress is not None:
            progress(step, q)
    if reason not in ("field end", "steps"):
        _drop_leaky_end(planes)
    return TrackPass(planes, reason, where)


def _drop_leaky_end(planes: list) -> None:
    """The junction begins between the last good plane and the rejected one: give up the last
    planes that already saw it (a fifth of their rays or more ran into it), back to the last
    such plane among the final three -- into a chamber (the root's outflow tract) the tube's
    shape can carry a few planes on, some of them clean. Keeps at least three planes."""
    while len(planes) > 3:
        leaky = [k for k in range(1, min(3, len(planes) - 3) + 1) if planes[-k].sec.leak_fraction >= 0.2]
        if not leaky:
            break
        del planes[-max(leaky):]


def refine(sampler: PlaneSampler, planes: list[TrackedPlane], iterations: int = 1) -> list[TrackedPlane]:
    """Re-segment every plane perpendicular to the *centred* tangent of the path.

    While tracking, the plane normal is extrapolated from the planes behind, so it lags on
    curves (the arch): a tilted plane shifts the section's centroid. The chord between the two
    neighbours of a centroid is parallel to the tangent at it (exactly on a circular arc), so
    re-cutting each plane with that normal removes the lag. Planes that no longer segment
    (partial planes at the field's end) are dropped."""
    for _ in range(iterations):
        C = np.array([p.centre for p in planes])
        if len(C) < 3:
            return planes
        T = np.empty_like(C)
        T[1:-1] = C[2:] - C[:-2]
        T[0] = C[1] - C[0]
        T[-1] = C[-1] - C[-2]
        T /= np.linalg.norm(T, axis=1, keepdims=True)
        A = np.array([p.sec.area for p in planes])
        EL = np.array([p.sec.d_max / max(p.sec.d_min, 1e-9) for p in planes])
        out = []
        for i, (p, t) in enumerate(zip(planes, T)):
            r_ref = float(np.max(p.sec.profile))
            s = sampler.plane(p.centre, t, p.sec.u, 1.9 * r_ref + 4 * sampler.step_mm)
            sec = segment_tube_section(s.values, s.outside, p.sec.lumen, p.sec.background, sampler.step_mm,
                                       p.sec.profile, band_background=p.sec.band_background)
            nb = np.r_[max(0, i - 4) : i, i + 1 : min(len(planes), i + 5)]
            ref_area = float(np.median(A[nb]))
            if rejection(sec, ref_area, float(np.median(EL[nb]))) is not None:
                if i == 0 or i == len(planes) - 1:
                    continue
                out.append(p)  # keep the tracked cut rather than open a hole in the path
                continue
            sec.u, sec.w = s.u, s.w
            if p.dissected:  # the true lumen's band stays above the false lumen's level
                sec.band_background = max(sec.band_background, p.sec.band_background)
            out.append(TrackedPlane(s.to_lps(sec.centroid), t, sec, p.dissected))
        planes = out
    return planes
