"""Exact rational constructors: circular arcs, circles, ellipses, tubes and a shell patch.

All are rational quadratic in the circular direction (P&T §7.5, A7.1: an arc of sweep
``dθ <= 90°`` has the middle control point at distance ``r / cos(dθ/2)`` on the bisector with
weight ``cos(dθ/2)``), so they are exact to round-off, and they stay exact under the
refinement in :mod:`aortaiga.splines.refine`. Lengths are in the caller's units (mm for
anatomy); points are in the caller's frame (LPS for anatomy).

Orientation: a circle with unit normal ``n`` runs counter-clockwise about ``n`` (right-hand
rule) starting at ``center + r x_axis``. For tubes (u around, v along) the surface normal
``dS/du x dS/dv`` points *outward*, away from the axis.

Closed curves come in two exact representations:

* ``periodic=False``: open, clamped knots with each interior breakpoint doubled (C^0 there),
  e.g. the 9-point circle ``U = {0,0,0,1/4,1/4,1/2,1/2,3/4,3/4,1,1,1}``;
* ``periodic=True``: the same function space in the aortaiga periodic convention (wrapped net,
  unclamped periodic knots ``{-1/4, 0,0, 1/4,1/4, ..., 1,1, 5/4,5/4}``, seam knot doubled, so
  C^0 at the breakpoints including the seam), which refinement and fitting treat as closed.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from jaxtyping import ArrayLike, Float

from ..errors import InputError
from .knots import validate_knot_vector
from .spline import NURBS

__all__ = [
    "orthonormal_frame",
    "circular_arc",
    "circle",
    "ellipse",
    "cylinder",
    "torus_sector",
    "cylindrical_shell",
    "scordelis_lo_roof",
]


def _vec3(x, name: str) -> np.ndarray:
    try:
        v = np.asarray(x, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a 3-vector, got {x!r}") from None
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise InputError(f"{name} must be a finite 3-vector, got {x!r}")
    return v


def _positive(x, name: str) -> float:
    try:
        v = float(x)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a number, got {x!r}") from None
    if not np.isfinite(v) or v <= 0:
        raise InputError(f"{name} must be finite and > 0, got {x!r}")
    return v


def orthonormal_frame(
    normal: Float[ArrayLike, " 3"] = (0.0, 0.0, 1.0),
    x_axis: Float[ArrayLike, " 3"] | None = None,
) -> tuple[Float[np.ndarray, " 3"], Float[np.ndarray, " 3"], Float[np.ndarray, " 3"]]:
    """A right-handed orthonormal frame ``(e1, e2, n)`` with ``n = normal / |normal|``.

    ``e1`` is ``x_axis`` made orthogonal to ``n`` (Gram-Schmidt); if ``x_axis`` is ``None`` the
    coordinate axis least aligned with ``n`` is used.
    """
    n = _vec3(normal, "normal")
    ln = np.linalg.norm(n)
    if ln == 0:
        raise InputError("normal must be non-zero")
    n = n / ln
    if x_axis is None:
        x = np.eye(3)[int(np.argmin(np.abs(n)))]
    else:
        x = _vec3(x_axis, "x_axis")
    e1 = x - np.dot(x, n) * n
    l1 = np.linalg.norm(e1)
    if l1 < 1e-12 * max(1.0, np.linalg.norm(x)):
        raise InputError("x_axis must not be parallel to the normal")
    e1 = e1 / l1
    e2 = np.cross(n, e1)
    return e1, e2, n


class _UnitArc(NamedTuple):
    """A rational quadratic arc of the unit circle: control points ``(n, 2)``, weights
    ``(n,)``, knots ``(n + 3,)``."""

    points: np.ndarray
    weights: np.ndarray
    knots: np.ndarray


class _Placement(NamedTuple):
    """Where a curve of the unit circle's plane goes: ``(x, y) -> center + sx x e1 + sy y e2``
    (3-vectors ``center``, ``e1``, ``e2``; scale factors ``sx``, ``sy``)."""

    center: np.ndarray
    e1: np.ndarray
    e2: np.ndarray
    sx: float
    sy: float


def _unit_arc(start: float, sweep: float, n_arcs: int | None) -> _UnitArc:
    """Control points (2D, unit circle), weights and open knots of an arc (P&T A7.1)."""
    if not np.isfinite(sweep) or sweep == 0 or abs(sweep) > 2 * np.pi * (1 + 1e-15):
        raise InputError(f"arc sweep must be non-zero and at most 2*pi in magnitude, got {sweep!r}")
    if n_arcs is None:
        n_arcs = max(1, int(np.ceil(abs(sweep) / (np.pi / 2) - 1e-12)))
    n_arcs = int(n_arcs)
    dtheta = sweep / n_arcs
    if n_arcs < 1 or abs(dtheta) > np.pi / 2 + 1e-12:
        raise InputError(f"each rational quadratic arc must sweep at most 90 degrees; use n_arcs >= "
                         f"{int(np.ceil(abs(sweep) / (np.pi / 2) - 1e-12))}")
    w1 = np.cos(dtheta / 2)
    pts = np.zeros((2 * n_arcs + 1, 2))
    wts = np.ones(2 * n_arcs + 1)
    for i in range(n_arcs + 1):
        a = start + i * dtheta
        pts[2 * i] = (np.cos(a), np.sin(a))
        if i < n_arcs:
            b = a + dtheta / 2
            pts[2 * i + 1] = np.array([np.cos(b), np.sin(b)]) / w1
            wts[2 * i + 1] = w1
    inner = np.repeat(np.arange(1, n_arcs) / n_arcs, 2)
    knots = np.concatenate([[0.0] * 3, inner, [1.0] * 3])
    return _UnitArc(pts, wts, knots)


def _wrap_closed(pts: np.ndarray, wts: np.ndarray, n_arcs: int):
    """The open closed-curve representation (first point == last) -> aortaiga periodic one."""
    uniq_p = pts[:-1]  # 2 n_arcs unique points, P_0 the start (a corner)
    uniq_w = wts[:-1]
    m = uniq_p.shape[0]
    P = np.concatenate([uniq_p, uniq_p[:2]], axis=0)
    W = np.concatenate([uniq_w, uniq_w[:2]])
    # one period of knots: each breakpoint twice; P_0 (corner at the seam) goes with the
    # function on knots {-h, 0, 0, h}, so one seam copy is stored before U[p].
    h = 1.0 / n_arcs
    breaks = np.arange(n_arcs + 2) * h  # 0 .. 1 + h
    knots = np.concatenate([[-h], np.repeat(breaks, 2)])
    knots = knots[: m + 2 + 2 + 1]
    knots = validate_knot_vector(knots, 2, n_control=m + 2, periodic=True, name="periodic circle knots")
    return P, W, knots


def _curve_from_unit(arc: _UnitArc, at: _Placement, periodic: bool = False,
                     n_arcs: int | None = None) -> NURBS:
    """The curve of ``arc`` placed by ``at``; ``periodic``: a closed ``arc`` of ``n_arcs``
    segments in aortaiga's periodic representation."""
    pts2, wts, knots = arc
    if periodic:
        pts2, wts, knots = _wrap_closed(pts2, wts, n_arcs)
    center, e1, e2, sx, sy = at
    P = center[None, :] + sx * pts2[:, :1] * e1[None, :] + sy * pts2[:, 1:2] * e2[None, :]
    return NURBS((knots,), P, (2,), weights=wts, periodic=(bool(periodic),), rational=True)


