"""Shared machinery of the fitting module: host-side input checks, parametrizations, JAX
knot-vector builders, the linear least-squares solve and the fit result object.

Conventions used by every fit (see :mod:`aortaiga.splines.knots` for knot vectors):

* Data points are an array of shape ``(..., m, dim)`` (leading batch axes allowed), in mm
  (LPS for anatomy; any ``dim >= 1`` works for open curves, ``dim >= 2`` for closed ones).
* A *closed* fit has unit knot spacing in the uniform case: a closed curve with ``s`` segments
  lives on ``[0, s]`` (the reference's ``t_i = i - 3``); chord-length and centripetal
  parameters are scaled to the same period ``s``.
* An *open* fit lives on ``[0, 1]`` (The NURBS Book, section 9.2).

Why the checks run on the host: they decide whether a fit is well posed (and raise
:class:`aortaiga.errors.FittingError`), which JAX cannot do inside ``jit``. They run whenever the
inputs are concrete arrays and are skipped under ``jax.grad``/``jit``/``vmap`` tracing, where the
caller is responsible for valid inputs.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx

from .._config import device_array, host_or_traced, is_traced, require_x64
from ..errors import FittingError, ShapeError
from ..splines.basis import design_matrix
from ..splines.spline import NURBS

PARAMETRIZATIONS = ("uniform", "chord", "centripetal")

# Two points closer than this fraction of the data's bounding-box diagonal are the same point
# (float64 round-off of coordinates of O(100 mm) is ~1e-14 relative; 1e-9 leaves ample margin
# while every real sampling of a vessel is many orders of magnitude coarser).
_DUPLICATE_RTOL = 1e-9
# Points whose second principal extent is below this fraction of the first are collinear.
_COLLINEAR_RTOL = 1e-9


def is_concrete(*xs) -> bool:
    """True when no argument is a JAX tracer (host checks are possible)."""
    leaves = jax.tree_util.tree_leaves(xs)
    return not any(is_traced(x) for x in leaves)


def parametrization_index(parametrization) -> jax.Array:
    """``"uniform"/"chord"/"centripetal"`` -> int32 ``0/1/2`` (arrays pass through)."""
    if isinstance(parametrization, str):
        return device_array(PARAMETRIZATIONS.index(check_parametrization(parametrization)),
                            dtype=np.int32)
    return device_array(parametrization)


def check_parametrization(parametrization: str) -> str:
    if parametrization not in PARAMETRIZATIONS:
        raise FittingError(
            f"parametrization must be one of {PARAMETRIZATIONS}, got {parametrization!r}"
        )
    return parametrization


def check_degree(degree) -> int:
    if isinstance(degree, bool) or not isinstance(degree, (int, np.integer)) or degree < 1:
        raise FittingError(f"degree must be a positive Python int, got {degree!r}")
    return int(degree)


def as_points(points, min_dim: int = 1) -> jax.Array:
    """``points`` as a float64 JAX array of shape ``(..., m, dim)``."""
    require_x64()
    try:
        arr = device_array(points, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise FittingError(f"points must be an array of shape (..., m, dim): {exc}") from None
    if arr.ndim < 2:
        raise ShapeError(f"points must have shape (..., m, dim), got shape {tuple(arr.shape)}")
    if arr.shape[-1] < min_dim:
        raise ShapeError(
            f"points must have at least {min_dim} coordinates (last axis), got {arr.shape[-1]}"
        )
    return arr


def _scale(pts: np.ndarray) -> np.ndarray:
    """Bounding-box diagonal of each section: ``(b, m, dim) -> (b,)``."""
    ext = np.ptp(pts, axis=-2)
    return np.maximum(np.sqrt(np.sum(ext**2, axis=-1)), np.finfo(float).tiny)


def _section_name(what: str, i: int, b: int) -> str:
    return f"{what} (section {i})" if b > 1 else what


def check_points_host(pts: np.ndarray, *, closed: bool, min_points: int, what: str) -> None:
    """Raise :class:`FittingError` for NaN, too few, duplicate consecutive or (closed) collinear
    points. ``pts``: sections ``(b, m, dim)`` or one section ``(m, dim)`` (NumPy), checked
    vectorized over the batch."""
    pts = pts[None] if pts.ndim == 2 else pts
    b, m = pts.shape[:2]
    finite = np.all(np.isfinite(pts), axis=-1)
    if not np.all(finite):
        i, k = (int(x) for x in np.argwhere(~finite)[0])
        raise FittingError(f"{_section_name(what, i, b)}: point {k} is NaN or infinite; remove or repair it")
    if m < min_points:
        raise FittingError(
            f"{what}: {m} points are too few; this fit needs at least {min_points} distinct points"
        )
    scale = _scale(pts)
    nxt = np.roll(pts, -1, axis=-2) if closed else pts[:, 1:]
    cur = pts if closed else pts[:, :-1]
    gaps = np.linalg.norm(nxt - cur, axis=-1)
    dup = gaps <= _DUPLICATE_RTOL * scale[:, None]
    if np.any(dup):
        i, k = (int(x) for x in np.argwhere(dup)[0])
        j = (k + 1) % m
        raise FittingError(
            f"{_section_name(what, i, b)}: points {k} and {j} are duplicates (distance "
            f"{gaps[i, k]:.3g} mm); consecutive points must be distinct - remove repeated points"
            + (" (a closed input repeating its first point at the end is accepted with "
               "repeated_first=True)" if closed and j == 0 else "")
        )
    if closed:
        centered = pts - pts.mean(axis=-2, keepdims=True)
        sv = np.linalg.svd(centered, compute_uv=False)  # (b, min(m, dim))
        bad = (sv.shape[-1] < 2) | (sv[:, min(1, sv.shape[-1] - 1)] <= _COLLINEAR_RTOL * sv[:, 0])
        if np.any(bad):
            i = int(np.flatnonzero(bad)[0])
            raise FittingError(
                f"{_section_name(what, i, b)}: all points are collinear; a closed curve needs "
                "points that span a plane"
            )


def resolve_repeated_first(pts: np.ndarray, repeated_first: bool | None, what: str) -> bool:
    """Decide whether the last point of closed inputs ``(b, m, dim)`` repeats the first.

    ``True``: the caller says so; the last point must equal the first (to round-off).
    ``False``: every point is distinct. ``None``: equal first and last points mean a repeat; a
    last point nearer to the first than a tenth of the smallest other spacing (but not equal)
    is ambiguous and rejected (it is either a sloppy repeat or a bad sample). Every section of a
    batch must be given the same way.
    """
    pts = pts[None] if pts.ndim == 2 else pts
    b = pts.shape[0]
    scale = _scale(pts)
    d_close = np.linalg.norm(pts[:, -1] - pts[:, 0], axis=-1)
    equal = d_close <= _DUPLICATE_RTOL * scale
    if repeated_first is True:
        if not np.all(equal):
            i = int(np.flatnonzero(~equal)[0])
            raise FittingError(
                f"{_section_name(what, i, b)}: repeated_first=True but the last point is "
                f"{d_close[i]:.3g} mm from the first; pass repeated_first=False if every point "
                "is distinct"
            )
        return True
    if repeated_first is False:
        return False
    spacing = np.linalg.norm(np.diff(pts[:, :-1], axis=-2), axis=-1)
    ref = np.min(spacing, axis=-1) if spacing.shape[-1] else np.full(b, np.inf)
    near = ~equal & (d_close < 0.1 * ref)
    if np.any(near):
        i = int(np.flatnonzero(near)[0])
        raise FittingError(
            f"{_section_name(what, i, b)}: the last point is {d_close[i]:.3g} mm from the first, "
            "almost but not exactly a repeat of it; say what is meant with repeated_first=True "
            "(closed input, last point dropped) or repeated_first=False (distinct points)"
        )
    if np.any(equal) and not np.all(equal):
        raise FittingError(
            f"{what}: some sections repeat their first point at the end and others do not; give "
            "all sections the same way (or pass repeated_first)"
        )
    return bool(np.all(equal))


def prepare_weights(weights, flat: jax.Array, batch: tuple[int, ...], what: str) -> jax.Array:
    """Per-point weights ``(b, m)`` for flattened points ``(b, m, dim)``: ones by default;
    given weights broadcast from ``B + (m,)`` (one extra trailing entry, for a repeated closing
    point that was dropped, is dropped too) and checked finite, ``>= 0``, not all zero."""
    if weights is None:
        return device_array(np.ones(flat.shape[:2]))
    w = device_array(weights, dtype=np.float64)
    drop = w.shape[-1] == flat.shape[1] + 1
    shape = flat.shape[:2]

    def broadcast(a):
        xp = np if isinstance(a, np.ndarray) else jnp
        a = a[..., :-1] if drop else a
        return xp.broadcast_to(a, batch + flat.shape[1:2]).reshape(shape)

    w = host_or_traced(w, broadcast)
    if is_concrete(w):
        h = np.asarray(w)
        if not np.all(np.isfinite(h)) or np.any(h < 0) or np.any(h.sum(axis=1) <= 0):
            raise FittingError(f"{what}: weights must be finite, >= 0 and not all zero")
    return w


def prepare_smoothing(smoothing, what: str):
    """``None`` (no energy term) or the bending-energy weight as a traced float64 scalar (so a
    new value does not recompile), checked finite and ``>= 0``."""
    if smoothing is None:
        return None
    if is_concrete(smoothing) and not (np.isfinite(smoothing) and float(smoothing) >= 0):
        raise FittingError(f"{what}: smoothing must be finite and >= 0, got {smoothing!r}")
    return device_array(smoothing, dtype=np.float64)


def _check_count(value, name: str, minimum: int, what: str) -> int:
    """``value`` as an int ``>= minimum`` (a ``FittingError`` naming ``name`` otherwise)."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise FittingError(f"{what}: {name} must be an int >= {minimum}, got {value!r}")
    return int(value)


