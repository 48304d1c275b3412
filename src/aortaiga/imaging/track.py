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
inside the measured polar radius profile ``r_j(theta)`` (+ a margin of one voxel) of the nearest
tracked plane, between the two end planes: supra-aortic branches, the pulmonary artery and the
heart stay out however they touch the aorta.

Coordinates: LPS mm throughout (see :mod:`aortaiga.imaging.volume`); the tracking runs on the
axial stack (``to_axial``), and the mask is returned on the grid of the volume that was given.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Optional

import numpy as np
from scipy import ndimage

from ..errors import InputError, SeedError, TrackingError
from .segment import section_properties
from .branches import SUPRA_AORTIC_NAMES, find_branch_ostia
from .dissection import ENHANCED_FRACTION, FlapSplit, find_flap
from .tube_section import N_RAYS, TubeSection, segment_tube_section, tube_levels
from .volume import Volume, apply_affine

__all__ = ["SectionRecord", "TrackStop", "TrackingResult", "track_aorta", "track_aorta_reference"]

_N_ANGLES = N_RAYS  # rays of the polar radius profile of each section (7.5 degrees apart)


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
    centroid_lps: np.ndarray
    normal_lps: np.ndarray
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
    point_lps: np.ndarray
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
        dissection: ``((s_start, s_end), ...)`` arclength ranges (mm along ``path_lps``) where
            the path runs in a dissection's brighter (true) lumen (:mod:`aortaiga.imaging.dissection`).
    """

    mask: np.ndarray
    records: tuple
    path_lps: np.ndarray
    radius_mm: np.ndarray
    convergence: np.ndarray
    convergence_slices: np.ndarray
    arch_slice: Optional[int]
    lumen_level: float
    volume: Volume
    stop_reasons: tuple
    mask_axial: Optional[np.ndarray] = None
    stops: tuple = ()
    branch_ostia: tuple = ()
    dissection: tuple = ()

    @property
    def complete(self) -> bool:
        """Both ends stopped where the aorta ends in the image (:attr:`TrackStop.natural`)."""
        return bool(self.stops) and all(st.natural for st in self.stops)


# ---------------------------------------------------------------------------------------------
# volume preparation
# ---------------------------------------------------------------------------------------------
def _is_axial(volume: Volume) -> bool:
    d = volume.directions
    return bool(
        np.allclose(d[:, 0], [0, 0, 1], atol=1e-6)
        and np.allclose(d[:, 1], [0, 1, 0], atol=1e-6)
        and np.allclose(d[:, 2], [1, 0, 0], atol=1e-6)
    )


def _axial(volume: Volume) -> Volume:
    if _is_axial(volume):
        return volume
    from .reformat import to_axial  # helper module of the loader stage

    return to_axial(volume)


# ---------------------------------------------------------------------------------------------
# plane sampling and per-plane segmentation
# ---------------------------------------------------------------------------------------------
class _Sampler:
    """Samples planes (pixel ``step_mm``) from the axial volume in LPS mm, smoothed in-plane by
    a Gaussian of ``smoothing_mm`` (smoothing the plane, not the whole volume, keeps the cost
    proportional to the vessel, not to the field of view)."""

    def __init__(self, vol: Volume, image: np.ndarray, step_mm: float, smoothing_mm: float = 0.0):
        self.vol = vol
        self.image = image
        self.smoothing_mm = float(smoothing_mm)
        self.inv = np.linalg.inv(vol.affine)
        self.step = step_mm
        self.shape = np.asarray(image.shape)

    def plane(self, centre, normal, u_hint, half_width_mm):
        t = normal / np.linalg.norm(normal)
        u = u_hint - np.dot(u_hint, t) * t
        if np.linalg.norm(u) < 1e-6:
            u = np.cross(t, [1.0, 0.0, 0.0] if abs(t[0]) < 0.9 else [0.0, 1.0, 0.0])
        u /= np.linalg.norm(u)
        w = np.cross(t, u)
        n = int(np.ceil(half_width_mm / self.step))
        a = np.arange(-n, n + 1) * self.step
        pts = centre + a[:, None, None] * u + a[None, :, None] * w  # (2n+1, 2n+1, 3): [i_u, i_w]
        idx = apply_affine(self.inv, pts.reshape(-1, 3)).reshape(pts.shape)
        out = np.any((idx < -0.5) | (idx > self.shape - 0.5), axis=-1)
        vals = ndimage.map_coordinates(
            self.image, idx.reshape(-1, 3).T, order=1, mode="nearest"
        ).reshape(out.shape)
        if self.smoothing_mm > 0:
            vals = ndimage.gaussian_filter(vals, self.smoothing_mm / self.step, mode="nearest")
        return vals, out, u, w, n

    def to_lps(self, centre, u, w, n, rc):
        return centre + (rc[0] - n) * self.step * u + (rc[1] - n) * self.step * w


# ---------------------------------------------------------------------------------------------
# the tracking passes
# ---------------------------------------------------------------------------------------------
@dataclasses.dataclass
class _Plane:
    centre: np.ndarray
    normal: np.ndarray
    sec: TubeSection
    dissected: bool = False  # the section is the brighter (true) lumen of a dissection


def _vessel_direction(vol: Volume, image: np.ndarray, seed_lps, max_radius_mm: float) -> np.ndarray:
    """Unit LPS axis of the bright tube through the seed (sign: superior first).

    Multi-scale Hessian (Frangi et al. 1998): at each scale ``sigma`` the Hessian of the
    Gaussian-smoothed image at the seed is computed in LPS mm; a bright tube has two large
    negative eigenvalues across it and one near zero along it. The scale with the largest
    ``sigma^2 (|l2| + |l3|)`` wins and its near-zero eigenvector is the axis."""
    sp = vol.spacing
    A = vol.affine[:3, :3]
    Ainv = np.linalg.inv(A)
    idx = vol.lps_to_index(seed_lps)
    best, axis = -np.inf, np.array([0.0, 0.0, 1.0])
    for sigma in np.geomspace(1.5, max(2.0, 0.5 * max_radius_mm), 5):
        half = np.ceil(3 * sigma / sp).astype(int) + 1
        lo = np.maximum(np.floor(idx).astype(int) - half, 0)
        hi = np.minimum(np.floor(idx).astype(int) + half + 1, np.asarray(image.shape))
        crop = np.asarray(image[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]], np.float64)
        if min(crop.shape) < 3:
            continue
        at = tuple(np.clip(np.rint(idx).astype(int) - lo, 0, np.asarray(crop.shape) - 1))
        H = np.empty((3, 3))
        for i in range(3):
            for j in range(i, 3):
                order = [0, 0, 0]
                order[i] += 1
                order[j] += 1
                H[i, j] = H[j, i] = ndimage.gaussian_filter(crop, sigma / sp, order=order, mode="nearest")[at]
        H_lps = Ainv.T @ H @ Ainv
        ev, evec = np.linalg.eigh(H_lps)
        k = np.argsort(np.abs(ev))
        l1, l2, l3 = ev[k]
        if l2 >= 0 or l3 >= 0:
            continue
        score = sigma**2 * (abs(l2) + abs(l3))
        if score > best:
            best, axis = score, evec[:, k[0]]
    if axis[2] < 0:
        axis = -axis
    return axis / np.linalg.norm(axis)


def _robust_noise(vals: np.ndarray, region: np.ndarray) -> float:
    """Noise sigma (image units) where the image is homogeneous: 1.4826 x the median absolute
    deviation of the pixels of ``region`` from their 3 x 3 median (an edge-free estimate; the
    residual of a 3 x 3 median holds ~1.1 x the noise of a smooth region)."""
    resid = (vals - ndimage.median_filter(vals, size=3, mode="nearest"))[region]
    if resid.size < 9:
        return 0.0
    return 1.4826 * float(np.median(np.abs(resid - np.median(resid)))) / 1.1


def _ray_edges(vals: np.ndarray, centre, rmax_px: float, noise: float):
    """The first strong falling edge along 48 rays from ``centre``: per ray its radius (pixels;
    NaN where there is none) and the median of what lies 1-2.5 pixels beyond it.

    Along each ray the profile (half-pixel samples, smoothed over one sample) is
    differentiated; the edge is the first local minimum of the derivative steeper than 30 %
    of the ray's steepest one and than 3 noise sigmas per pixel: the lumen-wall edge comes
    before the (often steeper) wall-lung edge behind it."""
    theta = np.arange(_N_ANGLES) * (2 * np.pi / _N_ANGLES)
    s = np.arange(0.0, rmax_px, 0.5)
    rr = centre[0] + s[None, :] * np.cos(theta)[:, None]
    cc = centre[1] + s[None, :] * np.sin(theta)[:, None]
    prof = ndimage.map_coordinates(vals, [rr.ravel(), cc.ravel()], order=1, mode="nearest").reshape(rr.shape)
    prof = ndimage.gaussian_filter1d(prof, 1.0, axis=1, mode="nearest")
    d = np.gradient(prof, 0.5, axis=1)
    edge = np.full(_N_ANGLES, np.nan)
    beyond = np.full(_N_ANGLES, np.nan)
    for k in range(_N_ANGLES):
        dk = d[k]
        steep = min(-0.3 * float(np.max(-dk)), -3.0 * noise)
        cand = np.flatnonzero((dk[1:-1] <= dk[:-2]) & (dk[1:-1] <= dk[2:]) & (dk[1:-1] < steep)) + 1
        cand = cand[s[cand] >= 1.0]
        if len(cand):
            j = cand[0]
            edge[k] = s[j]
            far = (s >= s[j] + 1.0) & (s <= s[j] + 2.5)
            beyond[k] = float(np.median(prof[k, far])) if far.any() else np.nan
    return edge, beyond


def _dark_seed_check(planes, step) -> None:
    """Raise :class:`SeedError` for a seed darker than Otsu's threshold of the planes through
    it (air, lung, fat), and for one that is not in their brightest of three classes (soft
    tissue, muscle: a seed in a bright vessel is)."""
    from skimage.filters import threshold_multiotsu, threshold_otsu

    around = np.concatenate([vals[~outside] for _, vals, outside, *_ in planes])
    if around.size < 16 or float(around.max()) == float(around.min()):
        raise SeedError("the seed lies in an empty region (no image around it); put it inside the aorta")
    t, vals, outside, u, w, n = planes[0]
    yy, xx = np.ogrid[: vals.shape[0], : vals.shape[1]]
    disc = (np.sqrt((yy - n) ** 2 + (xx - n) ** 2) <= max(2.0, 2.0 / step)) & ~outside
    lum = float(np.median(vals[disc]))
    med, otsu = float(np.median(around)), float(threshold_otsu(around))
    try:
        top = float(threshold_multiotsu(around, classes=3)[-1])
    except ValueError:
        top = otsu
    if otsu <= lum < top and float(np.mean(around >= top)) > 0.02:
        raise SeedError(
            f"the seed is not in a bright vessel (intensity {lum:.4g}, below the brightest tissue class around "
            f"it, from {top:.4g}): it is in soft tissue or muscle; put it inside the contrast-filled descending aorta"
        )
    if lum < otsu:
        raise SeedError(
            f"the seed is not in a bright region (intensity {lum:.4g}, below Otsu's threshold {otsu:.4g} of "
            f"its surroundings, median {med:.4g}): it is outside the body or in dark tissue (fat, lung); put it "
            "inside the contrast-filled descending aorta"
        )


#: Hounsfield units between which a CT voxel can be contrast-enhanced blood: CT angiography
#: puts blood at ~200-500 HU; soft tissue, muscle and unenhanced blood lie below ~100 HU, cortical
#: bone and calcifications above ~700 HU.
CT_BLOOD_HU = (100.0, 600.0)


def _ct_seed_check(planes, step, modality: str) -> None:
    """For CT, where the scale is physical: a seed below or above the range of enhanced blood
    (:data:`CT_BLOOD_HU`) is in soft tissue or in bone."""
    if str(modality).upper() != "CT":
        return
    t, vals, outside, u, w, n = planes[0]
    yy, xx = np.ogrid[: vals.shape[0], : vals.shape[1]]
    disc = (np.sqrt((yy - n) ** 2 + (xx - n) ** 2) <= max(2.0, 2.0 / step)) & ~outside
    lum = float(np.median(vals[disc]))
    lo, hi = CT_BLOOD_HU
    if lum > hi:
        raise SeedError(
            f"the seed is in bone or calcium ({lum:.0f} HU; contrast-enhanced blood lies at ~200-500 HU, above "
            f"{hi:.0f} HU is bone): put it inside the contrast-filled descending aorta"
        )
    if lum < lo:
        raise SeedError(
            f"the seed is not in a bright vessel ({lum:.0f} HU is soft tissue, fat or unenhanced blood; "
            "contrast-enhanced blood lies at ~200-500 HU): put it inside the contrast-filled descending aorta"
        )


def _seed_levels(vals, outside, n, step, max_radius_mm):
    """Lumen level, background, noise, the lumen's centre (pixel) and radius (mm) in one
    candidate plane through the seed -- or the reason the seed is not in a bright vessel:
    ``(levels | None, message | None)``.

    Contrast is measured robustly: the lumen is the median of a 2 mm disc at the seed, the
    noise is measured where the lumen is homogeneous (:func:`_robust_noise`), the lumen's
    boundary is the ring of first strong falling edges around the seed (:func:`_ray_edges`),
    and the background is what lies just beyond it (the wall and soft tissue that border a
    vessel, not the lung behind them). A bright vessel has a contrast of at least 5 noise
    sigmas; bone is recognised by the brighter cortex around its marrow."""
    good = vals[~outside]
    if good.size < 16 or float(good.max()) == float(good.min()):
        return None, "the seed lies in an empty region (no image around it)"
    yy, xx = np.ogrid[: vals.shape[0], : vals.shape[1]]
    dist_c = np.sqrt((yy - n) ** 2 + (xx - n) ** 2)
    disc = (dist_c <= max(2.0, 2.0 / step)) & ~outside
    lum = float(np.median(vals[disc]))
    noise = _robust_noise(vals, (dist_c <= max(3.0, 4.0 / step)) & ~outside)
    centre = np.array([n, n], float)
    rmax = 1.6 * max_radius_mm / step
    for _ in range(2):  # the ring of edge points around the seed, then around its centre
        edge, beyond = _ray_edges(vals, centre, rmax, noise)
        ok = np.isfinite(edge)
        if ok.sum() < 0.5 * _N_ANGLES:
            if np.mean(np.abs(good - lum) <= max(5.0 * noise, 1e-9)) > 0.5:
                return None, (
                    f"the bright region around the seed is wider than an aorta (no edge within "
                    f"{rmax * step:.0f} mm in most directions): the seed is in the heart or another large structure"
                )
            return None, (
                f"the seed is not in a bright vessel: no lumen edge surrounds it (intensity {lum:.4g}); it is in "
                "soft tissue, not in the contrast-filled aorta"
            )
        th = np.arange(_N_ANGLES)[ok] * (2 * np.pi / _N_ANGLES)
        centre = centre + np.array([np.mean(edge[ok] * np.cos(th)), np.mean(edge[ok] * np.sin(th))])
    r_px = max(float(np.median(edge[ok])), 2.0)
    # the brighter tissues that border the lumen (wall, soft tissue, muscle), not the lung or
    # fat behind a thin wall: the level between them and the lumen separates the lumen from
    # every darker tissue
    bg = float(np.nanpercentile(beyond[ok], 75))
    if np.mean(beyond[ok] > lum + 0.5 * (lum - bg)) > 0.3:
        return None, (
            f"the seed region (intensity {lum:.4g}) is enclosed by brighter tissue, as marrow is by cortical "
            "bone: the seed is in bone, not in the aorta"
        )
    if not lum - bg > 5.0 * max(noise, 1e-12 * abs(lum)):
        return None, (
            f"the seed is not in a bright vessel (lumen {lum:.4g} vs background {bg:.4g} at noise {noise:.3g}: "
            f"a contrast of {(lum - bg) / max(noise, 1e-12):.1f} sigma, 5 needed)"
        )
    return (lum, bg, noise, centre, r_px * step), None


def _init_at_seed(sampler: _Sampler, seed_lps, max_radius_mm: float, axes, modality: str = ""):
    """Vessel axis, lumen/background levels and radius at the seed.

    Everything is local to the seed (no global threshold: in CT bone is brighter than blood).
    For each candidate axis (the Hessian's, and the three LPS axes) the plane through the seed
    is checked for a bright vessel (:func:`_seed_levels`: robust contrast against noise), the
    tube section is segmented from the deepest point of the lumen-like region near the seed,
    and the axis whose section is smallest is the vessel's (a plane perpendicular to a tube
    cuts its smallest section). The levels are then refined from the section (3 rounds).

    Returns:
        ``(centre_lps, axis, radius_mm, lumen, (background, band background), noise)``.
    """
    best, why = None, None
    planes = []
    for t in axes:
        t = np.asarray(t, float) / np.linalg.norm(t)
        u0 = np.array([0.0, 1.0, 0.0]) if abs(t[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
        planes.append((t, *sampler.plane(seed_lps, t, u0, 2.0 * max_radius_mm)))
    # dark seed (air, lung, fat): below Otsu's threshold of the four planes through it together
    _dark_seed_check(planes, sampler.step)
    _ct_seed_check(planes, sampler.step, modality)
    for t, vals, outside, u, w, n in planes:
        levels, msg = _seed_levels(vals, outside, n, sampler.step, max_radius_mm)
        if levels is None:
            why = why or msg
            continue
        lum, bg, noise, c_rc, r = levels
        sec = segment_tube_section(vals, outside, lum, bg, sampler.step, r, centre_rc=c_rc)
        if not sec.ok and sec.reason != "field end":
            why = why or f"no vessel cross-section could be segmented at the seed ({sec.reason})"
            continue
        if best is None or sec.area < best[0]:
            best = (sec.area, t, vals, outside, u, w, n, noise, sec)
    if best is None:
        raise SeedError(f"{why or 'no vessel at the seed'}; put the seed inside the contrast-filled descending aorta")
    _, t, vals, outside, u, w, n, noise, sec = best
    for _ in range(3):
        _check_seed_radius(float(np.sqrt(sec.area / np.pi)), max_radius_mm)
        again = segment_tube_section(vals, outside, sec.lumen, sec.background, sampler.step, sec.profile,
                                     centre_rc=sec.centroid, band_background=sec.band_background)
        if not again.ok and again.reason != "field end":
            break
        sec = again
    r = float(np.sqrt(sec.area / np.pi))
    _check_seed_radius(r, max_radius_mm)
    centre = sampler.to_lps(seed_lps, u, w, n, sec.centroid)
    return centre, t, r, sec.lumen, (sec.background, sec.band_background), noise


def _check_seed_radius(r: float, max_radius_mm: float) -> None:
    if r > max_radius_mm:
        raise SeedError(
            f"the bright region at the seed is {2 * r:.0f} mm wide, larger than an aorta "
            f"(max_radius_mm={max_radius_mm}): the seed is in the heart or another large structure; "
            "move it into the descending aorta"
        )


def _descending_pass(sampler: _Sampler, vol: Volume, centre, r, lumen, bg, last_slice):
    """The reference's axial pass upwards: convergence signal and the first arch slice K."""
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
        vals, outside, u, w, n = sampler.plane(p, t, np.array([0.0, 1.0, 0.0]), 2.0 * r_ref + 4 * sampler.step)
        sec = segment_tube_section(vals, outside, lumen, bg[0], sampler.step, prior, band_background=bg[1])
        if not sec.ok:
            break
        q = sampler.to_lps(p, u, w, n, sec.centroid)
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
    return np.asarray(conv), np.asarray(slices), arch


