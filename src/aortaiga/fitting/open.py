"""Open-curve interpolation and least squares (clamped knot vectors), e.g. for centerlines and
for the columns of a lofted surface.

Parameters are uniform, chord-length or centripetal on ``[0, 1]`` (The NURBS Book eqs.
9.3-9.6), or given by the caller. Knots: averaging for interpolation (eq. 9.8), the
"every span holds a parameter" placement of eqs. 9.68-9.69 for least squares. Points
``B + (m, dim)`` (any ``dim >= 1``) are fitted in one jitted, vmapped call.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..errors import FittingError, ShapeError
from ..splines.basis import design_matrix
from ._common import (
    CurveFit,
    as_points,
    full_rank,
    check_degree,
    check_parametrization,
    check_points_host,
    is_concrete,
    masked_residual_stats,
    norm_safe,
    open_parameters,
    parametrization_index,
    prepare_smoothing,
    prepare_weights,
    project_points,
    raise_if_failed,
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


def averaging_knots(params: jax.Array, degree: int) -> jax.Array:
    """Clamped knots for interpolation at ``params`` (The NURBS Book eq. 9.8).

    ``params``: ``(..., m)`` increasing from 0 to 1 -> knots ``(..., m + p + 1)`` with interior
    knots ``u_{j+p} = (1/p) sum_{i=j}^{j+p-1} t_i``, ``j = 1 .. m - p - 1``.
    """
    p = int(degree)
    m = params.shape[-1]
    j = np.arange(1, m - p)
    idx = j[:, None] + np.arange(p)[None, :]
    inner = jnp.mean(params[..., idx], axis=-1)
    lead = params.shape[:-1]
    zeros = jnp.zeros(lead + (p + 1,), params.dtype)
    return jnp.concatenate([zeros, inner, zeros + 1.0], axis=-1)


def approximation_knots(params: jax.Array, n_control: int, degree: int) -> jax.Array:
    """Clamped knots for least squares with ``n_control`` control points (The NURBS Book eqs.
    9.68-9.69): with ``d = m / (n - p)``, ``u_{p+j} = (1 - a) t_{i-1} + a t_i``,
    ``i = floor(j d)``, ``a = j d - i``, ``j = 1 .. n - p - 1``; every knot span then contains
    at least one parameter (Schoenberg-Whitney), so the normal equations are positive definite.

    ``params``: ``(..., m)`` on ``[0, 1]`` -> knots ``(..., n + p + 1)``.
    """
    p, n = int(degree), int(n_control)
    m = params.shape[-1]
    d = m / (n - p)
    j = np.arange(1, n - p)
    i = np.floor(j * d).astype(int)
    a = j * d - i
    inner = (1.0 - a) * params[..., i - 1] + a * params[..., i]
    zeros = jnp.zeros(params.shape[:-1] + (p + 1,), params.dtype)
    return jnp.concatenate([zeros, inner, zeros + 1.0], axis=-1)


def _prepare_open(points, parameters, what, min_points):
    pts = as_points(points, min_dim=1)
    batch = tuple(pts.shape[:-2])
    flat = pts.reshape((-1,) + tuple(pts.shape[-2:]))
    prm = None
    if parameters is not None:
        prm = jnp.asarray(parameters, dtype=jnp.float64)
        prm = jnp.broadcast_to(prm, batch + flat.shape[1:2]).reshape(flat.shape[:2])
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


def _params(D, prm, parametrization):
    return open_parameters(D, parametrization) if prm is None else prm


def _interp_one(D, prm, p, parametrization, solver, linear_solver):
    t = _params(D, prm, parametrization)
    U = averaging_knots(t, p)
    A = design_matrix(U, p, t)  # (m, m), banded
    P, ok, steps = solve_linear(A, D, solver, linear_solver)
    resid = norm_safe(A @ P - D)
    rmax, rms = masked_residual_stats(resid, None)
    return CurveFit(P, U, t, rmax, rms, rmax, rms, ok, steps, p, False)


@eqx.filter_jit
def _interp_batch(D, prm, p, parametrization, solver, linear_solver):
    if prm is None:
        return jax.vmap(lambda d: _interp_one(d, None, p, parametrization, solver, linear_solver))(D)
    return jax.vmap(lambda d, t: _interp_one(d, t, p, parametrization, solver, linear_solver))(D, prm)


def interpolate_open(points, degree: int = 3, parametrization: str = "chord", *,
                     parameters=None, solver=None, linear_solver=None) -> CurveFit:
    """Open (clamped) B-spline through every point, end points included.

    Args:
        points: ``B + (m, dim)`` in mm, ``m >= degree + 1``, no duplicate consecutive points.
        degree: ``p``.
        parametrization: ``"uniform"``, ``"chord"`` (default) or ``"centripetal"``.
        parameters: optional ``B + (m,)`` (or ``(m,)`` shared) parameters increasing from 0
            to 1, overriding ``parametrization`` (e.g. the averaged ones of a surface).
        solver: ``None`` for a direct lineax LU solve of the banded ``m x m`` system, or an
            optimistix least-squares solver (implicit adjoint).
        linear_solver: lineax solver of the direct solve.

    Returns:
        :class:`CurveFit` with ``m`` control points and averaging knots (eq. 9.8) on ``[0, 1]``.
    """
    p = check_degree(degree)
    check_parametrization(parametrization)
    flat, prm, batch = _prepare_open(points, parameters, "interpolate_open", p + 1)
    fit = _interp_batch(flat, prm, p, parametrization_index(parametrization), solver,
                        linear_solver)
    return raise_if_failed(unflatten_batch(fit, batch), "interpolate_open")


def _approx_one(D, w, prm, smoothing, n, p, parametrization, fix_ends, solver, linear_solver,
                n_project):
    t = _params(D, prm, parametrization)
    U = approximation_knots(t, n, p)
    A = design_matrix(U, p, t)  # (m, n)
    sw = jnp.sqrt(w / jnp.sum(w))[:, None]
    rows, rhs = [sw * A], [sw * D]
    if smoothing is not None:
        q, wq = span_quadrature(U[p:n + 1], max(p - 1, 1))
        B2 = design_matrix(U, p, q, n_derivs=2)[2]
        rows.append(jnp.sqrt(smoothing * wq)[:, None] * B2)
        rhs.append(jnp.zeros((q.shape[0], D.shape[-1]), D.dtype))
    M = jnp.concatenate(rows, axis=0)
    R = jnp.concatenate(rhs, axis=0)
    if fix_ends:
        # P_0 = D_0 and P_{n-1} = D_{m-1} (The NURBS Book A9.7); solve for the interior ones.
        R = R - M[:, :1] * D[:1] - M[:, -1:] * D[-1:]
        X, ok, steps = solve_linear(M[:, 1:-1], R, solver, linear_solver)
        P = jnp.concatenate([D[:1], X, D[-1:]], axis=0)
    else:
        P, ok, steps = solve_linear(M, R, solver, linear_solver)
    if smoothing is None:
        ok = ok & full_rank(M)
    resid = norm_safe(A @ P - D)
    rmax, rms = masked_residual_stats(resid, w)
    _, dist = project_points(U, p, P, D, t, periodic=False, n_iter=n_project)
    dist = jnp.minimum(dist, resid)
    dmax, drms = masked_residual_stats(dist, w)
    return CurveFit(P, U, t, rmax, rms, dmax, drms, ok, steps, p, False)


@eqx.filter_jit
def _approx_batch(D, w, prm, smoothing, n, p, parametrization, fix_ends, solver, linear_solver,
                  n_project):
    args = (smoothing, n, p, parametrization, fix_ends, solver, linear_solver, n_project)
    if prm is None:
        return jax.vmap(lambda d, ww: _approx_one(d, ww, None, *args))(D, w)
    return jax.vmap(lambda d, ww, t: _approx_one(d, ww, t, *args))(D, w, prm)


def approximate_open(points, n_control: int, degree: int = 3, parametrization: str = "chord", *,
                     parameters=None, smoothing: float | None = None, weights=None,
                     fix_ends: bool = True, solver=None, linear_solver=None,
                     n_project: int = 0) -> CurveFit:
    """Open (clamped) least-squares B-spline with ``n_control`` control points.

    Minimises ``sum_k w_k |C(t_k) - D_k|^2 / sum_k w_k + lambda int_0^1 |C''(u)|^2 du``
    (the bending energy in mm^2, integrated exactly by Gauss quadrature per span).

    Args:
        points: ``B + (m, dim)`` in mm.
        n_control: ``n`` with ``p + 1 <= n <= m`` (``n >= 3`` with ``fix_ends``).
        degree, parametrization, parameters: as :func:`interpolate_open`.
        smoothing: ``lambda >= 0`` or ``None`` (no energy term).
        weights: optional per-point weights ``B + (m,)`` ``>= 0``.
        fix_ends: the curve starts at the first and ends at the last point exactly (The NURBS
            Book A9.7); otherwise they are fitted like the others.
        solver: ``None`` (direct lineax Cholesky of the normal equations) or an optimistix
            least-squares solver.
        linear_solver: lineax solver of the direct solve.
        n_project: Newton steps of the foot-point projection behind ``distance_max/rms``
            (default 0: the distances are then the residuals, an upper bound; 3-4 steps give
            the geometric distances to round-off from this start, at about 3x the fit's cost).

    Returns:
        :class:`CurveFit` with knots from eqs. 9.68-9.69 on ``[0, 1]``.
    """
    p = check_degree(degree)
    check_parametrization(parametrization)
    n = int(n_control)
    what = "approximate_open"
    if n < p + 1 or (fix_ends and n < 3):
        raise FittingError(
            f"{what}: n_control={n} is too small for degree {p}"
            + (" with fixed ends (need at least 3)" if fix_ends and n < 3 else f" (need {p + 1})")
        )
    flat, prm, batch = _prepare_open(points, parameters, what, p + 1)
    if flat.shape[1] < n:
        raise FittingError(
            f"{what}: {flat.shape[1]} points cannot determine {n} control points; use "
            "n_control <= number of points (or interpolate_open)"
        )
    w = prepare_weights(weights, flat, batch, what)
    lam = prepare_smoothing(smoothing, what)
    fit = _approx_batch(flat, w, prm, lam, n, p, parametrization_index(parametrization),
                        bool(fix_ends), solver,
                        linear_solver, int(n_project))
    return raise_if_failed(unflatten_batch(fit, batch), what)