@dataclasses.dataclass(frozen=True)
class FitOptions:
    """How the linear curve fits are solved (:func:`~aortaiga.fitting.interpolate_open`,
    :func:`~aortaiga.fitting.approximate_open`, :func:`~aortaiga.fitting.interpolate_closed`,
    :func:`~aortaiga.fitting.approximate_closed`); what is fitted (points, degree, smoothing,
    weights) is given to the fit itself.

    Attributes:
        solver: ``None`` (default) for a direct lineax solve, or any optimistix least-squares
            solver, e.g. ``optx.GaussNewton(rtol, atol)``, which then minimises the same
            residual with the implicit adjoint and ``throw=False``.
        linear_solver: lineax solver of the direct solve; default ``lineax.LU()`` for the
            square interpolation systems and ``lineax.Cholesky()`` of the normal equations for
            least squares (measured fastest, see docs/performance.md); ``lineax.QR()`` factors
            the stacked matrix instead.
        n_project: Newton steps of the foot-point projection behind ``distance_max/rms``
            (least squares only; default 0: the distances are then the residuals, an upper
            bound; 3-4 steps give the geometric distances to round-off from this start, at
            about 3x the fit's cost).
        bucket: pad the batch, point and control-point counts up to shape buckets
            (:mod:`aortaiga.fitting._bucket`; the padding is masked out exactly) so that calls
            with different sizes share one compilation, also across processes through the
            persistent cache. For cold-start tools (the CLI); it costs steady-state time, so
            the default is exact shapes. Ignored under tracing.
        coarse_batches: with ``bucket``, pad the batch size to a power of two (at least 8)
            instead of the next multiple of 8 (:func:`aortaiga.fitting._bucket.batch_bucket`):
            fewer compiled shapes where the batch size varies widely from call to call (the
            sections' contour regression, whose batch is every station of a scan), at the cost
            of more padded members per call.
    """

    solver: object = None
    linear_solver: object = None
    n_project: int = 0
    bucket: bool = False
    coarse_batches: bool = False

    def __post_init__(self):
        _check_count(self.n_project, "n_project", 0, type(self).__name__)


