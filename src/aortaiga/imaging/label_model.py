"""The shape of a real aorta from a binary label: the truth a label-driven phantom is drawn from.

A segmentation label (e.g. a thoracic-aorta label with its supra-aortic branches, and the left
ventricle it opens into) is turned, once, into what an image generator and its metrics need, all
in the label's own LPS millimetres:

* the **truth wall**: the 0.5 level of the label smoothed by a Gaussian of ``smoothing_mm``
  (``phi``); near the wall the signed distance is ``-sigma * Phi^-1(phi)`` (exact for a plane
  smoothed by a Gaussian, and exactly 0 on the level itself), and the wall mesh is the marching
  cubes of ``phi`` at 0.5;
* the **aorta proper**: the stack of the label's sections perpendicular to the centerline, each
  opened in its plane by a disc of half its radius (which cuts branch stubs), as polar radius
  profiles; what lies more than 1.5 mm outside it belongs to the branches (a 3D opening cannot
  separate them: the brachiocephalic trunk is as thick as the abdominal aorta);
* the **centerline** from the root (where the label meets the ventricle) to the distal end (the
  label's lowest part): a minimal path through the inscribed-distance map, smoothed, then
  re-centred on the sections of the aorta proper perpendicular to it, with the equivalent
  radius ``sqrt(area / pi)`` of each section;
* the **branches**: their ostium (centre of the branch where it leaves the aorta proper), the
  branch direction there, its diameter a little downstream and the ostium's arclength;
* the **segments** (ascending: root to the first supra-aortic branch; arch: to 1.5 diameters past
  the last; descending: beyond).

Coarse fields (signed distances to the label and the ventricle) sit on a 2 mm grid; the smoothed label sits on the label's own grid, cropped to the aorta.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import NamedTuple

import numpy as np
from scipy import ndimage
from scipy.interpolate import make_smoothing_spline
from scipy.spatial import cKDTree

from ..errors import InputError
from .volume import Volume, apply_affine

__all__ = ["Field", "BranchTruth", "LabelAnatomy", "label_anatomy", "load_label_anatomy"]

_COARSE_MM = 2.0
_STEP_MM = 0.25


@dataclasses.dataclass(frozen=True, eq=False)
class Field:
    """A scalar field on a regular grid: ``values`` (n0, n1, n2) and ``affine`` (index -> LPS
    mm). Sampled by trilinear interpolation; ``outside`` is the value off the grid."""

    values: np.ndarray
    affine: np.ndarray
    outside: float = 0.0

    @functools.cached_property
    def _inverse(self) -> np.ndarray:
        return np.linalg.inv(self.affine)

    def index(self, points: np.ndarray) -> np.ndarray:
        return apply_affine(self._inverse, points)

    def __call__(self, points) -> np.ndarray:
        """Values at ``(N, 3)`` LPS points (trilinear), ``(N,)`` float64."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        idx = self.index(p)
        return ndimage.map_coordinates(self.values, idx.T, order=1, mode="constant", cval=self.outside).astype(np.float64)

    def gradient(self, points, h_mm: float | None = None) -> np.ndarray:
        """Central-difference gradient (per mm, LPS) at ``(N, 3)`` points, ``(N, 3)``."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        h = float(np.min(np.linalg.norm(self.affine[:3, :3], axis=0))) if h_mm is None else h_mm
        g = np.empty_like(p)
        for k in range(3):
            e = np.zeros(3)
            e[k] = h
            g[:, k] = (self(p + e) - self(p - e)) / (2 * h)
        return g

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """LPS bounding box ``(lo, hi)`` of the grid's voxel centres."""
        n = np.asarray(self.values.shape) - 1
        corners = np.array([[a, b, c] for a in (0, n[0]) for b in (0, n[1]) for c in (0, n[2])], float)
        pts = corners @ self.affine[:3, :3].T + self.affine[:3, 3]
        return pts.min(axis=0), pts.max(axis=0)


@dataclasses.dataclass(frozen=True)
class BranchTruth:
    """A branch leaving the aorta (LPS mm): ``origin`` the centre of the ostium, ``direction``
    the unit direction of the branch there, ``diameter_mm`` its diameter ~8 mm downstream,
    ``s_mm`` the arclength of the ostium's closest aortic centerline point."""

    name: str
    origin: np.ndarray
    direction: np.ndarray
    diameter_mm: float
    s_mm: float