def _rejection(sec: TubeSection, ref_area: float, ref_elongation: float = 1.0) -> str | None:
    """Why a segmented plane is not a continuation of the tracked tube (None: it is).

    ``ref_area`` and ``ref_elongation`` (``d_max / d_min``) are the medians of the neighbouring
    accepted planes: a tube changes slowly, a junction (heart, bifurcation) abruptly."""
    if not sec.ok:
        return sec.reason
    if sec.area < 0.45 * ref_area:
        return "lost"
    if sec.area > 1.35 * ref_area:
        return "size jump"
    # A bifurcation makes the section a figure eight: elongated and not convex. (The arch's
    # sections elongate too where the branches leave it, but their bases are bridged by the
    # tube's shape, so only a large change counts.)
    elongation = sec.d_max / max(sec.d_min, 1e-9)
    if elongation > max(1.8, 1.4 * max(ref_elongation, 1.0)) or sec.solidity < 0.75:
        return "split"
    return None


@dataclasses.dataclass
class _Course:
    """The state of one tracking pass: position, direction, in-plane axis, the last profile
    (the prior of the next section), running lumen/background levels and the accepted
    sections' areas and elongations."""

    centre: np.ndarray
    t: np.ndarray
    u_hint: np.ndarray
    prior: object
    radius: float
    lumen: float
    background: float
    band_background: float
    areas: list = dataclasses.field(default_factory=list)
    elong: list = dataclasses.field(default_factory=list)
    profiles: list = dataclasses.field(default_factory=list)
    anchor: int = 0  # the direction is predicted from the planes since this one (a lumen switch)
    dissection: "_Dissected | None" = None

    def restart(self, n_planes: int) -> None:
        """Forget the references (areas, shapes, profiles, direction) before plane ``n_planes``:
        the tube followed changed (into or out of a dissection's true lumen)."""
        self.areas, self.elong, self.profiles = [], [], []
        self.anchor = n_planes

    def reference(self) -> tuple[float, float]:
        """Area and elongation the next section is compared with: the median area of the last
        three sections (0.6 radii of path: a junction changes the section within a few planes,
        a tube that tapers or widens -- the ascending aorta into the arch -- only slowly) and
        the median elongation of the last fifteen (so that it cannot creep)."""
        a = float(np.median(self.areas[-3:])) if self.areas else np.pi * self.radius**2
        e = float(np.median(self.elong[-15:])) if self.elong else 1.0
        return a, e

    @property
    def h(self) -> float:
        """The step between planes: a fifth of the radius (of the whole aorta in a dissection)."""
        return 0.2 * (self.dissection.whole_radius if self.dissection is not None else self.radius)


