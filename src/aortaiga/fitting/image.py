"""Fitting a lofted lumen surface to the image itself: sub-voxel, differentiable refinement.

:func:`refine_to_image` moves the control points of a surface that is periodic in ``u``
(around the vessel) and open in ``v`` (along it) so that the surface sits on the lumen
boundary of the image: the partial-volume 50 % level halfway between the lumen's intensity and
its wall's, both read locally along the surface normal (``image.boundary``). The fit is one
nonlinear least-squares problem in the control points' offsets ``a`` ``(n_u, n_v)`` (mm) along
the surface's outward normals at their Greville points (LPS), solved by Levenberg-Marquardt
(optimistix) with a matrix-free normal-equations CG (lineax) in variables whitened by the
block Cholesky factor of the start's Gauss-Newton matrix (:mod:`._block_cholesky`), jitted,
with the Jacobian through the image sampling and the spline evaluation. The image is read
where its trilinear interpolant's 50 % level lies for an edge at the sample: past the
interpolation's own bias (``image.interpolation_bias_mm``) and a curved edge's blur
(``image.blur_sigma_mm``). ``RefineOptions.subdivide`` first splits the surface's knot spans
(exact), for a net fine enough to follow a real wall.
Residuals (all dimensionless):

* **data**: ``sqrt(w_k) (I(S(u_k, v_k)) - L_k) / sigma`` at ``n_g x n_g`` Gauss points per
  element, ``I`` the trilinear image, ``L_k`` the local 50 % level, ``w_k`` the local contrast
  weight (0 where the lumen borders something as bright: a touching vessel, a branch's mouth,
  the ventricle), ``sigma`` the image's noise: each sample counts by its signal-to-noise;
* **bending** of the offsets (a thin-plate energy on the control net: ``a_uu``,
  ``sqrt(2) a_uv``, ``a_vv`` by second differences), not of the surface, so the vessel's own
  curvature is not penalised and the surface does not shrink;
* **anchoring**: ``a`` itself, weakly, so the problem stays well posed where there is no data;
* and, checked after each pass (the offsets along fixed normals are sub-millimetre, far below
  the radius of curvature, so a fold is not expected; a hinge inside the objective cost a third
  of every evaluation): ``min |S_u x S_v|`` must stay above ``min_jacobian`` times its median,
  or the pass is redone with twice the bending (up to twice), and at last left out.

The bending and anchoring weights are relative to the data's own stiffness (the mean diagonal
of the data term's Gauss-Newton matrix per unknown, from the start surface's contrast and ramp
widths), so the same options serve CT and MR, any contrast, noise and resolution.

``image`` is anything with the methods of :class:`aortaiga.imaging.image_field.LumenImage`
(``field()`` -> a JAX callable pytree of LPS mm points, ``boundary(points, normals,
inner_reach_mm)``, ``smoothed_noise_sigma``): this module does not import the imaging layer.
"""

from __future__ import annotations

import dataclasses
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
import scipy.sparse as sp

from ..errors import FittingError
from ..splines.host import derivatives_host, design_matrix_host
from ..splines.refine import refine
from ..splines.spline import NURBS
from ._block_cholesky import WhiteningMap, block_cholesky
from ._bucket import bucket_size

__all__ = ["RefineOptions", "RefineReport", "RefineResult", "RefineProblem", "refine_to_image", "refine_problem",
           "NOISE_FLOOR", "SUBDIVIDE_ABOVE"]

#: Mean squared residual (in noise variances) that white noise alone leaves in an image read by
#: trilinear interpolation at points spread over the voxels: each axis keeps
#: ``E[(1 - s)^2 + s^2] = 2/3`` of the variance. Measured after the fit on the lofted net: the
#: analytic phantoms 0.75-1.22 of it (the net follows the wall to within the noise), the
#: label-driven real shapes 2.6-11.4 (it cannot), docs/accuracy.md.
NOISE_FLOOR = (2.0 / 3.0) ** 3
#: ``RefineOptions(subdivide=None)`` splits the net where the residual is above this many
#: :data:`NOISE_FLOOR` (between the smooth phantoms' 0.75-1.43, the test tube's the highest,
#: and the real shapes' 2.6 and up).
SUBDIVIDE_ABOVE = 2.0