@dataclasses.dataclass(frozen=True, eq=False)
class LabelAnatomy:
    """A real aorta's shape from its label, in the label's LPS mm (see module docstring).

    Attributes:
        phi: the smoothed aorta label (values in [0, 1], the wall at 0.5), on the label's grid.
        phi_ventricle: the smoothed ventricle label minus the aorta, or None.
        sigma_mm: the smoothing's standard deviation (mm).
        d_label: coarse signed distance (mm, negative inside) to the label (0.5 level).
        proper: the aorta proper (:class:`ProperTube`: the label without its branches).
        d_ventricle: coarse signed distance to the ventricle, or None.
        centerline: ``(n, 3)`` root -> distal end, every 0.25 mm; ``arclength (n,)``;
            ``radius (n,)`` equivalent radius of the perpendicular sections (mm);
            ``tangent (n, 3)``.
        segment_ranges: ``{"ascending"|"arch"|"descending": (s0, s1)}``.
        branches: tuple of :class:`BranchTruth`, ordered by ``s_mm``.
        mesh_vertices, mesh_faces: the truth wall (0.5 level of ``phi``), ``(V, 3)`` LPS mm and
            ``(F, 3)``.
        vertex_branch: ``(V,)`` bool, the vertex lies on a branch (more than 1.5 mm outside the
            aorta proper).
        path_start_mm: arclength where the evaluated path starts: the centerline 5 mm clear of
            the ventricle (the sinuses are on the path, the annulus is not).
        bounds: ``(lo, hi)`` LPS box of the label's grid (the field the label was drawn in).
        stj_mm: arclength of the sinotubular junction: the narrowest section within 25 mm above
            the widest of the first 30 mm (the sinuses); the aortic root lies below it, the
            ascending aorta above.
    """

    phi: Field
    phi_ventricle: Field | None
    sigma_mm: float
    d_label: Field
    proper: ProperTube
    d_ventricle: Field | None
    centerline: np.ndarray
    arclength: np.ndarray
    radius: np.ndarray
    tangent: np.ndarray
    segment_ranges: dict
    branches: tuple
    mesh_vertices: np.ndarray
    mesh_faces: np.ndarray
    vertex_branch: np.ndarray
    path_start_mm: float
    bounds: tuple
    stj_mm: float = float("nan")

    def signed_distance_near_wall(self, points) -> np.ndarray:
        """Signed distance (mm, negative inside) from ``phi`` by the inverse-Gaussian profile,
        accurate within ~3 sigma of the wall (farther, it saturates at +-4 sigma)."""
        from scipy.special import ndtri

        phi = np.clip(self.phi(points), 3e-5, 1 - 3e-5)
        return -self.sigma_mm * ndtri(phi)

    def closest_s(self, points) -> np.ndarray:
        """Arclength of the closest centerline sample of ``(N, 3)`` points."""
        _, i = self._tree.query(np.asarray(points, dtype=np.float64).reshape(-1, 3))
        return self.arclength[i]

    @functools.cached_property
    def _tree(self):
        return cKDTree(self.centerline)

    def segment_at(self, s) -> np.ndarray:
        """Segment code (0 ascending, 1 arch, 2 descending) at arclength ``s``."""
        s = np.asarray(s, dtype=np.float64)
        a1 = self.segment_ranges["ascending"][1]
        r1 = self.segment_ranges["arch"][1]
        return np.where(s < a1, 0, np.where(s <= r1, 1, 2)).astype(np.int8)


# ---------------------------------------------------------------------------------------------
# construction
# ---------------------------------------------------------------------------------------------
def _crop(mask: np.ndarray, margin: int) -> tuple[slice, slice, slice]:
    idx = np.argwhere(mask)
    lo = np.maximum(idx.min(axis=0) - margin, 0)
    hi = np.minimum(idx.max(axis=0) + margin + 1, np.asarray(mask.shape))
    return tuple(slice(int(a), int(b)) for a, b in zip(lo, hi))


def _sub_affine(affine: np.ndarray, sl) -> np.ndarray:
    out = affine.copy()
    out[:3, 3] = affine[:3, :3] @ np.array([s.start for s in sl], float) + affine[:3, 3]
    return out


def _smoothed(mask: np.ndarray, affine: np.ndarray, sigma_mm: float, margin_vox: int) -> Field:
    sl = _crop(mask, margin_vox)
    sp = np.linalg.norm(affine[:3, :3], axis=0)
    phi = ndimage.gaussian_filter(mask[sl].astype(np.float32), sigma_mm / sp, mode="constant")
    return Field(phi, _sub_affine(affine, sl), 0.0)