def _cut(sampler: _Sampler, course: _Course, p) -> tuple[TubeSection, tuple]:
    """Segment the plane through ``p`` perpendicular to the course's direction."""
    r_ref = float(np.max(course.prior))
    vals, outside, u, w, n = sampler.plane(p, course.t, course.u_hint, 1.9 * r_ref + 4 * sampler.step)
    sec = segment_tube_section(vals, outside, course.lumen, course.background, sampler.step, course.prior,
                               band_background=course.band_background)
    sec.u, sec.w = u, w
    return sec, (u, w, n)


def _accept(sampler, course: _Course, planes: list, p, sec: TubeSection, frame) -> np.ndarray:
    u, w, n = frame
    q = sampler.to_lps(p, u, w, n, sec.centroid)
    normal = course.t.copy()
    if course.dissection is not None and len(course.dissection.centres) >= 2:
        course.t = _axis_direction(course.dissection.centres, course.t, course.dissection.whole_radius)
    elif planes:
        since = planes[max(len(planes) - 4, course.anchor):]
        course.t = _predicted_direction([pl.centre for pl in since] + [q], course.t, course.h)
    planes.append(_Plane(q, normal, sec, course.dissection is not None))
    # the prior of the next section: the median of the last three profiles (one bad section
    # -- a branch base half taken in -- must not let the next creep further into the branch)
    course.profiles.append(sec.profile)
    course.centre, course.u_hint = q, u
    course.prior = np.median(np.array(course.profiles[-3:]), axis=0)
    course.radius = max(float(np.sqrt(sec.area / np.pi)), sampler.step)
    course.areas.append(sec.area)
    course.elong.append(sec.d_max / max(sec.d_min, 1e-9))
    # running local levels (exponential average: slow MR coil-sensitivity drift is followed)
    course.lumen = 0.7 * course.lumen + 0.3 * sec.lumen
    course.background = 0.7 * course.background + 0.3 * sec.background
    course.band_background = 0.7 * course.band_background + 0.3 * sec.band_background
    return q


def _backwards(sampler, course: _Course, p, sec: TubeSection, frame) -> bool:
    """The section's centre lies behind the last one along the course (a plane that slid
    into a neighbour, or a path turning back on itself)."""
    u, w, n = frame
    q = sampler.to_lps(p, u, w, n, sec.centroid)
    return float(np.dot(q - course.centre, course.t)) < 0.25 * max(course.h, sampler.step)


def _sidestep(sampler, course: _Course, p, sec: TubeSection, frame) -> float:
    """How far the section's centre lies from the predicted centre, in radii. A tube's next
    section lies on its predicted path (curving paths are predicted by
    :func:`_predicted_direction`) and a bridged branch ostium does not move it; at a
    bifurcation the section found is a daughter's, beside the path."""
    u, w, n = frame
    q = sampler.to_lps(p, u, w, n, sec.centroid)
    return float(np.linalg.norm(q - p)) / max(course.radius, sampler.step)


def _predicted_direction(centres, t_prev, h: float) -> np.ndarray:
    """Direction of the next step: the tangent, half a step ahead, of a quadratic fitted by
    least squares to the last centres against their chord length (a curving path -- the arch
    -- is followed without the lag of the chord direction; with two centres, the chord)."""
    C = np.asarray(centres, float)
    seg = np.linalg.norm(np.diff(C, axis=0), axis=1)
    if len(C) < 2 or np.any(seg < 1e-9):
        return t_prev
    if len(C) < 4:
        t = C[-1] - C[-2]
        return t / np.linalg.norm(t)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    s_eval = s[-1] + 0.5 * h
    V = np.stack([np.ones_like(s), s, s * s], axis=1)
    coef, *_ = np.linalg.lstsq(V, C, rcond=None)
    t = coef[1] + 2 * coef[2] * s_eval
    n = np.linalg.norm(t)
    if n < 1e-9 or np.dot(t, t_prev) <= 0:
        return t_prev
    t = t / n
    # never turn by more than 25 degrees in one step (a bad centroid must not steer it away)
    ang = np.arccos(np.clip(np.dot(t, t_prev), -1.0, 1.0))
    if ang > np.radians(25.0):
        k = np.radians(25.0) / ang
        t = (1 - k) * t_prev + k * t
        t /= np.linalg.norm(t)
    return t


