"""Knot vectors: construction and validation.

Conventions (used everywhere in aortaiga and in the ``aortaiga.nurbs`` file format):

* A knot vector ``U`` of degree ``p`` for ``n`` control points has length ``n + p + 1``.
* The parametric domain is ``[U[p], U[n]]``.
* **Open (clamped)**: end knots repeated ``p + 1`` times; the curve interpolates its end
  control points.
* **Periodic (unclamped)**: the control net's last ``p`` entries repeat its first ``p`` and the
  knot spacing is periodic with period ``T = U[n] - U[p]``:
  ``U[i + n - p] - U[i] == T`` for every valid ``i``. Any standard Cox-de Boor evaluator on the
  domain then reproduces a closed curve that is ``C^{p-k}`` across the seam, where ``k`` is the
  multiplicity of the seam knot. ``n - p`` is the number of distinct (unique) control points.

Validation runs on the host (NumPy) because knot vectors are small and their structure decides
array shapes; evaluation code takes them as JAX arrays so that gradients with respect to knot
values (inside a span) work.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from jaxtyping import ArrayLike, Float

from .._spline_checks import as_knot_array as _as_1d
from ..errors import KnotVectorError
from .._spline_checks import knot_multiplicities, validate_knot_vector

__all__ = [
    "validate_knot_vector",
    "open_uniform_knot_vector",
    "open_knot_vector",
    "periodic_knot_vector",
    "uniform_periodic_knot_vector",
    "unique_knots",
    "knot_multiplicities",
    "domain",
    "n_control_points",
]

def n_control_points(knots: Float[ArrayLike, " knots"], degree: int) -> int:
    """Number of control points ``len(knots) - degree - 1`` that go with a knot vector."""
    return int(np.asarray(knots).shape[0]) - int(degree) - 1


def domain(knots: Float[ArrayLike, " knots"], degree: int) -> tuple[float, float]:
    """The parametric domain ``(U[p], U[n])`` of a knot vector."""
    u = np.asarray(knots, dtype=np.float64)
    n = n_control_points(u, degree)
    return float(u[degree]), float(u[n])


def unique_knots(knots: Float[ArrayLike, " knots"], tol: float = 0.0) -> Float[np.ndarray, " distinct"]:
    """Distinct knot values in increasing order (values closer than ``tol`` are merged)."""
    u = _as_1d(knots)
    if u.size == 0:
        return u
    keep = np.concatenate([[True], np.diff(u) > tol])
    return u[keep]


def open_knot_vector(
    interior: Sequence[float] | Float[np.ndarray, " interior"],
    degree: int,
    lo: float = 0.0,
    hi: float = 1.0,
) -> Float[np.ndarray, " knots"]:
    """Clamped knot vector ``[lo]*(p+1) + interior + [hi]*(p+1)``.

    ``interior`` must lie strictly inside ``(lo, hi)``, be non-decreasing and have
    multiplicities ``<= p``.
    """
    inner = _as_1d(list(interior), "interior knots") if len(interior) else np.zeros(0)
    p = int(degree)
    u = np.concatenate([np.full(p + 1, float(lo)), inner, np.full(p + 1, float(hi))])
    if inner.size and (inner[0] <= lo or inner[-1] >= hi):
        raise KnotVectorError(f"interior knots must lie strictly inside ({lo}, {hi})")
    return validate_knot_vector(u, p)


def open_uniform_knot_vector(
    n_control: int,
    degree: int,
    lo: float = 0.0,
    hi: float = 1.0,
) -> Float[np.ndarray, " knots"]:
    """Clamped uniform knot vector for ``n_control`` control points (``n_control > degree``)."""
    p = int(degree)
    n = int(n_control)
    if n < p + 1:
        raise KnotVectorError(f"{n} control points are too few for degree {p}: need at least {p + 1}")
    n_inner = n - p - 1
    inner = np.linspace(lo, hi, n_inner + 2)[1:-1]
    return open_knot_vector(inner, p, lo, hi)


def periodic_knot_vector(
    breakpoints: Sequence[float] | Float[np.ndarray, " m_plus_1"], degree: int
) -> Float[np.ndarray, " knots"]:
    """Unclamped periodic knot vector from the breakpoints of one period.

    Args:
        breakpoints: ``t_0 < t_1 < ... < t_m``, shape ``(m + 1,)``; the closed curve has ``m``
            segments and period ``T = t_m - t_0``. (Repeated interior breakpoints are allowed up
            to multiplicity ``p``.)
        degree: ``p``.

    Returns:
        Knots of length ``m + 2p + 1`` for ``m + p`` control points (``m`` unique, the last
        ``p`` repeating the first ``p``); the domain is ``[t_0, t_m]``. For breakpoints
        ``0, 1, ..., m`` and ``p = 3`` this is the reference's ``t_i = i - 3``, ``i = 0..m+6``.
    """
    t = _as_1d(breakpoints, "breakpoints")
    p = int(degree)
    if t.size < 2:
        raise KnotVectorError("a periodic knot vector needs at least two breakpoints")
    if np.any(np.diff(t) < 0) or t[-1] <= t[0]:
        raise KnotVectorError("breakpoints must be non-decreasing with t_m > t_0")
    period = t[-1] - t[0]
    m = t.size - 1
    # Interior knots of one period are t_1..t_{m-1} and the seam knot t_0 (= t_m).
    base = t[:m]  # t_0 .. t_{m-1}
    # knots index j = -p .. m + p  ->  value base[j mod m] + floor(j / m) * T
    j = np.arange(-p, m + p + 1)
    u = base[np.mod(j, m)] + np.floor_divide(j, m) * period
    return validate_knot_vector(u, p, n_control=m + p, periodic=True)


def uniform_periodic_knot_vector(
    n_segments: int, degree: int, lo: float = 0.0, hi: float | None = None
) -> Float[np.ndarray, " knots"]:

    """Uniform periodic knot vector with ``n_segments`` equal segments on ``[lo, hi]``.

    ``hi`` defaults to ``lo + n_segments`` (unit knot spacing, the reference's convention).
    """
    m = int(n_segments)
    if m < 1:
        raise KnotVectorError(f"need at least one segment, got {m}")
    if hi is None:
        hi = lo + m
    return periodic_knot_vector(np.linspace(lo, hi, m + 1), degree)
