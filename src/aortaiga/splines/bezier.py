"""Bézier extraction (Borden, Scott, Evans & Hughes 2011) for open and periodic directions.

On every element (non-empty knot span of the domain) the ``p + 1`` B-splines that do not vanish
there are linear combinations of the Bernstein polynomials of the element,

    N^e_a(u) = sum_b C^e[a, b] B_b(xi),   xi = (u - u_e) / (u_{e+1} - u_e) in [0, 1],

with ``B_b(xi) = binom(p, b) xi^b (1 - xi)^(p - b)``. ``C^e`` is the *extraction operator*. For
clamped (open) knot vectors it is computed with Borden et al.'s Algorithm 1 (repeated knot
insertion); for unclamped and periodic knot vectors (and as an independent check) with
blossoms: the Bernstein coefficients of a polynomial are its blossom values
``b(u_e^{p-b}, u_{e+1}^b)`` (Ramshaw 1989), so ``C^e[a, b]`` is the coefficient of control point
``a`` in that blossom.

Tensor products: element ``e = e_u + E_u (e_v + E_v e_w)`` (u fastest); local index
``a = i + (p+1) j + (p+1)(q+1) k`` (u fastest) with ``C^e = C_w ⊗ C_v ⊗ C_u`` (Kronecker, the
slowest direction first) and Bernstein products ``B_b = B_{b_u}(xi) B_{b_v}(eta) B_{b_w}(zeta)``
in the same order. Global functions are numbered ``A = I + N_u (J + N_v K)`` over the *unique*
functions of each direction: a periodic direction with ``n`` stored control points has
``n - p`` unique functions, stored index ``i`` being function ``i mod (n - p)``, so the wrapped
duplicates are one function. The rational basis is ``R_a = w_a N_a / sum_b w_b N_b`` with the
global weights.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from math import comb

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from .._budget import check_extract
from .._config import is_traced
from ..errors import InputError
from .knots import validate_knot_vector
from .spline import NURBS

__all__ = [
    "BezierExtraction",
    "bezier_extraction",
    "extraction_operators",
    "bernstein",
    "tensor_bernstein",
    "element_basis",
]


# =========================================================================================
# One direction
# =========================================================================================
def _element_spans(u: np.ndarray, p: int) -> np.ndarray:
    """Stored span indices ``mu`` (``p <= mu <= n - 1``, ``u[mu] < u[mu + 1]``) of the elements."""
    n = u.size - p - 1
    mu = np.arange(p, n)
    return mu[u[mu + 1] > u[mu]]


def _borden_algorithm1(u: np.ndarray, p: int) -> np.ndarray:
    """Borden et al. (2011), Algorithm 1, for a clamped knot vector (0-based translation).

    Returns:
        shape ``(E, p + 1, p + 1)``.
    """
    spans = _element_spans(u, p)
    ops = []
    C = np.eye(p + 1)
    alphas = np.zeros(p + 2)
    for e, a in enumerate(spans):  # a: index of the last copy of the element's left knot
        if e == spans.size - 1:
            ops.append(C)
            break
        b = a + 1
        while b + 1 < u.size and u[b + 1] == u[b]:
            b += 1
        mult = b - a  # multiplicity of the element's right knot
        C_next = np.eye(p + 1)
        if mult < p:
            numer = u[b] - u[a]
            for j in range(p, mult, -1):
                alphas[j - mult] = numer / (u[a + j] - u[a])
            r = p - mult
            for j in range(1, r + 1):
                save = r - j + 1
                s = mult + j
                for k in range(p, s - 1, -1):  # 1-based k+1 = p+1 .. s+1
                    alpha = alphas[k + 1 - s]
                    C[:, k] = alpha * C[:, k] + (1.0 - alpha) * C[:, k - 1]
                # overlapping coefficients of the next operator (1-based rows save..save+j)
                C_next[save - 1 : save + j, save - 1] = C[p - j : p + 1, p]
        ops.append(C)
        C = C_next
    return np.stack(ops)


def _blossom_extraction(u: np.ndarray, p: int) -> np.ndarray:
    """Extraction operators from blossoms (valid for any knot vector; see module docstring)."""
    spans = _element_spans(u, p)
    E = spans.size
    ops = np.zeros((E, p + 1, p + 1))
    for b in range(p + 1):
        # Bernstein coefficient b = blossom at (u_e, ..., u_e [p - b times], u_{e+1} [b times])
        args = np.concatenate([np.repeat(u[spans][:, None], p - b, axis=1),
                               np.repeat(u[spans + 1][:, None], b, axis=1)], axis=1)
        C = np.broadcast_to(np.eye(p + 1), (E, p + 1, p + 1)).copy()
        for r in range(1, p + 1):
            x = args[:, r - 1]
            for ell in range(p, r - 1, -1):
                i = spans - p + ell
                ui, uj = u[i], u[i + p + 1 - r]
                alpha = ((x - ui) / (uj - ui))[:, None]
                C[:, ell] = alpha * C[:, ell] + (1.0 - alpha) * C[:, ell - 1]
        ops[:, :, b] = C[:, p]
    return ops


def extraction_operators(
    knots: Float[ArrayLike, " knots"],
    degree: int,
    periodic: bool = False,
    method: str = "auto",
) -> tuple[Float[np.ndarray, "E p_plus_1 p_plus_1"], Int[np.ndarray, "E p_plus_1"], Float[np.ndarray, "E 2"]]:
    """Bézier extraction of one direction.

    Args:
        knots: stored knot vector, shape ``(n + p + 1,)`` (periodic: aortaiga convention).
        degree: ``p``.
        periodic: whether the direction is closed (wrapped).
        method: ``"borden"`` (Algorithm 1; clamped knot vectors only), ``"blossom"`` (any knot
            vector) or ``"auto"`` (Algorithm 1 when clamped).

    Returns:
        ``(operators, ien, bounds)``: ``operators`` shape ``(E, p+1, p+1)`` with
        ``N^e_a = sum_b operators[e, a, b] B_b``; ``ien`` shape ``(E, p+1)`` the unique global
        function index of local function ``a`` (periodic: wrapped modulo ``n - p``);
        ``bounds`` shape ``(E, 2)`` the element's parameter interval.
    """
    p = int(degree)
    u = validate_knot_vector(knots, p, periodic=periodic)
    n = u.size - p - 1
    clamped = bool(np.all(u[: p + 1] == u[0]) and np.all(u[-(p + 1):] == u[-1]))
    if method not in ("auto", "borden", "blossom"):
        raise InputError(f"method must be 'auto', 'borden' or 'blossom', got {method!r}")
    if method == "borden" and not clamped:
        raise InputError("Borden et al.'s Algorithm 1 needs a clamped knot vector; use method='blossom'")
    use_borden = method == "borden" or (method == "auto" and clamped)
    ops = _borden_algorithm1(u, p) if use_borden else _blossom_extraction(u, p)
    spans = _element_spans(u, p)
    ien = spans[:, None] - p + np.arange(p + 1)[None, :]
    if periodic:
        ien = np.mod(ien, n - p)
    bounds = np.stack([u[spans], u[spans + 1]], axis=1)
    return ops, ien, bounds


# =========================================================================================
# Tensor products
# =========================================================================================
@dataclass(frozen=True)
class BezierExtraction:
    """Bézier extraction of a curve, surface or volume (the content of an ``aortaiga.bezier``
    file).

    Attributes:
        degrees: ``d`` ints.
        periodic: ``d`` bools.
        control_points: global unique control points, shape ``(N, dim)`` (mm, LPS for anatomy),
            numbered ``A = I + N_u (J + N_v K)``.
        weights: shape ``(N,)``.
        ien: shape ``(E, n_loc)``, ``n_loc = prod(p_k + 1)``: global index of local function
            ``a = i + (p+1) j + (p+1)(q+1) k``.
        operators: shape ``(E, n_loc, n_loc)``: ``N^e_a = sum_b operators[e, a, b] B_b``.
        param_bounds: shape ``(E, d, 2)``: ``[[u0, u1], [v0, v1], ...]`` of each element.
        n_functions: unique functions per direction, ``d`` ints (``N = prod``); ``None`` when
            read from a file (the file does not store it).
        n_elements: elements per direction, ``d`` ints (``E = prod``).
    """

    degrees: tuple[int, ...]
    periodic: tuple[bool, ...]
    control_points: Float[np.ndarray | Array, "N dim"]
    weights: Float[np.ndarray | Array, " N"]
    ien: Int[np.ndarray, "E n_loc"]
    operators: Float[np.ndarray, "E n_loc n_loc"]
    param_bounds: Float[np.ndarray, "E d 2"]
    n_functions: tuple[int, ...] | None
    n_elements: tuple[int, ...]

    @property
    def n_local(self) -> int:
        """Functions per element ``prod(p_k + 1)``."""
        return int(np.prod([p + 1 for p in self.degrees]))


def _kron_elements(per_element: list[np.ndarray]) -> np.ndarray:
    """The tensor-product operator of every element at once: ``per_element[k]`` is
    ``(E, p_k + 1, p_k + 1)`` (direction ``k``'s operator of each element); returns
    ``(E, n_loc, n_loc)``, ``C_w ⊗ C_v ⊗ C_u`` (slowest direction first), each entry the same
    single product as ``np.kron``'s."""
    out = per_element[-1]
    for M in reversed(per_element[:-1]):
        E, a, b = out.shape
        out = np.einsum("eij,ekl->eikjl", out, M).reshape(E, a * M.shape[1], b * M.shape[2])
    return out


def element_count(spline: NURBS) -> int:
    """Number of Bézier elements of ``spline`` (non-empty knot spans of the domain, all
    directions), without building any operator."""
    count = 1
    for u, p in zip(spline.knots, spline.degrees):
        if is_traced(u):
            raise InputError("Bézier extraction needs concrete knot vectors")
        count *= int(_element_spans(np.asarray(u, dtype=np.float64), p).size)
    return count


def bezier_extraction(spline: NURBS, method: str = "auto") -> BezierExtraction:
    """Bézier extraction of a :class:`NURBS` (see module docstring for the numbering).

    Control points and weights are NumPy arrays for a concrete spline, and ``jax.numpy`` arrays
    (differentiable with respect to the spline's) when they are traced.

    Raises:
        ResourceLimitError: the operators would not fit in the memory available (checked
            before any is built).
    """
    check_extract(element_count(spline), spline.degrees, "this Bézier extraction", write_json=False)
    d = spline.pdim
    per_dir = []
    for k in range(d):
        u = spline.knots[k]
        if is_traced(u):
            raise InputError("Bézier extraction needs concrete knot vectors")
        per_dir.append(extraction_operators(np.asarray(u), spline.degrees[k], spline.periodic[k], method))
    n_fun = tuple(
        (n - p) if per else n for n, p, per in zip(spline.shape, spline.degrees, spline.periodic)
    )
    n_el = tuple(int(x[0].shape[0]) for x in per_dir)
    # element index u fastest: grid (e_w, e_v, e_u) flattened in C order
    grids = np.meshgrid(*[np.arange(E) for E in reversed(n_el)], indexing="ij")
    el = [g.ravel() for g in reversed(grids)]  # el[k][e] = element index in direction k
    E = int(np.prod(n_el))
    # local index u fastest
    lgrids = np.meshgrid(*[np.arange(p + 1) for p in reversed(spline.degrees)], indexing="ij")
    loc = [g.ravel() for g in reversed(lgrids)]
    ien = np.zeros((E, loc[0].size), dtype=np.int64)
    stride = 1
    for k in range(d):
        ien += per_dir[k][1][el[k]][:, loc[k]] * stride
        stride *= n_fun[k]
    ops = _kron_elements([per_dir[k][0][el[k]] for k in range(d)])
    bounds = np.stack([np.stack([per_dir[k][2][el[k]][:, 0], per_dir[k][2][el[k]][:, 1]], axis=1)
                       for k in range(d)], axis=1)
    traced = is_traced(spline.control_points) or is_traced(spline.weights)
    xp = jnp if traced else np  # NumPy for concrete nets: no XLA compilation per shape
    cp = xp.asarray(spline.control_points)[tuple(slice(0, n) for n in n_fun)]
    w = xp.asarray(spline.weights)[tuple(slice(0, n) for n in n_fun)]
    order = tuple(reversed(range(d)))
    cp = xp.transpose(cp, order + (d,)).reshape(-1, spline.dim)
    w = xp.transpose(w, order).reshape(-1)
    return BezierExtraction(spline.degrees, spline.periodic, cp, w, ien, ops, bounds, n_fun, n_el)


# =========================================================================================
# Bernstein basis
# =========================================================================================
def _xp(*arrays):
    """``jax.numpy`` if any input is traced (so grad/jit/vmap work), else NumPy (no XLA
    compilation for every new shape on the host path)."""
    return jnp if any(is_traced(a) for a in arrays) else np


def bernstein(
    degree: int, xi: Float[ArrayLike, " *batch"], order: int = 0
) -> Float[np.ndarray | Array, "order_plus_1 *batch p_plus_1"]:
    """Bernstein polynomials ``B_{b,p}(xi)`` on ``[0, 1]`` and their derivatives.

    Args:
        degree: ``p`` (static).
        xi: shape ``(...)``.
        order: highest derivative ``k`` (static).

    Returns:
        shape ``(k + 1, ..., p + 1)``: entry ``[r, ..., b]`` is ``d^r B_b / dxi^r``
        (``d/dxi B_{b,p} = p (B_{b-1,p-1} - B_{b,p-1})``). A NumPy array for concrete input,
        a JAX array when ``xi`` is traced.
    """
    xp = _xp(xi)
    p = int(degree)
    xi = xp.asarray(xi, dtype=np.float64)
    out = []
    for r in range(int(order) + 1):
        if r > p:
            out.append(xp.zeros(xi.shape + (p + 1,)))
            continue
        q = p - r
        b = np.arange(q + 1)
        coef = np.asarray([comb(q, i) for i in range(q + 1)], dtype=np.float64)
        x = xi[..., None]
        vals = coef * x**b * (1.0 - x) ** (q - b)  # B_{., p - r}
        # d^r B_{b,p} = p!/(p-r)! (Δ^r B_{., p-r})_b, Δ c_b = c_{b-1} - c_b
        for _ in range(r):
            pad = xp.zeros(vals.shape[:-1] + (1,))
            vals = xp.concatenate([pad, vals], axis=-1) - xp.concatenate([vals, pad], axis=-1)
        scale = float(np.prod(np.arange(p - r + 1, p + 1))) if r else 1.0
        out.append(scale * vals)
    return xp.stack(out)


def tensor_bernstein(
    degrees: Sequence[int], xi: Float[ArrayLike, "M d"]
) -> tuple[Float[np.ndarray | Array, "M n_loc"], Float[np.ndarray | Array, "M n_loc d"]]:
    """Tensor-product Bernstein values and first derivatives on ``[0, 1]^d``.

    Args:
        degrees: ``d`` ints.
        xi: shape ``(M, d)``.

    Returns:
        ``(B, dB)``: shapes ``(M, n_loc)`` and ``(M, n_loc, d)``, local index u fastest
        (NumPy for concrete input, JAX when traced).
    """
    xp = _xp(xi)
    xi = xp.asarray(xi, dtype=np.float64)
    xi = xi.reshape(1, -1) if xi.ndim == 1 else xi
    d = len(degrees)
    per = [bernstein(p, xi[:, k], order=1) for k, p in enumerate(degrees)]  # (2, M, p+1)

    def product(orders):
        out = per[0][orders[0]]
        for k in range(1, d):
            out = (per[k][orders[k]][:, :, None] * out[:, None, :]).reshape(out.shape[0], -1)
        return out

    B = product([0] * d)
    dB = xp.stack([product([1 if j == k else 0 for j in range(d)]) for k in range(d)], axis=-1)
    return B, dB


def element_basis(
    extraction: BezierExtraction,
    element: int,
    params: Float[ArrayLike, "M d"],
    rational: bool = True,
) -> tuple[Float[np.ndarray | Array, "M n_loc"], Float[np.ndarray | Array, "M n_loc d"]]:

    """Basis functions of one element and their parametric gradients, from ``C^e B``.

    Args:
        extraction: from :func:`bezier_extraction`.
        element: element index ``e``.
        params: global parameters inside the element, shape ``(M, d)``.
        rational: return ``R_a = w_a N_a / W`` (default) or the B-splines ``N_a``.

    Returns:
        ``(values, gradients)``: shapes ``(M, n_loc)`` and ``(M, n_loc, d)`` (derivatives with
        respect to the global parameters ``u, v, w``). NumPy for concrete input, JAX when
        ``params`` or the weights are traced.
    """
    xp = _xp(params, extraction.weights)
    bounds = np.asarray(extraction.param_bounds[element])  # (d, 2)
    h = bounds[:, 1] - bounds[:, 0]
    params = xp.asarray(params, dtype=np.float64)
    params = params.reshape(1, -1) if params.ndim == 1 else params
    xi = (params - bounds[:, 0]) / h
    B, dB = tensor_bernstein(extraction.degrees, xi)
    C = np.asarray(extraction.operators[element])
    N = B @ C.T
    dN = xp.einsum("ab,mbk->mak", C, dB) / h
    if not rational:
        return N, dN
    w = xp.asarray(extraction.weights)[np.asarray(extraction.ien[element])]
    W = N @ w
    dW = xp.einsum("mak,a->mk", dN, w)
    R = N * w / W[:, None]
    dR = (dN * w[None, :, None] - R[:, :, None] * dW[:, None, :]) / W[:, None, None]
    return R, dR