@dataclasses.dataclass(frozen=True)
class OpenFitOptions(FitOptions):
    """:class:`FitOptions` of :func:`~aortaiga.fitting.approximate_open`, with the choices
    only an open least-squares fit has.

    Attributes:
        solver, linear_solver, n_project, bucket, coarse_batches: as :class:`FitOptions`.
        fix_ends: the curve starts at the first and ends at the last point exactly (The NURBS
            Book A9.7; default); ``False`` fits them like the others.
        smoothing_order: ``k`` of the energy ``int_0^1 |C^(k)(u)|^2 du`` that ``smoothing``
            weights, ``1 <= k <= degree`` (default 2, the bending energy; 3 the change of
            curvature, see :func:`~aortaiga.fitting.approximate_open`).
    """

    fix_ends: bool = True
    smoothing_order: int = 2



def fit_options(options, cls: type, what: str):
    """``options`` (``None``: the defaults) as an instance of ``cls``; a :class:`FitOptions`
    given where ``cls`` is a subclass keeps its fields and takes the subclass's defaults for
    the rest. Anything else is a ``FittingError``."""
    if options is None:
        return cls()
    if isinstance(options, cls):
        return options
    if isinstance(options, FitOptions) and issubclass(cls, FitOptions):
        return cls(**{f.name: getattr(options, f.name) for f in dataclasses.fields(FitOptions)})
    article = "an" if cls.__name__[0] in "AEIOU" else "a"
    raise FittingError(f"{what}: options must be {article} {cls.__name__} (or None), got "
                       f"{type(options).__name__}")


