"""Exact refinement: knot insertion, uniform h-refinement, degree elevation, p- and k-refinement.

Every operation here maps a spline to the *same* geometry in a larger spline space. Per
parametric direction the change of basis is a sparse, non-negative matrix ``T`` of shape
``(n_new, n_old)`` with ``P_new = T P_old`` for the homogeneous control points ``(w P, w)``
(P&T §5; rational splines are refined in homogeneous coordinates, so the result is exact for
NURBS too). ``T`` depends only on the knot vectors and degrees, so it is computed on the host
in NumPy; it is then applied to the control net with ``jax.numpy`` so that refined control
points and weights are differentiable with respect to the original ones (knots must be
concrete, not traced).

How ``T`` is computed. Row ``j`` of ``T`` holds the coefficients of the new control point
``Q_j`` as a combination of the old ones. By the blossoming principle (Ramshaw 1989; the
Oslo algorithm of Cohen, Lyche & Riesenfeld 1980 is the same computation)
``Q_j = b(t_{j+1}, ..., t_{j+q})``, where ``t`` is the new knot vector of degree ``q`` and
``b`` the degree-``q`` blossom of the old polynomial piece on any non-empty knot interval inside
the support of the new function ``j``. For degree elevation from ``p`` to ``q > p`` the degree-
``q`` blossom of a degree-``p`` polynomial is the average of its degree-``p`` blossom over all
``p``-subsets of the ``q`` arguments (Ramshaw). Blossoms are evaluated with de Boor's
recurrence (P&T A2.x / A5.1 with a different parameter on every level). This one formula gives
Boehm insertion (P&T A5.1), refinement of a whole knot vector (A5.4), degree elevation (A5.9)
and any combination, for open and unclamped knot vectors alike, in a single exact step from
the original to the final basis.

Periodic directions (aortaiga convention: wrapped control net whose last ``p`` entries repeat
its first ``p``; unclamped periodic knots, see :mod:`aortaiga.splines.knots`) are handled on
the bi-infinite periodic knot sequence: inserting a knot inserts all of its periodic images,
and the result is again a wrapped net with an unclamped periodic knot vector on the same
domain ``[U[p], U[n]]``. Only the first ``n - p`` (unique) entries of a periodic net enter the
computation; the ``p`` wrapped duplicates are reproduced exactly in the output, and the
gradient with respect to the input duplicates is zero.

p- versus k-refinement (Cottrell, Hughes & Reali 2007): *p-refinement* inserts the new knots
first and then elevates, so the new knots get multiplicity ``1 + t`` (continuity
``C^{p-1}`` stays at the inserted knots); *k-refinement* elevates first and then inserts, so the
new knots are simple and the continuity at them is ``C^{p+t-1}``. Old knots always keep their
continuity.
"""

from __future__ import annotations

import functools
import itertools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .._budget import check_refine
from .._config import is_traced
from ..errors import InputError, KnotVectorError
from .knots import knot_multiplicities, validate_knot_vector
from .spline import NURBS

__all__ = [
    "refinement_operator",
    "inserted_knot_vector",
    "elevated_knot_vector",
    "uniform_split_knots",
    "insert_knot",
    "insert_knots",
    "h_refine",
    "elevate_degree",
    "refine",
    "clamp",
    "RefinementPlan",
    "refinement_plan",
]

_DIRS = {"u": 0, "v": 1, "w": 2}


