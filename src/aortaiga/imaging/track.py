"""Tracking the thoracic aorta from one seed (the reference's §4.1.3, then better).

Two stages:

1. **The reference's descending pass, on axial slices** (kept for its signals): from the seed
   slice upwards, each slice's seed is the previous cross-section's centroid; centroid, area and
   two diameters are recorded, and the in-plane distance between consecutive centroids is the
   *convergence signal*. The first slice where it jumps (or the area jumps: the descending and
   ascending sections merge into one band) is the first arch slice ``K``. The reference would
   now seed the ascending aorta by reflecting the previous centroid through the centroid on
   slice ``K`` and label the arch contours; it admits that the arch step often fails, because
   axial slices see the arch edge-on (open, non-elliptical contours).
2. **Oblique-plane tube tracking** (what this module does instead for the geometry): from the
   seed, the vessel is followed in both directions in planes *perpendicular to the running
   centerline* (resampled from the volume), so every cross-section, including those of the
   arch, is a near-ellipse. Each plane is segmented with *local* thresholds (the lumen and
   background intensities measured on the previous planes: works for MR, blood bright / bone
   dark, and for CT, bone brighter than blood, through an upper threshold), a watershed of the
   distance map that splits touching vessels (partial volume bridges the pulmonary artery to
   the ascending aorta), a morphological opening whose radius is a fraction of the local
   vessel radius (cuts branch stubs), a distance-to-centre constraint and a robust ellipse
   prior on the polar radius profile. Centroids, areas and diameters are weighted by the
   partial-volume fraction (sub-pixel). Every plane is then re-cut perpendicular to the
   centred chord of its neighbours (removes the lag of the extrapolated normal on the arch).
   Tracking stops at the field's end, where the section is lost, splits or elongates
   abruptly (bifurcation), or where it opens into a chamber (heart: the region attached to
   the section fills the annulus around it); half a radius is given up before a junction.
   Through an aortic dissection the path follows the brighter (true) lumen
   (:mod:`aortaiga.imaging.dissection`; :attr:`TrackingResult.dissection` says where).

The 3D mask is then the set of voxels that are brighter than the local lumen level *and* lie
inside the measured polar radius profile ``r_j(theta)`` (+ a margin of a third of a voxel; each
profile clipped to its running median around and along the path plus one voxel, so a branch
base a section kept stays out) of the nearest tracked plane, between the two ends (each cut
square to the path's direction there): supra-aortic branches, the pulmonary artery and the
heart stay out however they touch the aorta.

Coordinates: LPS mm throughout (see :mod:`aortaiga.imaging.volume`); the tracking runs on the
axial stack (``to_axial``), and the mask is returned on the grid of the volume that was given.

The work is split by concern: :mod:`aortaiga._plane_sampling` samples the planes,
:mod:`~aortaiga.imaging._track_seed` starts at the seed, :mod:`~aortaiga.imaging._track_follow`
runs the passes (:mod:`~aortaiga.imaging._track_dissection` inside a dissection,
:mod:`~aortaiga.imaging._track_path` for the path's shape), :mod:`~aortaiga.imaging._track_mask`
builds the mask, :mod:`~aortaiga.imaging.track_result` holds the result types and
:mod:`~aortaiga.imaging.track_reference` the reference's axial tracker.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple, Optional

import numpy as np
import numpy.typing as npt
from jaxtyping import Float

from .._plane_sampling import PlaneSampler
from ..errors import InputError, TrackingError
from ._track_dissection import dissection_at_seed
from ._track_follow import descending_pass, follow, refine
from ._track_mask import build_mask, mask_end_cuts
from ._track_path import trim_to_waist
from ._track_seed import CT_BLOOD_HU, init_at_seed, vessel_direction
from ._track_state import AxialPass, TrackedPlane, TrackStart
from ._track_volume import axial_stack, checked_seed, is_axial, to_given_grid
from .branches import SUPRA_AORTIC_NAMES, find_branch_ostia
from .track_reference import track_aorta_reference
from .track_result import SectionRecord, TrackingResult, TrackStop
from .tube_section import N_RAYS
from .volume import Volume

__all__ = ["CT_BLOOD_HU", "SectionRecord", "TrackOptions", "TrackStop", "TrackingResult", "track_aorta",
           "track_aorta_reference"]

_N_ANGLES = N_RAYS  # rays of the polar radius profile of each section (7.5 degrees apart)


@dataclasses.dataclass(frozen=True)
class TrackOptions:
    """Tuning of :func:`track_aorta`.

    Attributes:
        max_radius_mm: largest plausible aortic radius, mm (a seed region wider than this is not
            the aorta).
        smoothing_mm: Gaussian smoothing (mm) of each resampled plane (and of the tube's box for
            the mask); None: half the smallest voxel spacing (partial-volume weighting and the
            watershed do the rest against noise).
    """

    max_radius_mm: float = 25.0
    smoothing_mm: Optional[float] = None

    def __post_init__(self):
        if not _is_number(self.max_radius_mm) or not self.max_radius_mm > 0:
            raise InputError(f"TrackOptions: max_radius_mm must be a positive number, got {self.max_radius_mm!r}")
        if self.smoothing_mm is not None and (not _is_number(self.smoothing_mm) or not self.smoothing_mm >= 0):
            raise InputError(f"TrackOptions: smoothing_mm must be None or a number >= 0, got {self.smoothing_mm!r}")


def _is_number(x) -> bool:
    """A finite real number (not a bool)."""
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, bool) and bool(np.isfinite(x))


@dataclasses.dataclass(frozen=True, eq=False)
class _Tracking:
    """What the stages of one :func:`track_aorta` call share.

    Attributes:
        given: the volume as given (the mask is returned on its grid).
        axial: its axial stack, which the tracking runs on.
        image: ``axial.array`` as float32.
        sampler: the plane sampler on ``image`` (pixel: the smallest voxel spacing; for the
            passes, as :func:`_start` sets it).
        smoothing_mm: the in-plane smoothing in use, mm.
        k_first, k_last: the axial slice range tracked.
    """

    given: Volume
    axial: Volume
    image: np.ndarray
    sampler: PlaneSampler
    smoothing_mm: float
    k_first: int
    k_last: int

    @property
    def voxel_mm(self) -> float:
        """The smallest voxel spacing, mm."""
        return float(np.min(self.axial.spacing))


class _Ends(NamedTuple):
    """The two passes joined: the planes in path order (ascending root -> distal end), the
    upward pass's planes (in the pass's order, their normals turned to the path's), why each end
    stopped ``(proximal, distal)``, and whether the upward pass came over the arch."""

    planes: list
    up: list
    reasons: tuple
    over_arch: bool


def track_aorta(
    volume: Volume,
    seed_lps: Float[npt.ArrayLike, " 3"] | None = None,
    seed_index: Float[npt.ArrayLike, " 3"] | None = None,
    first_slice: int | None = None,
    last_slice: int | None = None,
    progress: Callable[[int, Float[np.ndarray, " 3"]], None] | None = None,

    axial: Volume | None = None,
    *,
    options: TrackOptions | None = None,
) -> TrackingResult:
    """Track the aorta from one seed in the descending aorta (see module docstring).

    Args:
        volume: the image (any orientation: non-axial volumes are reformatted with
            :func:`aortaiga.imaging.reformat.to_axial`).
        seed_lps: ``(3,)`` a point inside the descending aorta, LPS mm; or
        seed_index: ``(3,)`` the same as an array index of ``volume`` (axis order).
        first_slice, last_slice: optional axial slice range (indices of the axial stack, axis 0,
            inferior -> superior) outside which nothing is tracked.
        progress: optional callback ``progress(step, centre_lps)`` per tracked plane.
        axial: optional ``to_axial(volume)`` the caller already has (saves reformatting the
            volume a second time); it must be the axial stack of ``volume``.
        options: :class:`TrackOptions` (default ``TrackOptions()``).

    Returns:
        :class:`TrackingResult`.

    Raises:
        InputError: ``volume`` is no :class:`Volume`, ``axial`` is not its axial stack, or
            ``options`` is no :class:`TrackOptions`.
        SeedError: the seed is missing, outside the volume, outside the body or not in a
            bright region.
        TrackingError: the volume is too small, or no vessel could be followed from the seed.
    """
    if options is not None and not isinstance(options, TrackOptions):
        raise InputError(f"track_aorta: options= must be a TrackOptions, got {type(options).__name__}")
    options = TrackOptions() if options is None else options
    seed = checked_seed(volume, seed_lps, seed_index, "track_aorta")
    run = _prepare(volume, _checked_axial(volume, axial), first_slice, last_slice, options)
    run, start, axial_pass = _start(run, seed, options.max_radius_mm)
    ends = _oblique_passes(run, start, progress)
    planes = refine(run.sampler, ends.planes)
    if len(planes) < 2:
        raise TrackingError("the tracked path collapsed to fewer than 2 sections; check the seed")
    if axial_pass.arch_slice is None:
        axial_pass = axial_pass._replace(arch_slice=_arch_from_path(run.axial, planes, ends.up, start.radius))
    return _result(run, planes, axial_pass, ends)


def _checked_axial(volume: Volume, axial: Volume | None) -> Volume:
    """The axial stack to track on: ``axial`` when given (checked), else reformatted."""
    if axial is None:
        return axial_stack(volume)
    if not isinstance(axial, Volume) or not is_axial(axial):
        # (an oblique series' axial stack is resampled: its shape differs from the volume's)
        raise InputError("track_aorta: axial= must be the axial stack of the volume (to_axial(volume))")
    return axial


def _prepare(volume: Volume, ax: Volume, first_slice, last_slice, options: TrackOptions) -> _Tracking:
    """The shared state of one tracking run (see :class:`_Tracking`)."""
    arr = np.asarray(ax.array, dtype=np.float32)
    sp = ax.spacing
    smoothing_mm = options.smoothing_mm
    if smoothing_mm is None:
        smoothing_mm = 0.5 * float(np.min(sp))
    step = float(np.min(sp))
    k_first = 0 if first_slice is None else max(0, int(first_slice))
    k_last = ax.shape[0] - 1 if last_slice is None else min(ax.shape[0] - 1, int(last_slice))
    if k_last - k_first < 2:
        raise TrackingError(f"the slice range [{k_first}, {k_last}] is too short to track; widen it")
    sampler = PlaneSampler(arr, np.linalg.inv(ax.affine), step, smoothing_mm)
    return _Tracking(volume, ax, arr, sampler, smoothing_mm, k_first, k_last)


def _start(run: _Tracking, seed: np.ndarray, max_radius_mm: float) -> tuple[_Tracking, TrackStart, AxialPass]:
    """The passes' start at the seed (in a dissection's true lumen where the seed lies in one)
    and the reference's axial pass from it: ``(run, start, axial pass)``, ``run`` with the
    passes' plane pixel: the voxel size, or r / 12 for large vessels (sub-pixel weighting keeps
    the accuracy; the cost per plane falls with the square)."""
    candidates = [vessel_direction(run.axial, run.image, seed, max_radius_mm), *np.eye(3)[::-1]]
    start = init_at_seed(run.sampler, seed, max_radius_mm, candidates, run.given.modality)
    run = dataclasses.replace(run, sampler=run.sampler.with_step(max(run.voxel_mm, start.radius / 12.0)))
    inside = dissection_at_seed(run.sampler, seed, [start.axis, *candidates], max_radius_mm)
    if inside is not None:  # the seed is in a dissection: start in its brighter (true) lumen
        start = inside
    if start.axis[2] < 0:
        start = dataclasses.replace(start, axis=-start.axis)
    if start.axis[2] >= np.cos(np.radians(45.0)):
        axial_pass = descending_pass(run.sampler, run.axial, start, run.k_last)
    else:  # the vessel at the seed is not cut across by axial slices: no axial pass
        axial_pass = AxialPass(np.zeros(0), np.zeros(0, int), None)
    return run, start, axial_pass


def _oblique_passes(run: _Tracking, start: TrackStart, progress) -> _Ends:
    """Both passes from the start (up along the axis, then down), the upward one ended at the
    valve plane where it came over the arch into the heart, clipped to the slice range and
    joined in path order (ascending root -> arch -> descending end).

    Raises:
        TrackingError: the two passes hold fewer than 2 planes.
    """
    ax, r = run.axial, start.radius
    max_steps = int(4 * np.linalg.norm(np.asarray(ax.shape) * ax.spacing) / max(run.voxel_mm, 0.2 * r)) + 10
    up_pass = follow(run.sampler, start, start.axis, max_steps, progress)
    down_pass = follow(run.sampler, start, -start.axis, max_steps, progress)
    up, up_reason, down, down_reason = up_pass.planes, up_pass.reason, down_pass.planes, down_pass.reason
    z_up = np.array([p.centre[2] for p in up]) if up else np.zeros(1)
    over_arch = len(up) > 5 and z_up[-1] < z_up.max() - 2 * r
    if over_arch and up_reason not in ("field end", "steps"):
        # the root opening into the ventricle: end at the annulus
        up, trimmed = trim_to_waist(up)
        if trimmed:
            up_reason = "valve plane"
    if len(up) + len(down) < 2:
        raise TrackingError(
            f"could not follow a vessel from the seed (stopped: {up_reason} / {down_reason}); check the seed"
        )

    def in_range(p):
        k = ax.lps_to_index(p.centre)[0]
        return run.k_first - 0.5 <= k <= run.k_last + 0.5

    up = [p for p in up if in_range(p)]
    down = [p for p in down if in_range(p)]
    planes = up[::-1] + down[1:]
    for p in up:
        # Reversed planes keep u; w = normal x u flips, so theta -> -theta in the profile.
        p.normal = -p.normal
        p.sec.w = np.cross(p.normal, p.sec.u)
        p.sec.profile = p.sec.profile[(-np.arange(_N_ANGLES)) % _N_ANGLES]
    return _Ends(planes, up, (up_reason, down_reason), over_arch)


def _arch_from_path(ax: Volume, planes: list, up: list, r: float) -> Optional[int]:
    """Where the axial pass ran to its end, but the oblique path nevertheless turned downwards:
    the arch starts one radius below its top (an axial slice index), else None."""
    z = np.array([p.centre[2] for p in planes])
    if len(up) > 2 and up[-1].centre[2] < z.max() - 2 * r:
        top = np.array([p.centre for p in planes])[int(np.argmax(z))]
        return int(np.floor(ax.lps_to_index(top - np.array([0, 0, r]))[0]))
    return None


def _records(ax: Volume, planes: list, arch: Optional[int]) -> list:
    """A :class:`SectionRecord` per plane, its segment by the axial slice ``arch`` (K): the
    planes at or above it are the arch, those before them ascending, the rest descending."""
    path = np.array([p.centre for p in planes])
    z_k = ax.index_to_lps([arch, 0, 0])[2] if arch is not None else np.inf
    above = np.nonzero(path[:, 2] >= z_k)[0]
    records = []
    for i, p in enumerate(planes):
        if above.size and above[0] <= i <= above[-1]:
            segment = "arch"
        elif above.size and i < above[0]:
            segment = "ascending"
        else:
            segment = "descending"
        records.append(
            SectionRecord(
                index=i,
                segment=segment,
                centroid_lps=p.centre.copy(),
                normal_lps=p.normal.copy(),
                area_mm2=float(p.sec.area),
                d_min_mm=float(p.sec.d_min),
                d_max_mm=float(p.sec.d_max),
                lumen_intensity=float(p.sec.lumen),
                background_intensity=float(p.sec.band_background),
                slice_index=float(ax.lps_to_index(p.centre)[0]),
                dissected=bool(p.dissected),
            )
        )
    return records


def _result(run: _Tracking, planes: list, axial_pass: AxialPass, ends: _Ends) -> TrackingResult:
    """The :class:`TrackingResult`: the mask, the records (segments by the branch ostia where
    all three supra-aortic ones are found), the ends' stops."""
    ax = run.axial
    mask_ax = build_mask(ax, run.image, planes, margin_mm=0.35 * run.voxel_mm, smoothing_mm=run.smoothing_mm)
    path = np.array([p.centre for p in planes])
    records = _records(ax, planes, axial_pass.arch_slice)
    ostia = find_branch_ostia(ax, mask_ax, path, records)
    records = _segments_from_ostia(records, path, ostia)
    levels = np.array([rec.level for rec in records])
    air = float(np.percentile(run.image[::4, ::4, ::4], 1))
    return TrackingResult(
        mask=to_given_grid(mask_ax, ax, run.given),
        records=tuple(records),
        path_lps=path,
        radius_mm=np.sqrt(np.array([rec.area_mm2 for rec in records]) / np.pi),
        convergence=axial_pass.convergence,
        convergence_slices=axial_pass.slices,
        arch_slice=axial_pass.arch_slice,
        lumen_level=float(np.median(levels)),
        volume=ax,
        stop_reasons=ends.reasons,
        mask_axial=mask_ax,
        branch_ostia=ostia,
        dissection=_dissected_ranges(path, [p.dissected for p in planes]),
        stops=_stops(ax, path, records, ends.reasons, ends.over_arch, _beside_lung(run.sampler, planes[-1], air)),
        mask_end_cuts=mask_end_cuts(ax, planes),
    )


