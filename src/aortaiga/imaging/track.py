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
from .volume import Volume

__all__ = ["SectionRecord", "TrackingResult", "track_aorta", "track_aorta_reference"]

_N_ANGLES = 48  # rays of the polar radius profile of each section (7.5 degrees apart)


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

    @property
    def level(self) -> float:
        """Local lumen iso-level (image units): midway between lumen and background."""
        return 0.5 * (self.lumen_intensity + self.background_intensity)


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
        idx = _apply_affine(self.inv, pts.reshape(-1, 3)).reshape(pts.shape)
        out = np.any((idx < -0.5) | (idx > self.shape - 0.5), axis=-1)
        vals = ndimage.map_coordinates(
            self.image, idx.reshape(-1, 3).T, order=1, mode="nearest"
        ).reshape(out.shape)
        if self.smoothing_mm > 0:
            vals = ndimage.gaussian_filter(vals, self.smoothing_mm / self.step, mode="nearest")
        return vals, out, u, w, n

    def to_lps(self, centre, u, w, n, rc):
        return centre + (rc[0] - n) * self.step * u + (rc[1] - n) * self.step * w


@dataclasses.dataclass
class _Section:
    ok: bool
    reason: str
    centroid: np.ndarray = None
    area: float = 0.0
    d_min: float = 0.0
    d_max: float = 0.0
    solidity: float = 1.0
    profile: np.ndarray = None  # (_N_ANGLES,) mm, radius along angle theta in the (u, w) basis
    lumen: float = 0.0
    background: float = 0.0
    u: np.ndarray = None
    w: np.ndarray = None
    occupancy: float = 0.0


def _rays(centre_rc, shape, ds=0.25, rmax=None):
    theta = np.arange(_N_ANGLES) * (2 * np.pi / _N_ANGLES)
    s = np.arange(0.0, 0.5 * max(shape) if rmax is None else rmax, ds)
    rr = centre_rc[0] + s[None, :] * np.cos(theta)[:, None]
    cc = centre_rc[1] + s[None, :] * np.sin(theta)[:, None]
    return s, rr, cc


