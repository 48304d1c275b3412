"""The vessel centerline: a smooth cubic B-spline through the lumen centroids, by arclength.

:func:`fit_centerline` fits an open B-spline by least squares to the ordered centroids of the
lumen cross-sections (the tracker's per-slice centroids, or perpendicular-section centroids, see
:func:`aortaiga.geometry.sections.refine_centerline`). It does not interpolate: the number of
control points follows from the path length and a knot spacing that defaults to the vessel radius,
so that noise on single centroids (partial volume, one noisy slice) is averaged out while the
bends of the arch (radius of curvature several vessel radii) are kept. The parameters are
corrected by projecting the data onto the fit and refitting (Hoschek 1988, "intrinsic
parametrization"), which removes the bias of chord-length parameters on noisy data.

:class:`Centerline` then works in **arclength** ``s`` (mm from the first centroid's end, the
aortic root, to the distal end): points, unit tangents, curvature and rotation-minimizing frames
at stations ``s``. Arclength is computed by Gauss-Legendre quadrature on each knot span and
inverted by Newton's method to ~1e-10 mm.

All coordinates are DICOM patient coordinates (LPS) in mm.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from jaxtyping import ArrayLike, Float
from scipy.spatial import cKDTree

from ..errors import FittingError, GeometryError
from ..splines.host import HostSpline, host_spline
from .frames import double_reflection_frames

__all__ = ["Centerline", "fit_centerline", "centerline_from_spline", "default_knot_spacing"]

_GL_NODES, _GL_WEIGHTS = np.polynomial.legendre.leggauss(10)


def _spline_parts(spline):
    """(knots, control_points (n, 3), degree) of an open, non-rational curve."""
    if getattr(spline, "pdim", 1) != 1:
        raise GeometryError("a centerline must be a curve (one parametric direction)")
    if spline.rational:
        raise GeometryError("a centerline must be a non-rational B-spline")
    if spline.periodic[0]:
        raise GeometryError("a centerline must be an open (not periodic) curve")
    knots = np.asarray(spline.knots[0], dtype=np.float64)
    cp = np.asarray(spline.control_points, dtype=np.float64)
    if cp.shape[1] != 3:
        raise GeometryError(f"a centerline lives in 3D (LPS mm), got {cp.shape[1]} coordinates")
    return knots, cp, int(spline.degrees[0])


@dataclasses.dataclass(frozen=True, eq=False)
class Centerline:
    """An open B-spline centerline with an arclength parametrization (LPS mm).

    Build one with :func:`fit_centerline` or :func:`centerline_from_spline`.

    Attributes:
        spline: the curve, an :class:`aortaiga.splines.NURBS` (open, non-rational, 3D, LPS mm),
            parameter ``u`` over its domain, oriented from the aortic root to the distal end.
        length_mm: total arclength ``L`` (mm); stations ``s`` range over ``[0, L]``.
        residuals_mm: distance (mm) from each fitted input point to the curve, shape ``(P,)``
            (empty when built from a spline).
        knot_spacing_mm: the knot spacing used for the fit (``nan`` when built from a spline).
    """

    spline: object
    length_mm: float
    residuals_mm: Float[np.ndarray, " P"]
    knot_spacing_mm: float
    _host: HostSpline = dataclasses.field(repr=False)
    _u_table: np.ndarray = dataclasses.field(repr=False)
    _s_table: np.ndarray = dataclasses.field(repr=False)

    # --- parameter <-> arclength ------------------------------------------------------------
    def _derivatives(self, u, order: int) -> np.ndarray:
        """``C^(k)(u)`` for ``k = 0..order`` on the host: shape ``u.shape + (order + 1, 3)``."""
        return self._host.derivatives(u, order=order)

    def _speed(self, u):
        return np.linalg.norm(self._derivatives(u, 1)[..., 1, :], axis=-1)

    def _arclength_from_table(self, u: np.ndarray, with_speed: bool = False):
        """``s(u)`` by the table and a 10-point Gauss rule from its last node; with
        ``with_speed`` also ``|C'(u)|`` (one evaluation for both, for Newton)."""
        j = np.clip(np.searchsorted(self._u_table, u, side="right") - 1, 0, self._u_table.size - 2)
        u0 = self._u_table[j]
        half = 0.5 * (u - u0)
        nodes = u0[:, None] + half[:, None] * (_GL_NODES[None, :] + 1.0)
        if with_speed:
            nodes = np.concatenate([nodes, u[:, None]], axis=1)
        speed = self._speed(nodes)
        s = self._s_table[j] + half * (speed[:, :_GL_NODES.size] @ _GL_WEIGHTS)
        return (s, speed[:, -1]) if with_speed else s

    def parameter(self, s: Float[ArrayLike, " *stations"]) -> Float[np.ndarray, " *stations"]:
        """Spline parameter ``u`` at arclength ``s`` (mm), same shape as ``s``.

        Raises:
            GeometryError: ``s`` outside ``[0, length_mm]`` (beyond 1e-9 mm).
        """
        s = np.asarray(s, dtype=np.float64)
        flat = s.reshape(-1)
        tol = 1e-9 * max(1.0, self.length_mm)
        if flat.size and (np.min(flat) < -tol or np.max(flat) > self.length_mm + tol
                          or not np.all(np.isfinite(flat))):
            raise GeometryError(
                f"stations must lie in [0, {self.length_mm:.3f}] mm (the centerline's length), "
                f"got values in [{np.min(flat):.3f}, {np.max(flat):.3f}]"
            )
        flat = np.clip(flat, 0.0, self.length_mm)
        # Hermite start (du/ds = 1/|C'|), then Newton on s(u) - s = 0.
        u = np.interp(flat, self._s_table, self._u_table)
        lo, hi = self._u_table[0], self._u_table[-1]
        tol = 1e-13 * max(1.0, self.length_mm)
        for _ in range(4):
            s_u, speed = self._arclength_from_table(u, with_speed=True)
            if flat.size and np.max(np.abs(s_u - flat)) <= tol:
                break  # converged (each step squares the error)
            u = np.clip(u - (s_u - flat) / speed, lo, hi)
        return u.reshape(s.shape)

    # --- evaluation at stations -------------------------------------------------------------
    def points(self, s: Float[ArrayLike, " *stations"]) -> Float[np.ndarray, "*stations 3"]:
        """Centerline points at stations ``s`` (mm), shape ``s.shape + (3,)``, LPS mm."""
        return self._host.evaluate(self.parameter(s))

    def point(self, s: float) -> Float[np.ndarray, " 3"]:
        """One centerline point, shape ``(3,)``, LPS mm."""
        return self.points(np.asarray([s], dtype=np.float64))[0]

    def tangents(self, s: Float[ArrayLike, " *stations"]) -> Float[np.ndarray, "*stations 3"]:
        """Unit tangents (towards increasing ``s``) at stations ``s``, shape ``s.shape + (3,)``."""
        d = self._derivatives(self.parameter(s), 1)[..., 1, :]
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def tangent(self, s: float) -> Float[np.ndarray, " 3"]:
        """One unit tangent, shape ``(3,)``."""
        return self.tangents(np.asarray([s], dtype=np.float64))[0]

    def curvature(self, s: Float[ArrayLike, " *stations"]) -> Float[np.ndarray, " *stations"]:
        """Curvature ``kappa = |C' x C''| / |C'|^3`` (1/mm) at stations ``s``, shape ``s.shape``."""
        d = self._derivatives(self.parameter(s), 2)
        d1, d2 = d[..., 1, :], d[..., 2, :]
        return np.linalg.norm(np.cross(d1, d2), axis=-1) / np.linalg.norm(d1, axis=-1) ** 3

    def frames(
        self,
        s: Float[ArrayLike, " S"],
        reference: Float[ArrayLike, " 3"] | None = None,
        max_step_mm: float = 0.5,
    ) -> Float[np.ndarray, "S 3 3"]:
        """Rotation-minimizing frames at stations ``s`` (see :mod:`aortaiga.geometry.frames`).

        The double-reflection recursion runs from ``s = 0`` (the root, where the reference
        normal is fixed) over a grid with steps at most ``max_step_mm`` that contains every
        station, so frames at different stations of one call, or of calls with the same
        ``reference``, share one angular reference.

        Args:
            s: stations (mm), shape ``(S,)``, any order.
            reference: direction (LPS) projected on the root's normal plane to give ``e1``;
                ``None`` = patient anterior (see
                :func:`aortaiga.geometry.frames.default_reference_normal`).
            max_step_mm: largest step of the recursion grid (accuracy ``O(h^4)``).

        Returns:
            ``(S, 3, 3)``, columns ``(e1, e2, t)``.
        """
        s = np.atleast_1d(np.asarray(s, dtype=np.float64))
        n_grid = max(2, int(math.ceil(self.length_mm / float(max_step_mm))) + 1)
        grid = np.union1d(np.linspace(0.0, self.length_mm, n_grid), np.clip(s, 0, self.length_mm))
        # Merge near-duplicates so that no recursion step is degenerate.
        keep = np.concatenate([[True], np.diff(grid) > 1e-9 * max(1.0, self.length_mm)])
        grid = grid[keep]
        u = self.parameter(grid)
        d = self._derivatives(u, 1)
        f = double_reflection_frames(d[:, 0], d[:, 1], reference)
        idx = np.clip(np.searchsorted(grid, s - 1e-9 * max(1.0, self.length_mm)), 0, grid.size - 1)
        return f[idx]

    def sample(
        self,
        step_mm: float = 1.0,
    ) -> tuple[Float[np.ndarray, " M"], Float[np.ndarray, "M 3"]]:
        """Stations ``s`` every ``~step_mm`` from 0 to ``L`` (both ends included) and the points
        there: ``(s (M,), points (M, 3))`` — the rows of ``centerline.csv``."""
        if not (step_mm > 0 and math.isfinite(step_mm)):
            raise GeometryError(f"step_mm must be a positive number, got {step_mm!r}")
        n = max(2, int(math.ceil(self.length_mm / step_mm)) + 1)
        s = np.linspace(0.0, self.length_mm, n)
        return s, self.points(s)

    def stations(
        self,
        count: int | None = None,
        spacing_mm: float | None = None,
        margin_mm: float | tuple[float, float] = 0.0,
    ) -> Float[np.ndarray, " count"]:
        """Evenly spaced stations (mm) over ``[m0, L - m1]``, shape ``(count,)``, with
        ``margin_mm`` either one margin for both ends or ``(m0, m1)`` (root end, distal end).

        Give ``count`` or ``spacing_mm`` (the count is then ``floor(span / spacing) + 1``).
        """
        m = np.broadcast_to(np.asarray(margin_mm, dtype=np.float64), (2,))
        lo, hi = float(m[0]), self.length_mm - float(m[1])
        if hi <= lo:
            raise GeometryError(
                f"margin {margin_mm} mm leaves no room on a {self.length_mm:.2f} mm centerline"
            )
        if (count is None) == (spacing_mm is None):
            raise GeometryError("give exactly one of count or spacing_mm")
        if count is None:
            if not spacing_mm > 0:
                raise GeometryError(f"spacing_mm must be positive, got {spacing_mm!r}")
            count = int(math.floor((hi - lo) / spacing_mm + 1e-9)) + 1
        if int(count) < 2:
            raise GeometryError(f"at least 2 stations are needed, got {count}")
        return np.linspace(lo, hi, int(count))

    def closest(
        self,
        points: Float[ArrayLike, "K 3"],
    ) -> tuple[Float[np.ndarray, " K"], Float[np.ndarray, " K"]]:
        """Closest centerline point to each of ``points`` (LPS mm, ``(K, 3)``):
        ``(s (K,), distance_mm (K,))``. Dense search, then Newton on ``(C(u) - x) . C'(u) = 0``."""
        x = np.atleast_2d(np.asarray(points, dtype=np.float64))
        u = self._closest_parameter(x)
        s = self._arclength_from_table(u)
        return s, np.linalg.norm(self._host.evaluate(u) - x, axis=-1)

    def closest_points(self, points: Float[ArrayLike, "K 3"]) -> Float[np.ndarray, "K 3"]:
        """The closest centerline point (LPS mm) to each of ``points`` (``(K, 3)``): ``(K, 3)``,
        what ``points(closest(points)[0])`` gives, without the arclength round trip."""
        x = np.atleast_2d(np.asarray(points, dtype=np.float64))
        return self._host.evaluate(self._closest_parameter(x))

    def _closest_parameter(self, x: np.ndarray) -> np.ndarray:
        lo, hi = self._u_table[0], self._u_table[-1]
        n = max(64, int(self.length_mm / 0.5))
        ug = np.linspace(lo, hi, n)
        cg = self._host.evaluate(ug)
        # Nearest table point by k-d tree (the same argmin as a dense search, O(K log n)).
        u = ug[cKDTree(cg).query(x)[1]]
        todo = np.arange(u.size)  # Newton only where it still moves (at most 8 steps)
        for _ in range(8):
            d = self._derivatives(u[todo], 2)
            c, d1, d2 = d[:, 0] - x[todo], d[:, 1], d[:, 2]
            g = np.einsum("ij,ij->i", c, d1)
            h = np.einsum("ij,ij->i", d1, d1) + np.einsum("ij,ij->i", c, d2)
            step = np.where(h > 0, g / np.where(h > 0, h, 1.0), 0.0)
            new = np.clip(u[todo] - step, lo, hi)
            moved = np.abs(new - u[todo]) > 1e-14 * (hi - lo)
            u[todo] = new
            todo = todo[moved]
            if not todo.size:
                break
        return u

    def distance_to(self, points: Float[ArrayLike, "K 3"]) -> Float[np.ndarray, " K"]:
        """Distance (mm) from each of ``points`` (``(K, 3)``, LPS mm) to the curve, ``(K,)``."""
        return self.closest(points)[1]