def _coarse_grid(lo: np.ndarray, hi: np.ndarray, step: float) -> tuple[np.ndarray, tuple[int, int, int]]:
    n = np.ceil((hi - lo) / step).astype(int) + 1
    aff = np.eye(4)
    aff[:3, :3] *= step
    aff[:3, 3] = lo
    return aff, tuple(int(v) for v in n)


def _grid_points(affine: np.ndarray, shape) -> np.ndarray:
    idx = np.indices(shape).reshape(3, -1).T.astype(np.float64)
    return idx @ affine[:3, :3].T + affine[:3, 3]


def _signed_edt(inside: np.ndarray, step: float) -> np.ndarray:
    """Signed distance (mm, negative inside) of a binary grid, to the boundary halfway between
    inside and outside voxel centres."""
    out = ndimage.distance_transform_edt(~inside) * step
    ins = ndimage.distance_transform_edt(inside) * step
    return np.where(inside, -(ins - 0.5 * step), out - 0.5 * step).astype(np.float32)


def _smooth_curve(points: np.ndarray, lam_mm: float = 8.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A smoothing spline through a polyline, resampled every ``_STEP_MM`` of arclength:
    ``(points, arclength, unit tangents)``."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-9])
    points = points[keep]
    t = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    splines = [make_smoothing_spline(t, points[:, k], lam=lam_mm**3) for k in range(3)]
    fine_t = np.linspace(0.0, t[-1], int(np.ceil(t[-1] / 0.05)) + 1)
    fine = np.stack([sp(fine_t) for sp in splines], axis=1)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(fine, axis=0), axis=1))])
    s = np.arange(0.0, arc[-1], _STEP_MM)
    tt = np.interp(s, arc, fine_t)
    pts = np.stack([sp(tt) for sp in splines], axis=1)
    tan = np.stack([sp.derivative()(tt) for sp in splines], axis=1)
    tan /= np.linalg.norm(tan, axis=1, keepdims=True)
    arc2 = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    return pts, arc2, tan


def _minimal_path(inside: np.ndarray, depth: np.ndarray, start: np.ndarray, end: np.ndarray) -> np.ndarray:
    """Index path through ``inside`` from ``start`` to ``end`` (indices) minimizing the
    integral of ``1 / depth^2`` (it keeps to the medial axis)."""
    from skimage.graph import route_through_array

    cost = np.where(inside, 1.0 / (np.maximum(depth, 0.25) ** 2), np.inf)
    path, _ = route_through_array(cost, tuple(int(v) for v in start), tuple(int(v) for v in end),
                                  fully_connected=True, geometric=True)
    return np.asarray(path, dtype=np.float64)


