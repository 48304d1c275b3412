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
2. **Checks** (on the host for concrete sections; under JAX tracing with ``equinox.error_if``
   or, with ``LoftOptions(traced_checks=False)``, not at all - see :func:`loft`): all sections wound the
   same way about the vessel direction
   (otherwise ``FittingError``: the surface would fold), and consecutive sections do not cross:
   every sample of section ``i + 1`` lies strictly ahead of the plane of section ``i`` and every
   sample of section ``i`` strictly behind the plane of section ``i + 1`` (a sufficient
   condition for planar sections not to intersect).
3. **Columns along v.** Column ``j`` of the control nets (``P_{0,j} .. P_{S-1,j}``) is
   interpolated (or, with ``n_control_v``, approximated) by an open clamped B-spline of degree
   ``degree_v``; all columns share one parametrization (chord lengths averaged over the
   columns, The NURBS Book section 9.2.5) and one knot vector.

**Differentiability.** Concrete sections run the NumPy code path (bit-for-bit the results
of the host-only implementation); traced sections (``jax.grad``/``jax.jit``) run the same
code with ``jax.numpy``, vmapped over the sections, with the discrete decisions on
stop-gradient values, so gradients of a loss of the surface reach the section control points
and, through :func:`~aortaiga.fitting.interpolate_closed`, the data points.

The result is a :class:`aortaiga.splines.NURBS` surface, periodic in ``u`` (first index) and
open in ``v``: control net ``(n_u + p_u, n_v, 3)`` in mm. It passes through every (aligned)
section curve at ``v = v_i`` when interpolating.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._config import device_array
from ..errors import FittingError, ShapeError
from ..splines.basis import design_matrix
from ..splines.host import design_matrix_host
from ..splines.spline import NURBS
from ._common import CurveFit, FitOptions, OpenFitOptions, fit_options, is_concrete
from .closed import interpolate_closed
from .open import approximate_open, interpolate_open

__all__ = ["loft", "LoftOptions", "ALIGNMENTS"]

ALIGNMENTS = ("angle", "shift", "none")


def _sections(curves) -> list[tuple[jax.Array | np.ndarray, jax.Array | np.ndarray, int]]:
    """``(knots, distinct control points, degree)`` of every closed section: NumPy arrays for
    concrete inputs, JAX arrays (tracers) under ``jit``/``grad``."""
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
        knots, cp = c.knots[0], c.control_points
        if is_concrete(knots, cp):
            knots, cp = np.asarray(knots), np.asarray(cp)
        out.append((knots, cp[: cp.shape[0] - p], p))
    if len(out) < 2:
        raise FittingError(f"loft needs at least 2 sections, got {len(out)}")
    return out


def _eval(knots, p, P, t, xp=np):
    if xp is np:  # host checks in NumPy: no JIT compile per section shape (aortaiga.splines.host)
        return design_matrix_host(knots, p, t, periodic=True) @ np.asarray(P)
    return design_matrix(knots, p, t, periodic=True) @ P


def _samples(sec, xp=np, k_per_span: int = 8):
    knots, P, p = sec
    n = P.shape[0]
    t = xp.linspace(knots[p], knots[n + p], k_per_span * n, endpoint=False)
    return _eval(knots, p, P, t, xp)


def _newell_normal(pts, xp=np):
    """Area vector of a closed polygon (Newell's method); its direction is the winding normal."""
    nxt = xp.roll(pts, -1, axis=0)
    return 0.5 * xp.sum(xp.cross(pts, nxt), axis=0)


def _rotation_between(a, b, xp=np):
    """The rotation taking unit vector ``a`` to unit vector ``b`` about ``a x b`` (Rodrigues)."""
    v = xp.cross(a, b)
    c = xp.dot(a, b)
    s2 = xp.dot(v, v)
    z = xp.zeros((), dtype=v.dtype)
    vx = xp.stack([xp.stack([z, -v[2], v[1]]), xp.stack([v[2], z, -v[0]]),
                   xp.stack([-v[1], v[0], z])])
    rot = xp.eye(3) + vx + vx @ vx * ((1 - c) / xp.where(s2 < 1e-30, 1.0, s2))
    return xp.where(s2 < 1e-30, xp.eye(3), rot)


def _stop(x, xp):
    return x if xp is np else jax.lax.stop_gradient(x)