def _axis_direction(centres, t_prev, reach_mm: float, max_turn_deg: float = 10.0) -> np.ndarray:
    """The whole aorta's direction in a dissection: the principal axis of its centres over the
    last ``reach_mm`` of path (they are estimated from the two lumina plane by plane, so a
    chord over a few steps would swing), turning by at most ``max_turn_deg`` per step."""
    C = np.asarray(centres, float)[::-1]
    run = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(C, axis=0), axis=1))])
    C = C[run <= reach_mm]
    if len(C) < 3:
        return t_prev
    _, _, vt = np.linalg.svd(C - C.mean(axis=0))
    t = vt[0] if np.dot(vt[0], t_prev) >= 0 else -vt[0]
    ang = np.arccos(np.clip(np.dot(t, t_prev), -1.0, 1.0))
    if ang > np.radians(max_turn_deg):
        k = np.radians(max_turn_deg) / ang
        t = (1 - k) * t_prev + k * t
    return t / np.linalg.norm(t)


def _look_ahead(sampler, course: _Course, reach_mm: float):
    """Planes further along the course's direction (up to ``reach_mm``), the first one that
    continues the tube: ``(point, section, frame)`` or None. A branch ostium, a contact with
    another vessel or a calcification spoils a few planes; the tube resumes beyond them."""
    ref_a, ref_e = course.reference()
    k_max = int(np.ceil(reach_mm / max(course.h, sampler.step)))
    for k in range(2, k_max + 1):
        p = course.centre + k * max(course.h, sampler.step) * course.t
        sec, frame = _cut(sampler, course, p)
        # only a clean section on the course's line continues the tube (not a chamber beyond
        # the valve, not a neighbour beside the path)
        if _rejection(sec, ref_a, ref_e) is not None or sec.leak_fraction > 0.2:
            continue
        u, w, n = frame
        q = sampler.to_lps(p, u, w, n, sec.centroid)
        if np.linalg.norm(q - p) <= 0.35 * course.radius:
            return p, sec, frame
    return None


@dataclasses.dataclass
class _Dissected:
    """A pass inside a dissection, following its brighter (true) lumen: what it needs to see the
    whole aorta again where the flap ends.

    Attributes:
        whole_radius: the whole aorta's radius (mm) where the pass entered the dissection.
        tissue: ``(background, band background)`` outside the aorta at the entry.
        offset: ``(3,)`` LPS mm from the true lumen's centroid to the whole aorta's centre.
        false_level: the false lumen's intensity (the true lumen's background on its flap side).
        centres: the whole aorta's centres seen so far (LPS mm): the course's direction is the
            aorta's, not the true lumen's (which spirals about it, and narrows where the flap ends).
    """

    whole_radius: float
    tissue: tuple
    offset: np.ndarray
    false_level: float
    centres: list = dataclasses.field(default_factory=list)  # the whole aorta's, LPS mm


def _find_split(sampler, course: _Course, centre, normal=None):
    """:func:`~aortaiga.imaging.dissection.find_flap` in the plane through ``centre`` (the
    whole aorta's centre) perpendicular to ``normal`` (default the course's direction):
    ``(split or None, plane)``."""
    d = course.dissection
    r = d.whole_radius if d is not None else float(np.median(course.prior))
    bg = d.tissue[0] if d is not None else course.background
    plane = sampler.plane(centre, course.t if normal is None else normal, course.u_hint, 1.9 * r + 4 * sampler.step)
    vals, outside, u, w, n = plane
    return find_flap(vals, outside, (n, n), r / sampler.step, course.lumen, bg, sampler.step), (centre, *plane)


def _split_centres(sampler, split: FlapSplit, plane) -> tuple[np.ndarray, np.ndarray]:
    """LPS centroids of the true lumen and of the two lumina together (the whole aorta)."""
    c, _, _, u, w, n = plane
    return sampler.to_lps(c, u, w, n, split.centroids[0]), sampler.to_lps(c, u, w, n, split.whole_centroid)


def _true_lumen_cut(sampler, course: _Course, split: FlapSplit, plane, false_level: float):
    """Segment the brighter lumen of ``split`` in a plane centred on it, its band bounded below
    midway to the false lumen: ``(centre, section, frame, whole-centre offset)``."""
    q, whole = _split_centres(sampler, split, plane)
    vals, outside, u2, w2, n2 = sampler.plane(q, course.t, course.u_hint, 1.9 * float(split.profile_mm.max()) + 4 * sampler.step)
    sec = segment_tube_section(vals, outside, float(split.intensity[0]), false_level, sampler.step,
                               split.profile_mm, band_background=false_level)
    sec.u, sec.w = u2, w2
    if sec.ok:
        sec.band_background = max(sec.band_background, false_level)
    return q, sec, (u2, w2, n2), whole - q


def _in_lumen(sampler, lumen_mask: np.ndarray, plane, q) -> bool:
    """Whether the LPS point ``q`` falls in ``lumen_mask`` of the plane ``plane``."""
    c, _, _, u, w, n = plane
    d = q - c
    i, j = (int(round(n + float(d @ a) / sampler.step)) for a in (u, w))
    return 0 <= i < lumen_mask.shape[0] and 0 <= j < lumen_mask.shape[1] and bool(lumen_mask[i, j])


def _flap_persists(sampler, course: _Course, planes: list, split: FlapSplit, plane) -> bool:
    """A flap runs for centimetres: the two lumina are seen again in two of the three planes
    half a radius apart further along the aorta (a branch base, a bifurcation or the root's
    outflow change the section within a few planes; noise or a thin flap hides it in one).
    Each plane further is centred on the whole aorta last seen, along the axis of the path
    before the last three planes (which may already have slid towards one lumen)."""
    h = 0.5 * float(np.median(course.prior))
    before = [pl.centre for pl in planes[:-3]]
    t = _axis_direction(before, course.t, 3.0 * h, max_turn_deg=90.0) if len(before) >= 3 else course.t
    centre, seen = _split_centres(sampler, split, plane)[1], 0
    for _ in range(3):
        centre = centre + h * t
        found, at = _find_split(sampler, course, centre, t)
        if found is not None:
            centre, seen = _split_centres(sampler, found, at)[1], seen + 1
    return seen >= 2


def _bright_fraction(vals, outside, centre_rc, outline_px, level: float) -> float:
    """Fraction of the pixels inside ``outline_px`` about ``centre_rc`` (less its partial-volume
    rim of 1.5 pixels) at or above ``level`` after a 3 x 3 median."""
    from .tube_section import _polygon_mask

    inside = _polygon_mask(vals.shape[0], vals.shape[1], np.asarray(centre_rc, float), np.maximum(outline_px - 1.5, 1.0))
    inside &= ~outside
    if not inside.any():
        return 0.0
    return float(np.mean(ndimage.median_filter(vals, size=3, mode="nearest")[inside] >= level))


def _whole_again(sampler, course: _Course, centre):
    """The whole aorta's section near ``centre`` with the tissue levels of the dissection's
    entry, re-centred in three rounds: ``(plane centre, section, frame)`` or None. Branch bases
    leak a few rays as anywhere on the arch; a chamber's leak fraction is not taken."""
    d = course.dissection
    prior = 1.2 * d.whole_radius
    for _ in range(3):
        vals, outside, u, w, n = sampler.plane(centre, course.t, course.u_hint, 1.9 * float(np.max(prior)) + 4 * sampler.step)
        whole = segment_tube_section(vals, outside, course.lumen, d.tissue[0], sampler.step, prior,
                                     band_background=d.tissue[1])
        if not whole.ok:
            return None
        at, centre, prior = centre, sampler.to_lps(centre, u, w, n, whole.centroid), whole.profile
    area = np.pi * d.whole_radius**2
    if whole.leak_fraction > 0.35 or not 0.6 * area <= whole.area <= 1.6 * area:
        return None
    # one lumen: the bright (true-lumen) level fills the whole outline again -- here and half a
    # radius on -- where in the dissection it filled only the true lumen's part of it
    for k in (0.0, 0.5):
        c = at + k * d.whole_radius * course.t
        vals, outside, u2, w2, n2 = sampler.plane(c, course.t, u, 1.9 * float(np.max(whole.profile)) + 4 * sampler.step)
        if _bright_fraction(vals, outside, whole.centroid - n + n2, whole.profile / sampler.step,
                            0.5 * (course.lumen + d.false_level)) < 0.85:
            return None
    return at, whole, (u, w, n)