def _frame(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.array([1.0, 0.0, 0.0]) if abs(t[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(t, a)
    u /= np.linalg.norm(u)
    return u, np.cross(t, u)


_N_RAYS = 36


def _section(phi: Field, centre, t, half_mm: float, step: float, open_frac: float = 0.0):
    """The section of ``{phi >= 0.5}`` in the plane (centre, normal t): the component at the
    centre, optionally opened by a disc of ``open_frac`` times its equivalent radius (cuts
    branch stubs). Returns ``(centroid (3,) LPS mm, area mm^2, profile (36,) mm)``, the profile
    being the component's extent from the centroid along rays at ``atan2(w, u)`` angles of the
    plane's frame (:func:`_frame`); ``(None, 0, None)`` if there is no section."""
    u, w = _frame(t)
    a = np.arange(-half_mm, half_mm + 1e-9, step)
    P = centre + a[:, None, None] * u + a[None, :, None] * w
    vals = phi(P.reshape(-1, 3)).reshape(len(a), len(a))
    m = vals >= 0.5
    lab, n = ndimage.label(m)
    c = len(a) // 2
    if n == 0:
        return None, 0.0, None
    k = lab[c, c]
    if k == 0:
        dist = ndimage.distance_transform_edt(lab == 0, return_indices=True)[1]
        k = lab[tuple(dist[:, c, c])]
    comp = lab == k
    if open_frac > 0:
        r = np.sqrt(comp.sum() / np.pi)
        rad = max(1.0, open_frac * r)
        # opening by a disc through two distance maps (a large structuring element is slow)
        core = ndimage.distance_transform_edt(comp) > rad
        comp = (ndimage.distance_transform_edt(~core) <= rad) & comp
        lab2, n2 = ndimage.label(comp)
        if n2 == 0:
            return None, 0.0, None
        if n2 > 1:
            sizes = ndimage.sum(comp, lab2, range(1, n2 + 1))
            comp = lab2 == 1 + int(np.argmax(sizes))
    ij = np.argwhere(comp).mean(axis=0)
    cen = centre + (ij[0] - c) * step * u + (ij[1] - c) * step * w
    theta = np.arange(_N_RAYS) * (2 * np.pi / _N_RAYS)
    rr = np.arange(0.0, half_mm * 1.5, 0.5 * step) / step
    ri = np.rint(ij[0] + rr[None, :] * np.cos(theta)[:, None]).astype(int)
    ci = np.rint(ij[1] + rr[None, :] * np.sin(theta)[:, None]).astype(int)
    ok = (ri >= 0) & (ri < len(a)) & (ci >= 0) & (ci < len(a))
    hit = np.zeros(ri.shape, bool)
    hit[ok] = comp[ri[ok], ci[ok]]
    last = len(rr) - 1 - np.argmax(hit[:, ::-1], axis=1)
    profile = np.where(hit.any(axis=1), rr[last] * step + 0.5 * step, 0.0)
    return cen, float(comp.sum()) * step * step, profile


def _recentre(phi: Field, pts: np.ndarray, tan: np.ndarray, r_guess: float, every_mm: float = 2.0):
    """Centroids, areas and polar profiles of the aorta-proper sections perpendicular to the
    path, every ``every_mm`` (NaN area where there is no section)."""
    idx = np.arange(0, len(pts), max(1, int(round(every_mm / _STEP_MM))))
    cents, areas, profiles = [], [], []
    for i in idx:
        cen, area, prof = _section(phi, pts[i], tan[i], 2.2 * r_guess, 0.4, open_frac=0.5)
        if cen is None:
            cen, area, prof = pts[i], np.nan, np.zeros(_N_RAYS)
        cents.append(cen)
        areas.append(area)
        profiles.append(prof)
    return np.array(cents), np.array(areas), np.array(profiles)


def _without_bumps(profiles: np.ndarray, width_deg: float = 90.0, tol_mm: float = 1.0) -> np.ndarray:
    """Polar profiles ``(S, 36)`` with outward bumps narrower than ``width_deg`` (the flared
    base of a branch that the in-plane opening kept) clipped to the circular running median
    plus ``tol_mm``: the aorta proper is a smooth tube across an ostium."""
    from scipy.ndimage import median_filter

    k = int(round(width_deg / (360.0 / _N_RAYS))) | 1
    med = median_filter(profiles, size=(1, k), mode="wrap")
    return np.minimum(profiles, med + tol_mm)


@dataclasses.dataclass(frozen=True, eq=False)
class ProperTube:
    """The aorta proper as stacked sections: station centres ``(S, 3)``, unit normals
    ``(S, 3)`` and polar profiles ``(S, 36)`` (mm, :func:`_section`). A point's *excess* is how
    far (mm) it lies radially beyond the profile of its closest station, or axially beyond an
    end station: > 0 outside the aorta proper (in a branch, or past an end)."""

    centres: np.ndarray
    normals: np.ndarray
    profiles: np.ndarray

    @functools.cached_property
    def _tree(self):
        return cKDTree(self.centres)

    @functools.cached_property
    def _frames(self):
        return np.array([_frame(v) for v in self.normals])  # (S, 2, 3)

    def excess(self, points, open_end: bool = False) -> np.ndarray:
        """``(N,)`` excess (mm) of ``(N, 3)`` points (mm, in the label's own frame, before the
        phantom's warp). ``open_end``: past the
        last (distal) station only the radial excess counts -- the label's lumen runs on there
        to where the label volume was cut, a radius or so beyond the centerline's last
        station (:func:`_root_to_end_path` ends it at the deepest point), and that lumen is the
        aorta, not a branch. The root's end stays closed: the ventricle lies beyond it."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        _, j = self._tree.query(p)
        d = p - self.centres[j]
        t = self.normals[j]
        along = np.einsum("ij,ij->i", d, t)
        radial = d - along[:, None] * t
        uw = self._frames
        x = np.einsum("ij,ij->i", radial, uw[j, 0])
        y = np.einsum("ij,ij->i", radial, uw[j, 1])
        rho = np.hypot(x, y)
        th = np.mod(np.arctan2(y, x), 2 * np.pi) * (_N_RAYS / (2 * np.pi))
        k0 = np.floor(th).astype(int) % _N_RAYS
        f = th - np.floor(th)
        R = (1 - f) * self.profiles[j, k0] + f * self.profiles[j, (k0 + 1) % _N_RAYS]
        ex = rho - R
        end = len(self.centres) - 1
        ex = np.where(j == 0, np.maximum(ex, -along), ex)
        if not open_end:
            ex = np.where(j == end, np.maximum(ex, along), ex)
        return ex


def _branches(inside: np.ndarray, aff: np.ndarray, phi: Field, proper: ProperTube, tree, arclength) -> list[BranchTruth]:
    """Components of the (coarse) label more than 1.5 mm outside the aorta proper that reach
    more than 6 mm from it: the branches (unnamed, ordered by the arclength of the ostium)."""
    idx = np.argwhere(inside)
    pts = idx @ aff[:3, :3].T + aff[:3, 3]
    ex = proper.excess(pts)
    cand = np.zeros(inside.shape, bool)
    cand[tuple(idx[ex > 1.5].T)] = True
    exf = np.zeros(inside.shape)
    exf[tuple(idx.T)] = ex
    lab, n = ndimage.label(cand)
    step = float(np.linalg.norm(aff[:3, 0]))
    out = []
    for k in range(1, n + 1):
        comp = lab == k
        dv = exf[comp]
        if dv.max() < 6.0 or comp.sum() * step**3 < 250.0:
            continue
        cp = np.argwhere(comp) @ aff[:3, :3].T + aff[:3, 3]
        base, down = cp[dv < 4.0], cp[(dv >= 7.0) & (dv <= 14.0)]
        if len(base) == 0 or len(down) == 0:
            continue
        origin = base.mean(axis=0)
        direction = down.mean(axis=0) - origin
        direction /= np.linalg.norm(direction)
        _, area, _ = _section(phi, origin + 8.0 * direction, direction, 14.0, 0.3)
        _, i = tree.query(origin)
        out.append(BranchTruth("", origin, direction, 2.0 * float(np.sqrt(area / np.pi)), float(arclength[i])))
    out.sort(key=lambda b: b.s_mm)
    return out


def _name_branches(branches: list[BranchTruth], length: float) -> tuple[BranchTruth, ...]:
    """Supra-aortic branches (not at the path's ends) named in order when there are three."""
    supra = [b for b in branches if 10.0 < b.s_mm < length - 10.0 and b.direction[2] > 0.0]
    names = ("brachiocephalic", "left_common_carotid", "left_subclavian")
    named = []
    for i, b in enumerate(supra):
        name = names[i] if len(supra) == 3 else f"branch_{i + 1}"
        named.append(dataclasses.replace(b, name=name))
    return tuple(named)


def _sinotubular_junction(arc: np.ndarray, r: np.ndarray, s_first_branch: float) -> float:
    """The sinotubular junction: the narrowest section within 25 mm above the widest of the
    first 30 mm of the root (the sinuses of Valsalva), below the first branch."""
    first = np.flatnonzero(arc <= min(30.0, s_first_branch))
    if len(first) < 2:
        return float(arc[0])
    i_sinus = first[int(np.argmax(r[first]))]
    above = np.flatnonzero((arc > arc[i_sinus]) & (arc <= min(arc[i_sinus] + 25.0, s_first_branch)))
    if len(above) == 0:
        return float(arc[i_sinus])
    return float(arc[above[int(np.argmin(r[above]))]])


def _extend_to_valve(phi: Field, pts, tan, r_guess: float):
    """Prolong the centerline straight below its root end down to the label's end (the valve
    plane: where the section has shrunk below 40 % of the root's), which the minimal path,
    drawn between the deepest points, stops short of."""
    _, a0, _ = _section(phi, pts[0], tan[0], 2.2 * r_guess, 0.4)
    extra = []
    for k in range(1, 200):
        p = pts[0] - k * _STEP_MM * tan[0]
        if phi(p[None])[0] < 0.5:
            break
        _, a, _ = _section(phi, p, tan[0], 2.2 * r_guess, 0.4) if k % 4 == 0 else (None, a0, None)
        if a < 0.4 * a0:
            break
        extra.append(p)
    if not extra:
        return pts, np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))]), tan
    new = np.concatenate([np.array(extra[::-1]), pts])
    t = np.concatenate([np.repeat(tan[:1], len(extra), axis=0), tan])
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(new, axis=0), axis=1))])
    return new, arc, t