# --- parametrization ---------------------------------------------------------------------
def _chords(points: jax.Array, parametrization: str, closed: bool, mask=None) -> jax.Array:
    """Per-interval lengths used for the parameters: shape ``(..., m)`` closed (the last one is
    the closing chord), ``(..., m - 1)`` open. Masked-out (padding) points must come last."""
    if closed:
        if mask is None:
            nxt = jnp.roll(points, -1, axis=-2)
        else:
            m = points.shape[-2]
            count = jnp.sum(mask, axis=-1, keepdims=True)
            k = jnp.arange(m)
            nxt_idx = jnp.where(k + 1 < count, k + 1, 0)
            nxt = jnp.take_along_axis(points, nxt_idx[..., None], axis=-2)
        diff = nxt - points
    else:
        diff = points[..., 1:, :] - points[..., :-1, :]
    # ``parametrization`` may be a traced index (see :func:`parametrization_index`) so that one
    # compilation serves all three; the chord and its square root cost nothing next to the solve.
    kind = parametrization_index(parametrization)
    sq = jnp.sum(diff**2, axis=-1)
    safe = jnp.where(sq > 0, sq, 1.0)
    chord = jnp.where(sq > 0, jnp.sqrt(safe), 0.0)  # sqrt without a NaN gradient at 0
    safe_c = jnp.where(chord > 0, chord, 1.0)
    centripetal = jnp.where(chord > 0, jnp.sqrt(safe_c), 0.0)
    d = jnp.where(kind == 0, jnp.ones_like(chord), jnp.where(kind == 1, chord, centripetal))
    if mask is not None:
        valid = mask if closed else (mask[..., 1:] & mask[..., :-1])
        d = jnp.where(valid, d, 0.0)
    return d


