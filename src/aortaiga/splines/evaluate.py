"""Points and partial derivatives of B-spline / NURBS curves, surfaces and volumes.

All functions are JAX (float64) and work under ``jax.jit``, ``jax.vmap``, ``jax.grad`` and
``jax.jacfwd`` with respect to the control points, the weights, the parameters and the knot
values (the latter wherever no parameter crosses a knot, since the span index is piecewise
constant). Units are those of the control points (mm, LPS for anatomy).

Parameters: one array per parametric direction, broadcast to a common shape ``S``. Outside the
domain ``[U[p], U[n]]`` an open direction extrapolates its end polynomial pieces; a periodic
direction wraps the parameter mod the period (so it evaluates the closed, ``C^{p-k}`` geometry
everywhere; see :mod:`aortaiga.splines.basis`).

Rational splines are evaluated in homogeneous coordinates ``(w P, w)`` and their derivatives
follow from the Leibniz rule ``A^(a) = sum_{b <= a} C(a, b) w^(b) C^(a-b)`` solved for
``C^(a)`` (multi-indices ``a, b``; P&T A4.2 for curves, A4.4 for surfaces; the same formula
for volumes).

Curves with concrete knots take a fast path (:class:`PiecewisePolynomial`: per-span Taylor
coefficients of the curve, a table-driven span lookup and Horner's rule); everything else
(traced knots, surfaces, volumes) uses P&T A2.2/A2.3 basis functions.
"""

from __future__ import annotations

import functools
import itertools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._config import require_x64
from ..errors import InputError, ShapeError
from .basis import (
    PiecewiseBasis,
    _as_params,
    basis_functions,
    design_matrix,
    horner,
)
from .spline import NURBS

__all__ = [
    "evaluate",
    "evaluate_grid",
    "derivatives",
    "normals",
    "PiecewisePolynomial",
    "curve_evaluator",
    "piecewise_polynomial",
]


def _is_traced(x) -> bool:
    return isinstance(x, jax.core.Tracer)


def _check_spline(spline) -> NURBS:
    if not isinstance(spline, NURBS):
        raise InputError(f"expected an aortaiga.splines.NURBS, got {type(spline).__name__}")
    require_x64()
    return spline


def _broadcast_params(spline: NURBS, params) -> tuple[tuple[jax.Array, ...], tuple[int, ...]]:
    d = spline.pdim
    if len(params) != d:
        raise ShapeError(
            f"a {spline.kind} takes {d} parameter array(s) (one per direction), got {len(params)}"
        )
    arrs = [_as_params(x) for x in params]
    try:
        shape = tuple(np.broadcast_shapes(*[a.shape for a in arrs]))
    except ValueError:
        raise ShapeError(
            f"parameter arrays of shapes {[tuple(a.shape) for a in arrs]} do not broadcast"
        ) from None
    return tuple(jnp.broadcast_to(a, shape).reshape(-1) for a in arrs), shape


def _net(spline: NURBS) -> jax.Array:
    """Control net used in the sums: homogeneous ``(w P, w)`` if rational, else ``P``."""
    return spline.homogeneous if spline.rational else spline.control_points


