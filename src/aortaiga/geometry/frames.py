"""Rotation-minimizing frames along a space curve (double reflection, Wang et al. 2008).

A frame at a curve point is an orthonormal, right-handed triple ``(e1, e2, t)``: ``t`` the unit
tangent, ``e1`` the *reference normal* (polar angle 0 of a cross-section) and ``e2 = t x e1``
(polar angle 90 degrees). It is stored as a ``(3, 3)`` rotation matrix whose **columns** are
``e1, e2, t``, so that ``frame @ (rho cos(theta), rho sin(theta), 0) + centre`` is the LPS point
at polar angle ``theta`` and distance ``rho`` (mm) in the cross-section plane. Polar angles grow
counter-clockwise seen looking along ``-t`` (right-hand rule about ``t``).

A rotation-minimizing frame (RMF) has no angular velocity about the tangent, so the angular
reference does not twist along the vessel: point ``k`` of every section sits at the same polar
angle "without rotation" with respect to its neighbours. The double-reflection method computes it
with global error ``O(h^4)`` in the sampling step ``h``:

    W. Wang, B. Juttler, D. Zheng, Y. Liu, "Computation of rotation minimizing frames",
    ACM Trans. Graph. 27(1), 2008, Article 2 (Algorithm 1).
"""

from __future__ import annotations

import numpy as np
from jaxtyping import ArrayLike, Float

from ..errors import GeometryError

__all__ = [
    "double_reflection_frames",
    "parallel_transport_frames",
    "default_reference_normal",
    "frame_twist",
]

#: LPS directions tried, in order, for the root's reference normal: anterior (-y), then left (+x),
#: then superior (+z). The first one far enough from the tangent is projected onto the normal plane.
_REFERENCE_CANDIDATES = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def _unit(v: np.ndarray, what: str) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    if np.any(~np.isfinite(n)) or np.any(n < 1e-12):
        raise GeometryError(f"{what} has a zero-length or non-finite vector; the curve is degenerate")
    return v / n


def default_reference_normal(
    tangent: Float[ArrayLike, " 3"], reference: Float[ArrayLike, " 3"] | None = None
) -> Float[np.ndarray, " 3"]:
    """The root's reference normal ``e1`` (unit, perpendicular to ``tangent``), shape ``(3,)``.

    Args:
        tangent: unit tangent at the root, shape ``(3,)`` (LPS).
        reference: a direction (LPS, shape ``(3,)``) projected onto the plane normal to the
            tangent; by default patient anterior ``(0, -1, 0)``, or left ``(1, 0, 0)`` when the
            tangent is within ~25 degrees of anterior-posterior.

    Raises:
        GeometryError: ``reference`` is (nearly) parallel to the tangent.
    """
    t = _unit(np.asarray(tangent, dtype=np.float64), "tangent")
    if reference is not None:
        r = np.asarray(reference, dtype=np.float64)
        if r.shape != (3,) or not np.all(np.isfinite(r)):
            raise GeometryError(f"reference direction must be a finite 3-vector, got {r!r}")
        r = r - np.dot(r, t) * t
        if np.linalg.norm(r) < 1e-6 * max(1.0, np.linalg.norm(reference)):
            raise GeometryError(
                "the reference direction is parallel to the centerline tangent at the root; "
                "choose a direction across the vessel"
            )
        return r / np.linalg.norm(r)
    for cand in _REFERENCE_CANDIDATES:
        r = cand - np.dot(cand, t) * t
        if np.linalg.norm(r) > 0.42:  # sin(25 deg): projection well conditioned
            return r / np.linalg.norm(r)
    raise AssertionError("unreachable: three orthogonal candidates cannot all be parallel to t")


