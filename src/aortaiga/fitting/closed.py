"""Closed (periodic) B-spline interpolation and least-squares approximation.

The reference formulation (thesis section 4.2.1, 5th step): data ``D_0 .. D_n`` with
``D_0 = D_n``, a closed cubic with ``n`` segments and control points ``P_0 .. P_{n+2}``,
``P_{n+i} = P_i``, uniform knots ``t_i = i - 3`` (``i = 0 .. n + 6``),
``C(t) = sum_i N_{i,3}(t) P_{i mod n}`` on ``[0, n]``, C^2 everywhere. Here for any degree ``p``,
with uniform, chord-length or centripetal parameters, and periodic knot vectors built from the
parameters (see :func:`interpolate_closed`).

**Input convention.** A closed section is given as ``m`` *distinct* points ``(..., m, dim)``
(``dim >= 2``), each listed once, in order around the curve. A closed input that repeats its
first point at the end (``D_0 = D_m``, the reference's notation) is accepted too: with
``repeated_first=None`` (the default) an exact repeat is detected and dropped, while a last point
that is *almost* the first (closer than a tenth of the smallest other spacing, not equal) is
rejected as ambiguous; pass ``repeated_first=True/False`` to say which is meant.

All functions take leading batch axes: ``points`` of shape ``B + (m, dim)`` is fitted in one
jitted, vmapped call. :func:`approximate_closed` also takes a list of sections with different
point counts; they are padded to a common length
(:func:`aortaiga.fitting._bucket.ragged_length`, so similar batches share one compilation) and
masked out of the fit.
"""

from __future__ import annotations

from collections.abc import Sequence

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._config import device_array, host_or_traced
from ..errors import FittingError, ShapeError
from ..splines.basis import design_matrix
from ..splines.knots import uniform_periodic_knot_vector
from ._bucket import batch_bucket, pad_batch, ragged_length, take_batch
from ._common import (
    CurveFit,
    FitOptions,
    as_points,
    full_rank,
    check_degree,
    check_parametrization,
    check_points_host,
    closed_parameters,
    fit_options,
    is_concrete,
    masked_residual_stats,
    norm_safe,
    parametrization_index,
    prepare_smoothing,
    prepare_weights,
    periodic_knots_jax,
    periodic_take,
    project_points,
    raise_if_failed,
    run_batch,
    resolve_repeated_first,
    solve_linear,
    unflatten_batch,
    span_quadrature,
)

__all__ = [
    "interpolate_closed",
    "approximate_closed",
    "project_closed",
    "closed_breakpoints",
    "KNOT_PLACEMENTS",
]

KNOT_PLACEMENTS = ("data", "averaging")


