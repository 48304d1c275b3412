"""The vessel wall as a solid: a trivariate NURBS between the lumen surface and its offset.

:func:`solid_wall` builds one patch, periodic around (``u``), open along (``v``) and open
through the wall (``w``, from the lumen at ``w = 0`` to the outer surface at ``w = 1``):

* the inner face *is* the lumen surface: its knots, control points and weights;
* the outer face is the offset ``S + t n`` (``n`` the outward unit normal) fitted by least
  squares in the lumen surface's own spline space (same knots, degrees and weights), to samples
  at ``samples_per_span`` points per knot span in each direction. An exact offset of a NURBS is
  not a NURBS; the fit's error is measured (:func:`thickness_along_normal`) and reported;
* the layers between are the linear blend at the Greville abscissae of the through-thickness
  knots, so the thickness direction is parametrized uniformly.

The thickness ``t`` is a constant (mm) or a fraction of the local diameter (``t(v) = f D(v)``
with ``D`` twice the mean distance of the section ring from its centroid). Default 2.0 mm:
the thoracic aortic wall measures about 1.5-2.5 mm in adults on MRI and CT (e.g. Li et al.,
"Using MRI to assess aortic wall thickness in the Multi-Ethnic Study of Atherosclerosis",
AJR 182:593-597, 2004).

**Self-intersection.** Offsetting by ``t`` folds the surface where ``1 - t k > 0`` fails for a
principal curvature ``k`` (positive where the surface bends toward the outward normal: along the
inner side of the arch, with ``1/k`` the distance to the arch's centre of curvature). The
factor ``min (1 - t k)`` over a dense sample is reported with its place; where it falls below
``min_offset_factor`` :func:`solid_wall` raises :class:`~aortaiga.errors.GeometryError` naming
the point (LPS, mm) and ``v``. Contact between distant parts of the vessel (two limbs of a tight
arch closer than ``2 t``) is not checked.

Units: mm, DICOM LPS, as the surface.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..errors import GeometryError, InputError
from ..splines.host import derivatives_host, design_matrix_host
from ..splines.knots import open_uniform_knot_vector
from ..splines.spline import NURBS
from .solid import greville

__all__ = ["WallOptions", "WallResult", "solid_wall", "outward_normals", "thickness_along_normal",
           "offset_factor"]

#: thoracic aortic wall thickness in adults, mm (module docstring)
DEFAULT_THICKNESS_MM = 2.0


@dataclasses.dataclass(frozen=True)
class WallOptions:
    """Wall thickness and discretization.

    Attributes:
        thickness_mm: constant thickness (mm), used when ``diameter_fraction`` is ``None``.
        diameter_fraction: thickness as this fraction of the local diameter instead (e.g. 0.07).
        through_elements: elements through the thickness (>= 1).
        through_degree: degree through the thickness (>= 1).
        samples_per_span: offset samples per knot span and direction for the fit (>= 2).
        min_offset_factor: smallest ``1 - t k`` accepted (module docstring); in (0, 1).
        tolerance: largest relative thickness error accepted at the check points (two per span
            and direction, between the fit's samples); spans where it is exceeded are halved by
            knot insertion into the surface (exact) and the offset is fitted again.
        max_refinements: how many times that may happen.
    """

    thickness_mm: float = DEFAULT_THICKNESS_MM
    diameter_fraction: float | None = None
    through_elements: int = 1
    through_degree: int = 2
    samples_per_span: int = 4
    min_offset_factor: float = 0.2
    tolerance: float = 0.004
    max_refinements: int = 4

    def __post_init__(self):
        if not (np.isfinite(self.thickness_mm) and self.thickness_mm > 0):
            raise InputError(f"thickness_mm must be a positive number, got {self.thickness_mm!r}")
        f = self.diameter_fraction
        if f is not None and not (np.isfinite(f) and 0 < f < 0.5):
            raise InputError(f"diameter_fraction must lie in (0, 0.5), got {f!r}")
        if int(self.through_elements) < 1 or int(self.through_degree) < 1:
            raise InputError("through_elements and through_degree must be >= 1")
        if int(self.samples_per_span) < 2:
            raise InputError(f"samples_per_span must be >= 2, got {self.samples_per_span!r}")
        if not 0 < self.min_offset_factor < 1:
            raise InputError(f"min_offset_factor must lie in (0, 1), got {self.min_offset_factor!r}")


@dataclasses.dataclass(frozen=True)
class WallResult:
    """The wall solid and what was measured while building it.

    Attributes:
        volume: the wall, a NURBS volume ``(n_u, n_v, n_w)``, periodic in ``u``.
        offset_factor: ``min (1 - t k)`` over the sample (1 = flat; <= 0 folds).
        offset_factor_point: ``(3,)`` LPS point (mm) of that minimum, and
        offset_factor_v: its ``v`` parameter.
        thickness_mm: ``(min, median, max)`` of the thickness asked for over the sample (mm).
        thickness_error: largest relative error of the thickness along the normal at the check
            points (away from the ends).
        refinements: how many times spans were halved to reach ``tolerance``.
        inserted_knots: ``(in u, in v)``: how many knots were inserted into the lumen surface's
            space (the inner face is the same surface, with these extra knots).
        inner_surface: that refined lumen surface (the wall's ``w = 0`` face as a surface):
            ``solid_lumen(result.inner_surface)`` gives a lumen solid whose wall faces refine the
            wall's inner face (every knot of it, plus the quarter cuts): nested spaces on the
            same surface, for fluid-structure interaction.
    """

    volume: NURBS
    offset_factor: float
    offset_factor_point: tuple[float, float, float]
    offset_factor_v: float
    thickness_mm: tuple[float, float, float]
    thickness_error: float
    refinements: int
    inserted_knots: tuple[int, int]
    inner_surface: NURBS


def _check_tube(surface: NURBS):
    if not isinstance(surface, NURBS) or surface.pdim != 2 or surface.dim != 3:
        raise InputError("solid_wall needs a NURBS surface in 3-D")
    if not surface.periodic[0] or surface.periodic[1]:
        raise InputError("solid_wall needs a tube: periodic around (u), open along the vessel (v), "
                         f"got periodic = {surface.periodic}")


def outward_normals(surface: NURBS, u, v) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(points, unit outward normals, D)`` of a tube at parameters ``u, v`` (any equal
    shapes); ``D`` is :func:`~aortaiga.splines.host.derivatives_host`'s order-2 array.
    "Outward" is away from the section's centroid (the ring of samples at the same ``v``)."""
    D = derivatives_host(surface, u, v, order=2)
    x, n = D[..., 0, 0, :], np.cross(D[..., 1, 0, :], D[..., 0, 1, :])
    n = n / np.linalg.norm(n, axis=-1, keepdims=True)
    (u0, u1), _ = surface.domain
    uu = np.linspace(u0, u1, 24, endpoint=False)
    vv = np.linspace(*surface.domain[1], 7)[1:-1]
    ring = derivatives_host(surface, *np.meshgrid(uu, vv, indexing="ij"), order=1)
    centre = ring[..., 0, 0, :].mean(axis=0, keepdims=True)
    rn = np.cross(ring[..., 1, 0, :], ring[..., 0, 1, :])
    sense = np.sign(np.sum(rn * (ring[..., 0, 0, :] - centre)))
    return x, sense * n, D


def _sample_grid(surface: NURBS, per_span: int) -> tuple[np.ndarray, np.ndarray]:
    """Parameters ``per_span`` per knot span (interior of each span), each direction."""
    out = []
    for U, p in zip(surface.knots, surface.degrees):
        U = np.asarray(U)
        br = np.unique(U[p:U.size - p])
        s = (np.arange(per_span) + 0.5) / per_span
        out.append((br[:-1, None] + (br[1:] - br[:-1])[:, None] * s).ravel())
    # the open direction's ends too: the offset must close on the inlet and outlet rings
    (v0, v1) = surface.domain[1]
    return out[0], np.concatenate([[v0], out[1], [v1]])


def _thickness(surface: NURBS, v: np.ndarray, options: WallOptions) -> np.ndarray:
    """Thickness (mm) at parameters ``v``: constant, or ``f D(v)``."""
    if options.diameter_fraction is None:
        return np.full(v.shape, float(options.thickness_mm))
    (u0, u1), _ = surface.domain
    uu = np.linspace(u0, u1, 48, endpoint=False)
    vs = np.unique(v)
    pts = derivatives_host(surface, *np.meshgrid(uu, vs, indexing="ij"), order=0)[..., 0, 0, :]
    diam = 2.0 * np.linalg.norm(pts - pts.mean(axis=0, keepdims=True), axis=-1).mean(axis=0)
    return options.diameter_fraction * np.interp(v, vs, diam)


def offset_factor(D: np.ndarray, n: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``min_i (1 - t k_i)`` with ``k_i`` the principal curvatures (module docstring) from the
    order-2 derivative array ``D`` (``(..., 3, 3, 3)``) and unit outward normals ``n``."""
    Su, Sv = D[..., 1, 0, :], D[..., 0, 1, :]
    E, F, G = (np.sum(a * b, -1) for a, b in ((Su, Su), (Su, Sv), (Sv, Sv)))
    L, M, N = (np.sum(D[..., a, b, :] * n, -1) for a, b in ((2, 0), (1, 1), (0, 2)))
    # shape operator I^-1 II; k > 0 where the surface bends toward n
    det = E * G - F * F
    a11, a12 = (G * L - F * M) / det, (G * M - F * N) / det
    a21, a22 = (E * M - F * L) / det, (E * N - F * M) / det
    tr, dt = a11 + a22, a11 * a22 - a12 * a21
    k_max = 0.5 * tr + np.sqrt(np.maximum(0.25 * tr * tr - dt, 0.0))
    return 1.0 - t * k_max


def _fit_offset(surface: NURBS, us, vs, target) -> np.ndarray:
    """Control net of the surface's spline space (its weights kept) closest in least squares
    to ``target`` ``(len(us), len(vs), 3)``: separable, in homogeneous form."""
    (U, V), (p, q) = surface.knots, surface.degrees
    Bu = design_matrix_host(U, p, us, periodic=True)
    Bv = design_matrix_host(V, q, vs)
    nu, nv = Bu.shape[1], Bv.shape[1]
    w = np.asarray(surface.weights)[:nu, :nv]
    W = Bu @ w @ Bv.T  # the surface's weight function at the samples
    H = np.concatenate([target * W[..., None], W[..., None]], axis=-1)
    pu, pv = np.linalg.pinv(Bu), np.linalg.pinv(Bv)
    Hc = np.einsum("jb,ibk->ijk", pv, np.einsum("ia,abk->ibk", pu, H, optimize=True), optimize=True)
    # the weights are the surface's: divide by them, not by the fitted w (equal to round-off)
    cp = Hc[..., :3] / w[..., None]
    return np.concatenate([cp, cp[:p]], axis=0)


def _check_folding(surface: NURBS, options: WallOptions):
    """``(factor, point, v, t)`` of the offset-fold test; raises where it fails."""
    us, vs = _sample_grid(surface, int(options.samples_per_span))
    UU, VV = np.meshgrid(us, vs, indexing="ij")
    x, n, D = outward_normals(surface, UU, VV)
    t = _thickness(surface, VV, options)
    factor = offset_factor(D, n, t)
    k = np.unravel_index(int(np.argmin(factor)), factor.shape)
    where = tuple(float(c) for c in x[k])
    if factor[k] < options.min_offset_factor:
        radius = float(t[k]) / max(1e-12, 1 - float(factor[k]))
        hint = ("the surface nearly creases there (sections nearly crossing upstream); a thinner "
                "wall does not help" if radius < 0.1 * float(t[k]) else
                f"use a wall thinner than {(1 - options.min_offset_factor) * radius:.2f} mm")
        raise GeometryError(
            f"a wall {float(t[k]):.2f} mm thick would fold at LPS ({where[0]:.1f}, {where[1]:.1f}, "
            f"{where[2]:.1f}) mm (v = {float(VV[k]):.3f}): the surface curves with a radius of "
            f"{radius:.2f} mm there; {hint}")
    return float(factor[k]), where, float(VV[k]), t


def _wall_volume(surface: NURBS, options: WallOptions) -> NURBS:
    """The wall in the surface's own space: fitted outer face, linear layers between."""
    us, vs = _sample_grid(surface, int(options.samples_per_span))
    UU, VV = np.meshgrid(us, vs, indexing="ij")
    x, n, _ = outward_normals(surface, UU, VV)
    outer = _fit_offset(surface, us, vs, x + _thickness(surface, VV, options)[..., None] * n)
    inner = np.asarray(surface.control_points)
    pw, ne = int(options.through_degree), int(options.through_elements)
    W = open_uniform_knot_vector(ne + pw, pw)
    g = greville(W, pw)
    cp = inner[..., None, :] * (1 - g)[:, None] + outer[..., None, :] * g[:, None]  # (n_u, n_v, n_w, 3)
    cp[..., 0, :] = inner  # the lumen surface itself, bit for bit
    w = np.repeat(np.asarray(surface.weights)[..., None], g.size, axis=-1)
    return NURBS((*surface.knots, W), cp, (*surface.degrees, pw), weights=w,
                 periodic=(True, False, False), rational=surface.rational)


def _thickness_errors(wall: NURBS, surface: NURBS, options: WallOptions):
    """Relative thickness errors at two check points per span and direction (not within 2 % of
    the length from either end), with the spans they lie in: ``(errors, span_u, span_v, spans_u, spans_v)``."""
    grids, spans, breaks = [], [], []
    for U, p in zip(surface.knots, surface.degrees):
        U = np.asarray(U)
        br = np.unique(U[p:U.size - p])
        s = np.array([0.25, 0.75])
        grids.append((br[:-1, None] + (br[1:] - br[:-1])[:, None] * s).ravel())
        spans.append(np.repeat(np.arange(br.size - 1), 2))
        breaks.append(br)
    # not at the ends (the last 2 % of the length at each): a normal there leaves past the rim
    (v0, v1) = surface.domain[1]
    keep = np.abs(grids[1] - 0.5 * (v0 + v1)) <= 0.48 * (v1 - v0)
    UU, VV = np.meshgrid(grids[0], grids[1][keep], indexing="ij")
    SU, SV = np.meshgrid(spans[0], spans[1][keep], indexing="ij")
    th = thickness_along_normal(wall, UU.ravel(), VV.ravel())
    want = _thickness(surface, VV.ravel(), options)
    return np.abs(th / want - 1), SU.ravel(), SV.ravel(), breaks[0], breaks[1]


def solid_wall(surface: NURBS, options: WallOptions = WallOptions()) -> WallResult:
    """The wall between a lumen surface and its offset (module docstring).

    Args:
        surface: tube surface in 3-D (mm, LPS), periodic in ``u``, open in ``v``.
        options: :class:`WallOptions`.

    Returns:
        :class:`WallResult`; its ``volume`` has the surface's ``u`` and ``v`` knots (plus those
        inserted to reach ``tolerance``), degrees ``(p, q, through_degree)`` and the surface's
        weights on every layer.

    Raises:
        InputError: not a tube surface.
        GeometryError: the offset would fold (``1 - t k < min_offset_factor`` somewhere; the
            message names the point and ``v``).
    """
    from ..splines.refine import insert_knots

    _check_tube(surface)
    factor, where, v_at, t = _check_folding(surface, options)
    s, rounds = surface, 0
    while True:
        wall = _wall_volume(s, options)
        err, su, sv, bu, bv = _thickness_errors(wall, s, options)
        bad = err > options.tolerance
        if not bad.any() or rounds >= int(options.max_refinements):
            break
        for axis, sp, br in ((0, su, bu), (1, sv, bv)):
            idx = np.unique(sp[bad])
            s = insert_knots(s, axis, 0.5 * (br[idx] + br[idx + 1]))
        rounds += 1
    added = tuple(int(s.shape[k] - surface.shape[k]) for k in range(2))
    return WallResult(wall, factor, where, v_at, (float(t.min()), float(np.median(t)), float(t.max())),
                      float(err.max()), rounds, added, s)


def thickness_along_normal(wall: NURBS, u, v, iterations: int = 30) -> np.ndarray:
    """Distance from the inner face along its outward normal to the outer face, at inner-face
    parameters ``u, v`` (1-D arrays of equal length): Newton on ``O(u', v') = S(u, v) + s n``."""
    from .jacobian import face_surface

    inner, outer = face_surface(wall, "w_start"), face_surface(wall, "w_end")
    u, v = np.asarray(u, dtype=np.float64), np.asarray(v, dtype=np.float64)
    x, n, _ = outward_normals(inner, u, v)
    a, b = u.copy(), v.copy()
    s = np.linalg.norm(derivatives_host(outer, a, b, order=0)[:, 0, 0] - x, axis=-1)
    (v0, v1) = outer.domain[1]
    todo = np.arange(u.size)  # Newton on the points not yet converged only
    for _ in range(iterations):
        Do = derivatives_host(outer, a[todo], b[todo], order=1)
        r = Do[:, 0, 0] - x[todo] - s[todo, None] * n[todo]
        J = np.stack([Do[:, 1, 0], Do[:, 0, 1], -n[todo]], axis=-1)
        step = np.linalg.solve(J, -r[..., None])[..., 0]
        a[todo] += step[:, 0]
        b[todo] = np.clip(b[todo] + step[:, 1], v0, v1)
        s[todo] += step[:, 2]
        todo = todo[np.max(np.abs(step), axis=1) >= 1e-13]
        if todo.size == 0:
            break
    return s
