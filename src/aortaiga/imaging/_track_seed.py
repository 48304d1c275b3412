"""The tracker's start: the vessel's axis, lumen and background levels and radius at the
seed, and the checks that tell a seed outside a bright vessel (see :mod:`aortaiga.imaging.track`).

Everything is local to the seed (no global threshold: in CT bone is brighter than blood)."""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np
from scipy import ndimage

from .._plane_sampling import PlaneSample, PlaneSampler
from ..errors import SeedError
from ._track_state import TrackStart
from .tube_section import N_RAYS, TubeSection, segment_tube_section
from .volume import Volume

_N_ANGLES = N_RAYS  # rays of the polar radius profile of each section (7.5 degrees apart)


class AxisPlane(NamedTuple):
    """A plane through the seed: its unit normal (a candidate vessel axis) and its sample."""

    axis: np.ndarray
    sample: PlaneSample


class SeedLevels(NamedTuple):
    """A bright vessel's levels in one plane through the seed (:func:`_seed_levels`).

    Attributes:
        lumen: the lumen's intensity (median of a 2 mm disc at the seed).
        background: what borders the lumen (75th percentile just beyond its edges).
        noise: noise sigma (image units).
        centre_rc: ``(2,)`` the lumen's centre, pixels of the plane.
        radius_mm: the lumen's radius (median edge distance), mm.
    """

    lumen: float
    background: float
    noise: float
    centre_rc: np.ndarray
    radius_mm: float


@dataclasses.dataclass(frozen=True, eq=False)
class _SeedCandidate:
    """A candidate axis at the seed with its plane and the section segmented in it."""

    axis: np.ndarray
    sample: PlaneSample
    section: TubeSection


def _seed_intensity(sample: PlaneSample) -> float:
    """The median of a 2 mm (at least 2 pixel) disc at the plane's middle: the seed's intensity."""
    disc = (sample.radius_px() <= max(2.0, 2.0 / sample.step_mm)) & ~sample.outside
    return float(np.median(sample.values[disc]))


def vessel_direction(vol: Volume, image: np.ndarray, seed_lps, max_radius_mm: float) -> np.ndarray:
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


def _dark_seed_check(planes) -> None:
    """Raise :class:`SeedError` for a seed darker than Otsu's threshold of the planes through
    it (air, lung, fat), and for one that is not in their brightest of three classes (soft
    tissue, muscle: a seed in a bright vessel is)."""
    from skimage.filters import threshold_multiotsu, threshold_otsu

    around = np.concatenate([p.sample.values[~p.sample.outside] for p in planes])
    if around.size < 16 or float(around.max()) == float(around.min()):
        raise SeedError("the seed lies in an empty region (no image around it); put it inside the aorta")
    lum = _seed_intensity(planes[0].sample)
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


def _ct_seed_check(planes, modality: str) -> None:
    """For CT, where the scale is physical: a seed below or above the range of enhanced blood
    (:data:`CT_BLOOD_HU`) is in soft tissue or in bone."""
    if str(modality).upper() != "CT":
        return
    lum = _seed_intensity(planes[0].sample)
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


def _seed_levels(sample: PlaneSample, max_radius_mm: float):
    """Lumen level, background, noise, the lumen's centre (pixel) and radius (mm) in one
    candidate plane through the seed -- or the reason the seed is not in a bright vessel:
    ``(SeedLevels | None, message | None)``.

    Contrast is measured robustly: the lumen is the median of a 2 mm disc at the seed, the
    noise is measured where the lumen is homogeneous (:func:`_robust_noise`), the lumen's
    boundary is the ring of first strong falling edges around the seed (:func:`_ray_edges`),
    and the background is what lies just beyond it (the wall and soft tissue that border a
    vessel, not the lung behind them). A bright vessel has a contrast of at least 5 noise
    sigmas; bone is recognised by the brighter cortex around its marrow."""
    vals, outside, n, step = sample.values, sample.outside, sample.half_width_px, sample.step_mm
    good = vals[~outside]
    if good.size < 16 or float(good.max()) == float(good.min()):
        return None, "the seed lies in an empty region (no image around it)"
    dist_c = sample.radius_px()
    lum = _seed_intensity(sample)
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
    return SeedLevels(lum, bg, noise, centre, r_px * step), None