# =========================================================================================
# One parametric direction: a knot sequence that can be indexed beyond its ends if periodic
# =========================================================================================
@dataclass(frozen=True)
class _Direction:
    """Knot structure of one direction.

    For an open direction, function ``i`` (``0 <= i < n``) has knots ``U[i .. i+p+1]``.
    For a periodic direction the knots form a bi-infinite sequence ``K`` with
    ``K[i + m] = K[i] + T`` (``m = n - p`` unique functions, period ``T``); bi-infinite index 0
    is the first copy of the seam knot ``a = U[p]``, and window (stored) index ``w`` is
    bi-infinite index ``w - p + s_b`` with ``s_b`` the copies of ``a`` stored before ``U[p]``.
    """

    knots: np.ndarray  # the stored (window) knot vector, shape (n + p + 1,)
    degree: int
    periodic: bool
    n: int  # stored functions (periodic: with the p wrapped duplicates)
    m: int  # unique functions (open: n)
    lo: float
    hi: float
    period: float
    s_b: int  # periodic only: copies of the seam knot stored before U[p]
    base: np.ndarray  # periodic only: the m knots of one period, base[0] = a

    @classmethod
    def from_knots(cls, knots, degree: int, periodic: bool, name: str = "knot vector") -> "_Direction":
        u = validate_knot_vector(knots, degree, periodic=periodic, name=name)
        p = int(degree)
        n = u.size - p - 1
        lo, hi = float(u[p]), float(u[n])
        if not periodic:
            return cls(u, p, False, n, n, lo, hi, hi - lo, 0, np.zeros(0))
        m = n - p
        s_b = int(np.count_nonzero(u[:p] == u[p]))
        base = u[p - s_b : p - s_b + m]
        if base.size != m or base[0] != lo or not np.all(base < hi):
            raise KnotVectorError(f"periodic {name}: seam knot {lo!r} is repeated too often")
        if np.count_nonzero(base == lo) > p:
            raise KnotVectorError(
                f"periodic {name}: the seam knot {lo!r} has multiplicity > degree {p} "
                "(the closed spline would be discontinuous at the seam)"
            )
        return cls(u, p, True, n, m, lo, hi, hi - lo, s_b, base)

    # --- bi-infinite / plain indexing -----------------------------------------------------
    def value(self, i: np.ndarray) -> np.ndarray:
        """Knot values at (bi-infinite, if periodic) indices ``i``; stored values are used
        exactly wherever the index falls inside the stored window."""
        i = np.asarray(i, dtype=np.int64)
        if not self.periodic:
            return self.knots[i]
        q, r = np.divmod(i, self.m)
        w0 = r + self.degree - self.s_b  # stored index of base[r]
        w = w0 + q * self.m
        inside = (w >= 0) & (w < self.knots.size)
        return np.where(inside, self.knots[np.clip(w, 0, self.knots.size - 1)], self.knots[w0] + q * self.period)

    def span(self, x: np.ndarray, q: np.ndarray | None = None) -> np.ndarray:
        """Index ``mu`` with ``K[mu] <= x < K[mu + 1]``; for periodic directions ``x`` is given as
        ``(q, base value)`` via ``x`` in ``[a, a + T)`` and the period shift ``q``."""
        if not self.periodic:
            mu = np.searchsorted(self.knots, x, side="right") - 1
            return np.clip(mu, self.degree, self.n - 1)
        r = np.searchsorted(self.base, x, side="right") - 1
        return q * self.m + r

    def unique_index(self, i: np.ndarray) -> np.ndarray:
        """Unique function index of (bi-infinite) function index ``i``."""
        if not self.periodic:
            return np.asarray(i)
        return np.mod(np.asarray(i) + self.degree - self.s_b, self.m)


@dataclass(frozen=True)
class _Target:
    """A new knot vector for one direction, described as multiplicities on the old one's
    knot values (so that coinciding knots stay bit-identical)."""

    old: _Direction
    degree: int
    values: np.ndarray  # periodic: knot values of one period in [a, a+T); open: all values
    mults: np.ndarray
    old_index: np.ndarray  # for periodic: index into old.base of an equal value, or -1

    def base(self) -> tuple[np.ndarray, np.ndarray]:
        vals = np.repeat(self.values, self.mults)
        idx = np.repeat(self.old_index, self.mults)
        return vals, idx

    def knot_vector(self) -> np.ndarray:
        """The stored (window) knot vector of the target."""
        q = self.degree
        if not self.old.periodic:
            return np.repeat(self.values, self.mults)
        base, _ = self.base()
        m_new = base.size
        j = np.arange(m_new + 2 * q + 1)
        return self.value(j - q + self.old.s_b)

    def value(self, i: np.ndarray) -> np.ndarray:
        """Knot values at bi-infinite indices of the periodic target sequence."""
        base, idx = self.base()
        m_new = base.size
        qq, r = np.divmod(np.asarray(i, dtype=np.int64), m_new)
        exact_old = self.old.value(qq * self.old.m + np.maximum(idx[r], 0))
        return np.where(idx[r] >= 0, exact_old, base[r] + qq * self.old.period)


def _blossom_weights(direction: _Direction, mu: np.ndarray, args: np.ndarray) -> np.ndarray:
    """Coefficients of ``b_mu(args)`` on the old control points ``mu - p .. mu``.

    ``b_mu`` is the degree-``p`` blossom of the polynomial piece on ``[K[mu], K[mu+1])``,
    evaluated with de Boor's recurrence using ``args[:, r - 1]`` on level ``r``.

    Args:
        mu: shape ``(J,)`` (bi-infinite) span indices.
        args: shape ``(J, p)``.

    Returns:
        shape ``(J, p + 1)``.
    """
    p = direction.degree
    J = mu.shape[0]
    C = np.broadcast_to(np.eye(p + 1), (J, p + 1, p + 1)).copy()
    for r in range(1, p + 1):
        x = args[:, r - 1]
        for ell in range(p, r - 1, -1):
            i = mu - p + ell
            ui = direction.value(i)
            uj = direction.value(i + p + 1 - r)
            alpha = ((x - ui) / (uj - ui))[:, None]
            C[:, ell] = alpha * C[:, ell] + (1.0 - alpha) * C[:, ell - 1]
    return C[:, p]