def double_reflection_frames(
    points: Float[ArrayLike, "M 3"],
    tangents: Float[ArrayLike, "M 3"],
    reference: Float[ArrayLike, " 3"] | None = None,
) -> Float[np.ndarray, "M 3 3"]:
    """Rotation-minimizing frames at curve samples by the double-reflection method.

    Args:
        points: curve samples in order, LPS mm, shape ``(M, 3)``, ``M >= 1``. Accuracy is
            ``O(h^4)`` in the spacing ``h`` of the samples; sample finely (~1 mm) and pick out
            the stations you need.
        tangents: tangents at the samples (normalized here), shape ``(M, 3)``.
        reference: reference direction at the first sample (see
            :func:`default_reference_normal`), or ``None`` for the default.

    Returns:
        Frames, shape ``(M, 3, 3)``, columns ``(e1, e2, t)`` (see module docstring).

    Raises:
        GeometryError: mismatched shapes, repeated points, zero tangents.
    """
    x = np.asarray(points, dtype=np.float64)
    t = np.asarray(tangents, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3 or t.shape != x.shape or x.shape[0] < 1:
        raise GeometryError(
            f"points and tangents must both have shape (M, 3), got {x.shape} and {t.shape}"
        )
    t = _unit(t, "tangents")
    m = x.shape[0]
    r = np.empty_like(x)
    r[0] = default_reference_normal(t[0], reference)
    v1_all = np.diff(x, axis=0)
    c1_all = np.einsum("ij,ij->i", v1_all, v1_all)
    if m > 1 and np.min(c1_all) < 1e-24:
        raise GeometryError("consecutive curve samples coincide; cannot build frames")
    for i in range(m - 1):
        v1 = v1_all[i]
        c1 = c1_all[i]
        # Reflection R1 in the plane bisecting x_i, x_{i+1}: maps t_i, r_i to tL, rL.
        rl = r[i] - (2.0 / c1) * np.dot(v1, r[i]) * v1
        tl = t[i] - (2.0 / c1) * np.dot(v1, t[i]) * v1
        # Reflection R2 maps tL onto t_{i+1}; skip when they already coincide.
        v2 = t[i + 1] - tl
        c2 = np.dot(v2, v2)
        ri = rl - (2.0 / c2) * np.dot(v2, rl) * v2 if c2 > 1e-30 else rl
        # Re-orthogonalize against round-off drift over many steps.
        ri = ri - np.dot(ri, t[i + 1]) * t[i + 1]
        r[i + 1] = ri / np.linalg.norm(ri)
    e2 = np.cross(t, r)
    return np.stack([r, e2, t], axis=-1)


def parallel_transport_frames(
    points: Float[ArrayLike, "M 3"],
    tangents: Float[ArrayLike, "M 3"],
    reference: Float[ArrayLike, " 3"] | None = None,
) -> Float[np.ndarray, "M 3 3"]:
    """Frames by discrete parallel transport (Bishop 1975; rotate ``e1`` by the minimal rotation
    taking ``t_i`` to ``t_{i+1}``). Only first-order accurate in the sample spacing; kept as an
    independent reference for :func:`double_reflection_frames` in tests and benchmarks.

    Shapes and conventions as :func:`double_reflection_frames`.
    """
    x = np.asarray(points, dtype=np.float64)
    t = _unit(np.asarray(tangents, dtype=np.float64), "tangents")
    if x.shape != t.shape or x.ndim != 2 or x.shape[1] != 3:
        raise GeometryError(
            f"points and tangents must both have shape (M, 3), got {x.shape} and {t.shape}"
        )
    r = np.empty_like(t)
    r[0] = default_reference_normal(t[0], reference)
    for i in range(t.shape[0] - 1):
        a, b = t[i], t[i + 1]
        axis = np.cross(a, b)
        s = np.linalg.norm(axis)
        c = np.clip(np.dot(a, b), -1.0, 1.0)
        v = r[i]
        if s > 1e-15:
            k = axis / s
            ang = np.arctan2(s, c)
            # Rodrigues' rotation of r_i about k by the angle between t_i and t_{i+1}.
            v = v * np.cos(ang) + np.cross(k, v) * np.sin(ang) + k * np.dot(k, v) * (1 - np.cos(ang))
        v = v - np.dot(v, b) * b
        r[i + 1] = v / np.linalg.norm(v)
    return np.stack([r, np.cross(t, r), t], axis=-1)


def frame_twist(frames: Float[ArrayLike, "M 3 3"]) -> Float[np.ndarray, " M_minus_1"]:

    """Signed rotation (radians) of ``e1`` about the tangent between consecutive frames, after
    removing the part forced by the tangent's turn (minimal rotation); shape ``(M - 1,)``.

    Zero (to the method's accuracy) for a rotation-minimizing frame: summing it gives the total
    twist of a frame field along the curve.
    """
    f = np.asarray(frames, dtype=np.float64)
    out = np.empty(f.shape[0] - 1)
    for i in range(f.shape[0] - 1):
        a, b = f[i, :, 2], f[i + 1, :, 2]
        axis = np.cross(a, b)
        s = np.linalg.norm(axis)
        c = np.clip(np.dot(a, b), -1.0, 1.0)
        v = f[i, :, 0]
        if s > 1e-15:
            k = axis / s
            ang = np.arctan2(s, c)
            v = v * np.cos(ang) + np.cross(k, v) * np.sin(ang) + k * np.dot(k, v) * (1 - np.cos(ang))
        e1, e2 = f[i + 1, :, 0], f[i + 1, :, 1]
        out[i] = np.arctan2(np.dot(v, e2), np.dot(v, e1))
    return out
