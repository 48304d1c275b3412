"""What the tracker returns: :class:`SectionRecord` per tracked plane, :class:`TrackStop` per
end of the path, and :class:`TrackingResult` for the whole (see :mod:`aortaiga.imaging.track`)."""

from __future__ import annotations

import dataclasses
from typing import Optional

import numpy as np
from jaxtyping import Bool, Float, Int

from .volume import Volume

__all__ = ["SectionRecord", "TrackStop", "TrackingResult"]


@dataclasses.dataclass(frozen=True)
class SectionRecord:
    """One tracked cross-section (a plane perpendicular to the path).

    Attributes:
        index: position of the plane along :attr:`TrackingResult.path_lps` (0 = ascending root).
        segment: ``"ascending"``, ``"arch"`` or ``"descending"``.
        centroid_lps: ``(3,)`` centroid of the section, LPS mm.
        normal_lps: ``(3,)`` unit plane normal, pointing along the path order (root -> distal).
        area_mm2: section area in mm^2 (in the oblique plane).
        d_min_mm, d_max_mm: minor/major axes of the moment-equivalent ellipse, mm.
        lumen_intensity, background_intensity: medians inside the section core and in the ring
            around it (image units); their mean is the local lumen iso-level.
        slice_index: fractional axial slice index (axis 0 of :attr:`TrackingResult.volume`) of the
            centroid.
        dissected: the section is the brighter (true) lumen of a dissection, not the whole aorta.
    """

    index: int
    segment: str
    centroid_lps: Float[np.ndarray, " 3"]
    normal_lps: Float[np.ndarray, " 3"]
    area_mm2: float
    d_min_mm: float
    d_max_mm: float
    lumen_intensity: float
    background_intensity: float
    slice_index: float
    dissected: bool = False

    @property
    def level(self) -> float:
        """Local lumen iso-level (image units): midway between lumen and background."""
        return 0.5 * (self.lumen_intensity + self.background_intensity)


@dataclasses.dataclass(frozen=True, eq=False)
class TrackStop:
    """Where and why one end of the tracked path stopped.

    Attributes:
        end: ``"proximal"`` (the ascending end: the root, or the upper end of a vessel that does
            not arch) or ``"distal"``.
        reason: the tracker's stop reason (``"valve plane"``, ``"chamber"``, ``"field end"``,
            ``"lost"``, ``"split"``, ``"size jump"``, ``"steps"``).
        point_lps: ``(3,)`` the centre of the last section kept, LPS mm.
        s_mm: its arclength along :attr:`TrackingResult.path_lps` (0 at the proximal end).
        at_field_edge: the end lies within 1.5 radii (+ two voxels) of the volume's boundary.
        natural: the path ends where the aorta ends in this image -- the field's edge; the
            proximal end once the path came over the arch and down the ascending aorta to where
            it stopped; the distal end below the diaphragm (no lung beside it) or at a
            bifurcation -- else tracking stopped early (the arch was not reached, or the
            descending aorta was lost beside the lung).
    """

    end: str
    reason: str
    point_lps: Float[np.ndarray, " 3"]
    s_mm: float
    at_field_edge: bool
    natural: bool

    def describe(self) -> str:
        """One line naming the place and the reason."""
        where = ", ".join(f"{v:.1f}" for v in self.point_lps)
        what = {"lost": "the section was lost", "split": "the section split or stepped off the path",
                "size jump": "the section's size jumped", "chamber": "it opened into a chamber",
                "valve plane": "it reached the valve plane", "field end": "it reached the field's edge",
                "steps": "it ran out of steps"}.get(self.reason, self.reason)
        return f"{self.end} end at s = {self.s_mm:.1f} mm (LPS {where}): {what}"


@dataclasses.dataclass(frozen=True, eq=False)
class TrackingResult:
    """What :func:`track_aorta` found.

    Attributes:
        mask: boolean aorta lumen mask, shape of the *given* volume, on its grid.
        records: tuple of :class:`SectionRecord`, ordered like ``path_lps`` (ascending root ->
            arch -> distal descending end).
        path_lps: ``(P, 3)`` section centroids in LPS mm, in the same order (P = len(records)).
        radius_mm: ``(P,)`` equivalent radius ``sqrt(area / pi)`` of each section, mm.
        convergence: ``(S,)`` the reference's convergence signal: in-plane distance (mm) between
            the centroids of consecutive axial slices of the descending pass, for the slices in
            ``convergence_slices`` (``convergence[0] = 0``).
        convergence_slices: ``(S,)`` axial slice indices (axis 0 of ``volume``) of that pass.
        arch_slice: the first arch slice ``K`` (axial index of ``volume``), or None when the
            descending pass reached the field's end without an arch (e.g. an abdominal scan).
        lumen_level: the lumen/background intensity iso-level (image units): median of the
            records' local levels; use it for sub-voxel surfaces.
        volume: the axial volume the tracking ran on.
        stop_reasons: ``(proximal, distal)``: why each end stopped (``"field end"``,
            ``"chamber"``, ``"lost"``, ``"split"``, ``"size jump"``, ``"steps"``).
        mask_axial: the same mask on the grid of ``volume`` (the axial stack).
        stops: ``(proximal, distal)`` :class:`TrackStop` -- where and why each end stopped.
        branch_ostia: the :class:`~aortaiga.imaging.branches.BranchOstium` of the branches that
            leave the tracked aorta (kept out of the mask), ordered along the path. With the
            three supra-aortic ones found, the records' segments are anatomical: ascending up to
            the brachiocephalic ostium, arch to 1.5 left-subclavian diameters past its ostium.
        mask_end_cuts: ``(2, K, 3)`` outward unit normals (LPS) of the ``K`` planes through each
            end centre (proximal, distal) that cut the mask there (today one, square to the
            path's direction; ``None`` where the tracker did not say).
        dissection: ``((s_start, s_end), ...)`` arclength ranges (mm along ``path_lps``) where
            the path runs in a dissection's brighter (true) lumen (:mod:`aortaiga.imaging.dissection`).
    """

    mask: Bool[np.ndarray, "n0 n1 n2"]
    records: tuple
    path_lps: Float[np.ndarray, "P 3"]
    radius_mm: Float[np.ndarray, " P"]
    convergence: Float[np.ndarray, " S"]
    convergence_slices: Int[np.ndarray, " S"]
    arch_slice: Optional[int]
    lumen_level: float
    volume: Volume
    stop_reasons: tuple
    mask_axial: Optional[Bool[np.ndarray, "a0 a1 a2"]] = None

    stops: tuple = ()
    branch_ostia: tuple = ()
    dissection: tuple = ()
    mask_end_cuts: Optional[Float[np.ndarray, "2 K 3"]] = None

    @property
    def complete(self) -> bool:
        """Both ends stopped where the aorta ends in the image (:attr:`TrackStop.natural`)."""
        return bool(self.stops) and all(st.natural for st in self.stops)