def _operator(old: _Direction, target: _Target) -> np.ndarray:
    """Change-of-basis matrix ``T`` (n_new, n_old) from ``old`` to ``target`` (same domain,
    target space containing the old one). Periodic: rows and columns are stored (wrapped)
    indices; duplicate input columns are zero and duplicate output rows repeat rows 0..q-1."""
    p, q = old.degree, target.degree
    if old.periodic:
        base_new, _ = target.base()
        m_new = base_new.size
        rows = np.arange(m_new)  # unique new functions, stored index j = 0 .. m_new - 1
        first = rows - q + old.s_b  # bi-infinite index of function j
        kv = target.value
    else:
        kvec = target.knot_vector()
        m_new = kvec.size - q - 1
        rows = np.arange(m_new)
        first = rows
        kv = lambda i: kvec[np.asarray(i)]  # noqa: E731
    # knots of each new function: (J, q + 2)
    idx = first[:, None] + np.arange(q + 2)[None, :]
    tk = kv(idx)
    # choose a non-empty knot interval [t_k, t_{k+1}] inside the support (and, for open
    # directions, inside the domain); its old span gives the polynomial piece to blossom.
    left, right = tk[:, :-1], tk[:, 1:]
    ok = right > left
    if not old.periodic:
        inside = ok & (left >= old.lo) & (right <= old.hi)
        ok = np.where(inside.any(axis=1)[:, None], inside, ok)
    has = ok.any(axis=1)
    k = np.argmax(ok, axis=1)
    xl = left[np.arange(rows.size), k]
    if old.periodic:
        shift = np.floor_divide(first + k, m_new)  # period of the chosen interval
        r_new = np.mod(first + k, m_new)
        xb = base_new[r_new]
        mu = old.span(xb, shift)
    else:
        # functions without a non-empty interval vanish on the domain: any piece will do
        xl = np.where(has, xl, np.where(tk[:, -1] <= old.lo, old.lo, old.hi))
        mu = old.span(xl)
    args = tk[:, 1 : q + 1]  # t_{j+1} .. t_{j+q}
    W = np.zeros((rows.size, p + 1))
    subsets = list(itertools.combinations(range(q), p))
    for sub in subsets:
        W += _blossom_weights(old, mu, args[:, list(sub)])
    W /= len(subsets)
    cols = old.unique_index(mu[:, None] - p + np.arange(p + 1)[None, :])
    T = np.zeros((rows.size, old.n))
    np.add.at(T, (np.repeat(rows, p + 1), cols.ravel()), W.ravel())
    if old.periodic:
        T = np.concatenate([T, T[:q]], axis=0)  # the wrapped duplicates, bit-identical
    return T


