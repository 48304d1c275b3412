"""Derivatives of the fast curve path (``piecewise_polynomial`` / ``curve_evaluator``) with
respect to the control points, weights and parameters, against scipy's B-spline basis as
the independent reference.

The fast path has its own JVP rule (a chunked linear tangent map that JAX transposes into
the chunked scatter of the gradient; see ``aortaiga.splines.evaluate``), so these tests pin
down that every transformation still gives the exact derivative: ``jax.grad`` equals
``B^T g`` (and the rational quotient-rule formulas) to ~1e-12 relative, ``jacfwd`` equals
``jacrev``, ``vmap``/``jit`` compose, and second derivatives through the rule are right.
Parameter counts 4099 (a prime: 4 chunks of 1024 plus a 3-row tail) and 5000 (5 chunks of
1000) exercise both chunkings; 48 the unchunked small-problem path.
"""

from __future__ import annotations

import importlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.interpolate import BSpline

import aortaiga  # noqa: F401  (float64)
from aortaiga.splines import curve, curve_evaluator, piecewise_polynomial
from aortaiga.splines import knots as kn

# the module, not the function of the same name re-exported by aortaiga.splines
evaluate_module = importlib.import_module("aortaiga.splines.evaluate")
span_ops_module = importlib.import_module("aortaiga.splines.span_ops")

HYP = settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
M_PRIME, M_ROUND, M_SMALL = 4099, 5000, 48


def random_open_knots(rng, n, p):
    """Open knot vector on [0, 1] for ``n`` functions, with a double interior knot if possible."""
    vals = np.sort(rng.uniform(0.05, 0.95, n - p - 1))
    if vals.size >= 2 and p >= 2:
        vals[1] = vals[0]
    return kn.open_knot_vector(vals, p)


def basis_matrix(U, p, u, nu=0):
    """Dense ``B[m, i] = N_i^(nu)(u_m)`` from scipy (design_matrix for values, the identity
    coefficient spline's derivative otherwise)."""
    n = len(U) - p - 1
    if nu == 0:
        return BSpline.design_matrix(u, U, p).toarray()
    return BSpline(U, np.eye(n), p)(u, nu=nu)


def rational_net_gradients(B, P, w, g):
    """Gradients of ``sum_m g_m . C(u_m)``, ``C = sum_i w_i N_i P_i / sum_i w_i N_i``, with
    respect to ``P`` and ``w`` (quotient rule, written out): ``dP_i = sum_m w_i N_mi g_m / W_m``
    and ``dw_i = sum_m N_mi g_m . (P_i - C_m) / W_m``."""
    W = B @ w
    C = (B @ (P * w[:, None])) / W[:, None]
    R = B * w[None, :] / W[:, None]
    dP = R.T @ g
    dw = np.einsum("mi,md,mid->i", B / W[:, None], g, P[None, :, :] - C[:, None, :])
    return dP, dw


def loss_fn(pb):
    def loss(P, w, u, g):
        return jnp.sum(piecewise_polynomial(pb, P, w)(u) * g)

    return loss


@HYP
@given(st.integers(1, 5), st.integers(0, 6), st.sampled_from([1, 3]), st.booleans(),
       st.sampled_from([M_PRIME, M_ROUND, M_SMALL]), st.integers(0, 2**31 - 1))
def test_net_gradient_matches_scipy_basis(p, extra, dim, rational, m, seed):
    rng = np.random.default_rng(seed)
    n = p + 1 + extra
    U = random_open_knots(rng, n, p)
    P = rng.normal(size=(n, dim)) * 40.0
    w = rng.uniform(0.4, 2.5, n) if rational else None
    u = rng.uniform(0.0, 1.0, m)
    g = rng.normal(size=(m, dim))
    pb = curve_evaluator(curve(U, P, p, weights=w)).basis
    B = basis_matrix(U, p, u)
    if rational:
        grads = jax.jit(jax.grad(loss_fn(pb), argnums=(0, 1)))(P, w, u, g)
        refs = rational_net_gradients(B, P, w, g)
    else:
        grads = (jax.jit(jax.grad(lambda P_, u_, g_: loss_fn(pb)(P_, None, u_, g_)))(P, u, g),)
        refs = (B.T @ g,)
    for got, ref in zip(grads, refs):
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12 * np.abs(ref).max())