# --- fast curve path -----------------------------------------------------------------------
class PiecewisePolynomial(eqx.Module):
    """A curve as per-span polynomials (the fast evaluation path for fixed knots).

    On span ``s`` (centre ``c_s``) the curve -- homogeneous ``(w x, w)`` if rational -- is
    ``sum_k coeffs[s, k] (u - c_s)^k``. Evaluation costs one span lookup, one gather of a
    ``(p + 1) F`` row and ``p`` multiply-adds per coordinate. Differentiable with respect to
    the parameters and (through :func:`curve_evaluator`) the control points and weights.

    Attributes:
        basis: the :class:`~aortaiga.splines.basis.PiecewiseBasis` (spans, centres, lookup).
        coeffs: shape ``(ns, (p + 1) * F)``, row layout ``k * F + f``; ``F = dim`` or
            ``dim + 1`` (rational, the weight last).
        rational: static.
    """

    basis: PiecewiseBasis
    coeffs: jax.Array
    rational: bool = eqx.field(static=True)

    @property
    def degree(self) -> int:
        return self.basis.degree

    @property
    def dim(self) -> int:
        f = self.coeffs.shape[1] // (self.degree + 1)
        return f - 1 if self.rational else f

    def _homogeneous(self, u: jax.Array, nd: int) -> jax.Array:
        # The barrier asks for (span, t) to be materialized once rather than the lookup being
        # re-run per output coordinate (XLA:CPU strips it before fusion and materializes the
        # lookup by itself; timed the same with and without).
        s, t = jax.lax.optimization_barrier(self.basis._locate(u))
        return _span_polynomials(self.coeffs, s, t, self.degree, nd)  # (M, nd + 1, F)

    def __call__(self, u) -> jax.Array:
        """Points, shape ``u.shape + (dim,)``."""
        u = _as_params(u)
        return _pp_points(self, u.reshape(-1)).reshape(u.shape + (self.dim,))

    def derivatives(self, u, order: int = 1) -> jax.Array:
        """``C^{(k)}(u)`` for ``k = 0 .. order``: shape ``u.shape + (order + 1, dim)``."""
        nd = _check_order(order)
        u = _as_params(u)
        return _pp_derivatives(self, u.reshape(-1), nd).reshape(u.shape + (nd + 1, self.dim))


# --- the span polynomials and their derivative rule ----------------------------------------
# Why a custom JVP: the points are linear in the coefficient table, ``y_m = sum_k
# coeffs[s_m, k] t_m^k``, and plain autodiff transposes that gather into one XLA scatter-add
# of an (M, (p + 1) F) array of update rows ``t_m^k ybar_m``. On XLA:CPU that array is either
# materialized (10^6 x 12 doubles, ~40 ms of stores on the development box) or fused into the
# scatter loop, which then evaluates it element by element (~50 ms more); either way the
# gradient cost 5-9x the evaluation. The rule below gives JAX the same linear tangent map
# written as a loop over chunks of ``_CHUNK`` parameters; JAX transposes that loop into one
# that forms the update rows of a chunk in cache and scatter-adds them at once (~1 ms per
# 10^5 rows). Because it is a JVP (not a VJP), jax.jvp/jacfwd keep working, and
# jax.grad/jacrev/linear_transpose get the transposed loop; every rule is differentiable
# again (Hessians with respect to the parameters). Measured in docs/performance.md
# ("Spline evaluation").
_CHUNK = 1024  # target parameters per chunk: update rows of a chunk (<= 128 KiB) stay in L2
_GATHER_ROWS = jax.lax.GatherDimensionNumbers(
    offset_dims=(1,), collapsed_slice_dims=(0,), start_index_map=(0,))