def _angle_resample(sec, centre, normal, e1, n_u: int, what: str, xp=np):
    """``n_u`` points ``(n_u, 3)`` of the section at polar angles ``2 pi k / n_u`` about
    ``centre`` in the frame ``(e1, normal x e1)``, and whether its polar angle is monotone
    (star-shaped section; checked here on the host, returned for tracing).

    The parameters ``t_k`` are piecewise-constant decisions plus the solution of
    ``angle(C(t_k)) = target_k``: under tracing the start guess and all Newton steps but the
    last use stop-gradient values, and the last Newton step is differentiated, which gives the
    implicit-function derivative ``dt_k = -d(angle) / (d angle / dt)`` at convergence."""
    knots, P, p = sec
    n = P.shape[0]
    lo, hi = knots[p], knots[n + p]
    e2 = xp.cross(normal, e1)
    K = 32 * max(n, n_u)
    t = xp.linspace(lo, hi, K + 1)
    sg = lambda x: _stop(x, xp)
    C = _eval(knots, p, sg(P), t, xp) - sg(centre)
    ang = xp.unwrap(xp.arctan2(C @ sg(e2), C @ sg(e1)))
    monotone = xp.all(xp.diff(ang) > 0)
    if xp is np and not monotone:
        raise FittingError(_not_star_shaped(what))
    # the sampled angle starts at ang[0]; target angles 0, 2pi/n_u, ... measured from e1
    targets = ang[0] + xp.mod(-ang[0], 2 * np.pi) + 2 * np.pi * xp.arange(n_u) / n_u
    targets = xp.where(targets >= ang[0] + 2 * np.pi, targets - 2 * np.pi, targets)
    tk = xp.interp(targets, ang, sg(t))
    for it in range(4):  # Newton refinement of angle(C(t)) = target
        last = it == 3
        Pi, ci, a1, a2 = (P, centre, e1, e2) if last else (sg(P), sg(centre), sg(e1), sg(e2))
        if xp is np:
            B = design_matrix_host(knots, p, tk, n_derivs=1, periodic=True)
            Pi = np.asarray(Pi)
        else:
            B = design_matrix(knots, p, tk, n_derivs=1, periodic=True)
        c = B[0] @ Pi
        d = B[1] @ Pi
        c = c - ci
        x, y = c @ a1, c @ a2
        dx, dy = d @ a1, d @ a2
        cur = xp.arctan2(y, x)
        err = xp.angle(xp.exp(1j * (cur - targets)))
        tk = tk - err / ((x * dy - y * dx) / (x * x + y * y))
    return _eval(knots, p, P, tk, xp), monotone


def _not_star_shaped(what: str) -> str:
    return (f"{what}: the section is not star-shaped about its centroid (its polar angle is "
            "not monotone), so points cannot be aligned by angle; use align='shift' with "
            "compatible sections")


def _map_sections(fn, secs, xp, *per_section):
    """``fn((knots, P, p), *args_i)`` for every section ``i``: a Python loop returning a list
    on the host (the eager path) and under tracing for sections of different shapes; under
    tracing, when the sections share their shapes, one ``jax.vmap`` returning stacked outputs
    (one copy of ``fn`` in the compiled program instead of ``S``, which compiles several
    times faster; docs/performance.md)."""
    shapes = {(tuple(s[0].shape), tuple(s[1].shape), s[2]) for s in secs}
    if xp is np or len(shapes) > 1:
        return [fn(sec, *(a[i] for a in per_section)) for i, sec in enumerate(secs)]
    p = secs[0][2]
    knots = jnp.stack([jnp.asarray(s[0]) for s in secs])
    nets = jnp.stack([jnp.asarray(s[1]) for s in secs])
    args = [jnp.stack([jnp.asarray(x) for x in a]) for a in per_section]
    return jax.vmap(lambda k, P, *a: fn((k, P, p), *a))(knots, nets, *args)


def _v_parameters(nets, parametrization: str, xp=np):
    """Column parameters averaged over the ``n_u`` columns (The NURBS Book section 9.2.5,
    A9.3): ``nets (S, n_u, 3) -> (S,)`` on ``[0, 1]``."""
    S = nets.shape[0]
    if parametrization == "uniform":
        return xp.linspace(0.0, 1.0, S)
    d = xp.linalg.norm(xp.diff(nets, axis=0), axis=-1)  # (S - 1, n_u)
    if parametrization == "centripetal":
        d = xp.sqrt(d)
    total = d.sum(axis=0)
    cols = xp.concatenate([xp.zeros((1, d.shape[1])), xp.cumsum(d, axis=0)], axis=0) / total
    v = cols.mean(axis=1)
    return xp.concatenate([xp.zeros(1), v[1:-1], xp.ones(1)])


