"""The tracked aorta's voxel mask: the voxels brighter than the local lumen level that lie inside
the measured polar radius profile of the nearest tracked plane (its branch-base bumps clipped),
between the two ends, each cut square to the path's direction there (see
:mod:`aortaiga.imaging.track`)."""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from ._track_state import TrackedPlane
from .tube_section import N_RAYS
from .volume import Volume, apply_affine

_N_ANGLES = N_RAYS  # rays of the polar radius profile of each section (7.5 degrees apart)


def build_mask(vol: Volume, image: np.ndarray, planes: list[TrackedPlane], margin_mm: float,
               smoothing_mm: float = 0.0) -> np.ndarray:
    """The lumen mask on ``vol``'s grid (see the module docstring): ``margin_mm`` beyond each
    plane's radius profile, ``image`` smoothed by ``smoothing_mm`` as the planes were."""
    from scipy.spatial import cKDTree

    C = np.array([p.centre for p in planes])
    U = np.array([p.sec.u for p in planes])
    R = _without_bumps(np.array([p.sec.profile for p in planes]), C, float(np.max(vol.spacing)))  # (P, A)
    T = _square_ends(C, np.array([p.normal for p in planes]), R)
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
    along, rho, r_th = tube_position(pts, (Cd, Td, Ud, Wd, Rd), j)
    keep = (rho <= r_th + margin_mm) & (sub[tuple((idx - a).T)] >= Ld[j])
    # Beyond the end planes nothing belongs to the tracked aorta (near each end, whichever
    # centre is nearest: at the root the ventricle lies beyond the first plane's side too).
    end = len(Cd) - 1
    keep &= ~((j == 0) & (along < -0.5 * fine)) & ~((j == end) & (along > 0.5 * fine))
    # The end planes are squared to the path (_square_ends): a last plane's own normal can be
    # tilted far from it (at the root the last centres are pulled towards the ventricle's
    # opening, and the re-cut plane follows their chord); cut by it, the mask reached into the
    # ventricle on one side and left the root's wall out on the other.
    for c_end, r_end, cuts in ((C[0], R[0].max(), _end_cuts(T, 0)), (C[-1], R[-1].max(), _end_cuts(T, 1))):
        d_end = pts - c_end
        near_end = np.einsum("ij,ij->i", d_end, d_end) <= (2.5 * r_end + margin_mm) ** 2
        keep &= ~(near_end & np.any(d_end @ cuts.T > 0.5 * fine, axis=1))
    mask[tuple(idx[keep].T)] = True
    # One connected lumen, holes (noise dips below the level) filled.
    sl = tuple(slice(lo, hi) for lo, hi in zip(a, b))
    lab, nlab = ndimage.label(mask[sl])
    if nlab > 1:
        sizes = ndimage.sum(mask[sl], lab, index=np.arange(1, nlab + 1))
        mask[sl] = lab == (1 + int(np.argmax(sizes)))
    mask[sl] = ndimage.binary_fill_holes(mask[sl])
    return mask


def tube_position(pts: np.ndarray, frames: tuple, j: np.ndarray):
    """Where points ``pts`` ``(K, 3)`` (LPS mm) lie against the densified tube ``frames`` =
    ``(centres, normals, u, w, profiles)`` at their nearest centres ``j`` ``(K,)``: the distance
    along that centre's normal, the radius about it and the profile's radius in that direction
    (interpolated between its rays), ``(K,)`` each."""
    Cd, Td, Ud, Wd, Rd = frames
    d = pts - Cd[j]
    along = np.sum(d * Td[j], axis=1)
    du, dw = np.sum(d * Ud[j], axis=1), np.sum(d * Wd[j], axis=1)
    rho = np.hypot(du, dw)
    theta = np.mod(np.arctan2(dw, du), 2 * np.pi) * (_N_ANGLES / (2 * np.pi))
    k0 = np.floor(theta).astype(int) % _N_ANGLES
    k1 = (k0 + 1) % _N_ANGLES
    ft = theta - np.floor(theta)
    r_th = (1 - ft) * Rd[j, k0] + ft * Rd[j, k1]
    return along, rho, r_th


def mask_end_cuts(vol: Volume, planes: list[TrackedPlane]) -> np.ndarray:
    """The outward unit normals of the planes through the end centres that cut :func:`build_mask`'s
    mask at its two ends: ``(2, 1, 3)``, ``[end][cut]`` with end 0 the first plane's, 1 the
    last's; each end is cut square to the path's direction there (:func:`_square_ends`)."""
    C = np.array([p.centre for p in planes])
    R = _without_bumps(np.array([p.sec.profile for p in planes]), C, float(np.max(vol.spacing)))
    T = _square_ends(C, np.array([p.normal for p in planes]), R)
    return np.stack([_end_cuts(T, 0), _end_cuts(T, 1)])


def _end_cuts(T: np.ndarray, end: int) -> np.ndarray:
    """``(1, 3)``: the outward normal of end ``end``'s cut (its squared plane's, ``T`` from
    :func:`_square_ends`)."""
    sign = -1.0 if end == 0 else 1.0
    return (sign * T[0 if end == 0 else -1])[None, :]


def _square_ends(C: np.ndarray, T: np.ndarray, R: np.ndarray) -> np.ndarray:
    """The plane normals ``T`` ``(P, 3)`` with the two end planes' turned square to the path's
    direction there (:func:`_end_direction` over the end section's largest radius, oriented as
    the planes were), where the mask ends."""
    T = T.copy()
    for k, sign in ((0, -1.0), (-1, 1.0)):
        t = _end_direction(C, float(R[k].max()), sign)
        T[k] = t if t @ T[k] >= 0 else -t
    return T


def _end_direction(C: np.ndarray, reach_mm: float, sign: float) -> np.ndarray:
    """The path's direction at one of its ends, pointing out of the path (``sign`` -1: the first
    centre, +1: the last): the chord to the end centre from the centre ``reach_mm`` of path
    inside (the end section's radius: over a radius the centroids' scatter does not swing it)."""
    P = C[::-1] if sign > 0 else C
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))])
    inner = np.array([np.interp(min(reach_mm, s[-1]), s, P[:, k]) for k in range(3)])
    t = P[0] - inner
    return t / max(float(np.linalg.norm(t)), 1e-12)


def _without_bumps(profiles: np.ndarray, centres: np.ndarray, tol_mm: float) -> np.ndarray:
    """Polar radius profiles ``(P, A)`` of the planes at ``centres`` with the bumps of a branch's
    base that a section kept (an ostium bridged only partly) clipped to the tube's own wall plus
    ``tol_mm`` (one voxel, its largest side: a profile resampled from thick slices is no finer,
    and the wall's own shape within it is kept): around, the circular running median over a
    quarter turn (a narrow base); along the path, each ray's running median over half a radius
    of path to either side (an ostium is short along the path, however wide around: on the
    label-driven cases the brachiocephalic trunk's base is about 60 degrees wide but two planes
    long). A median keeps the wall's own slow changes, widening and narrowing (the sinuses are
    a third of a turn each and longer than a radius), and clips only short, local maxima."""
    A = profiles.shape[1]
    k = (A // 4) | 1
    around = ndimage.median_filter(profiles, size=(1, k), mode="wrap")
    out = np.minimum(profiles, around + tol_mm)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(centres, axis=0), axis=1))])
    half = 0.5 * np.median(profiles, axis=1)  # half the section's radius, mm
    along = np.empty_like(out)
    for i in range(len(s)):
        near = np.abs(s - s[i]) <= half[i]
        along[i] = np.median(out[near], axis=0)
    return np.minimum(out, along + tol_mm)