def closed_parameters(points, parametrization: str, period, mask=None) -> jax.Array:
    """Parameters ``t_0 = 0 < t_1 < ... < t_{m-1} < period`` of closed data, shape ``(..., m)``.

    ``t_{k+1} - t_k`` is proportional to 1 (uniform), the chord ``|D_{k+1} - D_k|`` or its
    square root (centripetal), the closing chord ``|D_0 - D_{m-1}|`` included; the total is
    ``period``. Padding points (``mask`` False, at the end) get the parameter ``period``.
    """
    d = _chords(points, parametrization, closed=True, mask=mask)
    total = jnp.sum(d, axis=-1, keepdims=True)
    cum = jnp.cumsum(d, axis=-1) - d  # exclusive cumulative sum: t_0 = 0
    t = period * cum / total
    if mask is not None:
        t = jnp.where(mask, t, period)
    return t


def open_parameters(points, parametrization: str) -> jax.Array:
    """Parameters ``0 = t_0 < ... < t_{m-1} = 1`` of open data (NURBS Book eqs. 9.3-9.6)."""
    d = _chords(points, parametrization, closed=False)
    cum = jnp.concatenate([jnp.zeros(d.shape[:-1] + (1,), d.dtype), jnp.cumsum(d, axis=-1)], axis=-1)
    return cum / cum[..., -1:]


def periodic_take(values: jax.Array, index: np.ndarray, period) -> jax.Array:
    """``values[..., j mod s] + floor(j / s) * period`` for every ``j`` of ``index`` (any
    shape): the ``s`` values ``(..., s)`` of one period, extended periodically."""
    s = values.shape[-1]
    return values[..., np.mod(index, s)] + np.floor_divide(index, s) * period


def periodic_knots_jax(breakpoints: jax.Array, degree: int) -> jax.Array:
    """Periodic knots from breakpoints ``(..., s + 1)`` of one period -> ``(..., s + 2p + 1)``.

    The same knots as :func:`aortaiga.splines.knots.periodic_knot_vector`, kept here as the
    fits' one builder because they differ in kind: that one checks and builds one concrete
    vector with NumPy on the host, this one is traceable (``jit``/``grad``, traced
    breakpoints) and takes leading batch axes."""
    p = int(degree)
    s = breakpoints.shape[-1] - 1
    period = breakpoints[..., -1:] - breakpoints[..., :1]
    return periodic_take(breakpoints[..., :s], np.arange(-p, s + p + 1), period)


