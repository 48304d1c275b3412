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

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .._config import is_traced, require_x64
from ..errors import InputError, ShapeError
from ._core import rational_derivatives
from ._nurbs_data import NURBSData
from .basis import (
    PiecewiseBasis,
    _as_params,
    basis_functions,
    design_matrix,
    horner,
    locate,
)
from .span_ops import offset_tangent, rational_gather, rational_parts, span_gather

__all__ = [
    "evaluate",
    "evaluate_grid",
    "derivatives",
    "normals",
    "PiecewisePolynomial",
    "curve_evaluator",
    "piecewise_polynomial",
]


def _check_spline(spline) -> NURBSData:
    if not isinstance(spline, NURBSData):
        raise InputError(f"expected an aortaiga.splines.NURBS, got {type(spline).__name__}")
    require_x64()
    return spline


def _broadcast_params(spline: NURBSData, params) -> tuple[tuple[jax.Array, ...], tuple[int, ...]]:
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


def _net(spline: NURBSData) -> jax.Array:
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
    coeffs: Float[Array, "ns row"]
    rational: bool = eqx.field(static=True)

    @property
    def degree(self) -> int:
        return self.basis.degree

    @property
    def dim(self) -> int:
        f = self.coeffs.shape[1] // (self.degree + 1)
        return f - 1 if self.rational else f

    def _homogeneous(self, u: jax.Array, nd: int) -> jax.Array:
        loc, n_steps = self.basis.locator
        return _span_polynomials(self.coeffs, self.basis._wrap(u), loc, n_steps, self.degree, nd)

    def __call__(self, u: Float[ArrayLike, " *batch"]) -> Float[Array, "*batch dim"]:
        """Points, shape ``u.shape + (dim,)``."""
        u = _as_params(u)
        return _pp_points(self, u.reshape(-1)).reshape(u.shape + (self.dim,))

    def derivatives(
        self,
        u: Float[ArrayLike, " *batch"],
        order: int = 1,
    ) -> Float[Array, "*batch order_plus_1 dim"]:
        """``C^{(k)}(u)`` for ``k = 0 .. order``: shape ``u.shape + (order + 1, dim)``."""
        nd = _check_order(order)
        u = _as_params(u)
        return _pp_derivatives(self, u.reshape(-1), nd).reshape(u.shape + (nd + 1, self.dim))


# --- the span polynomials and their derivative rule ----------------------------------------
# Why a custom JVP: the points are linear in the coefficient table,
# ``y_m = sum_k coeffs[s_m, k] t_m^k``, and plain autodiff transposes that gather into one XLA
# scatter-add of an (M, (p + 1) F) array of update rows ``t_m^k ybar_m``. On XLA:CPU that array
# is either materialized (M (p + 1) F doubles of stores) or fused into the scatter loop, which
# then evaluates it element by element; either way the gradient costs several evaluations. The
# rule below gives JAX the same linear tangent map as the primitive :func:`span_ops.span_gather`,
# whose transpose :func:`span_ops.span_moments` is a C++ kernel on the CPU (or a chunked XLA
# loop; see :mod:`aortaiga.splines.span_ops`). Because it is a JVP (not a VJP), jax.jvp/jacfwd
# keep working, and jax.grad/jacrev/linear_transpose get the transposed map; every rule is
# differentiable again (Hessians with respect to the parameters). Measured in
# docs/performance.md ("Spline evaluation").


def _located(u, loc, n_steps):
    # The barrier asks for (span, t) to be materialized once rather than the lookup being
    # re-run per output coordinate (XLA:CPU strips it before fusion and materializes the
    # lookup by itself; timed the same with and without).
    return jax.lax.optimization_barrier(locate(u, loc, n_steps))


@functools.partial(jax.custom_jvp, nondiff_argnums=(3, 4, 5))
def _span_polynomials(coeffs, u, loc, n_steps: int, p: int, nd: int) -> jax.Array:
    """``d^d/dt^d sum_k coeffs[s_m, k] t_m^k`` for ``d = 0 .. nd``: shape ``(M, nd + 1, F)``.

    ``coeffs`` of shape ``(ns, (p + 1) F)`` (row layout ``k F + f``); ``u`` of shape ``(M,)``
    in the domain, located by ``loc, n_steps`` (:attr:`PiecewiseBasis.locator`). Horner's
    rule; see the rule below for derivatives."""
    s, t = _located(u, loc, n_steps)
    return horner(coeffs[s].reshape(s.shape[0], p + 1, -1), t, nd)


