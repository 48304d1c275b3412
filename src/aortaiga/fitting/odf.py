"""Orthogonal-distance (geometric) fitting of closed curves: parameter correction.

Least squares at fixed data parameters (:func:`~aortaiga.fitting.approximate_closed`) minimises
the distance of each point to the curve point *at its assigned parameter*; when the
parametrization is off (noisy or unevenly spaced data) that pulls the curve tangentially and
leaves it further from the true shape than the noise warrants. Orthogonal-distance fitting also
moves every data parameter ``t_k`` so that ``C(t_k)`` is the foot point of ``D_k``: it
minimises the sum of squared *geometric* distances (Hoschek 1988 "intrinsic
parametrization"; Wang, Pottmann & Liu 2006 call this the point-distance-minimisation step).

**The objective.** With the start parameters ``t0_k`` (those of the least-squares start fit),
normalised weights ``w_k / W`` (``W = sum_k w_k``), the anchor weight ``mu`` and the fixed speed
scale ``s^2`` (the mean ``|C_0'(t0_k)|^2`` of the start fit ``C_0``, mm^2), every solver
minimises the *anchored geometric objective*

    F(P, t) = sum_k (w_k / W) (|C(t_k; P) - D_k|^2 + mu s^2 (t_k - t0_k)^2) + lambda E(P)

over the ``n`` distinct control points ``P`` (``n x dim``) and the parameters ``t`` (``m``),
``E`` the bending energy of :func:`~aortaiga.fitting.closed.closed_lsq_system`. The anchor
removes the near-free sliding of the parameters along the curve (a near-null direction that
otherwise stalls every iteration and lets spans drift away from the data); the optional
bending energy keeps spans without data well posed.

The structure is exploited, not a dense joint solve over ``(P, t)`` (which, measured, did not
converge and drifted from the true curve): given ``P`` the parameters are independent
one-dimensional problems, and given ``t`` the control points solve a small linear problem.
The fit is one optimistix problem whose kind follows the ``solver`` passed:

* **Fixed point** (``optx.AbstractFixedPointSolver``; default ``optx.FixedPointIteration``):
  alternation ``(P, t) -> (P', t')``. ``t'`` are the anchored foot points on the current curve
  (a few safeguarded Newton steps per point, warm-started at ``t``); ``P'`` solves one
  *linear* least-squares problem, the tangent-distance step (Blake & Isard 1998; Wang,
  Pottmann & Liu 2006) that penalises the normal part of each error fully and the tangential
  part with a small weight ``alpha``, plus a constant term ``(1 - alpha) T_k (T_k . e_k)``
  that restores the tangential gradient the anchor leaves at the foot point: the step is then
  ``P' = P - H_alpha^{-1} grad_P F`` with ``H_alpha = sum_k (w_k / W) A_k^T G_k^2 A_k +
  lambda H_E`` (``G_k^2 = I - (1 - alpha) T_k T_k^T``), a preconditioned gradient step, so the
  fixed points are exactly the stationary points of ``F`` for every ``alpha``. The weight is
  per point, ``alpha_k = max(alpha_min, mu s^2 / (|C'(t_k)|^2 + mu s^2))``: the second term is
  the tangential curvature of the reduced objective (the tangential error and the anchor act
  as springs in series), below which the step overshoots and diverges; with it the step is
  close to Gauss-Newton on the reduced objective (several times fewer steps than the
  uncorrected step with a fixed ``alpha = 0.1``; docs/performance.md). Plain
  alternation (``alpha = 1``) converges only linearly and slowly - measured: not converged after
  1000 iterations on 40 noisy ellipse points - because parameters and control points are
  coupled along the curve; small ``alpha`` removes most of that coupling.
* **Least squares** (``optx.AbstractLeastSquaresSolver``: ``GaussNewton``,
  ``LevenbergMarquardt``, ``Dogleg``, ...), **minimisation** (``optx.AbstractMinimiser``:
  ``BFGS``, ``NonlinearCG``, ...) and **root finding** (``optx.AbstractRootFinder``:
  ``Newton``, ``Chord``): the parameters are eliminated instead. The unknowns are only the
  control points (``n dim`` of them); ``t*(P)`` is the anchored foot point of each datum, found
  by ``n_foot`` safeguarded Newton steps from ``t0`` (:func:`~aortaiga.fitting.project_points`),
  and the reduced objective is ``phi(P) = F(P, t*(P))``. Least-squares solvers get the
  residual vector ``r(P) = (sqrt(w_k / W) (C(t*_k; P) - D_k), sqrt(mu s^2 w_k / W)
  (t*_k - t0_k), sqrt(lambda) E-rows . P)`` with ``|r|^2 = phi``; minimisers get ``phi``;
  root finders solve ``grad phi(P) = 0`` (the first-order optimality condition of the same
  objective, with the exact reduced Hessian as Jacobian). Root finders have no
  globalisation (no line search or trust region, and a root may be a saddle): Newton needs a
  start where the reduced Hessian is positive definite. Measured on 6 x 40 unevenly spaced
  noisy ellipse points with uniform start parameters: at the default anchor the Hessian is
  indefinite at the least-squares start (eigenvalues -1.6e-3 .. 0.15) and Newton diverges on 4
  of 6 sections (reported as ``FittingError``, never returned); with
  ``OdfOptions(anchor_weight=0.3)`` it converges in 4-7 steps. Prefer least squares
  (Gauss-Newton) or the alternation from poor starts. The derivative of
  ``t*`` follows from the implicit function theorem on the 1-D stationarity condition
  ``g = C'(t) . (C(t) - D) + mu s^2 (t - t0) = 0``: ``dt* = -(dg/dP dP + dg/dD dD +
  dg/dt0 dt0) / (dg/dt)``, supplied as a ``jax.custom_jvp`` (so it also serves the
  second derivatives the implicit adjoint needs). For the *gradient* of ``phi`` the envelope
  theorem makes ``dt*/dP`` irrelevant (``dF/dt = 0`` at ``t*``), so a stop-gradient would do
  for minimisers; Gauss-Newton's *Jacobian* needs it: without it ``J^T J`` is the
  point-distance (PDM) Hessian and the iteration degrades to the slow alternation, with it
  ``J^T J`` approximates the reduced Hessian (variable projection in the sense of Golub &
  Pereyra 1973 / Kaufman 1975, here eliminating the *nonlinear* unknowns). The same
  derivative is therefore used everywhere. (A variable projection the other way
  round - eliminating ``P`` by a lineax least-squares solve inside a Levenberg-Marquardt over
  ``t`` - fails: differentiating the inner solve raises lineax non-finite-input errors on
  nearly rank-deficient trial steps. Here there is no inner linear solve.)

Scalar-only solvers (``optx.Bisection``, ``optx.GoldenSearch``) and objects that are not
optimistix solvers raise :class:`~aortaiga.errors.FittingError`. All solves use
``throw=False`` and a host check of the result (so compiled fits carry no host callback and
stay in JAX's persistent compilation cache). Gradients with respect to the data use
optimistix's implicit adjoint at the solution.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx

from ..errors import FittingError
from ..splines.basis import design_matrix
from ._common import (
    Anchor,
    CurveFit,
    check_degree,
    check_parametrization,
    fit_options,
    parametrization_index,
    prepare_smoothing,
    prepare_weights,
    masked_residual_stats,
    newton_foot_step,
    foot_step_bound,
    norm_safe,
    project_points,
    raise_if_failed,
    solve_linear,
    unflatten_batch,
)
from .closed import ClosedLsqConfig, _prepare_closed, uniform_closed_lsq

__all__ = ["fit_orthogonal_closed", "OdfOptions"]

# optimistix solvers that only handle one scalar unknown
_SCALAR_ONLY = (optx.Bisection, optx.GoldenSearch)


def _solver_kind(solver, what: str) -> str:
    """Which optimistix problem a solver solves: ``"fixed_point"``, ``"least_squares"``,
    ``"minimise"`` or ``"root_find"``; a ``FittingError`` for anything else."""
    if isinstance(solver, _SCALAR_ONLY):
        raise FittingError(
            f"{what}: {type(solver).__name__} solves problems with one scalar unknown; this fit "
            "has n_control * dim unknowns (the control points): pass a fixed-point, "
            "least-squares, minimisation or multi-dimensional root-finding solver such as "
            "optx.FixedPointIteration, optx.GaussNewton, optx.BFGS or optx.Newton"
        )
    if isinstance(solver, optx.AbstractFixedPointSolver):
        return "fixed_point"
    if isinstance(solver, optx.AbstractLeastSquaresSolver):
        return "least_squares"
    if isinstance(solver, optx.AbstractMinimiser):
        return "minimise"
    if isinstance(solver, optx.AbstractRootFinder):
        return "root_find"
    raise FittingError(
        f"{what}: solver must be an optimistix solver (fixed point, least squares, minimiser "
        f"or root finder), got {type(solver).__name__}"
    )


@dataclasses.dataclass(frozen=True)
class OdfOptions:
    """How :func:`fit_orthogonal_closed` solves its objective (module docstring).

    Attributes:
        solver: ``None`` -> ``optx.FixedPointIteration(rtol=1e-6, atol=1e-6)`` (the
            alternation); or any optimistix fixed-point solver (alternation), least-squares
            solver (e.g. ``optx.GaussNewton``, ``optx.LevenbergMarquardt``, ``optx.Dogleg``),
            minimiser (``optx.BFGS``, ``optx.NonlinearCG``) or root finder (``optx.Newton``,
            ``optx.Chord``) over the control points alone. Tolerances are the solver's (on the
            control points in mm, or on ``(P, t)`` for the alternation).
        linear_solver: lineax solver of the start fit and the alternation's linear steps
            (default Cholesky).
        n_project: Newton foot-point steps per alternation iteration (warm-started) and for
            the final distances (default 4).
        tangential_weight: lower bound ``alpha_min`` in ``(0, 1]`` of the tangential weight of
            the tangent-distance step (alternation only; default 0.01). Each point's weight is
            ``max(alpha_min, mu s^2 / (|C'(t_k)|^2 + mu s^2))``, the tangential curvature of
            the reduced objective (a smaller one overshoots and diverges); 1 is plain
            point-distance minimisation (slow, linear convergence). The fixed points are the
            same for every value.
        anchor_weight: ``mu >= 0`` (default 0.03): each point also pays ``mu s^2 (t - t0)^2``
            for leaving its start parameter ``t0`` (``s^2`` the mean ``|C'|^2`` of the start
            fit). This pins the parametrization, whose free sliding along the curve otherwise
            lets the fit drift and bunch parameters; larger values keep the fit nearer the
            start parametrization (the measured trade-off is in docs/performance.md).
        max_steps: optimistix step limit (default 256); running out is reported as a failure.
        n_foot: most Newton steps of the anchored foot-point problem from ``t0`` for the
            eliminated solvers (least squares, minimisers, root finders; default 16); each
            step moves at most half a knot span, and the iteration stops once no parameter
            moves by more than 1e-12 spans.
    """

    solver: object = None
    linear_solver: object = None
    n_project: int = 4
    tangential_weight: float = 0.01
    anchor_weight: float = 0.03
    max_steps: int = 256
    n_foot: int = 16

    def __post_init__(self):
        what = type(self).__name__
        if not (0.0 < float(self.tangential_weight) <= 1.0):
            raise FittingError(
                f"{what}: tangential_weight must lie in (0, 1], got {self.tangential_weight!r}")
        if not float(self.anchor_weight) >= 0.0:
            raise FittingError(f"{what}: anchor_weight must be >= 0, got {self.anchor_weight!r}")
        if int(self.n_foot) < 1 or int(self.n_project) < 0:
            raise FittingError(f"{what}: n_foot must be >= 1 and n_project >= 0")

    def resolved_solver(self, what: str):
        """The solver to run (the default alternation for ``None``), checked to be one this
        fit can use."""
        solver = self.solver
        if solver is None:
            solver = optx.FixedPointIteration(rtol=1e-6, atol=1e-6)
        _solver_kind(solver, what)
        return solver


def _sqrt_safe(x):
    """``sqrt(x)`` for ``x >= 0`` with a finite derivative at 0 (``mu = 0``)."""
    return jnp.where(x > 0, jnp.sqrt(jnp.where(x > 0, x, 1.0)), 0.0)


def _converged_foot(knots, p: int, P, D, anchor: Anchor, n_iter: int, step_tol: float):
    """Anchored foot parameters ``(m,)`` on the closed curve ``P``: the Newton steps of
    :func:`~aortaiga.fitting.project_points` from ``anchor.parameters``, at most ``n_iter``,
    stopping once no parameter moves by more than ``step_tol`` mean knot spans (a
    ``while_loop``: not reverse-differentiable; the caller supplies the derivative)."""
    lo, hi, _ = foot_step_bound(knots, p, P.shape[0], True)
    body = newton_foot_step(knots, p, P, D, True, anchor)
    tol = float(step_tol) * (hi - lo) / P.shape[0]

    def cond(state):
        i, _, moved = state
        return (i < int(n_iter)) & (moved > tol)

    def step(state):
        i, t, _ = state
        t_new = body(i, t)
        return i + 1, t_new, jnp.max(jnp.abs(t_new - t))

    t0 = anchor.parameters
    _, t, _ = jax.lax.while_loop(cond, step, (0, t0, jnp.asarray(jnp.inf, t0.dtype)))
    return t


def _anchored_foot(p: int, n_iter: int):
    """``t*(knots, P, D, t0, mu, s2)``: anchored foot parameters ``(m,)`` of the points
    ``D (m, dim)`` on the closed curve with distinct control points ``P (n, dim)``, i.e. the
    local minimiser of ``|C(t) - D_k|^2 + mu s2 (t - t0_k)^2`` reached by ``n_iter``
    safeguarded Newton steps from ``t0`` (:func:`project_points`), differentiable by the
    implicit function theorem. (Every array is an argument, none is closed over: a
    ``custom_jvp`` closing over a traced value breaks ``jax.grad`` of a jitted caller.)"""

    def stationarity(t, knots, P, D, t0, mu, s2):  # half the t-derivative of the objective
        B = design_matrix(knots, p, t, n_derivs=1, periodic=True)
        return jnp.sum((B[1] @ P) * (B[0] @ P - D), axis=-1) + mu * s2 * (t - t0)

    @jax.custom_jvp
    def foot(knots, P, D, t0, mu, s2):
        # stops once converged (1e-12 spans): the derivative is the IFT's, never the loop's
        return _converged_foot(knots, p, P, D, Anchor(t0, mu, s2), n_iter, step_tol=1e-12)

    @foot.defjvp
    def foot_jvp(primals, tangents):
        knots, P, D, t0, mu, s2 = primals
        t = foot(*primals)  # through foot again, so second derivatives also use the IFT
        _, dg = jax.jvp(lambda *a: stationarity(t, *a), primals, tangents)
        B = design_matrix(knots, p, t, n_derivs=2, periodic=True)
        c1, c2 = B[1] @ P, B[2] @ P
        gn = jnp.sum(c1 * c1, axis=-1)
        # dg/dt, with the same lower bound as the Newton steps (exact wherever the foot point
        # is a proper minimum with curvature * distance < 1/2, i.e. always near the curve)
        h = jnp.maximum(gn + jnp.sum(c2 * (B[0] @ P - D), axis=-1), 0.5 * gn) + mu * s2
        return t, -dg / h

    return foot


class _OdfProblem(NamedTuple):
    """One section's anchored objective (module docstring): knots, points ``D (m, dim)``,
    square roots of the normalised weights ``sw (m,)``, start parameters ``t0 (m,)``, anchor
    weight ``mu``, fixed speed scale ``s2`` (mm^2) and the bending-energy rows (or ``None``);
    the ``args`` of the optimistix problems."""

    knots: jax.Array
    D: jax.Array
    sw: jax.Array
    t0: jax.Array
    mu: jax.Array
    s2: jax.Array
    S_rows: jax.Array | None


def _tangent_distance_step(prob: _OdfProblem, t, P, p: int, alpha, linear_solver):
    """One tangent-distance step for the control points (Blake & Isard 1998; Wang, Pottmann &
    Liu 2006, "TDM"), corrected for the anchor: with the foot parameters ``t`` on the current
    curve ``P``, unit tangents ``T_k`` and errors ``e_k = C(t_k) - D_k``, minimise
    ``sum_k (sw_k)^2 |G_k (C(t_k; P') - D_k) + c_k T_k|^2 + |S_rows P'|^2`` with
    ``G_k = I - (1 - sqrt(alpha)) T_k T_k^T`` (so ``G_k^2`` weights the tangential error by
    ``alpha``) and ``c_k = (1 - alpha) (T_k . e_k) / sqrt(alpha)``: the normal equations then
    read ``H_alpha (P' - P) = -grad_P F(P, t)`` (module docstring). The step is a linear
    least-squares problem in ``vec(P')`` (``n dim`` unknowns)."""
    D, sw, S_rows = prob.D, prob.sw, prob.S_rows
    c = prob.mu * prob.s2
    n, dim = P.shape[0], D.shape[-1]
    B = design_matrix(prob.knots, p, t, n_derivs=1, periodic=True)  # (2, m, n)
    A, A1 = B[0], B[1]
    tan = A1 @ P
    speed2 = jnp.sum(tan**2, axis=-1)
    tan = tan / jnp.maximum(norm_safe(tan), 1e-300)[:, None]
    # the tangential curvature of the reduced objective: a tangential move of C by delta
    # moves the anchored foot point and costs c / (|C'|^2 + c) delta^2 (the tangential error
    # and the anchor act as springs in series); a smaller weight would overshoot
    alpha = jnp.maximum(alpha, c / (speed2 + c))[:, None, None]
    e_tan = jnp.sum(tan * (A @ P - D), axis=-1)  # (m,): zero at an unanchored foot point
    eye = jnp.eye(dim)
    G = eye - (1.0 - jnp.sqrt(alpha)) * tan[:, :, None] * tan[:, None, :]  # (m, dim, dim)
    # rows (k, a), columns (j, b): sw_k G_k[a, b] A[k, j]
    rows = (sw[:, None, None, None] * G[:, :, None, :] * A[:, None, :, None]).reshape(
        D.shape[0] * dim, n * dim)
    shift = ((1.0 - alpha[:, 0, 0]) / jnp.sqrt(alpha[:, 0, 0]) * e_tan)[:, None] * tan
    rhs = (sw[:, None] * (jnp.einsum("kab,kb->ka", G, D) - shift)).reshape(-1)
    mats, vecs = [rows], [rhs]
    if S_rows is not None:
        mats.append(jnp.kron(S_rows, eye))
        vecs.append(jnp.zeros(S_rows.shape[0] * dim, D.dtype))
    M = jnp.concatenate(mats, axis=0)
    R = jnp.concatenate(vecs, axis=0)[:, None]
    x, ok, _ = solve_linear(M, R, None, linear_solver)
    return x[:, 0].reshape(n, dim), ok


def _reduced_problem(p: int, n_foot: int):
    """The eliminated problem in the control points ``P (n, dim)`` alone: returns
    ``(residual, objective, gradient, foot)``, functions of ``(P, args)`` with ``args`` an
    :class:`_OdfProblem`; ``foot(P, args)`` is ``t*(P)``."""
    anchored = _anchored_foot(p, n_foot)

    def foot(P, args):
        knots, D, _, t0, mu, s2, _ = args
        return anchored(knots, P, D, t0, mu, s2)

    def residual(P, args):
        knots, D, sw, t0, mu, s2, S_rows = args
        t = foot(P, args)
        e = design_matrix(knots, p, t, periodic=True) @ P - D
        out = (sw[:, None] * e, sw * _sqrt_safe(mu * s2) * (t - t0))
        return out if S_rows is None else out + (S_rows @ P,)

    def objective(P, args):
        return sum(jnp.sum(r**2) for r in residual(P, args))

    def gradient(P, args):
        # grad phi = partial_P F at t = t*(P) (envelope theorem); its Jacobian, through the
        # IFT derivative of t*, is the exact Hessian of phi (s2 held fixed).
        knots, D, sw, t0, mu, s2, S_rows = args
        t = foot(P, args)
        A = design_matrix(knots, p, t, periodic=True)
        g = 2.0 * A.T @ (sw[:, None] ** 2 * (A @ P - D))
        return g if S_rows is None else g + 2.0 * S_rows.T @ (S_rows @ P)

    return residual, objective, gradient, foot


class _OdfConfig(NamedTuple):
    """Static settings of a batched orthogonal-distance fit: ``n`` distinct control points,
    degree ``p`` and the :class:`OdfOptions` that are not traced values."""

    n: int
    p: int
    solver: object
    linear_solver: object
    max_steps: int
    n_project: int
    n_foot: int


def _odf_start(D, w, lam, mu, parametrization, cfg: _OdfConfig):
    """The least-squares start fit ``P0`` and the anchored problem around it."""
    p, m = cfg.p, D.shape[0]
    start = ClosedLsqConfig(cfg.n, p, None, cfg.linear_solver, 0)  # the plain least-squares start
    knots, t0, M0, _, P0, _, _ = uniform_closed_lsq(D, w, None, lam, parametrization, start)
    S_rows = None if lam is None else M0[m:]  # the bending-energy rows (independent of t)
    sw = jnp.sqrt(w / jnp.sum(w))
    # the speed scale of the anchor, fixed at the start fit so that F is one fixed function
    s2 = jnp.mean(jnp.sum((design_matrix(knots, p, t0, n_derivs=1, periodic=True)[1] @ P0) ** 2,
                          axis=-1))
    return P0, _OdfProblem(knots, D, sw, t0, mu, s2, S_rows)


def _odf_solve(P0, prob: _OdfProblem, alpha, cfg: _OdfConfig):
    """``(P, t, solution)``: the optimistix solve of the kind ``cfg.solver`` solves."""
    p, solver = cfg.p, cfg.solver
    knots, D, _, t0, mu, s2, _ = prob
    kind = _solver_kind(solver, "fit_orthogonal_closed")
    common = dict(max_steps=cfg.max_steps, adjoint=optx.ImplicitAdjoint(), throw=False)
    if kind == "fixed_point":
        def step(y, args):
            P, t = y
            t_new, _ = project_points(knots, p, P, D, t, periodic=True, n_iter=cfg.n_project,
                                      anchor=Anchor(t0, mu, s2))
            P_new, _ = _tangent_distance_step(prob, t_new, P, p, alpha, cfg.linear_solver)
            return P_new, t_new

        sol = optx.fixed_point(step, solver, (P0, t0), **common)
        P, t = sol.value
        return P, t, sol
    residual, objective, gradient, foot = _reduced_problem(p, cfg.n_foot)
    if kind == "least_squares":
        sol = optx.least_squares(residual, solver, P0, prob, **common)
    elif kind == "minimise":
        sol = optx.minimise(objective, solver, P0, prob, **common)
    else:
        sol = optx.root_find(gradient, solver, P0, prob, **common)
    return sol.value, foot(sol.value, prob), sol


def _odf_one(D, w, lam, alpha, mu, parametrization, cfg: _OdfConfig):
    p = cfg.p
    P0, prob = _odf_start(D, w, lam, mu, parametrization, cfg)
    knots = prob.knots
    P, t, sol = _odf_solve(P0, prob, alpha, cfg)
    # report unanchored foot points: the parameters are the geometric projections
    t, _ = project_points(knots, p, P, D, t, periodic=True, n_iter=cfg.n_project)
    ok = jnp.all(jnp.isfinite(P))
    A = design_matrix(knots, p, t, periodic=True)
    resid = norm_safe(A @ P - D)
    rmax, rms = masked_residual_stats(resid, w)
    _, dist = project_points(knots, p, P, D, t, periodic=True, n_iter=cfg.n_project)
    dist = jnp.minimum(dist, resid)
    dmax, drms = masked_residual_stats(dist, w)
    ok = ok & (sol.result == optx.RESULTS.successful)
    net = jnp.concatenate([P, P[:p]], axis=0)
    steps = jnp.asarray(sol.stats["num_steps"], dtype=jnp.int32)
    return CurveFit(net, knots, t, rmax, rms, dmax, drms, ok, steps, p, True)


@eqx.filter_jit
def _odf_batch(D, w, lam, alpha, mu, parametrization, cfg: _OdfConfig):
    return jax.vmap(lambda d, ww: _odf_one(d, ww, lam, alpha, mu, parametrization, cfg))(D, w)


def fit_orthogonal_closed(points, n_control: int, degree: int = 3,
                          parametrization: str = "chord", *, smoothing: float | None = None,
                          weights=None, repeated_first: bool | None = None,
                          options: OdfOptions | None = None) -> CurveFit:
    """Closed B-spline minimising the anchored geometric distance to the points (see the
    module docstring for the objective and how each solver kind solves it).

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
        options: :class:`OdfOptions` (solver, anchor and tangential weights, step limits).

    Returns:
        :class:`CurveFit` whose ``parameters`` are (up to the tolerance) the foot points, so
        ``residual_*`` are geometric distances; ``num_steps`` the optimistix steps taken.

    Raises:
        FittingError: bad input (as :func:`~aortaiga.fitting.approximate_closed`), a solver
            that is not an optimistix solver or handles only one scalar unknown (e.g.
            ``optx.Bisection``), a solver that fails on this problem, or a solve that did not
            converge within ``max_steps``.
    """
    what = "fit_orthogonal_closed"
    p = check_degree(degree)
    check_parametrization(parametrization)
    options = fit_options(options, OdfOptions, what)
    n = int(n_control)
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
    solver = options.resolved_solver(what)
    cfg = _OdfConfig(n, p, solver, options.linear_solver, int(options.max_steps),
                     int(options.n_project), int(options.n_foot))
    alpha = jnp.asarray(options.tangential_weight, dtype=jnp.float64)
    mu = jnp.asarray(options.anchor_weight, dtype=jnp.float64)
    try:
        fit = _odf_batch(flat, w, lam, alpha, mu, parametrization_index(parametrization), cfg)
    except (TypeError, ValueError, NotImplementedError) as exc:
        if isinstance(exc, FittingError):
            raise
        raise _solver_failed(solver, exc, what) from None
    return raise_if_failed(unflatten_batch(fit, batch), what)


def _solver_failed(solver, exc: Exception, what: str) -> FittingError:
    """A solver optimistix accepts in general but that cannot run this problem (e.g. one
    needing options or structure this residual does not provide): named, no traceback."""
    first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    return FittingError(
        f"{what}: solver {type(solver).__name__} failed on this problem "
        f"({type(exc).__name__}: {first}); use e.g. optx.FixedPointIteration, "
        "optx.GaussNewton, optx.LevenbergMarquardt, optx.BFGS or optx.Newton"
    )