@dataclasses.dataclass(frozen=True)
class RefineOptions:
    """Settings of :func:`refine_to_image`.

    Attributes:
        samples_per_element: Gauss points per element and direction (``n_g``; ``n_g^2`` per element).
        subdivide: split every knot span of the surface into this many (exact knot insertion,
            :func:`aortaiga.splines.refine`) before the fit: ``subdivide**2`` times the control
            points, so the fit can follow a real wall's detail between the lofted sections and
            around them. The result keeps the finer knots. ``None``: 1, or 2 where the fit on
            the given net leaves data residuals above twice what the image's noise alone
            leaves (:data:`NOISE_FLOOR`, :data:`SUBDIVIDE_ABOVE`; the net cannot follow the
            wall there).
        bending: weight of the displacement's thin-plate energy, relative to the data's
            stiffness; ``None``: 0.05 on the lofted net, 0.01 on a subdivided one (a second
            difference on a net ``s`` times finer is ``s^2`` times smaller, and the finer net is
            there to follow detail; measured on label-driven and analytic cases,
            docs/accuracy.md).
        anchoring: weight of the displacement itself, relative to the data's stiffness.
        min_jacobian: ``min |S_u x S_v| / median`` is kept above this (or above half the
            start surface's, where that is lower).
        passes: fits, each with the boundary levels read again along the last surface's normals.
        max_steps: Levenberg-Marquardt steps per pass.
        cg_steps: conjugate-gradient steps per Levenberg-Marquardt step (inexact Newton).
        rtol, atol: optimistix's step tolerances: a pass ends when the offsets change by less
            than ``atol`` (mm, at the median control point's scale) ``+ rtol *`` their size.
        method: ``"levenberg-marquardt"`` or ``"gauss-newton"`` (optimistix's, both with
            matrix-free conjugate gradients on the normal equations).
        wall_mm: the vessel wall's thickness the edge model assumes (the lumen's edge is
            halfway between lumen and wall; the thoracic aorta's wall is 1.5-2.5 mm).
    """

    samples_per_element: int = 3
    subdivide: int | None = 1
    bending: float | None = None
    anchoring: float = 1e-3
    min_jacobian: float = 0.3
    passes: int = 2
    max_steps: int = 20
    cg_steps: int = 500
    rtol: float = 1e-3
    atol: float = 1e-3
    method: str = "levenberg-marquardt"
    wall_mm: float = 2.0

    def __post_init__(self):
        checks = [
            (self.samples_per_element >= 1, "samples_per_element must be at least 1"),
            (self.subdivide is None or (isinstance(self.subdivide, (int, np.integer))
                                        and not isinstance(self.subdivide, bool) and 1 <= self.subdivide <= 4),
             "subdivide must be a whole number from 1 to 4, or None (automatic)"),
            (self.bending is None or (self.bending >= 0 and np.isfinite(self.bending)),
             "bending must be a non-negative number (or None for the default)"),
            (self.anchoring > 0 and np.isfinite(self.anchoring), "anchoring must be a positive number"),
            (0 <= self.min_jacobian < 1, "min_jacobian must lie in [0, 1)"),
            (self.passes >= 1 and self.max_steps >= 1 and self.cg_steps >= 1,
             "passes, max_steps and cg_steps must be at least 1"),
            (self.method in ("levenberg-marquardt", "gauss-newton"),
             "method must be 'levenberg-marquardt' or 'gauss-newton'"),
            (self.wall_mm > 0 and np.isfinite(self.wall_mm), "wall_mm must be a positive number of mm"),
        ]
        for ok, message in checks:
            if not ok:
                raise FittingError(f"RefineOptions: {message}")

    @property
    def bending_weight(self) -> float:
        """``bending``, or its default for ``subdivide``."""
        if self.bending is not None:
            return float(self.bending)
        return 0.05 if (self.subdivide or 1) == 1 else 0.01


@dataclasses.dataclass(frozen=True)
class RefineReport:
    """What the fit did (``as_dict()`` goes to report.json).

    Attributes:
        steps: Levenberg-Marquardt steps per pass.
        converged: whether each pass met its tolerances within ``max_steps``.
        results: optimistix's result message per pass.
        data_rms_before, data_rms_after: RMS of the weighted data residuals (noise sigmas).
        edge_offset_before_mm, edge_offset_after_mm: median ``|I - L| / slope`` over the
            weighted samples: how far (mm, along the normal) the surface sits from the 50 % level.
        weighted_fraction: share of samples with weight > 0.5 (the rest border low contrast).
        displacement_median_mm, displacement_max_mm: of the surface samples, start to end.
        min_jacobian_relative: ``min |S_u x S_v| / median`` of the result at the samples.
        samples, unknowns: sizes of the problem.
        subdivide: how many parts each knot span of the input was split into before the fit.
        residual_to_noise: mean squared weighted data residual after the fit, in noise
            variances, over what trilinear sampling of the noise alone gives
            (:data:`NOISE_FLOOR`): about 1 where the net follows the wall to within the noise;
            with ``subdivide=None``, that of the fit on the given net, which decided.
        seconds: wall time (the first call on a new bucket of sizes includes compiling).
    """

    steps: list
    converged: list
    results: list
    data_rms_before: float
    data_rms_after: float
    edge_offset_before_mm: float
    edge_offset_after_mm: float
    weighted_fraction: float
    displacement_median_mm: float
    displacement_max_mm: float
    min_jacobian_relative: float
    samples: int
    unknowns: int
    subdivide: int
    residual_to_noise: float
    seconds: float

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class RefineResult:
    """:func:`refine_to_image`'s output: the refined ``surface`` (same knots, split
    ``RefineOptions.subdivide`` times, degrees and
    weights as the input; LPS mm) and its :class:`RefineReport`."""

    surface: NURBS
    report: RefineReport