def _polar_profile(mask, vals, lumen, background, centre_rc, step_mm):
    """Radius (mm) of the section along ``_N_ANGLES`` rays from ``centre_rc``, and the local
    background along each ray.

    The background ``b(theta)`` is the median intensity 2-4 pixels beyond the mask's edge on the
    ray (lung on one side, soft tissue on another: one global value would shift the wall); the
    radius is where the intensity first falls below ``(lumen + b(theta)) / 2`` (linear
    interpolation between ray samples: sub-pixel), but no farther than half a pixel past the
    mask's edge (the mask excludes what the watershed/opening cut away: touching vessels,
    branch stubs).

    Returns:
        ``(radius_mm (A,), background (A,))``.
    """
    ds = 0.25
    pix = np.argwhere(mask)
    reach = float(np.sqrt(((pix - np.asarray(centre_rc)) ** 2).sum(axis=1)).max()) if len(pix) else 0.0
    s, rr, cc = _rays(centre_rc, mask.shape, ds, rmax=min(0.5 * max(mask.shape), reach + 6.0))
    ri = np.clip(np.rint(rr).astype(int), 0, mask.shape[0] - 1)
    ci = np.clip(np.rint(cc).astype(int), 0, mask.shape[1] - 1)
    inside = mask[ri, ci]
    first_out = np.argmax(~inside, axis=1)
    first_out[inside.all(axis=1)] = len(s) - 1
    r_mask = s[np.maximum(first_out - 1, 0)] + 0.5
    prof = ndimage.map_coordinates(vals, [rr.ravel(), cc.ravel()], order=1, mode="nearest").reshape(rr.shape)
    rows = np.arange(_N_ANGLES)
    k_edge = np.minimum(first_out, len(s) - 1)
    bwin = k_edge[:, None] + np.arange(int(2 / ds), int(4 / ds) + 1)[None, :]
    b = np.median(prof[rows[:, None], np.minimum(bwin, len(s) - 1)], axis=1)
    b = np.minimum(b, background)  # brighter neighbours (a touching vessel) are not background
    b_ok = np.where(np.isfinite(b), b, background)
    level = 0.5 * (lumen + b_ok)
    below = prof < level[:, None]
    k = np.argmax(below, axis=1)
    has = below[rows, k] & (k > 0)
    k1 = np.maximum(k - 1, 0)
    v0, v1 = prof[rows, k1], prof[rows, k]
    frac = np.clip((v0 - level) / np.maximum(v0 - v1, 1e-12), 0.0, 1.0)
    r_int = np.where(has, s[k1] + frac * ds, r_mask)
    r = np.minimum(r_int, r_mask)
    # Shape prior: a vessel section is a smooth near-ellipse, so narrow outward bumps (a branch
    # ostium, a partial-volume contact) are clipped to a circular running median over ~100
    # degrees plus a quarter pixel. An ellipse of axis ratio 1.3 loses < 0.05 r at its tips.
    win = _N_ANGLES // 4 + 1
    wrapped = np.concatenate([r[-(win // 2) :], r, r[: win // 2]])
    med = ndimage.median_filter(wrapped, size=win, mode="nearest")[win // 2 : win // 2 + _N_ANGLES]
    r = np.minimum(r, med + 0.25)
    # ... and wide bumps (a large branch's oblique ostium) to a robustly fitted ellipse.
    ell = _fit_ellipse_radii(r)
    if ell is not None:
        r = np.minimum(r, ell + 0.25)
    return r * step_mm, b_ok


_THETA = np.arange(_N_ANGLES) * (2 * np.pi / _N_ANGLES)
_COS, _SIN = np.cos(_THETA), np.sin(_THETA)


def _fit_ellipse_radii(r: np.ndarray, iterations: int = 4, tol: float = 0.5):
    """Radii along the rays of the ellipse fitted to a polar profile, or None.

    Conic ``A x^2 + B xy + C y^2 + D x + E y = 1`` by least squares on the profile points
    (centre at the origin, so a non-degenerate section gives a well-posed system), refitted
    without the points more than ``tol`` pixels outside the fit (outward bumps)."""
    x, y = r * _COS, r * _SIN
    use = np.ones(_N_ANGLES, bool)
    rho = None
    for _ in range(iterations):
        if use.sum() < 8:
            return None
        M = np.stack([x * x, x * y, y * y, x, y], axis=1)
        coef, *_ = np.linalg.lstsq(M[use], np.ones(int(use.sum())), rcond=None)
        A, B, C, D, E = coef
        a = A * _COS**2 + B * _COS * _SIN + C * _SIN**2
        b = D * _COS + E * _SIN
        disc = b * b + 4 * a
        if np.any(a <= 0) or np.any(disc < 0) or 4 * A * C - B * B <= 0:
            return None
        rho = (-b + np.sqrt(disc)) / (2 * a)
        new_use = r - rho <= tol
        if np.array_equal(new_use, use):
            break
        use = new_use
    return rho


def _segment_plane(vals, outside, lo, hi, r_ref_mm, step_mm, centre_rc=None) -> _Section:
    """Segment the vessel around the plane centre (see module docstring)."""
    n = vals.shape[0] // 2
    c0 = np.array([n, n], float) if centre_rc is None else np.asarray(centre_rc, float)
    inside = (vals >= lo) & (vals <= hi) & ~outside
    r_px = r_ref_mm / step_mm
    yy, xx = np.ogrid[: vals.shape[0], : vals.shape[1]]
    dist_c = np.sqrt((yy - c0[0]) ** 2 + (xx - c0[1]) ** 2)
    # Touching vessels (partial volume bridges the gap) are split by a watershed of the distance
    # map from the cores (points deeper than 0.55 r inside the bright region); branch stubs and
    # bridges narrower than 1.1 r are removed by the opening by a disc of 0.55 r (dilating the
    # cores back); finally a distance-to-centre constraint (no wider than 1.5 r_ref here).
    from skimage.segmentation import watershed

    edt = ndimage.distance_transform_edt(inside)
    cores = edt > 0.55 * r_px
    markers, nlab = ndimage.label(cores)
    if nlab == 0:
        return _Section(False, "lost")
    opened_full = ndimage.distance_transform_edt(~cores) <= 0.55 * r_px
    basins = watershed(-edt, markers, mask=inside)
    ci = min(max(int(round(c0[0])), 0), vals.shape[0] - 1)
    cj = min(max(int(round(c0[1])), 0), vals.shape[1] - 1)
    if basins[ci, cj] > 0:
        label_c = basins[ci, cj]
    else:
        near = (dist_c <= 0.6 * r_px) & opened_full
        counts = np.bincount(basins[near].ravel(), minlength=nlab + 1)
        counts[0] = 0
        if counts.max() == 0:
            return _Section(False, "lost")
        label_c = int(np.argmax(counts))
    basin = basins == label_c
    comp = basin & opened_full & (dist_c <= 1.5 * r_px)
    lab, n2 = ndimage.label(comp)
    if n2 == 0:
        return _Section(False, "lost")
    if n2 > 1:
        sizes = ndimage.sum(comp, lab, index=np.arange(1, n2 + 1))
        comp = lab == (1 + int(np.argmax(sizes)))
    # Chamber test: how much of the annulus (1.2-1.5) r_ref around the centre belongs to the
    # section's basin (heart: most; a branch: a narrow sector; a touching vessel: nothing).
    ann = (dist_c > 1.2 * r_px) & (dist_c <= 1.5 * r_px) & ~outside
    occupancy = float(basin[ann].mean()) if ann.any() else 0.0
    comp = ndimage.binary_fill_holes(comp)
    props = section_properties(comp, (step_mm, step_mm))
    sec = _Section(True, "")
    sec.solidity = props.solidity
    # Lumen and background first (pixel medians), then sub-pixel geometry from the partial-volume
    # fraction f = (I - bg) / (lumen - bg) in [0, 1] over the section and a 2-pixel rim around it
    # (pixels of *other* bright objects excluded): the area is sum(f) * step^2 and the centroid
    # and second moments are f-weighted, free of the pixel quantisation of a thresholded mask.
    c_px = props.centroid_rc
    r_eq0 = np.sqrt(props.area_mm2 / np.pi) / step_mm
    d_cen0 = np.sqrt((yy - c_px[0]) ** 2 + (xx - c_px[1]) ** 2)
    core = comp & (d_cen0 <= 0.5 * r_eq0)
    sec.lumen = float(np.median(vals[core])) if core.any() else float(np.median(vals[comp]))
    d_out = ndimage.distance_transform_edt(~comp)
    ring = (d_out > max(2.0, 0.15 * r_eq0)) & (d_cen0 <= 1.6 * r_eq0 + 3) & ~outside
    sec.background = float(np.median(vals[ring])) if ring.sum() > 8 else float(lo)
    # Sub-pixel geometry: partial-volume fraction f = (I - b) / (lumen - b) with the background
    # b(theta) of the pixel's direction, over the section and the darker half of the transition
    # around it (bright pixels outside the section -- stubs, other vessels, CT bone -- left out).
    # The clipped radius profile r(theta) also bounds the region: what survived the opening at a
    # branch ostium does not pull the centroid.
    r_theta, b_theta = _polar_profile(comp, vals, sec.lumen, sec.background, c_px, step_mm)
    th = np.mod(np.arctan2(xx - c_px[1], yy - c_px[0]), 2 * np.pi) * (_N_ANGLES / (2 * np.pi))
    k_pix = np.floor(th).astype(int) % _N_ANGLES
    b_pix = b_theta[k_pix]
    r_pix = r_theta[k_pix] / step_mm
    region = (comp & (d_cen0 <= r_pix + 0.5)) | (
        (d_out <= 2.0) & (vals < 0.5 * (sec.lumen + b_pix)) & ~outside & (d_cen0 <= r_pix + 2.0)
    )
    # Not clipped above (noise would bias the sums); clipped at 0 outside the section only.
    f = (vals - b_pix) / np.maximum(sec.lumen - b_pix, 1e-12)
    f = np.where(comp, f, np.clip(f, 0.0, None)) * region
    mass = float(f.sum())
    cr = float((f * yy).sum() / mass)
    cc = float((f * xx).sum() / mass)
    dr, dc = (yy - cr) * step_mm, (xx - cc) * step_mm
    cov = np.array([[(f * dr * dr).sum(), (f * dr * dc).sum()], [(f * dr * dc).sum(), (f * dc * dc).sum()]]) / mass
    cov += np.eye(2) * step_mm**2 / 12.0
    ev = np.linalg.eigvalsh(cov)
    sec.centroid = np.array([cr, cc])
    sec.area = mass * step_mm**2
    sec.d_min, sec.d_max = (float(v) for v in 4.0 * np.sqrt(np.maximum(ev, 0.0)))
    sec.occupancy = occupancy
    sec.profile, _ = _polar_profile(comp, vals, sec.lumen, sec.background, sec.centroid, step_mm)
    if outside.any() and (d_out[outside].min() <= 1.5):
        sec.ok, sec.reason = False, "field end"
    return sec


# ---------------------------------------------------------------------------------------------
# the tracking passes
# ---------------------------------------------------------------------------------------------
@dataclasses.dataclass
class _Plane:
    centre: np.ndarray
    normal: np.ndarray
    sec: _Section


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


def _init_at_seed(sampler: _Sampler, seed_lps, max_radius_mm: float, axes):
    """Vessel axis, lumen/background levels and radius at the seed.

    Everything is local to the seed (no global threshold: in CT bone is brighter than blood):
    the lumen intensity ``L`` and the noise ``s`` are the median and MAD of the seed's
    neighbourhood; the region of intensities within ``L +- 4 s`` connected to the seed is cut
    by a plane through the seed for each candidate axis (the Hessian's, and the three LPS
    axes), and the axis whose cut is smallest is the vessel's (the cross-section perpendicular
    to a tube is its smallest section); the background is the median of the ring around that
    cut; the level is then refined to the midpoint between lumen and background by segmenting
    the section (3 rounds).

    Returns:
        ``(centre_lps, axis, radius_mm, lumen, background)``.
    """
    from skimage.filters import threshold_otsu

    best = None
    for t in axes:
        t = np.asarray(t, float) / np.linalg.norm(t)
        u0 = np.array([0.0, 1.0, 0.0]) if abs(t[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
        vals, outside, u, w, n = sampler.plane(seed_lps, t, u0, 2.0 * max_radius_mm)
        good = vals[~outside]
        if good.size < 16 or float(good.max()) == float(good.min()):
            continue
        yy, xx = np.ogrid[: vals.shape[0], : vals.shape[1]]
        dist_c = np.sqrt((yy - n) ** 2 + (xx - n) ** 2)
        nb = vals[(dist_c <= max(2.0, 2.0 / sampler.step)) & ~outside]
        lum = float(np.median(nb))
        # Dark seed: below both the median and Otsu's threshold of its surroundings (a large
        # aorta can fill half the window, so neither alone would do).
        otsu = float(threshold_otsu(good))
        if lum < float(np.median(good)) and lum < otsu:
            raise SeedError(
                f"the seed is not in a bright region (intensity {lum:.4g}, below the median {np.median(good):.4g} "
                f"and Otsu's threshold {otsu:.4g} of its surroundings): it is outside the body or in dark "
                "tissue; put it inside the contrast-filled descending aorta"
            )
        noise = 1.4826 * float(np.median(np.abs(nb - lum)))
        tol = max(4.0 * noise, 0.02 * float(good.max() - good.min()))
        band = (np.abs(vals - lum) <= tol) & ~outside
        lab, _ = ndimage.label(band)
        if lab[n, n] == 0:
            continue
        region = lab == lab[n, n]
        touches = region[0].any() or region[-1].any() or region[:, 0].any() or region[:, -1].any()
        area = float(region.sum()) + (1e12 if touches else 0.0)
        if best is None or area < best[0]:
            best = (area, t, vals, outside, u, w, n, dist_c, lum, tol, region)
    if best is None:
        raise SeedError("the seed lies on an edge or in an empty region; move it into the aorta")
    area, t, vals, outside, u, w, n, dist_c, lum, tol, region = best
    r = float(np.sqrt(region.sum() / np.pi)) * sampler.step
    if area >= 1e12 or r > max_radius_mm:
        raise SeedError(
            "the homogeneous region around the seed is wider than an aorta "
            f"(max_radius_mm={max_radius_mm}): the seed is outside the body or in a large structure; "
            "put it inside the descending aorta"
        )
    ring = (dist_c > r / sampler.step + 2) & (dist_c <= 2 * r / sampler.step + 3) & ~outside
    bg = float(np.median(vals[ring]))
    if not lum - bg > 2.0 * tol:
        raise SeedError(
            f"the seed is not in a bright region (intensity {lum:.4g} vs {bg:.4g} around it): put it "
            "inside the contrast-filled descending aorta"
        )
    lo, hi = _levels(lum, bg)
    sec = None
    for _ in range(3):
        sec = _segment_plane(vals, outside, lo, hi, max(r, 2 * sampler.step), sampler.step)
        if not sec.ok and sec.reason != "field end":
            raise SeedError("no vessel cross-section could be segmented at the seed; move the seed into the aorta")
        r = float(np.sqrt(sec.area / np.pi))
        if sec.lumen - sec.background <= 0:
            raise SeedError("the seed region is not brighter than its surroundings; move it into the aorta")
        lo, hi = _levels(sec.lumen, sec.background)
    if r > max_radius_mm:
        raise SeedError(
            f"the bright region at the seed is {2 * r:.0f} mm wide, larger than an aorta "
            f"(max_radius_mm={max_radius_mm}); move the seed into the descending aorta"
        )
    centre = sampler.to_lps(seed_lps, u, w, n, sec.centroid)
    return centre, t, r, sec.lumen, sec.background


def _levels(lumen, background, hi_factor=0.75):
    contrast = lumen - background
    return background + 0.5 * contrast, lumen + hi_factor * contrast


def _descending_pass(sampler: _Sampler, vol: Volume, centre, r, lumen, bg, last_slice):
    """The reference's axial pass upwards: convergence signal and the first arch slice K."""
    k0 = int(round(vol.lps_to_index(centre)[0]))
    cen = centre.copy()
    slices, conv, areas = [k0], [0.0], []
    arch = None
    t = np.array([0.0, 0.0, 1.0])
    prev_xy = centre[:2].copy()
    for k in range(k0, last_slice + 1):
        z = vol.index_to_lps([k, 0.0, 0.0])[2]
        p = np.array([prev_xy[0], prev_xy[1], z])
        lo, hi = _levels(lumen, bg)
        vals, outside, u, w, n = sampler.plane(p, t, np.array([0.0, 1.0, 0.0]), 3.0 * r)
        sec = _segment_plane(vals, outside, lo, hi, r, sampler.step)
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
    return np.asarray(conv), np.asarray(slices), arch


def _rejection(sec: _Section, ref_area: float, ref_elongation: float = 1.0) -> str | None:
    """Why a segmented plane is not a continuation of the tracked tube (None: it is).

    ``ref_area`` and ``ref_elongation`` (``d_max / d_min``) are the medians of the neighbouring
    accepted planes: a tube changes slowly, a junction (heart, bifurcation) abruptly."""
    if not sec.ok:
        return sec.reason
    if sec.occupancy > 0.25:
        return "chamber"
    if sec.area < 0.45 * ref_area:
        return "lost"
    if sec.area > 1.35 * ref_area:
        return "size jump"
    elongation = sec.d_max / max(sec.d_min, 1e-9)
    if elongation > min(1.8, 1.2 * max(ref_elongation, 1.0)) or sec.solidity < 0.85:
        return "split"
    return None


def _follow(sampler: _Sampler, vol: Volume, centre, direction, r, lumen, bg, max_steps, progress=None):
    """Oblique-plane tracking from ``centre`` along ``direction``; returns (planes, stop reason)."""
    planes: list[_Plane] = []
    t = direction / np.linalg.norm(direction)
    c = np.asarray(centre, float)
    u_hint = np.array([0.0, 1.0, 0.0]) if abs(t[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    areas, rmaxs, elong = [], [], []
    reason = "steps"
    for step in range(max_steps):
        h = max(sampler.step, 0.2 * r)
        p = c + h * t if planes else c
        r_ref = float(np.median(rmaxs[-5:])) if rmaxs else r
        lo, hi = _levels(lumen, bg)
        vals, outside, u, w, n = sampler.plane(p, t, u_hint, 1.9 * r_ref + 4 * sampler.step)
        sec = _segment_plane(vals, outside, lo, hi, r_ref, sampler.step)
        med_a = float(np.median(areas[-8:])) if areas else np.pi * r * r
        why = _rejection(sec, med_a, float(np.median(elong[-8:])) if elong else 1.0)
        if why is not None:
            reason = why
            break
        q = sampler.to_lps(p, u, w, n, sec.centroid)
        sec.u, sec.w = u, w
        if planes:
            chord = q - planes[-1].centre
            if np.linalg.norm(chord) > 1e-9:
                t_new = chord / np.linalg.norm(chord)
                t = t + t_new
                t /= np.linalg.norm(t)
        planes.append(_Plane(q, t.copy(), sec))
        c = q
        u_hint = u
        r = float(np.sqrt(sec.area / np.pi))
        areas.append(sec.area)
        elong.append(sec.d_max / max(sec.d_min, 1e-9))
        rmaxs.append(float(np.max(sec.profile)))
        # Running local levels (exponential average: slow MR coil-sensitivity drift is followed).
        lumen = 0.7 * lumen + 0.3 * sec.lumen
        bg = 0.7 * bg + 0.3 * sec.background
        if progress is not None:
            progress(step, q)
    if reason in ("chamber", "size jump", "split") and len(planes) > 3:
        # The junction begins somewhere between the last good plane and the rejected one, and
        # the mask of the last planes reaches sideways by a radius: give up the planes within
        # half a radius of the rejected one, so that nothing of the chamber enters the mask.
        h = max(sampler.step, 0.2 * r)
        planes = planes[: max(3, len(planes) - int(np.ceil(0.5 * r / h)))]
    return planes, reason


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
            lo, hi = _levels(p.sec.lumen, p.sec.background)
            sec = _segment_plane(vals, outside, lo, hi, r_ref, sampler.step)
            nb = np.r_[max(0, i - 4) : i, i + 1 : min(len(planes), i + 5)]
            ref_area = float(np.median(A[nb]))
            if _rejection(sec, ref_area, float(np.median(EL[nb]))) is not None:
                if i == 0 or i == len(planes) - 1:
                    continue
                sec = p.sec  # keep the tracked cut rather than open a hole in the path
                out.append(p)
                continue
            sec.u, sec.w = u, w
            out.append(_Plane(sampler.to_lps(p.centre, u, w, n, sec.centroid), t, sec))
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
    L = np.array([0.5 * (p.sec.lumen + p.sec.background) for p in planes])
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
    pts = _apply_affine(vol.affine, idx.astype(np.float64))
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
    # Beyond the end planes nothing belongs to the tracked aorta.
    end = len(Cd) - 1
    keep &= ~((j == 0) & (along < -0.5 * fine)) & ~((j == end) & (along > 0.5 * fine))
    mask[tuple(idx[keep].T)] = True
    # One connected lumen, holes (noise dips below the level) filled.
    sl = tuple(slice(lo, hi) for lo, hi in zip(a, b))
    lab, nlab = ndimage.label(mask[sl])
    if nlab > 1:
        sizes = ndimage.sum(mask[sl], lab, index=np.arange(1, nlab + 1))
        mask[sl] = lab == (1 + int(np.argmax(sizes)))
    mask[sl] = ndimage.binary_fill_holes(mask[sl])
    return mask


def _apply_affine(M: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """``pts @ M[:3, :3].T + M[:3, 3]`` for ``(N, 3)`` points, by broadcasting (BLAS-free:
    a large (N, 3) x (3, 3) product is slow when BLAS threads compete for the cores)."""
    out = np.empty_like(pts, dtype=np.float64)
    for i in range(3):
        out[:, i] = pts[:, 0] * M[i, 0] + pts[:, 1] * M[i, 1] + pts[:, 2] * M[i, 2] + M[i, 3]
    return out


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
    ax_idx = _apply_affine(M, idx)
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
    centre, axis, r, lumen, bg = _init_at_seed(sampler, seed, max_radius_mm, candidates)
    # Plane pixels: the voxel size, or r / 12 for large vessels (sub-pixel weighting keeps the
    # accuracy; the cost per plane falls with the square).
    sampler.step = max(step, r / 12.0)
    if axis[2] < 0:
        axis = -axis
    if axis[2] >= np.cos(np.radians(45.0)):
        conv, conv_slices, arch = _descending_pass(sampler, ax, centre, r, lumen, bg, k_last)
    else:  # the vessel at the seed is not cut across by axial slices: no axial pass
        conv, conv_slices, arch = np.zeros(0), np.zeros(0, int), None

    max_steps = int(4 * np.linalg.norm(np.asarray(ax.shape) * sp) / max(step, 0.2 * r)) + 10
    up, up_reason = _follow(sampler, ax, centre, axis, r, lumen, bg, max_steps, progress)
    down, down_reason = _follow(sampler, ax, centre, -axis, r, lumen, bg, max_steps, progress)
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
                background_intensity=float(p.sec.background),
                slice_index=float(ax.lps_to_index(p.centre)[0]),
            )
        )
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
    )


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