def circular_arc(
    radius: float,
    start_angle: float,
    end_angle: float,
    center: Float[ArrayLike, " 3"] = (0.0, 0.0, 0.0),
    normal: Float[ArrayLike, " 3"] = (0.0, 0.0, 1.0),
    x_axis: Float[ArrayLike, " 3"] | None = None,
    n_arcs: int | None = None,
) -> NURBS:
    """Exact circular arc (P&T A7.1), rational quadratic, open clamped knots on ``[0, 1]``.

    Args:
        radius: ``r > 0``.
        start_angle, end_angle: radians, measured counter-clockwise about ``normal`` from
            ``x_axis`` (see :func:`orthonormal_frame`); ``|end - start| <= 2 pi``.
        center, normal, x_axis: 3-vectors.
        n_arcs: number of rational quadratic segments (default: fewest with sweep <= 90°).

    Returns:
        Curve with ``2 n_arcs + 1`` control points, shape ``(2 n_arcs + 1, 3)``.
    """
    r = _positive(radius, "radius")
    c = _vec3(center, "center")
    e1, e2, _ = orthonormal_frame(normal, x_axis)
    arc = _unit_arc(float(start_angle), float(end_angle) - float(start_angle), n_arcs)
    return _curve_from_unit(arc, _Placement(c, e1, e2, r, r))


