"""The checks of a spline's data, in NumPy: knot vectors and the seam of a periodic net.

A leaf module (NumPy and :mod:`aortaiga.errors` only), so that the file reader checks a
document exactly as the spline type does, without importing JAX: one definition serves
:class:`aortaiga.splines.NURBS` (through :mod:`aortaiga.splines.knots`, which hands these on as
its own) and the ``aortaiga.nurbs`` reader (:mod:`aortaiga.iga._document_json`). Conventions
of knot vectors: see :mod:`aortaiga.splines.knots`.
"""

from __future__ import annotations

import numpy as np
from jaxtyping import Float, Int
from numpy.typing import ArrayLike  # (jaxtyping.ArrayLike is JAX's: this leaf imports no JAX)

from .errors import KnotVectorError, ShapeError, WeightError

__all__ = ["as_knot_array", "knot_multiplicities", "validate_knot_vector", "check_periodic_seam"]

_REL_TOL = 1e-12


def as_knot_array(knots, name: str = "knot vector") -> np.ndarray:
    """``knots`` as a one-dimensional float64 array (:class:`KnotVectorError` otherwise)."""
    try:
        arr = np.asarray(knots, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise KnotVectorError(f"{name} is not a sequence of numbers: {exc}") from None
    if arr.ndim != 1:
        raise KnotVectorError(f"{name} must be one-dimensional, got shape {arr.shape}")
    return arr


def knot_multiplicities(
    knots: Float[ArrayLike, " knots"], tol: float = 0.0
) -> tuple[Float[np.ndarray, " distinct"], Int[np.ndarray, " distinct"]]:
    """``(values, multiplicities)`` of the distinct knots."""
    u = as_knot_array(knots)
    if u.size == 0:
        return u, np.zeros(0, dtype=int)
    starts = np.concatenate([[True], np.diff(u) > tol])
    idx = np.flatnonzero(starts)
    mult = np.diff(np.concatenate([idx, [u.size]]))
    return u[idx], mult


def validate_knot_vector(
    knots: Float[ArrayLike, " knots"],
    degree: int,
    n_control: int | None = None,
    periodic: bool = False,
    name: str = "knot vector",
) -> Float[np.ndarray, " knots"]:
    """Check a knot vector and return it as a float64 NumPy array.

    Args:
        knots: shape ``(n + p + 1,)``.
        degree: polynomial degree ``p >= 0``.
        n_control: number of control points ``n`` (for periodic splines this counts the ``p``
            wrapped duplicates). If given, ``len(knots) == n + p + 1`` is enforced.
        periodic: also check that the knot spacing is periodic (see module docstring).

    Raises:
        KnotVectorError: naming what is wrong (not finite, decreasing, a multiplicity too
            high, wrong length, not periodic).
    """
    if isinstance(degree, bool) or not isinstance(degree, (int, np.integer)) or degree < 0:
        raise KnotVectorError(f"degree must be a non-negative integer, got {degree!r}")
    p = int(degree)
    u = as_knot_array(knots, name)
    if u.size < 2 * (p + 1):
        raise KnotVectorError(
            f"{name} of degree {p} needs at least {2 * (p + 1)} knots, got {u.size}"
        )
    if not np.all(np.isfinite(u)):
        raise KnotVectorError(f"{name} contains NaN or infinite values")
    if np.any(np.diff(u) < 0):
        i = int(np.flatnonzero(np.diff(u) < 0)[0])
        raise KnotVectorError(
            f"{name} must be non-decreasing, but knot {i + 1} ({float(u[i + 1])!r}) < knot {i} ({float(u[i])!r})"
        )
    n = u.size - p - 1
    if n_control is not None and n != int(n_control):
        raise KnotVectorError(
            f"{name} has length {u.size}, but {int(n_control)} control points of degree {p} "
            f"need {int(n_control) + p + 1} knots (n + p + 1)"
        )
    if u[n] <= u[p]:
        raise KnotVectorError(f"{name} has an empty domain [U[p], U[n]] = [{u[p]}, {u[n]}]")
    values, mult = knot_multiplicities(u)
    if mult[0] > p + 1 or mult[-1] > p + 1:
        raise KnotVectorError(
            f"{name}: an end knot is repeated more than p + 1 = {p + 1} times"
        )
    lo, hi = u[p], u[n]
    interior = (values > lo) & (values < hi)
    # Degree 0 is piecewise constant: simple interior knots are its (discontinuous) breaks.
    if np.any(mult[interior] > max(p, 1)):
        bad = float(values[interior][mult[interior] > p][0])
        raise KnotVectorError(
            f"{name}: interior knot {bad!r} has multiplicity "
            f"{int(mult[values == bad][0])} > degree {p} (the spline would be discontinuous)"
        )
    if periodic:
        # The seam is an interior knot of the closed curve: multiplicity p + 1 there would
        # make it discontinuous (C^-1) although it is declared closed.
        for seam in (lo, hi):
            m_seam = int(np.sum(np.abs(u - seam) <= 1e-12 * max(1.0, abs(seam))))
            if m_seam > p:
                raise KnotVectorError(
                    f"periodic {name}: the seam knot {float(seam)!r} has multiplicity {m_seam} > "
                    f"degree {p} (the closed curve would be discontinuous there)"
                )
        period = hi - lo
        shift = n - p
        if shift < 1:
            raise KnotVectorError(f"periodic {name} needs more than p control points")
        diffs = u[shift:] - u[: u.size - shift]
        scale = max(abs(period), np.max(np.abs(u)), 1.0)
        if np.max(np.abs(diffs - period)) > 1e-10 * scale:
            raise KnotVectorError(
                f"periodic {name} is not periodic: U[i + {shift}] - U[i] must equal the period "
                f"{float(period)!r} for all i (use periodic_knot_vector to build one)"
            )
    return u


def check_periodic_seam(cp: np.ndarray, w: np.ndarray | None, k: int, p: int) -> None:
    """Periodic direction ``k`` of degree ``p``: the last ``p`` control points (``cp``
    ``(n_1, ..., n_d, dim)``) and weights (``w``, unless ``None``) repeat the first ``p``.

    Raises:
        ShapeError, WeightError: the seam would open.
    """
    head = np.take(cp, np.arange(p), axis=k)
    tail = np.take(cp, np.arange(cp.shape[k] - p, cp.shape[k]), axis=k)
    scale = max(1.0, float(np.max(np.abs(cp))))
    if not np.allclose(head, tail, rtol=0, atol=1e-12 * scale):
        raise ShapeError(
            f"direction {k} is periodic, so its last {p} control points must repeat "
            f"its first {p} (append the first {p} rows of the net at its end)"
        )
    if w is not None:
        w_head = np.take(w, np.arange(p), axis=k)
        w_tail = np.take(w, np.arange(w.shape[k] - p, w.shape[k]), axis=k)
        if not np.allclose(w_head, w_tail, rtol=1e-12, atol=0):
            raise WeightError(
                f"direction {k} is periodic, so its last {p} weights must repeat its "
                f"first {p} (the seam would open otherwise)"
            )