def seed_planes(sampler: PlaneSampler, seed_lps, axes, half_width_mm: float) -> list[AxisPlane]:
    """The plane through the seed perpendicular to each candidate axis (normalised)."""
    planes = []
    for t in axes:
        t = np.asarray(t, float) / np.linalg.norm(t)
        u0 = np.array([0.0, 1.0, 0.0]) if abs(t[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
        planes.append(AxisPlane(t, sampler.plane(seed_lps, t, u0, half_width_mm)))
    return planes


def init_at_seed(sampler: PlaneSampler, seed_lps, max_radius_mm: float, axes, modality: str = "") -> TrackStart:
    """Vessel axis, lumen/background levels and radius at the seed.

    Everything is local to the seed (no global threshold: in CT bone is brighter than blood).
    For each candidate axis (the Hessian's, and the three LPS axes) the plane through the seed
    is checked for a bright vessel (:func:`_seed_levels`: robust contrast against noise), the
    tube section is segmented from the deepest point of the lumen-like region near the seed,
    and the axis whose section is smallest is the vessel's (a plane perpendicular to a tube
    cuts its smallest section). The levels are then refined from the section (3 rounds).

    Raises:
        SeedError: the seed is not in a bright vessel, or in one wider than ``max_radius_mm``.
    """
    planes = seed_planes(sampler, seed_lps, axes, 2.0 * max_radius_mm)
    # dark seed (air, lung, fat): below Otsu's threshold of the four planes through it together
    _dark_seed_check(planes)
    _ct_seed_check(planes, modality)
    best = _smallest_section(planes, max_radius_mm)
    vals, outside = best.sample.values, best.sample.outside
    sec = best.section
    for _ in range(3):
        _check_seed_radius(float(np.sqrt(sec.area / np.pi)), max_radius_mm)
        again = segment_tube_section(vals, outside, sec.lumen, sec.background, sampler.step_mm, sec.profile,
                                     centre_rc=sec.centroid, band_background=sec.band_background)
        if not again.ok and again.reason != "field end":
            break
        sec = again
    r = float(np.sqrt(sec.area / np.pi))
    _check_seed_radius(r, max_radius_mm)
    centre = best.sample.to_lps(sec.centroid)
    return TrackStart(centre, best.axis, r, sec.lumen, (sec.background, sec.band_background))


def _smallest_section(planes: list[AxisPlane], max_radius_mm: float) -> "_SeedCandidate":
    """Of the seed's planes that show a bright vessel, the one that cuts it smallest.

    Raises:
        SeedError: no plane shows one (the first reason found is told).
    """
    best, why = None, None
    for t, sample in planes:
        levels, msg = _seed_levels(sample, max_radius_mm)
        if levels is None:
            why = why or msg
            continue
        sec = segment_tube_section(sample.values, sample.outside, levels.lumen, levels.background,
                                   sample.step_mm, levels.radius_mm, centre_rc=levels.centre_rc)
        if not sec.ok and sec.reason != "field end":
            why = why or f"no vessel cross-section could be segmented at the seed ({sec.reason})"
            continue
        if best is None or sec.area < best.section.area:
            best = _SeedCandidate(t, sample, sec)
    if best is None:
        raise SeedError(f"{why or 'no vessel at the seed'}; put the seed inside the contrast-filled descending aorta")
    return best


def _check_seed_radius(r: float, max_radius_mm: float) -> None:
    if r > max_radius_mm:
        raise SeedError(
            f"the bright region at the seed is {2 * r:.0f} mm wide, larger than an aorta "
            f"(max_radius_mm={max_radius_mm}): the seed is in the heart or another large structure; "
            "move it into the descending aorta"
        )