def _dissection_step(sampler, course: _Course, planes: list, p, sec: TubeSection, frame, why):
    """Follow a dissection's brighter (true) lumen: enter it where the tube's section shrinks
    or is rejected and the plane holds two lumina (:func:`find_flap`), keep to it, and leave
    it where the flap ends and the whole aorta is one lumen again. Returns the replacement
    ``(p, sec, frame, why)`` for the plane, or None (the plane as found stands)."""
    d = course.dissection
    if d is None:
        # a flap shrinks the section (to one lumen, or to the brighter where it is unresolved)
        # within a few planes: against the median of the last two radii of path, not of three
        # planes, so a gradual shrink over the flap's oblique start counts too
        recent = float(np.median([pl.sec.area for pl in planes[-10:]]))
        if why is None and sec.area >= 0.8 * min(course.reference()[0], recent):
            return None
        split, plane = _find_split(sampler, course, p)
        if split is None or not _flap_persists(sampler, course, planes, split, plane):
            return None
        q, sec2, frame2, offset = _true_lumen_cut(sampler, course, split, plane, split.intensity[1])
        if not sec2.ok:
            return None
        # the last planes may already have cut the flap (their section was the false lumen, or
        # both with the flap unresolved): give them up, as a pass gives up those that saw a junction
        for _ in range(3):
            if len(planes) <= 3 or _find_split(sampler, course, planes[-1].centre)[0] is None:
                break
            planes.pop()
        course.dissection = _Dissected(float(np.median(course.prior)), (course.background, course.band_background),
                                       offset, float(split.intensity[1]), [pl.centre for pl in planes[-3:]])
        course.background = course.band_background = float(split.intensity[1])
        course.lumen = float(split.intensity[0])
        course.restart(len(planes))
        return q, sec2, frame2, None
    split, plane = _find_split(sampler, course, p + d.offset)
    if split is not None:
        d.false_level = 0.7 * d.false_level + 0.3 * float(split.intensity[1])
        q_true, q_whole = _split_centres(sampler, split, plane)
        d.offset = q_whole - q_true
        d.centres.append(q_whole)
        if why is None and sec.ok:
            u, w, n = frame
            if _in_lumen(sampler, split.lumina[0], plane, sampler.to_lps(p, u, w, n, sec.centroid)):
                sec.band_background = max(sec.band_background, d.false_level)
                return p, sec, frame, None
        q, sec2, frame2, _ = _true_lumen_cut(sampler, course, split, plane, d.false_level)
        if not sec2.ok:
            return None
        course.restart(len(planes))
        return q, sec2, frame2, None
    if why is None:
        return None
    # The true lumen was lost here and no split seen. Further on (up to a radius) either the flap
    # ended -- the whole aorta is one lumen again, with the tissue levels, its centre and
    # outline found again (its size changed since the entry) -- or the two lumina are seen
    # again (noise or the flap's turn hid them in this plane).
    h = max(course.h, sampler.step)
    for k in range(int(np.ceil(d.whole_radius / h)) + 1):
        c = p + d.offset + k * h * course.t
        found = _whole_again(sampler, course, c)
        if found is not None:
            break
        split, plane = _find_split(sampler, course, c) if k else (None, None)
        if split is not None:
            q, sec2, frame2, offset = _true_lumen_cut(sampler, course, split, plane, d.false_level)
            if sec2.ok:
                d.offset = offset
                d.centres.append(q + offset)
                course.restart(len(planes))
                return q, sec2, frame2, None
    else:
        return None
    at, whole, (u, w, n) = found
    whole.u, whole.w = u, w
    course.background, course.band_background = d.tissue
    course.dissection = None
    course.restart(len(planes))
    return at, whole, (u, w, n), None


def _dissection_at_seed(sampler, seed_lps, axes, max_radius_mm: float):
    """Whether the seed lies in a dissection: two lumina (:func:`find_flap`) in a plane through
    it, seen again one radius along the vessel on either side.

    The seed's own section may be the true lumen alone, the false one, or both where the flap
    is not resolved, and the axis chosen for it may be wrong (a narrow true lumen is no round
    tube), so every candidate axis is tried. In each plane the whole aorta is the enhanced
    region (a third of the contrast) that holds the seed, against the darkest background that
    :func:`_seed_levels` measures in any of the planes (a plane along the vessel sees the false
    lumen beyond the flap, not tissue); of the planes that show a persistent flap, the one that
    cuts the whole aorta smallest is the vessel's cross-section. Returns ``(true lumen's
    centre, its radius, its level, (false level, false level), _Dissected, axis)`` or None."""
    planes, levels = [], []
    for t in axes:
        t = np.asarray(t, float) / np.linalg.norm(t)
        u0 = np.array([0.0, 1.0, 0.0]) if abs(t[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
        plane = sampler.plane(seed_lps, t, u0, 2.0 * max_radius_mm)
        lv, _ = _seed_levels(plane[0], plane[1], plane[4], sampler.step, max_radius_mm)
        planes.append((t, plane))
        levels.append(lv)
    if not any(lv is not None for lv in levels):
        return None
    lumen = float(np.median([lv[0] for lv in levels if lv is not None]))
    bg = float(min(lv[1] for lv in levels if lv is not None))
    best = None
    for t, plane in planes:
        vals, outside, u, w, n = plane
        whole = _region_at(vals, outside, n, bg + ENHANCED_FRACTION * (lumen - bg), max_radius_mm / sampler.step)
        if whole is None:
            continue
        c_rc, r_px = whole
        split = find_flap(vals, outside, c_rc, r_px, lumen, bg, sampler.step)
        if split is None or (best is not None and split.whole_area_mm2 >= best[0].whole_area_mm2):
            continue
        q_true, q_whole = _split_centres(sampler, split, (seed_lps, *plane))
        r_whole = float(np.sqrt(split.whole_area_mm2 / np.pi))
        if r_whole > max_radius_mm or not any(
                find_flap(*_plane_args(sampler, q_whole + sign * r_whole * t, t, u, r_whole), lumen, bg,
                          sampler.step) is not None for sign in (1.0, -1.0)):
            continue
        best = (split, q_true, q_whole, r_whole, t)
    if best is None:
        return None
    split, q_true, q_whole, r_whole, t = best
    false_level = float(split.intensity[1])
    state = _Dissected(r_whole, (bg, bg), q_whole - q_true, false_level, [q_whole])
    r_true = float(np.sqrt(split.areas_mm2[0] / np.pi))
    return q_true, max(r_true, sampler.step), float(split.intensity[0]), (false_level, false_level), state, t


def _region_at(vals, outside, n: int, level: float, max_radius_px: float):
    """Centre (pixel) and equivalent radius (pixels) of the region at or above ``level`` (after a
    3 x 3 median) that holds the plane's middle ``(n, n)``, within ``max_radius_px`` of it;
    None where the middle is below the level or the region is larger than that disc allows."""
    yy, xx = np.ogrid[: vals.shape[0], : vals.shape[1]]
    disc = ((yy - n) ** 2 + (xx - n) ** 2 <= max_radius_px**2) & ~outside
    lab, _ = ndimage.label(disc & (ndimage.median_filter(vals, size=3, mode="nearest") >= level))
    k = lab[n, n]
    if k == 0:
        return None
    region = lab == k
    area = np.count_nonzero(region)
    if area >= 0.9 * np.pi * max_radius_px**2:
        return None
    return np.array(ndimage.center_of_mass(region)), float(np.sqrt(area / np.pi))


def _plane_args(sampler, centre, t, u_hint, radius: float):
    """``(vals, outside, centre_rc, outline_px)`` of the plane through ``centre`` for
    :func:`find_flap` with a circular outline of ``radius`` (mm) about the plane's middle."""
    vals, outside, u, w, n = sampler.plane(centre, t, u_hint, 1.9 * radius + 4 * sampler.step)
    return vals, outside, (n, n), radius / sampler.step


@dataclasses.dataclass
class _Pass:
    """One tracking pass: its sections, and why and where (the rejected plane's centre, LPS mm)
    it stopped."""

    planes: list
    reason: str
    stop_point: np.ndarray | None


def _follow(sampler: _Sampler, centre, direction, r, lumen, bg, max_steps, progress=None,
            dissection: _Dissected | None = None) -> _Pass:
    """Oblique-plane tracking from ``centre`` along ``direction`` (:class:`_Pass`). A rejected
    plane is bridged when a plane within 1.5 radii further on
    continues the tube (:func:`_look_ahead`). ``bg``: ``(background, band background)`` at the
    start (:class:`TubeSection`); ``dissection``: the pass starts in a dissection's true lumen
    (:func:`_dissection_at_seed`)."""
    t = direction / np.linalg.norm(direction)
    course = _Course(np.asarray(centre, float), t, np.array([0.0, 1.0, 0.0]) if abs(t[1]) < 0.9 else np.array([1.0, 0.0, 0.0]),
                     float(r), float(r), float(lumen), float(bg[0]), float(bg[1]))
    if dissection is not None:
        course.dissection = dataclasses.replace(dissection, offset=dissection.offset.copy(),
                                                centres=list(dissection.centres))
    planes: list[_Plane] = []
    reason, where = "steps", None
    for step in range(max_steps):
        p = course.centre + max(course.h, sampler.step) * course.t if planes else course.centre
        sec, frame = _cut(sampler, course, p)
        why = _rejection(sec, *course.reference())
        if not planes and course.dissection is not None and sec.ok:
            why = None  # a true lumen is no round tube: its first section sets the references
        if why is None and planes and _backwards(sampler, course, p, sec, frame):
            why = "lost"
        if why is None and planes and _sidestep(sampler, course, p, sec, frame) > 0.4:
            why = "split"  # the section lies off the path: a daughter vessel of a bifurcation
        if planes:
            switched = _dissection_step(sampler, course, planes, p, sec, frame, why)
            if switched is not None:
                p, sec, frame, why = switched
        if why is not None and why not in ("field end", "chamber") and len(planes) >= 3:
            ahead = _look_ahead(sampler, course, 1.5 * course.radius)
            if ahead is not None:
                p, sec, frame = ahead
                why = None
        if why is not None:
            reason, where = why, p
            break
        q = _accept(sampler, course, planes, p, sec, frame)
        if progress is not None:
            progress(step, q)
    if reason not in ("field end", "steps") and len(planes) > 3:
        # The junction begins between the last good plane and the rejected one: give up the
        # last planes that already saw it (a fifth of their rays or more ran into it), back to
        # the last such plane among the final three -- into a chamber (the root's outflow
        # tract) the tube's shape can carry a few planes on, some of them clean
        while len(planes) > 3:
            leaky = [k for k in range(1, min(3, len(planes) - 3) + 1) if planes[-k].sec.leak_fraction >= 0.2]
            if not leaky:
                break
            del planes[-max(leaky):]
    return _Pass(planes, reason, where)


def _trim_to_waist(planes: list[_Plane], reach_radii: float = 2.5) -> tuple[list[_Plane], bool]:
    """End a path that ran into a chamber at the waist before it: the aortic root narrows at
    the annulus (the valve plane) below the sinuses and widens again into the ventricle's
    outflow tract. The smallest section among the last planes (``reach_radii`` radii of path)
    is the annulus when sections on *both* sides of it are wider -- by 10 % within two radii
    before it (the sinuses) and by 15 % after it (the outflow tract) -- or when the sinuses
    before it are a third wider in area; the planes beyond it are dropped. Returns
    ``(planes, trimmed)``."""
    if len(planes) < 6:
        return planes, False
    C = np.array([p.centre for p in planes])
    A = np.array([p.sec.area for p in planes])
    r = float(np.sqrt(np.median(A[-10:]) / np.pi))
    back = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(C[::-1], axis=0), axis=1))])[::-1]
    window = np.flatnonzero(back <= reach_radii * r)
    m = int(window[np.argmin(A[window])])
    if m >= len(planes) - 1 or m == 0:
        return planes, False
    before = np.flatnonzero((back > back[m]) & (back <= back[m] + 2.0 * r))
    if not len(before):
        return planes, False
    widest = A[before].max()
    # a waist between a wider root and a widening outflow tract, or a strong one (the annulus is
    # a third or more narrower in area than the sinuses above it) with anything after it
    if (widest > 1.1 * A[m] and A[m + 1 :].max() > 1.15 * A[m]) or widest > 1.33 * A[m]:
        return planes[: m + 1], True
    return planes, False