def _dissected_ranges(path: np.ndarray, flags) -> tuple:
    """Contiguous runs of dissected planes as ``(s_start, s_end)`` arclength ranges (mm)."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    f = np.asarray(flags, bool)
    out, i = [], 0
    while i < len(f):
        if f[i]:
            j = i
            while j + 1 < len(f) and f[j + 1]:
                j += 1
            out.append((float(s[i]), float(s[j])))
            i = j + 1
        else:
            i += 1
    return tuple(out)


def _segments_from_ostia(records, path: np.ndarray, ostia) -> list:
    """Records relabelled by the supra-aortic ostia when all three were found (ascending: root
    to the brachiocephalic ostium; arch: to 1.5 left-subclavian diameters past its ostium, the
    isthmus; descending: beyond); else unchanged (the axial-slice definition)."""
    named = {o.name: o for o in ostia}
    if not all(n in named for n in SUPRA_AORTIC_NAMES):
        return records
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    first = named[SUPRA_AORTIC_NAMES[0]].s_mm
    last = named[SUPRA_AORTIC_NAMES[-1]]
    isthmus = last.s_mm + 1.5 * last.diameter_mm
    out = []
    for rec, si in zip(records, s):
        seg = "ascending" if si < first else ("arch" if si <= isthmus else "descending")
        out.append(dataclasses.replace(rec, segment=seg))
    return out


def _beside_lung(sampler: PlaneSampler, plane: TrackedPlane, air: float, reach_mm: float = 35.0) -> bool:
    """Whether lung lies beside a section: a tenth or more of the annulus 3-35 mm around it is
    near the level of air -- below ``air`` plus a quarter of the way from it to what borders the
    lumen (lung is air-filled: CT about -850 HU, MR near the noise floor; fat and muscle are
    not). Above the diaphragm the descending aorta runs beside the lung; below it (the celiac
    level and beyond) no lung surrounds it. ``air``: the image's air level (its 1st
    percentile)."""
    sec = plane.sec
    r = float(np.max(sec.profile))
    s = sampler.plane(plane.centre, plane.normal, sec.u, r + reach_mm)
    vals = s.values
    rho = s.radius_px() * sampler.step_mm
    ring = (rho > r + 3.0) & (rho <= r + reach_mm) & ~s.outside
    if ring.sum() < 16:
        return False
    return bool(np.mean(vals[ring] < air + 0.25 * (sec.background - air)) >= 0.1)


def _stops(ax: Volume, path: np.ndarray, records, reasons, over_arch: bool, distal_in_thorax: bool) -> tuple:
    """The two ends of the tracked path as :class:`TrackStop` (see there)."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    out = []
    for end, i, reason in (("proximal", 0, reasons[0]), ("distal", len(path) - 1, reasons[1])):
        r = float(np.sqrt(records[i].area_mm2 / np.pi))
        idx = ax.lps_to_index(path[i])
        room = np.minimum(idx, np.asarray(ax.shape) - 1 - idx) * ax.spacing
        at_edge = bool(np.min(room) <= 1.5 * r + 2 * float(np.max(ax.spacing)))
        # The proximal end is where it should be once the path has come over the arch (the
        # root then opens into the heart, however the last section failed); the distal end
        # below the diaphragm (no lung beside it: the celiac level, the renal arteries, a
        # bifurcation). Elsewhere a stop inside the field is an early one.
        natural = at_edge or (over_arch if end == "proximal" else (reason == "split" or not distal_in_thorax))
        out.append(TrackStop(end, str(reason), path[i].copy(), float(s[i]), bool(at_edge), bool(natural)))
    return tuple(out)