class RefineProblem(eqx.Module):
    """The least-squares problem of one pass (a pytree; see the module docstring).

    Shapes: ``n_su x n_sv`` samples (padded), ``n_u x n_v`` distinct control points (padded in v).
    The unknowns are the control points' offsets ``a`` ``(n_u, n_v)`` (mm) along ``directions``,
    the surface's outward normals at their Greville points: the image pulls a surface only
    across itself, and a control point left free to slide along the surface (at the open
    ends nothing holds it) would drift. Call :meth:`residuals` with ``a``.
    """

    field: eqx.Module
    start: jax.Array      # (n_u, n_v, 3) control points the displacement is added to (mm)
    directions: jax.Array  # (n_u, n_v, 3) unit outward normals the control points move along
    weights: jax.Array    # (n_u, n_v) NURBS weights (1 for a B-spline)
    Bu: jax.Array         # (n_su, n_u) u-basis values at the samples, periodic
    Bv: jax.Array         # (n_sv, p_v + 1) each v-sample's non-zero v-basis values (0 in padded rows)
    Bv_index: jax.Array   # (n_sv, p_v + 1) their control columns
    inset: jax.Array      # (n_su, n_sv, 3) where the image is read, relative to the surface (mm)
    level: jax.Array      # (n_su, n_sv) local 50 % level
    data_weight: jax.Array  # (n_su, n_sv) sqrt(w_k) / sigma (0 in padded samples)
    bend: jax.Array       # () sqrt(bending * stiffness)
    anchor: jax.Array     # () sqrt(anchoring * stiffness)
    v_mask: jax.Array     # (n_v,) 1 for real control columns
    whiten: WhiteningMap  # offsets (mm) from the solver's variable: a = L^{-T} b, L L^T = the start's
    #                       Gauss-Newton matrix (so conjugate gradients need few steps)
    unit_mm: jax.Array    # () median offset per unit of the solver's variable (the tolerances' scale)

    def points(self, a):
        """The surface points at the samples, ``(n_su, n_sv, 3)`` mm (what the data term reads)."""
        Pw = (self.start + a[..., None] * self.directions) * self.weights[..., None]
        # homogeneous net (n_u, n_v, 4); along v only the p_v + 1 non-zero functions of each
        # sample are gathered (a dense v-basis would multiply the contraction's cost)
        H = jnp.concatenate([Pw, self.weights[..., None]], axis=-1)
        T = jnp.einsum("ablk,bl->abk", jnp.einsum("ai,ijk->ajk", self.Bu, H)[:, self.Bv_index], self.Bv)
        return T[..., :3] / jnp.where(T[..., 3] > 0, T[..., 3], 1.0)[..., None]

    def residuals(self, a, args=None):
        """The residual pytree ``(data, bending, anchoring)`` at offsets ``a`` ``(n_u, n_v)`` mm."""
        data = self.data_weight * (self.field(self.points(a) + self.inset) - self.level)
        return (data, *self.regularisation(a))

    def regularisation(self, a):
        """The residuals' linear terms ``(bending, anchoring)`` at offsets ``a`` ``(n_u, n_v)`` mm."""
        m = self.v_mask[None, :]
        Dm = a * m
        duu = jnp.roll(Dm, -1, 0) - 2.0 * Dm + jnp.roll(Dm, 1, 0)
        inner = (self.v_mask[:-2] * self.v_mask[1:-1] * self.v_mask[2:])[None, :]
        dvv = (Dm[:, 2:] - 2.0 * Dm[:, 1:-1] + Dm[:, :-2]) * inner
        pair = (self.v_mask[:-1] * self.v_mask[1:])[None, :]
        duv = (jnp.roll(Dm, -1, 0)[:, 1:] - jnp.roll(Dm, -1, 0)[:, :-1] - Dm[:, 1:] + Dm[:, :-1]) * pair
        bending = (self.bend * duu, self.bend * dvv, self.bend * np.sqrt(2.0) * duv)
        return bending, self.anchor * Dm

    def loss(self, a):
        """``0.5 * sum of squared residuals`` (what the solve minimises)."""
        leaves = jax.tree_util.tree_leaves(self.residuals(a))
        return 0.5 * sum(jnp.sum(x**2) for x in leaves)


def _check_surface(surface) -> None:
    if not isinstance(surface, NURBS) or surface.kind != "surface" or surface.control_points.shape[-1] != 3:
        raise FittingError("refine_to_image needs a NURBS surface in 3D (aortaiga.splines.NURBS)")
    if tuple(surface.periodic) != (True, False):
        raise FittingError(
            "refine_to_image needs a surface periodic in u (around the vessel) and open in v "
            f"(along it), as aortaiga.fitting.loft makes; got periodic={tuple(surface.periodic)}"
        )


def _gauss_parameters(knots, degree: int, n_g: int) -> np.ndarray:
    """``n_g`` Gauss-Legendre points in every non-empty element of the domain."""
    U = np.asarray(knots, dtype=np.float64)
    n = U.size - degree - 1
    breaks = np.unique(U[degree: n + 1])
    x, _ = np.polynomial.legendre.leggauss(n_g)
    a, b = breaks[:-1, None], breaks[1:, None]
    return (0.5 * (a + b) + 0.5 * (b - a) * x[None]).reshape(-1)


@dataclasses.dataclass
class _Layout:
    """The host-side pieces of a pass that do not change between passes."""

    n_u: int
    n_v: int
    n_v_pad: int
    n_sv: int
    n_sv_pad: int
    u: np.ndarray   # (n_su,) sample parameters around
    v: np.ndarray   # (n_sv,) sample parameters along
    Bu: np.ndarray  # (n_su, n_u) basis values, periodic
    Bv: np.ndarray  # (n_sv_pad, n_v_pad) basis values, zero-padded
    weights: np.ndarray  # (n_u, n_v_pad)
    knots: tuple