def gauss_legendre(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Legendre nodes and weights on ``[0, 1]``."""
    x, w = np.polynomial.legendre.leggauss(n)
    return (x + 1.0) / 2.0, w / 2.0


def span_quadrature(breakpoints: jax.Array, n_gauss: int) -> tuple[jax.Array, jax.Array]:
    """Gauss points and weights on every span between consecutive breakpoints
    ``(..., s + 1)`` -> two arrays ``(..., s * n_gauss)``."""
    x, w = gauss_legendre(n_gauss)
    lo = breakpoints[..., :-1, None]
    h = breakpoints[..., 1:, None] - breakpoints[..., :-1, None]
    q = (lo + h * x).reshape(breakpoints.shape[:-1] + (-1,))
    wq = (h * w).reshape(breakpoints.shape[:-1] + (-1,))
    return q, wq


class Anchor(NamedTuple):
    """An anchored foot-point problem for :func:`project_points`: minimise
    ``|C(t) - D|^2 + weight s^2 (t - parameters)^2`` instead of ``|C(t) - D|^2``.

    Attributes:
        parameters: reference parameters ``(m,)``.
        weight: ``mu >= 0``, dimensionless: ``s^2`` is the squared speed ``|C'|^2``.
        scale: a fixed ``s^2`` (mm^2 per parameter unit^2), or ``None`` (default) for the mean
            ``|C'(t)|^2`` of the current iterate, which makes the anchored objective depend on
            the curve's speed (a fixed value makes it one fixed function of the curve and the
            parameters, see :mod:`aortaiga.fitting.odf`).
    """

    parameters: jax.Array
    weight: jax.Array | float
    scale: jax.Array | float | None = None


def foot_step_bound(knots, degree: int, n_control: int, periodic: bool):
    """``(lo, hi, max_step)``: the curve's domain and the largest Newton step of a foot-point
    projection, half a mean knot span (``n_control``: distinct control points)."""
    p = int(degree)
    n = n_control + p if periodic else n_control
    lo, hi = knots[p], knots[n]
    return lo, hi, 0.5 * (hi - lo) / (n - p)


def newton_foot_step(knots, degree: int, control_points, points, periodic: bool,
                     anchor: Anchor | None):
    """``step(i, t) -> t'``: one safeguarded Newton step of the (anchored) foot-point problem
    of :func:`project_points`, in the form of a ``fori_loop`` body."""
    p = int(degree)
    lo, hi, max_step = foot_step_bound(knots, p, control_points.shape[0], periodic)

    def body(_, t):
        B = design_matrix(knots, p, t, n_derivs=2, periodic=periodic)  # (3, m, n_f)
        c0, c1, c2 = (B[k] @ control_points for k in range(3))
        r = c0 - points
        g = jnp.sum(c1 * r, axis=-1)
        gn = jnp.sum(c1 * c1, axis=-1)
        h = jnp.maximum(gn + jnp.sum(c2 * r, axis=-1), 0.5 * gn)
        if anchor is not None:
            mu = anchor.weight * (jnp.mean(gn) if anchor.scale is None else anchor.scale)
            g = g + mu * (t - anchor.parameters)
            h = h + mu
        t = t + jnp.clip(-g / h, -max_step, max_step)
        return t if periodic else jnp.clip(t, lo, hi)

    return body


def project_points(knots, degree: int, control_points, points, t0, periodic: bool,
                   n_iter: int = 8, anchor: Anchor | None = None):
    """Foot-point projection of points onto a curve: Newton on ``C'(t).(C(t) - D) = 0``.

    Args:
        knots: knot vector; degree: ``p``; periodic: closed curve (then ``control_points`` are
            the ``n - p`` distinct ones and parameters wrap) or open (parameters are clamped to
            the domain).
        control_points: ``(n_f, dim)``; points: ``(m, dim)``; t0: start parameters ``(m,)``
            (e.g. those of a fit, which are close).
        n_iter: Newton steps (static; reverse-differentiable). A step is limited to half a
            mean knot span so a point cannot jump to a distant part of the curve, and the
            curvature term of the Newton Hessian is bounded below by half the Gauss-Newton
            term (a descent direction).
        anchor: optional :class:`Anchor`: then ``|C(t) - D|^2 + mu s^2 (t - anchor)^2`` is
            minimised instead.

    Returns:
        ``(t, distance)``, shapes ``(m,)``: foot parameters (closed: not wrapped) and
        ``|C(t) - D|`` in mm.
    """
    body = newton_foot_step(knots, degree, control_points, points, periodic, anchor)
    t = jax.lax.fori_loop(0, int(n_iter), body, t0)
    c = design_matrix(knots, int(degree), t, periodic=periodic) @ control_points
    return t, norm_safe(c - points)


# --- linear least squares ----------------------------------------------------------------
def _is_cholesky(linear_solver) -> bool:
    return isinstance(linear_solver, lx.Cholesky)


def solve_linear(matrix: jax.Array, rhs: jax.Array, solver=None, linear_solver=None,
                 max_steps: int = 64):
    """Solve ``min_X ||matrix @ X - rhs||_F`` for one problem.

    Args:
        matrix: ``(r, n)`` with ``r >= n`` (square for interpolation).
        rhs: ``(r, dim)``.
        solver: ``None`` for a direct lineax solve, or any optimistix least-squares solver /
            minimiser; the problem is then posed as ``optimistix.least_squares`` of the residual
            ``matrix @ X - rhs`` with ``ImplicitAdjoint`` and ``throw=False``.
        linear_solver: the lineax solver of the direct solve (default: ``lx.LU()`` when square,
            else ``lx.Cholesky()`` of the normal equations; ``lx.QR()`` factors the tall matrix).

    Returns:
        ``(X (n, dim), success (), num_steps ())``.
    """
    r, n = matrix.shape
    if solver is None:
        if linear_solver is None:
            # measured (docs/performance.md): Cholesky of the small, well-conditioned B-spline
            # normal equations beats QR of the tall matrix; LU for square collocation.
            linear_solver = lx.LU() if r == n else lx.Cholesky()
        if _is_cholesky(linear_solver):
            op = lx.MatrixLinearOperator(matrix.T @ matrix, lx.positive_semidefinite_tag)
            vec = matrix.T @ rhs
        else:
            op = lx.MatrixLinearOperator(matrix)
            vec = rhs

        def one(b):
            sol = lx.linear_solve(op, b, linear_solver, throw=False)
            return sol.value, sol.result == lx.RESULTS.successful

        x, ok = jax.vmap(one, in_axes=1, out_axes=(1, 0))(vec)
        success = jnp.all(ok) & jnp.all(jnp.isfinite(x))
        return x, success, jnp.asarray(0, dtype=jnp.int32)

    def residual(x, args):
        a, b = args
        return a @ x - b

    y0 = jnp.zeros((n, rhs.shape[-1]), dtype=rhs.dtype)
    sol = optx.least_squares(
        residual, solver, y0, args=(matrix, rhs), max_steps=max_steps,
        adjoint=optx.ImplicitAdjoint(), throw=False,
    )
    success = (sol.result == optx.RESULTS.successful) & jnp.all(jnp.isfinite(sol.value))
    return sol.value, success, jnp.asarray(sol.stats["num_steps"], dtype=jnp.int32)


# --- result ----------------------------------------------------------------------------------
class CurveFit(eqx.Module):
    """Result of a curve fit (one section, or a batch with leading axes ``B``).

    Attributes:
        control_points: control net, shape ``B + (n_net, dim)`` in mm; for a closed fit the
            wrapped net (``n_net = n + p``, last ``p`` rows repeat the first ``p``), for an open
            fit the clamped net (``n_net = n``).
        knots: shape ``B + (n_net + p + 1,)``; periodic unclamped (closed) or clamped (open).
        parameters: parameter of every data point, shape ``B + (m,)`` (padding entries of a
            ragged batch are meaningless).
        residual_max, residual_rms: ``max_k |C(t_k) - D_k|`` and its RMS over the (valid)
            points at their parameters ``t_k``, mm, shape ``B``.
        distance_max, distance_rms: the same for the geometric (orthogonal) distance of each
            point to the curve, found by foot-point projection, mm, shape ``B``; never larger
            than the residuals.
        success: shape ``B`` bool; False when the linear solve or the optimistix solve failed
            (checked on the host by the fitting functions, which then raise ``FittingError``).
        num_steps: optimistix steps taken (0 for a direct lineax solve), shape ``B``.
        degree, periodic: static.
    """

    control_points: jax.Array
    knots: jax.Array
    parameters: jax.Array
    residual_max: jax.Array
    residual_rms: jax.Array
    distance_max: jax.Array
    distance_rms: jax.Array
    success: jax.Array
    num_steps: jax.Array
    degree: int = eqx.field(static=True)
    periodic: bool = eqx.field(static=True)

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return tuple(self.control_points.shape[:-2])

    def curve(self, index: int | tuple[int, ...] = ()) -> NURBS:
        """The fitted curve (of batch member ``index``) as an :class:`aortaiga.splines.NURBS`."""
        idx = index if isinstance(index, tuple) else (index,)
        if len(idx) != len(self.batch_shape):
            raise ShapeError(
                f"this fit has batch shape {self.batch_shape}; pass an index with "
                f"{len(self.batch_shape)} entries"
            )
        take = lambda a: a[idx]  # noqa: E731  (on the host when concrete: no compile)
        return NURBS((host_or_traced(self.knots, take),), host_or_traced(self.control_points, take),
                     (self.degree,),
                     periodic=(self.periodic,))

    def curves(self) -> list[NURBS]:
        """Every batch member as a NURBS curve (row-major order)."""
        return [self.curve(tuple(int(i) for i in ix)) for ix in np.ndindex(*self.batch_shape)]


def run_batch(fn, arrays: tuple, config: tuple, degree: int, periodic: bool) -> CurveFit:
    """``fn(*arrays, config)`` (a jitted batch fit returning a :class:`CurveFit`; ``config`` a
    NamedTuple of its static settings), through the stored exported programs of
    :mod:`aortaiga._exported` when they are switched on. The settings travel as separate
    plain arguments there, so that each one is part of a stored program's key."""
    from .. import _exported

    k = len(arrays)

    def call(*args):
        return fn(*args[:k], type(config)(*args[k:]))

    call.__module__, call.__qualname__ = fn.__module__, fn.__qualname__
    return _exported.call(call, tuple(arrays) + tuple(config),
                          CurveFit(*([0] * 9), int(degree), bool(periodic)))