def test_gradient_of_derivatives_matches_scipy_derivative_basis():
    rng = np.random.default_rng(3)
    p, n = 3, 14
    U = random_open_knots(rng, n, p)
    P = rng.normal(size=(n, 3)) * 40.0
    u = rng.uniform(0.0, 1.0, M_PRIME)
    g = rng.normal(size=(M_PRIME, 3, 3))  # weights for C, C', C''
    pb = curve_evaluator(curve(U, P, p)).basis

    def loss(P_):
        return jnp.sum(piecewise_polynomial(pb, P_).derivatives(u, 2) * g)

    got = jax.jit(jax.grad(loss))(P)
    ref = sum(basis_matrix(U, p, u, a).T @ g[:, a] for a in range(3))
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12 * np.abs(ref).max())


def test_jacfwd_jacrev_vjp_and_linear_transpose_agree():
    rng = np.random.default_rng(5)
    p, n = 3, 9
    U = random_open_knots(rng, n, p)
    P = jnp.asarray(rng.normal(size=(n, 3)) * 10.0)
    w = jnp.asarray(rng.uniform(0.5, 2.0, n))
    u = jnp.asarray(rng.uniform(0.0, 1.0, M_PRIME))
    pb = curve_evaluator(curve(U, P, p, weights=w)).basis
    f = jax.jit(lambda P_, w_: piecewise_polynomial(pb, P_, w_)(u))
    # a few random functionals of all points (jacrev of all 3 M outputs would be 3 M VJPs)
    A = jnp.asarray(rng.normal(size=(4, M_PRIME, 3)))
    h = lambda P_, w_: jnp.einsum("kmd,md->k", A, f(P_, w_))  # noqa: E731
    B = basis_matrix(U, p, np.asarray(u))
    for argnum in (0, 1):
        Jf = jax.jit(jax.jacfwd(h, argnums=argnum))(P, w)
        Jr = jax.jit(jax.jacrev(h, argnums=argnum))(P, w)
        ref = np.stack([rational_net_gradients(B, np.asarray(P), np.asarray(w), np.asarray(a))[argnum]
                        for a in A])
        for J in (Jf, Jr):
            np.testing.assert_allclose(J, ref, rtol=0, atol=1e-12 * np.abs(ref).max())
    # jvp and vjp are transposes of each other: <J dP, ybar> = <dP, J^T ybar>
    dP = jnp.asarray(rng.normal(size=(n, 3)))
    ybar = jnp.asarray(rng.normal(size=(M_PRIME, 3)))
    _, jv = jax.jvp(lambda P_: f(P_, w), (P,), (dP,))
    _, vjp = jax.vjp(lambda P_: f(P_, w), P)
    lhs, rhs = float(jnp.sum(jv * ybar)), float(jnp.sum(vjp(ybar)[0] * dP))
    assert abs(lhs - rhs) <= 1e-12 * max(abs(lhs), 1.0)
    # the non-rational map is linear in the net: linear_transpose gives B^T ybar
    lin = lambda P_: piecewise_polynomial(pb, P_)(u)  # noqa: E731
    (t,) = jax.jit(jax.linear_transpose(lin, P))(ybar)
    ref = basis_matrix(U, p, np.asarray(u)).T @ np.asarray(ybar)
    np.testing.assert_allclose(t, ref, rtol=0, atol=1e-12 * np.abs(ref).max())