@functools.partial(_span_polynomials.defjvp, symbolic_zeros=True)
def _span_polynomials_jvp(n_steps, p, nd, primals, tangents):
    coeffs, u, loc = primals
    dcoeffs, du, dloc = tangents  # the spans are piecewise constant: only t = u - c_s moves
    zero = jax.custom_derivatives.SymbolicZero
    s, t = _located(u, loc, n_steps)
    dt = offset_tangent(du, dloc[2], lambda: s)
    tangent = None
    if dt is None:
        out = horner(coeffs[s].reshape(s.shape[0], p + 1, -1), t, nd)
    else:  # d/dt of the d-th derivative is the (d + 1)-th
        full = horner(coeffs[s].reshape(s.shape[0], p + 1, -1), t, nd + 1)
        out, tangent = full[:, : nd + 1], full[:, 1:] * dt[:, None, None]
    if type(dcoeffs) is not zero:
        dc = span_gather(dcoeffs, u, loc, n_steps, p, nd)
        tangent = dc if tangent is None else tangent + dc
    if tangent is None:
        tangent = jnp.zeros_like(out)
    return out, tangent


@functools.partial(jax.custom_jvp, nondiff_argnums=(3, 4))
def _rational_points(coeffs, u, loc, n_steps: int, p: int) -> jax.Array:
    """Points ``A / w`` of a rational curve, shape ``(M, dim)`` (arguments as
    :func:`_span_polynomials`), with the tangent rule of :func:`_span_polynomials` and the
    quotient rule ``(dA - x dw) / w`` as the primitive :func:`span_ops.rational_gather`, whose
    transpose (the gradient with respect to points and weights) is one kernel pass."""
    a, w = rational_parts(coeffs, *_located(u, loc, n_steps), p)
    return a / w[:, None]


@functools.partial(_rational_points.defjvp, symbolic_zeros=True)
def _rational_points_jvp(n_steps, p, primals, tangents):
    coeffs, u, loc = primals
    dcoeffs, du, dloc = tangents
    zero = jax.custom_derivatives.SymbolicZero
    s, t = _located(u, loc, n_steps)
    dt = offset_tangent(du, dloc[2], lambda: s)
    tangent = None
    if dt is None:
        a, w = rational_parts(coeffs, s, t, p)
        out = a / w[:, None]
    else:
        (a, w), (da, dw) = jax.jvp(lambda tt: rational_parts(coeffs, s, tt, p), (t,), (dt,))
        out = a / w[:, None]
        tangent = (da - out * dw[:, None]) / w[:, None]
    if type(dcoeffs) is not zero:
        dc = rational_gather(dcoeffs, coeffs, u, loc, n_steps, p)
        tangent = dc if tangent is None else tangent + dc
    if tangent is None:
        tangent = jnp.zeros_like(out)
    return out, tangent


# One compiled function per (structure, parameter shape) instead of an XLA compilation per
# primitive in eager mode; under an outer jit these simply inline.
@jax.jit
def _pp_points(pp: PiecewisePolynomial, u: jax.Array) -> jax.Array:
    if pp.rational:
        loc, n_steps = pp.basis.locator
        return _rational_points(pp.coeffs, pp.basis._wrap(u), loc, n_steps, pp.degree)
    return pp._homogeneous(u, 0)[:, 0]


@functools.partial(jax.jit, static_argnames=("nd",))
def _pp_derivatives(pp: PiecewisePolynomial, u: jax.Array, nd: int) -> jax.Array:
    a = pp._homogeneous(u, nd)
    return rational_derivatives(a, (nd,)) if pp.rational else a