def _label_masks(aorta: Volume, ventricle: Volume | None) -> tuple[np.ndarray, np.ndarray]:
    """``(aorta mask, ventricle mask less the aorta)``, checked."""
    if ventricle is None:
        raise InputError("label_anatomy needs the ventricle label to find the aortic root")
    if aorta.shape != ventricle.shape or not np.allclose(aorta.affine, ventricle.affine, atol=1e-6):
        raise InputError("the aorta and ventricle labels must share one grid (shape and affine)")
    M = np.asarray(aorta.array) > 0
    V = (np.asarray(ventricle.array) > 0) & ~M
    if M.sum() < 1000 or V.sum() < 1000:
        raise InputError("the aorta or ventricle label is (nearly) empty")
    return M, V


class _CoarseLabel(NamedTuple):
    """The smoothed labels on a coarse grid (``affine``, ``shape``) over the label's field:
    inside the aorta, signed distances to the aorta and the ventricle (mm), the depth inside
    the aorta; ``bounds`` the label volume's LPS box."""

    affine: np.ndarray
    shape: tuple
    inside: np.ndarray
    d_label: np.ndarray
    d_vent: np.ndarray
    depth: np.ndarray
    bounds: tuple


def _coarse_label(aorta: Volume, phi: Field, phi_v: Field) -> _CoarseLabel:
    n = np.asarray(aorta.shape) - 1
    corners = np.array([[a, b, c] for a in (0, n[0]) for b in (0, n[1]) for c in (0, n[2])], float)
    cpts = corners @ aorta.affine[:3, :3].T + aorta.affine[:3, 3]
    bounds = (cpts.min(axis=0), cpts.max(axis=0))
    lo_a, hi_a = phi.bounds
    lo_v, hi_v = phi_v.bounds
    lo = np.maximum(np.minimum(lo_a, lo_v) - 60.0, bounds[0])
    hi = np.minimum(np.maximum(hi_a, hi_v) + 60.0, bounds[1])
    caff, cshape = _coarse_grid(lo, hi, _COARSE_MM)
    P = _grid_points(caff, cshape)
    inside = (phi(P) >= 0.5).reshape(cshape)
    in_v = (phi_v(P) >= 0.5).reshape(cshape)
    del P
    d_label = _signed_edt(inside, _COARSE_MM)
    d_vent = _signed_edt(in_v, _COARSE_MM)
    depth = np.maximum(-d_label, 0.0)
    return _CoarseLabel(caff, cshape, inside, d_label, d_vent, depth, bounds)