def _refine(sampler: _Sampler, planes: list[_Plane], iterations: int = 1) -> list[_Plane]:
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
            vals, outside, u, w, n = sampler.plane(p.centre, t, p.sec.u, 1.9 * r_ref + 4 * sampler.step)
            sec = segment_tube_section(vals, outside, p.sec.lumen, p.sec.background, sampler.step, p.sec.profile,
                                       band_background=p.sec.band_background)
            nb = np.r_[max(0, i - 4) : i, i + 1 : min(len(planes), i + 5)]
            ref_area = float(np.median(A[nb]))
            if _rejection(sec, ref_area, float(np.median(EL[nb]))) is not None:
                if i == 0 or i == len(planes) - 1:
                    continue
                out.append(p)  # keep the tracked cut rather than open a hole in the path
                continue
            sec.u, sec.w = u, w
            if p.dissected:  # the true lumen's band stays above the false lumen's level
                sec.band_background = max(sec.band_background, p.sec.band_background)
            out.append(_Plane(sampler.to_lps(p.centre, u, w, n, sec.centroid), t, sec, p.dissected))
        planes = out
    return planes


# ---------------------------------------------------------------------------------------------
# the mask from the tracked planes
# ---------------------------------------------------------------------------------------------
def _build_mask(vol: Volume, image: np.ndarray, planes: list[_Plane], margin_mm: float, smoothing_mm: float = 0.0) -> np.ndarray:
    from scipy.spatial import cKDTree

    C = np.array([p.centre for p in planes])
    T = np.array([p.normal for p in planes])
    U = np.array([p.sec.u for p in planes])
    W = np.array([p.sec.w for p in planes])
    R = np.array([p.sec.profile for p in planes])  # (P, A)
    L = np.array([0.5 * (p.sec.lumen + p.sec.band_background) for p in planes])
    # Densify along the path (nearest-point lookups then see a near-continuous centreline).
    seg = np.linalg.norm(np.diff(C, axis=0), axis=1)
    fine = 0.25 * float(np.min(vol.spacing))
    rows = []
    for i in range(len(C) - 1):
        m = max(1, int(np.ceil(seg[i] / fine)))
        f = np.arange(m) / m
        rows.append((np.full(m, i), f))
    rows.append((np.array([len(C) - 1]), np.array([0.0])))
    I = np.concatenate([r[0] for r in rows])
    F = np.concatenate([r[1] for r in rows])
    J = np.minimum(I + 1, len(C) - 1)
    lerp = lambda A: (1 - F)[:, None] * A[I] + F[:, None] * A[J] if A.ndim == 2 else (1 - F) * A[I] + F * A[J]
    Cd, Td, Ud, Rd, Ld = lerp(C), lerp(T), lerp(U), lerp(R), lerp(L)
    Td /= np.linalg.norm(Td, axis=1, keepdims=True)
    Ud -= np.sum(Ud * Td, axis=1, keepdims=True) * Td
    Ud /= np.linalg.norm(Ud, axis=1, keepdims=True)
    Wd = np.cross(Td, Ud)
    reach = float(R.max()) + margin_mm + fine
    # Candidate voxels: bright ones in the bounding box of the tube.
    lo_pts = vol.lps_to_index(C.min(axis=0) - reach)
    hi_pts = vol.lps_to_index(C.max(axis=0) + reach)
    a = np.floor(np.minimum(lo_pts, hi_pts)).astype(int)
    b = np.ceil(np.maximum(lo_pts, hi_pts)).astype(int) + 1
    a = np.clip(a, 0, np.asarray(image.shape))
    b = np.clip(b, 0, np.asarray(image.shape))
    sub = image[a[0] : b[0], a[1] : b[1], a[2] : b[2]]
    if smoothing_mm > 0:  # the same light smoothing as the planes, on the tube's box only
        sub = ndimage.gaussian_filter(sub, smoothing_mm / vol.spacing, mode="nearest")
    cand = np.argwhere(sub >= float(L.min()))
    mask = np.zeros(image.shape, bool)
    if len(cand) == 0:
        return mask
    idx = cand + a
    pts = apply_affine(vol.affine, idx.astype(np.float64))
    tree = cKDTree(Cd)
    dist, j = tree.query(pts, distance_upper_bound=reach)
    ok = np.isfinite(dist)
    idx, pts, j = idx[ok], pts[ok], j[ok]
    d = pts - Cd[j]
    along = np.sum(d * Td[j], axis=1)
    du, dw = np.sum(d * Ud[j], axis=1), np.sum(d * Wd[j], axis=1)
    rho = np.hypot(du, dw)
    theta = np.mod(np.arctan2(dw, du), 2 * np.pi) * (_N_ANGLES / (2 * np.pi))
    k0 = np.floor(theta).astype(int) % _N_ANGLES
    k1 = (k0 + 1) % _N_ANGLES
    ft = theta - np.floor(theta)
    r_th = (1 - ft) * Rd[j, k0] + ft * Rd[j, k1]
    keep = (rho <= r_th + margin_mm) & (sub[tuple((idx - a).T)] >= Ld[j])
    # Beyond the end planes nothing belongs to the tracked aorta (near each end, whichever
    # centre is nearest: at the root the ventricle lies beyond the first plane's side too).
    end = len(Cd) - 1
    keep &= ~((j == 0) & (along < -0.5 * fine)) & ~((j == end) & (along > 0.5 * fine))
    for c_end, t_end, r_end, sign in ((C[0], T[0], R[0].max(), -1.0), (C[-1], T[-1], R[-1].max(), 1.0)):
        d_end = pts - c_end
        near_end = np.einsum("ij,ij->i", d_end, d_end) <= (2.5 * r_end + margin_mm) ** 2
        keep &= ~(near_end & (sign * (d_end @ t_end) > 0.5 * fine))
    mask[tuple(idx[keep].T)] = True
    # One connected lumen, holes (noise dips below the level) filled.
    sl = tuple(slice(lo, hi) for lo, hi in zip(a, b))
    lab, nlab = ndimage.label(mask[sl])
    if nlab > 1:
        sizes = ndimage.sum(mask[sl], lab, index=np.arange(1, nlab + 1))
        mask[sl] = lab == (1 + int(np.argmax(sizes)))
    mask[sl] = ndimage.binary_fill_holes(mask[sl])
    return mask