def _fail(checks, xp, pred, message: str) -> None:
    """Raise ``FittingError(message)`` now (concrete values) or record the check for
    ``equinox.error_if`` (traced values; ``checks`` is ``None`` when they are switched off)."""
    if xp is np:
        if pred:
            raise FittingError(message)
    elif checks is not None:
        checks.append((pred, message))


@dataclasses.dataclass(frozen=True)
class LoftOptions:
    """How :func:`loft` runs (not what it builds).

    Attributes:
        traced_checks: only matters under JAX tracing (``jit``/``grad``/``vmap``), where the
            host checks cannot run: ``True`` (default) runs the geometric checks (winding,
            crossing, star shape, knot compatibility) with ``equinox.error_if``, which raises
            a runtime error carrying the same message when a check fails (under
            ``equinox.filter_jit`` equinox's ``RuntimeError``; under plain ``jax.jit`` XLA
            wraps it, on CPU as ``ValueError("INTERNAL: CpuCallback error ...")``); it
            inserts a host callback, so a jitted function containing it is not kept in JAX's
            persistent compilation cache. ``False`` leaves them out (the caller answers for
            valid sections). Concrete (eager) calls always check on the host and raise
            :class:`~aortaiga.errors.FittingError`.
        bucket: shape buckets for the section and column fits (see
            :class:`~aortaiga.fitting.FitOptions`), for cold-start tools.
    """

    traced_checks: bool = True
    bucket: bool = False


def _check_winding(normals, centres, checks, xp):
    """The signed alignment ``(S,)`` of each section normal with the vessel direction, after
    checking that the sections lie across the vessel and are all wound the same way."""
    # vessel direction at every section (forward/backward differences of the centroids)
    direc = xp.gradient(centres, axis=0)
    dn = xp.linalg.norm(direc, axis=-1)
    _fail(checks, xp, xp.any(dn <= 0), "loft: two consecutive sections have the same centroid")
    side = xp.einsum("ij,ij->i", normals, direc / dn[:, None])
    if xp is np:
        if np.any(np.abs(side) < 1e-6):
            i = int(np.argmin(np.abs(side)))
            raise FittingError(f"loft: section {i} lies along the vessel direction, not across it")
        if not (np.all(side > 0) or np.all(side < 0)):
            wrong = np.flatnonzero(np.sign(side) != np.sign(np.median(side)))
            raise FittingError(
                f"loft: sections {wrong.tolist()} are wound the other way round the vessel than "
                "the rest (different orientation); reverse their point order so every section has "
                "the same orientation"
            )
    elif checks is not None:
        checks.append((jnp.any(jnp.abs(side) < 1e-6),
                       "loft: a section lies along the vessel direction, not across it"))
        checks.append((~(jnp.all(side > 0) | jnp.all(side < 0)),
                       "loft: some sections are wound the other way round the vessel than the rest "
                       "(different orientation); reverse their point order so every section has "
                       "the same orientation"))
    return side


class _Planes(NamedTuple):
    """Where the sections lie: their samples (``S`` arrays ``(k, 3)``, stacked under tracing),
    centroids ``(S, 3)`` and unit (winding) normals ``(S, 3)``, in mm."""

    samples: list | jax.Array
    centres: np.ndarray | jax.Array
    normals: np.ndarray | jax.Array


def _section_planes(secs, checks, xp) -> _Planes:
    """The sections' :class:`_Planes`, after the area, winding and crossing checks (module
    docstring, step 2)."""
    samples = _map_sections(lambda sec: _samples(sec, xp), secs, xp)
    centres = xp.stack([s.mean(axis=0) for s in samples])
    normals = xp.stack([_newell_normal(s - c, xp) for s, c in zip(samples, centres)])
    areas = xp.linalg.norm(normals, axis=-1)
    _fail(checks, xp, xp.any(areas <= 1e-12 * xp.max(areas)),
          "loft: section " + (f"{int(np.argmin(areas))} " if xp is np else "") + "encloses no area")
    normals = normals / areas[:, None]
    side = _check_winding(normals, centres, checks, xp)
    sgn = xp.sign(_stop(side[0], xp))
    ahead = normals * sgn  # unit normals pointing along the vessel
    for i in range(len(secs) - 1):
        a = (samples[i + 1] - centres[i]) @ ahead[i]
        b = (samples[i] - centres[i + 1]) @ ahead[i + 1]
        _fail(checks, xp, (xp.min(a) <= 0) | (xp.max(b) >= 0),
              f"loft: sections {i} and {i + 1} cross or touch (or are out of order along the "
              "vessel); sections must be ordered and must not intersect")
    return _Planes(samples, centres, normals)