def _root_to_end_path(c: _CoarseLabel) -> np.ndarray:
    """LPS points of the minimal path through the label from the root (label points touching
    the ventricle) to the distal end (the label's lowest 6 mm), between the deepest points."""
    inside, depth, caff, cshape = c.inside, c.depth, c.affine, c.shape
    touch = inside & (c.d_vent < 3.0)
    if not touch.any():
        raise InputError("the aorta label does not touch the ventricle label: no aortic root")
    root = np.argwhere(touch).mean(axis=0)
    pts_in = np.argwhere(inside)
    z = pts_in @ caff[:3, :3].T[:, 2] + caff[2, 3]
    low = pts_in[z <= z.min() + 6.0]
    end = low.mean(axis=0)

    def snap(ix):
        ix = np.clip(np.rint(ix).astype(int), 0, np.asarray(cshape) - 1)
        win = tuple(slice(max(0, v - 4), v + 5) for v in ix)
        sub = np.where(inside[win], depth[win], -1.0)
        k = np.unravel_index(int(np.argmax(sub)), sub.shape)
        return np.array([w.start + kk for w, kk in zip(win, k)])

    path_idx = _minimal_path(inside, depth / _COARSE_MM, snap(root), snap(end))
    return path_idx @ caff[:3, :3].T + caff[:3, 3]