def _to_given_grid(mask_ax: np.ndarray, ax: Volume, given: Volume) -> np.ndarray:
    """The axial-grid mask on the given volume's grid: an exact axis permutation/flip when the
    two grids share voxel centres (``to_axial`` of axis-aligned data), else linear resampling."""
    if ax is given:
        return mask_ax
    M = np.linalg.inv(ax.affine) @ given.affine  # given index -> axial index
    R = M[:3, :3]
    P = np.rint(R)
    if np.allclose(R, P, atol=1e-6) and np.allclose(np.abs(P).sum(axis=0), 1) and np.allclose(
        M[:3, 3], np.rint(M[:3, 3]), atol=1e-6
    ):
        # axial axis i = sum_j P[i, j] * given axis j + offset_i
        order = [int(np.argmax(np.abs(P[:, j]))) for j in range(3)]  # given axis j -> axial axis
        out = np.transpose(mask_ax, order)
        for j in range(3):
            if P[order[j], j] < 0:
                out = np.flip(out, axis=j)
        if out.shape == given.shape:
            return np.ascontiguousarray(out)
    idx = np.indices(given.shape).reshape(3, -1).T.astype(np.float64)
    ax_idx = apply_affine(M, idx)
    out = ndimage.map_coordinates(mask_ax.astype(np.float32), ax_idx.T, order=1, mode="constant", cval=0.0)
    return (out >= 0.5).reshape(given.shape)


