"""The linear maps behind the fast curve evaluator's derivatives, as JAX primitives.

A curve with concrete knots is evaluated from per-span Taylor coefficients
(:class:`aortaiga.splines.PiecewisePolynomial`): with span index ``s_m`` and local offset
``t_m = u_m - centres[s_m]`` of parameter ``u_m`` (found by :func:`basis.locate`), the
``d``-th derivative is ::

    y[m, d, f] = sum_k W[m, d, k] c[s_m, k F + f],   W[m, d, k] = k! / (k - d)! t_m^(k - d)

(``0`` for ``k < d``). Two linear maps are involved:

* :func:`span_gather` ``c -> y``: the tangent map with respect to the coefficient table (what
  ``jax.jvp`` / ``jax.jacfwd`` with respect to control points and weights compute);
* :func:`span_moments` ``ybar -> cbar``, its transpose: ``cbar[r, k F + f] = sum_{m: s_m = r}
  sum_d W[m, d, k] ybar[m, d, f]`` (what ``jax.grad`` / ``jax.vjp`` compute).

Each is a primitive whose transpose is the other, with JVP rules in all arguments
(``d W[., d, k] / dt = W[., d + 1, k]``, so derivatives with respect to the parameters are the
same maps with one more derivative order) and batching rules (a batch of tables folds into the
column axis, a batch of parameters into the parameter axis). So ``grad``, ``jacfwd``,
``jacrev``, ``vmap`` and Hessians work.

Why primitives: on XLA:CPU a scatter-add is one serial loop with index arithmetic and a bounds
check per element, and ``span_moments`` is a scatter of ``(p + 1) F`` values per parameter after
the span lookup has written spans and offsets to memory, which made the gradient several times
the cost of the evaluation (docs/performance.md). On the CPU, :func:`span_moments` and
:func:`rational_moments` therefore lower to C++ kernels (XLA FFI handlers in the extension
``aortaiga.splines._span_kernels``, source ``_kernels/span_moments.cc``) when that extension was
built: one pass over ``u`` and ``ybar`` that finds each span itself (the same operations as
:func:`basis.lookup_spans`), recomputes ``A`` and ``w`` of a rational curve by Horner's rule,
and accumulates into the table, in parts on XLA's intra-op thread pool summed in a fixed order.
Otherwise, and on other platforms, they run the XLA code below (a loop over chunks of
parameters, each forming its update rows in cache and scatter-adding them). :data:`KERNEL` (from
:mod:`aortaiga.splines._ffi`) says which one is in use and why; ``AORTAIGA_DISABLE_KERNELS=1``
in the environment (read at import) selects the XLA code. The two paths agree to round-off
(tests/test_span_ops.py).

The primitives take the parameters ``u`` (already wrapped into the domain of a periodic curve)
with the lookup arrays ``loc = (table, breaks, centres, lo, scale)`` and the static
``n_steps`` of :attr:`basis.PiecewiseBasis.locator`, so the lookup is never materialized for
the kernels. Shapes: ``c`` ``(ns, (p + 1) F)`` (row layout ``k F + f``), ``u`` ``(M,)``,
``y`` / ``ybar`` ``(M, nd + 1, F)``. Derivatives flow to ``c`` / ``ybar``, ``u`` and
``centres``; the other lookup arrays only choose spans (piecewise constant). Units are those
of the coefficients and parameters (mm and LPS for anatomy).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from jax.extend.core import Primitive
from jax.interpreters import ad, batching, mlir

from ._ffi import FFI_TARGETS, KERNEL
from .basis import horner, locate

__all__ = [
    "span_gather",
    "span_moments",
    "rational_gather",
    "rational_moments",
    "rational_parts",
    "KERNEL",
    "FFI_TARGETS",
]

# --- the XLA implementations (also the reference the kernel is tested against) ------------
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


def power_weights(t: jax.Array, p: int, nd: int) -> jax.Array:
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


def _chunk_gather(c: jax.Array, s: jax.Array, t: jax.Array, p: int, nd: int) -> jax.Array:
    """:func:`span_gather` on one chunk, ``(C, (nd + 1) F)``; ``s``, ``t`` of shape ``(C, 1)``.

    Written as broadcast products and a sum (no slices of the gathered rows) so that its
    transpose is one fused ``W^T ybar`` product per chunk followed by the scatter-add."""
    n, f = s.shape[0], c.shape[1] // (p + 1)
    rows = jax.lax.gather(c, s, _GATHER_ROWS, (1, c.shape[1]),
                          mode=jax.lax.GatherScatterMode.PROMISE_IN_BOUNDS)
    rows = rows.reshape(n, 1, p + 1, f)  # (C, 1, p + 1, F)
    w = power_weights(t, p, nd)[:, :, :, None]  # (C, nd + 1, p + 1, 1)
    return jnp.sum(w * rows, axis=2).reshape(n, (nd + 1) * f)


# jax.checkpoint: the transposed loop recomputes W from t instead of storing it for all
# parameters (it would be an (M, nd + 1, p + 1) array)
_chunk_gather_remat = jax.checkpoint(_chunk_gather, static_argnums=(3, 4))


def _by_chunks(chunk_fn, s: jax.Array, t: jax.Array) -> jax.Array:
    """``chunk_fn(s_c, t_c)`` (``(C, 1)`` each, result ``(C, W)``) over all chunks: ``(M, W)``."""
    m = s.shape[0]
    chunk, n_chunks = _chunking(m)
    main = chunk * n_chunks
    parts = []
    if n_chunks:
        xs = (s[:main].reshape(n_chunks, chunk, 1), t[:main].reshape(n_chunks, chunk, 1))
        _, ys = jax.lax.scan(lambda carry, x: (carry, chunk_fn(*x)), None, xs)
        parts.append(ys.reshape(main, ys.shape[-1]))
    if main < m or not parts:  # the tail (or an empty parameter array)
        parts.append(chunk_fn(s[main:, None], t[main:, None]))
    return parts[0] if len(parts) == 1 else jnp.concatenate(parts)


def gather_at_spans(c: jax.Array, s: jax.Array, t: jax.Array, p: int, nd: int) -> jax.Array:
    """:func:`span_gather` at given spans ``s`` and offsets ``t`` in plain XLA (a loop over
    chunks of parameters); shape ``(M, nd + 1, F)``."""
    out = _by_chunks(lambda sc, tc: _chunk_gather_remat(c, sc, tc, p, nd), s, t)
    return out.reshape(s.shape[0], nd + 1, c.shape[1] // (p + 1))


def moments_at_spans(ybar: jax.Array, s: jax.Array, t: jax.Array, p: int, ns: int) -> jax.Array:
    """:func:`span_moments` at given spans and offsets in plain XLA: JAX's transpose of
    :func:`gather_at_spans` (per chunk, the update rows ``W^T ybar`` are formed in cache and
    scatter-added at once); shape ``(ns, (p + 1) F)``."""
    nd, f = ybar.shape[1] - 1, ybar.shape[2]
    zeros = jax.ShapeDtypeStruct((ns, (p + 1) * f), ybar.dtype)
    (cbar,) = jax.linear_transpose(lambda c: gather_at_spans(c, s, t, p, nd), zeros)(ybar)
    return cbar


def gather_xla(c, u, *loc, p: int, nd: int, n_steps: int) -> jax.Array:
    """:func:`span_gather` in plain XLA."""
    return gather_at_spans(c, *locate(u, loc, n_steps), p, nd)


def moments_xla(ybar, u, *loc, p: int, n_steps: int) -> jax.Array:
    """:func:`span_moments` in plain XLA."""
    return moments_at_spans(ybar, *locate(u, loc, n_steps), p, loc[2].shape[0])


def _moments_kernel(ybar, u, *loc, p: int, n_steps: int):
    """:func:`span_moments` by the C++ kernel; ``loc = (table, breaks, centres, lo, scale)``."""
    out = jax.ShapeDtypeStruct((loc[2].shape[0], (p + 1) * ybar.shape[2]), ybar.dtype)
    return jax.ffi.ffi_call(FFI_TARGETS[0], out)(
        ybar, u, *loc, degree=np.int64(p), n_steps=np.int64(n_steps))


# --- the primitives -----------------------------------------------------------------------
span_gather_p = Primitive("aortaiga_span_gather")
span_moments_p = Primitive("aortaiga_span_moments")


def span_gather(c: jax.Array, u: jax.Array, loc, n_steps: int, p: int, nd: int = 0) -> jax.Array:
    """``y[m, d, f] = sum_k W[m, d, k] c[s_m, k F + f]``, shape ``(M, nd + 1, F)``.

    Args:
        c: coefficient table ``(ns, (p + 1) F)``, row layout ``k F + f``.
        u: parameters ``(M,)`` in the domain; ``loc``, ``n_steps``: the span lookup
            (:attr:`basis.PiecewiseBasis.locator`).
        p: polynomial degree (static); ``nd``: highest derivative order (static).
    """
    return span_gather_p.bind(c, u, *loc, p=int(p), nd=int(nd), n_steps=int(n_steps))


def span_moments(ybar: jax.Array, u: jax.Array, loc, n_steps: int, p: int) -> jax.Array:
    """``cbar[r, k F + f] = sum_{m: s_m = r} sum_d W[m, d, k] ybar[m, d, f]``, shape
    ``(ns, (p + 1) F)``: the transpose of :func:`span_gather`.

    Args:
        ybar: ``(M, nd + 1, F)``; ``u``, ``loc``, ``n_steps``, ``p``: as :func:`span_gather`.
    """
    return span_moments_p.bind(ybar, u, *loc, p=int(p), n_steps=int(n_steps))


def _gather_abstract(c, u, *loc, p, nd, n_steps):
    return jax.core.ShapedArray((u.shape[0], nd + 1, c.shape[1] // (p + 1)), c.dtype)


def _moments_abstract(ybar, u, *loc, p, n_steps):
    return jax.core.ShapedArray((loc[2].shape[0], (p + 1) * ybar.shape[2]), ybar.dtype)


span_gather_p.def_abstract_eval(_gather_abstract)
span_moments_p.def_abstract_eval(_moments_abstract)


def _jitted_impl(prim: Primitive, statics: tuple[str, ...]):
    # eager calls: bind again inside jit, where the lowering rules below apply
    jitted = jax.jit(lambda *a, **kw: prim.bind(*a, **kw), static_argnames=statics)
    return lambda *args, **params: jitted(*args, **params)


span_gather_p.def_impl(_jitted_impl(span_gather_p, ("p", "nd", "n_steps")))
span_moments_p.def_impl(_jitted_impl(span_moments_p, ("p", "n_steps")))

_KERNEL_DTYPES = (np.float64, np.float64, np.int32, np.float64, np.float64, np.float64, np.float64)


def _moments_cpu_lowering(ctx, *args, p, n_steps):
    use = KERNEL["available"] and all(
        a.dtype == d for a, d in zip(ctx.avals_in, _KERNEL_DTYPES))
    fn = _moments_kernel if use else moments_xla
    return mlir.lower_fun(fn, multiple_results=False)(ctx, *args, p=p, n_steps=n_steps)


mlir.register_lowering(span_gather_p, mlir.lower_fun(gather_xla, multiple_results=False))
mlir.register_lowering(span_moments_p, mlir.lower_fun(moments_xla, multiple_results=False))
mlir.register_lowering(span_moments_p, _moments_cpu_lowering, platform="cpu")


# --- derivative rules -----------------------------------------------------------------------
def _is_zero(x) -> bool:
    # a symbolic zero tangent: JAX's own (primitive rules) or custom_jvp's
    return isinstance(x, (ad.Zero, jax.custom_derivatives.SymbolicZero))


def offset_tangent(du, dcentres, spans):
    """Tangent of the local offsets ``t = u - centres[s]``, or ``None`` where it is zero: ``du
    - dcentres[s]`` (the spans are piecewise constant). ``spans()`` gives ``s`` when needed."""
    dt = None if _is_zero(du) else du
    if not _is_zero(dcentres):
        s = spans()
        dt = -dcentres[s] if dt is None else dt - dcentres[s]
    return dt


def _offset_tangent(u, du, loc, dloc, n_steps):
    return offset_tangent(du, dloc[2], lambda: locate(u, loc, n_steps)[0])


def _gather_jvp(primals, tangents, *, p, nd, n_steps):
    c, u, *loc = primals
    dc, du, *dloc = tangents
    dt = _offset_tangent(u, du, loc, dloc, n_steps)
    if dt is None:
        out = span_gather(c, u, loc, n_steps, p, nd)
        tangent = None
    else:  # d/dt of the d-th derivative is the (d + 1)-th
        full = span_gather(c, u, loc, n_steps, p, nd + 1)
        out, tangent = full[:, : nd + 1], full[:, 1:] * dt[:, None, None]
    if not _is_zero(dc):
        lin = span_gather(dc, u, loc, n_steps, p, nd)
        tangent = lin if tangent is None else tangent + lin
    return out, (ad.Zero.from_primal_value(out) if tangent is None else tangent)


def _moments_jvp(primals, tangents, *, p, n_steps):
    ybar, u, *loc = primals
    dy, du, *dloc = tangents
    out = span_moments(ybar, u, loc, n_steps, p)
    tangent = None
    dt = _offset_tangent(u, du, loc, dloc, n_steps)
    if dt is not None:  # d W[., d, k] / dt = W[., d + 1, k]: shift ybar one order up
        shifted = jnp.concatenate(
            [jnp.zeros_like(ybar[:, :1]), ybar * dt[:, None, None]], axis=1)
        tangent = span_moments(shifted, u, loc, n_steps, p)
    if not _is_zero(dy):
        lin = span_moments(dy, u, loc, n_steps, p)
        tangent = lin if tangent is None else tangent + lin
    return out, (ad.Zero.from_primal_value(out) if tangent is None else tangent)


def _check_linear_only(name, residuals):
    if any(ad.is_undefined_primal(x) for x in residuals):
        raise NotImplementedError(f"{name} is linear only in its first argument")


def _gather_transpose(ct, c, u, *loc, p, nd, n_steps):
    _check_linear_only("span_gather", (u, *loc))
    none = (None,) * (1 + len(loc))
    if _is_zero(ct):
        return (ad.Zero(c.aval), *none)
    return (span_moments(ct, u, loc, n_steps, p), *none)


def _moments_transpose(ct, ybar, u, *loc, p, n_steps):
    _check_linear_only("span_moments", (u, *loc))
    none = (None,) * (1 + len(loc))
    if _is_zero(ct):
        return (ad.Zero(ybar.aval), *none)
    return (span_gather(ct, u, loc, n_steps, p, ybar.aval.shape[1] - 1), *none)


ad.primitive_jvps[span_gather_p] = _gather_jvp
ad.primitive_jvps[span_moments_p] = _moments_jvp
ad.primitive_transposes[span_gather_p] = _gather_transpose
ad.primitive_transposes[span_moments_p] = _moments_transpose


# --- batching rules -------------------------------------------------------------------------
def _batch_size(args, dims) -> int:
    return next(x.shape[d] for x, d in zip(args, dims) if d is not None)


def _to_front(x, d, size):
    if d is None:
        return jnp.broadcast_to(x, (size,) + x.shape)
    return jnp.moveaxis(x, d, 0)


def _sequential(bind, args, dims):
    size = _batch_size(args, dims)
    front = [_to_front(x, d, size) for x, d in zip(args, dims)]
    return jax.lax.map(lambda xs: bind(*xs), tuple(front)), 0


def _gather_batch(args, dims, *, p, nd, n_steps):
    (c, u, *loc), (dc, du, *dloc) = args, dims
    lookup_batched = any(d is not None for d in dloc)
    if du is None and not lookup_batched:  # a batch of tables: fold it into the columns
        cb = jnp.moveaxis(c, dc, 0)
        b, ns = cb.shape[:2]
        cb = cb.reshape(b, ns, p + 1, -1)
        f = cb.shape[3]
        folded = jnp.transpose(cb, (1, 2, 0, 3)).reshape(ns, (p + 1) * b * f)
        y = span_gather(folded, u, loc, n_steps, p, nd)  # (M, nd + 1, B F)
        return y.reshape(u.shape[0], nd + 1, b, f), 2
    if dc is None and not lookup_batched:  # a batch of parameters: one long parameter axis
        ub = jnp.moveaxis(u, du, 0)
        y = span_gather(c, ub.reshape(-1), loc, n_steps, p, nd)
        return y.reshape(ub.shape[0], ub.shape[1], nd + 1, -1), 0
    return _sequential(lambda c_, u_, *l_: span_gather(c_, u_, l_, n_steps, p, nd), args, dims)


def _moments_batch(args, dims, *, p, n_steps):
    (y, u, *loc), (dy, du, *dloc) = args, dims
    if du is None and all(d is None for d in dloc):  # a batch of cotangents: fold into columns
        yb = jnp.moveaxis(y, dy, 2)  # (M, D, B, F)
        m, d, b, f = yb.shape
        cbar = span_moments(yb.reshape(m, d, b * f), u, loc, n_steps, p)  # (ns, (p + 1) B F)
        ns = cbar.shape[0]
        cbar = jnp.transpose(cbar.reshape(ns, p + 1, b, f), (2, 0, 1, 3))
        return cbar.reshape(b, ns, (p + 1) * f), 0
    return _sequential(lambda y_, u_, *l_: span_moments(y_, u_, l_, n_steps, p), args, dims)


def _register_batcher(prim: Primitive, rule) -> None:
    # the public registry: JAX calls ``rule(args, dims, **params)`` only when some argument is
    # batched, and binds ``prim`` unbatched otherwise
    batching.primitive_batchers[prim] = rule


_register_batcher(span_gather_p, _gather_batch)
_register_batcher(span_moments_p, _moments_batch)


# --- rational curves ------------------------------------------------------------------------
# Points x = A / w of homogeneous coefficients (F = dim + 1): the tangent with respect to the
# coefficients is (dA - x dw) / w (rational_gather), and its transpose is span_moments of
# (ybar / w, -(x . ybar) / w) (rational_moments). The XLA code recomputes x and w chunk by
# chunk in the transposed loop; the kernel recomputes A and w by Horner's rule in its one
# pass. Both are primitives only for their lowering: every other rule (JVP, batching,
# transpose's partner) is that of the composite XLA definition below.
def rational_parts(coeffs: jax.Array, s: jax.Array, t: jax.Array, p: int):
    """``(A, w)`` of a rational curve at spans ``s`` and offsets ``t``: homogeneous points
    ``(M, dim)`` and weights ``(M,)`` (``coeffs`` ``(ns, (p + 1) (dim + 1))``). The weight
    polynomial is gathered from its own table: with one gather of all ``(p + 1) F``
    coefficients XLA materializes the gathered rows for its two consumers (``A`` and ``w``)."""
    ns = coeffs.shape[0]
    c = coeffs.reshape(ns, p + 1, -1)
    w = horner(c[:, :, -1:][s], t)[:, 0, 0]
    a = horner(c[:, :, :-1][s], t)[:, 0]
    return a, w


@functools.partial(jax.checkpoint, static_argnums=(4,))
def _chunk_rational_gather(coeffs, dc, s, t, p: int) -> jax.Array:
    """Quotient-rule tangent ``(dA - x dw) / w`` of the points of one chunk, ``(C, dim)``
    (``s``, ``t`` of shape ``(C, 1)``). Checkpointed so that the transposed loop recomputes
    ``x, w`` of the chunk from the coefficient table instead of storing them for all points
    (as whole arrays, XLA:CPU's transpose is many times the cost of the evaluation)."""
    rows = jax.lax.gather(coeffs, s, _GATHER_ROWS, (1, coeffs.shape[1]),
                          mode=jax.lax.GatherScatterMode.PROMISE_IN_BOUNDS)
    # Horner for the primal (A, w): it is not transposed, and a product-sum here becomes an
    # XLA:CPU library reduction per chunk (a slower transposed loop)
    a = horner(rows.reshape(s.shape[0], p + 1, coeffs.shape[1] // (p + 1)), t[:, 0])[:, 0]
    da = _chunk_gather(dc, s, t, p, 0)
    w = a[:, -1:]
    return (da[:, :-1] - (a[:, :-1] / w) * da[:, -1:]) / w


def rational_gather_xla(dc, coeffs, u, *loc, p: int, n_steps: int) -> jax.Array:
    """:func:`rational_gather` in plain XLA (a loop over chunks of parameters)."""
    s, t = locate(u, loc, n_steps)
    return _by_chunks(lambda sc, tc: _chunk_rational_gather(coeffs, dc, sc, tc, p), s, t)


def rational_moments_xla(ybar, coeffs, u, *loc, p: int, n_steps: int) -> jax.Array:
    """:func:`rational_moments` in plain XLA: JAX's transpose of :func:`rational_gather_xla`."""
    zeros = jax.ShapeDtypeStruct(coeffs.shape, ybar.dtype)
    (cbar,) = jax.linear_transpose(
        lambda dc: rational_gather_xla(dc, coeffs, u, *loc, p=p, n_steps=n_steps), zeros)(ybar)
    return cbar


def _rational_moments_kernel(ybar, coeffs, u, *loc, p: int, n_steps: int):
    """:func:`rational_moments` by the C++ kernel; ``loc`` as :func:`_moments_kernel`."""
    out = jax.ShapeDtypeStruct(coeffs.shape, ybar.dtype)
    return jax.ffi.ffi_call(FFI_TARGETS[1], out)(
        ybar, coeffs, u, *loc, degree=np.int64(p), n_steps=np.int64(n_steps))


rational_gather_p = Primitive("aortaiga_rational_gather")
rational_moments_p = Primitive("aortaiga_rational_moments")


def rational_gather(dc, coeffs, u, loc, n_steps: int, p: int) -> jax.Array:
    """Tangent ``(dA - x dw) / w`` of the points ``x = A / w`` of a rational curve for a
    coefficient tangent ``dc``: shape ``(M, dim)``. ``coeffs``, ``dc``: ``(ns, (p + 1)
    (dim + 1))``; ``u``, ``loc``, ``n_steps``, ``p`` as :func:`span_gather`."""
    return rational_gather_p.bind(dc, coeffs, u, *loc, p=int(p), n_steps=int(n_steps))


def rational_moments(ybar, coeffs, u, loc, n_steps: int, p: int) -> jax.Array:
    """The transpose of :func:`rational_gather` in ``dc``: ``ybar`` ``(M, dim)`` to a table
    ``(ns, (p + 1) (dim + 1))``."""
    return rational_moments_p.bind(ybar, coeffs, u, *loc, p=int(p), n_steps=int(n_steps))


def _define_by_composite(prim: Primitive, composite, transpose_prim: Primitive) -> None:
    """Abstract evaluation, JVP and batching of ``prim`` from its composite XLA definition
    (linear in the first operand); its transpose in the first operand is ``transpose_prim``
    on the same residual operands."""
    def abstract(*avals, **params):
        out = jax.eval_shape(functools.partial(composite, **params), *avals)
        return jax.core.ShapedArray(out.shape, out.dtype)

    def jvp(primals, tangents, **params):
        tangents = [ad.instantiate_zeros(t) for t in tangents]
        f = functools.partial(composite, **params)
        return jax.jvp(f, tuple(primals), tuple(tangents))

    def transpose(ct, x, *residuals, **params):
        _check_linear_only(prim.name, residuals)
        none = (None,) * len(residuals)
        if _is_zero(ct):
            return (ad.Zero(x.aval), *none)
        return (transpose_prim.bind(ct, *residuals, **params), *none)

    def batch(args, dims, **params):
        f = functools.partial(composite, **params)
        return jax.vmap(f, in_axes=tuple(dims))(*args), 0

    prim.def_abstract_eval(abstract)
    prim.def_impl(_jitted_impl(prim, ("p", "n_steps")))
    ad.primitive_jvps[prim] = jvp
    ad.primitive_transposes[prim] = transpose
    _register_batcher(prim, batch)
    mlir.register_lowering(prim, mlir.lower_fun(composite, multiple_results=False))


_define_by_composite(rational_gather_p, rational_gather_xla, rational_moments_p)
_define_by_composite(rational_moments_p, rational_moments_xla, rational_gather_p)

_RATIONAL_KERNEL_DTYPES = (np.float64,) + _KERNEL_DTYPES


def _rational_moments_cpu_lowering(ctx, *args, p, n_steps):
    use = KERNEL["available"] and all(
        a.dtype == d for a, d in zip(ctx.avals_in, _RATIONAL_KERNEL_DTYPES))
    fn = _rational_moments_kernel if use else rational_moments_xla
    return mlir.lower_fun(fn, multiple_results=False)(ctx, *args, p=p, n_steps=n_steps)


mlir.register_lowering(rational_moments_p, _rational_moments_cpu_lowering, platform="cpu")