def _centred_centerline(phi: Field, path: np.ndarray, c: _CoarseLabel):
    """The centerline re-centred on the smoothed label's sections, prolonged to the valve:
    ``(points, arclength, tangents, proper tube, equivalent radius)``."""
    pts, arc, tan = _smooth_curve(path, lam_mm=10.0)
    r_guess = float(np.max(Field(c.depth, c.affine)(pts))) + 4.0
    # re-centre twice on the sections of the smoothed label (branch stubs opened away)
    for _ in range(2):
        cents, areas, _ = _recentre(phi, pts, tan, r_guess)
        good = np.isfinite(areas)
        pts, arc, tan = _smooth_curve(cents[good], lam_mm=6.0)
    pts, arc, tan = _extend_to_valve(phi, pts, tan, r_guess)
    every = 1.0
    cents, areas, profiles = _recentre(phi, pts, tan, r_guess, every_mm=every)
    st = np.arange(0, len(pts), int(round(every / _STEP_MM)))
    good = np.isfinite(areas) & (areas > 0)
    proper = ProperTube(pts[st][good], tan[st][good], _without_bumps(profiles[good]))
    r_eq = np.sqrt(np.interp(arc, arc[st][good], areas[good]) / np.pi)
    r_eq = ndimage.gaussian_filter1d(ndimage.median_filter(r_eq, size=41, mode="nearest"), 16.0, mode="nearest")
    return pts, arc, tan, proper, r_eq


def label_anatomy(aorta: Volume, ventricle: Volume | None = None, smoothing_mm: float = 1.0) -> LabelAnatomy:
    """Analyse an aorta label (and optionally its ventricle label) -- see module docstring.

    Args:
        aorta: binary label volume of the aortic lumen (any non-zero value is inside), LPS mm;
            the aorta must run from the root (touching ``ventricle``) to a distal end below it.
        ventricle: binary label of the left ventricle on the same grid (required: where the
            aorta label touches it is the aortic root).
        smoothing_mm: standard deviation of the Gaussian whose 0.5 level is the truth wall.

    Raises:
        InputError: an empty label, a missing or misplaced ventricle, no path from the root to
            the distal end, or grids that differ.
    """
    M, V = _label_masks(aorta, ventricle)
    sp = aorta.spacing
    sigma = float(smoothing_mm)
    margin = int(np.ceil(6 * sigma / sp.min())) + 2
    phi = _smoothed(M, aorta.affine, sigma, margin)
    phi_v = _smoothed(V, aorta.affine, sigma, margin)
    c = _coarse_label(aorta, phi, phi_v)
    pts, arc, tan, proper, r_eq = _centred_centerline(phi, _root_to_end_path(c), c)
    found = _branches(c.inside, c.affine, phi, proper, cKDTree(pts), arc)
    branches = _name_branches(found, float(arc[-1]))
    if len(branches) == 0:
        raise InputError("no supra-aortic branch found in the label: cannot tell ascending aorta, arch and descending apart")
    s_first, last = branches[0].s_mm, branches[-1]
    s_isthmus = last.s_mm + 1.5 * last.diameter_mm
    seg = {"ascending": (0.0, float(s_first)), "arch": (float(s_first), float(s_isthmus)),
           "descending": (float(s_isthmus), float(arc[-1]))}
    # the evaluated path starts 5 mm above the valve plane (the centerline 5 mm clear of the
    # ventricle): the sinuses are in it, the annulus, where the lumen opens, is not
    dv_cl = Field(c.d_vent, c.affine, 1e3)(pts)
    clear = np.flatnonzero((dv_cl >= 5.0) & (arc < s_first))
    path_start = float(arc[clear[0]]) if len(clear) else 0.0

    from skimage.measure import marching_cubes

    verts, faces, _, _ = marching_cubes(phi.values, 0.5)
    verts = verts @ phi.affine[:3, :3].T + phi.affine[:3, 3]
    vb = proper.excess(verts) > 1.5
    return LabelAnatomy(
        phi=phi, phi_ventricle=phi_v, sigma_mm=sigma,
        d_label=Field(c.d_label, c.affine, 1e3), proper=proper, d_ventricle=Field(c.d_vent, c.affine, 1e3),
        centerline=pts, arclength=arc, radius=r_eq, tangent=tan, segment_ranges=seg, branches=branches,
        mesh_vertices=verts, mesh_faces=faces.astype(np.int64), vertex_branch=vb, path_start_mm=path_start,
        bounds=c.bounds, stj_mm=_sinotubular_junction(arc, r_eq, s_first),
    )