def test_vmap_over_nets_and_parameter_batches():
    rng = np.random.default_rng(7)
    p, n = 2, 10
    U = random_open_knots(rng, n, p)
    nets = jnp.asarray(rng.normal(size=(3, n, 2)))
    u = jnp.asarray(rng.uniform(0.0, 1.0, (2, M_ROUND)))
    g = jnp.asarray(rng.normal(size=(2, M_ROUND, 2)))
    pb = curve_evaluator(curve(U, nets[0], p)).basis
    grad = jax.grad(lambda P_, u_, g_: jnp.sum(piecewise_polynomial(pb, P_)(u_) * g_))
    batched = jax.jit(jax.vmap(jax.vmap(grad, (None, 0, 0)), (0, None, None)))(nets, u, g)
    assert batched.shape == (3, 2, n, 2)
    for j in range(2):
        ref = basis_matrix(U, p, np.asarray(u[j])).T @ np.asarray(g[j])  # linear: same for all nets
        for i in range(3):
            np.testing.assert_allclose(batched[i, j], ref, rtol=0, atol=1e-12 * np.abs(ref).max())


def test_parameter_derivatives_and_second_order_through_the_rule():
    rng = np.random.default_rng(9)
    p, n = 4, 11
    U = random_open_knots(rng, n, p)
    P = jnp.asarray(rng.normal(size=(n, 3)) * 5.0)
    u = jnp.asarray(rng.uniform(0.0, 1.0, M_PRIME))
    g = jnp.asarray(rng.normal(size=(M_PRIME, 3)))
    v = jnp.asarray(rng.normal(size=M_PRIME))
    ev = curve_evaluator(curve(U, P, p))
    pb = ev.basis
    loss = lambda P_, u_: jnp.sum(piecewise_polynomial(pb, P_)(u_) * g)  # noqa: E731
    D = np.asarray(ev.derivatives(u, 2))
    # d/du: C'(u) . g ; Hessian-vector product in u: C''(u) . g * v
    gu = jax.jit(jax.grad(loss, argnums=1))(P, u)
    np.testing.assert_allclose(gu, np.sum(D[:, 1] * g, -1), rtol=1e-12, atol=1e-12 * np.abs(D[:, 1]).max())
    _, hv = jax.jit(lambda x, t: jax.jvp(lambda y: jax.grad(loss, argnums=1)(P, y), (x,), (t,)))(u, v)
    ref = np.sum(D[:, 2] * g, -1) * v
    np.testing.assert_allclose(hv, ref, rtol=0, atol=1e-11 * np.abs(ref).max())
    # mixed second derivative d/du (grad_P): sum_m N'_i(u_m) v_m g_m
    _, mixed = jax.jit(lambda x, t: jax.jvp(lambda y: jax.grad(loss)(P, y), (x,), (t,)))(u, v)
    ref = basis_matrix(U, p, np.asarray(u), 1).T @ (np.asarray(g) * np.asarray(v)[:, None])
    np.testing.assert_allclose(mixed, ref, rtol=0, atol=1e-12 * np.abs(ref).max())


def test_periodic_net_gradient_wraps_parameters():
    rng = np.random.default_rng(11)
    p, m_seg = 3, 7
    breaks = np.concatenate([[0.0], np.sort(rng.uniform(0.05, 0.95, m_seg - 1)), [1.0]]) * 2.0 + 0.5
    U = kn.periodic_knot_vector(breaks, p)
    wrap = np.arange(m_seg + p) % m_seg
    P = rng.normal(size=(m_seg, 3))[wrap]
    c = curve(U, P, p, periodic=True)
    pb = curve_evaluator(c).basis
    u = rng.uniform(-3.0, 6.0, M_ROUND)  # several periods either side
    g = rng.normal(size=(M_ROUND, 3))
    got = jax.jit(jax.grad(lambda P_: jnp.sum(piecewise_polynomial(pb, P_)(u) * g)))(jnp.asarray(P))
    lo, hi = U[p], U[len(U) - p - 1]
    uw = lo + np.mod(u - lo, hi - lo)
    ref = basis_matrix(U, p, uw).T @ g  # gradient with respect to the wrapped net
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12 * np.abs(ref).max())


