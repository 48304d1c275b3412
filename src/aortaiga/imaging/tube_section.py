"""One cross-section of a tracked tube: the lumen in a plane perpendicular to the path, kept
apart from the bright structures that touch it.

Real anatomy puts lumen-bright neighbours against the aorta: the pulmonary trunk along the
ascending aorta (a wall-to-wall gap below a voxel: partial volume joins the lumina), the spine
behind the descending aorta (in CT its cancellous bone is as bright as blood and its cortex
brighter), the branch ostia on the arch, the ventricle at the root. A threshold region alone
merges them. This module reads the section along rays from the predicted centre instead, and
lets the tube's own shape decide where a ray's boundary is when the ray runs into a neighbour:

1. **Lumen band**: pixels within ``[lo, hi]`` (midway between the local background and the
   lumen, and above the lumen by 3/4 of the contrast), connected to the centre, inside a disc
   of 1.8 x the prior radius.
2. **Rays** (48, every 7.5 degrees): where each ray leaves the band region (``exit``), and the
   sub-pixel crossing of the midway level between the lumen and the ray's own background (the
   median 2-4 pixels beyond the exit: lung on one side, fat or bone on another).
3. **Contacts and leaks**: a ray that stays lumen-bright beyond ``max(1.15 r_prior, r_prior +
   2 mm)`` runs into a neighbour or a branch. Where the ray dips by more than a quarter of the
   contrast and then rises to the lumen again (the partial-volume valley between two touching
   lumina) the dip is its boundary (a *contact*); else it *leaks* and its boundary is the
   ellipse fitted to the other rays. The remaining rays are *inliers*.
4. **Shape**: a robust ellipse (direct least squares, Fitzgibbon et al. 1999, refitted without
   the rays more than 15 % off) through the inliers' boundary points; inlier radii farther than
   that from it are clipped to it.
5. **Sub-pixel geometry** from the partial-volume fraction ``(I - b) / (lumen - b)`` over the
   final profile's region and the darker half of its rim (bright pixels outside it, i.e. the
   neighbours, left out): area, centroid, second moments, the two diameters.

Leak sectors (contiguous leaking rays) are returned: a narrow one is a branch ostium or a
touching vessel; leaks all round into a region that fills the surroundings are a chamber (the
root opening into the ventricle).

Plane pixels are ``vals[i, j]``: row ``i`` along the plane's ``u`` axis, column ``j`` along ``w``;
ray angle ``theta`` is measured from ``u`` towards ``w``.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np
from scipy import ndimage

__all__ = ["N_RAYS", "LeakSector", "TubeSection", "segment_tube_section", "tube_levels", "profile_about"]

N_RAYS = 48
_THETA = np.arange(N_RAYS) * (2 * np.pi / N_RAYS)
_COS, _SIN = np.cos(_THETA), np.sin(_THETA)
_DS = 0.25  # ray sampling step, pixels


@dataclasses.dataclass
class TubeSection:
    """A segmented cross-section (pixel units are the plane's; mm where named).

    Attributes:
        ok: a section was found (``reason`` says why not).
        centroid: ``(2,)`` fractional pixel (row, col) of the partial-volume centroid.
        area: mm^2; d_min, d_max: the moment-equivalent ellipse's axes, mm.
        profile: ``(48,)`` radius (mm) of the section about ``centroid`` along the rays.
        lumen: median of the section's core.
        background: what borders the lumen: the upper quartile over the rays of the darkest
            value within 3 mm beyond the boundary -- the brightest tissue that borders the lumen
            (the wall, soft tissue, muscle; not the lung behind a thin wall). The midway level
            between it and the lumen is the lumen's iso-level and the lumen band's lower bound.
        band_background: the same (kept apart for callers that track the two separately).
        leak_fraction: fraction of the rays that ran into a neighbour.
        leaks: the contiguous leaking sectors, :class:`LeakSector` ``(theta_mid, width_rad, reach_mm)``.
        solidity: area / convex-hull area of the final region.
        inliers: ``(48,)`` bool, the rays whose boundary was measured.
    """

    ok: bool
    reason: str = ""
    centroid: np.ndarray | None = None
    area: float = 0.0
    d_min: float = 0.0
    d_max: float = 0.0
    profile: np.ndarray | None = None
    lumen: float = 0.0
    background: float = 0.0
    band_background: float = 0.0
    leak_fraction: float = 0.0
    leaks: list = dataclasses.field(default_factory=list)
    solidity: float = 1.0
    inliers: np.ndarray | None = None
    u: np.ndarray | None = None
    w: np.ndarray | None = None


def tube_levels(lumen: float, background: float, hi_factor: float = 0.75) -> tuple[float, float]:
    """The lumen band ``[background + contrast / 2, lumen + hi_factor * contrast]``."""
    contrast = lumen - background
    return background + 0.5 * contrast, lumen + hi_factor * contrast


def _ray_samples(centre_rc, rmax_px: float):
    s = np.arange(0.0, rmax_px, _DS)
    rr = centre_rc[0] + s[None, :] * _COS[:, None]
    cc = centre_rc[1] + s[None, :] * _SIN[:, None]
    return s, rr, cc


def _fit_ellipse(x: np.ndarray, y: np.ndarray):
    """Direct least-squares ellipse (Fitzgibbon, Pilu & Fisher 1999): conic coefficients
    ``(a, b, c, d, e, f)`` of ``a x^2 + b xy + c y^2 + d x + e y + f = 0``, or None."""
    if len(x) < 6:
        return None
    mx, my = x.mean(), y.mean()
    sx = max(np.std(x), np.std(y), 1e-9)
    xs, ys = (x - mx) / sx, (y - my) / sx
    D1 = np.column_stack([xs * xs, xs * ys, ys * ys])
    D2 = np.column_stack([xs, ys, np.ones_like(xs)])
    S1, S2, S3 = D1.T @ D1, D1.T @ D2, D2.T @ D2
    try:
        T = -np.linalg.solve(S3, S2.T)
    except np.linalg.LinAlgError:
        return None
    M = S1 + S2 @ T
    M = np.array([M[2] / 2, -M[1], M[0] / 2])
    try:
        w, v = np.linalg.eig(M)
    except np.linalg.LinAlgError:
        return None
    v = np.real(v)
    cond = 4 * v[0] * v[2] - v[1] ** 2
    k = np.flatnonzero(cond > 0)
    if len(k) == 0:
        return None
    a1 = v[:, k[0]]
    a2 = T @ a1
    A, B, C = a1
    Dd, E, F = a2
    # undo the normalisation x = mx + sx xs
    A2, B2, C2 = A / sx**2, B / sx**2, C / sx**2
    D2_ = Dd / sx - 2 * A2 * mx - B2 * my
    E2 = E / sx - 2 * C2 * my - B2 * mx
    F2 = F + A2 * mx**2 + B2 * mx * my + C2 * my**2 - Dd * mx / sx - E * my / sx
    return np.array([A2, B2, C2, D2_, E2, F2])


def _ellipse_radii(coef, centre=(0.0, 0.0)):
    """Radii of a conic along the 48 rays from ``centre`` (which must lie inside), or None."""
    A, B, C, D, E, F = coef
    x0, y0 = centre
    # along the ray p = c + t (cos, sin): a t^2 + b t + q = 0
    a = A * _COS**2 + B * _COS * _SIN + C * _SIN**2
    b = 2 * A * x0 * _COS + B * (x0 * _SIN + y0 * _COS) + 2 * C * y0 * _SIN + D * _COS + E * _SIN
    q = A * x0**2 + B * x0 * y0 + C * y0**2 + D * x0 + E * y0 + F
    if np.all(a < 0):
        a, b, q = -a, -b, -q
    if np.any(a <= 0) or q >= 0:
        return None
    disc = b * b - 4 * a * q
    if np.any(disc < 0):
        return None
    return (-b + np.sqrt(disc)) / (2 * a)


def _robust_ellipse(r: np.ndarray, use: np.ndarray, iterations: int = 4, tol: float = 0.15):
    """Radii along the rays of the ellipse through the rays ``use`` (refitted without those
    more than ``tol`` relative off), or None."""
    use = use.copy()
    rho = None
    for _ in range(iterations):
        if use.sum() < 8:
            return rho
        coef = _fit_ellipse(r[use] * _COS[use], r[use] * _SIN[use])
        if coef is None:
            return rho
        new = _ellipse_radii(coef)
        if new is None or not np.all(np.isfinite(new)):
            return rho
        rho = new
        keep = use & (np.abs(r - rho) <= tol * rho + 0.75)
        if np.array_equal(keep, use):
            break
        use = keep
    return rho


class LeakSector(NamedTuple):
    """A contiguous run of leaking rays of a section.

    Attributes:
        theta_mid: the run's middle angle, radians in ``[0, 2 pi)`` (0 along the plane's ``u``).
        width_rad: its angular width, radians.
        reach_mm: how far out its rays stayed in the region, mm.
    """

    theta_mid: float
    width_rad: float
    reach_mm: float


def _sectors(flags: np.ndarray, reach: np.ndarray, step_mm: float) -> list:
    """Contiguous runs of True rays (circular): list of :class:`LeakSector`."""
    if not flags.any():
        return []
    if flags.all():
        return [LeakSector(0.0, 2 * np.pi, float(reach.max()) * step_mm)]
    start = int(np.argmin(flags))  # a False ray: runs do not wrap past it
    order = (np.arange(N_RAYS) + start) % N_RAYS
    out, run = [], []
    for k in list(order) + [start]:
        if flags[k]:
            run.append(k)
        elif run:
            idx = np.array(run)
            mid = _THETA[idx[len(idx) // 2]] if len(idx) % 2 else _THETA[idx[len(idx) // 2 - 1]] + np.pi / N_RAYS
            out.append(LeakSector(float(mid % (2 * np.pi)), len(idx) * 2 * np.pi / N_RAYS,
                                  float(reach[idx].max()) * step_mm))
            run = []
    return out


def profile_about(profile_px: np.ndarray, centre_rc, new_centre_rc) -> np.ndarray:
    """The same star-shaped outline (radii ``(48,)`` about ``centre_rc``) as radii about
    ``new_centre_rc`` (near the first), by periodic interpolation in angle."""
    px = centre_rc[0] + profile_px * _COS - new_centre_rc[0]
    py = centre_rc[1] + profile_px * _SIN - new_centre_rc[1]
    ang = np.mod(np.arctan2(py, px), 2 * np.pi)
    rad = np.hypot(px, py)
    o = np.argsort(ang)
    ang, rad = ang[o], rad[o]
    ang = np.concatenate([ang[-1:] - 2 * np.pi, ang, ang[:1] + 2 * np.pi])
    rad = np.concatenate([rad[-1:], rad, rad[:1]])
    return np.interp(_THETA, ang, rad)


class _RayBoundaries(NamedTuple):
    """What :func:`_boundaries` reads along the rays.

    Attributes:
        samples_px: ``(S,)`` the radii sampled along each ray, pixels.
        profiles: ``(N_RAYS, S)`` the image along each ray.
        exit_px: ``(N_RAYS,)`` where each ray leaves the region, pixels.
        crossing_px: ``(N_RAYS,)`` the sub-pixel crossing of the lumen's level (at most the exit).
    """

    samples_px: np.ndarray
    profiles: np.ndarray
    exit_px: np.ndarray
    crossing_px: np.ndarray


def _boundaries(vals, comp, centre, lumen, background, rmax_px, hi) -> _RayBoundaries:
    """Per ray: the exit from the region and the sub-pixel crossing of the midway level
    between the lumen and the background (downwards into tissue, or upwards into bone
    cortex or a calcification), in pixels; also the ray samples and profiles."""
    s, rr, cc = _ray_samples(centre, rmax_px)
    n = comp.shape[0]
    ri = np.clip(np.rint(rr).astype(int), 0, n - 1)
    ci = np.clip(np.rint(cc).astype(int), 0, comp.shape[1] - 1)
    inside = comp[ri, ci]
    first_out = np.argmax(~inside, axis=1)
    first_out[inside.all(axis=1)] = len(s) - 1
    exit_px = s[np.maximum(first_out - 1, 0)] + 0.5
    prof = ndimage.map_coordinates(vals, [rr.ravel(), cc.ravel()], order=1, mode="nearest").reshape(rr.shape)
    rows = np.arange(N_RAYS)
    level, top = 0.5 * (lumen + background), 0.5 * (lumen + hi)
    out = (prof < level) | (prof > top)
    k = np.argmax(out, axis=1)
    has = out[rows, k] & (k > 0)
    k1 = np.maximum(k - 1, 0)
    v0, v1 = prof[rows, k1], prof[rows, k]
    thr = np.where(v1 < level, level, top)
    frac = np.clip((v0 - thr) / np.where(np.abs(v0 - v1) > 1e-12, v0 - v1, 1e-12), 0.0, 1.0)
    cross = np.where(has, s[k1] + frac * _DS, exit_px)
    return _RayBoundaries(s, prof, exit_px, np.minimum(cross, exit_px))


def _beyond(s, prof, r_px, near_px, far_px, stat=np.median) -> np.ndarray:
    """Per ray: ``stat`` of the profile between ``near_px`` and ``far_px`` beyond ``r_px``
    (what borders the lumen there), NaN where the ray is too short."""
    out = np.full(N_RAYS, np.nan)
    for k in range(N_RAYS):
        sel = (s >= r_px[k] + near_px) & (s <= r_px[k] + far_px)
        if sel.any():
            out[k] = stat(prof[k, sel])
    return out


def _valley(s, prof, lumen, background, lo_px, hi_px, rise_px):
    """Per ray: the partial-volume dip between the lumen and a touching bright neighbour --
    the darkest point within ``[lo_px, hi_px]`` that lies more than a quarter of the contrast
    below the lumen *and* is followed, within ``rise_px``, by lumen-bright values again -- or
    NaN where there is none (the ray leaves into dark tissue, or into a branch)."""
    out = np.full(N_RAYS, np.nan)
    depth = 0.25 * (lumen - background)
    for k in range(N_RAYS):
        sel = np.flatnonzero((s >= lo_px[k]) & (s <= hi_px[k]))
        if len(sel) == 0:
            continue
        j = sel[int(np.argmin(prof[k, sel]))]
        if lumen - prof[k, j] <= depth:
            continue
        after = (s > s[j]) & (s <= s[j] + rise_px)
        if after.any() and prof[k, after].max() >= lumen - depth:
            out[k] = s[j]
    return out


def segment_tube_section(vals, outside, lumen, background, step_mm, prior_mm, centre_rc=None,
                         band_background=None) -> TubeSection:
    """Segment the tube's section in one plane (see module docstring).

    Args:
        vals: ``(m, m)`` plane intensities (smoothed), the predicted centre in the middle.
        outside: ``(m, m)`` bool, pixels outside the volume.
        lumen, background: running lumen and background levels (image units): the midway
            level between them is the boundary along each ray.
        step_mm: pixel size (mm).
        prior_mm: ``(48,)`` the previous section's profile (mm) in this plane's ray angles, or a
            scalar radius (a circle) where there is none.
        centre_rc: the predicted centre (pixels); default the plane's middle.
        band_background: the running band background (see :class:`TubeSection`); default
            ``background``.
    """
    m = vals.shape[0]
    c0 = np.array([m // 2, m // 2], float) if centre_rc is None else np.asarray(centre_rc, float)
    prior = np.broadcast_to(np.asarray(prior_mm, float), (N_RAYS,)) / step_mm
    band_bg = float(background if band_background is None else band_background)
    lo, hi = tube_levels(lumen, max(band_bg, float(background)))
    band = (vals >= lo) & (vals <= hi) & ~outside
    yy, xx = np.ogrid[:m, : vals.shape[1]]
    dist_c = np.sqrt((yy - c0[0]) ** 2 + (xx - c0[1]) ** 2)
    rmax = 1.8 * float(prior.max()) + 3.0
    lab, nlab = ndimage.label(band & (dist_c <= rmax))
    ci, cj = (min(max(int(round(v)), 0), m - 1) for v in c0)
    k = lab[ci, cj]
    if k == 0:
        near = (dist_c <= 0.5 * float(prior.min())) & (lab > 0)
        if not near.any():
            return TubeSection(False, "lost")
        k = int(np.bincount(lab[near]).argmax())
    comp = lab == k
    s, prof, exit_px, cross = _boundaries(vals, comp, c0, lumen, background, rmax + 1.0, hi)
    reach = np.maximum(1.15 * prior, prior + 2.0 / step_mm)
    long = cross > reach  # the ray stays lumen-bright beyond any plausible boundary
    # a touching neighbour: the dip between the two lumina is the boundary
    dip = _valley(s, prof, lumen, background, 0.6 * prior, reach, 4.0 / step_mm)
    contact = long & np.isfinite(dip)
    leak = long & ~contact
    inlier = ~long & (cross >= 0.55 * prior)
    # A chamber (the ventricle) surrounds the section: rays leak all round and the region
    # they run into fills most of the annulus 1.3-2 radii out. A tube's neighbours -- the
    # arch's branches, the pulmonary trunk under it -- fill narrower sectors of it.
    occupancy = _occupancy(comp, c0, prior)
    if leak.mean() > 0.35 and occupancy > 0.5:
        return TubeSection(False, "chamber", leak_fraction=float(leak.mean()))
    if inlier.sum() < 0.35 * N_RAYS:
        return TubeSection(False, "lost", leak_fraction=float(leak.mean()))
    ell = _robust_ellipse(cross, inlier)
    if ell is None:
        ell = np.full(N_RAYS, float(np.median(cross[inlier])))
    cap = ell * 1.15 + 0.75
    # a leaking ray follows the ellipse, but never farther out than the previous section
    # allows (an ellipse through a few rays can overreach into what the ray ran into)
    bridge = np.minimum(ell, 1.1 * prior + 1.0)
    r = np.where(inlier, np.minimum(cross, cap), np.where(contact, np.minimum(dip, cap), bridge))
    # What borders the lumen: per ray the darkest value within 3 mm beyond the boundary (the
    # wall, then fat, lung or bone); the upper quartile over the rays is the brightest tissue
    # that borders the lumen (muscle, soft tissue, the wall itself; not the lung behind a thin
    # wall), whose midway level to the lumen is the boundary. The partial-volume weights use
    # each ray's own value 2-4 pixels out, but never a darker one than that.
    lumen_like = 0.5 * (lumen + background) + 0.25 * (lumen - background)
    b_min = _beyond(s, prof, r, 0.5 / step_mm, 3.0 / step_mm, np.min)
    b_far = _beyond(s, prof, r, 2.0, 4.0)
    ok = inlier & np.isfinite(b_min) & (b_min < lumen_like)
    b_sec = float(np.percentile(b_min[ok], 75)) if ok.sum() >= 6 else band_bg
    far_ok = inlier & np.isfinite(b_far) & (b_far < lumen_like)
    b_ray = np.where(far_ok, np.minimum(b_far, b_sec), b_sec)
    sec = _subpixel(vals, outside, c0, r, lumen, b_sec, b_ray, step_mm)
    if sec is None:
        return TubeSection(False, "lost")
    sec.band_background = b_sec
    sec.leak_fraction = float(leak.mean())
    sec.leaks = _sectors(leak, exit_px, step_mm)
    sec.inliers = inlier
    if outside.any() and ndimage.distance_transform_edt(~_polygon_mask(m, vals.shape[1], c0, r))[outside].min() <= 1.5:
        sec.ok, sec.reason = False, "field end"
    return sec


def _occupancy(comp: np.ndarray, centre, prior_px: np.ndarray) -> float:
    """Fraction of the annulus between 1.3 and 2 times the prior outline that belongs to the
    lumen-bright region connected to the section."""
    outer = _polygon_mask(comp.shape[0], comp.shape[1], centre, 2.0 * prior_px)
    inner = _polygon_mask(comp.shape[0], comp.shape[1], centre, 1.3 * prior_px)
    ring = outer & ~inner
    return float(comp[ring].mean()) if ring.any() else 0.0


def _polygon_mask(m0, m1, centre, r_px) -> np.ndarray:
    """Pixels inside the star-shaped outline ``r_px (48,)`` about ``centre``."""
    yy, xx = np.mgrid[:m0, :m1]
    dy, dx = yy - centre[0], xx - centre[1]
    th = np.mod(np.arctan2(dx, dy), 2 * np.pi) * (N_RAYS / (2 * np.pi))
    k0 = np.floor(th).astype(int) % N_RAYS
    f = th - np.floor(th)
    R = (1 - f) * r_px[k0] + f * r_px[(k0 + 1) % N_RAYS]
    return np.hypot(dy, dx) <= R


def _subpixel(vals, outside, c0, r_px, lumen, background, b_ray, step_mm) -> TubeSection | None:
    """Area, centroid, moments and profile from the partial-volume fraction over the outline's
    region and the darker half of its rim (see module docstring)."""
    m0, m1 = vals.shape
    inside = _polygon_mask(m0, m1, c0, r_px)
    if inside.sum() < 4:
        return None
    yy, xx = np.mgrid[:m0, :m1]
    dy, dx = yy - c0[0], xx - c0[1]
    th = np.mod(np.arctan2(dx, dy), 2 * np.pi) * (N_RAYS / (2 * np.pi))
    kk = np.floor(th).astype(int) % N_RAYS
    b_pix = b_ray[kk]
    r_pix = r_px[kk]
    rho = np.hypot(dy, dx)
    core = inside & (rho <= 0.5 * r_pix)
    lum = float(np.median(vals[core])) if core.sum() > 3 else float(np.median(vals[inside]))
    d_out = ndimage.distance_transform_edt(~inside)
    bg = float(background)
    rim = (d_out <= 2.0) & ~inside & (vals < 0.5 * (lum + b_pix)) & ~outside & (rho <= r_pix + 2.0)
    f = (vals - b_pix) / np.maximum(lum - b_pix, 1e-12)
    f = np.where(inside, f, np.clip(f, 0.0, None)) * (inside | rim)
    mass = float(f.sum())
    if mass <= 1.0:
        return None
    cr, cc = float((f * yy).sum() / mass), float((f * xx).sum() / mass)
    dr, dc = (yy - cr) * step_mm, (xx - cc) * step_mm
    cov = np.array([[(f * dr * dr).sum(), (f * dr * dc).sum()], [(f * dr * dc).sum(), (f * dc * dc).sum()]]) / mass
    cov += np.eye(2) * step_mm**2 / 12.0
    ev = np.linalg.eigvalsh(cov)
    prof = profile_about(r_px, c0, (cr, cc))
    from skimage.morphology import convex_hull_image

    hull = convex_hull_image(inside)
    sec = TubeSection(True)
    sec.centroid = np.array([cr, cc])
    sec.area = mass * step_mm**2
    sec.d_min, sec.d_max = (float(v) for v in 4.0 * np.sqrt(np.maximum(ev, 0.0)))
    sec.profile = prof * step_mm
    sec.lumen, sec.background = lum, bg
    sec.solidity = float(inside.sum() / max(hull.sum(), 1))
    return sec
