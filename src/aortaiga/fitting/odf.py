"""Orthogonal-distance (geometric) fitting of closed curves: parameter correction.

Least squares at fixed data parameters (:func:`~aortaiga.fitting.approximate_closed`) minimises
the distance of each point to the curve point *at its assigned parameter*; when the
parametrization is off (noisy or unevenly spaced data) that pulls the curve tangentially and
leaves it further from the true shape than the noise warrants. Orthogonal-distance fitting also
moves every data parameter ``t_k`` so that ``C(t_k)`` is the foot point of ``D_k``: it
minimises the sum of squared *geometric* distances (Hoschek 1988 "intrinsic
parametrization"; Wang, Pottmann & Liu 2006 call this the point-distance-minimisation step).

The structure is exploited, not a dense joint solve over ``(P, t)``: given the parameters the
control points are the solution of a small linear least-squares problem, and given the control
points the parameters are independent one-dimensional foot-point problems. The fit is posed as
one ``optimistix.fixed_point`` problem:

* **Alternation** (``solver`` an ``optimistix.AbstractFixedPointSolver``, default
  ``optx.FixedPointIteration``): the fixed point of ``(P, t) -> (P', t')`` where ``t'`` are the
  foot points of the data on the current curve (a few safeguarded Newton steps per point,
  independent of each other) and ``P'`` solves one *linear* least-squares problem: the
  tangent-distance step (Blake & Isard; Wang, Pottmann & Liu 2006) that penalises the normal
  part of each error fully and the tangential part with a small weight ``alpha``. Plain
  alternation (``alpha = 1``, point-distance minimisation) converges only linearly - measured:
  not converged after 1000 iterations on 40 noisy ellipse points - because the parameters and
  the control points are coupled along the curve; the tangent-distance step removes most of
  that coupling; with ``anchor_weight = 0`` its fixed points are exactly the stationary points
  of the geometric objective (at a foot point the error is normal to the curve), with the
  anchor those of the anchored objective below.
* **Not implemented**: Newton-type solvers (variable projection, Golub & Pereyra 1973, with
  ``optx.LevenbergMarquardt`` over the parameters). Tried: differentiating the inner lineax
  least-squares solve inside the Levenberg-Marquardt Jacobian raised lineax non-finite-input
  errors on nearly rank-deficient trial steps; such solvers raise ``NotImplementedError``.

Regularization: every parameter is softly anchored to its start value (``anchor_weight``),
which removes the near-free sliding of the parameters along the curve (a near-null direction that otherwise stalls
the iteration and drifts spans away from the data), and the optional bending energy
(``smoothing``) keeps spans without data well posed. Gradients with respect to the data use
optimistix's implicit adjoint at the solution.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx

from ..errors import FittingError
from ..splines.basis import design_matrix
from ..splines.knots import uniform_periodic_knot_vector
from ._common import (
    CurveFit,
    check_degree,
    check_parametrization,
    closed_parameters,
    parametrization_index,
    prepare_smoothing,
    prepare_weights,
    masked_residual_stats,
    norm_safe,
    project_points,
    raise_if_failed,
    solve_linear,
    unflatten_batch,
)
from .closed import _prepare_closed, closed_lsq_system

__all__ = ["fit_orthogonal_closed"]


def _tangent_distance_step(D, w, lam, t, P, knots, p, n, alpha, linear_solver):
    """One tangent-distance Gauss-Newton step for the control points (Blake & Isard 1998;
    Wang, Pottmann & Liu 2006, "TDM"): with foot parameters ``t`` of the current curve and its
    unit tangents ``T_k``, minimise ``sum_k w_k |G_k (C(t_k) - D_k)|^2 + lambda E`` with
    ``G_k^T G_k = I - (1 - alpha) T_k T_k^T`` (normal error in full, tangential error with weight
    ``alpha``). The step is a linear least-squares problem in ``vec(P)`` (``n dim`` unknowns)."""
    dim = D.shape[-1]
    B = design_matrix(knots, p, t, n_derivs=1, periodic=True)  # (2, m, n)
    A, A1 = B[0], B[1]
    tan = A1 @ P
    tan = tan / jnp.maximum(norm_safe(tan), 1e-300)[:, None]
    eye = jnp.eye(dim)
    G = eye - (1.0 - jnp.sqrt(alpha)) * tan[:, :, None] * tan[:, None, :]  # (m, dim, dim)
    sw = jnp.sqrt(w / jnp.sum(w))
    # rows (k, a), columns (j, b): sw_k G_k[a, b] A[k, j]
    rows = (sw[:, None, None, None] * G[:, :, None, :] * A[:, None, :, None]).reshape(
        D.shape[0] * dim, n * dim)
    rhs = (sw[:, None] * jnp.einsum("kab,kb->ka", G, D)).reshape(-1)
    mats, vecs = [rows], [rhs]
    if lam is not None:
        M_s, _, _ = closed_lsq_system(D, w, t, knots, p, lam, n)
        B2 = M_s[D.shape[0]:]  # the smoothing rows (q, n)
        mats.append(jnp.kron(B2, eye))
        vecs.append(jnp.zeros(B2.shape[0] * dim, D.dtype))
    M = jnp.concatenate(mats, axis=0)
    R = jnp.concatenate(vecs, axis=0)[:, None]
    x, ok, _ = solve_linear(M, R, None, linear_solver)
    return x[:, 0].reshape(n, dim), ok


def _odf_one(D, w, lam, alpha, mu, n, p, parametrization, solver, linear_solver, max_steps, n_project):
    knots = jnp.asarray(uniform_periodic_knot_vector(n, p))
    t0 = closed_parameters(D, parametrization, float(n))
    M0, R0, _ = closed_lsq_system(D, w, t0, knots, p, lam, n)
    P0, _, _ = solve_linear(M0, R0, None, linear_solver)  # the plain least-squares start

    def step(y, args):
        P, t = y
        t_new, _ = project_points(knots, p, P, D, t, periodic=True, n_iter=n_project,
                                  anchor=t0 if mu is not None else None, anchor_weight=mu)
        P_new, _ = _tangent_distance_step(D, w, lam, t_new, P, knots, p, n, alpha, linear_solver)
        return P_new, t_new

    sol = optx.fixed_point(step, solver, (P0, t0), max_steps=max_steps,
                           adjoint=optx.ImplicitAdjoint(), throw=False)
    P, t = sol.value
    t, _ = project_points(knots, p, P, D, t, periodic=True, n_iter=n_project)
    ok = jnp.all(jnp.isfinite(P))
    A = design_matrix(knots, p, t, periodic=True)
    resid = norm_safe(A @ P - D)
    rmax, rms = masked_residual_stats(resid, w)
    _, dist = project_points(knots, p, P, D, t, periodic=True, n_iter=n_project)
    dist = jnp.minimum(dist, resid)
    dmax, drms = masked_residual_stats(dist, w)
    ok = ok & (sol.result == optx.RESULTS.successful)
    net = jnp.concatenate([P, P[:p]], axis=0)
    steps = jnp.asarray(sol.stats["num_steps"], dtype=jnp.int32)
    return CurveFit(net, knots, t, rmax, rms, dmax, drms, ok, steps, p, True)


@eqx.filter_jit
def _odf_batch(D, w, lam, alpha, mu, n, p, parametrization, solver, linear_solver, max_steps,
               n_project):
    f = lambda d, ww: _odf_one(d, ww, lam, alpha, mu, n, p, parametrization, solver, linear_solver,
                               max_steps, n_project)
    return jax.vmap(f)(D, w)


def fit_orthogonal_closed(points, n_control: int, degree: int = 3,
                          parametrization: str = "chord", *, smoothing: float | None = None,
                          weights=None, repeated_first: bool | None = None, solver=None,
                          tangential_weight: float = 0.1, anchor_weight: float = 0.3,
                          max_steps: int = 256,
                          n_project: int = 4,
                          linear_solver=None) -> CurveFit:
    """Closed B-spline minimising the geometric distance to the points (see module docstring).

    Starts from :func:`~aortaiga.fitting.approximate_closed` with the same arguments (its
    parameters) and corrects the parameters.

    Args:
        points: ``B + (m, dim)`` in mm, as for :func:`~aortaiga.fitting.approximate_closed`.
        n_control: distinct control points ``n`` (``p + 1 <= n <= m`` without smoothing).
        degree, parametrization: of the start fit.
        smoothing: bending-energy weight ``lambda`` (see
            :func:`~aortaiga.fitting.closed.closed_lsq_system`), or ``None``.
        weights: optional per-point weights ``B + (m,)``.
        repeated_first: see :mod:`aortaiga.fitting.closed`.
        solver: ``None`` -> ``optx.FixedPointIteration(rtol=1e-6, atol=1e-6)``; any optimistix
            fixed-point solver (others raise ``NotImplementedError``, see module docstring).
        tangential_weight: ``alpha`` in ``(0, 1]`` of the tangent-distance step (alternation
            only): 1 is plain point-distance minimisation (slow, linear convergence), small
            values approach Gauss-Newton on the geometric distance (fast); the fixed points are
            the same for every ``alpha``.
        anchor_weight: ``mu >= 0``: each foot-point problem also pays ``mu s^2 (t - t0)^2``
            for leaving its start parameter ``t0`` (``s`` the mean speed ``|C'|``). This pins
            the parametrization, whose free sliding along the curve otherwise stalls the
            iteration (measured: 40 noisy points, ``mu = 0`` not converged in 256 steps,
            ``mu = 0.3`` in 30-120) and lets the fit bunch parameters and overfit the noise.
        max_steps: optimistix step limit; running out is reported as a failure.
        n_project: Newton foot-point steps per iteration (and for the final distances).
        linear_solver: lineax solver of the inner linear solve (default Cholesky).

    Returns:
        :class:`CurveFit` whose ``parameters`` are (up to the tolerance) the foot points, so
        ``residual_*`` are geometric distances; ``num_steps`` the optimistix steps taken.

    Raises:
        FittingError: bad input (as :func:`~aortaiga.fitting.approximate_closed`), or the
            iteration did not converge within ``max_steps``.
        NotImplementedError: a solver that is not an optimistix fixed-point solver.
    """
    p = check_degree(degree)
    check_parametrization(parametrization)
    n = int(n_control)
    what = "fit_orthogonal_closed"
    if n < p + 1:
        raise FittingError(f"{what}: n_control={n} is too small for degree {p}: need {p + 1}")
    flat, batch = _prepare_closed(points, p, repeated_first, what, p + 1)
    if smoothing is None and flat.shape[1] < n:
        raise FittingError(
            f"{what}: {flat.shape[1]} points cannot determine {n} control points; use fewer "
            "control points or add smoothing"
        )
    w = prepare_weights(weights, flat, batch, what)
    lam = prepare_smoothing(smoothing, what)
    if solver is None:
        solver = optx.FixedPointIteration(rtol=1e-6, atol=1e-6)
    if not isinstance(solver, optx.AbstractFixedPointSolver):
        raise NotImplementedError(
            f"{what}: solver must be an optimistix fixed-point solver (e.g. "
            "optx.FixedPointIteration(rtol, atol), optionally with damp); Newton-type solvers "
            "(least squares / root finding) over the parameters are not supported yet: "
            "differentiating the inner lineax least-squares solve inside them raised lineax "
            "errors on nearly rank-deficient steps"
        )
    if not (0.0 < float(tangential_weight) <= 1.0):
        raise FittingError(f"{what}: tangential_weight must lie in (0, 1], got {tangential_weight!r}")
    if not float(anchor_weight) >= 0.0:
        raise FittingError(f"{what}: anchor_weight must be >= 0, got {anchor_weight!r}")
    alpha = jnp.asarray(tangential_weight, dtype=jnp.float64)
    mu = jnp.asarray(anchor_weight, dtype=jnp.float64)
    fit = _odf_batch(flat, w, lam, alpha, mu, n, p, parametrization_index(parametrization), solver, linear_solver,
                     int(max_steps), int(n_project))
    return raise_if_failed(unflatten_batch(fit, batch), what)