def centerline_from_spline(
    spline,
    residuals_mm: Float[ArrayLike, " P"] | None = None,
    knot_spacing_mm: float = float("nan"),
) -> Centerline:
    """Wrap an open cubic (any degree) B-spline curve as a :class:`Centerline`, building its
    arclength table. The curve's parameter direction is the centerline's direction."""
    knots, cp, p = _spline_parts(spline)
    host = host_spline(spline)
    n = cp.shape[0]
    hi = knots[n]
    spans = np.unique(knots[p:n + 1])
    # Table nodes: every knot, each span split so that pieces are ~<= 1 mm long (the chord
    # length of 8 pieces per span, all spans in one evaluation).
    chords = np.linalg.norm(np.diff(host.evaluate(np.linspace(spans[:-1], spans[1:], 9, axis=-1)), axis=1),
                            axis=2).sum(axis=1)
    pieces = []
    for a, b, approx in zip(spans[:-1], spans[1:], chords):
        m = max(1, int(math.ceil(float(approx) / 1.0)))
        pieces.append(np.linspace(a, b, m + 1)[:-1])
    u_table = np.concatenate(pieces + [np.array([hi])])

    def gauss(a, b):  # 10-point Gauss-Legendre arclength of each piece [a, b]
        half = 0.5 * (b - a)
        nodes = a[:, None] + half[:, None] * (_GL_NODES[None, :] + 1.0)
        speed = np.linalg.norm(host.derivatives(nodes, order=1)[..., 1, :], axis=-1)
        return half * (speed @ _GL_WEIGHTS), speed.min() if speed.size else np.inf

    # The speed |C'| is not a polynomial (a square root), and near a sharp bend it varies too
    # fast for 10 nodes per millimetre: halve a piece until its rule agrees with that of its
    # halves to 1e-13 (adaptive Gauss-Legendre).
    a, b = u_table[:-1], u_table[1:]
    for _ in range(20):
        whole, vmin = gauss(a, b)
        if vmin < 1e-12:
            raise GeometryError("the centerline spline has a zero tangent (a cusp); refit it")
        mid = 0.5 * (a + b)
        halves = gauss(a, mid)[0] + gauss(mid, b)[0]
        bad = np.abs(whole - halves) > 1e-13 * np.maximum(halves, 1e-12)
        if not np.any(bad):
            break
        a, b = np.concatenate([a, mid[bad]]), np.concatenate([np.where(bad, mid, b), b[bad]])
        order = np.argsort(a)
        a, b = a[order], b[order]
    else:  # still splitting after 20 rounds: the rule on the last pieces
        whole = gauss(a, b)[0]
    u_table = np.concatenate([a, b[-1:]])
    s_table = np.concatenate([[0.0], np.cumsum(whole)])
    length = float(s_table[-1])
    if not length > 0:
        raise GeometryError("the centerline has zero length")
    res = np.zeros(0) if residuals_mm is None else np.asarray(residuals_mm, dtype=np.float64)
    return Centerline(spline, length, res, float(knot_spacing_mm), host, u_table, s_table)