# ---------------------------------------------------------------------------------------------
# public entry point
# ---------------------------------------------------------------------------------------------
def track_aorta(
    volume: Volume,
    seed_lps=None,
    seed_index=None,
    first_slice: int | None = None,
    last_slice: int | None = None,
    progress: Callable[[int, np.ndarray], None] | None = None,
    max_radius_mm: float = 25.0,
    smoothing_mm: float | None = None,
    axial: Volume | None = None,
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
        max_radius_mm: largest plausible aortic radius (a seed region wider than this is not
            the aorta).
        smoothing_mm: Gaussian smoothing (mm) of each resampled plane (and of the tube's box
            for the mask); default half the smallest voxel spacing (partial-volume weighting
            and the watershed do the rest against noise).
        axial: optional ``to_axial(volume)`` the caller already has (saves reformatting the
            volume a second time); it must be the axial stack of ``volume``.

    Returns:
        :class:`TrackingResult`.

    Raises:
        SeedError: the seed is missing, outside the volume, outside the body or not in a
            bright region.
        TrackingError: the volume is too small, or no vessel could be followed from the seed.
    """
    if not isinstance(volume, Volume):
        raise InputError(f"track_aorta needs an aortaiga Volume, got {type(volume).__name__}")
    if (seed_lps is None) == (seed_index is None):
        raise SeedError("give exactly one of seed_lps (LPS mm) or seed_index (array index)")
    if seed_lps is None:
        seed_lps = volume.index_to_lps(np.asarray(seed_index, np.float64).reshape(3))
    seed = np.asarray(seed_lps, np.float64).reshape(-1)
    if seed.shape != (3,) or not np.all(np.isfinite(seed)):
        raise SeedError(f"the seed must be 3 finite numbers, got {seed_lps!r}")
    if min(volume.shape) < 5:
        raise TrackingError(
            f"the volume {volume.shape} is too small to track a vessel (need >= 5 voxels along every "
            "axis); load the whole series"
        )
    if not volume.contains_index(volume.lps_to_index(seed)):
        raise SeedError(
            f"the seed {np.round(seed, 1).tolist()} (LPS mm) lies outside the volume; give a point inside "
            "the descending aorta"
        )
    if axial is None:
        ax = _axial(volume)
    elif not isinstance(axial, Volume) or not _is_axial(axial):
        # (an oblique series' axial stack is resampled: its shape differs from the volume's)
        raise InputError("track_aorta: axial= must be the axial stack of the volume (to_axial(volume))")
    else:
        ax = axial
    arr = np.asarray(ax.array, dtype=np.float32)
    sp = ax.spacing
    if smoothing_mm is None:
        smoothing_mm = 0.5 * float(np.min(sp))
    step = float(np.min(sp))
    k_first = 0 if first_slice is None else max(0, int(first_slice))
    k_last = ax.shape[0] - 1 if last_slice is None else min(ax.shape[0] - 1, int(last_slice))
    if k_last - k_first < 2:
        raise TrackingError(f"the slice range [{k_first}, {k_last}] is too short to track; widen it")
    sampler = _Sampler(ax, arr, step, smoothing_mm)
    candidates = [_vessel_direction(ax, arr, seed, max_radius_mm), *np.eye(3)[::-1]]
    centre, axis, r, lumen, bg, noise = _init_at_seed(sampler, seed, max_radius_mm, candidates, volume.modality)
    # Plane pixels: the voxel size, or r / 12 for large vessels (sub-pixel weighting keeps the
    # accuracy; the cost per plane falls with the square).
    sampler.step = max(step, r / 12.0)
    inside = _dissection_at_seed(sampler, seed, [axis, *candidates], max_radius_mm)
    if inside is not None:  # the seed is in a dissection: start in its brighter (true) lumen
        centre, r, lumen, bg, inside, axis = inside
    if axis[2] < 0:
        axis = -axis
    if axis[2] >= np.cos(np.radians(45.0)):
        conv, conv_slices, arch = _descending_pass(sampler, ax, centre, r, lumen, bg, k_last)
    else:  # the vessel at the seed is not cut across by axial slices: no axial pass
        conv, conv_slices, arch = np.zeros(0), np.zeros(0, int), None

    max_steps = int(4 * np.linalg.norm(np.asarray(ax.shape) * sp) / max(step, 0.2 * r)) + 10
    up_pass = _follow(sampler, centre, axis, r, lumen, bg, max_steps, progress, inside)
    down_pass = _follow(sampler, centre, -axis, r, lumen, bg, max_steps, progress, inside)
    up, up_reason, down, down_reason = up_pass.planes, up_pass.reason, down_pass.planes, down_pass.reason
    z_up = np.array([p.centre[2] for p in up]) if up else np.zeros(1)
    over_arch = len(up) > 5 and z_up[-1] < z_up.max() - 2 * r
    if over_arch and up_reason not in ("field end", "steps"):
        # the root opening into the ventricle: end at the annulus
        up, trimmed = _trim_to_waist(up)
        if trimmed:
            up_reason = "valve plane"
    if len(up) + len(down) < 2:
        raise TrackingError(
            f"could not follow a vessel from the seed (stopped: {up_reason} / {down_reason}); check the seed"
        )
    # Clip to the slice range.
    def in_range(p):
        k = ax.lps_to_index(p.centre)[0]
        return k_first - 0.5 <= k <= k_last + 0.5

    up = [p for p in up if in_range(p)]
    down = [p for p in down if in_range(p)]
    # Path order: ascending root -> arch -> descending end.
    planes = up[::-1] + down[1:]
    for p in up:
        # Reversed planes keep u; w = normal x u flips, so theta -> -theta in the profile.
        p.normal = -p.normal
        p.sec.w = np.cross(p.normal, p.sec.u)
        p.sec.profile = p.sec.profile[(-np.arange(_N_ANGLES)) % _N_ANGLES]

    planes = _refine(sampler, planes)
    if len(planes) < 2:
        raise TrackingError("the tracked path collapsed to fewer than 2 sections; check the seed")

    if arch is None:
        # The axial pass ran to its end; if the oblique path nevertheless turned downwards, the
        # arch starts one radius below its top.
        z = np.array([p.centre[2] for p in planes])
        if len(up) > 2 and up[-1].centre[2] < z.max() - 2 * r:
            top = np.array([p.centre for p in planes])[int(np.argmax(z))]
            arch = int(np.floor(ax.lps_to_index(top - np.array([0, 0, r]))[0]))
    mask_ax = _build_mask(ax, arr, planes, margin_mm=0.35 * float(np.min(sp)), smoothing_mm=smoothing_mm)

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
    ostia = find_branch_ostia(ax, mask_ax, path, records)
    records = _segments_from_ostia(records, path, ostia)
    levels = np.array([rec.level for rec in records])
    return TrackingResult(
        mask=_to_given_grid(mask_ax, ax, volume),
        records=tuple(records),
        path_lps=path,
        radius_mm=np.sqrt(np.array([rec.area_mm2 for rec in records]) / np.pi),
        convergence=conv,
        convergence_slices=conv_slices,
        arch_slice=arch,
        lumen_level=float(np.median(levels)),
        volume=ax,
        stop_reasons=(up_reason, down_reason),
        mask_axial=mask_ax,
        branch_ostia=ostia,
        dissection=_dissected_ranges(path, [p.dissected for p in planes]),
        stops=_stops(ax, path, records, (up_reason, down_reason), over_arch,
                     _beside_lung(sampler, planes[-1], float(np.percentile(arr[::4, ::4, ::4], 1))) if planes else True),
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


def _beside_lung(sampler: _Sampler, plane: _Plane, air: float, reach_mm: float = 35.0) -> bool:
    """Whether lung lies beside a section: a tenth or more of the annulus 3-35 mm around it is
    near the level of air -- below ``air`` plus a quarter of the way from it to what borders the
    lumen (lung is air-filled: CT about -850 HU, MR near the noise floor; fat and muscle are
    not). Above the diaphragm the descending aorta runs beside the lung; below it (the celiac
    level and beyond) no lung surrounds it. ``air``: the image's air level (its 1st
    percentile)."""
    sec = plane.sec
    r = float(np.max(sec.profile))
    vals, outside, u, w, n = sampler.plane(plane.centre, plane.normal, sec.u, r + reach_mm)
    yy, xx = np.ogrid[: vals.shape[0], : vals.shape[1]]
    rho = np.sqrt((yy - n) ** 2 + (xx - n) ** 2) * sampler.step
    ring = (rho > r + 3.0) & (rho <= r + reach_mm) & ~outside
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


# ---------------------------------------------------------------------------------------------
# the reference's algorithm, as published (for comparison)
# ---------------------------------------------------------------------------------------------
def _axial_section(image2d, seed_rc, spacing_rc, window_px):
    """The reference's per-slice pipeline (Canny -> linking -> fill) on a window around the
    seed; returns the section mask on the full slice, or None when the contour is open."""
    from ..errors import SegmentationError
    from .segment import segment_cross_section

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


def track_aorta_reference(
    volume: Volume,
    seed_lps=None,
    seed_index=None,
    first_slice: int | None = None,
    last_slice: int | None = None,
    max_radius_mm: float = 25.0,
    arch_fraction: float = 0.17,
) -> TrackingResult:
    """The reference's semi-automatic axial algorithm (§4.1.3), for comparison with
    :func:`track_aorta`.

    Descending part upwards from the seed slice (each seed = the previous centroid; per slice
    Canny -> edge linking -> region growing inside the closed contour); the first arch slice
    ``K`` where the distance between consecutive centroids jumps; the ascending seed by the
    symmetry construction (the previous centroid reflected through the centroid on slice K);
    the ascending part downwards from K to ``first_slice``; the arch: on ``arch_fraction`` of
    the slices above K (the reference's 17 %), the closed contours are labelled and the one
    whose centroid is closest to the aortic axis (the centroid on slice K) is kept.

    Returns:
        :class:`TrackingResult` (``path_lps``: ascending centroids from the lowest slice up,
        then the arch and the descending centroids from K down to the seed; ``lumen_level``:
        estimated from the mask).

    Raises:
        SeedError, TrackingError: as :func:`track_aorta`.
    """
    if (seed_lps is None) == (seed_index is None):
        raise SeedError("give exactly one of seed_lps (LPS mm) or seed_index (array index)")
    if seed_lps is None:
        seed_lps = volume.index_to_lps(np.asarray(seed_index, np.float64).reshape(3))
    seed = np.asarray(seed_lps, np.float64).reshape(3)
    if min(volume.shape) < 5:
        raise TrackingError(f"the volume {volume.shape} is too small to track a vessel")
    if not volume.contains_index(volume.lps_to_index(seed)):
        raise SeedError("the seed lies outside the volume; give a point inside the descending aorta")
    ax = _axial(volume)
    arr = np.asarray(ax.array, np.float64)
    sp = ax.spacing
    n = ax.shape[0]
    k_first = 0 if first_slice is None else max(0, int(first_slice))
    k_last = n - 1 if last_slice is None else min(n - 1, int(last_slice))
    window = int(np.ceil(2.0 * max_radius_mm / min(sp[1:])))
    k0, r0, c0 = ax.lps_to_index(seed)
    k0 = int(round(k0))
    mask = np.zeros(arr.shape, bool)
    cents: dict[int, tuple[str, np.ndarray, float]] = {}

    def record(k, sec, segment):
        p = section_properties(sec, sp[1:])
        cents[k] = (segment, p.centroid_rc, p.area_mm2)
        mask[k] |= sec
        return p

    # descending, upwards
    seed_rc = np.array([r0, c0])
    conv, conv_k, arch, prev = [0.0], [k0], None, None
    for k in range(k0, k_last + 1):
        sec = _axial_section(arr[k], seed_rc, sp[1:], window)
        if sec is None:
            # the contour opened: the descending part ends here (the reference's K)
            arch = k if k > k0 + 4 else None
            break
        p = section_properties(sec, sp[1:])
        if prev is not None:
            d = float(np.hypot(*((p.centroid_rc - prev.centroid_rc) * sp[1:])))
            conv.append(d)
            conv_k.append(k)
            if len(conv) > 4 and d > 3.0 * float(np.median(conv[1:-1])) + 0.25 * np.sqrt(prev.area_mm2 / np.pi):
                arch = k
                break
        record(k, sec, "descending")
        prev, seed_rc = p, p.centroid_rc
    if prev is None:
        raise TrackingError("the reference pipeline found no closed contour at the seed")
    if arch is not None:
        # K: the merged band; the ascending seed by the symmetry construction
        band = _axial_section(arr[arch], seed_rc, sp[1:], window)
        if band is None:  # open band contour: its centroid from the largest closed region near it
            from .segment import canny_edges, link_edges

            band = ndimage.binary_fill_holes(link_edges(canny_edges(arr[arch]), arr[arch]))
            lab, nl = ndimage.label(band)
            band = lab == lab[int(round(seed_rc[0])), int(round(seed_rc[1]))] if nl else None
            if band is not None and not band.any():
                band = None
        if band is not None:
            cK = section_properties(band, sp[1:]).centroid_rc
            asc_seed = 2.0 * cK - prev.centroid_rc
            s_rc = asc_seed
            for k in range(arch - 1, k_first - 1, -1):
                sec = _axial_section(arr[k], s_rc, sp[1:], window)
                if sec is None or not sec[int(round(s_rc[0])), int(round(s_rc[1]))]:
                    break
                s_rc = record(k, sec, "ascending").centroid_rc
            # arch: label the closed contours, keep the one closest to the aortic axis (cK)
            from .segment import canny_edges, link_edges

            for k in range(arch, min(k_last, arch + int(np.ceil(arch_fraction * n))) + 1):
                e = link_edges(canny_edges(arr[k]), arr[k])
                lab, nl = ndimage.label(~e)
                best, best_d = None, np.inf
                for j in range(1, nl + 1):
                    reg = lab == j
                    if reg[0].any() or reg[-1].any() or reg[:, 0].any() or reg[:, -1].any():
                        continue
                    c = np.argwhere(reg).mean(axis=0)
                    d = float(np.hypot(*((c - cK) * sp[1:])))
                    if d < best_d and reg.sum() * sp[1] * sp[2] < np.pi * (2 * max_radius_mm) ** 2:
                        best, best_d = reg, d
                if best is None:
                    break
                record(k, best | (ndimage.binary_dilation(best, np.ones((3, 3))) & e), "arch")
    order = sorted(k for k in cents if cents[k][0] == "ascending")
    order += sorted(k for k in cents if cents[k][0] == "arch")
    order += sorted((k for k in cents if cents[k][0] == "descending"), reverse=True)
    records, path = [], []
    for i, k in enumerate(order):
        segment, c_rc, area = cents[k]
        c = ax.index_to_lps([float(k), c_rc[0], c_rc[1]])
        path.append(c)
        records.append(SectionRecord(i, segment, c, np.array([0.0, 0.0, 1.0]), area, 0.0, 0.0, 0.0, 0.0, float(k)))
    from .surface import estimate_lumen_level

    try:
        level = estimate_lumen_level(arr, mask)
    except Exception:  # noqa: BLE001 - a degenerate mask has no level; report NaN
        level = float("nan")
    return TrackingResult(
        mask=_to_given_grid(mask, ax, volume),
        records=tuple(records),
        path_lps=np.array(path),
        radius_mm=np.sqrt(np.array([r.area_mm2 for r in records]) / np.pi),
        convergence=np.asarray(conv),
        convergence_slices=np.asarray(conv_k),
        arch_slice=arch,
        lumen_level=level,
        volume=ax,
        stop_reasons=("reference", "reference"),
    )