def _layout(surface: NURBS, n_g: int) -> _Layout:
    (p_u, p_v) = surface.degrees
    U, V = (np.asarray(k) for k in surface.knots)
    uu = _gauss_parameters(U, p_u, n_g)
    vv = _gauss_parameters(V, p_v, n_g)
    Bu = design_matrix_host(U, p_u, uu, periodic=True)
    Bv = design_matrix_host(V, p_v, vv)
    n_u, n_v = Bu.shape[-1], Bv.shape[-1]
    # bucketed sizes along the vessel (they change with every scan): one compiled solve per bucket
    n_v_pad, n_sv_pad = bucket_size(n_v), bucket_size(vv.size)
    Bv_pad = np.zeros((n_sv_pad, n_v_pad))
    Bv_pad[: vv.size, :n_v] = Bv
    w = np.ones((n_u, n_v_pad))
    w[:, :n_v] = np.asarray(surface.weights)[:n_u]
    return _Layout(n_u, n_v, n_v_pad, vv.size, n_sv_pad, uu, vv, Bu, Bv_pad, w, (U, V, p_u, p_v))


def _sparse_rows(B: np.ndarray, p: int):
    """The ``p + 1`` consecutive columns holding each row's non-zeros of the basis matrix
    ``B`` ``(rows, n)`` (open, clamped: they are the span's): values ``(rows, p + 1)`` and
    column indices ``(rows, p + 1)``, as JAX arrays (zero rows keep columns 0..p)."""
    nz = B != 0
    first = np.where(nz.any(axis=1), nz.argmax(axis=1), 0)
    start = np.clip(first, 0, B.shape[1] - (p + 1))
    idx = start[:, None] + np.arange(p + 1)[None]
    return jnp.asarray(np.take_along_axis(B, idx, axis=1)), jnp.asarray(idx.astype(np.int32))


def _padded_net(surface: NURBS, lay: _Layout) -> np.ndarray:
    P = np.zeros((lay.n_u, lay.n_v_pad, 3))
    P[:, : lay.n_v] = np.asarray(surface.control_points)[: lay.n_u]
    # padded columns repeat the last real one (their samples are masked; this keeps them finite)
    P[:, lay.n_v:] = P[:, lay.n_v - 1: lay.n_v]
    return P


def _derivatives(surface: NURBS, u, v, order: int) -> np.ndarray:
    """``surface``'s derivatives on the grid ``u x v`` (host, :func:`derivatives_host`):
    ``(len(u), len(v), order + 1, order + 1, 3)`` mm, rational quotient rule included."""
    U, V = np.meshgrid(u, v, indexing="ij")
    return np.asarray(derivatives_host(surface, U, V, order=order))


def _outward(normal: np.ndarray, S: np.ndarray) -> np.ndarray:
    """``normal`` ``(n_a, n_b, 3)`` turned to point away from each ring's centroid on most of
    the grid ``S`` (rings along the first axis)."""
    away = np.einsum("abk,abk->ab", normal, S - S.mean(axis=0, keepdims=True)) > 0
    return normal if np.mean(away) >= 0.5 else -normal


def _inner_reach(S: np.ndarray) -> np.ndarray:
    """Half the distance of every sample to its ring's centroid (mm): how deep into the lumen
    the inside intensity may be read."""
    c = S.mean(axis=0, keepdims=True)
    return 0.5 * np.linalg.norm(S - c, axis=-1)


def _check_image(image) -> None:
    missing = [m for m in ("field", "sample", "boundary", "blur_sigma_mm", "interpolation_bias_mm",
                           "smoothed_noise_sigma")
               if not hasattr(image, m)]
    if missing:
        raise FittingError(
            f"refine_to_image needs an image like aortaiga.imaging.lumen_image(volume, points) makes; "
            f"a {type(image).__name__} has no {', '.join(missing)}"
        )


