"""A change of variables that whitens a tensor-product spline fit's normal equations.

The least-squares fits of a control net ``(n_u, n_v)`` (periodic in ``u``, open in ``v``, degree
``p_v`` along ``v``) couple a control point only to those within ``p_v`` columns of it: in the
column-major order ``k = j n_u + i`` their Gauss-Newton matrix ``H`` is banded, and grouping
``p_v + 1`` columns into one block of ``m = (p_v + 1) n_u`` unknowns makes it block
tridiagonal (the periodic wrap in ``u`` stays inside a block). Its Cholesky factor ``L`` is then
block lower bidiagonal (Golub & Van Loan, *Matrix Computations*, 4th ed., section 4.5.3):

    L_00 L_00^T = H_00,    L_{k+1,k} = H_{k+1,k} L_kk^{-T},
    L_{k+1,k+1} L_{k+1,k+1}^T = H_{k+1,k+1} - L_{k+1,k} L_{k+1,k}^T.

:func:`block_cholesky` factors ``H`` on the host (dense ``m x m`` blocks, ``O(K m^3)`` for ``K``
blocks); :class:`WhiteningMap` applies ``a = L^{-T} b`` (and ``b = L^T a``) in JAX as a
``lax.scan`` over the blocks, linear and so transposable, jittable and differentiable. Solving
for ``b`` instead of ``a``, an iterative solver sees ``L^{-1} H L^{-T} = I`` at the matrix the
factor was made from, and close to it nearby: the conjugate-gradient steps of a
Gauss-Newton solve drop from hundreds to a few where the fit's own conditioning (weights
that vary from sample to sample, stiff regularisation, unknowns held only weakly) is what made
them many.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg
import scipy.sparse as sp

__all__ = ["WhiteningMap", "block_cholesky"]


class WhiteningMap(eqx.Module):
    """``a = L^{-T} b`` for the block-bidiagonal Cholesky factor ``L`` of an ``N x N`` matrix.

    Shapes: ``K`` blocks of ``m`` unknowns (``K m >= N``; the unknowns past ``N`` are padding,
    held at 0). ``b`` and ``a`` are arrays of any shape with ``N`` entries, in the order the
    matrix was given (:func:`block_cholesky`'s ``order``).
    """

    inv_diag_t: jax.Array  # (K, m, m): L_kk^{-T}
    coupling_t: jax.Array  # (K, m, m): L_{k+1,k}^T (the last is zero)
    diag_t: jax.Array      # (K, m, m): L_kk^T
    order: jax.Array       # (N,) int: entry of the flattened variable at each matrix row
    rows: jax.Array        # (N,) int: matrix row of each entry of the flattened variable

    # gathers both ways (a scatter has no linear transpose in JAX)
    def _blocks(self, x):
        n_blocks, m = self.inv_diag_t.shape[:2]
        flat = jnp.pad(x.reshape(-1)[self.order], (0, n_blocks * m - self.order.size))
        return flat.reshape(n_blocks, m)

    def _unblocks(self, blocks, like):
        return blocks.reshape(-1)[self.rows].reshape(like.shape)

    def __call__(self, b):
        """``a = L^{-T} b``: back substitution over the blocks, last to first."""
        def back(a_next, k_blocks):
            inv_t, up_t, b_k = k_blocks
            a_k = inv_t @ (b_k - up_t @ a_next)
            return a_k, a_k

        bb = self._blocks(b)
        _, a = jax.lax.scan(back, jnp.zeros_like(bb[0]), (self.inv_diag_t, self.coupling_t, bb), reverse=True)
        return self._unblocks(a, b)

    def forward(self, a):
        """``b = L^T a`` (the inverse of :meth:`__call__`)."""
        aa = self._blocks(a)
        shifted = jnp.concatenate([aa[1:], jnp.zeros_like(aa[:1])], axis=0)
        bb = jnp.einsum("kij,kj->ki", self.diag_t, aa) + jnp.einsum("kij,kj->ki", self.coupling_t, shifted)
        return self._unblocks(bb, a)


def block_cholesky(H: sp.spmatrix, block: int, order: np.ndarray | None = None) -> WhiteningMap:
    """Factor the symmetric positive definite ``H`` ``(N, N)`` whose entries lie within
    ``block - 1`` of the diagonal (so that blocks of ``block`` rows are tridiagonal).

    Args:
        H: the matrix (scipy sparse or dense), in the order of its rows.
        block: ``m``, the block size; ``H[r, c] = 0`` wherever ``|r - c| >= m``.
        order: ``(N,)`` the flattened variable's entry at each row of ``H`` (default: the
            identity).

    Returns:
        :class:`WhiteningMap` (JAX arrays, float64).

    Raises:
        ValueError: ``H`` has entries outside the band, or is not positive definite.
    """
    H = sp.csr_matrix(H)
    n = H.shape[0]
    coo = H.tocoo()
    if coo.nnz and np.max(np.abs(coo.row - coo.col)) >= block:
        raise ValueError(f"the matrix has entries {np.max(np.abs(coo.row - coo.col))} off the diagonal; block {block} is too small")
    n_blocks = -(-n // block)
    padded = sp.block_diag([H, sp.identity(n_blocks * block - n)], format="csr")

    def dense(r, c):
        return padded[r * block:(r + 1) * block, c * block:(c + 1) * block].toarray()

    inv_t = np.zeros((n_blocks, block, block))
    up_t = np.zeros_like(inv_t)
    diag_t = np.zeros_like(inv_t)
    below = None  # L_{k,k-1}
    for k in range(n_blocks):
        Hkk = dense(k, k) - (below @ below.T if below is not None else 0.0)
        try:
            L = scipy.linalg.cholesky(Hkk, lower=True)
        except np.linalg.LinAlgError as exc:
            raise ValueError(f"the matrix is not positive definite (block {k} of {n_blocks})") from exc
        diag_t[k] = L.T
        inv_t[k] = scipy.linalg.solve_triangular(L, np.eye(block), lower=True).T
        if k + 1 < n_blocks:
            # L_{k+1,k} = H_{k+1,k} L_kk^{-T}
            below = scipy.linalg.solve_triangular(L, dense(k + 1, k).T, lower=True).T
            up_t[k] = below.T
    order = np.arange(n) if order is None else np.asarray(order)
    return WhiteningMap(jnp.asarray(inv_t), jnp.asarray(up_t), jnp.asarray(diag_t), jnp.asarray(order.astype(np.int32)),
                        jnp.asarray(np.argsort(order).astype(np.int32)))
