"""B-spline basis functions: span search, the ``p + 1`` non-zero functions and their
derivatives, and collocation (design) matrices.

Everything here is JAX (float64), ``jit``/``vmap``/``grad`` friendly, and vectorized over
parameter arrays of any shape. The degree ``p`` and the number of derivatives are static
(Python ints); knot vectors are JAX arrays, so derivatives with respect to knot values work
wherever the span of a parameter does not change (i.e. away from knots).

Conventions (see :mod:`aortaiga.splines.knots`): a knot vector ``U`` of length ``n + p + 1``
carries ``n`` basis functions ``N_0 .. N_{n-1}`` on the domain ``[U[p], U[n]]``.

* **Span.** The span of ``u`` is the index ``i`` with ``U[i] <= u < U[i+1]`` and
  ``U[i] < U[i+1]`` (Piegl & Tiller, *The NURBS Book*, A2.1). The right end of the domain,
  ``u = U[n]``, belongs to the last non-empty span (so the basis there is the left limit,
  and e.g. an open curve interpolates its last control point). Parameters outside the domain
  are given the first/last non-empty span, i.e. the end polynomial pieces are *extrapolated*;
  in a periodic direction they are first wrapped into the domain (see below).
* **Non-zero functions.** On span ``i`` only ``N_{i-p} .. N_i`` can be non-zero; the arrays
  returned hold these ``p + 1`` values in that order (local index ``j`` <-> global ``i-p+j``).
* **Periodic.** With ``periodic=True`` the knot vector is the unclamped periodic one of
  :func:`~aortaiga.splines.knots.periodic_knot_vector` and the net is wrapped (its last ``p``
  functions are the first ``p``). Parameters are wrapped into the domain with
  ``u -> U[p] + (u - U[p]) mod T``, ``T = U[n] - U[p]`` (so ``U[n]`` maps to ``U[p]``, the same
  point of the closed curve), and design matrices fold column ``n - p + k`` onto column ``k``,
  giving the ``n - p`` distinct periodic functions.

Algorithms: span search by binary search (``jnp.searchsorted(..., method="scan_unrolled")``,
the fastest variant on CPU); values by the triangular scheme of P&T A2.2 and derivatives by
P&T A2.3, written out for static ``p`` as flat lists of arrays (structure of arrays), which is
faster than stacked ``(M, p + 1)`` intermediates. Every denominator the scheme divides by is a
knot difference ``U[k + q] - U[k]`` over an interval that contains the (non-empty) span, hence
positive: repeated knots never produce ``0/0``, and the terms that Cox-de Boor's convention
sets to ``0/0 := 0`` are exactly the ones the scheme never forms.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from .._config import is_traced, require_x64
from ..errors import InputError, ShapeError
from ._core import basis_derivatives



__all__ = [
    "find_span",
    "basis_functions",
    "design_matrix",
    "design_matrix_sparse",
    "design_matrix_csr",
    "wrap_periodic_parameter",
    "SpanLookup",
    "PiecewiseBasis",
    "horner",
]


def _check_degree(degree) -> int:
    if isinstance(degree, bool) or not isinstance(degree, (int, np.integer)) or degree < 0:
        raise InputError(f"degree must be a non-negative Python int (static), got {degree!r}")
    return int(degree)


def _check_n_derivs(n_derivs) -> int:
    if isinstance(n_derivs, bool) or not isinstance(n_derivs, (int, np.integer)) or n_derivs < 0:
        raise InputError(f"n_derivs must be a non-negative Python int (static), got {n_derivs!r}")
    return int(n_derivs)


def _as_knots(knots, degree: int) -> jax.Array:
    require_x64()
    U = jnp.asarray(knots, dtype=jnp.float64)
    if U.ndim != 1:
        raise ShapeError(f"knot vector must be one-dimensional, got shape {tuple(U.shape)}")
    if U.shape[0] < 2 * (degree + 1):
        raise ShapeError(
            f"a knot vector of degree {degree} needs at least {2 * (degree + 1)} knots, "
            f"got {U.shape[0]}"
        )
    return U


def _as_params(u) -> jax.Array:
    u = jnp.asarray(u)
    if not jnp.issubdtype(u.dtype, jnp.floating):
        u = u.astype(jnp.float64)
    return u.astype(jnp.float64)


def wrap_periodic_parameter(
    knots: Float[ArrayLike, " knots"], degree: int, u: Float[ArrayLike, " *batch"]
) -> Float[Array, " *batch"]:
    """Wrap parameters into the domain of a periodic knot vector.

    ``u -> U[p] + (u - U[p]) mod T`` with period ``T = U[n] - U[p]``; the result lies in
    ``[U[p], U[n])``. Same shape as ``u``. The map has derivative 1, so gradients pass through.
    """
    p = _check_degree(degree)
    U = _as_knots(knots, p)
    u = _as_params(u)
    n = U.shape[0] - p - 1
    lo, hi = U[p], U[n]
    period = hi - lo
    return lo + jnp.mod(u - lo, period)


def _span_bounds(U: jax.Array, p: int, n=None) -> tuple[jax.Array, jax.Array]:
    """First and last non-empty span index of the domain ``[U[p], U[n]]``.

    For an open (clamped) knot vector these are ``p`` and ``n - 1``; they differ only when the
    domain's end knots are repeated inside it (possible in unclamped knot vectors). ``n`` may
    be traced (knot vectors padded to a bucket length, see :func:`_pad_knots`).
    """
    if n is None:
        n = U.shape[0] - p - 1
    first = jnp.searchsorted(U, U[p], side="right", method="scan_unrolled") - 1
    last = jnp.searchsorted(U, U[n], side="left", method="scan_unrolled") - 1
    return first, last


def _find_span(U: jax.Array, p: int, u: jax.Array, n=None) -> jax.Array:
    first, last = _span_bounds(U, p, n)
    span = jnp.searchsorted(U, u, side="right", method="scan_unrolled") - 1
    return jnp.clip(span, first, last).astype(jnp.int32)


_find_span_jit = jax.jit(_find_span, static_argnames=("p",))


def _bucket(length: int) -> int:
    """Padded knot-vector length: the next power of two (at least 16)."""
    return max(16, 1 << (int(length) - 1).bit_length())


def _pad_knots(U: jax.Array, p: int) -> tuple[jax.Array, jax.Array]:
    """Pad ``U`` with copies of its last knot to a bucket length; return it and ``n`` (traced).

    Why: the compiled code then depends on the knot vector only through its bucket, so knot
    vectors of many lengths (refinement, fitting with varying control point counts) share one
    XLA compilation (compilations dominate a cold start). The padding is never read: every
    gather stays within ``U[0 .. n + p]`` and the span search is clamped by the true ``n``.
    """
    length = int(U.shape[0])
    n = jnp.asarray(length - p - 1, dtype=jnp.int32)
    pad = _bucket(length) - length
    if pad:
        U = jnp.concatenate([U, jnp.broadcast_to(U[-1], (pad,))])
    return U, n


def find_span(
    knots: Float[ArrayLike, " knots"], degree: int, u: Float[ArrayLike, " *batch"]
) -> Int[Array, " *batch"]:
    """Knot span index of each parameter (Piegl & Tiller A2.1, vectorized).

    Args:
        knots: knot vector ``U``, shape ``(n + p + 1,)``.
        degree: ``p`` (static).
        u: parameters, any shape ``S``.

    Returns:
        int32 array of shape ``S``: the ``i`` with ``U[i] <= u < U[i+1]``, ``U[i] < U[i+1]``,
        clamped to the non-empty spans of the domain (``[p, n - 1]`` for an open knot vector),
        so ``u = U[n]`` gets the last span and parameters outside the domain the end spans.
    """
    p = _check_degree(degree)
    U, n = _pad_knots(_as_knots(knots, p), p)
    return _find_span_jit(U, p, _as_params(u), n)


@functools.partial(jax.jit, static_argnames=("p", "nd", "periodic"))
def _basis_functions(U, n, u, p: int, nd: int, periodic: bool):
    """``U`` padded (``n`` the true number of functions, traced); see :func:`basis_functions`."""
    shape = u.shape
    uf = u.reshape(-1)
    if periodic:
        uf = U[p] + jnp.mod(uf - U[p], U[n] - U[p])
    span = _find_span(U, p, uf, n)
    ders = basis_derivatives(U, p, uf, span, nd)
    vals = jnp.stack([jnp.stack(row, axis=-1) for row in ders], axis=-2)  # (M, nd+1, p+1)
    return span.reshape(shape), vals.reshape(shape + (nd + 1, p + 1))


def basis_functions(
    knots: Float[ArrayLike, " knots"],
    degree: int,
    u: Float[ArrayLike, " *batch"],
    n_derivs: int = 0,
    periodic: bool = False,
) -> tuple[Int[Array, " *batch"], Float[Array, "*batch n_derivs_plus_1 p_plus_1"]]:
    """The ``p + 1`` non-zero basis functions and their derivatives (P&T A2.2 / A2.3).

    Args:
        knots: knot vector ``U``, shape ``(n + p + 1,)`` (JAX or NumPy; differentiable).
        degree: ``p`` (static).
        u: parameters, any shape ``S`` (differentiable).
        n_derivs: highest derivative order ``k`` (static); orders above ``p`` are zero.
        periodic: wrap ``u`` into the domain first (periodic knot vectors; module docstring).

    Returns:
        ``(span, values)``: ``span`` int32 of shape ``S`` (see :func:`find_span`), ``values``
        float64 of shape ``S + (k + 1, p + 1)`` with ``values[..., d, j]`` the ``d``-th
        derivative of ``N_{span - p + j}`` at ``u``.
    """
    p = _check_degree(degree)
    nd = _check_n_derivs(n_derivs)
    U, n = _pad_knots(_as_knots(knots, p), p)
    return _basis_functions(U, n, _as_params(u), p, nd, bool(periodic))


def _columns(span: jax.Array, p: int, n, periodic: bool) -> jax.Array:
    """Global column of each local function: shape ``span.shape + (p + 1,)``."""
    cols = span[..., None] - p + jnp.arange(p + 1, dtype=jnp.int32)
    if periodic:
        cols = jnp.mod(cols, n - p)
    return cols


def _safe_ratio(num, den):
    """``num / den`` where ``den > 0``, else 0 (the 0/0 := 0 convention of Cox-de Boor), with
    finite gradients."""
    ok = den > 0
    return jnp.where(ok, num / jnp.where(ok, den, 1.0), 0.0)


@functools.partial(jax.jit, static_argnames=("p", "nd", "periodic"))
def _design_matrix_dense(U, n, u, p: int, nd: int, periodic: bool):
    """Width of the padded knot vector's ``n``; the caller slices the true columns.

    A dense output is built by the Cox-de Boor recursion on the whole knot table at once
    (P&T eq. 2.5, derivatives by eq. 2.9 applied recursively) rather than from A2.2's ``p + 1``
    local functions and a scatter: the work is within a small factor ``p (k + 1)`` of the
    output's size anyway, and XLA compiles these plain elementwise levels several times faster
    than a span search, ``2p`` knot gathers and a scatter (a cost every cold start of the
    command-line tool pays; docs/performance.md). The degree-0 level is the
    one-hot of the clipped span (:func:`find_span`), so the right end of the domain, repeated
    knots and padded knot vectors behave exactly as in :func:`basis_functions`.
    """
    K = U.shape[0]
    n_pad = K - p - 1
    uf = u.reshape(-1)
    if periodic:
        uf = U[p] + jnp.mod(uf - U[p], U[n] - U[p])
    x = uf[:, None]
    # span by comparison with every knot (the tables here are small), clipped like _find_span
    first = jnp.sum(U <= U[p]) - 1
    last = jnp.sum(U < U[n]) - 1
    span = jnp.clip(jnp.sum(U[None, :] <= x, axis=1) - 1, first, last)
    levels = [(jnp.arange(K - 1)[None, :] == span[:, None]).astype(jnp.float64)]  # N_{i,0}
    dens = []
    for k in range(1, p + 1):
        left = U[k:K - 1] - U[0:K - 1 - k]  # U[i+k] - U[i]
        right = U[k + 1:K] - U[1:K - k]  # U[i+k+1] - U[i+1]
        prev = levels[-1]
        a = _safe_ratio(x - U[None, 0:K - 1 - k], left[None, :])
        b = _safe_ratio(U[None, k + 1:K] - x, right[None, :])
        levels.append(a * prev[:, :-1] + b * prev[:, 1:])
        dens.append((left, right))
    # ders[d][k]: d-th derivative of the degree-k functions (eq. 2.9, recursively)
    out = [levels[p]]
    ders = {(0, k): levels[k] for k in range(p + 1)}
    for d in range(1, nd + 1):
        for k in range(p + 1):
            if k < d:
                ders[(d, k)] = jnp.zeros_like(levels[k])
                continue
            left, right = dens[k - 1]
            lower = ders[(d - 1, k - 1)]
            ders[(d, k)] = k * (_safe_ratio(lower[:, :-1], left[None, :])
                                - _safe_ratio(lower[:, 1:], right[None, :]))
        out.append(ders[(d, p)])
    full = jnp.stack(out, axis=0)  # (nd+1, M, n_pad)
    if periodic:
        # fold the wrapped functions j in [n - p, n) onto j mod (n - p) (several times over
        # when n - p < p)
        n_cols = n_pad - p
        c = jnp.arange(n_cols)
        period = n - p
        acc = jnp.where(c < period, full[..., :n_cols], 0.0)
        for w in range(1, p + 1):
            j = c + w * period
            take = jnp.take(full, jnp.clip(j, 0, n_pad - 1), axis=-1)
            acc = acc + jnp.where((c < period) & (j < n), take, 0.0)
        full = acc
    return full.reshape((nd + 1,) + u.shape + (full.shape[-1],))


def _n_functions(U, p, periodic):
    n = int(U.shape[0]) - p - 1
    if periodic and n - p < 1:
        raise ShapeError(f"a periodic knot vector of degree {p} needs more than {p} functions")
    return n - p if periodic else n


def design_matrix(
    knots: Float[ArrayLike, " knots"],
    degree: int,
    u: Float[ArrayLike, " *batch"],
    n_derivs: int = 0,
    periodic: bool = False,
) -> Float[Array, "*orders_batch n_functions"]:
    """Dense collocation matrix ``B[..., m, i] = N_i^{(d)}(u_m)``.

    Args:
        knots: ``U``, shape ``(n + p + 1,)``; degree ``p`` (static); u: shape ``S`` (usually
            ``(M,)``); n_derivs: ``k`` (static); periodic: see module docstring.

    Returns:
        float64, shape ``S + (n_f,)`` if ``n_derivs == 0``, else ``(k + 1,) + S + (n_f,)``
        (derivative order first), where ``n_f = n`` or, with ``periodic=True``, ``n - p``
        (the last ``p`` columns folded onto the first ``p``).
    """
    p = _check_degree(degree)
    nd = _check_n_derivs(n_derivs)
    U = _as_knots(knots, p)
    n_f = _n_functions(U, p, periodic)
    Up, n = _pad_knots(U, p)
    out = _design_matrix_dense(Up, n, _as_params(u), p, nd, bool(periodic))[..., :n_f]
    return out[0] if nd == 0 else out


@functools.partial(jax.jit, static_argnames=("p", "nd", "periodic"))
def _design_matrix_coo(U, n, u, p: int, nd: int, periodic: bool):
    span, vals = _basis_functions(U, n, u.reshape(-1), p, nd, periodic)
    m = span.shape[0]
    cols = _columns(span, p, n, periodic).reshape(-1)
    rows = jnp.repeat(jnp.arange(m, dtype=jnp.int32), p + 1)
    data = jnp.moveaxis(vals, 1, 0).reshape(nd + 1, m * (p + 1))
    return rows, cols, data


def design_matrix_sparse(
    knots: Float[ArrayLike, " knots"],
    degree: int,
    u: Float[ArrayLike, " *batch"],
    n_derivs: int = 0,
    periodic: bool = False,
    format: str = "coo",
):
    """Sparse collocation matrix with exactly ``p + 1`` stored entries per row.

    Args:
        knots, degree, u, n_derivs, periodic: as :func:`design_matrix`; ``u`` is flattened to
            ``(M,)`` (row ``m`` is ``u.ravel()[m]``).
        format: ``"coo"`` returns plain arrays ``(rows, cols, data)`` (jit/grad friendly):
            ``rows``/``cols`` int32 of shape ``(M (p + 1),)``, row-major (row ``m`` holds
            entries ``m (p + 1) .. m (p + 1) + p``, i.e. CSR order), and ``data`` of shape
            ``(M (p + 1),)`` for ``n_derivs == 0`` else ``(k + 1, M (p + 1))``.
            ``"bcoo"`` returns a :class:`jax.experimental.sparse.BCOO` of shape ``(M, n_f)``
            (``(k + 1, M, n_f)`` with derivatives, sharing the index pattern).

    In a periodic direction with fewer than ``p + 1`` distinct functions a row may hold the
    same column twice; the entries are then to be summed (COO semantics).
    """
    p = _check_degree(degree)
    nd = _check_n_derivs(n_derivs)
    U = _as_knots(knots, p)
    n_f = _n_functions(U, p, periodic)
    rows, cols, data = _design_matrix_coo(*_pad_knots(U, p), _as_params(u), p, nd, bool(periodic))
    if format == "coo":
        return rows, cols, (data[0] if nd == 0 else data)
    if format == "bcoo":
        from jax.experimental import sparse

        m = rows.shape[0] // (p + 1)
        idx = jnp.stack([rows, cols], axis=-1)
        if nd == 0:
            return sparse.BCOO((data[0], idx), shape=(m, n_f))
        # batch dimension first: indices shared by every derivative order
        idx_b = jnp.broadcast_to(idx, (nd + 1,) + idx.shape)
        return sparse.BCOO((data, idx_b), shape=(nd + 1, m, n_f))
    raise InputError(f"format must be 'coo' or 'bcoo', got {format!r}")


def design_matrix_csr(
    knots: Float[ArrayLike, " knots"],
    degree: int,
    u: Float[ArrayLike, " *batch"],
    derivative: int = 0,
    periodic: bool = False,
):

    """Host-side :class:`scipy.sparse.csr_array` of shape ``(M, n_f)`` for the
    ``derivative``-th derivatives (``u`` flattened; duplicates, if any, summed)."""
    import scipy.sparse as sps

    d = _check_n_derivs(derivative)
    rows, cols, data = design_matrix_sparse(knots, degree, u, n_derivs=d, periodic=periodic)
    p = _check_degree(degree)
    U = _as_knots(knots, p)
    n_f = _n_functions(U, p, periodic)
    data = np.array(data if d == 0 else data[d])  # writable copies: scipy sorts in place
    cols = np.array(cols)
    m = cols.shape[0] // (p + 1)
    indptr = np.arange(0, m * (p + 1) + 1, p + 1, dtype=np.int64)
    out = sps.csr_array((data, cols, indptr), shape=(m, n_f))
    out.sum_duplicates()
    return out


# --- fast path: the basis as per-span polynomials ------------------------------------------
class SpanLookup(eqx.Module):
    """O(1) span lookup for *fixed* breakpoints (a bucketed table plus a few comparisons).

    The domain ``[b_0, b_ns]`` is cut into ``K`` equal bins; ``table[c]`` is a lower bound of
    the span of every point in bin ``c`` (the span of a point half a bin to its left, which
    absorbs rounding in the bin computation), and ``n_steps`` comparisons
    ``s += (u >= b[s + 1])`` finish the search exactly. ``K`` (a power of two, at most
    ``2**15``) is doubled until one step suffices; strongly graded knots simply take more
    steps, so the result is always exact. Replaces a binary search (``log2(ns)`` dependent
    gathers) by 1 + ``n_steps`` gathers, which is what makes :class:`PiecewiseBasis` fast.

    Attributes:
        breaks: distinct breakpoints ``b_0 < ... < b_ns`` of the domain, shape ``(ns + 1,)``.
        table: int32, shape ``(K,)``.
        lo, scale: ``b_0`` and ``K / (b_ns - b_0)`` (0-d arrays).
        n_steps: static number of correction comparisons.

    Spans are right-continuous (``u = b_k`` -> span ``k``) except at the right end ``b_ns``,
    which belongs to the last span; points outside the domain get the end spans, as in
    :func:`find_span`.
    """

    breaks: jax.Array
    table: jax.Array
    lo: jax.Array
    scale: jax.Array
    n_steps: int = eqx.field(static=True)

    def __init__(self, breaks):
        b = np.asarray(breaks, dtype=np.float64)
        if b.ndim != 1 or b.size < 2 or not np.all(np.diff(b) > 0) or not np.all(np.isfinite(b)):
            raise InputError("breakpoints must be a finite, strictly increasing 1-d array of >= 2 values")
        ns = b.size - 1
        lo, hi = b[0], b[-1]
        K = max(8, 1 << (2 * ns - 1).bit_length())
        while True:
            scale = K / (hi - lo)
            c = np.arange(K, dtype=np.float64)
            s_lo = np.clip(np.searchsorted(b, lo + (c - 0.5) / scale, side="right") - 1, 0, ns - 1)
            s_hi = np.clip(np.searchsorted(b, lo + (c + 1.5) / scale, side="right") - 1, 0, ns - 1)
            steps = int(np.max(s_hi - s_lo))
            if steps <= 1 or K >= 2**15:
                break
            K *= 2
        self.breaks = jnp.asarray(b)
        self.table = jnp.asarray(s_lo.astype(np.int32))
        self.lo = jnp.asarray(lo)
        self.scale = jnp.asarray(scale)
        self.n_steps = steps

    @property
    def n_spans(self) -> int:
        return int(self.breaks.shape[0]) - 1

    def __call__(self, u: jax.Array) -> jax.Array:
        """Span index in ``0 .. ns - 1`` of each parameter (int32, shape of ``u``)."""
        return lookup_spans(u, self.table, self.breaks, self.lo, self.scale, self.n_steps)


def lookup_spans(u, table, breaks, lo, scale, n_steps: int) -> jax.Array:
    """:class:`SpanLookup` on its arrays: int32 spans of ``u`` (shape of ``u``).

    The C++ kernel ``_kernels/span_moments.cc`` does the same operations in the same order
    (it must find the same spans); change both together."""
    ns = breaks.shape[0] - 1
    K = table.shape[0]
    c = jnp.clip(jnp.floor((u - lo) * scale), 0, K - 1).astype(jnp.int32)
    s = table[c]
    for _ in range(n_steps):
        s = jnp.minimum(s + (u >= breaks[s + 1]).astype(jnp.int32), ns - 1)
    return s


def locate(u: jax.Array, arrays, n_steps: int):
    """Spans ``s`` (int32) and local offsets ``t = u - centres[s]`` of parameters ``u`` already
    in the domain, from ``arrays = (table, breaks, centres, lo, scale)``
    (:attr:`PiecewiseBasis.locator`)."""
    table, breaks, centres, lo, scale = arrays
    s = lookup_spans(u, table, breaks, lo, scale, n_steps)
    return s, u - centres[s]


@functools.partial(jax.jit, static_argnames=("p",))
def _taylor_table(U, n, spans, centres, p: int):
    """Taylor coefficients ``N^{(k)}_{span-p+j}(c) / k!`` at each span's centre ``c``:
    shape ``(len(spans), p + 1, p + 1)`` indexed ``[s, k, j]`` (A2.3 at the centres)."""
    del n
    ders = basis_derivatives(U, p, centres, spans, p)
    fact = [float(np.prod(np.arange(1, k + 1))) for k in range(p + 1)]
    return jnp.stack([jnp.stack(ders[k], -1) / fact[k] for k in range(p + 1)], axis=1)


class PiecewiseBasis(eqx.Module):
    """The ``p + 1`` non-zero B-splines of each span as polynomials (fast evaluation path).

    Built once from a *concrete* knot vector: on each non-empty span ``[b_s, b_{s+1})`` with
    centre ``c_s`` the local functions are ``N_{f_s + j}(u) = sum_k C[s, k, j] (u - c_s)^k``,
    ``C[s, k, j] = N^{(k)}_{f_s + j}(c_s) / k!`` computed by P&T A2.3 (exact to round-off; the
    Taylor expansion of a degree-``p`` polynomial is exact, and expanding about the centre keeps
    ``|t| <= h / 2`` so the power form is well conditioned). This is the power-basis
    counterpart of Bezier extraction (Borden et al. 2011). Evaluation is then one span lookup
    (:class:`SpanLookup`), one gather of a coefficient row and Horner's rule, instead of the
    ``p (p + 1)`` divisions and knot gathers of Cox-de Boor.

    Differentiable with respect to the parameters (and, through :meth:`polynomial`, the
    control points and weights), *not* with respect to the knots: use
    :func:`basis_functions` for knot derivatives.

    Attributes:
        lookup: span lookup over the distinct breakpoints of the domain.
        centres: span centres, shape ``(ns,)``.
        coeffs: shape ``(ns, (p + 1) * (p + 1))``, ``coeffs[s, k * (p + 1) + j] = C[s, k, j]``.
        first: int32, shape ``(ns,)``: global index ``f_s = span - p`` of local function 0
            (into the full, wrapped list of ``n`` functions).
        degree, n_functions (``n``), periodic: static.
    """

    lookup: SpanLookup
    centres: Float[Array, " ns"]
    coeffs: Float[Array, "ns p_plus_1_squared"]
    first: Int[Array, " ns"]
    degree: int = eqx.field(static=True)
    n_functions: int = eqx.field(static=True)
    periodic: bool = eqx.field(static=True)

    def __init__(self, knots: Float[ArrayLike, " knots"], degree: int, periodic: bool = False):
        p = _check_degree(degree)
        if is_traced(knots):
            raise InputError(
                "PiecewiseBasis needs concrete knots (build it outside jax.jit / grad with "
                "respect to knots); use basis_functions for traced knot vectors"
            )
        U = np.asarray(_as_knots(knots, p))
        n = U.size - p - 1
        if periodic and n - p < 1:
            raise ShapeError(f"a periodic knot vector of degree {p} needs more than {p} functions")
        breaks = np.unique(U[p : n + 1])
        spans = (np.searchsorted(U, breaks[:-1], side="right") - 1).astype(np.int32)
        centres = 0.5 * (breaks[:-1] + breaks[1:])
        ns = spans.size
        nb = _bucket(ns)  # pad the span list too: one compilation per (p, knot bucket, span bucket)
        sp = np.concatenate([spans, np.full(nb - ns, spans[-1], np.int32)])
        ce = np.concatenate([centres, np.full(nb - ns, centres[-1])])
        Up, nj = _pad_knots(jnp.asarray(U), p)
        table = _taylor_table(Up, nj, jnp.asarray(sp), jnp.asarray(ce), p)[:ns]
        self.lookup = SpanLookup(breaks)
        self.centres = jnp.asarray(centres)
        self.coeffs = table.reshape(ns, (p + 1) * (p + 1))
        self.first = jnp.asarray(spans - p)
        self.degree = p
        self.n_functions = n
        self.periodic = bool(periodic)

    def _wrap(self, u: jax.Array) -> jax.Array:
        """``u`` itself (open) or wrapped into the domain ``[b_0, b_ns)`` (periodic)."""
        if not self.periodic:
            return u
        lo = self.lookup.breaks[0]
        return lo + jnp.mod(u - lo, self.lookup.breaks[-1] - lo)

    @property
    def locator(self) -> tuple[tuple[jax.Array, ...], int]:
        """``((table, breaks, centres, lo, scale), n_steps)``: what :func:`locate` needs."""
        lk = self.lookup
        return (lk.table, lk.breaks, self.centres, lk.lo, lk.scale), lk.n_steps

    def _locate(self, u: jax.Array):
        """Wrap (periodic), find spans and local offsets ``t = u - c_s``; flat ``(M,)``."""
        arrays, n_steps = self.locator
        return locate(self._wrap(u), arrays, n_steps)

    def local(
        self, u: Float[ArrayLike, " *batch"], n_derivs: int = 0
    ) -> tuple[Int[Array, " *batch"], Float[Array, "*batch n_derivs_plus_1 p_plus_1"]]:
        """``(first, values)``: ``first`` int32 of shape ``S`` (global index of local function
        0, i.e. ``span - p``) and ``values`` of shape ``S + (k + 1, p + 1)`` exactly as
        :func:`basis_functions` returns them."""
        nd = _check_n_derivs(n_derivs)
        u = _as_params(u)
        s, t = self._locate(u.reshape(-1))
        vals = horner(self.coeffs[s].reshape(-1, self.degree + 1, self.degree + 1), t, nd)
        return self.first[s].reshape(u.shape), vals.reshape(u.shape + (nd + 1, self.degree + 1))

    def sparse(
        self, u: Float[ArrayLike, " *batch"], n_derivs: int = 0
    ) -> tuple[Int[Array, " nnz"], Int[Array, " nnz"], Float[Array, "*orders nnz"]]:
        """``(rows, cols, data)`` exactly as :func:`design_matrix_sparse` with ``format="coo"``
        (periodic columns folded onto the ``n - p`` distinct functions)."""
        nd = _check_n_derivs(n_derivs)
        p = self.degree
        first, vals = self.local(jnp.ravel(_as_params(u)), nd)
        m = first.shape[0]
        cols = first[:, None] + jnp.arange(p + 1, dtype=jnp.int32)
        if self.periodic:
            cols = jnp.mod(cols, self.n_functions - p)
        rows = jnp.repeat(jnp.arange(m, dtype=jnp.int32), p + 1)
        data = jnp.moveaxis(vals, 1, 0).reshape(nd + 1, m * (p + 1))
        return rows, cols.reshape(-1), (data[0] if nd == 0 else data)


def horner(coeffs: jax.Array, t: jax.Array, n_derivs: int = 0) -> jax.Array:
    """Evaluate power-form polynomials and their derivatives with Horner's rule.

    Args:
        coeffs: shape ``(M, p + 1, F)``: ``sum_k coeffs[m, k, f] t_m^k`` for each ``m, f``.
        t: shape ``(M,)``.
        n_derivs: highest derivative ``k`` (static).

    Returns:
        shape ``(M, k + 1, F)``: ``[m, d, f]`` is the ``d``-th derivative with respect to ``t``.
    """
    p = coeffs.shape[1] - 1
    tt = t[:, None]
    out = []
    for d in range(n_derivs + 1):
        if d > p:
            out.append(jnp.zeros_like(coeffs[:, 0]))
            continue
        # d-th derivative: sum_{k >= d} k!/(k-d)! c_k t^{k-d}
        fac = lambda k: float(np.prod(np.arange(k - d + 1, k + 1)))  # noqa: E731
        r = coeffs[:, p] * fac(p)
        for k in range(p - 1, d - 1, -1):
            r = r * tt + coeffs[:, k] * fac(k)
        out.append(r)
    return jnp.stack(out, axis=1)
