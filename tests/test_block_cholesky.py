"""The whitening change of variables of the image fit (aortaiga.fitting._block_cholesky) and
the fit's Gauss-Newton matrix it is made from (aortaiga.fitting.image._normal_matrix)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
import scipy.sparse as sp
from hypothesis import given, settings
from hypothesis import strategies as st

from aortaiga.fitting._block_cholesky import block_cholesky
from aortaiga.fitting.image import _regularisation_matrix


def _banded_spd(n: int, band: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n))
    A[np.abs(np.subtract.outer(np.arange(n), np.arange(n))) > band // 2] = 0.0
    H = A @ A.T + 0.1 * np.eye(n)  # entries within 2 * (band // 2) <= band of the diagonal
    H[np.abs(np.subtract.outer(np.arange(n), np.arange(n))) > band] = 0.0
    return H + n * np.eye(n)  # still SPD after the cut


@settings(max_examples=25, deadline=None)
@given(n=st.integers(3, 60), band=st.integers(1, 12), seed=st.integers(0, 2**31 - 1))
def test_whitening_is_the_inverse_transposed_cholesky_factor(n, band, seed):
    """``a = L^{-T} b`` against scipy's dense Cholesky, ``forward`` its inverse, to round-off,
    for any block size above the band and any order of the variable."""
    H = _banded_spd(n, band, seed)
    rng = np.random.default_rng(seed + 1)
    order = rng.permutation(n)
    W = block_cholesky(sp.csr_matrix(H), band + 1 + int(rng.integers(0, 4)), order)
    L = scipy.linalg.cholesky(H, lower=True)
    b = rng.normal(size=n)
    a = np.asarray(W(jnp.asarray(b)))
    # W acts on the variable whose entry order[r] sits at matrix row r
    expect = np.empty(n)
    expect[order] = scipy.linalg.solve_triangular(L.T, b[order], lower=False)
    assert np.allclose(a, expect, rtol=1e-12, atol=1e-12 * np.abs(expect).max())
    assert np.allclose(np.asarray(W.forward(jnp.asarray(a))), b, rtol=1e-12, atol=1e-12 * np.abs(b).max())
    # a linear map JAX can transpose (the solver's normal equations need W^T)
    ct = rng.normal(size=n)
    (wt,) = jax.linear_transpose(W, jnp.asarray(b))(jnp.asarray(ct))
    assert float(np.dot(ct, a)) == pytest.approx(float(np.dot(np.asarray(wt), b)), rel=1e-12)


def test_block_cholesky_refuses_a_matrix_outside_its_band_or_indefinite():
    H = _banded_spd(10, 3, 0)
    with pytest.raises(ValueError, match="too small"):
        block_cholesky(sp.csr_matrix(H), 2)  # entries lie 2 off the diagonal
    with pytest.raises(ValueError, match="positive definite"):
        block_cholesky(sp.csr_matrix(-H), 4)


def test_regularisation_matrix_is_the_residuals_own_normal_matrix():
    """The bending/anchoring part of the preconditioner is exactly ``J^T J`` of
    :meth:`RefineProblem.residuals`' linear terms (Jacobian by JAX), padded columns identity."""
    from aortaiga.fitting.image import RefineProblem

    n_u, n_v, n_real = 6, 9, 7
    v_mask = (np.arange(n_v) < n_real).astype(np.float64)
    bend, anchor = 0.7, 0.05
    zeros = jnp.zeros
    problem = RefineProblem(
        field=None, start=zeros((n_u, n_v, 3)), directions=zeros((n_u, n_v, 3)), weights=jnp.ones((n_u, n_v)),
        Bu=zeros((1, n_u)), Bv=zeros((1, 4)), Bv_index=jnp.zeros((1, 4), jnp.int32), inset=zeros((1, 1, 3)),
        level=zeros((1, 1)), data_weight=zeros((1, 1)), bend=jnp.asarray(np.sqrt(bend)),
        anchor=jnp.asarray(np.sqrt(anchor)), v_mask=jnp.asarray(v_mask), whiten=None, unit_mm=jnp.asarray(1.0))

    def regularisation(a_flat):
        a = a_flat.reshape(n_v, n_u).T  # column-major, as the matrix's rows
        bending, anchoring = problem.regularisation(a)
        return jnp.concatenate([x.reshape(-1) for x in (*bending, anchoring)])

    J = np.asarray(jax.jacfwd(regularisation)(jnp.zeros(n_u * n_v)))
    expect = J.T @ J + np.kron(np.diag(1.0 - v_mask), np.eye(n_u))
    got = _regularisation_matrix(n_u, v_mask, bend, anchor).toarray()
    assert np.allclose(got, expect, rtol=1e-13, atol=1e-13)

