"""The spline kernels written once over an array namespace: NumPy arrays in give NumPy out,
JAX arrays (and tracers) give JAX out, with the same operations in the same order, so the
device evaluators (:mod:`~aortaiga.splines.basis`, :mod:`~aortaiga.splines.evaluate`) and the
host ones (:mod:`~aortaiga.splines.host`) compute the same numbers.

* :func:`ndu_table`, :func:`basis_derivatives`: the non-zero B-spline basis functions and their
  derivatives at flat parameters of known spans (P&T A2.2, A2.3; conventions in
  :mod:`aortaiga.splines.basis`);
* :func:`rational_derivatives`: derivatives of ``x = A / w`` from those of the homogeneous
  ``(A, w)`` (P&T A4.2, A4.4).

Only plain arithmetic, indexing and ``stack``/``ones_like``/``zeros_like`` of the namespace.
"""

from __future__ import annotations

import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["array_namespace", "ndu_table", "basis_derivatives", "rational_derivatives"]


def array_namespace(u):
    """NumPy for host arrays, jax.numpy otherwise (tracers included)."""
    return np if isinstance(u, np.ndarray) else jnp


def ndu_table(U: jax.Array, p: int, u: jax.Array, span: jax.Array):
    """P&T A2.2's table for flat ``u``/``span`` of shape ``(M,)``.

    Returns ``ndu`` as a nested list: ``ndu[j][r]`` for ``r >= j`` (upper triangle) is the
    value of the degree-``r`` function ``N_{span-r+j, r}``; for ``r < j`` (lower triangle) the
    knot difference ``U[span+r+1] - U[span+r+1-j]`` (> 0).
    """
    # Knots U[span-p+1 .. span+p] gathered once (a 2p-wide window) as separate flat arrays.
    window = [U[span + k] for k in range(-p + 1, p + 1)]  # window[k + p - 1] = U[span + k]
    left = [None] + [u - window[1 - j + p - 1] for j in range(1, p + 1)]  # u - U[span+1-j]
    right = [None] + [window[j + p - 1] - u for j in range(1, p + 1)]  # U[span+j] - u
    # Plain arithmetic only, so NumPy arrays in give NumPy out (aortaiga.splines.host).
    one = array_namespace(u).ones_like(u)
    ndu = [[None] * (p + 1) for _ in range(p + 1)]
    ndu[0][0] = one
    for j in range(1, p + 1):
        saved = None
        for r in range(j):
            ndu[j][r] = right[r + 1] + left[j - r]
            temp = ndu[r][j - 1] / ndu[j][r]
            term = right[r + 1] * temp
            ndu[r][j] = term if saved is None else saved + term
            saved = left[j - r] * temp
        ndu[j][j] = saved
    return ndu


def basis_derivatives(U: jax.Array, p: int, u: jax.Array, span: jax.Array, nd: int) -> list[list[jax.Array]]:
    """``ders[k][j]``: k-th derivative of ``N_{span-p+j}`` at ``u`` (flat arrays, P&T A2.3)."""
    ndu = ndu_table(U, p, u, span)
    zero = array_namespace(u).zeros_like(u)
    ders = [[None] * (p + 1) for _ in range(nd + 1)]
    for j in range(p + 1):
        ders[0][j] = ndu[j][p]
    kmax = min(nd, p)
    for r in range(p + 1):
        a_prev = [1.0] + [None] * kmax  # a[s1]
        for k in range(1, kmax + 1):
            a_cur = [None] * (kmax + 1)
            d = None
            rk, pk = r - k, p - k
            if r >= k:
                a_cur[0] = a_prev[0] / ndu[pk + 1][rk]
                d = a_cur[0] * ndu[rk][pk]
            j1 = 1 if rk >= -1 else -rk
            j2 = k - 1 if r - 1 <= pk else p - r
            for j in range(j1, j2 + 1):
                a_cur[j] = (a_prev[j] - a_prev[j - 1]) / ndu[pk + 1][rk + j]
                t = a_cur[j] * ndu[rk + j][pk]
                d = t if d is None else d + t
            if r <= pk:
                a_cur[k] = -a_prev[k - 1] / ndu[pk + 1][r]
                t = a_cur[k] * ndu[r][pk]
                d = t if d is None else d + t
            ders[k][r] = zero if d is None else d
            a_prev = a_cur
    fac = float(p)
    for k in range(1, kmax + 1):
        for j in range(p + 1):
            ders[k][j] = ders[k][j] * fac
        fac *= p - k
    for k in range(kmax + 1, nd + 1):  # derivatives beyond the degree vanish
        for j in range(p + 1):
            ders[k][j] = zero
    return ders


def rational_derivatives(a: jax.Array, orders: tuple[int, ...]) -> jax.Array:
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
    xp = array_namespace(a)  # NumPy in, NumPy out (aortaiga.splines.host)
    out = xp.stack([x[al] for al in itertools.product(*ranges)], axis=1)
    return out.reshape((a.shape[0],) + tuple(o + 1 for o in orders) + (A.shape[-1],))