def refine_problem(surface: NURBS, image, start=None, options: RefineOptions = RefineOptions(), *,
                   layout: _Layout | None = None) -> tuple[RefineProblem, dict]:
    """The :class:`RefineProblem` of one pass, with the boundary levels read along the normals
    of ``start`` (a surface with ``surface``'s knots; default ``surface``), anchored at
    ``surface``. Returns the problem and host facts (``samples`` ``(M, 3)`` mm, ``slope``
    ``(M,)`` intensity per mm, ``weight`` ``(M,)``, ``sigma``, ``layout``); ``layout`` reuses
    a previous pass's sample grid and basis matrices. ``options.subdivide`` widens the level
    and contrast windows to the same length of vessel; the surface given is the subdivided one
    (as :func:`refine_to_image` passes it)."""
    _check_surface(surface)
    _check_image(image)
    lay = layout or _layout(surface, options.samples_per_element)
    base = _padded_net(surface, lay)
    d = _derivatives(surface if start is None else start, lay.u, lay.v, 2)
    S, Su, Sv = d[..., 0, 0, :], d[..., 1, 0, :], d[..., 0, 1, :]
    normal = np.cross(Su, Sv)
    jac = np.linalg.norm(normal, axis=-1)
    if not np.all(jac > 0):
        raise FittingError("the start surface is singular (|S_u x S_v| = 0 at a sample): it cannot be refined")
    normal = _outward(normal / jac[..., None], S)
    flat = lambda x: x.reshape(-1, *x.shape[2:])  # noqa: E731
    est = image.boundary(flat(S), flat(normal), flat(_inner_reach(S)), wall_mm=options.wall_mm)
    sigma = max(float(image.smoothed_noise_sigma), 1e-6 * float(np.max(np.abs(est.contrast)) or 1.0))
    shape = S.shape[:2]
    # the windows below span the same length of vessel however finely the net is split
    split = options.subdivide or 1
    weight = est.weight * _relative_contrast_weight(est.contrast.reshape(shape), rings=2 * split).reshape(-1)
    level = np.zeros((S.shape[0], lay.n_sv_pad))
    level[:, : lay.n_sv] = _smoothed_level(est.level.reshape(shape), weight.reshape(shape),
                                           options.samples_per_element * split)
    dw = np.zeros_like(level)
    dw[:, : lay.n_sv] = (np.sqrt(weight) / sigma).reshape(shape)
    inset = np.zeros((S.shape[0], lay.n_sv_pad, 3))
    bias = image.interpolation_bias_mm(flat(S), flat(normal)).reshape(shape)
    inset[:, : lay.n_sv] = _curvature_inset(d, normal, image, est.half_width_mm.reshape(shape)) + bias[..., None] * normal
    # ramp slope of a box-blurred step: contrast over its full width
    slope = np.maximum(est.contrast, 0.0) / (2.0 * est.half_width_mm)
    stiffness = _data_stiffness(lay, weight, slope, sigma)
    v_mask = (np.arange(lay.n_v_pad) < lay.n_v).astype(np.float64)
    gain = weight * (_normal_slope(image, flat(S + inset[:, : lay.n_sv]), flat(normal), est.half_width_mm) / sigma) ** 2
    H = _normal_matrix(lay, gain, v_mask, options.bending_weight * stiffness, options.anchoring * stiffness)
    # column-major blocks of p_v + 1 control columns: the matrix is block tridiagonal
    order = np.arange(lay.n_u * lay.n_v_pad).reshape(lay.n_v_pad, lay.n_u).T.reshape(-1)
    order = np.argsort(order)  # the flattened (n_u, n_v_pad) variable's entry at each matrix row
    try:
        whiten = block_cholesky(H, (lay.knots[3] + 1) * lay.n_u, order)
    except ValueError as exc:  # (anchoring > 0 keeps H positive definite; this is round-off)
        raise FittingError(f"refine_to_image: the fit's Gauss-Newton matrix cannot be factored ({exc})") from exc
    unit_mm = np.median(1.0 / np.sqrt(H.diagonal().reshape(lay.n_v_pad, lay.n_u)[: lay.n_v]))
    problem = RefineProblem(
        image.field(), jnp.asarray(base), jnp.asarray(_control_normals(surface, lay)), jnp.asarray(lay.weights),
        jnp.asarray(lay.Bu), *_sparse_rows(lay.Bv, lay.knots[3]), jnp.asarray(inset),
        jnp.asarray(level), jnp.asarray(dw),
        jnp.asarray(np.sqrt(options.bending_weight * stiffness)), jnp.asarray(np.sqrt(options.anchoring * stiffness)),
        jnp.asarray(v_mask), whiten, jnp.asarray(unit_mm))
    facts = {"samples": flat(S), "slope": slope, "weight": weight, "sigma": sigma, "layout": lay}
    return problem, facts


def _normal_slope(image, points, normals, half_width) -> np.ndarray:
    """The image's derivative along ``normals`` at ``points`` ``(M, 3)`` mm, by central
    differences over a quarter of the edge ramp's half width (intensity per mm, ``(M,)``): the
    data term's Jacobian per unit offset, for the preconditioner (where noise steepens the
    trilinear image's slope, the ramp model's contrast / width is off by up to 2x)."""
    h = (0.25 * half_width)[:, None]
    return (image.sample(points + h * normals) - image.sample(points - h * normals)) / (2.0 * h[:, 0])


def _smoothed_level(level: np.ndarray, weight: np.ndarray, n_g: int) -> np.ndarray:
    """The local 50 % levels ``(n_su, n_sv)`` averaged over the weighted samples of about one
    element on each side (periodic around): the tissue intensities vary over centimetres, the
    noise of one profile's median from sample to sample."""
    from scipy.ndimage import uniform_filter

    size = 2 * n_g + 1
    num = uniform_filter(level * weight, size=size, mode=("wrap", "nearest"))
    den = uniform_filter(weight, size=size, mode=("wrap", "nearest"))
    return np.where(den > 1e-6, num / np.maximum(den, 1e-12), level)


def _relative_contrast_weight(contrast: np.ndarray, rings: int = 2) -> np.ndarray:
    """``(n_su, n_sv)`` weights in [0, 1] from each sample's contrast against the median
    contrast of its ring and the ``rings`` rings on each side: 0 below half of it, 1 above
    three quarters. Where the lumen borders a touching vessel or the ventricle, the contrast
    is a fraction of the lumen-to-wall contrast around it, though it may be many noise sigmas;
    the local median follows an MR coil's sensitivity along the vessel."""
    ring = np.median(contrast, axis=0)  # (n_sv,)
    padded = np.pad(ring, rings, mode="edge")
    ref = np.median(np.lib.stride_tricks.sliding_window_view(padded, 2 * rings + 1), axis=-1)
    rel = contrast / np.maximum(ref, 1e-12)[None, :]
    return np.clip((rel - 0.5) / 0.25, 0.0, 1.0)


