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
:mod:`aortaiga.errors` exceptions (:mod:`aortaiga.splines._nurbs_data`, which holds the data
and its checks; this module adds evaluation).
"""

from __future__ import annotations

from jaxtyping import Array, ArrayLike, Float

from ._nurbs_data import NURBSData
from .evaluate import derivatives as _derivatives
from .evaluate import evaluate as _evaluate

__all__ = ["NURBS", "curve", "surface", "volume"]


class NURBS(NURBSData):
    """Tensor-product B-spline or NURBS curve, surface or volume (see module docstring).

    ``NURBS(knots, control_points, degrees, weights=None, periodic=False, rational=None)``:
    ``knots`` one knot vector per direction (a bare array for a curve); ``control_points``
    ``(n_1, ..., n_d, dim)``; ``degrees`` one int per direction (or one int); ``weights``
    ``(n_1, ..., n_d)`` (``None``: all ones); ``periodic`` one bool per direction (or one
    bool); ``rational`` ``None`` decides from the weights (rational unless all are 1).
    """

    def __call__(self, *params: Float[ArrayLike, " *batch"]) -> Float[Array, "*batch dim"]:
        """Points at parameters; see :func:`aortaiga.splines.evaluate.evaluate`."""
        return _evaluate(self, *params)

    def derivatives(
        self,
        *params: Float[ArrayLike, " *batch"],
        order: int = 1,
    ) -> Float[Array, "*batch_orders dim"]:
        """All partial derivatives up to ``order``; see
        :func:`aortaiga.splines.evaluate.derivatives`."""
        return _derivatives(self, *params, order=order)


def curve(
    knots: Float[ArrayLike, " knots"],
    control_points: Float[ArrayLike, "n dim"],
    degree: int,
    weights: Float[ArrayLike, " n"] | None = None,
    periodic: bool = False,
) -> NURBS:
    """A curve: ``control_points`` shape ``(n, dim)``, ``knots`` shape ``(n + p + 1,)``."""
    return NURBS((knots,), control_points, (degree,), weights=weights, periodic=(periodic,))


def surface(
    knots_u: Float[ArrayLike, " knots_u"],
    knots_v: Float[ArrayLike, " knots_v"],
    control_points: Float[ArrayLike, "n_u n_v dim"],
    degrees: tuple[int, int],
    weights: Float[ArrayLike, "n_u n_v"] | None = None,
    periodic: tuple[bool, bool] = (False, False),
) -> NURBS:
    """A surface: ``control_points`` shape ``(n_u, n_v, dim)``."""
    return NURBS((knots_u, knots_v), control_points, degrees, weights=weights, periodic=periodic)


def volume(
    knots_u: Float[ArrayLike, " knots_u"],
    knots_v: Float[ArrayLike, " knots_v"],
    knots_w: Float[ArrayLike, " knots_w"],
    control_points: Float[ArrayLike, "n_u n_v n_w dim"],
    degrees: tuple[int, int, int],
    weights: Float[ArrayLike, "n_u n_v n_w"] | None = None,
    periodic: tuple[bool, bool, bool] = (False, False, False),
) -> NURBS:

    """A volume: ``control_points`` shape ``(n_u, n_v, n_w, dim)``."""
    return NURBS((knots_u, knots_v, knots_w), control_points, degrees, weights=weights, periodic=periodic)