def circle(
    radius: float,
    center: Float[ArrayLike, " 3"] = (0.0, 0.0, 0.0),
    normal: Float[ArrayLike, " 3"] = (0.0, 0.0, 1.0),
    x_axis: Float[ArrayLike, " 3"] | None = None,
    periodic: bool = False,
    n_arcs: int = 4,
) -> NURBS:
    """Exact full circle, rational quadratic (the 9-point circle for ``n_arcs = 4``).

    Args:
        radius: ``r > 0``.
        center, normal, x_axis: 3-vectors; the circle starts at ``center + r e1`` and runs
            counter-clockwise about ``normal``.
        periodic: aortaiga periodic representation (wrapped net of ``2 n_arcs + 2`` points)
            instead of the open one (``2 n_arcs + 1`` points, first == last).
        n_arcs: segments, ``>= 3``.
    """
    r = _positive(radius, "radius")
    if int(n_arcs) < 3:
        raise InputError(f"a full circle needs n_arcs >= 3 rational quadratic segments, got {n_arcs}")
    return ellipse(r, r, center, normal, x_axis, periodic, n_arcs)


def ellipse(
    semi_axis_1: float,
    semi_axis_2: float,
    center: Float[ArrayLike, " 3"] = (0.0, 0.0, 0.0),
    normal: Float[ArrayLike, " 3"] = (0.0, 0.0, 1.0),
    x_axis: Float[ArrayLike, " 3"] | None = None,
    periodic: bool = False,
    n_arcs: int = 4,
) -> NURBS:
    """Exact full ellipse ``c + a cos(t) e1 + b sin(t) e2`` (an affine image of the circle;
    rational curves are affinely invariant, so it is exact).

    Args:
        semi_axis_1: ``a > 0`` along ``e1`` (``x_axis`` made orthogonal to ``normal``).
        semi_axis_2: ``b > 0`` along ``e2 = n x e1``.
        Others as in :func:`circle`.
    """
    a = _positive(semi_axis_1, "semi_axis_1")
    b = _positive(semi_axis_2, "semi_axis_2")
    c = _vec3(center, "center")
    e1, e2, _ = orthonormal_frame(normal, x_axis)
    if int(n_arcs) < 3:
        raise InputError(f"a closed ellipse needs n_arcs >= 3 segments, got {n_arcs}")
    arc = _unit_arc(0.0, 2 * np.pi, int(n_arcs))
    arc.points[-1] = arc.points[0]  # close exactly (cos(2 pi) is not exactly 1 in floating point)
    return _curve_from_unit(arc, _Placement(c, e1, e2, a, b), periodic, int(n_arcs))