def _carried_frames(samples, centres, normals, xp) -> list:
    """Reference directions: section 0's first point, carried along by the rotations taking
    one section normal to the next (discrete rotation-minimising frame: no twist)."""
    frames = []
    e1 = samples[0][0] - centres[0]
    for i in range(len(normals)):
        if i:
            e1 = _rotation_between(normals[i - 1], normals[i], xp) @ e1
        e1 = e1 - (e1 @ normals[i]) * normals[i]
        e1 = e1 / xp.linalg.norm(e1)
        frames.append(e1)
    return frames


def _align_by_angle(secs, planes, frames, n_control_u, checks, xp, bucket: bool):
    """``(U, nets (S, n_u, 3), n_u)``: every section resampled at equal polar angles from its
    carried frame and interpolated on one uniform periodic knot vector."""
    centres, normals = planes.centres, planes.normals
    S = len(secs)
    p_u = max(s[2] for s in secs)
    n_u = int(n_control_u) if n_control_u is not None else max(s[1].shape[0] for s in secs)
    if n_u < p_u + 1:
        raise FittingError(f"loft: n_control_u={n_u} is too small for degree {p_u}")
    names = [f"loft (section {i})" for i in range(S)]
    if xp is np:
        pts = [_angle_resample(sec, centres[i], normals[i], frames[i], n_u, names[i])[0]
               for i, sec in enumerate(secs)]
    else:
        out = _map_sections(
            lambda sec, c, nrm, e: _angle_resample(sec, c, nrm, e, n_u, "loft", jnp),
            secs, xp, centres, normals, frames)
        if isinstance(out, list):  # sections of different shapes
            out = (jnp.stack([o[0] for o in out]), jnp.stack([o[1] for o in out]))
        pts, monotone = out
        if checks is not None:
            checks.append((~jnp.all(monotone), _not_star_shaped("loft: a section")))
    fit = interpolate_closed(xp.stack(pts), p_u, "uniform", repeated_first=False,
                             options=FitOptions(bucket=bucket))
    U = fit.knots[0]
    nets = fit.control_points[:, :n_u]
    if xp is np:
        U, nets = np.asarray(U), np.asarray(nets)
    return U, nets, n_u


def _shift_to_frames(U, p_u: int, nets, planes, frames, xp):
    """Each net cyclically shifted to start at the span boundary whose curve point lies
    nearest (in polar angle) to the section's reference direction; a shift by whole spans of
    uniform periodic knots changes the parametrization, not the curve."""
    centres, normals = planes.centres, planes.normals
    n_u = nets.shape[1]
    lo, T = U[p_u], U[n_u + p_u] - U[p_u]
    t_k = lo + T * xp.arange(n_u) / n_u
    shifted = []
    B = None if xp is np else design_matrix(U, p_u, t_k, periodic=True)  # shared U
    for i in range(nets.shape[0]):
        c = (_eval(U, p_u, nets[i], t_k, xp) if B is None else B @ nets[i]) - centres[i]
        e2 = xp.cross(normals[i], frames[i])
        ang = xp.arctan2(c @ e2, c @ frames[i])
        k = xp.argmin(xp.abs(_stop(ang, xp)))
        shifted.append(xp.roll(nets[i], -(int(k) if xp is np else k), axis=0))
    return xp.stack(shifted)