def _cache_key(paths, smoothing_mm: float) -> str:
    import hashlib

    h = hashlib.sha256()
    h.update(Path(__file__).read_bytes())  # any change of this analysis invalidates the cache
    h.update(repr(float(smoothing_mm)).encode())
    for p in paths:
        h.update(Path(p).read_bytes())
    return h.hexdigest()[:24]


def _save(anat: LabelAnatomy, path: Path) -> None:
    from .._atomic import atomic_write

    arrays = {}
    for name in ("phi", "phi_ventricle", "d_label", "d_ventricle"):
        f = getattr(anat, name)
        arrays[f"{name}.values"], arrays[f"{name}.affine"] = f.values, f.affine
        arrays[f"{name}.outside"] = np.float64(f.outside)
    for name in ("centres", "normals", "profiles"):
        arrays[f"proper.{name}"] = getattr(anat.proper, name)
    for name in ("centerline", "arclength", "radius", "tangent", "mesh_vertices", "mesh_faces", "vertex_branch"):
        arrays[name] = getattr(anat, name)
    arrays["scalars"] = np.array([anat.sigma_mm, anat.path_start_mm, anat.stj_mm])
    arrays["bounds"] = np.array(anat.bounds)
    arrays["segments"] = np.array([anat.segment_ranges[k] for k in ("ascending", "arch", "descending")])
    arrays["branch_names"] = np.array([b.name for b in anat.branches])
    arrays["branch_numbers"] = np.array([[*b.origin, *b.direction, b.diameter_mm, b.s_mm] for b in anat.branches])
    with atomic_write(path, "wb") as handle:
        np.savez(handle, **arrays)


def _load(path: Path) -> LabelAnatomy:
    z = np.load(path, allow_pickle=False)

    def field(name):
        return Field(z[f"{name}.values"], z[f"{name}.affine"], float(z[f"{name}.outside"]))

    seg = dict(zip(("ascending", "arch", "descending"), (tuple(map(float, r)) for r in z["segments"])))
    branches = tuple(
        BranchTruth(str(n), v[:3].copy(), v[3:6].copy(), float(v[6]), float(v[7]))
        for n, v in zip(z["branch_names"], z["branch_numbers"])
    )
    return LabelAnatomy(
        phi=field("phi"), phi_ventricle=field("phi_ventricle"), sigma_mm=float(z["scalars"][0]),
        d_label=field("d_label"), proper=ProperTube(z["proper.centres"], z["proper.normals"], z["proper.profiles"]),
        d_ventricle=field("d_ventricle"), centerline=z["centerline"], arclength=z["arclength"], radius=z["radius"],
        tangent=z["tangent"], segment_ranges=seg, branches=branches, mesh_vertices=z["mesh_vertices"],
        mesh_faces=z["mesh_faces"], vertex_branch=z["vertex_branch"], path_start_mm=float(z["scalars"][1]),
        bounds=(z["bounds"][0], z["bounds"][1]), stj_mm=float(z["scalars"][2]),
    )


def _cache_folder() -> Path | None:
    import os

    root = os.environ.get("AORTAIGA_LABEL_CACHE")
    if root == "off":
        return None
    return Path(root) if root else Path.home() / ".cache" / "aortaiga" / "labels"


@functools.lru_cache(maxsize=2)
def load_label_anatomy(aorta_path: str, ventricle_path: str, smoothing_mm: float = 1.0) -> LabelAnatomy:
    """:func:`label_anatomy` of two label files (NIfTI/MetaImage/NRRD), cached in this process
    and on disk (``~/.cache/aortaiga/labels``; ``AORTAIGA_LABEL_CACHE=DIR|off``), keyed on the
    files' bytes, ``smoothing_mm`` and this module's source."""
    from .formats import load_volume

    a, v = Path(aorta_path), Path(ventricle_path)
    for p in (a, v):
        if not p.is_file():
            raise InputError(f"label file {str(p)!r} not found")
    folder = _cache_folder()
    cached = None if folder is None else folder / f"{_cache_key((a, v), smoothing_mm)}.npz"
    if cached is not None and cached.is_file():
        try:
            return _load(cached)
        except (OSError, ValueError, KeyError):
            pass  # a damaged cache file is rebuilt below
    anat = label_anatomy(load_volume(a), load_volume(v), smoothing_mm)
    if cached is not None:
        try:
            cached.parent.mkdir(parents=True, exist_ok=True)
            _save(anat, cached)
        except OSError:
            pass  # a read-only cache only costs time
    return anat