def cylinder(
    radius: float,
    length: float,
    base_center: Float[ArrayLike, " 3"] = (0.0, 0.0, 0.0),
    axis: Float[ArrayLike, " 3"] = (0.0, 0.0, 1.0),
    x_axis: Float[ArrayLike, " 3"] | None = None,
    periodic: bool = False,
    n_arcs: int = 4,
) -> NURBS:
    """Exact tube around a straight axis (circular cylinder) as a rational surface.

    ``S(u, v) = base_center + r (cos θ(u) e1 + sin θ(u) e2) + v L a``, u around (rational
    quadratic circle, open or periodic), v along (degree 1, knots ``{0,0,1,1}``), outward
    normal. Control points shape ``(n_u, 2, 3)``.
    """
    r = _positive(radius, "radius")
    L = _positive(length, "length")
    c = _vec3(base_center, "base_center")
    e1, e2, a = orthonormal_frame(axis, x_axis)
    ring = circle(r, c, a, e1, periodic=periodic, n_arcs=n_arcs)
    P0 = np.asarray(ring.control_points)
    P = np.stack([P0, P0 + L * a[None, :]], axis=1)
    W = np.repeat(np.asarray(ring.weights)[:, None], 2, axis=1)
    return NURBS((ring.knots[0], np.array([0.0, 0.0, 1.0, 1.0])), P, (2, 1), weights=W,
                 periodic=(bool(periodic), False), rational=True)


def _segments_around_and_along(n_arcs) -> tuple[int, int | None]:
    """``n_arcs`` of :func:`torus_sector` as ``(around, along)`` (``along`` may be ``None``)."""
    if not isinstance(n_arcs, (tuple, list)):
        return n_arcs, None
    if len(n_arcs) != 2:
        raise InputError(f"n_arcs must be an int or a pair (around, along), got {n_arcs!r}")
    return n_arcs[0], n_arcs[1]


def torus_sector(
    major_radius: float,
    minor_radius: float,
    sweep: float,
    center: Float[ArrayLike, " 3"] = (0.0, 0.0, 0.0),
    normal: Float[ArrayLike, " 3"] = (0.0, 0.0, 1.0),
    x_axis: Float[ArrayLike, " 3"] | None = None,
    periodic: bool = False,
    n_arcs: int | tuple[int, int | None] = 4,
) -> NURBS:
    """Exact tube around a circular-arc axis (torus sector) as a rational biquadratic surface.

    The axis is the arc ``A(φ) = center + R (cos φ e1 + sin φ e2)``, ``φ ∈ [0, sweep]``
    (``e1, e2, n`` from :func:`orthonormal_frame`). The surface is
    ``S(u, v) = A(φ) + r (cos θ ρ(φ) - sin θ n)`` with ``ρ = cos φ e1 + sin φ e2``: u around the
    tube (θ, counter-clockwise about the axis tangent), v along the axis (φ), outward normal.
    Built as a surface of revolution (P&T A8.1): ``P_ij = center + x_i A_j + z_i n``,
    ``w_ij = w_i v_j`` for the section's (radial, axial) control points ``(x_i, z_i)`` and the
    unit arc's control points ``A_j`` (exact because the construction is a tensor product of
    two exact rational curves).

    Args:
        major_radius: ``R > 0`` (radius of the axis arc).
        minor_radius: ``r > 0`` (tube radius).
        sweep: ``0 < sweep <= 2 pi`` radians (counter-clockwise about ``normal``; flip
            ``normal`` to turn the other way).
        periodic: periodic representation of the u (around) direction.
        n_arcs: segments around the tube, or ``(around, along)`` with the segments along the
            axis too (``along`` ``None``, the default: the fewest, one per <= 90°).

    Returns:
        Surface with control points shape ``(n_u, n_v, 3)``.
    """
    R = _positive(major_radius, "major_radius")
    r = _positive(minor_radius, "minor_radius")
    sweep = _positive(sweep, "sweep")
    c = _vec3(center, "center")
    e1, e2, n = orthonormal_frame(normal, x_axis)
    n_arcs, n_arcs_axis = _segments_around_and_along(n_arcs)
    section = ellipse(1.0, 1.0, (0, 0, 0), (0, 1, 0), (1, 0, 0), periodic=periodic, n_arcs=n_arcs)
    # section in the (radial, axial) plane: x = R + r cos θ, z = -r sin θ (frame (x, -z))
    Q = np.asarray(section.control_points)
    xs = R + r * Q[:, 0]
    zs = r * Q[:, 2]  # the section's frame is e1 = (1,0,0), e2 = (0,1,0) x e1 = (0,0,-1)
    wq = np.asarray(section.weights)
    pts, wa, kv = _unit_arc(0.0, float(sweep), n_arcs_axis)
    A = pts[:, :1] * e1[None, :] + pts[:, 1:2] * e2[None, :]  # (n_v, 3), unit arc net
    P = c[None, None, :] + xs[:, None, None] * A[None, :, :] + zs[:, None, None] * n[None, None, :]
    W = wq[:, None] * wa[None, :]
    return NURBS((section.knots[0], kv), P, (2, 2), weights=W, periodic=(bool(periodic), False), rational=True)