# =========================================================================================
# Building targets
# =========================================================================================
def _distinct(direction: _Direction) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(values, multiplicities, old_index) of the old direction's knots (one period if
    periodic)."""
    if direction.periodic:
        vals, mult = knot_multiplicities(direction.base)
        starts = np.concatenate([[0], np.cumsum(mult)[:-1]])
        return vals, mult, starts
    vals, mult = knot_multiplicities(direction.knots)
    return vals, mult, np.full(vals.size, -1)


def _reduce_inserted(direction: _Direction, x: Sequence[float], name: str) -> np.ndarray:
    x = np.asarray(list(x), dtype=np.float64).ravel()
    if x.size == 0:
        return x
    if not np.all(np.isfinite(x)):
        raise KnotVectorError(f"{name}: knots to insert must be finite, got {x.tolist()}")
    lo, hi = direction.lo, direction.hi
    if direction.periodic:
        bad = (x < lo) | (x > hi)
        if np.any(bad):
            raise KnotVectorError(
                f"{name}: knot {x[bad][0]!r} lies outside the periodic domain [{lo!r}, {hi!r}]"
            )
        return np.where(x >= hi, lo, x)  # the seam: U[n] is the same point as U[p]
    bad = (x <= lo) | (x >= hi)
    if np.any(bad):
        raise KnotVectorError(
            f"{name}: knot {x[bad][0]!r} is not strictly inside the domain ({lo!r}, {hi!r}); "
            "knots can only be inserted in the interior of an open direction"
        )
    return x


def _make_target(direction: _Direction, insert=(), elevate: int = 0, order: str = "p",
                 name: str = "knot vector") -> _Target:
    t = int(elevate)
    if t < 0:
        raise InputError(f"{name}: cannot lower the degree (elevate by {t})")
    if order not in ("p", "k"):
        raise InputError(f"order must be 'p' (insert, then elevate) or 'k' (elevate, then insert), got {order!r}")
    vals, mult, old_idx = _distinct(direction)
    x = _reduce_inserted(direction, insert, name)
    new_vals, new_counts = (np.unique(x, return_counts=True) if x.size else (np.zeros(0), np.zeros(0, int)))
    all_vals = np.union1d(vals, new_vals)
    m_old = np.zeros(all_vals.size, dtype=int)
    m_ins = np.zeros(all_vals.size, dtype=int)
    m_old[np.searchsorted(all_vals, vals)] = mult
    if new_vals.size:
        m_ins[np.searchsorted(all_vals, new_vals)] = new_counts
    idx = np.full(all_vals.size, -1)
    if direction.periodic:
        idx[np.searchsorted(all_vals, vals)] = old_idx
    # p-refinement: every knot present after insertion gains t; k-refinement: only old ones.
    gain = np.where((m_old > 0) | (order == "p"), t, 0)
    mults = m_old + m_ins + gain
    target = _Target(direction, direction.degree + t, all_vals, mults, idx)
    p_new = direction.degree + t
    kv = target.knot_vector()
    n_new = kv.size - p_new - 1
    validate_knot_vector(kv, p_new, n_control=n_new, periodic=direction.periodic, name=name)
    return target


def _is_clamped(direction: _Direction) -> bool:
    p, u = direction.degree, direction.knots
    return bool(np.all(u[: p + 1] == u[0]) and np.all(u[-(p + 1):] == u[-1]))


def _clamp_target(direction: _Direction) -> _Target:
    u, p = direction.knots, direction.degree
    inner = u[(u > direction.lo) & (u < direction.hi)]
    vals, mult = knot_multiplicities(inner) if inner.size else (np.zeros(0), np.zeros(0, int))
    values = np.concatenate([[direction.lo], vals, [direction.hi]])
    mults = np.concatenate([[p + 1], mult, [p + 1]]).astype(int)
    return _Target(direction, p, values, mults, np.full(values.size, -1))


# =========================================================================================
# Public host-side helpers
# =========================================================================================
def refinement_operator(
    knots: Float[ArrayLike, " knots"],
    degree: int,
    new_knots: Float[ArrayLike, " new_knots"],
    new_degree: int,
    periodic: bool = False,
) -> Float[np.ndarray, "n_new n"]:
    """Exact change of basis between two nested spline spaces of one direction.

    Args:
        knots: old knot vector, shape ``(n + p + 1,)``.
        degree: old degree ``p``.
        new_knots: new knot vector, shape ``(n' + p' + 1,)``, on the same domain, containing
            every old knot with its multiplicity raised by at least ``p' - p``.
        new_degree: ``p' >= p``.
        periodic: both knot vectors periodic (aortaiga convention, same domain and seam).

    Returns:
        ``T``, shape ``(n', n)``, non-negative, rows summing to 1, with
        ``P_new = T @ P_old`` (homogeneous coordinates for NURBS). For periodic directions the
        last ``p`` input columns (wrapped duplicates) are zero and the last ``p'`` output rows
        repeat the first ``p'``.

    Raises:
        KnotVectorError: if a knot vector is invalid or the new space does not contain the
            old one.
    """
    old = _Direction.from_knots(knots, degree, periodic, "old knot vector")
    new = _Direction.from_knots(new_knots, new_degree, periodic, "new knot vector")
    t = new.degree - old.degree
    if t < 0 or abs(new.lo - old.lo) > 0 or abs(new.hi - old.hi) > 0:
        raise KnotVectorError(
            "the new knot vector must have the old domain and a degree >= the old one "
            f"(old: p={old.degree}, [{old.lo}, {old.hi}]; new: p={new.degree}, [{new.lo}, {new.hi}])"
        )
    if periodic:
        vals, mult = knot_multiplicities(new.base)
        ovals, omult, ostart = _distinct(old)
    else:
        vals, mult = knot_multiplicities(new.knots)
        ovals, omult, ostart = _distinct(old)
    pos = np.searchsorted(vals, ovals)
    found = (pos < vals.size) & (vals[np.minimum(pos, vals.size - 1)] == ovals)
    if not np.all(found) or np.any(mult[pos] < omult + t):
        raise KnotVectorError(
            "the new spline space does not contain the old one: every old knot must appear in "
            f"the new knot vector with its multiplicity raised by at least {t}"
        )
    idx = np.full(vals.size, -1)
    if periodic:
        idx[pos] = ostart
    target = _Target(old, new.degree, vals, mult.astype(int), idx)
    T = _operator(old, target)
    if periodic and new.s_b != old.s_b:
        # re-index rows from the old seam alignment to the requested one (a cyclic shift)
        m_new = new.n - new.degree
        uniq = T[:m_new]
        uniq = np.roll(uniq, old.s_b - new.s_b, axis=0)
        T = np.concatenate([uniq, uniq[: new.degree]], axis=0)
    return T


def inserted_knot_vector(
    knots: Float[ArrayLike, " knots"], degree: int, insert: Sequence[float], periodic: bool = False
) -> Float[np.ndarray, " new_knots"]:
    """The knot vector after inserting ``insert`` (values may repeat; periodic images are
    implied for periodic directions)."""
    d = _Direction.from_knots(knots, degree, periodic)
    return _make_target(d, insert, 0).knot_vector()


def elevated_knot_vector(
    knots: Float[ArrayLike, " knots"], degree: int, t: int, periodic: bool = False
) -> Float[np.ndarray, " new_knots"]:
    """The knot vector of degree ``p + t`` after elevation: every distinct knot gains ``t``
    copies (open knot vectors must be clamped)."""
    d = _Direction.from_knots(knots, degree, periodic)
    if not periodic and not _is_clamped(d):
        raise KnotVectorError("elevated_knot_vector needs a clamped open knot vector (use clamp first)")
    return _make_target(d, (), t).knot_vector()


def uniform_split_knots(
    knots: Float[ArrayLike, " knots"], degree: int, n: int, periodic: bool = False
) -> Float[np.ndarray, " n_split"]:
    """Knots that split every element (non-empty span of the domain) into ``n`` equal parts.

    Returns:
        shape ``((n - 1) * n_elements,)``, sorted.
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise InputError(f"h-refinement splits each element into n >= 1 parts, got {n!r}")
    d = _Direction.from_knots(knots, degree, periodic)
    u = np.unique(d.knots)
    u = u[(u >= d.lo) & (u <= d.hi)]  # element boundaries
    if n == 1 or u.size < 2:
        return np.zeros(0)
    s = np.arange(1, n) / n
    return (u[:-1, None] + s[None, :] * (u[1:] - u[:-1])[:, None]).ravel()


# =========================================================================================
# Operations on splines
# =========================================================================================
def _direction_index(direction, pdim: int) -> int:
    if isinstance(direction, str):
        if direction not in _DIRS:
            raise InputError(f"direction must be 'u', 'v', 'w' or an index, got {direction!r}")
        k = _DIRS[direction]
    elif isinstance(direction, (int, np.integer)) and not isinstance(direction, bool):
        k = int(direction)
    else:
        raise InputError(f"direction must be 'u', 'v', 'w' or an index, got {direction!r}")
    if not 0 <= k < pdim:
        raise InputError(f"direction {direction!r} does not exist for a spline with {pdim} parametric directions")
    return k


def _concrete_knots(spline: NURBS, k: int) -> np.ndarray:
    u = spline.knots[k]
    if is_traced(u):
        raise InputError(
            "refinement needs concrete knot vectors (they decide array shapes); differentiate "
            "or jit with respect to control points and weights only"
        )
    return np.asarray(u, dtype=np.float64)


def _apply(spline: NURBS, ops: dict[int, tuple[np.ndarray, np.ndarray, int]]) -> NURBS:
    """Apply per-direction operators ``{k: (T, new_knots, new_degree)}`` to ``spline``.

    Concrete control nets are transformed in NumPy (same float64 arithmetic, and no XLA
    compilation for every new shape); traced ones (under ``jax.grad``/``jit``/``vmap``) with
    ``jax.numpy``, so the result is differentiable with respect to control points and weights.
    """
    if not ops:
        return spline
    rational = spline.rational
    traced = is_traced(spline.control_points) or is_traced(spline.weights)
    xp = jnp if traced else np
    cp = spline.control_points if traced else np.asarray(spline.control_points)
    if rational:
        w = spline.weights if traced else np.asarray(spline.weights)
        H = xp.concatenate([cp * w[..., None], w[..., None]], axis=-1)
    else:
        H = cp
    knots = list(spline.knots)
    degrees = list(spline.degrees)
    for k, (T, kv, q) in ops.items():
        # periodic: compute the unique rows only and copy the wrapped duplicates bit-identically
        rows = T.shape[0] - q if spline.periodic[k] else T.shape[0]
        if traced:
            H = _apply_one(jnp.asarray(T[:rows]), H, k, q, spline.periodic[k])
        else:
            Hk = np.tensordot(T[:rows], np.moveaxis(H, k, 0), axes=1)
            if spline.periodic[k]:
                Hk = np.concatenate([Hk, Hk[:q]], axis=0)
            H = np.moveaxis(Hk, 0, k)
        knots[k] = kv
        degrees[k] = q
    if rational:
        w = H[..., -1]
        return NURBS(tuple(knots), H[..., :-1] / w[..., None], tuple(degrees), weights=w,
                     periodic=spline.periodic, rational=True)
    return NURBS(tuple(knots), H, tuple(degrees), weights=None, periodic=spline.periodic, rational=False)


@functools.partial(jax.jit, static_argnames=("axis", "q", "periodic"))
def _apply_one(T_unique, H, axis: int, q: int, periodic: bool):
    """``T`` along ``axis`` of ``H`` (one compiled kernel instead of an eager op chain);
    periodic: the ``q`` wrapped duplicates are copied, bit-identical."""
    Hk = jnp.tensordot(T_unique, jnp.moveaxis(H, axis, 0), axes=1, precision=jax.lax.Precision.HIGHEST)
    if periodic:
        Hk = jnp.concatenate([Hk, Hk[:q]], axis=0)
    return jnp.moveaxis(Hk, 0, axis)


@dataclass(frozen=True)
class RefinementPlan:
    """Precomputed exact refinement: per direction ``operators[k]`` of shape
    ``(n_new_k, n_old_k)`` (``None``: unchanged), the new ``knots`` and ``degrees``.

    :meth:`apply` is pure ``jax.numpy`` with static shapes, so it can be jitted and
    differentiated with respect to control points and weights.
    """

    operators: tuple[Float[np.ndarray, "n_new n_old"] | None, ...]
    knots: tuple[Float[np.ndarray, " knots"], ...]
    degrees: tuple[int, ...]
    periodic: tuple[bool, ...]


    def apply(
        self,
        control_points: Float[ArrayLike, "*net dim"],
        weights: Float[ArrayLike, " *net"] | None = None,
    ) -> tuple[Float[Array, "*new_net dim"], Float[Array, " *new_net"] | None]:

        """Refined ``(control_points, weights)``; shapes ``(n_1', ..., dim)`` and
        ``(n_1', ...)`` (weights ``None`` in -> ``None`` out: non-rational)."""
        cp = jnp.asarray(control_points)
        if weights is None:
            H = cp
        else:
            w = jnp.asarray(weights)
            H = jnp.concatenate([cp * w[..., None], w[..., None]], axis=-1)
        for k, T in enumerate(self.operators):
            if T is None:
                continue
            q = self.degrees[k]
            rows = T.shape[0] - q if self.periodic[k] else T.shape[0]
            H = _apply_one(jnp.asarray(T[:rows]), H, k, q, self.periodic[k])
        if weights is None:
            return H, None
        return H[..., :-1] / H[..., -1:], H[..., -1]

    def __call__(self, spline: NURBS) -> NURBS:
        """Apply to a spline with the plan's original structure (same as :func:`refine`)."""
        ops = {k: (T, self.knots[k], self.degrees[k]) for k, T in enumerate(self.operators) if T is not None}
        return _apply(spline, ops)


def _normalize_per_direction(value, pdim: int, default, what: str) -> list:
    """``None``, a mapping ``{'u': ..., 1: ...}`` or a sequence with one entry per direction."""
    out = [default] * pdim
    if value is None:
        return out
    if isinstance(value, Mapping):
        for key, v in value.items():
            if v is None:
                continue
            if isinstance(key, str) and key in _DIRS and _DIRS[key] >= pdim:
                if (what == "elevate" and int(v) == 0) or (what == "insert" and len(list(v)) == 0):
                    continue  # e.g. the CLI passes zero/None for every direction
            out[_direction_index(key, pdim)] = v
        return out
    value = list(value)
    if len(value) != pdim:
        raise InputError(f"{what} needs one entry per parametric direction ({pdim}), got {len(value)}")
    return [default if v is None else v for v in value]


def refinement_plan(
    spline: NURBS,
    insert: Mapping[int | str, Sequence[float]] | Sequence[Sequence[float] | None] | None = None,
    h: int | Sequence[int] = 1,
    elevate: Mapping[int | str, int] | Sequence[int | None] | None = None,
    order: str = "p",
) -> RefinementPlan:
    """The per-direction operators of :func:`refine` (same arguments), to apply many times or
    inside ``jax.jit`` (where a :class:`NURBS`' knots are traced and cannot decide shapes)."""
    ops = _refine_ops(spline, insert, h, elevate, order)
    knots = tuple(ops[k][1] if k in ops else np.asarray(spline.knots[k]) for k in range(spline.pdim))
    degrees = tuple(ops[k][2] if k in ops else spline.degrees[k] for k in range(spline.pdim))
    return RefinementPlan(tuple(ops[k][0] if k in ops else None for k in range(spline.pdim)),
                          knots, degrees, spline.periodic)


_MAX_DEGREE = 30


def refine(
    spline: NURBS,
    insert: Mapping[int | str, Sequence[float]] | Sequence[Sequence[float] | None] | None = None,
    h: int | Sequence[int] = 1,
    elevate: Mapping[int | str, int] | Sequence[int | None] | None = None,
    order: str = "p",
) -> NURBS:
    """Exact combined refinement: knot insertion, uniform h-refinement and degree elevation.

    Args:
        spline: curve, surface or volume (rational or not, open or periodic directions).
        insert: knots to insert per direction: ``{'u': [...], 'v': [...]}`` (or integer keys,
            or a sequence with one list per direction). Repeating a value inserts it several
            times. Periodic directions accept values in ``[U[p], U[n]]``.
        h: uniform h-refinement: split every element into ``h`` equal parts (one int for all
            directions, or one per direction). The split knots are taken from the original
            elements and inserted together with ``insert``.
        elevate: degree elevation ``t >= 0`` per direction (mapping or sequence).
        order: ``"p"`` (default, as the CLI; p-refinement: insert, then elevate; new knots
            get multiplicity ``1 + t``, continuity ``C^{p-1}`` there) or ``"k"``
            (k-refinement: elevate, then insert; new knots are simple, continuity
            ``C^{p+t-1}`` there). Only matters when both inserting and elevating.

    Returns:
        A new :class:`NURBS` with the same geometry (to round-off) and the same parametric
        domain. Control points and weights are differentiable functions of the input ones
        (``jax.grad``/``jacfwd`` work; inside ``jax.jit`` use :func:`refinement_plan`).

    Raises:
        KnotVectorError: a knot outside the domain, or a resulting multiplicity above the
            degree.
        InputError: bad direction keys, negative elevation, bad ``order``.
        ResourceLimitError: the refinement would not fit in the memory available (checked
            before any operator is built; :func:`check_refinement_memory`).
    """
    return _apply(spline, _refine_ops(spline, insert, h, elevate, order))


def _normalized_options(spline: NURBS, insert, h, elevate) -> tuple[list, list[int], list]:
    """Per-direction lists of knots to insert, split counts and elevations."""
    pdim = spline.pdim
    ins = _normalize_per_direction(insert, pdim, (), "insert")
    elev = _normalize_per_direction(elevate, pdim, 0, "elevate")
    if isinstance(h, (int, np.integer)) and not isinstance(h, bool):
        hs = [int(h)] * pdim
    else:
        hs = _normalize_per_direction(h, pdim, 1, "h")
    return ins, hs, elev


def _sizes(spline: NURBS, ins, hs, elev) -> list[tuple[int, int]]:
    """Per direction ``(n_old, n_new)`` stored control points (``n_new`` an upper estimate:
    every inserted or split knot adds one, each elevation step one per knot span)."""
    sizes = []
    for k in range(spline.pdim):
        u = _concrete_knots(spline, k)
        p = spline.degrees[k]
        n_elem = max(1, len(np.unique(u[p: len(u) - p])) - 1)
        t = max(int(elev[k]), 0)
        n_dir = (spline.shape[k] + len(np.atleast_1d(ins[k])) + n_elem * max(int(hs[k]) - 1, 0)) * (1 + t) + t
        sizes.append((int(spline.shape[k]), int(n_dir)))
    return sizes


def refinement_sizes(spline: NURBS, insert=None, h: int | Sequence[int] = 1, elevate=None) -> list[tuple[int, int]]:
    """Per direction, the stored control points now and (an upper estimate of) after
    :func:`refine` with the same options, without building any operator."""
    return _sizes(spline, *_normalized_options(spline, insert, h, elevate))


def check_refinement_memory(spline: NURBS, insert=None, h: int | Sequence[int] = 1, elevate=None, *,
                            write_json: bool = False) -> None:
    """Refuse, before any work, a :func:`refine` that would not fit in the memory available: its
    dense per-direction operators, the refined net and (``write_json``) its ``aortaiga.nurbs``
    text (:func:`aortaiga._budget.check_refine`).

    Raises:
        ResourceLimitError: naming the net it would create and the most splits per element
            (``--h``) that fit.
    """
    ins, hs, elev = _normalized_options(spline, insert, h, elevate)

    def sizes_for(most: int) -> list[tuple[int, int]]:
        return _sizes(spline, ins, [min(int(n), most) for n in hs], elev)

    check_refine(sizes_for, max(1, max(int(n) for n in hs)), spline.dim, write_json)


def _refine_ops(spline: NURBS, insert, h, elevate, order) -> dict:
    ins, hs, elev = _normalized_options(spline, insert, h, elevate)
    for k in range(spline.pdim):
        if spline.degrees[k] + int(elev[k]) > _MAX_DEGREE:
            raise InputError(
                f"degree elevation to {spline.degrees[k] + int(elev[k])} in direction {'uvw'[k]} is "
                f"beyond the supported maximum degree {_MAX_DEGREE}"
            )
    # Refuse refinements that cannot fit in memory before building any operator.
    check_refinement_memory(spline, ins, hs, elev)
    ops = {}
    for k in range(spline.pdim):
        name = f"direction {'uvw'[k]}"
        u = _concrete_knots(spline, k)
        p, per = spline.degrees[k], spline.periodic[k]
        d = _Direction.from_knots(u, p, per, name)
        x = list(np.atleast_1d(np.asarray(ins[k], dtype=np.float64)).ravel())
        x += list(uniform_split_knots(u, p, int(hs[k]), per))
        t = int(elev[k])
        if not x and t == 0:
            continue
        if t > 0 and not per and not _is_clamped(d):
            # degree elevation is defined on the clamped representation of the same geometry
            ct = _clamp_target(d)
            T0 = _operator(d, ct)
            d_clamped = _Direction.from_knots(ct.knot_vector(), p, False, name)
            target = _make_target(d_clamped, x, t, order, name)
            T = _operator(d_clamped, target) @ T0
        else:
            target = _make_target(d, x, t, order, name)
            T = _operator(d, target)
        ops[k] = (T, target.knot_vector(), target.degree)
    return ops


def insert_knots(spline: NURBS, direction: int | str, knots: Sequence[float]) -> NURBS:
    """Insert a list of knots in one direction at once (P&T A5.4); values may repeat."""
    k = _direction_index(direction, spline.pdim)
    ins = [()] * spline.pdim
    ins[k] = list(knots)
    return refine(spline, insert=ins)


def insert_knot(spline: NURBS, direction: int | str, knot: float, times: int = 1) -> NURBS:
    """Insert one knot ``times`` times in one direction (Boehm; P&T A5.1)."""
    if isinstance(times, bool) or not isinstance(times, (int, np.integer)) or times < 1:
        raise InputError(f"times must be a positive integer, got {times!r}")
    return insert_knots(spline, direction, [float(knot)] * int(times))


def h_refine(spline: NURBS, n: int | Sequence[int]) -> NURBS:
    """Uniform h-refinement: split every element into ``n`` equal parts (per direction if a
    sequence)."""
    return refine(spline, h=n)


def elevate_degree(spline: NURBS, direction: int | str, t: int = 1) -> NURBS:
    """Raise the degree of one direction by ``t`` (P&T A5.9), keeping the continuity at every
    knot. An unclamped open direction is clamped first (same geometry on the domain)."""
    k = _direction_index(direction, spline.pdim)
    elev = [0] * spline.pdim
    elev[k] = int(t)
    return refine(spline, elevate=elev)


def clamp(spline: NURBS, direction: int | str) -> NURBS:
    """Clamp an open, unclamped direction: end knots repeated ``p + 1`` times, same geometry
    on the domain (functions that vanish on the domain are dropped)."""
    k = _direction_index(direction, spline.pdim)
    if spline.periodic[k]:
        raise InputError(f"direction {'uvw'[k]} is periodic; a closed spline has no ends to clamp")
    d = _Direction.from_knots(_concrete_knots(spline, k), spline.degrees[k], False)
    if _is_clamped(d):
        return spline
    ct = _clamp_target(d)
    return _apply(spline, {k: (_operator(d, ct), ct.knot_vector(), d.degree)})