def _compatible_nets(secs, align: str, planes, frames, checks, xp):
    """``(U, nets (S, n_u, 3), n_u)`` of sections that already share degree and knots
    (``align="shift"``: shifted by whole spans to the carried frames)."""
    knots0, P0, p_u = secs[0]
    for i, (k, P, p) in enumerate(secs):
        message = (f"loft: section {i} has another degree or knot vector than section 0; use "
                   "align='angle' (refits all sections on a common knot vector)")
        if p != p_u or k.shape != knots0.shape:
            raise FittingError(message)
        same = xp.allclose(k, knots0, rtol=0,
                           atol=1e-12 * xp.maximum(1.0, xp.abs(knots0).max()))
        _fail(checks, xp, xp.logical_not(same), message)
    U = knots0
    nets = xp.stack([s[1] for s in secs])
    if align == "shift":
        uniform = xp.allclose(xp.diff(U), xp.diff(U)[0], rtol=1e-12, atol=0)
        _fail(checks, xp, xp.logical_not(uniform),
              "loft: align='shift' needs uniform periodic knots")
        nets = _shift_to_frames(U, p_u, nets, planes, frames, xp)
    return U, nets, nets.shape[1]


def _fit_columns(U, nets, degree_v, n_control_v, smoothing_v, v_parametrization, bucket, xp):
    """The surface: the control-point columns ``nets (S, n_u, 3)`` fitted along v by one open
    B-spline (module docstring, step 3), periodic knots ``U`` around."""
    S, n_u = nets.shape[:2]
    p_v = min(int(degree_v), S - 1)
    if p_v < 1:
        raise FittingError("loft: degree_v must be >= 1")
    v = _v_parameters(nets, v_parametrization, xp)
    cols = device_array(nets.reshape(S, n_u * 3))  # every column coordinate is one 'dimension'
    if n_control_v is None:
        col_fit = interpolate_open(cols, p_v, parameters=v, options=FitOptions(bucket=bucket))
    else:
        col_fit = approximate_open(cols, int(n_control_v), p_v, parameters=v,
                                   smoothing=smoothing_v, options=OpenFitOptions(bucket=bucket))
    n_v = col_fit.control_points.shape[0]
    # (n_u, n_v, 3); on the host for the eager path (an eager reshape would compile)
    Q = (np.asarray(col_fit.control_points) if xp is np else col_fit.control_points)
    Q = Q.reshape(n_v, n_u, 3).transpose(1, 0, 2)
    p_u = int(len(U) - n_u - 1) // 2
    Q = xp.concatenate([Q, Q[:p_u]], axis=0)
    return NURBS((device_array(U), col_fit.knots), Q, (p_u, p_v), periodic=(True, False))


def loft(curves: Sequence[NURBS] | CurveFit, degree_v: int = 3, *, n_control_v: int | None = None,
         n_control_u: int | None = None, align: str = "angle", v_parametrization: str = "chord",
         smoothing_v: float | None = None, options: LoftOptions | None = None) -> NURBS:
    """Loft closed 3-D section curves (ordered along the vessel) into one NURBS surface.

    Differentiable: ``jax.grad`` (and ``jax.jit``) of a loss of the surface with respect to the
    sections' control points (hence, through :func:`~aortaiga.fitting.interpolate_closed`,
    the data points) goes through the alignment and the column fit. The discrete decisions
    (orientation sign, whole-span shift, the bracket of each angle-resampling parameter) are
    piecewise constant and taken from the values (stop-gradient under tracing); the continuous
    ones (centroids, normals, the carried frame, the resampling parameters, solved by Newton
    with an implicit-function derivative) are differentiated.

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
        options: :class:`LoftOptions` (checks under tracing, shape buckets).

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
    options = fit_options(options, LoftOptions, "loft")
    secs = _sections(curves)
    # NumPy on concrete sections (the eager path, unchanged), jax.numpy under tracing
    xp = np if all(isinstance(s[1], np.ndarray) for s in secs) else jnp
    checks = None if (xp is np or not options.traced_checks) else []
    planes = _section_planes(secs, checks, xp)
    frames = _carried_frames(*planes, xp)
    if align == "angle":
        U, nets, n_u = _align_by_angle(secs, planes, frames, n_control_u, checks, xp,
                                       options.bucket)
    else:
        U, nets, n_u = _compatible_nets(secs, align, planes, frames, checks, xp)
    if checks:
        nets = _error_if_any(nets, checks)
    return _fit_columns(U, nets, degree_v, n_control_v, smoothing_v, v_parametrization,
                        options.bucket, xp)


def _error_if_any(x, checks):
    """Attach the traced geometric checks to ``x`` with ``equinox.error_if`` (one per
    message, so the runtime error names the failed check)."""
    for pred, message in checks:
        x = eqx.error_if(x, pred, message)
    return x