def _curvature_inset(d, normal, image, half_width) -> np.ndarray:
    """Where to read the image relative to each sample ``(n_su, n_sv, 3)`` mm: a blurred
    curved edge's 50 % level lies inside the edge by ``(s_1^2 k_1 + s_2^2 k_2) / 2`` (``k`` the
    normal curvatures along the surface's u and v, positive where the lumen is convex; ``s^2``
    the blur's variance along them as the trilinear image shows it, ``image.blur_sigma_mm``
    squared: the voxel box's ``h^2 / 12``, the interpolation's ``h^2 / 6`` (linear
    interpolation between voxel centres averages a curved level over the cell: on the analytic
    phantom, noise free, leaving it out left the fitted surface 0.030 mm inside the truth, its
    median distance 0.031 mm; with it, 0.001 mm and 0.012 mm) and the smoothing's), so the
    level is read that far inside. ``d``: the surface's derivatives to order 2 at the samples."""
    Su, Sv, Suu, Svv = d[..., 1, 0, :], d[..., 0, 1, :], d[..., 2, 0, :], d[..., 0, 2, :]
    nu2 = np.sum(Su**2, axis=-1)
    nv2 = np.sum(Sv**2, axis=-1)
    k_u = -np.einsum("abk,abk->ab", Suu, normal) / nu2
    k_v = -np.einsum("abk,abk->ab", Svv, normal) / nv2
    t_u = Su / np.sqrt(nu2)[..., None]
    t_v = Sv / np.sqrt(nv2)[..., None]
    delta = 0.5 * (image.blur_sigma_mm(t_u) ** 2 * k_u + image.blur_sigma_mm(t_v) ** 2 * k_v)
    delta = np.clip(delta, -0.5 * half_width, 0.5 * half_width)
    return -delta[..., None] * normal


def _control_normals(surface: NURBS, lay: _Layout) -> np.ndarray:
    """Unit outward normals ``(n_u, n_v_pad, 3)`` of ``surface`` at the Greville points of its
    control points (zero in padded columns)."""
    U, V, p_u, p_v = lay.knots
    gu = np.array([U[i + 1: i + p_u + 1].mean() for i in range(lay.n_u)])
    gv = np.array([V[j + 1: j + p_v + 1].mean() for j in range(lay.n_v)])
    d = _derivatives(surface, gu, gv, 1)
    n = np.cross(d[..., 1, 0, :], d[..., 0, 1, :])
    n = _outward(n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-300), d[..., 0, 0, :])
    out = np.zeros((lay.n_u, lay.n_v_pad, 3))
    out[:, : lay.n_v] = n
    return out


def _normal_matrix(lay: _Layout, data_gain, v_mask, bending: float, anchoring: float):
    """The Gauss-Newton matrix ``J^T J`` of the problem at its start, ``(N, N)`` sparse with
    ``N = n_u n_v_pad`` in column-major order (row ``j n_u + i`` for control point ``(i, j)``).

    The data term's Jacobian is modelled by each sample's slope along its own normal, as if
    every control point moved along it (``d r_k / d a_ij ~ sqrt(gain_k) R_ij(u_k, v_k)``,
    ``gain_k = w_k (slope_k / sigma)^2``, ``data_gain`` ``(n_su * n_sv,)``, from
    :func:`_normal_slope`); bending and anchoring are :meth:`RefineProblem.regularisation`'s
    linear maps, exactly; padded columns get the identity. It serves as the solve's
    preconditioner (:mod:`._block_cholesky`), so a model of the data term is enough.
    """
    U, V, p_u, p_v = lay.knots
    n_u, n_v = lay.n_u, lay.n_v_pad
    Bu, Bv = lay.Bu, lay.Bv[: lay.n_sv]
    wts = lay.weights  # (n_u, n_v_pad)
    W = np.einsum("ai,ij,bj->ab", Bu, wts, Bv, optimize=True)  # rational denominators (1 for B-splines)
    c = data_gain.reshape(Bu.shape[0], lay.n_sv) / np.maximum(W, 1e-300) ** 2
    T = np.einsum("ab,ai,ak->ikb", c, Bu, Bu, optimize=True)  # (n_u, n_u, n_sv)
    rows, cols, vals = [], [], []
    ii, kk = np.meshgrid(np.arange(n_u), np.arange(n_u), indexing="ij")
    for dj in range(p_v + 1):
        Hd = np.einsum("ikb,bj->ikj", T, Bv[:, : n_v - dj] * Bv[:, dj:], optimize=True)  # (n_u, n_u, n_v - dj)
        Hd = Hd * wts[:, None, : n_v - dj] * wts[None, :, dj:]
        j = np.arange(n_v - dj)
        r = (j[None, None, :] * n_u + ii[..., None]).ravel()
        q = ((j[None, None, :] + dj) * n_u + kk[..., None]).ravel()
        v = Hd.ravel()
        keep = v != 0
        rows += [r[keep]] + ([q[keep]] if dj else [])
        cols += [q[keep]] + ([r[keep]] if dj else [])
        vals += [v[keep]] * (2 if dj else 1)
    N = n_u * n_v
    data = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(N, N))
    return data + _regularisation_matrix(n_u, v_mask, bending, anchoring)


