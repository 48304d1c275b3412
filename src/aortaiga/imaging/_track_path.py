"""The tracked path's shape: whether a section continues the tube, the direction of the next
step, and where a path that ran into the heart ends (see :mod:`aortaiga.imaging.track`)."""

from __future__ import annotations

import numpy as np

from ._track_state import TrackedPlane
from .tube_section import TubeSection


def rejection(sec: TubeSection, ref_area: float, ref_elongation: float = 1.0) -> str | None:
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


def predicted_direction(centres, t_prev, h: float) -> np.ndarray:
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


def axis_direction(centres, t_prev, reach_mm: float, max_turn_deg: float = 10.0) -> np.ndarray:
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


def trim_to_waist(planes: list[TrackedPlane], reach_radii: float = 2.5) -> tuple[list[TrackedPlane], bool]:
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
