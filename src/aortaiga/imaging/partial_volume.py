"""The box point-spread model of partial volume: the fraction of a voxel's box on one side of
a plane (an exact box-spline CDF).

A scanner's voxel averages the object over its box; at a wall that is locally planar, the
fraction inside is the CDF of a sum of three uniform variables. The phantoms draw their partial
volume with it (:mod:`aortaiga.imaging.phantom`, :mod:`aortaiga.imaging.label_phantom`), and the
image fit predicts with it where a trilinearly read edge appears
(:meth:`aortaiga.imaging.image_field.LumenImage.interpolation_bias_mm`).
"""

from __future__ import annotations

import numpy as np

__all__ = ["box_fraction"]


def _pp(z, k):
    return np.maximum(z, 0.0) ** k


def box_fraction(signed_distance, normals, edges) -> np.ndarray:
    """Fraction of voxel boxes on the inner side of a plane (exact box-spline CDF).

    A voxel is the box ``{c + E u : u in [-1/2, 1/2]^3}`` with edge vectors ``E`` (the affine's
    3 x 3 part, columns in mm); the plane has unit normal ``n`` (pointing outward) and lies at
    signed distance ``d`` from ``c`` (``d > 0``: ``c`` outside). The fraction inside is
    ``P(sum_i w_i U_i <= -d)`` with ``w_i = |n . e_i|`` and ``U_i ~ U(-1/2, 1/2)``: the CDF of a
    sum of uniforms, ``(1 / (6 w1 w2 w3)) sum_{eps in {0,1}^3} (-1)^|eps| (x - eps . w)_+^3``
    with ``x = -d + sum(w)/2`` (and its 2- and 1-width limits when widths vanish).

    Args:
        signed_distance: ``(N,)`` mm.
        normals: ``(N, 3)`` unit outward normals.
        edges: ``(3, 3)`` voxel edge vectors as columns (LPS mm).

    Returns:
        ``(N,)`` float64 in [0, 1].
    """
    d = np.asarray(signed_distance, dtype=np.float64)
    w = np.abs(np.asarray(normals, dtype=np.float64) @ np.asarray(edges, dtype=np.float64))
    w = -np.sort(-w, axis=-1)  # descending widths
    total = w.sum(axis=-1)
    x = -d + 0.5 * total
    # Symmetry F(x) = 1 - F(total - x): evaluate on the lower half where the terms are small.
    upper = x > 0.5 * total
    xl = np.where(upper, total - x, x)
    w1, w2, w3 = w[..., 0], w[..., 1], w[..., 2]
    tol = 1e-4 * np.maximum(total, 1e-300)
    has3 = w3 > tol
    has2 = (w2 > tol) & ~has3
    with np.errstate(divide="ignore", invalid="ignore"):
        f3 = (
            _pp(xl, 3) - _pp(xl - w1, 3) - _pp(xl - w2, 3) - _pp(xl - w3, 3)
            + _pp(xl - w1 - w2, 3) + _pp(xl - w1 - w3, 3) + _pp(xl - w2 - w3, 3)
            - _pp(xl - w1 - w2 - w3, 3)
        ) / (6.0 * w1 * w2 * w3)
        f2 = (_pp(xl, 2) - _pp(xl - w1, 2) - _pp(xl - w2, 2) + _pp(xl - w1 - w2, 2)) / (2.0 * w1 * w2)
        f1 = np.clip(xl / w1, 0.0, 1.0)
    f = np.where(has3, f3, np.where(has2, f2, f1))
    f = np.clip(np.nan_to_num(f, nan=0.0), 0.0, 1.0)
    f = np.where(upper, 1.0 - f, f)
    f = np.where(x <= 0.0, 0.0, np.where(x >= total, 1.0, f))
    return f
