"""The data of a tensor-product B-spline / NURBS and its validation, without evaluation.

:class:`NURBSData` holds what :class:`aortaiga.splines.NURBS` holds (see
:mod:`aortaiga.splines.spline` for the conventions) and checks it; :class:`~aortaiga.splines.NURBS`
adds the evaluation methods. The evaluators (:mod:`~aortaiga.splines.evaluate`,
:mod:`~aortaiga.splines.host`) take any :class:`NURBSData`, so they need not import the
class that calls them.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .._config import device_array, is_traced, require_x64
from ..errors import ShapeError, WeightError
from .._spline_checks import check_periodic_seam, validate_knot_vector

__all__ = ["NURBSData"]

_KINDS = {1: "curve", 2: "surface", 3: "volume"}


class _Structure(NamedTuple):
    """The static structure of a spline, normalized: one entry per parametric direction."""

    knots: tuple
    degrees: tuple[int, ...]
    periodic: tuple[bool, ...]


class _Net(NamedTuple):
    """Control net ``(n_1, ..., n_d, dim)`` and weights ``(n_1, ..., n_d)`` as JAX arrays."""

    control_points: jax.Array
    weights: jax.Array
    rational: bool | None


def _structure(knots, degrees, periodic) -> _Structure:
    """Degrees, periodicity and knot vectors as tuples of one entry per direction."""
    if isinstance(degrees, (int, np.integer)):
        degrees = (int(degrees),)
    degrees = tuple(int(p) for p in degrees)
    d = len(degrees)
    if d not in _KINDS:
        raise ShapeError(f"parametric dimension must be 1, 2 or 3, got {d}")
    if isinstance(periodic, (bool, np.bool_)):
        periodic = (bool(periodic),) * d
    periodic = tuple(bool(x) for x in periodic)
    if len(periodic) != d:
        raise ShapeError(f"periodic has {len(periodic)} entries for {d} directions")
    if not isinstance(knots, (tuple, list)) or (d == 1 and np.ndim(knots[0]) == 0):
        knots = (knots,)
    if len(knots) != d:
        raise ShapeError(f"{len(knots)} knot vectors given for {d} parametric directions")
    return _Structure(tuple(knots), degrees, periodic)


def _net(control_points, weights, rational: bool | None, d: int) -> _Net:
    """The control net and weights on the device, shapes checked; ``rational`` decided if
    ``None`` (from the weights: rational unless all are 1, or traced)."""
    cp = device_array(control_points, dtype=np.float64)
    if cp.ndim != d + 1:
        raise ShapeError(
            f"control_points must have shape (n_1, ..., n_{d}, dim) with {d + 1} axes, "
            f"got shape {tuple(cp.shape)}"
        )
    if weights is None:
        w = device_array(np.ones(cp.shape[:-1]))
        if rational is None:
            rational = False
    else:
        w = device_array(weights, dtype=np.float64)
        if tuple(w.shape) != tuple(cp.shape[:-1]):
            raise ShapeError(
                f"weights must have shape {tuple(cp.shape[:-1])} (the control net without its "
                f"last axis), got {tuple(w.shape)}"
            )
        if rational is None:
            rational = is_traced(w) or not bool(np.all(np.asarray(w) == 1.0))
    return _Net(cp, w, rational)


def _knot_arrays(structure: _Structure, cp: jax.Array) -> tuple[jax.Array, ...]:
    """The knot vectors on the device; concrete ones validated against the net."""
    kv = []
    for k, (u, p, per) in enumerate(zip(structure.knots, structure.degrees, structure.periodic)):
        if not is_traced(u):
            u = validate_knot_vector(
                u, p, n_control=cp.shape[k], periodic=per, name=f"knot vector {k}"
            )
        kv.append(device_array(u, dtype=np.float64))
    return tuple(kv)


def _check_values(cp: jax.Array, w: jax.Array) -> None:
    """Finite control points, finite positive weights (concrete arrays only).

    The checks run in NumPy: a jnp reduction would compile once per shape."""
    if not is_traced(cp) and not bool(np.all(np.isfinite(np.asarray(cp)))):
        raise ShapeError("control_points contain NaN or infinite values")
    if not is_traced(w):
        wn = np.asarray(w)
        if not (np.all(np.isfinite(wn)) and np.all(wn > 0)):
            raise WeightError("weights must be finite and strictly positive")


def _check_seam(cp: jax.Array, w: jax.Array, k: int, p: int) -> None:
    """Periodic direction ``k`` of degree ``p``: the last ``p`` control points and weights
    repeat the first ``p`` (concrete control points only; weights only where concrete)."""
    check_periodic_seam(np.asarray(cp), None if is_traced(w) else np.asarray(w), k, p)


class NURBSData(eqx.Module):
    """Knots, control net, weights and static structure of a NURBS, validated on construction
    (see :class:`aortaiga.splines.NURBS`, which adds evaluation)."""

    knots: tuple[Float[Array, " knots"], ...]
    control_points: Float[Array, "*net dim"]
    weights: Float[Array, " *net"]
    degrees: tuple[int, ...] = eqx.field(static=True)
    periodic: tuple[bool, ...] = eqx.field(static=True)
    rational: bool = eqx.field(static=True)

    def __init__(
        self,
        knots: Sequence[Float[ArrayLike, " knots"]] | Float[ArrayLike, " knots"],
        control_points: Float[ArrayLike, "*net dim"],
        degrees: Sequence[int] | int,
        weights: Float[ArrayLike, " *net"] | None = None,
        periodic: Sequence[bool] | bool = False,
        rational: bool | None = None,
    ):
        require_x64()
        structure = _structure(knots, degrees, periodic)
        net = _net(control_points, weights, rational, len(structure.degrees))
        kv = _knot_arrays(structure, net.control_points)
        _check_values(net.control_points, net.weights)
        for k, (p, per) in enumerate(zip(structure.degrees, structure.periodic)):
            if per and not is_traced(net.control_points) and p > 0:
                _check_seam(net.control_points, net.weights, k, p)
        self.knots = kv
        self.control_points = net.control_points
        self.weights = net.weights
        self.degrees = structure.degrees
        self.periodic = structure.periodic
        self.rational = bool(net.rational)

    # --- structure -------------------------------------------------------------------------
    @property
    def pdim(self) -> int:
        """Parametric dimension d (1, 2 or 3)."""
        return len(self.degrees)

    @property
    def kind(self) -> str:
        """``"curve"``, ``"surface"`` or ``"volume"``."""
        return _KINDS[self.pdim]

    @property
    def dim(self) -> int:
        """Dimension of the embedding space (3 for anatomy)."""
        return int(self.control_points.shape[-1])

    @property
    def shape(self) -> tuple[int, ...]:
        """Control net shape ``(n_1, ..., n_d)``, periodic duplicates included."""
        return tuple(int(s) for s in self.control_points.shape[:-1])

    @property
    def domain(self) -> tuple[tuple[float, float], ...]:
        """Parametric domain ``((U[p], U[n]), ...)`` of each direction (concrete knots only)."""
        out = []
        for u, p, n in zip(self.knots, self.degrees, self.shape):
            uu = np.asarray(u)
            out.append((float(uu[p]), float(uu[n])))
        return tuple(out)

    @property
    def homogeneous(self) -> Float[Array, "*net dim_plus_1"]:
        """Weighted control points ``(w P, w)``, shape ``(n_1, ..., n_d, dim + 1)``."""
        w = self.weights[..., None]
        return jnp.concatenate([self.control_points * w, w], axis=-1)

    @classmethod
    def from_homogeneous(
        cls,
        knots: Sequence[Float[ArrayLike, " knots"]] | Float[ArrayLike, " knots"],
        homogeneous: Float[ArrayLike, "*net dim_plus_1"],
        degrees: Sequence[int] | int,
        periodic: Sequence[bool] | bool = False,
        rational: bool | None = True,
    ) -> NURBSData:

        """Build from weighted control points ``(w P, w)`` of shape ``(..., dim + 1)``."""
        h = jnp.asarray(homogeneous, dtype=jnp.float64)
        w = h[..., -1]
        return cls(knots, h[..., :-1] / w[..., None], degrees, weights=w, periodic=periodic, rational=rational)

    def replace(self, **changes) -> "NURBSData":
        """A copy with some of ``knots, control_points, weights, degrees, periodic, rational``
        replaced (validated again)."""
        args = dict(
            knots=self.knots,
            control_points=self.control_points,
            degrees=self.degrees,
            weights=self.weights,
            periodic=self.periodic,
            rational=self.rational,
        )
        args.update(changes)
        return type(self)(**args)
