"""Branch ostia of the tracked aorta: where each side branch leaves it, which way, how wide.

:func:`aortaiga.imaging.track.track_aorta` keeps the branches out of the aortic mask; this
module finds them again *beside* the mask and reports each ostium as a :class:`BranchOstium`
(the model of a branched aorta needs where each branch attaches, along which axis and how
thick). Everything is measured on the axial stack the tracker ran on, in LPS mm, against the
intensities and sizes the tracker measured on the aorta itself (the nearest record's lumen,
background and area): no threshold is tuned to one image.

The algorithm (:func:`find_branch_ostia`):

1. **Crop and detection grid.** Only the box of the mask grown by ``reach_mm`` is read (a
   branch is judged on its first ``reach_mm``, 30 mm, from the wall): the cost follows the aorta,
   not the field of view. Components and distances are computed on a grid of block means,
   ``b = floor(min_diameter_mm / (1.5 spacing))`` voxels per block and axis (at least 1): the
   thinnest branch reported still spans 1.5 of its voxels, the distance transform and the
   labelling (the cost) run on ``b^3`` fewer voxels, and averaging lowers the noise that breaks
   CT lumen into specks. (A 0.84 x 0.84 x 1 mm CT: 2 x 2 x 2 blocks; 1.5 mm voxels: none.) Every
   measurement below that needs resolution -- the wall, the contact's intensities, the section
   -- reads the full-resolution image.
2. **Lumen-like voxels outside the mask.** A branch carries the aorta's blood, so its voxels are
   brighter than the local lumen iso-level (the nearest record's
   :attr:`~aortaiga.imaging.track.SectionRecord.level`, half-way between the aortic lumen and its
   surroundings: the partial-volume boundary), and not brighter than the lumen by more than
   ``bone_fraction`` (0.75) x the local contrast (lumen - background): CT bone cortex and calcium
   are brighter than contrast blood and must not join a branch to the ribs or the spine (in MR
   bone is dark and the bound is moot). Only voxels within ``reach_mm`` of the mask count. The
   levels are applied twice: first the records' range on the whole crop (cheap), then, on the
   components that touch the mask and reach ``min_length_mm``, each voxel's nearest record's
   level (MR coil sensitivity and the CT bolus vary along the aorta).
3. **Components that touch the mask** (6-connected), with ``d`` the distance transform of the
   complement of the mask (the distance from the aortic wall). Each is split two voxels from the
   wall into its distal parts that reach ``min_length_mm`` (two ostia whose bases a thin layer
   of lumen outside the mask joins separate there), every near-wall voxel going to the nearest
   distal part.
4. **Per candidate** (cheapest first; the decision stops at the first reason it is not a branch):

   * the *contact* is its voxels next to the mask (``d`` <= one voxel step);
   * the *ostium centre* ``position_lps`` is the contact's centroid moved along the local wall
     normal (radial from the nearest record's centre, perpendicular to its tangent) onto the
     wall. The ostium is a hole in the wall, so the wall radius is read where the wall still is:
     on 16 radial lines through a ring just outside the contact, where the image first falls
     below the local level (the mask is not used: its margin and its own errors would bias it),
     their median radius placing the centre;
   * ``s_mm`` is the arclength of its projection onto the path polyline; ``segment`` the nearest
     record's;
   * the *reach* is ``max d``: a branch has a length, noise specks and the partial-volume rim of
     the aorta do not;
   * the *direction* is the centroid of its voxels ``direction_range_mm`` (5-15 mm) from the wall
     minus the ostium centre: far enough that the ostium's flare does not bias it, near enough
     that the branch's own curvature does not (a branch that leaves the field earlier: its voxels
     from half its reach on);
   * the *contact's lumen*: the median intensity of the contact, and the *dip*: for each contact
     voxel the deepest valley (a minimum between two brighter parts) of the intensity along the
     wall normal from 3 voxels inside the aorta to 2 beyond (image smoothed by half a voxel), the
     median over the contact; both in units of the local contrast;
   * the *thickness*: the inscribed radius (distance transform of the candidate) over the
     direction band; and ``diameter_mm``, read on the plane perpendicular to the direction
     ``downstream_mm`` (8 mm) beyond the ostium (2 or 4 mm nearer where that plane leaves the
     field) as the area-equivalent diameter of the lumen there, weighted by partial volume
     (``sum(clip((I - background) / contrast, 0, 1)) x pixel area`` over the region above the level
     grown by one voxel: blur keeps the integral of the lumen, so a small branch's diameter is
     not lost to the threshold). Where the region runs off that plane (more than ~2 inscribed
     diameters wide: a chamber, the aorta's continuation) the section is *open*.

5. **What is a branch.** A candidate is kept when

   * its ostium lies on the tracked aorta's side: more than the local aortic radius from each end
     of the path, and at most a quarter of its contact beyond an end plane (the lumen that
     continues through a tracked end -- the heart below the root, the aorta beyond a stop --
     is not a branch);
   * it reaches at least ``min_length_mm`` (10 mm) from the wall;
   * its downstream section is closed, and its diameter lies between ``min_diameter_mm`` (3 mm:
     below, at CTA/MRA voxel sizes, a "vessel" is noise or partial volume) and
     ``max_diameter_fraction`` (0.9) x the local aortic diameter (a side branch is narrower than
     its parent; the heart, the aorta's continuation and a pulmonary trunk as wide as the aorta
     are not branches);
   * the lumen is continuous through the contact: a branch's ostium is a hole in the aortic
     wall, so the blood runs from the aorta into the branch without a dip, while a vessel merely
     touching the aorta (the pulmonary trunk along the ascending aorta, a vein over the arch)
     keeps a wall and a gap between the two lumina, which partial volume blurs but does not
     remove: the contact's median intensity must lie within ``max_dip_fraction`` (1/3) of the
     contrast below the lumen, and the median dip must stay below the same fraction (a 0.5 mm
     gap at 1 mm voxels dips by ~0.5 of the contrast, a real ostium by the noise, < 0.1);
   * it leaves the aorta at an angle: more than ``min_angle_deg`` (25 degrees) between its
     direction and the local path tangent; and, where its direction band is clearly elongated
     (the largest standard deviation of its voxels > 2 x the second), between the principal
     axis of the band and the tangent. A vessel that touches the aorta runs along it: its voxels
     at a given distance from the wall form a strip along the aorta whose centroid lies radially
     out (the direction alone does not see it) but whose long axis lies along the tangent; a
     branch's band is a short tube (long along the branch) or a disc (a thick branch), whose
     long axis is not along the aorta or is not defined.

6. **Names.** When exactly three kept branches are supra-aortic (they leave upwards, from the
   arch: the records the tracker labelled ``"arch"``, widened by one aortic diameter either
   side), they are named ``"brachiocephalic"``, ``"left_common_carotid"``,
   ``"left_subclavian"`` in their order along the path; every other branch is ``"branch_1"``,
   ``"branch_2"``, ... in path order.

Accuracy (positions against the truth's wall exit, directions, diameters): on the analytic
phantom (1.6-2 mm voxels) < 1 mm, < 5 degrees, < 3 %; on the label-driven CTA/MRA phantoms
(1.5 mm voxels) the positions lie 2-5 mm from the truth's origin (which sits 1.5-4 mm beyond the
wall, inside the branch), directions < 15 degrees, diameters within 5 %.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt
from jaxtyping import Bool, Float
from scipy import ndimage
from scipy.spatial import cKDTree

from ..errors import InputError
from .track_result import SectionRecord
from .volume import Volume


__all__ = ["BranchOptions", "BranchOstium", "find_branch_ostia", "SUPRA_AORTIC_NAMES"]

_NAN = float("nan")

#: Names of the three supra-aortic branches, in their order along the arch (root -> distal).
SUPRA_AORTIC_NAMES = ("brachiocephalic", "left_common_carotid", "left_subclavian")


@dataclasses.dataclass(frozen=True, eq=False)
class BranchOstium:
    """Where a branch leaves the aorta (LPS mm).

    Attributes:
        name: ``"brachiocephalic"``, ``"left_common_carotid"``, ``"left_subclavian"`` when three
            supra-aortic branches are found on the arch (in that order along the path);
            otherwise ``"branch_1"``, ``"branch_2"``, ... in path order.
        s_mm: arclength of the ostium along the tracked path (``path_lps[0]`` = 0), mm.
        position_lps: ``(3,)`` centre of the ostium, on the aortic wall.
        direction_lps: ``(3,)`` unit direction of the branch leaving the aorta.
        diameter_mm: approximate lumen diameter ~``downstream_mm`` (8 mm) beyond the ostium.
        segment: the ``segment`` of the nearest tracked record (``"ascending"``, ``"arch"``,
            ``"descending"``).
    """

    name: str
    s_mm: float
    position_lps: Float[np.ndarray, " 3"]
    direction_lps: Float[np.ndarray, " 3"]
    diameter_mm: float

    segment: str

    def as_dict(self) -> dict:
        """JSON-ready (lists of floats, mm)."""
        return {
            "name": self.name,
            "s_mm": float(self.s_mm),
            "position_lps": [float(v) for v in self.position_lps],
            "direction_lps": [float(v) for v in self.direction_lps],
            "diameter_mm": float(self.diameter_mm),
            "segment": self.segment,
        }


@dataclasses.dataclass
class _Candidate:
    """Everything measured on one component (kept or not): the decision's inputs, for tests.
    Measurements not reached (the decision stopped earlier) stay NaN."""

    voxels: np.ndarray  # (n, 3) LPS centres of its detection-grid voxels
    reach_mm: float  # max distance from the mask
    position_lps: np.ndarray  # ostium centre on the wall
    contact_lps: np.ndarray  # centroid of the contact voxels
    record: int  # the nearest record
    s_mm: float
    aorta_diameter_mm: float
    beyond_end: float = _NAN  # fraction of the contact beyond the end planes of the path
    end_margin: float = _NAN  # arclength from the nearer path end, less that end's aortic radius
    direction_lps: np.ndarray = None
    angle_deg: float = _NAN  # direction vs the local path tangent
    axis_angle_deg: float = _NAN  # principal axis of the direction band vs the tangent
    elongation: float = _NAN  # sqrt(largest / second eigenvalue) of the band's covariance
    contact_deficit: float = _NAN  # (lumen - median contact intensity) / contrast
    dip: float = _NAN  # median valley depth along the wall normals / contrast
    inscribed_diameter_mm: float = _NAN
    diameter_mm: float = _NAN
    section: str = ""  # "closed", "open" (wider than the section read), "outside" (left the field)
    reason: str | None = None  # why it is not a branch (None: it is)


@dataclasses.dataclass(frozen=True)
class BranchOptions:
    """Tuning of :func:`find_branch_ostia` (see the module docstring for how each is used).

    Attributes:
        min_length_mm: how far from the wall a branch must reach, mm.
        reach_mm: how far from the aortic mask voxels are looked at, mm.
        min_diameter_mm: the smallest branch diameter reported, mm.
        max_diameter_fraction: the largest branch diameter, as a fraction of the local aortic
            diameter.
        max_dip_fraction: the deepest dip of the lumen through the contact, as a fraction of the
            local contrast (lumen - background).
        bone_fraction: voxels brighter than lumen + this x contrast are not blood (CT bone).
        min_angle_deg: the smallest angle between a branch and the local path tangent, degrees.
        direction_range_mm: ``(near, far)`` distances from the wall (mm) whose voxels give the
            direction.
        downstream_mm: where (beyond the ostium, along the direction, mm) the diameter is
            measured.
    """

    min_length_mm: float = 10.0
    reach_mm: float = 30.0
    min_diameter_mm: float = 3.0
    max_diameter_fraction: float = 0.9
    max_dip_fraction: float = 1.0 / 3.0
    bone_fraction: float = 0.75
    min_angle_deg: float = 25.0
    direction_range_mm: tuple = (5.0, 15.0)
    downstream_mm: float = 8.0

    def as_floats(self) -> "BranchOptions":
        """The same options with every number a Python float (ints and numpy scalars given)."""
        names = [f.name for f in dataclasses.fields(self) if f.name != "direction_range_mm"]
        try:
            values = {name: float(getattr(self, name)) for name in names}
            near_far = tuple(float(v) for v in self.direction_range_mm)
        except (TypeError, ValueError) as exc:
            raise InputError(f"find_branch_ostia: every option must be a number ({exc})") from None
        return BranchOptions(**values, direction_range_mm=near_far)


def find_branch_ostia(
    volume: Volume,
    mask: Bool[np.ndarray, "n0 n1 n2"],
    path_lps: Float[npt.ArrayLike, "P 3"],
    records: Sequence[SectionRecord],
    *,
    options: BranchOptions | None = None,
) -> tuple[BranchOstium, ...]:
    """The ostia of the branches that leave the tracked aorta (see module docstring).

    Args:
        volume: the axial :class:`Volume` the tracker ran on (``TrackingResult.volume``).
        mask: the aortic lumen mask on its grid (``TrackingResult.mask_axial``), boolean.
        path_lps: ``(P, 3)`` tracked centroids, root -> distal (``TrackingResult.path_lps``).
        records: the ``P`` :class:`~aortaiga.imaging.track.SectionRecord` of the path (their
            ``lumen_intensity``, ``background_intensity``, ``level``, ``area_mm2``,
            ``normal_lps``, ``segment``).
        options: :class:`BranchOptions` (default ``BranchOptions()``).

    Returns:
        The ostia, ordered along the path (:class:`BranchOstium`); empty when there are none.

    Raises:
        InputError: inconsistent inputs (mask shape, path and records of different lengths,
            an empty mask, bad options).
    """
    if options is not None and not isinstance(options, BranchOptions):
        raise InputError(f"find_branch_ostia: options= must be a BranchOptions, got {type(options).__name__}")
    prm = (BranchOptions() if options is None else options).as_floats()
    kept = sorted((c for c in _candidates(volume, mask, path_lps, records, prm) if c.reason is None),
                  key=lambda c: c.s_mm)
    return _name(kept, tuple(records), np.asarray(path_lps, np.float64).reshape(-1, 3))


# ---------------------------------------------------------------------------------------------
# inputs and the crop
# ---------------------------------------------------------------------------------------------
class _Ctx:
    """The crop at full resolution (for every measurement) and its detection grid (for the
    components and the distance from the wall), with the per-record quantities.

    The detection grid averages blocks of ``b`` voxels per axis, ``b = floor(min_diameter /
    (1.5 spacing))`` (at least 1): the smallest branch reported still spans 1.5 of its voxels,
    and the distance transform and the labelling -- the cost of the method -- run on ``b^3``
    fewer voxels (and averaging lowers the noise that breaks CT lumen into specks)."""

    def __init__(self, volume: Volume, mask: np.ndarray, path: np.ndarray, records, prm: BranchOptions):
        self.sp = volume.spacing
        self.h = float(self.sp.max())  # the coarsest voxel step
        self.hmin = float(self.sp.min())
        self.path = path
        self.records = records
        self.lumen = np.array([r.lumen_intensity for r in records], np.float64)
        self.bg = np.array([r.background_intensity for r in records], np.float64)
        scale = max(1.0, float(np.max(np.abs(self.lumen))))
        self.contrast = np.maximum(self.lumen - self.bg, 1e-6 * scale)
        self.level = 0.5 * (self.lumen + self.bg)
        self.upper = self.lumen + prm.bone_fraction * self.contrast
        self.r_aorta = np.sqrt(np.array([r.area_mm2 for r in records], np.float64) / np.pi)
        self.tangents = _path_tangents(path, records)
        self.s_path = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
        self.tree = cKDTree(path)
        # the crop: the mask's box grown by the reach and a few voxels (sections, profiles)
        any_ax = [np.flatnonzero(np.any(mask, axis=tuple(k for k in range(3) if k != a))) for a in range(3)]
        pad = np.ceil((prm.reach_mm + 3 * self.h) / self.sp).astype(int)
        lo = np.maximum(np.array([a[0] for a in any_ax]) - pad, 0)
        hi = np.minimum(np.array([a[-1] for a in any_ax]) + pad + 1, np.asarray(volume.shape))
        self.lo = lo
        b = np.floor(max(prm.min_diameter_mm, 1e-3) / (1.5 * self.sp)).astype(int)
        self.b = np.clip(b, 1, hi - lo)
        box = tuple(slice(int(a), int(c)) for a, c in zip(lo, hi))
        self.img = np.asarray(volume.array[box], np.float32)
        self.mask = mask[box]
        self.shape = np.asarray(self.img.shape)
        self.affine = volume.affine.copy()
        self.affine[:3, 3] = volume.index_to_lps(lo.astype(np.float64))
        self.inv = np.linalg.inv(self.affine)
        # the detection grid: block means (the mask: the majority of the block)
        if np.all(self.b == 1):
            self.gimg, self.gmask = self.img, self.mask
        else:
            self.gimg = _block_sum(self.img, self.b, np.float32) / np.float32(np.prod(self.b))
            self.gmask = _block_sum(self.mask, self.b, np.uint16) * 2 > np.prod(self.b)
        self.gsp = self.sp * self.b
        self.gaffine = self.affine.copy()
        self.gaffine[:3, :3] = self.affine[:3, :3] * self.b
        self.gaffine[:3, 3] = self.affine[:3, :3] @ ((self.b - 1) / 2.0) + self.affine[:3, 3]

    def to_lps(self, ix):
        return np.asarray(ix, np.float64) @ self.affine[:3, :3].T + self.affine[:3, 3]

    def g_to_lps(self, ix):
        return np.asarray(ix, np.float64) @ self.gaffine[:3, :3].T + self.gaffine[:3, 3]

    def to_index(self, p):
        return np.asarray(p, np.float64) @ self.inv[:3, :3].T + self.inv[:3, 3]

    def sample(self, p, cval=np.nan):
        """The full-resolution image at LPS points ``p (..., 3)`` (trilinear)."""
        p = np.asarray(p, np.float64)
        ix = self.to_index(p.reshape(-1, 3))
        return ndimage.map_coordinates(self.img, ix.T, order=1, mode="constant", cval=cval).reshape(p.shape[:-1])

    def in_mask(self, p):
        """Whether LPS points ``p (..., 3)`` fall in a mask voxel (nearest voxel; False outside)."""
        p = np.asarray(p, np.float64)
        ix = np.rint(self.to_index(p.reshape(-1, 3))).astype(np.int64)
        ok = np.all((ix >= 0) & (ix < self.shape), axis=1)
        out = np.zeros(len(ix), bool)
        out[ok] = self.mask[tuple(ix[ok].T)]
        return out.reshape(p.shape[:-1])

    def radial(self, p, j):
        """Unit wall normals at points ``p (n, 3)``: from record ``j``'s centre, perpendicular to
        its tangent."""
        t = self.tangents[j]
        v = p - self.path[j]
        v = v - np.sum(v * t, axis=-1, keepdims=True) * t
        n = np.linalg.norm(v, axis=-1, keepdims=True)
        fallback = np.cross(t, [1.0, 0.0, 0.0] if abs(float(t[0])) < 0.9 else [0.0, 1.0, 0.0])
        return np.where(n > 1e-9, v / np.maximum(n, 1e-12), fallback)


def _block_sum(a, b, dtype):
    """Sums over blocks of ``b`` voxels per axis (the trailing partial blocks dropped)."""
    nb = np.asarray(a.shape) // b
    out = np.zeros(tuple(nb), dtype)
    for i in range(b[0]):
        for j in range(b[1]):
            for k in range(b[2]):
                out += a[i: nb[0] * b[0]: b[0], j: nb[1] * b[1]: b[1], k: nb[2] * b[2]: b[2]]
    return out


def _check_inputs(volume, mask, path_lps, records, prm: BranchOptions):
    if not isinstance(volume, Volume):
        raise InputError(f"find_branch_ostia needs an aortaiga Volume, got {type(volume).__name__}")
    mask = np.asarray(mask)
    if mask.shape != volume.shape:
        raise InputError(f"the mask {mask.shape} is not on the volume's grid {volume.shape}: give "
                         "TrackingResult.mask_axial with TrackingResult.volume")
    path = np.asarray(path_lps, np.float64).reshape(-1, 3)
    records = tuple(records)
    if len(path) == 0 or len(path) != len(records):
        raise InputError(f"path_lps ({len(path)} points) and records ({len(records)}) must be the same, non-empty "
                         "length")
    if not np.all(np.isfinite(path)):
        raise InputError("path_lps must be finite")
    if not np.any(mask):
        raise InputError("the aortic mask is empty: nothing to find branches on")
    lo, hi = prm.direction_range_mm
    if not (0 < prm.min_length_mm <= prm.reach_mm and 0 <= lo < hi and prm.min_diameter_mm >= 0
            and prm.max_diameter_fraction > 0 and prm.max_dip_fraction > 0 and prm.bone_fraction > 0
            and 0 <= prm.min_angle_deg < 90 and prm.downstream_mm > 0):
        raise InputError(f"find_branch_ostia: inconsistent parameters {prm}")
    return mask.astype(bool, copy=False), path, records


def _path_tangents(path, records):
    """Unit tangents of the path: the records' plane normals (re-cut perpendicular to the
    centred chord by the tracker), or the centred chord where a normal is missing."""
    t = np.array([np.asarray(r.normal_lps, np.float64).reshape(3) for r in records])
    chord = np.gradient(path, axis=0) if len(path) > 1 else np.tile([0.0, 0.0, 1.0], (len(path), 1))
    bad = ~np.isfinite(t).all(axis=1) | (np.linalg.norm(t, axis=1) < 0.5)
    t[bad] = chord[bad]
    return t / np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12)


# ---------------------------------------------------------------------------------------------
# the candidates
# ---------------------------------------------------------------------------------------------
def _candidates(volume, mask, path_lps, records, prm: BranchOptions) -> list[_Candidate]:
    mask, path, records = _check_inputs(volume, mask, path_lps, records, prm)
    cx = _Ctx(volume, mask, path, records, prm)
    img, m = cx.gimg, cx.gmask
    gh = float(cx.gsp.max())
    contact_d = 1.01 * gh  # next to the mask: one (detection) voxel step along any axis

    # lumen-like voxels outside the mask, within the reach; first the records' range ...
    dist = ndimage.distance_transform_edt(~m, sampling=cx.gsp).astype(np.float32)
    cand = (img > cx.level.min()) & (img < cx.upper.max()) & (dist <= prm.reach_mm)
    cand &= ~m
    lab, n = ndimage.label(cand)
    touching = _touching(lab, cand & (dist <= contact_d))
    if touching.size == 0:
        return []
    # ... then, on the components that touch the mask and reach far enough, each voxel against
    # its nearest record's levels
    objs = ndimage.find_objects(lab)
    far_enough = [k for k in touching if _reach(lab, dist, objs[k - 1], k, cx.gsp, prm.min_length_mm) >= prm.min_length_mm]
    touching = np.asarray(far_enough, int)
    keep = np.zeros(n + 1, bool)
    keep[touching] = True
    vox = np.argwhere(keep[lab])
    if len(vox) == 0:
        return []
    _, near = cx.tree.query(cx.g_to_lps(vox))
    vals = img[tuple(vox.T)]
    ok = (vals > cx.level[near]) & (vals < cx.upper[near])
    cand = np.zeros_like(cand)
    cand[tuple(vox[ok].T)] = True
    lab, n = ndimage.label(cand)
    touching = _touching(lab, cand & (dist <= contact_d))

    out = []
    objs = ndimage.find_objects(lab)
    split_mm = 2.0 * gh
    for k in touching:
        sl = _grow(objs[k - 1], 2, cand.shape)
        comp = lab[sl] == k
        dcomp = np.where(comp, dist[sl], 0.0)
        if dcomp.max() < prm.min_length_mm:
            continue
        # split at split_mm from the wall into the distal parts that reach min_length, each with
        # the near-wall voxels closest to it
        far, nf = ndimage.label(comp & (dcomp > split_mm))
        reach = ndimage.maximum(dcomp, far, np.arange(1, nf + 1)) if nf else []
        parts = [i + 1 for i in range(nf) if reach[i] >= prm.min_length_mm]
        if not parts:
            continue
        if nf == 1:
            owner = comp.astype(np.int32)
        else:
            owner = np.where(np.isin(far, parts), far, 0)
            base = np.argwhere((owner > 0) & (dcomp <= split_mm + 2 * gh))
            rest = np.argwhere(comp & (far == 0))
            if len(base) and len(rest):
                _, nb = cKDTree(base * cx.gsp).query(rest * cx.gsp)
                owner[tuple(rest.T)] = owner[tuple(base[nb].T)]
        offset = np.array([s.start for s in sl])
        for i in parts:
            c = _measure(cx, prm, owner == i, dcomp, offset, contact_d)
            if c is not None:
                out.append(c)
    return out


def _reach(lab, dist, sl, k, spacing, needed) -> float:
    """Largest distance from the wall in component ``k`` (bounding box ``sl``); 0 where the box
    is too small to reach ``needed`` (most components: specks of noise beside the wall)."""
    extent = np.array([s.stop - s.start for s in sl]) * spacing
    if np.linalg.norm(extent) + spacing.max() < needed:
        return 0.0
    sub = lab[sl] == k
    return float(dist[sl][sub].max())


def _touching(lab, contact):
    t = np.unique(lab[contact])
    return t[t > 0]


def _grow(sl, k, shape):
    return tuple(slice(max(s.start - k, 0), min(s.stop + k, n)) for s, n in zip(sl, shape))


def _measure(cx: _Ctx, prm: BranchOptions, part, dcomp, offset, contact_d) -> _Candidate | None:
    """Measure one candidate (on the detection grid: its voxels and their distance from the
    wall; on the full-resolution image: the wall, the contact's intensities, the section),
    cheapest first: the decision stops at the first reason it is not a branch."""
    vox_local = np.argwhere(part)
    d = dcomp[tuple(vox_local.T)]
    pts = cx.g_to_lps(vox_local + offset)
    contact = d <= contact_d
    if not np.any(contact):
        return None
    pc = pts[contact]
    c_lps = pc.mean(axis=0)
    _, j = cx.tree.query(c_lps)
    t_j = cx.tangents[j]
    position = _wall_point(cx, c_lps, pc)
    s = _arclength(position, cx.path, cx.s_path)
    c = _Candidate(voxels=pts, reach_mm=float(d.max()), position_lps=position, contact_lps=c_lps, record=int(j),
                   s_mm=s, aorta_diameter_mm=2.0 * float(cx.r_aorta[j]))
    # contact beyond the path's end planes: the lumen continues through the tracked end
    _, jc = cx.tree.query(pc)
    eps = 0.5 * cx.hmin
    P = len(cx.path)
    beyond = ((jc == 0) & (((pc - cx.path[0]) @ cx.tangents[0]) < -eps)) | (
        (jc == P - 1) & (((pc - cx.path[-1]) @ cx.tangents[-1]) > eps))
    c.beyond_end = float(beyond.mean())
    c.end_margin = float(min(s - cx.r_aorta[0], cx.s_path[-1] - cx.r_aorta[-1] - s))
    c.reason = _judge(c, prm)
    if c.reason:
        return c
    # direction: the centroid of the voxels direction_range from the wall, minus the ostium
    # (a branch that leaves the field earlier: its far half)
    lo_d, hi_d = prm.direction_range_mm
    lo_eff = min(lo_d, 0.5 * c.reach_mm)
    band = (d >= lo_eff) & (d <= max(hi_d, lo_eff))
    if band.sum() < 3:
        return None
    pb = pts[band]
    direction = pb.mean(axis=0) - position
    nd = np.linalg.norm(direction)
    if nd < 1e-9:
        return None
    c.direction_lps = direction / nd
    c.angle_deg = _angle(c.direction_lps, t_j)
    ev, evec = np.linalg.eigh(np.cov((pb - pb.mean(axis=0)).T))
    c.elongation = float(np.sqrt(max(ev[-1], 0.0) / max(ev[-2], 1e-12)))
    c.axis_angle_deg = _angle(evec[:, -1], t_j)
    # the contact: its median intensity, and the dip along the wall normals (full resolution)
    c.contact_deficit = float((cx.lumen[j] - np.median(cx.sample(pc))) / cx.contrast[j])
    c.dip = _dip(cx, pc, j)
    c.reason = _judge(c, prm)
    if c.reason:
        return c
    # thickness: the inscribed radius over the direction band (less half a voxel: the nearest
    # outside voxel centre lies on average that far beyond the edge)
    vb = vox_local[band]
    box = tuple(slice(int(a), int(b) + 1) for a, b in zip(vb.min(axis=0), vb.max(axis=0)))
    grow = _grow(box, int(np.ceil(cx.r_aorta.max() / cx.gsp.min())) + 1, part.shape)
    sub = part[grow]
    inside = ndimage.distance_transform_edt(np.pad(sub, 1), sampling=cx.gsp)[1:-1, 1:-1, 1:-1]
    r_in = float(inside[tuple((vb - [g.start for g in grow]).T)].max())
    c.inscribed_diameter_mm = max(2.0 * r_in - float(cx.gsp.min()), 0.0)
    # the diameter downstream_mm beyond the ostium (nearer where that leaves the field)
    for off in (0.0, -2.0, -4.0):
        diam, section = _section_diameter(cx, position + (prm.downstream_mm + off) * c.direction_lps, c.direction_lps,
                                          r_in, j)
        if section != "outside":
            break
    c.section = section
    c.diameter_mm = float(diam) if section == "closed" else c.inscribed_diameter_mm
    c.reason = _judge(c, prm)
    return c


def _angle(v, t) -> float:
    """Angle (degrees, 0-90) between the lines along ``v`` and ``t``."""
    return float(np.degrees(np.arccos(np.clip(abs(float(np.dot(v, t))), 0.0, 1.0))))


def _wall_point(cx: _Ctx, c_lps, pc, n_lines: int = 16):
    """The ostium centre on the aortic wall: ``c_lps`` (the contact centroid) moved along the
    local wall normal to the wall radius measured *around* the ostium.

    The ostium is a hole in the wall, so the wall is read where it still is: on ``n_lines``
    radial lines through a ring just outside the contact (its largest lateral extent plus one
    voxel), each from half the aortic radius outwards to where the image first falls below the
    local level (the partial-volume boundary; the mask is not used, its margin and its
    own errors would bias the radius). The median radius, measured from the nearest record's
    axis, places the centre. Falls back to ``c_lps`` where no line finds the wall."""
    _, j = cx.tree.query(c_lps)
    n0 = cx.radial(c_lps[None], j)[0]
    t = cx.tangents[j]
    e2 = np.cross(t, n0)
    lat = pc - c_lps
    lat = lat - np.outer(lat @ n0, n0)
    rho = float(np.sqrt(np.max(np.sum(lat * lat, axis=1)))) + cx.h
    ang = np.linspace(0.0, 2 * np.pi, n_lines, endpoint=False)
    ring = c_lps + rho * (np.cos(ang)[:, None] * t + np.sin(ang)[:, None] * e2)
    _, jr = cx.tree.query(ring)
    radii = []
    step = 0.25 * cx.hmin
    for q, k in zip(ring, jr):
        n = cx.radial(q[None], k)[0]
        v = q - cx.path[k]
        base = cx.path[k] + np.dot(v, cx.tangents[k]) * cx.tangents[k]
        r = np.arange(0.5 * cx.r_aorta[k], 1.5 * cx.r_aorta[k] + 3 * cx.h, step)
        prof = cx.sample(base + r[:, None] * n)
        below = np.flatnonzero(~(prof >= cx.level[k]))  # NaN (outside the crop) counts as below
        if below.size == 0 or below[0] == 0 or not np.isfinite(prof[below[0]]):
            continue
        i = below[0]
        a, b = prof[i - 1], prof[i]
        f = (a - cx.level[k]) / max(a - b, 1e-12)
        radii.append(r[i - 1] + f * step)
    if not radii:
        return c_lps
    base = cx.path[j] + np.dot(c_lps - cx.path[j], t) * t
    return base + float(np.median(radii)) * n0


def _dip(cx: _Ctx, pc, j) -> float:
    """Median over the contact voxels of the deepest valley (a minimum between two brighter
    parts) of the intensity along the wall normal through the voxel, from 3 voxels inside the
    aorta to 2 beyond, on the image smoothed by a Gaussian of half a voxel; in contrast units."""
    ic = np.rint(cx.to_index(pc)).astype(int)
    lo = np.maximum(ic.min(axis=0) - 5, 0)
    hi = np.minimum(ic.max(axis=0) + 6, cx.shape)
    sub = ndimage.gaussian_filter(cx.img[tuple(slice(a, b) for a, b in zip(lo, hi))], 0.5, mode="nearest")
    t = np.arange(-3.0 * cx.h, 2.0 * cx.h + 1e-9, 0.25 * cx.hmin)
    n = cx.radial(pc, j)
    q = pc[:, None, :] + t[None, :, None] * n[:, None, :]
    ix = cx.to_index(q.reshape(-1, 3)) - lo
    prof = ndimage.map_coordinates(sub, ix.T, order=1, mode="nearest").reshape(len(pc), len(t))
    left = np.maximum.accumulate(prof, axis=1)
    right = np.maximum.accumulate(prof[:, ::-1], axis=1)[:, ::-1]
    valley = np.max(np.minimum(left, right) - prof, axis=1)
    return float(np.median(valley) / cx.contrast[j])


def _section_diameter(cx: _Ctx, centre, normal, r_in, j) -> tuple[float, str]:
    """Area-equivalent diameter of the partial-volume weighted lumen in the plane through
    ``centre`` perpendicular to ``normal``: the region above the level (not bone, not the aorta)
    around the centre, grown by a voxel, its pixels weighted by ``(I - background) /
    contrast`` clipped to [0, 1]. Returns ``(diameter, "closed")``, or ``(nan, "open")`` where
    the region runs off the plane (wider than ~2 inscribed diameters: a chamber, the aorta's
    continuation) or ``(nan, "outside")`` where the plane leaves the crop."""
    step = 0.5 * cx.hmin
    half = 2.0 * max(r_in, cx.h) + 3.0 * cx.h
    u = np.cross(normal, [1.0, 0.0, 0.0] if abs(normal[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    w = np.cross(normal, u)
    a = np.arange(-half, half + 1e-9, step)
    q = centre + a[:, None, None] * u + a[None, :, None] * w
    vals = cx.sample(q)
    aorta = cx.in_mask(q)
    frac = (vals - cx.bg[j]) / cx.contrast[j]
    valid = np.isfinite(frac)
    f0 = np.where(valid, frac, 0.0)
    bone = f0 > (cx.upper[j] - cx.bg[j]) / cx.contrast[j]
    lum = (f0 > 0.5) & ~bone & ~aorta
    lab, n = ndimage.label(lum)
    rr = np.hypot(*np.meshgrid(a, a, indexing="ij"))
    near = (lab > 0) & (rr <= max(r_in, cx.h))
    if not near.any():
        return float("nan"), ("outside" if not valid[rr <= max(r_in, cx.h)].all() else "open")
    region = lab == np.bincount(lab[near]).argmax()
    grow = ndimage.binary_dilation(region, iterations=max(1, int(np.ceil(cx.h / step))))
    if (~valid & grow).any():
        return float("nan"), "outside"
    grow &= ~bone & ~aorta
    if grow[0].any() or grow[-1].any() or grow[:, 0].any() or grow[:, -1].any():
        return float("nan"), "open"
    area = float(np.clip(f0[grow], 0.0, 1.0).sum()) * step * step
    return 2.0 * float(np.sqrt(area / np.pi)), "closed"


def _arclength(p, path, s_path) -> float:
    """Arclength of the projection of ``p`` onto the path polyline."""
    if len(path) == 1:
        return 0.0
    a, b = path[:-1], path[1:]
    e = b - a
    L2 = np.maximum(np.einsum("ij,ij->i", e, e), 1e-12)
    f = np.clip(np.einsum("ij,ij->i", p - a, e) / L2, 0.0, 1.0)
    q = a + f[:, None] * e
    i = int(np.argmin(np.linalg.norm(p - q, axis=1)))
    return float(s_path[i] + f[i] * np.sqrt(L2[i]))


# ---------------------------------------------------------------------------------------------
# the decision and the names
# ---------------------------------------------------------------------------------------------
def _judge(c: _Candidate, prm: BranchOptions) -> str | None:
    """Why ``c`` is not a branch, or None (see module docstring, step 5)."""
    if c.end_margin < 0 or c.beyond_end > 0.25:
        return "at a tracked end (the aorta's continuation, a chamber)"
    if c.reach_mm < prm.min_length_mm:
        return f"short ({c.reach_mm:.1f} mm from the wall)"
    if c.section == "open":
        return "no closed section downstream (a chamber, the aorta's continuation)"
    if c.diameter_mm < prm.min_diameter_mm:
        return f"thin ({c.diameter_mm:.1f} mm)"
    if c.diameter_mm > prm.max_diameter_fraction * c.aorta_diameter_mm:
        return f"wide ({c.diameter_mm:.1f} mm, aorta {c.aorta_diameter_mm:.1f} mm)"
    if c.contact_deficit > prm.max_dip_fraction:
        return f"dim contact ({c.contact_deficit:.2f} of the contrast below the lumen)"
    if c.dip > prm.max_dip_fraction:
        return f"dip through the contact ({c.dip:.2f} of the contrast)"
    if c.angle_deg < prm.min_angle_deg or (c.elongation > 2.0 and c.axis_angle_deg < prm.min_angle_deg):
        return f"runs along the aorta ({c.angle_deg:.0f} / {c.axis_angle_deg:.0f} degrees)"
    return None


def _name(kept: list[_Candidate], records, path) -> tuple[BranchOstium, ...]:
    """Name the supra-aortic branches when there are exactly three (module docstring, step 6)."""
    arch = [i for i, r in enumerate(records) if r.segment == "arch"]
    s_path = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    if arch:
        d = 2.0 * float(np.median([np.sqrt(records[i].area_mm2 / np.pi) for i in arch]))
        s_lo, s_hi = s_path[arch[0]] - d, s_path[arch[-1]] + d
    else:
        s_lo, s_hi = np.inf, -np.inf
    supra = [c for c in kept if c.direction_lps[2] > 0 and s_lo <= c.s_mm <= s_hi]
    named = {id(c): n for c, n in zip(supra, SUPRA_AORTIC_NAMES)} if len(supra) == 3 else {}
    out, k = [], 0
    for c in kept:
        name = named.get(id(c))
        if name is None:
            k += 1
            name = f"branch_{k}"
        out.append(BranchOstium(name=name, s_mm=float(c.s_mm), position_lps=np.array(c.position_lps, float),
                                direction_lps=np.array(c.direction_lps, float), diameter_mm=float(c.diameter_mm),
                                segment=records[c.record].segment))
    return tuple(out)