def _regularisation_matrix(n_u: int, v_mask, bending: float, anchoring: float):
    """``bending (Duu^T Duu + Dvv^T Dvv + 2 Duv^T Duv) + anchoring M`` of
    :meth:`RefineProblem.residuals` (column-major, ``n_u`` rows per control column), plus the
    identity on the padded columns."""
    n_v = v_mask.size
    I_u = sp.identity(n_u, format="csr")
    shift = sp.csr_matrix(np.roll(np.eye(n_u), 1, axis=1))  # (shift a)[i] = a[i + 1], periodic
    Cu = shift - 2.0 * I_u + shift.T
    Fu = shift - I_u
    M = sp.diags(v_mask)
    D1 = sp.diags([-np.ones(n_v - 1), np.ones(n_v - 1)], [0, 1], shape=(n_v - 1, n_v))
    D2 = sp.diags([np.ones(n_v - 2), -2.0 * np.ones(n_v - 2), np.ones(n_v - 2)], [0, 1, 2], shape=(n_v - 2, n_v))
    inner = sp.diags(v_mask[:-2] * v_mask[1:-1] * v_mask[2:])
    pair = sp.diags(v_mask[:-1] * v_mask[1:])
    Mk = sp.kron(M, I_u)
    Duu = sp.kron(sp.identity(n_v), Cu) @ Mk
    Dvv = sp.kron(inner @ D2, I_u) @ Mk
    Duv = sp.kron(pair @ D1, Fu) @ Mk
    reg = bending * (Duu.T @ Duu + Dvv.T @ Dvv + 2.0 * (Duv.T @ Duv)) + anchoring * Mk
    return (reg + sp.kron(sp.diags(1.0 - v_mask), I_u)).tocsr()


def _data_stiffness(lay: _Layout, weight, slope, sigma) -> float:
    """Mean diagonal of the data term's Gauss-Newton matrix per unknown (an offset along the
    normal): ``sum_k w_k (slope_k / sigma)^2 sum_j R_kj^2 / (n_u n_v)``."""
    Bu2 = lay.Bu**2  # (n_su, n_u)
    Bv2 = lay.Bv[: lay.n_sv, : lay.n_v] ** 2
    g = (weight * (slope / sigma) ** 2).reshape(Bu2.shape[0], lay.n_sv)
    total = float(np.einsum("ai,ab,bj->", Bu2, g, Bv2, optimize=True))
    return max(total / (lay.n_u * lay.n_v), 1e-12)


@eqx.filter_jit
def _solve(problem: RefineProblem, D0, max_steps: int, cg_steps: int, rtol: float, atol: float,
           method: str = "levenberg-marquardt"):
    linear = lx.Normal(lx.CG(rtol=0.1, atol=1e-12, max_steps=cg_steps))
    if method == "gauss-newton":
        solver = optx.GaussNewton(rtol=rtol, atol=atol, linear_solver=linear)
    else:
        solver = optx.LevenbergMarquardt(rtol=rtol, atol=atol, linear_solver=linear)
    # the solver's variable is the whitened offset b (a = L^{-T} b); the tolerances are in its units
    sol = optx.least_squares(lambda b, _: problem.residuals(problem.whiten(b)), solver, problem.whiten.forward(D0),
                             max_steps=max_steps, throw=False)
    return problem.whiten(sol.value), sol.stats["num_steps"], sol.result


def _solve_stored(problem: RefineProblem, a0, atol, options: RefineOptions):
    """:func:`_solve` through the stored exported programs of :mod:`aortaiga._exported` when
    the compilation cache is on (a new process then skips tracing the optimistix graph, which
    is most of a cold start's cost), else a plain call."""
    from .. import _exported

    leaves, treedef = jax.tree_util.tree_flatten(problem)

    def solve_flat(*args):
        *arrays, a_start, tol, _structure, max_steps, cg_steps, rtol, method = args
        return _solve(jax.tree_util.tree_unflatten(treedef, arrays), a_start, max_steps, cg_steps, rtol, tol, method)

    # the pytree's structure (its types and static fields) is part of the stored program's key
    args = (*leaves, a0, atol, str(treedef), options.max_steps, options.cg_steps, options.rtol, options.method)
    return _exported.call(solve_flat, args, (0, 0, optx.RESULTS.successful))


def _candidate(surface: NURBS, problem: RefineProblem, a, lay: _Layout) -> NURBS:
    """``surface`` with its control points moved by the offsets ``a`` ``(n_u, n_v_pad)`` mm."""
    net = np.asarray(problem.start) + np.asarray(a)[..., None] * np.asarray(problem.directions)
    return _with_net(surface, net, lay)


def _edge_offset(problem: RefineProblem, surface: NURBS, image, facts) -> tuple[float, float, float]:
    """(RMS weighted data residual in sigmas, median |I - L| / slope in mm over weighted
    samples, mean ((I - L) / sigma)^2 over them in units of :data:`NOISE_FLOOR`) of
    ``surface`` on the problem's samples, on the host."""
    lay = facts["layout"]
    S = _derivatives(surface, lay.u, lay.v, 0)[..., 0, 0, :]
    I = image.sample(S + np.asarray(problem.inset)[:, : lay.n_sv])
    level = np.asarray(problem.level)[:, : lay.n_sv]
    r = np.asarray(problem.data_weight)[:, : lay.n_sv] * (I - level)
    off = np.abs(I - level).reshape(-1) / np.maximum(facts["slope"], 1e-12)
    sel = facts["weight"] > 0.5
    if not np.any(sel):
        return float(np.sqrt(np.mean(r**2))), float("nan"), float("nan")
    chi2 = float(np.mean(((I - level).reshape(-1)[sel] / facts["sigma"]) ** 2))
    return float(np.sqrt(np.mean(r**2))), float(np.median(off[sel])), chi2 / NOISE_FLOOR


