"""Open-curve interpolation and least squares (clamped knot vectors), e.g. for centerlines and
for the columns of a lofted surface.

Parameters are uniform, chord-length or centripetal on ``[0, 1]`` (The NURBS Book eqs.
9.3-9.6), or given by the caller. Knots: averaging for interpolation (eq. 9.8), the
"every span holds a parameter" placement of eqs. 9.68-9.69 for least squares. Points
``B + (m, dim)`` (any ``dim >= 1``) are fitted in one jitted, vmapped call.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._config import device_array, host_or_traced
from ..errors import FittingError, ShapeError
from ..splines.basis import design_matrix
from ._bucket import batch_bucket, bucket_size, pad_points
from ._common import (
    CurveFit,
    FitOptions,
    OpenFitOptions,
    _chords,
    as_points,
    full_rank,
    check_degree,
    check_parametrization,
    check_points_host,
    fit_options,
    is_concrete,
    masked_residual_stats,
    norm_safe,
    open_parameters,
    parametrization_index,
    prepare_smoothing,
    prepare_weights,
    project_points,
    raise_if_failed,
    run_batch,
    solve_linear,
    span_quadrature,
    unflatten_batch,
)

__all__ = [
    "interpolate_open",
    "approximate_open",
    "averaging_knots",
    "approximation_knots",
]


def averaging_knots(params: jax.Array, degree: int, count=None) -> jax.Array:
    """Clamped knots for interpolation at ``params`` (The NURBS Book eq. 9.8).

    ``params``: ``(..., m)`` increasing from 0 to 1 -> knots ``(..., m + p + 1)`` with interior
    knots ``u_{j+p} = (1/p) sum_{i=j}^{j+p-1} t_i``, ``j = 1 .. m - p - 1``.

    ``count`` (optional, may be traced): only the first ``count`` parameters are data, the
    rest padding (``= 1``); the knots are then those of the ``count`` data followed by
    ``m - count`` extra knots at 1, so the padded basis functions vanish on ``[0, 1]``.
    """
    p = int(degree)
    m = params.shape[-1]
    j = np.arange(1, m - p)
    idx = j[:, None] + np.arange(p)[None, :]
    inner = jnp.mean(params[..., idx], axis=-1)
    if count is not None:
        inner = jnp.where(j <= count - p - 1, inner, 1.0)
    lead = params.shape[:-1]
    zeros = jnp.zeros(lead + (p + 1,), params.dtype)
    return jnp.concatenate([zeros, inner, zeros + 1.0], axis=-1)


def approximation_knots(params: jax.Array, n_control: int, degree: int, count=None,
                        n_valid=None) -> jax.Array:
    """Clamped knots for least squares with ``n_control`` control points (The NURBS Book eqs.
    9.68-9.69): with ``d = m / (n - p)``, ``u_{p+j} = (1 - a) t_{i-1} + a t_i``,
    ``i = floor(j d)``, ``a = j d - i``, ``j = 1 .. n - p - 1``; every knot span then contains
    at least one parameter (Schoenberg-Whitney), so the normal equations are positive definite.

    ``params``: ``(..., m)`` on ``[0, 1]`` -> knots ``(..., n + p + 1)``.

    ``count``, ``n_valid`` (optional, may be traced, for padded shapes): only the first
    ``count`` parameters are data and only the first ``n_valid <= n`` functions are wanted;
    the knots are those of that fit followed by ``n - n_valid`` extra knots at 1.
    """
    p, n = int(degree), int(n_control)
    m = params.shape[-1]
    j = np.arange(1, n - p)
    if count is None and n_valid is None:
        d = m / (n - p)
        i = np.floor(j * d).astype(int)
        a = j * d - i
        inner = (1.0 - a) * params[..., i - 1] + a * params[..., i]
    else:
        mm = m if count is None else count
        nn = n if n_valid is None else n_valid
        d = jnp.asarray(mm, jnp.float64) / (jnp.asarray(nn, jnp.float64) - p)  # not int32 / int32
        i = jnp.floor(j * d).astype(jnp.int32)
        a = j * d - i
        i = jnp.clip(i, 1, m - 1)
        inner = (1.0 - a) * jnp.take(params, i - 1, axis=-1) + a * jnp.take(params, i, axis=-1)
        inner = jnp.where(j <= nn - p - 1, inner, 1.0)
    zeros = jnp.zeros(params.shape[:-1] + (p + 1,), params.dtype)
    return jnp.concatenate([zeros, inner, zeros + 1.0], axis=-1)


def _prepare_open(points, parameters, what, min_points):
    pts = as_points(points, min_dim=1)
    batch = tuple(pts.shape[:-2])
    flat = host_or_traced(pts, lambda a: a.reshape((-1,) + tuple(a.shape[-2:])))
    prm = None
    if parameters is not None:
        shape = flat.shape[:2]

        def broadcast(a):
            xp = np if isinstance(a, np.ndarray) else jnp
            return xp.broadcast_to(a, batch + shape[1:]).reshape(shape)

        prm = host_or_traced(device_array(parameters, dtype=np.float64), broadcast)
    if is_concrete(flat):
        host = np.asarray(flat)
        if host.shape[0] == 0:
            raise ShapeError(f"{what}: empty batch")
        check_points_host(host, closed=False, min_points=min_points, what=what)
    if prm is not None and is_concrete(prm):
        h = np.asarray(prm)
        if not (np.all(np.isfinite(h)) and np.all(np.diff(h, axis=-1) > 0)
                and np.allclose(h[:, 0], 0.0, atol=1e-12) and np.allclose(h[:, -1], 1.0, atol=1e-12)):
            raise FittingError(
                f"{what}: parameters must increase strictly from 0 to 1, one per point"
            )
    return flat, prm, batch


def _params(D, prm, parametrization, count=None):
    """Given parameters, or those of the first ``count`` points (the rest padding, ``t = 1``)."""
    if prm is not None:
        return prm
    if count is None:
        return open_parameters(D, parametrization)
    valid = jnp.arange(D.shape[0]) < count
    d = _chords(D, parametrization, closed=False, mask=valid)
    cum = jnp.concatenate([jnp.zeros((1,), d.dtype), jnp.cumsum(d)])
    return cum / cum[-1]


class _InterpConfig(NamedTuple):
    """Static settings of a batched open interpolation (see :class:`FitOptions`)."""

    p: int
    solver: object
    linear_solver: object


def _interp_one(D, prm, count, parametrization, cfg: _InterpConfig):
    # ``count``: the first ``count`` of the ``M`` points are data, the rest padding (bucketed
    # shapes, aortaiga.fitting._bucket). The padded unknowns get identity rows (value 0) and
    # their basis functions vanish on [0, 1], so the data's solution is exactly the unpadded one.
    p = cfg.p
    M = D.shape[0]
    valid = jnp.arange(M) < (M if count is None else count)
    t = _params(D, prm, parametrization, count)
    U = averaging_knots(t, p, count)
    A = design_matrix(U, p, t)  # (M, M), banded
    A = jnp.where(valid[:, None], A, jnp.eye(M, dtype=A.dtype))
    rhs = jnp.where(valid[:, None], D, 0.0)
    P, ok, steps = solve_linear(A, rhs, cfg.solver, cfg.linear_solver)
    resid = norm_safe(A @ P - rhs)
    rmax, rms = masked_residual_stats(resid, valid.astype(D.dtype))
    return CurveFit(P, U, t, rmax, rms, rmax, rms, ok, steps, p, False)


@eqx.filter_jit
def _interp_batch(D, prm, count, parametrization, cfg: _InterpConfig):
    if prm is None:
        return jax.vmap(lambda d: _interp_one(d, None, count, parametrization, cfg))(D)
    return jax.vmap(lambda d, t: _interp_one(d, t, count, parametrization, cfg))(D, prm)


def _unpad(fit: CurveFit, b: int, m: int, n: int, p: int) -> CurveFit:
    """The first ``b`` members, ``m`` points and ``n`` control points of a padded fit (on the
    host: an eager slice of a device array would compile once per shape)."""
    h = lambda x: np.asarray(x)  # noqa: E731
    return CurveFit(
        device_array(h(fit.control_points)[:b, :n]), device_array(h(fit.knots)[:b, : n + p + 1]),
        device_array(h(fit.parameters)[:b, :m]),
        *(device_array(h(x)[:b]) for x in (fit.residual_max, fit.residual_rms, fit.distance_max,
                                          fit.distance_rms, fit.success, fit.num_steps)),
        fit.degree, False,
    )


def _can_bucket(options: FitOptions, *arrays) -> bool:
    """Whether to pad to shape buckets: asked for, and every (non-``None``) input concrete."""
    return bool(options.bucket) and all(x is None or is_concrete(x) for x in arrays)


def interpolate_open(points, degree: int = 3, parametrization: str = "chord", *,
                     parameters=None, options: FitOptions | None = None) -> CurveFit:
    """Open (clamped) B-spline through every point, end points included.

    Args:
        points: ``B + (m, dim)`` in mm, ``m >= degree + 1``, no duplicate consecutive points.
        degree: ``p``.
        parametrization: ``"uniform"``, ``"chord"`` (default) or ``"centripetal"``.
        parameters: optional ``B + (m,)`` (or ``(m,)`` shared) parameters increasing from 0
            to 1, overriding ``parametrization`` (e.g. the averaged ones of a surface).
        options: :class:`~aortaiga.fitting.FitOptions` (solver, shape buckets); the direct
            solve is a lineax LU of the banded ``m x m`` system.

    Returns:
        :class:`CurveFit` with ``m`` control points and averaging knots (eq. 9.8) on ``[0, 1]``.
    """
    what = "interpolate_open"
    p = check_degree(degree)
    check_parametrization(parametrization)
    options = fit_options(options, FitOptions, what)
    flat, prm, batch = _prepare_open(points, parameters, what, p + 1)
    cfg = _InterpConfig(p, options.solver, options.linear_solver)
    kind = parametrization_index(parametrization)
    b, m = flat.shape[:2]
    if _can_bucket(options, flat, prm):
        # bucketed batch and point counts (aortaiga.fitting._bucket): exact, see _interp_one
        D, prm_p, _ = pad_points(flat, prm, None, bucket_size(m), batch_bucket(b, options.coarse_batches))
        fit = run_batch(_interp_batch, (D, prm_p, np.asarray(m, dtype=np.int32), kind), cfg,
                        p, False)
        fit = _unpad(fit, b, m, m, p)
    else:
        fit = run_batch(_interp_batch, (flat, prm, None, kind), cfg, p, False)
    return raise_if_failed(unflatten_batch(fit, batch), what)


class _ApproxConfig(NamedTuple):
    """Static settings of a batched open least-squares fit: ``n`` control points (padded
    count), degree ``p``, energy order, fixed ends and the :class:`OpenFitOptions` solvers."""

    n: int
    p: int
    order: int
    fix_ends: bool
    solver: object
    linear_solver: object
    n_project: int


def _open_lsq_rows(D, w, A, U, smoothing, cfg: _ApproxConfig):
    """Stacked rows ``(M, R)`` of the weighted data term and (with ``smoothing``) the energy."""
    n, p, order = cfg.n, cfg.p, cfg.order
    sw = jnp.sqrt(w / jnp.sum(w))[:, None]
    rows, rhs = [sw * A], [sw * D]
    if smoothing is not None:
        # Gauss with p - order + 1 points per span integrates (C^(order))^2 exactly
        q, wq = span_quadrature(U[p:n + 1], max(p - order + 1, 1))
        Bk = design_matrix(U, p, q, n_derivs=order)[order]
        rows.append(jnp.sqrt(smoothing * wq)[:, None] * Bk)
        rhs.append(jnp.zeros((q.shape[0], D.shape[-1]), D.dtype))
    return jnp.concatenate(rows, axis=0), jnp.concatenate(rhs, axis=0)


def _solve_exact(M, R, D, cfg: _ApproxConfig):
    """``(P, ok, steps, matrix)`` of an unpadded system; with ``fix_ends``
    ``P_0 = D_0`` and ``P_{n-1} = D_{m-1}`` (The NURBS Book A9.7), the interior ones solved."""
    if cfg.fix_ends:
        R = R - M[:, :1] * D[:1] - M[:, -1:] * D[-1:]
        X, ok, steps = solve_linear(M[:, 1:-1], R, cfg.solver, cfg.linear_solver)
        return jnp.concatenate([D[:1], X, D[-1:]], axis=0), ok, steps, M
    P, ok, steps = solve_linear(M, R, cfg.solver, cfg.linear_solver)
    return P, ok, steps, M


def _solve_padded(M, R, D, count, n_valid, cfg: _ApproxConfig):
    """``(P, ok, steps, matrix)`` of a padded system: unknowns past ``n_valid`` (and, with
    ``fix_ends``, the end ones) are fixed by identity rows."""
    n = cfg.n
    k = jnp.arange(n)
    last = n - 1 if n_valid is None else n_valid - 1
    fixed = k > last
    value = jnp.zeros((n, D.shape[-1]), D.dtype)
    if cfg.fix_ends:  # the same A9.7 ends, as fixed unknowns
        d_last = D[-1] if count is None else jnp.take(D, count - 1, axis=0)
        fixed = fixed | (k == 0) | (k == last)
        value = jnp.where((k == 0)[:, None], D[0], jnp.where((k == last)[:, None], d_last, value))
    R = R - M @ (value * fixed[:, None])
    M = jnp.where(fixed[None, :], 0.0, M)
    eye = jnp.where(fixed[:, None] & (k[:, None] == k[None, :]), 1.0, 0.0)
    M = jnp.concatenate([M, eye], axis=0)
    R = jnp.concatenate([R, value * fixed[:, None]], axis=0)
    P, ok, steps = solve_linear(M, R, cfg.solver, cfg.linear_solver)
    return P, ok, steps, M


def _approx_one(D, w, prm, count, n_valid, smoothing, parametrization, cfg: _ApproxConfig):
    # Padded shapes (aortaiga.fitting._bucket): the first ``count`` points are data (the rest
    # have weight 0) and the first ``n_valid`` of the ``n`` unknowns are wanted; the others'
    # basis functions vanish on [0, 1] and identity rows fix them at 0, so the data's solution
    # is exactly the unpadded one. ``count``/``n_valid`` None: no padding.
    n, p = cfg.n, cfg.p
    t = _params(D, prm, parametrization, count)
    padded = count is not None or n_valid is not None
    U = approximation_knots(t, n, p, count, n_valid) if padded else approximation_knots(t, n, p)
    A = design_matrix(U, p, t)  # (m, n)
    M, R = _open_lsq_rows(D, w, A, U, smoothing, cfg)
    if padded:
        P, ok, steps, M = _solve_padded(M, R, D, count, n_valid, cfg)
    else:
        P, ok, steps, M = _solve_exact(M, R, D, cfg)
    if smoothing is None:
        ok = ok & full_rank(M)
    resid = norm_safe(A @ P - D)
    rmax, rms = masked_residual_stats(resid, w)
    _, dist = project_points(U, p, P, D, t, periodic=False, n_iter=cfg.n_project)
    dist = jnp.minimum(dist, resid)
    dmax, drms = masked_residual_stats(dist, w)
    return CurveFit(P, U, t, rmax, rms, dmax, drms, ok, steps, p, False)


@eqx.filter_jit
def _approx_batch(D, w, prm, count, n_valid, smoothing, parametrization, cfg: _ApproxConfig):
    args = (count, n_valid, smoothing, parametrization, cfg)
    if prm is None:
        return jax.vmap(lambda d, ww: _approx_one(d, ww, None, *args))(D, w)
    return jax.vmap(lambda d, ww, t: _approx_one(d, ww, t, *args))(D, w, prm)


def _check_n_control(n: int, p: int, fix_ends: bool, what: str) -> None:
    if n < p + 1 or (fix_ends and n < 3):
        raise FittingError(
            f"{what}: n_control={n} is too small for degree {p}"
            + (" with fixed ends (need at least 3)" if fix_ends and n < 3 else f" (need {p + 1})")
        )


def approximate_open(points, n_control: int, degree: int = 3, parametrization: str = "chord", *,
                     parameters=None, smoothing: float | None = None, weights=None,
                     options: OpenFitOptions | FitOptions | None = None) -> CurveFit:
    """Open (clamped) least-squares B-spline with ``n_control`` control points.

    Minimises ``sum_k w_k |C(t_k) - D_k|^2 / sum_k w_k + lambda int_0^1 |C^(k)(u)|^2 du``
    with ``k = options.smoothing_order``: ``k = 2`` the bending energy (in mm^2, per unit
    parameter), ``k = 3`` the energy of the change of curvature, which leaves a curve of slowly
    varying curvature (an arc) nearly unbiased and damps a short hook (P-splines, Eilers & Marx
    1996, in their continuous form); integrated exactly by Gauss quadrature per span.

    Args:
        points: ``B + (m, dim)`` in mm.
        n_control: ``n`` with ``p + 1 <= n <= m`` (``n >= 3`` with ``fix_ends``).
        degree, parametrization, parameters: as :func:`interpolate_open`.
        smoothing: ``lambda >= 0`` or ``None`` (no energy term).
        weights: optional per-point weights ``B + (m,)`` ``>= 0``.
        options: :class:`~aortaiga.fitting.OpenFitOptions` (fixed ends, energy order, solver,
            shape buckets); a plain :class:`~aortaiga.fitting.FitOptions` keeps the defaults
            of the others.

    Returns:
        :class:`CurveFit` with knots from eqs. 9.68-9.69 on ``[0, 1]``.
    """
    what = "approximate_open"
    p = check_degree(degree)
    check_parametrization(parametrization)
    options = fit_options(options, OpenFitOptions, what)
    n = int(n_control)
    _check_n_control(n, p, options.fix_ends, what)
    flat, prm, batch = _prepare_open(points, parameters, what, p + 1)
    if flat.shape[1] < n:
        raise FittingError(
            f"{what}: {flat.shape[1]} points cannot determine {n} control points; use "
            "n_control <= number of points (or interpolate_open)"
        )
    w = np.ones(flat.shape[:2]) if weights is None else prepare_weights(weights, flat, batch, what)
    lam = prepare_smoothing(smoothing, what)
    if not 1 <= options.smoothing_order <= p:
        raise FittingError(f"{what}: smoothing_order must be between 1 and the degree {p}, got "
                           f"{options.smoothing_order!r}")
    b, m = flat.shape[:2]
    kind = parametrization_index(parametrization)
    cfg = _ApproxConfig(n, p, int(options.smoothing_order), bool(options.fix_ends),
                        options.solver, options.linear_solver, int(options.n_project))
    if _can_bucket(options, flat, w, prm):
        # Bucketed batch, point and control-point counts (aortaiga.fitting._bucket), exact (see
        # _approx_one). The foot-point projection's step bound depends on the knot count, so
        # with n_project > 0 the control-point count is kept exact.
        D, prm_p, w_p = pad_points(flat, prm, w, bucket_size(m), batch_bucket(b, options.coarse_batches))
        cfg = cfg._replace(n=bucket_size(n) if cfg.n_project == 0 else n)
        fit = run_batch(_approx_batch, (D, w_p, prm_p, np.asarray(m, dtype=np.int32),
                                        np.asarray(n, dtype=np.int32), lam, kind), cfg, p, False)
        fit = _unpad(fit, b, m, n, p)
    else:
        fit = run_batch(_approx_batch, (flat, w, prm, None, None, lam, kind), cfg, p, False)
    return raise_if_failed(unflatten_batch(fit, batch), what)