@functools.lru_cache(maxsize=64)
def _cached_basis(knot_bytes: bytes, degree: int, periodic: bool) -> PiecewiseBasis:
    return PiecewiseBasis(np.frombuffer(knot_bytes, dtype=np.float64), degree, periodic)


def _piecewise_basis(knots, degree: int, periodic: bool) -> PiecewiseBasis:
    u = np.ascontiguousarray(np.asarray(knots, dtype=np.float64))
    return _cached_basis(u.tobytes(), int(degree), bool(periodic))


def curve_evaluator(spline: NURBSData) -> PiecewisePolynomial:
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
    if is_traced(spline.knots[0]):
        raise InputError(
            "curve_evaluator needs concrete knots; build it outside jax.jit, or use "
            "evaluate/derivatives (which handle traced knots)"
        )
    pb = _piecewise_basis(spline.knots[0], spline.degrees[0], spline.periodic[0])
    return piecewise_polynomial(pb, spline.control_points, spline.weights if spline.rational else None)


def piecewise_polynomial(
    basis: PiecewiseBasis,
    control_points: Float[ArrayLike, "n dim"],
    weights: Float[ArrayLike, " n"] | None = None,
) -> PiecewisePolynomial:
    """A curve on a fixed :class:`~aortaiga.splines.basis.PiecewiseBasis` from its net.

    Args:
        basis: built once (outside any transformation) from the concrete knot vector.
        control_points: shape ``(n, dim)`` (wrapped net if periodic); may be traced.
        weights: shape ``(n,)`` for a rational curve, or ``None``; may be traced.

    Use this inside ``jax.jit``/``jax.grad`` when differentiating with respect to the net:
    ``jax.grad(lambda P: piecewise_polynomial(pb, P)(u).sum())``.
    """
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
def _homogeneous_derivatives(spline: NURBSData, params: tuple[jax.Array, ...], nd: int) -> jax.Array:
    """``A[m, a_1, ..., a_d, f] = d^{|a|}/du^a`` of the (homogeneous) net sum, ``a_i <= nd``."""
    d = spline.pdim
    idx, vals = [], []
    for U, p, per, u in zip(spline.knots, spline.degrees, spline.periodic, params):
        span, v = basis_functions(U, p, u, n_derivs=nd, periodic=per)  # (M,), (M, nd+1, p+1)
        idx.append(span[:, None] - p + jnp.arange(p + 1))
        vals.append(v)
    net = _net(spline)
    # Contract one direction at a time with broadcast multiply-adds over the (static) local
    # index: XLA fuses these, whereas an einsum becomes M tiny batched matmuls (much slower).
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


def _check_order(order) -> int:
    if isinstance(order, bool) or not isinstance(order, (int, np.integer)) or order < 0:
        raise InputError(f"derivative order must be a non-negative Python int, got {order!r}")
    return int(order)


def _use_fast_path(spline: NURBSData) -> bool:
    return spline.pdim == 1 and not is_traced(spline.knots[0])


def evaluate(spline: NURBSData, *params: Float[ArrayLike, " *batch"]) -> Float[Array, "*batch dim"]:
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
def _general_points(spline: NURBSData, flat: tuple[jax.Array, ...]) -> jax.Array:
    a = _homogeneous_derivatives(spline, flat, 0)
    a = a.reshape(a.shape[0], a.shape[-1])
    return a[:, :-1] / a[:, -1:] if spline.rational else a


@functools.partial(jax.jit, static_argnames=("nd",))
def _general_derivatives(spline: NURBSData, flat: tuple[jax.Array, ...], nd: int) -> jax.Array:
    a = _homogeneous_derivatives(spline, flat, nd)
    return rational_derivatives(a, (nd,) * spline.pdim) if spline.rational else a


def derivatives(
    spline: NURBSData, *params: Float[ArrayLike, " *batch"], order: int = 1
) -> Float[Array, "*batch_orders dim"]:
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


def normals(
    surface: NURBSData, u: Float[ArrayLike, " *batch"], v: Float[ArrayLike, " *batch"]
) -> Float[Array, "*batch 3"]:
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


def evaluate_grid(spline: NURBSData, *axes: Float[ArrayLike, " m"]) -> Float[Array, "*grid dim"]:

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
