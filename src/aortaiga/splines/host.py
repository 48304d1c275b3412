"""Evaluation of concrete splines on the host, in NumPy: no tracing and no XLA compilation.

:mod:`aortaiga.splines.evaluate` is JAX: it compiles once per input shape (0.3-2.5 s each on
a CPU), which a command-line run pays again on every cold start for every run-dependent grid it
evaluates a surface on. For a spline whose knots, control points and weights are concrete
arrays, this module runs *the same code* in NumPy: the P&T A2.2/A2.3 basis functions of
:mod:`aortaiga.splines.basis` and the rational quotient rule (P&T A4.2/A4.4) of
:mod:`aortaiga.splines.evaluate` are written with plain array arithmetic and stay in NumPy when
given NumPy arrays; only the span search (``numpy.searchsorted``) and the contraction with the
control net (one batched matrix product per direction on the gathered ``(p+1)(q+1)...`` local net) are
host-specific. Keep a :class:`HostSpline` (:func:`host_spline`) to evaluate one spline many times.

Results equal :func:`~aortaiga.splines.evaluate` / :func:`~aortaiga.splines.derivatives` to
round-off (tested, open and periodic, rational and not). These functions are not
differentiable and refuse traced input: inside ``jax.jit`` / ``jax.grad`` use
:mod:`aortaiga.splines.evaluate`. Units are those of the control points (mm, LPS for anatomy).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .._config import is_traced
from .._spline_checks import check_periodic_seam, validate_knot_vector
from ..errors import InputError, ShapeError
from ._core import basis_derivatives, rational_derivatives
from ._nurbs_data import NURBSData

__all__ = ["HostSpline", "host_spline", "evaluate_host", "derivatives_host", "design_matrix_host"]

# Points per block: bounds the gathered local net, (block, (p+1)^d, dim+1) floats.
_BLOCK = 32768


@dataclasses.dataclass(frozen=True, eq=False)
class HostSpline:
    """A concrete spline's data as NumPy arrays, for repeated evaluation on the host.

    :func:`host_spline` makes one from an :class:`aortaiga.splines.NURBS` (one copy of its net
    off the device); :meth:`curve` from the arrays of a curve, without JAX. Evaluating it costs
    the span search, the basis functions and one contraction per direction, with no device
    transfer and no ``einsum`` path search, so callers that evaluate the same spline many
    times (a centerline's arclength table and closest points, a section's polar resampling)
    keep it. Conventions are :class:`~aortaiga.splines.NURBS`'s: a periodic direction holds the
    wrapped net and evaluates any parameter modulo its period; an open one extrapolates its end
    pieces outside the domain. Units are those of the control points (mm, LPS for anatomy).

    Attributes:
        knots: one float64 knot vector per direction, shape ``(n_i + p_i + 1,)``.
        degrees: ``(p_1, ..., p_d)``.
        periodic: one flag per direction.
        net: the control net, homogeneous ``(x w, w)`` when rational: shape
            ``(n_1, ..., n_d, dim + rational)``.
        rational: whether the weights matter.
    """

    knots: tuple[np.ndarray, ...]
    degrees: tuple[int, ...]
    periodic: tuple[bool, ...]
    net: np.ndarray
    rational: bool
    # The net with its coordinates first, (F, n_1, ..., n_d), contiguous: the evaluation then
    # runs over the points in the innermost (longest) axis.
    _net_t: np.ndarray = dataclasses.field(init=False, repr=False)

    def __post_init__(self):
        object.__setattr__(self, "_net_t", np.ascontiguousarray(np.moveaxis(self.net, -1, 0)))

    @property
    def pdim(self) -> int:
        """Parametric dimension ``d`` (1 curve, 2 surface, 3 volume)."""
        return len(self.degrees)

    @property
    def dim(self) -> int:
        """Physical dimension of the control points."""
        return self.net.shape[-1] - int(self.rational)

    @classmethod
    def curve(cls, knots, control_points, degree: int, periodic: bool = False) -> HostSpline:
        """A non-rational curve from NumPy arrays: ``knots`` ``(n + p + 1,)``, ``control_points``
        ``(n, dim)`` (the wrapped net when periodic), checked like a NURBS's (a
        :class:`~aortaiga.errors.KnotVectorError` or :class:`~aortaiga.errors.ShapeError`)."""
        cp = np.asarray(control_points, dtype=np.float64)
        if cp.ndim != 2:
            raise ShapeError(f"a curve's control points have shape (n, dim), got {cp.shape}")
        U = validate_knot_vector(knots, int(degree), cp.shape[0], periodic=bool(periodic))
        if periodic:
            check_periodic_seam(cp, None, 0, int(degree))
        return cls((U,), (int(degree),), (bool(periodic),), cp, False)

    def derivatives(self, *params, order: int = 1) -> np.ndarray:
        """All partial derivatives up to ``order`` per direction (see :func:`derivatives_host`)."""
        if isinstance(order, bool) or not isinstance(order, (int, np.integer)) or order < 0:
            raise InputError(f"derivative order must be a non-negative int, got {order!r}")
        nd = int(order)
        flat, shape = _params(self, params)
        a = _homogeneous(self, flat, nd)
        if self.rational:
            a = rational_derivatives(a, (nd,) * self.pdim)
        return a.reshape(shape + (nd + 1,) * self.pdim + (self.dim,))

    def evaluate(self, *params) -> np.ndarray:
        """Points at the parameters, broadcast to a common shape ``S``: shape ``S + (dim,)``."""
        flat, shape = _params(self, params)
        a = _homogeneous(self, flat, 0).reshape(-1, self.net.shape[-1])
        if self.rational:
            a = a[:, :-1] / a[:, -1:]
        return a.reshape(shape + (self.dim,))


def host_spline(spline: NURBSData | HostSpline) -> HostSpline:
    """The :class:`HostSpline` of a concrete spline (itself if it is one already).

    Raises:
        InputError: not a spline, or traced (inside ``jax.jit``/``grad``/``vmap``).
    """
    if isinstance(spline, HostSpline):
        return spline
    if not isinstance(spline, NURBSData):
        raise InputError(f"expected an aortaiga.splines.NURBS, got {type(spline).__name__}")
    leaves = (*spline.knots, spline.control_points, spline.weights)
    if any(is_traced(x) for x in leaves):
        raise InputError(
            "host evaluation needs concrete knots, control points and weights; inside jax.jit, "
            "jax.grad or jax.vmap use aortaiga.splines.evaluate / derivatives instead"
        )
    net = np.asarray(spline.control_points, dtype=np.float64)
    if spline.rational:
        w = np.asarray(spline.weights, dtype=np.float64)[..., None]
        net = np.concatenate([net * w, w], axis=-1)
    knots = tuple(np.asarray(U, dtype=np.float64) for U in spline.knots)
    return HostSpline(knots, tuple(spline.degrees), tuple(spline.periodic), net, bool(spline.rational))


def _params(spline: HostSpline, params) -> tuple[list[np.ndarray], tuple[int, ...]]:
    if len(params) != spline.pdim:
        kind = {1: "curve", 2: "surface", 3: "volume"}[spline.pdim]
        raise ShapeError(f"a {kind} takes {spline.pdim} parameter arrays, got {len(params)}")
    if any(is_traced(x) for x in params):
        raise InputError("host evaluation needs concrete parameters; use aortaiga.splines.evaluate under jax")
    arrs = [np.asarray(x, dtype=np.float64) for x in params]
    if len(arrs) == 1:
        return [arrs[0].reshape(-1)], arrs[0].shape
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


def _contract(basis: np.ndarray, acc: np.ndarray, k: int) -> np.ndarray:
    """Sum axis ``1 + k`` of ``acc`` ``(F, ..., p_k+1, ..., M)`` against ``basis``
    ``(nd+1, p_k+1, M)``: ``(F, ..., nd+1, ..., M)``. The points are the innermost axis, so
    each of the ``p_k + 1`` terms is one broadcast multiply-add over all of them (tiny
    per-point matrix products, or a short innermost axis, are slow in NumPy)."""
    shape = [1] * acc.ndim
    shape[1 + k], shape[-1] = basis.shape[0], basis.shape[2]
    lead = (slice(None),) * (1 + k)
    out = acc[lead + (slice(0, 1),)] * basis[:, 0].reshape(shape)
    term = np.empty_like(out)  # one buffer for the other terms, summed in place
    for j in range(1, basis.shape[1]):
        np.multiply(acc[lead + (slice(j, j + 1),)], basis[:, j].reshape(shape), out=term)
        out += term
    return out


def _homogeneous(spline: HostSpline, flat: list[np.ndarray], nd: int) -> np.ndarray:
    """``A[m, a_1, ..., a_d, f]``: derivatives of the (homogeneous) net sum, ``a_i <= nd``."""
    d = spline.pdim
    m = flat[0].shape[0]
    blocks = []
    for lo in range(0, m, _BLOCK):
        sl = slice(lo, min(lo + _BLOCK, m))
        idx, basis = [], []
        for U, p, per, u in zip(spline.knots, spline.degrees, spline.periodic, flat):
            n = U.shape[0] - p - 1
            u = u[sl]
            if per:  # wrapped parameter against the full (wrapped) net
                u = U[p] + np.mod(u - U[p], U[n] - U[p])
            span = _span(U, p, n, u)
            basis.append(np.array(basis_derivatives(U, p, u, span, nd)))  # (nd+1, p+1, M)
            idx.append(span[None, :] - p + np.arange(p + 1)[:, None])  # (p+1, M)
        # local[f, j_1, ..., j_d, m] = net[idx_1[j_1, m], ..., idx_d[j_d, m], f]
        gather = tuple(
            i.reshape(tuple(i.shape[0] if a == b else 1 for b in range(d)) + (i.shape[1],))
            for a, i in enumerate(idx)
        )
        acc = spline._net_t[(slice(None),) + gather]
        for k in reversed(range(d)):  # the last direction first
            acc = _contract(basis[k], acc, k)
        blocks.append(np.moveaxis(acc, (0, -1), (-1, 0)))  # (M, a_1, ..., a_d, F)
    return blocks[0] if len(blocks) == 1 else np.concatenate(blocks, axis=0)


def derivatives_host(spline: NURBSData | HostSpline, *params, order: int = 1) -> np.ndarray:
    """All partial derivatives up to ``order`` per direction, in NumPy (see module docstring).

    Args:
        spline: a concrete curve, surface or volume (rational or not), or its
            :class:`HostSpline` (keep that for repeated calls: it skips the copy of the net).
        *params: one parameter array per direction, broadcast to a common shape ``S``.
        order: ``k``, the highest derivative order per direction.

    Returns:
        float64 NumPy array with the layout of :func:`aortaiga.splines.derivatives`: shape
        ``S + (k + 1,) * d + (dim,)``, ``D[..., a, b, :] = d^{a+b} S / (du^a dv^b)`` for a
        surface; ``D[..., 0, ..., 0, :]`` is the point.
    """
    return host_spline(spline).derivatives(*params, order=order)


def evaluate_host(spline: NURBSData | HostSpline, *params) -> np.ndarray:
    """Points of a concrete curve, surface or volume (or a :class:`HostSpline`), in NumPy:
    shape ``S + (dim,)``."""
    return host_spline(spline).evaluate(*params)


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