def cylindrical_shell(
    radius: float,
    length: float,
    half_angle: float,
    center: Float[ArrayLike, " 3"] = (0.0, 0.0, 0.0),
    axis: Float[ArrayLike, " 3"] = (1.0, 0.0, 0.0),
    up: Float[ArrayLike, " 3"] = (0.0, 0.0, 1.0),
) -> NURBS:
    """Exact open cylindrical shell patch (e.g. the Scordelis–Lo roof).

    ``S(u, v) = center + v L a + R (sin φ(u) s + cos φ(u) up)`` with ``φ`` from ``+half_angle``
    to ``-half_angle`` (u, rational quadratic, one segment per <= 90°), ``v ∈ [0, 1]`` along the
    axis ``a`` (degree 1), ``s = up x a``. The crown line (φ = 0) is at height ``R`` above the
    axis; ``dS/du x dS/dv`` points outward (away from the axis).

    Args:
        radius: ``R > 0``; length: ``L > 0``; half_angle: radians, ``0 < half_angle <= pi``.
        center: a point on the axis at ``v = 0``; axis, up: 3-vectors (``up`` is made
            orthogonal to ``axis``).

    Returns:
        Surface with control points shape ``(2 k + 1, 2, 3)``.
    """
    R = _positive(radius, "radius")
    L = _positive(length, "length")
    th = _positive(half_angle, "half_angle")
    if th > np.pi:
        raise InputError(f"half_angle must be at most pi, got {half_angle!r}")
    c = _vec3(center, "center")
    up_, side_neg, a = orthonormal_frame(axis, up)  # e1 = up, e2 = a x up = -(up x a)
    side = -side_neg  # s = up x a
    # φ runs from +half_angle down to -half_angle so that dS/du x dS/dv points outward;
    # _unit_arc gives (cos φ, sin φ), mapped to (up, side).
    pts, wts, kv = _unit_arc(th, -2 * th, None)
    ring = c[None, :] + R * (pts[:, :1] * up_[None, :] + pts[:, 1:2] * side[None, :])
    P = np.stack([ring, ring + L * a[None, :]], axis=1)
    W = np.repeat(wts[:, None], 2, axis=1)
    S = NURBS((kv, np.array([0.0, 0.0, 1.0, 1.0])), P, (2, 1), weights=W, rational=True)
    return S


def scordelis_lo_roof(radius: float = 25.0, length: float = 50.0, half_angle_deg: float = 40.0) -> NURBS:
    """The Scordelis–Lo roof geometry (R = 25, L = 50, half-angle 40°; axis along +x from the
    origin, crown at z = R): a :func:`cylindrical_shell`."""
    return cylindrical_shell(radius, length, np.deg2rad(half_angle_deg))
