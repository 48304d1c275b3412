"""Lofting closed cross-section curves into one tensor-product surface (thesis section 4.2.2).

Steps (:func:`loft`):

1. **Compatible and aligned sections.** Every section becomes a closed B-spline of the same
   degree on the same uniform periodic knot vector with ``n_u`` distinct control points.
   ``align="angle"`` (default, the reference's method): each section is resampled at ``n_u``
   points of equal polar angle about its centroid, starting from a reference direction carried
   from section to section by the rotation that takes one section normal to the next (a discrete
   rotation-minimising frame, so the start line does not twist), and interpolated there
   (uniform parameters, the reference's ``t_i = i - 3``). ``align="shift"``: the sections must
   already be compatible; each net is cyclically shifted by the whole number of spans that best
   puts its start nearest to the carried reference direction (exact, no resampling; residual
   misalignment at most half a span, and it does not accumulate). ``align="none"``: compatible sections are used as given.
2. **Checks** (on the host): all sections wound the same way about the vessel direction
   (otherwise ``FittingError``: the surface would fold), and consecutive sections do not cross:
   every sample of section ``i + 1`` lies strictly ahead of the plane of section ``i`` and every
   sample of section ``i`` strictly behind the plane of section ``i + 1`` (a sufficient
   condition for planar sections not to intersect).
3. **Columns along v.** Column ``j`` of the control nets (``P_{0,j} .. P_{S-1,j}``) is
   interpolated (or, with ``n_control_v``, approximated) by an open clamped B-spline of degree
   ``degree_v``; all columns share one parametrization (chord lengths averaged over the
   columns, The NURBS Book section 9.2.5) and one knot vector.

The result is a :class:`aortaiga.splines.NURBS` surface, periodic in ``u`` (first index) and
open in ``v``: control net ``(n_u + p_u, n_v, 3)`` in mm. It passes through every (aligned)
section curve at ``v = v_i`` when interpolating.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax.numpy as jnp
import numpy as np

from ..errors import FittingError, ShapeError
from ..splines.basis import design_matrix
from ..splines.spline import NURBS
from ._common import CurveFit
from .closed import interpolate_closed
from .open import approximate_open, interpolate_open

__all__ = ["loft", "ALIGNMENTS"]

ALIGNMENTS = ("angle", "shift", "none")


def _sections(curves) -> list[tuple[np.ndarray, np.ndarray, int]]:
    """``(knots, distinct control points, degree)`` of every closed section."""
    if isinstance(curves, CurveFit):
        if not curves.periodic or len(curves.batch_shape) != 1:
            raise ShapeError("loft needs a batch of closed fits with one batch axis (sections)")
        curves = curves.curves()
    out = []
    for i, c in enumerate(curves):
        if not isinstance(c, NURBS) or c.pdim != 1:
            raise ShapeError(f"loft: section {i} is not a NURBS curve")
        if not c.periodic[0]:
            raise FittingError(f"loft: section {i} is not a closed (periodic) curve")
        if c.rational:
            raise FittingError(f"loft: section {i} is rational; loft takes B-spline sections")
        if c.dim != 3:
            raise ShapeError(f"loft: section {i} has {c.dim} coordinates; sections must be 3-D")
        p = c.degrees[0]
        cp = np.asarray(c.control_points)
        out.append((np.asarray(c.knots[0]), cp[: cp.shape[0] - p], p))
    if len(out) < 2:
        raise FittingError(f"loft needs at least 2 sections, got {len(out)}")
    return out


def _eval(knots, p, P, t):
    return np.asarray(design_matrix(knots, p, t, periodic=True) @ P)


def _samples(sec, k_per_span: int = 8) -> np.ndarray:
    knots, P, p = sec
    n = P.shape[0]
    lo, hi = float(knots[p]), float(knots[n + p])
    t = np.linspace(lo, hi, k_per_span * n, endpoint=False)
    return _eval(knots, p, P, t)


def _newell_normal(pts: np.ndarray) -> np.ndarray:
    """Area vector of a closed polygon (Newell's method); its direction is the winding normal."""
    nxt = np.roll(pts, -1, axis=0)
    return 0.5 * np.sum(np.cross(pts, nxt), axis=0)


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The rotation taking unit vector ``a`` to unit vector ``b`` about ``a x b`` (Rodrigues)."""
    v = np.cross(a, b)
    c = float(np.dot(a, b))
    s2 = float(np.dot(v, v))
    if s2 < 1e-30:
        return np.eye(3)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx * ((1 - c) / s2)


def _angle_resample(sec, centre, normal, e1, n_u: int, what: str) -> np.ndarray:
    """``n_u`` points of the section at polar angles ``2 pi k / n_u`` about ``centre`` in the
    frame ``(e1, normal x e1)``."""
    knots, P, p = sec
    n = P.shape[0]
    lo, hi = float(knots[p]), float(knots[n + p])
    e2 = np.cross(normal, e1)
    K = 32 * max(n, n_u)
    t = np.linspace(lo, hi, K + 1)
    C = _eval(knots, p, P, t) - centre
    ang = np.unwrap(np.arctan2(C @ e2, C @ e1))
    if not np.all(np.diff(ang) > 0):
        raise FittingError(
            f"{what}: the section is not star-shaped about its centroid (its polar angle is not "
            "monotone), so points cannot be aligned by angle; use align='shift' with compatible "
            "sections"
        )
    # the sampled angle starts at ang[0]; target angles 0, 2pi/n_u, ... measured from e1
    targets = ang[0] + np.mod(-ang[0], 2 * np.pi) + 2 * np.pi * np.arange(n_u) / n_u
    targets = np.where(targets >= ang[0] + 2 * np.pi, targets - 2 * np.pi, targets)
    tk = np.interp(targets, ang, t)
    for _ in range(4):  # Newton refinement of angle(C(t)) = target
        B = design_matrix(knots, p, tk, n_derivs=1, periodic=True)
        c = np.asarray(B[0] @ P) - centre
        d = np.asarray(B[1] @ P)
        x, y = c @ e1, c @ e2
        dx, dy = d @ e1, d @ e2
        cur = np.arctan2(y, x)
        err = np.angle(np.exp(1j * (cur - targets)))
        tk = tk - err / ((x * dy - y * dx) / (x * x + y * y))
    return _eval(knots, p, P, tk)


def _v_parameters(nets: np.ndarray, parametrization: str) -> np.ndarray:
    """Column parameters averaged over the ``n_u`` columns (The NURBS Book section 9.2.5,
    A9.3): ``nets (S, n_u, 3) -> (S,)`` on ``[0, 1]``."""
    S = nets.shape[0]
    if parametrization == "uniform":
        return np.linspace(0.0, 1.0, S)
    d = np.linalg.norm(np.diff(nets, axis=0), axis=-1)  # (S - 1, n_u)
    if parametrization == "centripetal":
        d = np.sqrt(d)
    total = d.sum(axis=0)
    cols = np.concatenate([np.zeros((1, d.shape[1])), np.cumsum(d, axis=0)], axis=0) / total
    v = cols.mean(axis=1)
    v[0], v[-1] = 0.0, 1.0
    return v


def loft(curves: Sequence[NURBS] | CurveFit, degree_v: int = 3, *, n_control_v: int | None = None,
         n_control_u: int | None = None, align: str = "angle", v_parametrization: str = "chord",
         smoothing_v: float | None = None) -> NURBS:
    """Loft closed 3-D section curves (ordered along the vessel) into one NURBS surface.

    Args:
        curves: ``S >= 2`` closed (periodic) non-rational NURBS curves in mm (LPS), ordered
            along the vessel, or a batched closed :class:`~aortaiga.fitting.CurveFit`.
        degree_v: degree along the vessel (lowered to ``S - 1`` if there are too few sections).
        n_control_v: ``None`` interpolates the control-point columns (``n_v = S``); an int
            ``n_v < S`` approximates them (clamped least squares with the ends fixed).
        n_control_u: distinct control points around (``align="angle"``); default: the most
            any section has. Ignored for ``"shift"``/``"none"``.
        align: ``"angle"``, ``"shift"`` or ``"none"`` (module docstring).
        v_parametrization: ``"uniform"``, ``"chord"`` or ``"centripetal"`` (averaged over the
            columns).
        smoothing_v: bending-energy weight of the v approximation (only with ``n_control_v``).

    Returns:
        NURBS surface: ``knots = (U periodic, V clamped)``, ``degrees = (p_u, p_v)``,
        ``periodic = (True, False)``, control net ``(n_u + p_u, n_v, 3)``. Write it with the
        ``aortaiga.nurbs`` writer of :mod:`aortaiga.splines`.

    Raises:
        FittingError: fewer than 2 sections, sections of different orientation, crossing
            sections, incompatible sections with ``align="shift"/"none"``, a section that is not
            star-shaped about its centroid with ``align="angle"``.
    """
    if align not in ALIGNMENTS:
        raise FittingError(f"align must be one of {ALIGNMENTS}, got {align!r}")
    secs = _sections(curves)
    S = len(secs)
    samples = [_samples(s) for s in secs]
    centres = np.stack([s.mean(axis=0) for s in samples])
    normals = np.stack([_newell_normal(s - c) for s, c in zip(samples, centres)])
    areas = np.linalg.norm(normals, axis=-1)
    if np.any(areas <= 1e-12 * np.max(areas)):
        raise FittingError(f"loft: section {int(np.argmin(areas))} encloses no area")
    normals = normals / areas[:, None]
    # vessel direction at every section (forward/backward differences of the centroids)
    direc = np.gradient(centres, axis=0)
    dn = np.linalg.norm(direc, axis=-1)
    if np.any(dn <= 0):
        raise FittingError("loft: two consecutive sections have the same centroid")
    side = np.einsum("ij,ij->i", normals, direc / dn[:, None])
    if np.any(np.abs(side) < 1e-6):
        i = int(np.argmin(np.abs(side)))
        raise FittingError(f"loft: section {i} lies along the vessel direction, not across it")
    if not (np.all(side > 0) or np.all(side < 0)):
        wrong = np.flatnonzero(np.sign(side) != np.sign(np.median(side)))
        raise FittingError(
            f"loft: sections {wrong.tolist()} are wound the other way round the vessel than the "
            "rest (different orientation); reverse their point order so every section has the "
            "same orientation"
        )
    sgn = float(np.sign(side[0]))
    ahead = normals * sgn  # unit normals pointing along the vessel
    for i in range(S - 1):
        a = (samples[i + 1] - centres[i]) @ ahead[i]
        b = (samples[i] - centres[i + 1]) @ ahead[i + 1]
        if np.min(a) <= 0 or np.max(b) >= 0:
            raise FittingError(
                f"loft: sections {i} and {i + 1} cross or touch (or are out of order along the "
                "vessel); sections must be ordered and must not intersect"
            )

    # reference directions: section 0's first point, carried along by the rotations taking one
    # section normal to the next (discrete rotation-minimising frame: no twist)
    frames = []
    e1 = samples[0][0] - centres[0]
    for i in range(S):
        if i:
            e1 = _rotation_between(normals[i - 1], normals[i]) @ e1
        e1 = e1 - (e1 @ normals[i]) * normals[i]
        e1 = e1 / np.linalg.norm(e1)
        frames.append(e1)

    if align == "angle":
        p_u = max(s[2] for s in secs)
        n_u = int(n_control_u) if n_control_u is not None else max(s[1].shape[0] for s in secs)
        if n_u < p_u + 1:
            raise FittingError(f"loft: n_control_u={n_u} is too small for degree {p_u}")
        pts = [_angle_resample(sec, centres[i], normals[i], frames[i], n_u, f"loft (section {i})")
               for i, sec in enumerate(secs)]
        fit = interpolate_closed(np.stack(pts), p_u, "uniform", repeated_first=False)
        U = np.asarray(fit.knots[0])
        nets = np.asarray(fit.control_points)[:, :n_u]
    else:
        knots0, P0, p_u = secs[0]
        for i, (k, P, p) in enumerate(secs):
            if p != p_u or k.shape != knots0.shape or not np.allclose(k, knots0, rtol=0, atol=1e-12 * max(1.0, np.abs(knots0).max())):
                raise FittingError(
                    f"loft: section {i} has another degree or knot vector than section 0; use "
                    "align='angle' (refits all sections on a common knot vector)"
                )
        U = knots0
        nets = np.stack([s[1] for s in secs])
        n_u = nets.shape[1]
        if align == "shift":
            uniform = np.allclose(np.diff(U), np.diff(U)[0], rtol=1e-12, atol=0)
            if not uniform:
                raise FittingError("loft: align='shift' needs uniform periodic knots")
            # start each section at the span boundary whose curve point lies nearest (in polar
            # angle) to the section's reference direction; a shift by whole spans of uniform
            # periodic knots changes the parametrization, not the curve.
            lo, T = float(U[p_u]), float(U[n_u + p_u] - U[p_u])
            t_k = lo + T * np.arange(n_u) / n_u
            for i in range(S):
                c = _eval(U, p_u, nets[i], t_k) - centres[i]
                e2 = np.cross(normals[i], frames[i])
                ang = np.arctan2(c @ e2, c @ frames[i])
                nets[i] = np.roll(nets[i], -int(np.argmin(np.abs(ang))), axis=0)
    # columns along v
    p_v = min(int(degree_v), S - 1)
    if p_v < 1:
        raise FittingError("loft: degree_v must be >= 1")
    v = _v_parameters(nets, v_parametrization)
    cols = jnp.asarray(nets.reshape(S, n_u * 3))  # every column coordinate is one 'dimension'
    if n_control_v is None:
        col_fit = interpolate_open(cols, p_v, parameters=v)
    else:
        col_fit = approximate_open(cols, int(n_control_v), p_v, parameters=v,
                                   smoothing=smoothing_v)
    n_v = col_fit.control_points.shape[0]
    Q = np.asarray(col_fit.control_points).reshape(n_v, n_u, 3).transpose(1, 0, 2)  # (n_u, n_v, 3)
    p_u = int(len(U) - n_u - 1) // 2
    Q = np.concatenate([Q, Q[:p_u]], axis=0)
    return NURBS((jnp.asarray(U), col_fit.knots), Q, (p_u, p_v), periodic=(True, False))
