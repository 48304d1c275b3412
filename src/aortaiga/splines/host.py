"""Evaluation of concrete splines on the host, in NumPy: no tracing and no XLA compilation.

:mod:`aortaiga.splines.evaluate` is JAX: it compiles once per input shape (0.3-2.5 s each on
a CPU), which a command-line run pays again on every cold start for every run-dependent grid it
evaluates a surface on. For a spline whose knots, control points and weights are concrete
arrays, this module runs *the same code* in NumPy: the P&T A2.2/A2.3 basis functions of
:mod:`aortaiga.splines.basis` and the rational quotient rule (P&T A4.2/A4.4) of
:mod:`aortaiga.splines.evaluate` are written with plain array arithmetic and stay in NumPy when
given NumPy arrays; only the span search (``numpy.searchsorted``) and the contraction with the
control net (``numpy.einsum`` on the gathered ``(p+1)(q+1)...`` local net) are host-specific.

Results equal :func:`~aortaiga.splines.evaluate` / :func:`~aortaiga.splines.derivatives` to
round-off (tested, open and periodic, rational and not). These functions are not
differentiable and refuse traced input: inside ``jax.jit`` / ``jax.grad`` use
:mod:`aortaiga.splines.evaluate`. Units are those of the control points (mm, LPS for anatomy).
"""

from __future__ import annotations

import numpy as np

from .._config import is_traced
from ..errors import InputError, ShapeError
from ._core import basis_derivatives, rational_derivatives
from ._nurbs_data import NURBSData

__all__ = ["evaluate_host", "derivatives_host", "design_matrix_host"]

# Points per block: bounds the gathered local net, (block, (p+1)^d, dim+1) floats.
_BLOCK = 32768


def _concrete(spline) -> NURBSData:
    if not isinstance(spline, NURBSData):
        raise InputError(f"expected an aortaiga.splines.NURBS, got {type(spline).__name__}")
    leaves = (*spline.knots, spline.control_points, spline.weights)
    if any(is_traced(x) for x in leaves):
        raise InputError(
            "host evaluation needs concrete knots, control points and weights; inside jax.jit, "
            "jax.grad or jax.vmap use aortaiga.splines.evaluate / derivatives instead"
        )
    return spline


def _params(spline: NURBSData, params) -> tuple[list[np.ndarray], tuple[int, ...]]:
    if len(params) != spline.pdim:
        raise ShapeError(f"a {spline.kind} takes {spline.pdim} parameter arrays, got {len(params)}")
    if any(is_traced(x) for x in params):
        raise InputError("host evaluation needs concrete parameters; use aortaiga.splines.evaluate under jax")
    arrs = [np.asarray(x, dtype=np.float64) for x in params]
    try:
        shape = np.broadcast_shapes(*(a.shape for a in arrs))
    except ValueError:
        raise ShapeError(
            f"parameter arrays of shapes {[a.shape for a in arrs]} do not broadcast to a common shape"
        ) from None
    return [np.broadcast_to(a, shape).reshape(-1) for a in arrs], shape


def _span(U: np.ndarray, p: int, n: int, u: np.ndarray) -> np.ndarray:
    """P&T A2.1 by binary search, clipped to the non-empty spans of ``[U[p], U[n]]`` (so the
    right end of the domain is in the last span and outside it the end pieces extrapolate,
    as in :func:`aortaiga.splines.find_span`)."""
    first = np.searchsorted(U, U[p], side="right") - 1
    last = np.searchsorted(U, U[n], side="left") - 1
    return np.clip(np.searchsorted(U, u, side="right") - 1, first, last)


def _homogeneous(spline: NURBSData, flat: list[np.ndarray], nd: int) -> np.ndarray:
    """``A[m, a_1, ..., a_d, f]``: derivatives of the (homogeneous) net sum, ``a_i <= nd``."""
    net = np.asarray(spline.control_points, dtype=np.float64)
    if spline.rational:
        w = np.asarray(spline.weights, dtype=np.float64)[..., None]
        net = np.concatenate([net * w, w], axis=-1)
    d = spline.pdim
    m = flat[0].shape[0]
    out = np.empty((m,) + (nd + 1,) * d + (net.shape[-1],))
    letters = "ijk"[:d]
    spec = ",".join(f"m{a}{i}" for a, i in zip("abc", letters)) + f",m{letters}f->m{'abc'[:d]}f"
    for lo in range(0, m, _BLOCK):
        sl = slice(lo, min(lo + _BLOCK, m))
        idx, vals = [], []
        for U, p, per, u in zip(spline.knots, spline.degrees, spline.periodic, flat):
            U = np.asarray(U, dtype=np.float64)
            n = U.shape[0] - p - 1
            u = u[sl]
            if per:  # wrapped parameter against the full (wrapped) net
                u = U[p] + np.mod(u - U[p], U[n] - U[p])
            span = _span(U, p, n, u)
            ders = basis_derivatives(U, p, u, span, nd)  # ders[k][j], NumPy (M,)
            vals.append(np.stack([np.stack(row, axis=-1) for row in ders], axis=1))  # (M, nd+1, p+1)
            idx.append(span[:, None] - p + np.arange(p + 1))
        # local[m, j_1, ..., j_d, f] = net[idx_1[m, j_1], ..., idx_d[m, j_d], f]
        gather = tuple(
            i.reshape((i.shape[0],) + tuple(i.shape[1] if a == b else 1 for b in range(d)))
            for a, i in enumerate(idx)
        )
        local = net[gather]
        out[sl] = np.einsum(spec, *vals, local, optimize=True)
    return out