def default_knot_spacing(radius_mm: float | None, path_length_mm: float, n_points: int) -> float:
    """Knot spacing (mm) of the centerline fit.

    The vessel radius when known: a centerline carries no detail shorter than the vessel is
    wide, while the aortic arch bends with a radius of several vessel radii, which a cubic with
    one knot per radius follows to ~1e-3 mm. Without a radius: four data points per span.
    """
    if radius_mm is not None:
        if not (radius_mm > 0 and math.isfinite(radius_mm)):
            raise GeometryError(f"radius_mm must be a positive number, got {radius_mm!r}")
        return float(radius_mm)
    return float(path_length_mm) * 4.0 / max(1, n_points - 1)


#: Default weight of the centerline's change-of-curvature energy (:func:`fit_centerline`).
DEFAULT_SMOOTHING = 1.0


def _least_squares_open(points, params, n_control, degree, smoothing):
    """Open least-squares B-spline fit (:func:`aortaiga.fitting.approximate_open`, knots by
    The NURBS Book eqs. 9.68-9.69) with the third-derivative energy of :func:`fit_centerline`.
    The ends are fitted like every other centroid (``fix_ends=False``): pinning the curve to
    the first and last noisy centroid would carry their noise into the end sections."""
    from ..fitting import OpenFitOptions, approximate_open

    p, spans = int(degree), int(n_control) - int(degree)
    # On u in [0, 1] with ~uniform knots, C''' = p (p-1) (p-2) spans^3 (third difference of
    # the control points) per span: this lambda makes the energy term smoothing times the mean
    # over the spans of |third difference|^2, against the mean squared residual.
    lam = None if not smoothing or p < 3 else (
        float(smoothing) / (p * (p - 1) * (p - 2)) ** 2 / float(spans) ** 6)
    try:
        options = OpenFitOptions(fix_ends=False, n_project=0, smoothing_order=2 if lam is None else 3,
                                 bucket=True)  # centroid counts vary per scan
        fit = approximate_open(np.asarray(points), int(n_control), degree=p,
                               parameters=np.asarray(params), smoothing=lam, options=options)
    except FittingError as exc:
        raise GeometryError(f"centerline fit failed: {exc}") from None
    return fit.curve()


