"""Lofting is differentiable: jax.grad (under jax.jit) of a loss of the lofted surface with
respect to the section data points (points -> interpolate_closed -> loft -> surface points)
matches central finite differences of the eager loft, for every alignment; the traced loft
computes the same surface as the eager one, and its geometric checks still fire under jit."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import aortaiga  # noqa: F401
from aortaiga.errors import FittingError
from aortaiga.fitting import LoftOptions, interpolate_closed, loft
from aortaiga.splines.basis import design_matrix

from test_fitting_loft import _torus_sections

S, M = 4, 10  # sections, points per section (small: the traced loft unrolls over sections)
N_U_EVAL, N_V_EVAL = 15, 11


def _data(seed=1):
    rng = np.random.default_rng(seed)
    # every section starts at another polar angle, so "shift"/"angle" have work to do, and
    # the points are perturbed off the torus
    D = _torus_sections(S, offsets=rng.uniform(-0.5, 0.5, S), m=M)
    return D + rng.normal(0.0, 0.1, D.shape), rng.normal(size=(N_U_EVAL, N_V_EVAL, 3))


def _loss(D, G, align, traced_checks=True):
    """sum over a grid of surface points X(u_a, v_b) . G_ab (mm)."""
    s = loft(interpolate_closed(D), align=align, options=LoftOptions(traced_checks=traced_checks))
    p_u, p_v = s.degrees
    n_u = s.control_points.shape[0] - p_u
    lo, hi = s.knots[0][p_u], s.knots[0][n_u + p_u]
    u = lo + (hi - lo) * jnp.arange(N_U_EVAL) / N_U_EVAL
    Bu = design_matrix(s.knots[0], p_u, u, periodic=True)
    Bv = design_matrix(s.knots[1], p_v, jnp.linspace(0.0, 1.0, N_V_EVAL))
    X = jnp.einsum("ai,bj,ijd->abd", Bu, Bv, s.control_points[:n_u])
    return jnp.sum(X * G)


# ~25-35 s each (compilation): one alignment by default, all three with -m ""
@pytest.mark.parametrize("align", ["none", pytest.param("shift", marks=pytest.mark.slow),
                                   pytest.param("angle", marks=pytest.mark.slow)])
def test_loft_gradient_matches_finite_differences(align):
    D, G = _data()
    # traced_checks=False: no host callback, so this compiled gradient is persistently cached
    value, grad = jax.jit(jax.value_and_grad(lambda d: _loss(d, G, align, False)))(D)
    eager = float(_loss(D, G, align))  # the NumPy path
    assert abs(float(value) - eager) <= 1e-12 * abs(eager) + 1e-9
    grad = np.asarray(grad)
    assert np.all(np.isfinite(grad)) and np.abs(grad).max() > 0
    rng = np.random.default_rng(7)
    eps = 1e-5  # mm: far from any discrete switch (shift, bracket), truncation ~1e-10
    for _ in range(2):
        v = rng.normal(size=D.shape)
        fd = (float(_loss(D + eps * v, G, align)) - float(_loss(D - eps * v, G, align))) / (2 * eps)
        assert float(np.vdot(grad, v)) == pytest.approx(fd, rel=1e-6, abs=1e-6 * np.abs(grad).sum())


def test_traced_checks_fire_under_jit():
    D, G = _data(2)
    f = jax.jit(lambda d: _loss(d, G, "none"))
    assert float(f(D)) == pytest.approx(float(_loss(D, G, "none")), rel=1e-12)
    flipped = D.copy()
    flipped[2] = flipped[2][::-1]  # one section wound the other way
    with pytest.raises(FittingError, match="orientation"):
        _loss(flipped, G, "none")  # eager: typed error on the host, as before
    # jit: equinox.error_if at run time; under plain jax.jit the callback's error reaches the
    # caller wrapped by XLA (a ValueError "INTERNAL: CpuCallback error ..." on CPU) with the
    # message; under equinox.filter_jit it is an equinox RuntimeError
    with pytest.raises((RuntimeError, ValueError), match="orientation"):
        jax.block_until_ready(f(flipped))