def raise_if_failed(fit: CurveFit, what: str) -> CurveFit:
    """Host check of ``fit.success`` (skipped under tracing)."""
    if is_concrete(fit.success):
        ok = np.asarray(fit.success)
        if not np.all(ok):
            bad = np.argwhere(~ok.reshape(ok.shape or (1,)))[0].tolist()
            raise FittingError(
                f"{what}: the solve failed (singular or ill-posed system{' in batch member ' + str(bad) if ok.ndim else ''}): "
                "the data leave some basis functions without points (a gap in the data, or "
                "too many control points) or did not converge; use fewer control points, a "
                "chord-length parametrization, or add smoothing"
            )
    return fit


def full_rank(weighted_design: jax.Array) -> jax.Array:
    """Whether a weighted least-squares design matrix ``(m, n)`` has full column rank
    (Schoenberg-Whitney: enough parameters in every basis function's support). A QR solve of
    a rank-deficient matrix can return finite but meaningless control points, so unsmoothed
    fits check this (singular values, inside the compiled fit) and report failure."""
    sv = jnp.linalg.svd(weighted_design, compute_uv=False)
    return sv[-1] > 1e-10 * sv[0]


def unflatten_batch(fit: CurveFit, batch: tuple[int, ...]) -> CurveFit:
    """Give a fit over a flat batch ``(b, ...)`` the batch shape ``batch``."""
    if len(batch) == 1:  # already the right shape: skip nine eager reshapes
        return fit
    return jax.tree_util.tree_map(lambda x: host_or_traced(x, lambda a: a.reshape(batch + a.shape[1:])), fit)


def masked_residual_stats(resid: jax.Array, weights: jax.Array | None):
    """Max and RMS of per-point distances ``(..., m)`` over points with positive weight."""
    if weights is None:
        return jnp.max(resid, axis=-1), jnp.sqrt(jnp.mean(resid**2, axis=-1))
    valid = weights > 0
    rmax = jnp.max(jnp.where(valid, resid, 0.0), axis=-1)
    rms = jnp.sqrt(jnp.sum(jnp.where(valid, resid**2, 0.0), axis=-1) / jnp.sum(valid, axis=-1))
    return rmax, rms


def norm_safe(x: jax.Array, axis: int = -1) -> jax.Array:
    """Euclidean norm with a finite gradient at 0."""
    sq = jnp.sum(x**2, axis=axis)
    safe = jnp.where(sq > 0, sq, 1.0)
    return jnp.where(sq > 0, jnp.sqrt(safe), 0.0)

