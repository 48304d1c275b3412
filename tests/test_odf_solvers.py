"""Orthogonal-distance fitting with every optimistix solver family: each lowers the distance to
the true curve against plain least squares, all reach the same minimiser of the anchored
geometric objective as the alternation, gradients through the implicit adjoint match finite
differences, and solvers that cannot pose this problem raise a typed error."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
import pytest

import aortaiga  # noqa: F401
from aortaiga.errors import FittingError
from aortaiga.fitting import OdfOptions, approximate_closed, fit_orthogonal_closed

from test_fitting_odf import _noisy_ellipses, _true_max_distance

# Solver tolerance (relative and absolute, on control points of O(15 mm)).
TOL = 1e-8
# A stronger anchor than the default (0.03): there the exact reduced Hessian is positive
# definite at the least-squares start, which Newton's method on grad = 0 (no globalisation)
# needs; at 0.03 it is indefinite there on these sections (measured min/max eigenvalue
# -1.6e-3 / 0.15) and Newton diverges on 4 of 6 (reported as FittingError, tested below).
MU = 0.3
# Agreement bound between solvers, mm. Every solver stops when a step changes the control
# points (O(15 mm)) by less than its tolerance; the reference alternation is converged to
# 1e-11. Measured on these sections (largest control-point difference to the reference):
# Newton 4e-10, Gauss-Newton 4e-8, Levenberg-Marquardt 4e-8, Dogleg 1e-7, BFGS 1.1e-6 (all at
# TOL) and 5.1e-6 mm for the default alternation (tolerance 1e-6, linear rate, so its error is
# a few of its last steps). 2e-5 mm keeps a 4x margin over the worst and is 1/5000 of the noise.
AGREE_MM = 2e-5

# One or two solvers per family (Dogleg agrees as well, 1e-7 mm; it is in the benchmark).
FAMILIES = {
    "least squares: GaussNewton": optx.GaussNewton(rtol=TOL, atol=TOL),
    "least squares: LevenbergMarquardt": optx.LevenbergMarquardt(rtol=TOL, atol=TOL),
    "minimiser: BFGS": optx.BFGS(rtol=TOL, atol=TOL),
    "root finder: Newton": optx.Newton(rtol=TOL, atol=TOL),
    "fixed point: FixedPointIteration (default)": None,
}


@pytest.fixture(scope="module")
def sections():
    pts = _noisy_ellipses(3, 6)  # 6 x 40 unevenly spaced points, 0.1 mm noise
    lsq = approximate_closed(pts, 12, parametrization="uniform")
    ref = fit_orthogonal_closed(pts, 12, parametrization="uniform",
                                options=OdfOptions(max_steps=4000, anchor_weight=MU,
                                                   solver=optx.FixedPointIteration(rtol=1e-11, atol=1e-11)))
    return pts, lsq, ref


# 8-33 s each (compilation): the default solver by default, every family with -m ""
@pytest.mark.parametrize("name", [pytest.param(n, marks=() if FAMILIES[n] is None else pytest.mark.slow)
                                  for n in FAMILIES])
def test_solver_family_beats_least_squares_and_agrees_with_alternation(sections, name):
    pts, lsq, ref = sections
    fit = fit_orthogonal_closed(pts, 12, parametrization="uniform",
                                options=OdfOptions(solver=FAMILIES[name], max_steps=1000,
                                                   anchor_weight=MU))
    assert np.all(np.asarray(fit.success))
    t_lsq = np.array([_true_max_distance(lsq, i) for i in range(6)])
    t_fit = np.array([_true_max_distance(fit, i) for i in range(6)])
    # every section ends closer to the TRUE ellipse than least squares (uniform parameters
    # of unevenly spaced points: least squares pulls the curve tangentially)
    assert np.all(t_fit < t_lsq), (name, t_fit, t_lsq)
    assert np.median(t_lsq / t_fit) > 1.3  # 2.4 at the default anchor (test_fitting_odf)
    # and it is the same minimiser as the alternation's fixed point
    dp = np.abs(np.asarray(fit.control_points) - np.asarray(ref.control_points)).max()
    assert dp < AGREE_MM, (name, dp)
    np.testing.assert_allclose(fit.distance_rms, ref.distance_rms, rtol=1e-6)  # 2.4e-7 measured


def test_alternation_fixed_point_does_not_depend_on_tangential_weight(sections):
    pts, _, ref = sections
    slow = fit_orthogonal_closed(pts, 12, parametrization="uniform",
                                 options=OdfOptions(tangential_weight=0.5, max_steps=4000,
                                                    anchor_weight=MU,
                                                    solver=optx.FixedPointIteration(rtol=1e-11, atol=1e-11)))
    assert np.abs(np.asarray(slow.control_points) - np.asarray(ref.control_points)).max() < 1e-7
    # the floor only slows it down: the step weight never goes below the reduced curvature
    assert np.all(np.asarray(slow.num_steps) >= np.asarray(ref.num_steps))


@pytest.mark.slow
def test_gradient_through_implicit_adjoint_matches_finite_differences():
    # Gauss-Newton: the implicit adjoint differentiates its optimality condition J^T r = 0,
    # i.e. second derivatives through the implicit-function derivative of the foot points
    # (measured the same for optx.Newton on grad = 0; one solver keeps the test fast)
    solver = optx.GaussNewton(rtol=1e-12, atol=1e-12)
    D0 = jnp.asarray(_noisy_ellipses(11, 1)[0])
    G = jnp.asarray(np.random.default_rng(2).normal(size=(15, 2)))

    def loss(D):
        fit = fit_orthogonal_closed(D, 12, parametrization="chord",
                                    options=OdfOptions(solver=solver, max_steps=200))
        return jnp.sum(fit.control_points * G)

    g = jax.jit(jax.grad(loss))(D0)
    assert np.all(np.isfinite(np.asarray(g)))
    rng = np.random.default_rng(4)
    eps = 1e-4  # mm; solves converged to ~1e-12, so the difference quotient has ~1e-8 noise
    for _ in range(3):
        v = jnp.asarray(rng.normal(size=D0.shape))
        fd = (loss(D0 + eps * v) - loss(D0 - eps * v)) / (2 * eps)
        np.testing.assert_allclose(float(jnp.vdot(g, v)), float(fd), rtol=1e-5, atol=1e-8)


def test_solvers_that_cannot_pose_this_problem_raise_fitting_error():
    pts = _noisy_ellipses(5, 1)[0]
    with pytest.raises(FittingError, match="one scalar unknown"):
        fit_orthogonal_closed(pts, 12,
                              options=OdfOptions(solver=optx.Bisection(rtol=1e-8, atol=1e-8)))
    with pytest.raises(FittingError, match="one scalar unknown"):
        fit_orthogonal_closed(pts, 12,
                              options=OdfOptions(solver=optx.GoldenSearch(rtol=1e-8, atol=1e-8)))
    with pytest.raises(FittingError, match="must be an optimistix solver"):
        fit_orthogonal_closed(pts, 12, options=OdfOptions(solver=lx.LU()))
    with pytest.raises(FittingError, match="must be an optimistix solver"):
        fit_orthogonal_closed(pts, 12, options=OdfOptions(solver="GaussNewton"))
    # Newton's method on grad = 0 from a start where the reduced Hessian is indefinite
    # (uniform parameters of uneven points, default anchor) diverges: reported, not returned
    bad_start = _noisy_ellipses(3, 1)[0]
    with pytest.raises(FittingError, match="did not converge"):
        fit_orthogonal_closed(bad_start, 12, parametrization="uniform",
                              options=OdfOptions(solver=optx.Newton(rtol=TOL, atol=TOL),
                                                 max_steps=1000))


@pytest.mark.slow
def test_smoothing_and_weights_reach_the_same_minimiser():
    # the bending-energy rows and per-point weights enter the eliminated residual and the
    # alternation's step the same way (measured difference 1e-10 mm at these tolerances)
    pts = _noisy_ellipses(3, 3)
    w = np.random.default_rng(0).uniform(0.5, 2.0, (3, 40))
    kw = dict(parametrization="chord", smoothing=1e-5, weights=w)
    ref = fit_orthogonal_closed(pts, 16, **kw, options=OdfOptions(
        max_steps=4000, solver=optx.FixedPointIteration(rtol=1e-11, atol=1e-11)))
    fit = fit_orthogonal_closed(pts, 16, **kw, options=OdfOptions(
        max_steps=4000, solver=optx.GaussNewton(rtol=1e-10, atol=1e-10)))
    assert np.abs(np.asarray(fit.control_points) - np.asarray(ref.control_points)).max() < 1e-8