def _chunking(m: int) -> tuple[int, int]:
    """``(chunk, n_chunks)`` for ``m`` parameters (static); ``chunk * n_chunks <= m``.

    A divisor of ``m`` near ``_CHUNK`` if there is one (the chunked arrays are then reshapes,
    not copies); otherwise ``_CHUNK`` with an unchunked tail of ``m mod _CHUNK`` rows.
    """
    if m < 4 * _CHUNK:
        return m, 0  # small problems: the direct scatter is cheap (and one fewer loop)
    for d in range(0, _CHUNK // 2):
        for c in (_CHUNK - d, _CHUNK + d):
            if m % c == 0:
                return c, m // c
    return _CHUNK, m // _CHUNK


def _power_weights(t: jax.Array, p: int, nd: int) -> jax.Array:
    """``W[m, d, k] = k! / (k - d)! t_m^(k - d)`` (0 for ``k < d``): shape ``(M, nd + 1, p + 1)``,
    so that ``d^d/dt^d sum_k c_k t^k = sum_k W[., d, k] c_k``. ``t`` has shape ``(M, 1)``."""
    pows = [jnp.ones_like(t)]
    for _ in range(p):
        pows.append(pows[-1] * t)
    zero = jnp.zeros_like(t)
    rows = []
    for d in range(nd + 1):
        cols = [zero if k < d else float(math.perm(k, d)) * pows[k - d] for k in range(p + 1)]
        rows.append(jnp.concatenate(cols, axis=1))
    return jnp.stack(rows, axis=1)


@functools.partial(jax.checkpoint, static_argnums=(3, 4))
def _chunk_tangent(dcoeffs: jax.Array, s: jax.Array, t: jax.Array, p: int, nd: int) -> jax.Array:
    """The tangent map on one chunk: ``(C, (nd + 1) F)`` from a coefficient tangent.

    ``s``, ``t`` of shape ``(C, 1)``. Written as broadcast products and a sum (no slices of the
    gathered rows) so that its transpose is one fused ``W^T ybar`` product per chunk followed
    by the scatter-add; ``jax.checkpoint`` recomputes ``W`` from ``t`` in the transposed loop
    instead of storing it (it would be an (M, nd + 1, p + 1) array)."""
    c = s.shape[0]
    rows = jax.lax.gather(dcoeffs, s, _GATHER_ROWS, (1, dcoeffs.shape[1]),
                          mode=jax.lax.GatherScatterMode.PROMISE_IN_BOUNDS)
    rows = rows.reshape(c, 1, p + 1, -1)  # (C, 1, p + 1, F)
    w = _power_weights(t, p, nd)[:, :, :, None]  # (C, nd + 1, p + 1, 1)
    return jnp.sum(w * rows, axis=2).reshape(c, -1)


def _by_chunks(chunk_fn, s: jax.Array, t: jax.Array) -> jax.Array:
    """``chunk_fn(s_c, t_c)`` (``(C, 1)`` each, result ``(C, W)``) over all chunks: ``(M, W)``."""
    m = s.shape[0]
    chunk, n_chunks = _chunking(m)
    main = chunk * n_chunks
    parts = []
    if n_chunks:
        xs = (s[:main].reshape(n_chunks, chunk, 1), t[:main].reshape(n_chunks, chunk, 1))
        _, ys = jax.lax.scan(lambda carry, x: (carry, chunk_fn(*x)), None, xs)
        parts.append(ys.reshape(main, -1))
    if main < m:
        parts.append(chunk_fn(s[main:, None], t[main:, None]))
    return parts[0] if len(parts) == 1 else jnp.concatenate(parts)


def _span_tangent(dcoeffs: jax.Array, s: jax.Array, t: jax.Array, p: int, nd: int) -> jax.Array:
    """``sum_k W[m, d, k] dcoeffs[s_m, k]``, shape ``(M, nd + 1, F)``, as a loop over chunks."""
    out = _by_chunks(lambda sc, tc: _chunk_tangent(dcoeffs, sc, tc, p, nd), s, t)
    return out.reshape(s.shape[0], nd + 1, -1)


@functools.partial(jax.custom_jvp, nondiff_argnums=(3, 4))
def _span_polynomials(coeffs: jax.Array, s: jax.Array, t: jax.Array, p: int, nd: int) -> jax.Array:
    """``d^d/dt^d sum_k coeffs[s_m, k] t_m^k`` for ``d = 0 .. nd``: shape ``(M, nd + 1, F)``.

    ``coeffs`` of shape ``(ns, (p + 1) F)`` (row layout ``k F + f``), ``s`` int32 spans and
    ``t`` local offsets, both ``(M,)``. Horner's rule; see the rule below for derivatives."""
    return horner(coeffs[s].reshape(s.shape[0], p + 1, -1), t, nd)


@functools.partial(_span_polynomials.defjvp, symbolic_zeros=True)
def _span_polynomials_jvp(p, nd, primals, tangents):
    coeffs, s, t = primals
    dcoeffs, _, dt = tangents  # the span index is piecewise constant: no tangent
    zero = jax.custom_derivatives.SymbolicZero
    tangent = None
    if type(dt) is zero:
        out = _span_polynomials(coeffs, s, t, p, nd)
    else:  # d/dt of the d-th derivative is the (d + 1)-th
        full = horner(coeffs[s].reshape(s.shape[0], p + 1, -1), t, nd + 1)
        out, tangent = full[:, : nd + 1], full[:, 1:] * dt[:, None, None]
    if type(dcoeffs) is not zero:
        dc = _span_tangent(dcoeffs, s, t, p, nd)
        tangent = dc if tangent is None else tangent + dc
    if tangent is None:
        tangent = jnp.zeros_like(out)
    return out, tangent


def _rational_points_impl(coeffs: jax.Array, s: jax.Array, t: jax.Array, p: int) -> jax.Array:
    """Points ``A / w`` of a rational curve, shape ``(M, dim)`` (arguments as
    :func:`_span_polynomials`, ``F = dim + 1``). The weight polynomial is gathered from its own
    table: with one gather of all ``(p + 1) F`` coefficients XLA materializes the gathered rows
    for its two consumers (``A`` and ``w``), which made rational points ~4x slower."""
    ns = coeffs.shape[0]
    c = coeffs.reshape(ns, p + 1, -1)
    w = horner(c[:, :, -1:][s], t)[:, 0, 0]
    a = horner(c[:, :, :-1][s], t)[:, 0]
    return a / w[:, None]


@functools.partial(jax.checkpoint, static_argnums=(4,))
def _chunk_rational_tangent(coeffs, dcoeffs, s, t, p: int) -> jax.Array:
    """Quotient-rule tangent ``(dA - x dw) / w`` of the points of one chunk, ``(C, dim)``.
    Checkpointed so that the transposed loop recomputes ``x, w`` of the chunk from the
    coefficient table instead of storing them for all points."""
    rows = jax.lax.gather(coeffs, s, _GATHER_ROWS, (1, coeffs.shape[1]),
                          mode=jax.lax.GatherScatterMode.PROMISE_IN_BOUNDS)
    # Horner for the primal (A, w): it is not transposed, and a product-sum here becomes an
    # XLA:CPU library reduction per chunk (the transposed loop measured 1.6x slower)
    a = horner(rows.reshape(s.shape[0], p + 1, -1), t[:, 0])[:, 0]
    da = _chunk_tangent(dcoeffs, s, t, p, 0)
    w = a[:, -1:]
    return (da[:, :-1] - (a[:, :-1] / w) * da[:, -1:]) / w


@functools.partial(jax.custom_jvp, nondiff_argnums=(3,))
def _rational_points(coeffs: jax.Array, s: jax.Array, t: jax.Array, p: int) -> jax.Array:
    """:func:`_rational_points_impl` with the chunked tangent rule of :func:`_span_polynomials`
    (the quotient rule applied chunk by chunk, so the gradient with respect to points and
    weights is again one scatter-add per chunk)."""
    return _rational_points_impl(coeffs, s, t, p)


@functools.partial(_rational_points.defjvp, symbolic_zeros=True)
def _rational_points_jvp(p, primals, tangents):
    coeffs, s, t = primals
    dcoeffs, _, dt = tangents
    zero = jax.custom_derivatives.SymbolicZero
    tangent = None
    if type(dt) is zero:
        out = _rational_points_impl(coeffs, s, t, p)
    else:
        out, tangent = jax.jvp(lambda tt: _rational_points_impl(coeffs, s, tt, p), (t,), (dt,))
    if type(dcoeffs) is not zero:
        dc = _by_chunks(lambda sc, tc: _chunk_rational_tangent(coeffs, dcoeffs, sc, tc, p), s, t)
        tangent = dc if tangent is None else tangent + dc
    if tangent is None:
        tangent = jnp.zeros_like(out)
    return out, tangent


# One compiled function per (structure, parameter shape) instead of an XLA compilation per
# primitive in eager mode; under an outer jit these simply inline.
@jax.jit
def _pp_points(pp: PiecewisePolynomial, u: jax.Array) -> jax.Array:
    if pp.rational:
        s, t = jax.lax.optimization_barrier(pp.basis._locate(u))
        return _rational_points(pp.coeffs, s, t, pp.degree)
    return pp._homogeneous(u, 0)[:, 0]


@functools.partial(jax.jit, static_argnames=("nd",))
def _pp_derivatives(pp: PiecewisePolynomial, u: jax.Array, nd: int) -> jax.Array:
    a = pp._homogeneous(u, nd)
    return _rational_from_homogeneous(a, (nd,)) if pp.rational else a


@functools.lru_cache(maxsize=64)
def _cached_basis(knot_bytes: bytes, degree: int, periodic: bool) -> PiecewiseBasis:
    return PiecewiseBasis(np.frombuffer(knot_bytes, dtype=np.float64), degree, periodic)


def _piecewise_basis(knots, degree: int, periodic: bool) -> PiecewiseBasis:
    u = np.ascontiguousarray(np.asarray(knots, dtype=np.float64))
    return _cached_basis(u.tobytes(), int(degree), bool(periodic))


def curve_evaluator(spline: NURBS) -> PiecewisePolynomial:
    """The fast evaluator of a curve: a :class:`PiecewisePolynomial`.

    The knots must be concrete (the span structure is computed on the host; the result is
    cached per knot vector); the control points and weights may be traced, so
    ``jax.grad(lambda P: curve_evaluator(c.replace(control_points=P))(u).sum())`` works.
    Build it once and call it many times (``jax.jit(curve_evaluator(c).__call__)`` or pass it
    as a pytree argument) for the best speed.
    """
    spline = _check_spline(spline)
    if spline.pdim != 1:
        raise ShapeError(f"curve_evaluator takes a curve, got a {spline.kind}")
    if _is_traced(spline.knots[0]):
        raise InputError(
            "curve_evaluator needs concrete knots; build it outside jax.jit, or use "
            "evaluate/derivatives (which handle traced knots)"
        )
    pb = _piecewise_basis(spline.knots[0], spline.degrees[0], spline.periodic[0])
    return piecewise_polynomial(pb, spline.control_points, spline.weights if spline.rational else None)


def piecewise_polynomial(basis: PiecewiseBasis, control_points, weights=None) -> PiecewisePolynomial:
    """A curve on a fixed :class:`~aortaiga.splines.basis.PiecewiseBasis` from its net.

    Args:
        basis: built once (outside any transformation) from the concrete knot vector.
        control_points: shape ``(n, dim)`` (wrapped net if periodic); may be traced.
        weights: shape ``(n,)`` for a rational curve, or ``None``; may be traced.

    Use this inside ``jax.jit``/``jax.grad`` when differentiating with respect to the net:
    ``jax.grad(lambda P: piecewise_polynomial(pb, P)(u).sum())``.
    """
    p = basis.degree
    P = jnp.asarray(control_points, dtype=jnp.float64)
    if P.ndim != 2 or P.shape[0] != basis.n_functions:
        raise ShapeError(
            f"control_points must have shape ({basis.n_functions}, dim) for this basis, got "
            f"{tuple(P.shape)}"
        )
    rational = weights is not None
    if rational:
        w = jnp.asarray(weights, dtype=jnp.float64)
        if w.shape != (basis.n_functions,):
            raise ShapeError(f"weights must have shape ({basis.n_functions},), got {tuple(w.shape)}")
        P = jnp.concatenate([P * w[:, None], w[:, None]], axis=1)
    return PiecewisePolynomial(basis, _curve_coefficients(basis, P), rational)


@jax.jit
def _curve_coefficients(basis: PiecewiseBasis, net: jax.Array) -> jax.Array:
    """``(ns, (p + 1) F)`` Taylor coefficients of the curve: local basis rows times net."""
    p = basis.degree
    idx = basis.first[:, None] + jnp.arange(p + 1)  # (ns, p + 1)
    local = net[idx]  # (ns, p + 1, F)
    c = basis.coeffs.reshape(-1, p + 1, p + 1)  # [s, k, j]
    coeffs = jnp.einsum("skj,sjf->skf", c, local)
    return coeffs.reshape(coeffs.shape[0], -1)


# --- general path --------------------------------------------------------------------------
def _homogeneous_derivatives(spline: NURBS, params: tuple[jax.Array, ...], nd: int) -> jax.Array:
    """``A[m, a_1, ..., a_d, f] = d^{|a|}/du^a`` of the (homogeneous) net sum, ``a_i <= nd``."""
    d = spline.pdim
    idx, vals = [], []
    for U, p, per, u in zip(spline.knots, spline.degrees, spline.periodic, params):
        span, v = basis_functions(U, p, u, n_derivs=nd, periodic=per)  # (M,), (M, nd+1, p+1)
        idx.append(span[:, None] - p + jnp.arange(p + 1))
        vals.append(v)
    net = _net(spline)
    # Contract one direction at a time with broadcast multiply-adds over the (static) local
    # index: XLA fuses these, whereas an einsum becomes M tiny batched matmuls (~10x slower).
    if d == 1:
        local = net[idx[0]]  # (M, p+1, F)
        return _contract(vals[0], local, axis=1)  # (M, nd+1, F)
    if d == 2:
        local = net[idx[0][:, :, None], idx[1][:, None, :]]  # (M, p+1, q+1, F)
        t = _contract(vals[1], local, axis=2)  # (M, p+1, nd+1, F)
        return _contract(vals[0], t, axis=1)  # (M, nd+1, nd+1, F)
    local = net[idx[0][:, :, None, None], idx[1][:, None, :, None], idx[2][:, None, None, :]]
    t = _contract(vals[2], local, axis=3)
    t = _contract(vals[1], t, axis=2)
    return _contract(vals[0], t, axis=1)


def _contract(vals: jax.Array, local: jax.Array, axis: int) -> jax.Array:
    """``out[m, ..., a, ...] = sum_j vals[m, a, j] local[m, ..., j, ...]`` (``j`` at ``axis``,
    replaced by the derivative index ``a``)."""
    n_local = local.shape[axis]
    out = None
    for j in range(n_local):
        lj = jnp.expand_dims(jnp.take(local, j, axis=axis), axis)  # (M, ..., 1, ...)
        vj = vals[:, :, j].reshape((vals.shape[0],) + (1,) * (axis - 1) + (vals.shape[1],)
                                   + (1,) * (local.ndim - axis - 1))
        term = vj * lj
        out = term if out is None else out + term
    return out


def _rational_from_homogeneous(a: jax.Array, orders: tuple[int, ...]) -> jax.Array:
    """Derivatives of ``x = A / w`` from those of ``(A, w)`` (last axis), any parametric
    dimension: ``x^(a) = (A^(a) - sum_{0 < b <= a} C(a, b) w^(b) x^(a-b)) / w`` (P&T A4.2,
    A4.4 generalized to multi-indices). ``a`` has shape ``(M, o_1+1, ..., o_d+1, F)``."""
    A, w = a[..., :-1], a[..., -1]
    ranges = [range(o + 1) for o in orders]
    x: dict[tuple[int, ...], jax.Array] = {}
    w0 = w[(slice(None),) + (0,) * len(orders)][:, None]
    for alpha in itertools.product(*ranges):
        acc = A[(slice(None),) + alpha]
        for beta in itertools.product(*[range(ai + 1) for ai in alpha]):
            if not any(beta):
                continue
            coef = math.prod(math.comb(ai, bi) for ai, bi in zip(alpha, beta))
            rest = tuple(ai - bi for ai, bi in zip(alpha, beta))
            acc = acc - coef * w[(slice(None),) + beta][:, None] * x[rest]
        x[alpha] = acc / w0
    xp = np if isinstance(a, np.ndarray) else jnp  # NumPy in, NumPy out (aortaiga.splines.host)
    out = xp.stack([x[al] for al in itertools.product(*ranges)], axis=1)
    return out.reshape((a.shape[0],) + tuple(o + 1 for o in orders) + (A.shape[-1],))


def _check_order(order) -> int:
    if isinstance(order, bool) or not isinstance(order, (int, np.integer)) or order < 0:
        raise InputError(f"derivative order must be a non-negative Python int, got {order!r}")
    return int(order)


def _use_fast_path(spline: NURBS) -> bool:
    return spline.pdim == 1 and not _is_traced(spline.knots[0])


def evaluate(spline: NURBS, *params) -> jax.Array:
    """Points of a curve, surface or volume.

    Args:
        spline: a :class:`~aortaiga.splines.NURBS`.
        *params: one parameter array per direction (``u``; ``u, v``; ``u, v, w``), broadcast
            to a common shape ``S``.

    Returns:
        float64, shape ``S + (dim,)``, in the units of the control points.

    Raises:
        ShapeError: wrong number of parameter arrays, or shapes that do not broadcast.
    """
    spline = _check_spline(spline)
    flat, shape = _broadcast_params(spline, params)
    if _use_fast_path(spline):
        return curve_evaluator(spline)(flat[0]).reshape(shape + (spline.dim,))
    return _general_points(spline, flat).reshape(shape + (spline.dim,))


@jax.jit
def _general_points(spline: NURBS, flat: tuple[jax.Array, ...]) -> jax.Array:
    a = _homogeneous_derivatives(spline, flat, 0)
    a = a.reshape(a.shape[0], a.shape[-1])
    return a[:, :-1] / a[:, -1:] if spline.rational else a


@functools.partial(jax.jit, static_argnames=("nd",))
def _general_derivatives(spline: NURBS, flat: tuple[jax.Array, ...], nd: int) -> jax.Array:
    a = _homogeneous_derivatives(spline, flat, nd)
    return _rational_from_homogeneous(a, (nd,) * spline.pdim) if spline.rational else a


def derivatives(spline: NURBS, *params, order: int = 1) -> jax.Array:
    """All partial derivatives up to ``order`` in each direction.

    Args:
        spline: curve, surface or volume (rational or not).
        *params: as :func:`evaluate` (common shape ``S``).
        order: ``k``, the highest derivative order *per direction* (static).

    Returns:
        float64 array ``D`` with
        * curve: shape ``S + (k + 1, dim)``, ``D[..., a, :] = d^a C / du^a``;
        * surface: shape ``S + (k + 1, k + 1, dim)``,
          ``D[..., a, b, :] = d^{a+b} S / (du^a dv^b)``;
        * volume: shape ``S + (k + 1, k + 1, k + 1, dim)``,
          ``D[..., a, b, c, :] = d^{a+b+c} V / (du^a dv^b dw^c)``.
        ``D[..., 0, ..., 0, :]`` is the point. All mixed derivatives with each ``a_i <= k`` are
        included (so also those of total order ``> k``); derivatives above the degree in a
        direction are zero for B-splines (not for NURBS).
    """
    spline = _check_spline(spline)
    nd = _check_order(order)
    flat, shape = _broadcast_params(spline, params)
    d = spline.pdim
    if _use_fast_path(spline):
        out = curve_evaluator(spline).derivatives(flat[0], nd)
    else:
        out = _general_derivatives(spline, flat, nd)
    return out.reshape(shape + (nd + 1,) * d + (spline.dim,))


def normals(surface: NURBS, u, v) -> jax.Array:
    """Unit normals ``S_u x S_v / |S_u x S_v|`` of a surface in 3-D, shape ``S + (3,)``.

    The orientation follows the parametrization (right-hand rule in ``u, v``). At degenerate
    points (``S_u x S_v = 0``, e.g. a collapsed edge) the result is NaN.
    """
    surface = _check_spline(surface)
    if surface.pdim != 2 or surface.dim != 3:
        raise ShapeError(
            f"normals need a surface in 3-D, got a {surface.kind} with dim = {surface.dim}"
        )
    D = derivatives(surface, u, v, order=1)
    n = jnp.cross(D[..., 1, 0, :], D[..., 0, 1, :])
    return n / jnp.linalg.norm(n, axis=-1, keepdims=True)


def evaluate_grid(spline: NURBS, *axes) -> jax.Array:
    """Points on the tensor grid of 1-d parameter arrays.

    Args:
        spline: curve, surface or volume.
        *axes: one 1-d array per direction, of lengths ``m_1, ..., m_d``.

    Returns:
        shape ``(m_1, ..., m_d, dim)``: ``out[i, j, ...] = spline(axes[0][i], axes[1][j], ...)``.
        Cheaper than :func:`evaluate` on a meshgrid: each direction's basis is computed once
        and contracted with the net (dense collocation matrices, so meant for grids of up to
        a few thousand points per axis).
    """
    spline = _check_spline(spline)
    d = spline.pdim
    if len(axes) != d:
        raise ShapeError(f"a {spline.kind} takes {d} parameter axes, got {len(axes)}")
    mats = []
    for U, p, per, ax in zip(spline.knots, spline.degrees, spline.periodic, axes):
        ax = _as_params(ax)
        if ax.ndim != 1:
            raise ShapeError(f"grid axes must be 1-d arrays, got shape {tuple(ax.shape)}")
        if per:  # wrapped parameters against the full (wrapped) net
            n = U.shape[0] - p - 1
            ax = U[p] + jnp.mod(ax - U[p], U[n] - U[p])
        mats.append(design_matrix(U, p, ax))
    net = _net(spline)
    letters = "ijk"[:d]
    spec = ",".join(f"{o}{c}" for o, c in zip("abc", letters)) + f",{letters}f->{'abc'[:d]}f"
    a = jnp.einsum(spec, *mats, net)
    if spline.rational:
        a = a[..., :-1] / a[..., -1:]
    return a