def _min_jacobian(surface: NURBS, lay: _Layout) -> float:
    """``min |S_u x S_v| / median`` of ``surface`` at the samples."""
    d = _derivatives(surface, lay.u, lay.v, 1)
    jac = np.linalg.norm(np.cross(d[..., 1, 0, :], d[..., 0, 1, :]), axis=-1)
    return float(jac.min() / np.median(jac))


def _solve_regular(surface: NURBS, problem: RefineProblem, a0, options: RefineOptions, lay: _Layout,
                   floor: float):
    """One pass's solve, redone with twice the bending (up to twice) while the result's
    ``min |S_u x S_v| / median`` is below ``floor``; ``(a, steps, message)``, ``a`` = ``a0``
    when no try kept the surface regular."""
    # (an array: a Python float would be a static argument, one compilation per value)
    atol = jnp.asarray(options.atol / float(problem.unit_mm))
    for _ in range(3):
        a, n, code = _solve_stored(problem, a0, atol, options)
        if _min_jacobian(_candidate(surface, problem, a, lay), lay) >= floor:
            return a, int(n), "successful" if bool(code == optx.RESULTS.successful) else optx.RESULTS[code]
        problem = eqx.tree_at(lambda q: q.bend, problem, problem.bend * 2.0)
    return a0, int(n), "left out: the fitted surface was not regular (min |S_u x S_v| / median below min_jacobian)"


def refine_to_image(surface: NURBS, image, options: RefineOptions = RefineOptions()) -> RefineResult:
    """Move ``surface``'s control points onto the image's lumen boundary (module docstring).

    Args:
        surface: a NURBS surface periodic in u, open in v (:func:`aortaiga.fitting.loft`), LPS mm.
        image: the image around it (:class:`aortaiga.imaging.image_field.LumenImage`, or
            anything with its ``field``, ``sample``, ``boundary``, ``blur_sigma_mm``, ``interpolation_bias_mm`` and
            ``smoothed_noise_sigma``), LPS mm.
        options: :class:`RefineOptions`.

    Returns:
        :class:`RefineResult`: the refined surface (same knots, each span split
        ``options.subdivide`` times, degrees, weights) and the
        report of the solve. Deterministic: the same input gives the same surface.

    Raises:
        FittingError: not such a surface, a singular one, or not such an image.
    """
    t0 = time.perf_counter()
    _check_surface(surface)
    _check_image(image)
    if options.subdivide is not None:
        return _fit(surface, image, options, t0)
    plain = _fit(surface, image, dataclasses.replace(options, subdivide=1), t0)
    if not plain.report.residual_to_noise > SUBDIVIDE_ABOVE:  # (nan: no weighted sample: keep it)
        return plain
    finer = _fit(surface, image, dataclasses.replace(options, subdivide=2), t0)
    report = dataclasses.replace(finer.report, residual_to_noise=plain.report.residual_to_noise)
    return RefineResult(finer.surface, report)


def _fit(surface: NURBS, image, options: RefineOptions, t0: float) -> RefineResult:
    """:func:`refine_to_image` with ``options.subdivide`` a number: the passes on the
    subdivided ``surface`` (``t0``: when the call began, for the report's seconds)."""
    if options.subdivide > 1:
        surface = refine(surface, h=options.subdivide)
    lay = _layout(surface, options.samples_per_element)
    current, a = surface, None
    steps, converged, results = [], [], []
    # regularity kept: min_jacobian, or half the start's where that is already lower (a loft
    # through a real root's sections may start near 0.05; sub-millimetre offsets move it a bit)
    floor = min(options.min_jacobian, 0.5 * _min_jacobian(surface, lay))
    for k in range(options.passes):
        problem, facts = refine_problem(surface, image, current, options, layout=lay)
        a0 = jnp.zeros(problem.start.shape[:2]) if a is None else a
        if k == 0:
            first_facts = facts
            before = _edge_offset(problem, surface, image, facts)
        a, n, message = _solve_regular(surface, problem, a0, options, lay, floor)
        steps.append(n)
        results.append(message)
        converged.append(message == "successful")
        current = _candidate(surface, problem, a, lay)
    after = _edge_offset(problem, current, image, facts)
    S1 = _derivatives(current, lay.u, lay.v, 0)[..., 0, 0, :].reshape(-1, 3)
    move = np.linalg.norm(S1 - first_facts["samples"], axis=-1)
    report = RefineReport(
        steps=steps, converged=converged, results=results,
        data_rms_before=before[0], data_rms_after=after[0],
        edge_offset_before_mm=before[1], edge_offset_after_mm=after[1],
        weighted_fraction=float(np.mean(first_facts["weight"] > 0.5)),
        displacement_median_mm=float(np.median(move)), displacement_max_mm=float(move.max()),
        min_jacobian_relative=_min_jacobian(current, lay),
        samples=int(S1.shape[0]), unknowns=int(lay.n_u * lay.n_v), subdivide=int(options.subdivide),
        residual_to_noise=after[2], seconds=time.perf_counter() - t0)
    return RefineResult(current, report)


def _with_net(surface: NURBS, net: np.ndarray, lay: _Layout) -> NURBS:
    """``surface`` with the distinct control points ``net`` ``(n_u, n_v_pad, 3)`` (wrapped)."""
    p_u = surface.degrees[0]
    P = net[:, : lay.n_v]
    full = np.concatenate([P, P[:p_u]], axis=0)
    return NURBS(surface.knots, full, surface.degrees, weights=np.asarray(surface.weights),
                 periodic=surface.periodic, rational=surface.rational)
