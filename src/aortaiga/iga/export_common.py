"""What every exporter shares: input checks and the split of a surface into open patches.

Solvers differ in what they accept. MFEM, G+Smo (as written here) and Kratos have no periodic
knot vectors and need clamped ones: an open direction with an unclamped knot vector is clamped
first (the same geometry on the domain), and a closed (periodic) direction is cut into ``m >= 3``
open patches: the seam
parameters are raised to multiplicity ``p`` by exact knot insertion (Boehm; Piegl & Tiller
A5.4, via :mod:`aortaiga.splines.refine`), which makes the surface ``C^0`` there without
changing it, and each piece between two seams becomes a clamped patch. Neighbouring patches
share the control points of their common edge (the surface is ``C^0`` joined). Three patches
is the least that gives a valid patch topology: with one, a patch would meet itself; with two,
two patches would share two edges.

All geometry is whatever the spline holds (mm, LPS for anatomy); arrays are float64 NumPy.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..errors import ExportError
from ..splines.spline import NURBS

__all__ = [
    "OpenPatch",
    "PatchGrid",
    "BezierData",
    "check_surface",
    "split_into_patches",
    "seam_parameters",
    "bezier_data",
    "export_options",
]


def export_options(*names: str):
    """Declare the keyword options a writer of :func:`aortaiga.iga.export.export` takes.

    Applied to the writer (``@export_options("min_segments")``); ``export`` checks the options
    it is given against the declaration and lists the declared ones when one is not there
    (``tests/test_export_formats.py`` keeps each declaration equal to its writer's keywords)."""
    def declare(writer):
        writer.export_options = tuple(names)
        return writer

    return declare


def check_surface(spline, what: str = "this format") -> NURBS:
    """Return ``spline`` if it is a NURBS surface in 3-D space, else raise
    :class:`~aortaiga.errors.ExportError` naming what is wrong."""
    if not isinstance(spline, NURBS):
        raise ExportError(
            f"{what} exports an aortaiga.splines.NURBS surface, got {type(spline).__name__}; "
            "read files with aortaiga.iga.files.read_nurbs first"
        )
    if spline.pdim != 2:
        raise ExportError(f"{what} exports surfaces (2 parametric directions), got a {spline.kind}")
    if spline.dim != 3:
        raise ExportError(
            f"{what} exports surfaces in 3-D space, got control points of dimension {spline.dim}"
        )
    cp = np.asarray(spline.control_points)
    if not np.all(np.isfinite(cp)):
        raise ExportError("control points contain NaN or infinite values; nothing was written")
    return spline


@dataclasses.dataclass(frozen=True)
class OpenPatch:
    """A clamped (open) NURBS surface patch in plain NumPy.

    Attributes:
        knots: ``(U, V)``, float64 arrays of shapes ``(n_u + p + 1,)``, ``(n_v + q + 1,)``,
            clamped (end knots repeated ``degree + 1`` times).
        degrees: ``(p, q)``.
        control_points: ``(n_u, n_v, 3)``; index ``(i, j)`` goes with ``N_i(u) M_j(v)``.
        weights: ``(n_u, n_v)``.
        source_bounds: ``((u0, u1), (v0, v1))``: the parameter box of the input spline this patch
            covers; the patch uses the same parameters (no rescaling), so point ``(u, v)`` of
            the patch is point ``(u, v)`` of the input.
    """

    knots: tuple[np.ndarray, np.ndarray]
    degrees: tuple[int, int]
    control_points: np.ndarray
    weights: np.ndarray
    source_bounds: tuple[tuple[float, float], tuple[float, float]]

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(int(s) for s in self.weights.shape)


@dataclasses.dataclass(frozen=True)
class PatchGrid:
    """A surface cut into an ``(m_u, m_v)`` grid of open patches.

    ``patches[a][b]`` covers the ``a``-th piece in ``u`` and the ``b``-th in ``v``. In a
    periodic direction the last piece ends where the first begins (the grid closes up);
    ``periodic`` says which directions do.
    """

    patches: list[list[OpenPatch]]
    periodic: tuple[bool, bool]

    @property
    def shape(self) -> tuple[int, int]:
        return len(self.patches), len(self.patches[0])

    def flat(self) -> list[OpenPatch]:
        """Patches in the order ``a + m_u * b`` (u fastest), the numbering all exporters use."""
        mu, mv = self.shape
        return [self.patches[a][b] for b in range(mv) for a in range(mu)]


def seam_parameters(knots, degree: int, periodic: bool, min_segments: int) -> np.ndarray:
    """Parameters at which a direction is cut: the domain ends, and for a periodic direction
    ``min_segments - 1`` interior cuts.

    Interior cut ``k`` is, within half a piece of ``u0 + k T / m``: the nearest knot that is
    already ``C^0`` (multiplicity ``p``: nothing to insert, and the seams stay put under
    refinement), else the nearest knot (no new element), else ``u0 + k T / m`` itself (a new
    knot, inserted later; still exact).

    Returns:
        float64 array of cut parameters, increasing, first ``U[p]``, last ``U[n]``.
    """
    U = np.asarray(knots, dtype=np.float64)
    p = int(degree)
    n = U.size - p - 1
    u0, u1 = float(U[p]), float(U[n])
    if not periodic:
        return np.array([u0, u1])
    m = int(min_segments)
    if m < 3:
        raise ExportError(f"a periodic direction needs at least 3 patches, asked for {m}")
    inner = U[(U > u0) & (U < u1)]
    distinct, mult = np.unique(inner, return_counts=True)
    cuts = [u0]
    T = u1 - u0
    for k in range(1, m):
        target = u0 + k * T / m
        window = (distinct > cuts[-1]) & (np.abs(distinct - target) <= 0.5 * T / m)
        # prefer a knot that is already C0 (multiplicity p: no insertion, the seam stays put
        # under refinement), then any knot (fewer insertions), then the target itself
        c = target
        for pool in (window & (mult >= p), window):
            if np.any(pool):
                cand = distinct[pool]
                c = float(cand[np.argmin(np.abs(cand - target))])
                break
        cuts.append(c)
    cuts.append(u1)
    return np.asarray(cuts)


def _extended_knots(U: np.ndarray, p: int, periodic: bool) -> tuple[np.ndarray, int]:
    """The knot sequence ``K(i)`` around the stored one: returns ``(E, shift)`` with
    ``E[j] = K(j - shift)``. For a periodic vector ``K(i + m) = K(i) + T`` (``m = n - p``
    distinct functions, period ``T``) and one period is added on each side; an open vector is
    returned as it is (``shift = 0``)."""
    if not periodic:
        return U, 0
    n = U.size - p - 1
    m = n - p
    T = U[n] - U[p]
    below = U[:m] - T  # K(-m .. -1)
    above = U[U.size - m :] + T  # K(n + p + 1 .. n + p + m)
    return np.concatenate([below, U, above]), m


def _run(E: np.ndarray, j: int, tol: float) -> tuple[int, int]:
    """First and last index of the run of equal knots containing index ``j`` of ``E``."""
    s = e = j
    while s > 0 and abs(E[s - 1] - E[j]) <= tol:
        s -= 1
    while e < E.size - 1 and abs(E[e + 1] - E[j]) <= tol:
        e += 1
    return s, e


def _cut_index(U: np.ndarray, p: int, c: float, where: str, tol: float) -> int:
    """Index ``i`` (into the stored knot vector) of a knot equal to cut value ``c`` inside the
    domain; ``where`` is ``"start"``/``"end"`` for the domain ends, ``"interior"`` otherwise."""
    n = U.size - p - 1
    if where == "start":
        return p
    if where == "end":
        return n
    hits = np.flatnonzero(np.abs(U[p : n + 1] - c) <= tol)
    if hits.size == 0:
        raise ExportError(f"internal error: cut parameter {c} is not a knot after insertion")
    return int(hits[0]) + p


def _tolerance(U: np.ndarray) -> float:
    return 1e-12 * max(1.0, float(np.max(np.abs(U))))


def _insert_to_multiplicity(spline: NURBS, axis: int, cuts: np.ndarray) -> NURBS:
    """Raise the multiplicity of every cut parameter to the degree by exact knot insertion
    (the domain end of a periodic direction is the domain start, so it is skipped)."""
    U = np.asarray(spline.knots[axis], dtype=np.float64)
    p = spline.degrees[axis]
    per = spline.periodic[axis]
    tol = _tolerance(U)
    E, shift = _extended_knots(U, p, per)
    todo: list[float] = []
    for k, c in enumerate(cuts[:-1] if per else cuts):
        c = float(c)
        hits = np.flatnonzero(np.abs(U - c) <= tol)
        if hits.size == 0:
            have = 0
        else:
            where = "start" if k == 0 else "interior"
            j = _cut_index(U, p, c, where, tol) + shift
            s, e = _run(E, j, tol)
            have = e - s + 1
        todo += [c] * max(0, p - have)
    if not todo:
        return spline
    from ..splines.refine import insert_knots

    return insert_knots(spline, axis, np.asarray(todo, dtype=np.float64))


def _open_pieces_1d(U: np.ndarray, p: int, periodic: bool, cuts: np.ndarray):
    """Knot vectors and control-net indices of the pieces of one direction between cuts.

    Every cut must have multiplicity ``>= p`` already. With runs of equal knots ``[s, e]`` in
    the (extended) knot sequence ``K``, a piece from cut ``c0`` to cut ``c1`` uses the functions
    ``N_{a0-1} .. N_{a1-1}`` with ``a0 = e(c0) - p + 1`` and ``a1 = s(c1)`` (``N_{a-1}`` is the
    one function that is 1 at a ``p``-fold knot ``K(a) = .. = K(a+p-1)``), and the clamped knot
    vector ``[c0]*(p+1) + K(a0+p .. a1-1) + [c1]*(p+1)``.

    Returns:
        list of ``(knots, indices)``: ``indices`` into the stored control net (wrapped modulo the
        number of distinct functions in a periodic direction).
    """
    n = U.size - p - 1
    m = n - p if periodic else n
    tol = _tolerance(U)
    E, shift = _extended_knots(U, p, periodic)
    pieces = []
    last = len(cuts) - 2
    for k, (c0, c1) in enumerate(zip(cuts[:-1], cuts[1:])):
        j0 = _cut_index(U, p, float(c0), "start" if k == 0 else "interior", tol) + shift
        j1 = _cut_index(U, p, float(c1), "end" if k == last else "interior", tol) + shift
        _, e0 = _run(E, j0, tol)
        s1, _ = _run(E, j1, tol)
        a0, a1 = e0 - p + 1, s1
        for c, (s, e) in ((c0, _run(E, j0, tol)), (c1, _run(E, j1, tol))):
            if e - s + 1 < p:
                raise ExportError(f"internal error: cut {c} has multiplicity {e - s + 1} < {p}")
        kv = np.concatenate([[c0] * (p + 1), E[a0 + p : a1], [c1] * (p + 1)]).astype(np.float64)
        ind = np.arange(a0 - 1, a1) - shift
        if periodic:
            ind = np.mod(ind, m)
        if kv.size != ind.size + p + 1 or ind.size < p + 1:
            raise ExportError(
                f"internal error while cutting a direction into patches: piece [{c0}, {c1}] has "
                f"{kv.size} knots for {ind.size} control points of degree {p}"
            )
        pieces.append((kv, ind))
    return pieces


def split_into_patches(spline: NURBS, min_segments: int = 3) -> PatchGrid:
    """Cut a surface into open, ``C^0``-joined patches (module docstring).

    Args:
        spline: NURBS surface in 3-D (open or periodic in either direction).
        min_segments: number of patches around a periodic direction (``>= 3``).

    Returns:
        :class:`PatchGrid`; an open direction stays one piece. The geometry is unchanged (exact
        knot insertion), and patch ``(a, b)`` uses the input's parameters.
    """
    from ..splines.refine import clamp

    check_surface(spline)
    cuts = []
    s = spline
    for axis in range(2):
        if not s.periodic[axis]:
            s = clamp(s, axis)  # an unclamped open direction: the same geometry, clamped ends
        c = seam_parameters(s.knots[axis], s.degrees[axis], s.periodic[axis], min_segments)
        cuts.append(c)
        if s.periodic[axis]:
            s = _insert_to_multiplicity(s, axis, c)
    cp = np.asarray(s.control_points, dtype=np.float64)
    w = np.asarray(s.weights, dtype=np.float64)
    pieces = []
    for axis in range(2):
        U = np.asarray(s.knots[axis], dtype=np.float64)
        p = s.degrees[axis]
        pieces.append(_open_pieces_1d(U, p, s.periodic[axis], cuts[axis]))
    grid = []
    for a, (ku, iu) in enumerate(pieces[0]):
        col = []
        for b, (kv, iv) in enumerate(pieces[1]):
            col.append(
                OpenPatch(
                    knots=(ku, kv),
                    degrees=tuple(s.degrees),
                    control_points=cp[np.ix_(iu, iv)].copy(),
                    weights=w[np.ix_(iu, iv)].copy(),
                    source_bounds=((float(ku[0]), float(ku[-1])), (float(kv[0]), float(kv[-1]))),
                )
            )
        grid.append(col)
    return PatchGrid(grid, tuple(bool(x) for x in s.periodic))


@dataclasses.dataclass(frozen=True)
class BezierData:
    """Bézier extraction of a surface in plain NumPy (Borden et al. 2011), as the exporters use it.

    Attributes:
        degrees: ``(p, q)``.
        control_points: unique global control points, ``(N, 3)`` (periodic duplicates merged).
        weights: ``(N,)``.
        ien: ``(E, (p+1)(q+1))`` global function indices of each element, local index
            ``a = i + (p+1) j`` (``u`` fastest).
        operators: ``(E, (p+1)(q+1), (p+1)(q+1))``: ``N^e_a = sum_b C[e, a, b] B_b`` with ``B_b``
            the tensor-product Bernstein polynomials on the element, same ``u``-fastest order.
        param_bounds: ``(E, 2, 2)``: ``[[u0, u1], [v0, v1]]`` of each element.
        element_grid: ``(E, 2)``: element index ``(i_u, i_v)`` in the tensor grid of elements.
        grid_shape: ``(n_elements_u, n_elements_v)``.
        periodic: ``(bool, bool)``.
    """

    degrees: tuple[int, int]
    control_points: np.ndarray
    weights: np.ndarray
    ien: np.ndarray
    operators: np.ndarray
    param_bounds: np.ndarray
    element_grid: np.ndarray
    grid_shape: tuple[int, int]
    periodic: tuple[bool, bool]

    def bezier_points(self) -> tuple[np.ndarray, np.ndarray]:
        """Rational Bézier control points of every element.

        Returns:
            ``(points, weights)``: ``points`` ``(E, (p+1)(q+1), 3)``, ``weights``
            ``(E, (p+1)(q+1))``, local Bernstein index ``b = i + (p+1) j``. From
            ``sum_a P^w_a N^e_a = sum_b (sum_a C[e, a, b] P^w_a) B_b`` in homogeneous
            coordinates ``P^w = (w P, w)``.
        """
        hom = np.concatenate([self.control_points * self.weights[:, None], self.weights[:, None]], 1)
        he = hom[self.ien]  # (E, n_loc, 4)
        hb = np.einsum("eab,eak->ebk", self.operators, he)
        return hb[..., :3] / hb[..., 3:], hb[..., 3]


def bezier_data(spline: NURBS) -> BezierData:
    """Bézier extraction of a surface via :func:`aortaiga.splines.bezier.bezier_extraction`,
    converted to NumPy and checked for the shapes the writers rely on."""
    from ..splines.bezier import bezier_extraction

    check_surface(spline)
    ex = bezier_extraction(spline)
    p, q = spline.degrees
    cp = np.asarray(ex.control_points, dtype=np.float64).reshape(-1, 3)
    w = np.asarray(ex.weights, dtype=np.float64).reshape(-1)
    ien = np.asarray(ex.ien, dtype=np.int64)
    ops = np.asarray(ex.operators, dtype=np.float64)
    bounds = np.asarray(ex.param_bounds, dtype=np.float64)
    n_loc = (p + 1) * (q + 1)
    n_el = ien.shape[0]
    if ien.shape != (n_el, n_loc) or ops.shape != (n_el, n_loc, n_loc):
        raise ExportError(
            f"internal error: Bézier extraction has ien {ien.shape} / operators {ops.shape}, "
            f"expected ({n_el}, {n_loc}) / ({n_el}, {n_loc}, {n_loc})"
        )
    bounds = bounds.reshape(n_el, 2, 2)
    # element grid position from the bounds (elements of a tensor product are a grid)
    ub = np.unique(bounds[:, 0, 0])
    vb = np.unique(bounds[:, 1, 0])
    grid = np.stack(
        [np.searchsorted(ub, bounds[:, 0, 0]), np.searchsorted(vb, bounds[:, 1, 0])], axis=1
    )
    return BezierData(
        degrees=(p, q),
        control_points=cp,
        weights=w,
        ien=ien,
        operators=ops,
        param_bounds=bounds,
        element_grid=grid,
        grid_shape=(int(ub.size), int(vb.size)),
        periodic=tuple(bool(x) for x in spline.periodic),
    )