def derivatives_host(spline: NURBSData, *params, order: int = 1) -> np.ndarray:
    """All partial derivatives up to ``order`` per direction, in NumPy (see module docstring).

    Args:
        spline: a concrete curve, surface or volume (rational or not).
        *params: one parameter array per direction, broadcast to a common shape ``S``.
        order: ``k``, the highest derivative order per direction.

    Returns:
        float64 NumPy array with the layout of :func:`aortaiga.splines.derivatives`: shape
        ``S + (k + 1,) * d + (dim,)``, ``D[..., a, b, :] = d^{a+b} S / (du^a dv^b)`` for a
        surface; ``D[..., 0, ..., 0, :]`` is the point.
    """
    spline = _concrete(spline)
    if isinstance(order, bool) or not isinstance(order, (int, np.integer)) or order < 0:
        raise InputError(f"derivative order must be a non-negative int, got {order!r}")
    nd = int(order)
    flat, shape = _params(spline, params)
    a = _homogeneous(spline, flat, nd)
    if spline.rational:
        a = rational_derivatives(a, (nd,) * spline.pdim)
    return a.reshape(shape + (nd + 1,) * spline.pdim + (spline.dim,))


def evaluate_host(spline: NURBSData, *params) -> np.ndarray:
    """Points of a concrete curve, surface or volume, in NumPy: shape ``S + (dim,)``."""
    spline = _concrete(spline)
    flat, shape = _params(spline, params)
    a = _homogeneous(spline, flat, 0).reshape(-1, spline.dim + int(spline.rational))
    if spline.rational:
        a = a[:, :-1] / a[:, -1:]
    return a.reshape(shape + (spline.dim,))


def design_matrix_host(knots, degree: int, u, n_derivs: int = 0, periodic: bool = False) -> np.ndarray:
    """NumPy twin of :func:`aortaiga.splines.design_matrix` for concrete input: the dense
    collocation matrix ``B[..., m, i] = N_i^{(d)}(u_m)``, shape ``S + (n_f,)`` (or
    ``(k + 1,) + S + (n_f,)`` with ``n_derivs = k > 0``), ``n_f = n`` or ``n - p`` periodic (the
    last ``p`` columns folded onto the first ``p``)."""
    if any(is_traced(x) for x in (knots, u)):
        raise InputError("design_matrix_host needs concrete input; use aortaiga.splines.design_matrix under jax")
    if isinstance(n_derivs, bool) or not isinstance(n_derivs, (int, np.integer)) or n_derivs < 0:
        raise InputError(f"n_derivs must be a non-negative int, got {n_derivs!r}")
    U = np.asarray(knots, dtype=np.float64)
    p, nd = int(degree), int(n_derivs)
    if U.ndim != 1 or U.shape[0] < 2 * p + 2:
        raise ShapeError(f"a degree-{p} knot vector needs at least {2 * p + 2} knots, got shape {U.shape}")
    n = U.shape[0] - p - 1
    uu = np.asarray(u, dtype=np.float64)
    flat = uu.reshape(-1)
    if periodic:
        flat = U[p] + np.mod(flat - U[p], U[n] - U[p])
    span = _span(U, p, n, flat)
    ders = basis_derivatives(U, p, flat, span, nd)
    vals = np.stack([np.stack(row, axis=-1) for row in ders], axis=0)  # (nd+1, M, p+1)
    n_f = n - p if periodic else n
    cols = span[:, None] - p + np.arange(p + 1)
    if periodic:
        cols = np.mod(cols, n_f)
    out = np.zeros((nd + 1, flat.shape[0], n_f))
    rows = np.broadcast_to(np.arange(flat.shape[0])[:, None], cols.shape)
    for d in range(nd + 1):  # add.at: a periodic column can receive two terms when n - p <= p
        np.add.at(out[d], (rows, cols), vals[d])
    out = out.reshape((nd + 1,) + uu.shape + (n_f,))
    return out[0] if nd == 0 else out