def _distinct_centroids(path_lps, degree: int) -> np.ndarray:
    """The centroids ``(P, 3)`` as float64 without consecutive duplicates; at least
    ``degree + 2`` of them, finite."""
    x = np.asarray(path_lps, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3:
        raise GeometryError(f"centroids must have shape (P, 3) (LPS mm), got {x.shape}")
    if not np.all(np.isfinite(x)):
        raise GeometryError("centroids contain NaN or infinite values; drop failed slices first")
    if x.shape[0]:
        keep = np.concatenate([[True], np.linalg.norm(np.diff(x, axis=0), axis=1) > 1e-9])
        x = x[keep]
    p = degree
    if x.shape[0] < p + 2:
        raise GeometryError(
            f"a centerline needs at least {p + 2} distinct centroids for a degree-{p} fit, got "
            f"{x.shape[0]}; track more slices"
        )
    return x


def _control_count(n_centroids: int, length: float, degree: int, radius_mm, knot_spacing_mm,
                   n_control) -> tuple[int, float]:
    """``(n_control, knot spacing mm)`` of the fit: the given count (spacing NaN), or one
    control point per knot spacing along the path plus the degree, at most half the
    centroids."""
    p = degree
    if n_control is None:
        h = knot_spacing_mm if knot_spacing_mm is not None else default_knot_spacing(
            radius_mm, length, n_centroids)
        if not (h > 0 and math.isfinite(h)):
            raise GeometryError(f"knot_spacing_mm must be a positive number, got {h!r}")
        n_control = int(math.ceil(length / h)) + p
        n_control = max(p + 1, min(n_control, n_centroids // 2 if n_centroids >= 2 * (p + 1) else p + 1))
        return n_control, h
    n_control = int(n_control)
    if not (p < n_control <= n_centroids):
        raise GeometryError(
            f"n_control must satisfy {p} < n_control <= {n_centroids} (the number of centroids)"
        )
    return n_control, float("nan")


def _smoothed_chord_parameters(x: np.ndarray, chord: np.ndarray) -> np.ndarray:
    """Chord-length parameters in ``[0, 1]`` of a lightly smoothed path ``(P,)``: the raw
    chords ``chord`` ``(P - 1,)`` of noisy centroids zig-zag."""
    if x.shape[0] >= 5:
        sm = x.copy()
        sm[1:-1] = 0.25 * x[:-2] + 0.5 * x[1:-1] + 0.25 * x[2:]
        c = np.linalg.norm(np.diff(sm, axis=0), axis=1)
        if np.min(c) <= 0:
            c = chord
    else:
        c = chord
    params = np.concatenate([[0.0], np.cumsum(c)]) / np.sum(c)
    params[-1] = 1.0  # exactly, whatever the rounding of the sum
    return params


def fit_centerline(
    path_lps: Float[ArrayLike, "P 3"],

    *,
    radius_mm: float | None = None,
    knot_spacing_mm: float | None = None,
    n_control: int | None = None,
    degree: int = 3,
    parameter_corrections: int = 3,
    smoothing: float = DEFAULT_SMOOTHING,
) -> Centerline:
    """Fit a smooth open B-spline centerline to ordered lumen centroids by least squares.

    The fit minimizes the mean squared distance of the centroids plus ``smoothing`` times the
    mean, over the knot spans, of the squared third difference of the control points: the
    continuous form of a P-spline penalty (Eilers & Marx 1996), the third-derivative energy of
    :func:`aortaiga.fitting.approximate_open` with ``smoothing_order=3``. The third
    derivative and not the second, so that the arch's curvature is not flattened; what it
    damps is curvature that changes within one span: the hook a free end makes after the last
    few centroids (the tracker's last planes, biased by its stop), which tilts the end
    sections against their neighbours and creases the loft there, and the wobble of the
    tangent through the arch, which tilts neighbouring sections against each other (measured
    in docs/architecture.md and docs/volumes.md). ``smoothing`` is dimensionless: 1 weighs a third difference of ``d`` mm in every
    span like a residual of ``d`` mm at every centroid.

    Args:
        path_lps: centroids ordered from the aortic root (ascending end) to the distal
            descending end, LPS mm, shape ``(P, 3)``. Consecutive duplicates are dropped.
        radius_mm: typical vessel radius (mm); sets the default knot spacing (see
            :func:`default_knot_spacing`).
        knot_spacing_mm: knot spacing (mm) overriding the default.
        n_control: number of control points overriding both (``degree < n_control <= P``).
        degree: polynomial degree (3 = cubic).
        parameter_corrections: rounds of projecting the centroids onto the fit and refitting.
        smoothing: weight of the change-of-curvature energy (``>= 0``; 0 is plain least
            squares; ignored below degree 3).

    Returns:
        The :class:`Centerline`, oriented like ``path_lps`` (root first), with
        ``residuals_mm`` the distance of every centroid from the curve.

    Raises:
        GeometryError: fewer than ``degree + 2`` distinct centroids, non-finite values, a path
            with no extent, or a failed fit.
    """
    if not (math.isfinite(float(smoothing)) and float(smoothing) >= 0):
        raise GeometryError(f"smoothing must be a finite number >= 0, got {smoothing!r}")
    p = int(degree)
    x = _distinct_centroids(path_lps, p)
    chord = np.linalg.norm(np.diff(x, axis=0), axis=1)
    length = float(np.sum(chord))
    extent = float(np.max(np.linalg.norm(x - x.mean(axis=0), axis=1)))
    if extent < 1e-6 or length < 1e-6:
        raise GeometryError("the centroids all coincide; the path is degenerate")
    n_control, h = _control_count(x.shape[0], length, p, radius_mm, knot_spacing_mm, n_control)
    params = _smoothed_chord_parameters(x, chord)
    spline = _least_squares_open(x, params, n_control, p, smoothing)
    cl = centerline_from_spline(spline)
    for _ in range(int(parameter_corrections)):
        u = cl._closest_parameter(x)
        lo, hi = cl._u_table[0], cl._u_table[-1]
        u = (u - lo) / (hi - lo)
        u[0], u[-1] = 0.0, 1.0
        if np.any(np.diff(u) <= 0):
            break  # projections out of order (a hairpin in the noise): keep the previous fit
        spline = _least_squares_open(x, u, n_control, p, smoothing)
        cl = centerline_from_spline(spline)
    res = cl.distance_to(x)
    return centerline_from_spline(spline, residuals_mm=res, knot_spacing_mm=h)
