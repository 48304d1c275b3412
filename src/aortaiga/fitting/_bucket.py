"""Shape buckets: pad run-dependent sizes so one compiled fit serves many inputs.

JAX compiles a jitted fit once per array shape (seconds each on a CPU, see
docs/performance.md). The persistent compilation cache
(:func:`aortaiga.enable_compilation_cache`) only helps when the next input has a shape that was
compiled before, and in a reconstruction the batch size (number of sections) and the number of
points along the vessel change with every scan. Eager (concrete) fits called with
``FitOptions(bucket=True)`` (the reconstruction pipeline does) therefore pad these sizes up to
the next bucket (point and control-point counts to ``8 * {1, 1.5, 2, 3, 4, 6, 8, ...}``, at
most 50% padding; batch sizes to a multiple of 8, since every padded member costs steady-state
time), and mask the padding out exactly: padded batch members are copies of the last one and
are dropped, padded points carry weight 0 and padded unknowns are fixed by identity rows (see
:mod:`aortaiga.fitting.open`). Padding costs steady-state time, so the default is exact shapes;
traced calls (under ``jax.jit``/``grad``) always keep their exact shapes: there the caller's
compilation is the one that matters.

The bucketing rules live here; callers ask for them with ``FitOptions(bucket=True)`` (and
``coarse_batches=True`` for power-of-two batches, which the sections' contour regression
asks for). Ragged section lists (:func:`~aortaiga.fitting.approximate_closed`) pad their point
count to :func:`ragged_length` rather than :func:`bucket_size`: any other padded size moves
the fits' last bits (1e-14 mm: the sums of the normal equations run over the padded axis).
"""

from __future__ import annotations

import jax
import numpy as np

from .._config import device_array

__all__ = ["bucket_size", "batch_bucket", "ragged_length", "pad_batch", "pad_points", "take_batch"]


def bucket_size(n: int, minimum: int = 8) -> int:
    """The smallest bucket ``>= n``: ``minimum`` (even) times 1, 1.5, 2, 3, 4, 6, 8, 12, ..."""
    n, size = int(n), int(minimum)
    while size < n:
        if size * 3 // 2 >= n:
            return size * 3 // 2
        size *= 2
    return size


def batch_bucket(b: int, coarse: bool = False) -> int:
    """Batch sizes: exact up to 8, then the next multiple of 8. Padding a batch costs its
    share of every steady-state call (unlike padding a compile-time size), so the buckets are
    finer than :func:`bucket_size`'s (docs/performance.md has the cost of a coarser rule).
    ``coarse``: the next power of two, at least 8 (``FitOptions(coarse_batches=True)``), for
    batches whose size varies widely between calls."""
    b = int(b)
    if coarse:
        return max(8, 1 << (b - 1).bit_length())
    return b if b <= 8 else 8 * -(-b // 8)


def ragged_length(m: int) -> int:
    """The common point count of a ragged list of closed sections: the longest one's ``m``
    rounded up to a multiple of 8."""
    return int(8 * np.ceil(int(m) / 8))


def pad_batch(x, size: int) -> np.ndarray:
    """Concrete ``x`` ``(b, ...)`` padded on the host to ``(size, ...)`` with copies of its
    last member."""
    x = np.asarray(x)
    if size == x.shape[0]:
        return x
    reps = np.broadcast_to(x[-1:], (size - x.shape[0],) + x.shape[1:])
    return np.concatenate([x, reps], axis=0)


def pad_points(points, parameters, weights, size: int, batch_size: int):
    """Concrete points ``(b, m, dim)`` (and parameters / weights ``(b, m)``, or ``None``)
    padded on the host to ``size`` points - copies of the last point, parameter 1, weight 0 -
    and to ``batch_size`` members (:func:`pad_batch`); returned as device arrays."""
    b, m = points.shape[:2]
    D = np.asarray(points)
    D = np.concatenate([D, np.broadcast_to(D[:, -1:], (b, size - m, D.shape[2]))], axis=1)
    out = [D]
    for x, fill in ((parameters, 1.0), (weights, 0.0)):
        if x is not None:
            x = np.concatenate([np.asarray(x), np.full((b, size - m), fill)], axis=1)
        out.append(x)
    return tuple(None if x is None else device_array(pad_batch(x, batch_size)) for x in out)


def take_batch(tree, b: int):
    """The first ``b`` members of every array leaf, sliced on the host (an eager slice of a
    device array would itself compile once per shape)."""
    return jax.tree_util.tree_map(lambda x: device_array(np.asarray(x)[:b]), tree)