@pytest.mark.parametrize("m", [1, 47, 4095, 4096, 4099, 5000, 10**6, 2**20, 999_983])
def test_chunking_covers_every_parameter(m):
    chunk, n_chunks = span_ops_module._chunking(m)
    main = chunk * n_chunks
    assert 0 <= m - main and (n_chunks == 0 or m - main < chunk)
    if n_chunks == 0:
        assert chunk == m
    elif any(m % c == 0 for c in range(513, 1536)):
        assert main == m  # a divisor near the target: pure reshapes, no tail


def test_rational_parameter_gradient_matches_scipy_quotient_rule():
    rng = np.random.default_rng(13)
    p, n = 2, 10
    U = random_open_knots(rng, n, p)
    P = rng.normal(size=(n, 3)) * 20.0
    w = rng.uniform(0.4, 2.5, n)
    u = rng.uniform(0.0, 1.0, M_ROUND)
    g = rng.normal(size=(M_ROUND, 3))
    pb = curve_evaluator(curve(U, P, p, weights=w)).basis
    H = BSpline(U, np.concatenate([P * w[:, None], w[:, None]], 1), p)
    h0, h1 = H(u), H(u, nu=1)
    x = h0[:, :3] / h0[:, 3:]
    x1 = (h1[:, :3] - h1[:, 3:] * x) / h0[:, 3:]
    f = lambda u_: jnp.sum(piecewise_polynomial(pb, P, w)(u_) * g)  # noqa: E731
    got = jax.jit(jax.grad(f))(u)
    ref = np.sum(x1 * g, -1)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-11 * np.abs(ref).max())
    # jvp in the parameters and in the net at once (both tangents through the rule)
    dP = rng.normal(size=(n, 3))
    _, jv = jax.jit(lambda a, b: jax.jvp(lambda P_, u_: piecewise_polynomial(pb, P_, w)(u_),
                                         (P, u), (a, b)))(dP, np.ones(M_ROUND))
    B = basis_matrix(U, p, u)
    ref = x1 + (B * w[None, :] / (B @ w)[:, None]) @ dP
    np.testing.assert_allclose(jv, ref, rtol=0, atol=1e-11 * np.abs(ref).max())


def test_rational_hessian_in_the_weights_matches_the_cox_de_boor_path():
    # second derivatives differentiate the rule's chunked loop (primal recomputed per chunk);
    # the reference is plain autodiff of the A2.2 path (traced knots), a separate code path
    rng = np.random.default_rng(17)
    p, n = 3, 8
    U = random_open_knots(rng, n, p)
    P = jnp.asarray(rng.normal(size=(n, 2)) * 5.0)
    w = jnp.asarray(rng.uniform(0.5, 2.0, n))
    u = jnp.asarray(rng.uniform(0.0, 1.0, M_PRIME))
    g = jnp.asarray(rng.normal(size=(M_PRIME, 2)))
    c = curve(U, P, p, weights=w)
    pb = curve_evaluator(c).basis
    fast = lambda w_: jnp.sum(piecewise_polynomial(pb, P, w_)(u) * g)  # noqa: E731
    general = jax.jit(lambda w_, K: jnp.sum(evaluate_module.evaluate(
        c.replace(weights=w_, knots=(K,)), u) * g))
    H = jax.jit(jax.jacfwd(jax.grad(fast)))(w)
    H_ref = jax.hessian(general)(w, jnp.asarray(U))
    np.testing.assert_allclose(H, H_ref, rtol=0, atol=1e-11 * float(jnp.abs(H_ref).max()))
    np.testing.assert_allclose(H, H.T, rtol=0, atol=1e-11 * float(jnp.abs(H).max()))