def closed_breakpoints(params: jax.Array, period, degree: int, placement: str = "data") -> jax.Array:
    """Breakpoints of one period for closed interpolation at ``params``.

    Args:
        params: ``t_0 = 0 < ... < t_{m-1} < period``, shape ``(..., m)``.
        period: the period ``T``.
        degree: ``p``.
        placement: ``"data"``: for odd ``p`` the knots are the parameters themselves, for even
            ``p`` the midpoints between them (the seam knot stays at ``t_0``) - the rule of
            ``scipy.interpolate.make_interp_spline(bc_type="periodic")`` and, for uniform
            parameters and ``p = 3``, the reference's ``t_i = i - 3``. ``"averaging"``: the
            periodic analogue of The NURBS Book eq. 9.8, each breakpoint the mean of the ``p``
            parameters centred on it (uniform knots for uniform parameters, any ``p``).

    Returns:
        ``(..., m + 1)`` breakpoints ``b_0 < ... < b_m = b_0 + T``.
    """
    p = int(degree)
    m = params.shape[-1]
    if isinstance(placement, str):
        if placement not in KNOT_PLACEMENTS:
            raise FittingError(
                f"knot_placement must be one of {KNOT_PLACEMENTS}, got {placement!r}")
        placement = KNOT_PLACEMENTS.index(placement)
    tt = jnp.concatenate([params, params[..., :1] + period], axis=-1)  # (..., m + 1)
    if p % 2 == 1:
        data = tt
    else:
        mid = 0.5 * (tt[..., :-2] + tt[..., 1:-1])  # between t_{k-1} and t_k, k = 1..m-1
        data = jnp.concatenate([tt[..., :1], mid, tt[..., -1:]], axis=-1)
    lo = -((p - 1) // 2) if p % 2 == 1 else -(p // 2) + 1
    idx = np.arange(m + 1)[:, None] + np.arange(lo, lo + p)[None, :]  # (m + 1, p)
    ext = periodic_take(params, idx, period)
    averaging = jnp.mean(ext, axis=-1)
    # ``placement`` may be traced (0 = data, 1 = averaging): one compilation serves both.
    return jnp.where(jnp.asarray(placement) == 0, data, averaging)


def project_closed(knots, degree: int, control_points, points, t0, n_iter: int = 8):
    """Foot-point projection onto a closed curve; see :func:`project_points` (``periodic=True``,
    ``control_points`` the ``n`` distinct, unwrapped control points)."""
    return project_points(knots, degree, control_points, points, t0, periodic=True, n_iter=n_iter)


def _fit_batch(fn, batched: tuple, shared: tuple, cfg, options: FitOptions) -> CurveFit:
    """``fn(*batched, *shared, cfg)``: ``batched`` arrays share the flat batch axis 0 and are
    padded to the batch bucket first when ``options.bucket`` asks for it
    (:mod:`aortaiga.fitting._bucket`); the padded members are dropped from the fit."""
    b = batched[0].shape[0]
    size = batch_bucket(b, options.coarse_batches)
    if options.bucket and all(is_concrete(x) for x in batched) and size != b:
        batched = tuple(device_array(pad_batch(x, size)) for x in batched)
    fit = run_batch(fn, tuple(batched) + tuple(shared), cfg, cfg.p, True)
    return take_batch(fit, b) if fit.control_points.shape[0] != b else fit


# --- interpolation ---------------------------------------------------------------------------
class _InterpConfig(NamedTuple):
    """Static settings of a batched closed interpolation (see :class:`FitOptions`)."""

    p: int
    solver: object
    linear_solver: object


def _interp_one(D, parametrization, placement, cfg: _InterpConfig):
    p = cfg.p
    m = D.shape[0]
    period = float(m)
    t = closed_parameters(D, parametrization, period)
    U = periodic_knots_jax(closed_breakpoints(t, period, p, placement), p)
    A = design_matrix(U, p, t, periodic=True)  # (m, m), cyclic banded
    P, ok, steps = solve_linear(A, D, cfg.solver, cfg.linear_solver)
    resid = norm_safe(A @ P - D)
    rmax, rms = masked_residual_stats(resid, None)
    net = jnp.concatenate([P, P[:p]], axis=0)
    return CurveFit(net, U, t, rmax, rms, rmax, rms, ok, steps, p, True)


@eqx.filter_jit
def _interp_batch(D, parametrization, placement, cfg: _InterpConfig):
    return jax.vmap(lambda d: _interp_one(d, parametrization, placement, cfg))(D)


def _prepare_closed(points, degree, repeated_first, what, min_points):
    """Host checks for a batch ``B + (m, dim)``; drop a repeated last point. Returns the
    flattened ``(b, m, dim)`` array and the batch shape."""
    pts = as_points(points, min_dim=2)
    batch = tuple(pts.shape[:-2])
    flat = host_or_traced(pts, lambda a: a.reshape((-1,) + tuple(a.shape[-2:])))
    if is_concrete(flat):
        host = np.asarray(flat)
        if host.shape[0] == 0:
            raise ShapeError(f"{what}: empty batch")
        if resolve_repeated_first(host, repeated_first, what):
            host = host[:, :-1]
            flat = flat[:, :-1]
        check_points_host(host, closed=True, min_points=min_points, what=what)
    elif repeated_first:
        flat = flat[:, :-1]
    return flat, batch


def interpolate_closed(points, degree: int = 3, parametrization: str = "uniform", *,
                       knot_placement: str = "data", repeated_first: bool | None = None,
                       options: FitOptions | None = None) -> CurveFit:
    """Closed (periodic, C^{p-1}) B-spline through every point.

    Args:
        points: ``B + (m, dim)`` in mm, ``dim >= 2``, each point once in order around the curve
            (or with the first repeated at the end; see the module docstring and
            ``repeated_first``). Needs ``m >= degree + 1`` distinct points.
        degree: ``p >= 1``.
        parametrization: ``"uniform"`` (the reference: unit spacing, knots ``t_i = i - p`` for
            odd ``p``), ``"chord"`` or ``"centripetal"``; the period is always ``m``.
        knot_placement: ``"data"`` or ``"averaging"``, see :func:`closed_breakpoints`.
        repeated_first: see the module docstring.
        options: :class:`~aortaiga.fitting.FitOptions` (solver, shape buckets); the direct
            solve of the cyclic banded ``m x m`` collocation system is a lineax LU with
            partial pivoting (no inverse is formed).

    Returns:
        :class:`CurveFit` with ``m`` segments, ``m`` distinct control points (net ``m + p``)
        and periodic knots of length ``m + 2p + 1`` on ``[0, m]``.

    Raises:
        FittingError: NaN, fewer than ``p + 1`` points, duplicate consecutive points, all
            points collinear, ambiguous closure, or a failed solve.
    """
    what = "interpolate_closed"
    p = check_degree(degree)
    check_parametrization(parametrization)
    options = fit_options(options, FitOptions, what)
    if knot_placement not in KNOT_PLACEMENTS:
        raise FittingError(f"knot_placement must be one of {KNOT_PLACEMENTS}, got {knot_placement!r}")
    flat, batch = _prepare_closed(points, p, repeated_first, what, p + 1)
    placement = np.asarray(KNOT_PLACEMENTS.index(knot_placement), dtype=np.int32)
    cfg = _InterpConfig(p, options.solver, options.linear_solver)
    fit = _fit_batch(_interp_batch, (flat,), (parametrization_index(parametrization), placement),
                     cfg, options)
    return raise_if_failed(unflatten_batch(fit, batch), what)


# --- least squares ---------------------------------------------------------------------------
def closed_lsq_system(D, w, t, knots, degree: int, smoothing, n_unique: int):
    """Rows of the weighted, smoothed closed least-squares problem (one section).

    Minimises ``sum_k w_k |C(t_k) - D_k|^2 / sum_k w_k + lambda * E`` with the bending energy
    ``E = int_0^1 |d^2 C / ds^2|^2 ds`` in the normalised parameter ``s = t / T`` (mm^2, so
    ``lambda`` is dimensionless; a circle of radius ``r`` has ``E = (2 pi)^4 r^2``). ``E`` is
    integrated exactly by ``max(p - 1, 1)`` Gauss points per span.

    Returns:
        ``(matrix (m + q, n), rhs (m + q, dim), A (m, n))``; ``q = 0`` when ``smoothing`` is
        ``None``.
    """
    p = int(degree)
    A = design_matrix(knots, p, t, periodic=True)
    sw = jnp.sqrt(w / jnp.sum(w))[:, None]
    rows, rhs = [sw * A], [sw * D]
    if smoothing is not None:
        period = knots[n_unique + p] - knots[p]
        bp = knots[p:n_unique + p + 1]
        q, wq = span_quadrature(bp, max(p - 1, 1))
        B2 = design_matrix(knots, p, q, n_derivs=2, periodic=True)[2]
        rows.append(jnp.sqrt(smoothing * period**3 * wq)[:, None] * B2)
        rhs.append(jnp.zeros((q.shape[0], D.shape[-1]), D.dtype))
    return jnp.concatenate(rows, axis=0), jnp.concatenate(rhs, axis=0), A


class ClosedLsqConfig(NamedTuple):
    """Static settings of a batched closed least-squares fit: ``n`` distinct control points,
    degree ``p`` and the :class:`FitOptions` solvers."""

    n: int
    p: int
    solver: object
    linear_solver: object
    n_project: int


class ClosedLsq(NamedTuple):
    """One section's closed least-squares fit: knots, data parameters ``t (m,)``, the stacked
    system ``M`` and data rows ``A`` of :func:`closed_lsq_system`, the distinct control points
    ``P (n, dim)``, the solve's success and its optimistix steps."""

    knots: jax.Array
    t: jax.Array
    M: jax.Array
    A: jax.Array
    P: jax.Array
    ok: jax.Array
    steps: jax.Array


def uniform_closed_lsq(D, w, mask, smoothing, parametrization, cfg: ClosedLsqConfig) -> ClosedLsq:
    """The least-squares fit of one section on the uniform knots ``t_i = i - p`` of ``[0, n]``."""
    n, p = cfg.n, cfg.p
    knots = jnp.asarray(uniform_periodic_knot_vector(n, p))  # t_i = i - p on [0, n]
    t = closed_parameters(D, parametrization, float(n), mask)
    M, R, A = closed_lsq_system(D, w, t, knots, p, smoothing, n)
    return ClosedLsq(knots, t, M, A, *solve_linear(M, R, cfg.solver, cfg.linear_solver))


def _approx_one(D, w, mask, smoothing, parametrization, cfg: ClosedLsqConfig):
    p = cfg.p
    knots, t, M, A, P, ok, steps = uniform_closed_lsq(D, w, mask, smoothing, parametrization, cfg)
    if smoothing is None:
        ok = ok & full_rank(M)
    resid = norm_safe(A @ P - D)
    rmax, rms = masked_residual_stats(resid, w)
    _, dist = project_closed(knots, p, P, D, t, cfg.n_project)
    dist = jnp.minimum(dist, resid)
    dmax, drms = masked_residual_stats(dist, w)
    net = jnp.concatenate([P, P[:p]], axis=0)
    return CurveFit(net, knots, t, rmax, rms, dmax, drms, ok, steps, p, True)


@eqx.filter_jit
def _approx_batch(D, w, mask, smoothing, parametrization, cfg: ClosedLsqConfig):
    return jax.vmap(lambda d, ww, mm: _approx_one(d, ww, mm, smoothing, parametrization, cfg))(
        D, w, mask)


def _pad_sections(sections: Sequence, repeated_first, p, what):
    """Ragged list of ``(m_i, dim)`` sections -> padded ``(b, M, dim)`` and mask ``(b, M)``."""
    host = []
    for i, s in enumerate(sections):
        a = np.asarray(as_points(s, min_dim=2))
        if a.ndim != 2:
            raise ShapeError(f"{what}: section {i} must have shape (m, dim), got {a.shape}")
        if resolve_repeated_first(a, repeated_first, f"{what} (section {i})"):
            a = a[:-1]
        check_points_host(a, closed=True, min_points=p + 1, what=f"{what} (section {i})")
        host.append(a)
    dims = {a.shape[1] for a in host}
    if len(dims) != 1:
        raise ShapeError(f"{what}: sections have different coordinate counts {sorted(dims)}")
    big = ragged_length(max(a.shape[0] for a in host))  # similar batches share a compilation
    out = np.zeros((len(host), big, dims.pop()))
    mask = np.zeros((len(host), big), dtype=bool)
    for i, a in enumerate(host):
        out[i, : a.shape[0]] = a
        out[i, a.shape[0]:] = a[-1]  # padding repeats a valid point (harmless, weight 0)
        mask[i, : a.shape[0]] = True
    return device_array(out), device_array(mask)


def approximate_closed(points, n_control: int, degree: int = 3, parametrization: str = "chord", *,
                       smoothing: float | None = None, weights=None,
                       repeated_first: bool | None = None,
                       options: FitOptions | None = None) -> CurveFit:
    """Closed least-squares B-spline with ``n_control`` distinct control points.

    The curve has ``n_control`` uniform segments on ``[0, n_control]`` (knots
    ``t_i = i - p``: every section of a batch shares the knot vector, which is what lofting
    needs). Data parameters are uniform / chord / centripetal, scaled to that period.

    Args:
        points: ``B + (m, dim)`` (same ``m`` for the batch), or a list of ``(m_i, dim)`` arrays
            with different ``m_i`` (padded and masked; see the module docstring).
        n_control: number of distinct control points ``n`` with ``p + 1 <= n``; without
            smoothing also ``n <= m``.
        degree: ``p``.
        parametrization: ``"uniform"``, ``"chord"`` (default) or ``"centripetal"``.
        smoothing: weight ``lambda >= 0`` of the bending energy (see :func:`closed_lsq_system`);
            ``None`` (default) leaves it out.
        weights: optional per-point weights ``B + (m,)``, ``>= 0``.
        repeated_first: see the module docstring.
        options: :class:`~aortaiga.fitting.FitOptions` (solver, foot-point steps of the
            distances, shape buckets); the direct solve is a lineax Cholesky of the normal
            equations of the stacked ``(m + q) x n`` matrix.

    Returns:
        :class:`CurveFit`: residuals at the data parameters and geometric distances.

    Raises:
        FittingError: bad points (see :func:`interpolate_closed`), ``n_control`` out of range,
            negative smoothing or weights, or a failed (singular) solve - e.g. when the data
            leave a knot span without points and no smoothing is given.
    """
    what = "approximate_closed"
    p = check_degree(degree)
    check_parametrization(parametrization)
    options = fit_options(options, FitOptions, what)
    n = int(n_control)
    if n < p + 1:
        raise FittingError(f"n_control={n} is too small for degree {p}: need at least {p + 1}")
    if isinstance(points, (list, tuple)) and len(points) and np.ndim(points[0]) == 2 and \
            len({np.shape(s)[0] for s in points}) > 1:
        flat, mask = _pad_sections(points, repeated_first, p, what)
        batch = (flat.shape[0],)
        if weights is not None:
            raise FittingError(f"{what}: weights are not supported with ragged sections")
        w = np.asarray(mask, dtype=np.float64)
        counts = np.sum(np.asarray(mask), axis=1)
    else:
        flat, batch = _prepare_closed(points, p, repeated_first, what, p + 1)
        mask = device_array(np.ones(flat.shape[:2], dtype=bool))
        w = prepare_weights(weights, flat, batch, what)
        counts = np.full(flat.shape[0], flat.shape[1])
    lam = prepare_smoothing(smoothing, what)
    if lam is None and np.any(counts < n):
        raise FittingError(
            f"{what}: {int(counts.min())} points cannot determine {n} control points; use "
            "n_control <= number of points, or add smoothing"
        )
    cfg = ClosedLsqConfig(n, p, options.solver, options.linear_solver, int(options.n_project))
    fit = _fit_batch(_approx_batch, (flat, w, mask), (lam, parametrization_index(parametrization)),
                     cfg, options)
    return raise_if_failed(unflatten_batch(fit, batch), what)
