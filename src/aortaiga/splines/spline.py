"""The tensor-product B-spline / NURBS object shared by every stage.

A :class:`NURBS` of parametric dimension ``d`` (1 = curve, 2 = surface, 3 = volume) holds

* ``knots``: tuple of ``d`` JAX arrays, ``knots[k]`` of shape ``(n_k + p_k + 1,)``;
* ``control_points``: Cartesian control net, shape ``(n_1, ..., n_d, dim)`` (any ``dim >= 1``;
  anatomy is in mm, LPS);
* ``weights``: shape ``(n_1, ..., n_d)``, strictly positive (all ones for a B-spline);
* static ``degrees`` (``d`` ints), ``periodic`` (``d`` bools) and ``rational`` (bool).

Index ``(i, j, ...)`` of the net goes with ``N_i(u) M_j(v) ...``. A periodic direction stores the
wrapped net: its last ``p`` entries repeat its first ``p`` and its knot vector is unclamped and
periodic (see :mod:`aortaiga.splines.knots`), exactly as in the ``aortaiga.nurbs`` file format.

It is an :class:`equinox.Module`, hence a pytree: ``jax.jit``, ``jax.vmap``, ``jax.grad`` and
``jax.jacfwd`` see ``knots``, ``control_points`` and ``weights`` as leaves; degrees, periodicity
and rationality are static. Construction validates concrete (non-traced) inputs and raises
:mod:`aortaiga.errors` exceptions.
"""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._config import device_array, require_x64
from ..errors import ShapeError, WeightError
from .knots import validate_knot_vector

__all__ = ["NURBS", "curve", "surface", "volume"]

_KINDS = {1: "curve", 2: "surface", 3: "volume"}


def _is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


class NURBS(eqx.Module):
    """Tensor-product B-spline or NURBS curve, surface or volume (see module docstring)."""

    knots: tuple[jax.Array, ...]
    control_points: jax.Array
    weights: jax.Array
    degrees: tuple[int, ...] = eqx.field(static=True)
    periodic: tuple[bool, ...] = eqx.field(static=True)
    rational: bool = eqx.field(static=True)

    def __init__(
        self,
        knots: Sequence,
        control_points,
        degrees: Sequence[int] | int,
        weights=None,
        periodic: Sequence[bool] | bool = False,
        rational: bool | None = None,
    ):
        require_x64()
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
                rational = (not _is_concrete(w)) or not bool(np.all(np.asarray(w) == 1.0))
        kv = []
        for k, (u, p, per) in enumerate(zip(knots, degrees, periodic)):
            if _is_concrete(u):
                u = validate_knot_vector(
                    u, p, n_control=cp.shape[k], periodic=per, name=f"knot vector {k}"
                )
            kv.append(device_array(u, dtype=np.float64))
        # Checks on concrete inputs run in NumPy: a jnp reduction would compile once per shape.
        if _is_concrete(cp) and not bool(np.all(np.isfinite(np.asarray(cp)))):
            raise ShapeError("control_points contain NaN or infinite values")
        if _is_concrete(w):
            wn = np.asarray(w)
            if not (np.all(np.isfinite(wn)) and np.all(wn > 0)):
                raise WeightError("weights must be finite and strictly positive")
        for k, (p, per) in enumerate(zip(degrees, periodic)):
            if per and _is_concrete(cp) and p > 0:
                head = np.take(np.asarray(cp), np.arange(p), axis=k)
                tail = np.take(np.asarray(cp), np.arange(cp.shape[k] - p, cp.shape[k]), axis=k)
                scale = max(1.0, float(np.max(np.abs(np.asarray(cp)))))
                if not np.allclose(head, tail, rtol=0, atol=1e-12 * scale):
                    raise ShapeError(
                        f"direction {k} is periodic, so its last {p} control points must repeat "
                        f"its first {p} (append the first {p} rows of the net at its end)"
                    )
                if _is_concrete(w):
                    wn = np.asarray(w)
                    w_head = np.take(wn, np.arange(p), axis=k)
                    w_tail = np.take(wn, np.arange(wn.shape[k] - p, wn.shape[k]), axis=k)
                    if not np.allclose(w_head, w_tail, rtol=1e-12, atol=0):
                        raise WeightError(
                            f"direction {k} is periodic, so its last {p} weights must repeat its "
                            f"first {p} (the seam would open otherwise)"
                        )
        self.knots = tuple(kv)
        self.control_points = cp
        self.weights = w
        self.degrees = degrees
        self.periodic = periodic
        self.rational = bool(rational)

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
    def homogeneous(self) -> jax.Array:
        """Weighted control points ``(w P, w)``, shape ``(n_1, ..., n_d, dim + 1)``."""
        w = self.weights[..., None]
        return jnp.concatenate([self.control_points * w, w], axis=-1)

    @classmethod
    def from_homogeneous(cls, knots, homogeneous, degrees, periodic=False, rational=True) -> "NURBS":
        """Build from weighted control points ``(w P, w)`` of shape ``(..., dim + 1)``."""
        h = jnp.asarray(homogeneous, dtype=jnp.float64)
        w = h[..., -1]
        return cls(knots, h[..., :-1] / w[..., None], degrees, weights=w, periodic=periodic, rational=rational)

    def replace(self, **changes) -> "NURBS":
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
        return NURBS(**args)

    # --- evaluation (implemented in aortaiga.splines.evaluate) ------------------------------
    def __call__(self, *params):
        """Points at parameters; see :func:`aortaiga.splines.evaluate.evaluate`."""
        from .evaluate import evaluate

        return evaluate(self, *params)

    def derivatives(self, *params, order: int = 1):
        """All partial derivatives up to ``order``; see
        :func:`aortaiga.splines.evaluate.derivatives`."""
        from .evaluate import derivatives

        return derivatives(self, *params, order=order)


def curve(knots, control_points, degree: int, weights=None, periodic: bool = False) -> NURBS:
    """A curve: ``control_points`` shape ``(n, dim)``, ``knots`` shape ``(n + p + 1,)``."""
    return NURBS((knots,), control_points, (degree,), weights=weights, periodic=(periodic,))


def surface(knots_u, knots_v, control_points, degrees: tuple[int, int], weights=None,
            periodic: tuple[bool, bool] = (False, False)) -> NURBS:
    """A surface: ``control_points`` shape ``(n_u, n_v, dim)``."""
    return NURBS((knots_u, knots_v), control_points, degrees, weights=weights, periodic=periodic)


def volume(knots_u, knots_v, knots_w, control_points, degrees: tuple[int, int, int], weights=None,
           periodic: tuple[bool, bool, bool] = (False, False, False)) -> NURBS:
    """A volume: ``control_points`` shape ``(n_u, n_v, n_w, dim)``."""
    return NURBS((knots_u, knots_v, knots_w), control_points, degrees, weights=weights, periodic=periodic)
