"""The project's synthetic thoracic phantom: an MRA/CTA-like volume with analytic truth.

Anatomy (LPS mm: x to the patient's left, y posterior, z superior)
-----------------------------------------------------------------
* **Aorta** -- a canal surface (union of balls ``B(c(s), r(s))``) around a smooth centerline
  ``c(s)`` (a clamped cubic B-spline through an anatomical control polygon, re-sampled by
  arclength ``s``). It starts inside the heart (aortic root), rises as the ascending aorta
  (diameter ~30 mm) anterior and to the right, curves over the arch posteriorly and to the
  patient's left in an oblique sagittal plane (~30 degrees from the sagittal plane), and runs
  down beside the spine as the descending aorta, tapering from ~24 mm to ~21 mm at the
  diaphragm; it continues below the diaphragm (abdominal aorta) out of the field.
* **Supra-aortic branches** -- brachiocephalic trunk, left common carotid and left subclavian
  arteries: tubes that start on the arch centerline and leave the top of the arch upwards.
* **Pulmonary arteries** -- trunk (~26 mm) from the right ventricle (inside the heart blood
  pool) anterior-left of the aortic root, rising posteriorly to its bifurcation, with left and
  right pulmonary arteries (the right one passes behind the ascending aorta). The whole tree is
  translated so that its wall comes within ``pa_gap_mm`` (default 0.6 mm, less than a voxel) of
  the ascending aortic wall: partial volume makes the two lumina touch in the image.
* **Heart** -- an ellipsoidal blood pool (bright) in a 9 mm myocardial shell; the aortic root
  and the pulmonary trunk open into it.
* **Spine** -- vertebral bodies (elliptic cylinders, 22 mm high, 6 mm discs) with a posterior
  arch (an elliptic annulus around the spinal canal), shifted posteriorly if needed so that
  they stay >= 3 mm from the aorta.
* **Lungs** -- two ellipsoids (dark); **body** -- an elliptic cylinder of soft tissue in air;
  **vessel wall** -- a 2 mm soft-tissue shell around the aorta, branches and pulmonary arteries.

Real-anatomy options (fields of :class:`PhantomAnatomy`, :func:`make_phantom`'s ``anatomy``; their
defaults leave the image above unchanged, bit for bit)
-------------------------------------------------------------------------------------------
* **Extended pulmonary contact** (``pa_contact_mm``, 10--45 mm) -- the trunk's axis is written
  in cylindrical coordinates about the aortic centerline: at aortic arclength ``s`` it lies in
  the aorta's normal plane at distance ``r_ao(s) + pa_gap_mm + r_pt + delta(s)`` from the axis,
  so its wall-to-wall gap to the aorta is ``pa_gap_mm + delta(s)``; where the aorta's bend
  brings another part of it closer (or its spline differs from the polyline truth), ``delta``
  is raised by the measured deficit, so the gap holds against the exact distance to ~1e-3 mm.
  ``delta = 0`` over the contact ``truth.pa_contact_range = (s_a, s_a + L)`` on the ascending
  aorta, starting where both cross-sections have cleared the heart blood pool by 1 mm, and
  grows quadratically (C1) to the trunk's right-ventricular end and to the bifurcation; the
  trunk's angle about the aorta turns smoothly from the default closest point's side towards
  the bifurcation's (it winds slightly round the aorta as it rises). The bifurcation, with
  the left and right pulmonary arteries, is lifted and moved posteriorly only as far as
  needed for the trunk to leave the aorta over 15 mm of arclength with both branches >= 3 mm
  from it; ``pa_gap_mm`` stays the tree's closest approach. Where no smooth trunk fits (a
  jittered aorta that bends sharply under the bifurcation: axis curvature > 0.25 / mm), the
  option raises :class:`~aortaiga.errors.InputError` rather than fold the tube.
* **Realistic supra-aortic branches** (``branch_anatomy="realistic"``) -- ostial diameters
  12.5 / 8.28 / 10.4 mm (brachiocephalic / left common carotid / left subclavian),
  ostium-to-ostium gaps 4.4 and 6.4 mm along the centerline, and take-off angles 44.9 / 25.7 /
  28.8 degrees between the branch's axis at the ostium and the arch's outward perpendicular
  (published CTA means; sources beside ``_BRANCHES_REALISTIC``); each branch runs straight
  through the wall along its take-off direction, then to the neck or the arm. The default
  branches have diameters 13 / 8 / 10 mm but leave almost along the perpendicular.
* **Calcifications** (``calcifications=n``, ``calcification_seed``) -- ``n`` balls of radius
  0.8--2 mm (:class:`Calcification`), centred on the outward normal of a random point of the
  lumen wall (arch and descending aorta above the diaphragm) at their own radius from it: they
  touch the lumen from outside and never enter it, so ``aorta_fraction`` and the lumen masks
  are unchanged; they may bulge beyond the 2 mm wall, as calcified plaque thickens it. They
  keep 1 mm from each other, from the branch and pulmonary lumina, the heart blood pool and
  bone. Their occupancy is the box point-spread fraction computed by exact chords along the
  voxel's longest edge (8 x 8 columns; a plaque is not planar at the voxel scale); it adds to
  the blood groups' (disjoint). Each plaque's value is drawn from the modality's range (table).
* **Aortic dissection** (``dissection=True``; ``flap_thickness_mm`` 1.5, ``false_lumen_factor``
  0.6, ``dissection_extent_mm`` (15, 150) mm below the isthmus, ``dissection_twist_deg`` 120) --
  a soft-tissue flap (:class:`Dissection`) across the descending lumen: in the normal plane at
  ``s`` it is the strip within ``thickness / 2`` of a plane at ``0.25 r(s)`` from the axis, whose
  normal turns linearly by the twist over the extent (a spiral), the false lumen starting on the
  patient's left-posterior side (outer curvature). The smaller side is the true lumen (blood
  value), the larger the false lumen, enhanced by the factor: ``v_false = v_tissue + factor
  (v_blood - v_tissue)``. Partial volume: the lumen occupancy times the flap slab's
  tangent-plane box fraction (signed distance ``eta`` to the flap's mid-surface, gradient
  including the twist) times the box fraction between the flap's end planes. The lumen itself
  (``signed_distance``, ``aorta_fraction``, ``aorta_mask``) is the whole lumen, unchanged.

Intensity model
---------------
Each structure ``k`` has a signed distance ``d_k`` (mm, negative inside) and its **fractional
occupancy** ``f_k`` of each voxel is computed with the *box point-spread model*: a voxel is
its box ``{centre + A u : u in [-1/2, 1/2]^3}`` (``A`` = the affine's 3 x 3 part) and the wall
is replaced by its tangent plane at the closest wall point, so that ``f_k`` is the exact
probability ``P(n . A u <= -d_k)``, the CDF of a sum of three uniform variables (a box spline;
exact for planar walls). For tubes the mean of the wall's circumferential curvature over the
box is added to ``d_k`` (second-order correction ``sum_i (t . a_i)^2 / (24 rho)``), so the
remaining error is of third order in the voxel size (< 0.01 mm here). Voxel values are then
composed layer by layer, ``I <- I (1 - f_k) + v_k f_k`` in the order air, body, lungs, spine
(discs, vertebral bodies, posterior arch), myocardium, vessel walls, blood. The blood layer is
the union of two *disjoint* groups, the aortic group (aorta, branches, heart blood pool:
distance = the minimum of theirs) and the pulmonary tree outside the heart, whose occupancies
add (clipped to 1), so a voxel straddling the aorta--pulmonary gap is brighter than either
alone. Calcified plaques join the blood step as a third disjoint group, and a dissection replaces
part of the aortic group's blood value by the false lumen's and the flap's (see above).
Noise: MR magnitude (Rician) ``|I + s (n1 + i n2)|``; CT additive Gaussian ``I + s n``;
``s = noise * (blood - soft tissue)``. Values (MR arbitrary units / CT Hounsfield):

=========================  =========  =========
structure                   MR         CT
=========================  =========  =========
air                           0        -1000
soft tissue, wall, flap     200           40
lung                         30         -850
disc                        250           80
vertebral body              170          650
posterior arch              120          900
myocardium                  250           60
blood (aorta, true lumen)  1000          350
pulmonary blood             950          330
false lumen (factor f)      200 + 800 f   40 + 310 f
calcification               10--60      600--1500
=========================  =========  =========

(the calcification values are ranges: one value per plaque, uniformly drawn; in MR a signal
void, darker than the wall).

CT has bone brighter than blood; MR has bone darker than soft tissue.

Rendering cost
--------------
Each structure is evaluated only inside its bounding box, and there only in the ~3.5 mm
culling blocks that straddle its wall: the distances are (bounded-)Lipschitz, so a block
whose centre is farther from the wall than its half-diagonal is wholly inside or outside and
needs no per-voxel work (rendering every voxel gives the same image; a test checks). The
volume is rendered in slabs of ~2 M voxels, so memory stays bounded.

Truth
-----
:class:`PhantomTruth` holds the aortic centerline (dense polyline every ~0.25 mm with
arclength, radius, unit tangent and segment label), the signed distance to the true lumen wall
(:meth:`PhantomTruth.signed_distance`: for a canal surface the distance of an outside point to
the union of balls is exactly ``min_s |p - c(s)| - r(s)``, evaluated against the polyline with
linearly varying radius in closed form; inside it is the same expression, accurate to
``O(r'^2)``), surface sampling, the true masks on the grid and the evaluated path (ascending
aorta above the heart, arch, descending aorta down to the diaphragm or the field's end).
With the options it also holds ``pa_contact_range`` (the contact's aortic arclength range),
``calcifications`` (centre, radius, arclength, angle and value of each plaque; label
``calcification``), and ``dissection`` with ``flap_range`` and ``true_lumen(points)`` /
``lumen_part(points)`` (0 outside, 1 true lumen, 2 false lumen, 3 flap; they agree with the
labels ``aorta``, ``false_lumen`` and ``dissection_flap`` at voxel centres). Label codes are only
added, never renumbered; ``aorta_mask`` is the union of the lumen labels (:data:`LUMEN_LABELS`).
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import os
from pathlib import Path
from typing import Any, Callable, NamedTuple, Sequence

import numpy as np
import numpy.typing as npt
from jaxtyping import Bool, Float, Int, UInt8
from scipy import ndimage
from scipy.interpolate import BSpline, CubicSpline, PchipInterpolator
from scipy.spatial import cKDTree

from ..errors import InputError
from .partial_volume import box_fraction
from .volume import Volume

__all__ = [
    "PhantomTruth",
    "TubeTruth",
    "PhantomIntensities",
    "LABELS",
    "LUMEN_LABELS",
    "SEGMENTS",
    "Calcification",
    "Dissection",
    "LUMEN_PARTS",
    "PhantomAnatomy",
    "make_phantom",
    "write_phantom_series",
    "phantom_orientation",
    "box_fraction",
]

#: Label codes of :attr:`PhantomTruth.labels` (structure at each voxel centre).
LABELS: dict[str, int] = {
    "air": 0,
    "body": 1,
    "lung": 2,
    "bone": 3,
    "myocardium": 4,
    "vessel_wall": 5,
    "heart_blood": 6,
    "pulmonary_artery": 7,
    "branch": 8,
    "aorta": 9,
    # optional pathology (PhantomAnatomy(dissection=True, calcifications=n)); added codes only,
    # the codes above are unchanged
    "false_lumen": 10,
    "dissection_flap": 11,
    "calcification": 12,
}

#: Label codes that lie inside the aortic lumen (the canal surface): :attr:`PhantomTruth.aorta_mask`.
LUMEN_LABELS: tuple[int, ...] = (LABELS["aorta"], LABELS["false_lumen"], LABELS["dissection_flap"])

#: Segment codes of :attr:`TubeTruth.segment` for the aorta.
SEGMENTS: tuple[str, ...] = ("ascending", "arch", "descending")

_CULL_MM = 3.5  # width of the culling blocks (0: evaluate every voxel; same result, slower)
_STEP_MM = 0.25  # polyline sampling: chord sagitta step^2 * kappa / 8 < 3e-4 mm here


# =============================================================================================
# Intensities
# =============================================================================================
@dataclasses.dataclass(frozen=True)
class PhantomIntensities:
    """Noise-free voxel values of each tissue (MR: arbitrary units; CT: Hounsfield units).

    Attributes:
        air: outside the body.
        soft_tissue: the body, vessel walls and the dissection flap.
        lung: the lungs.
        disc: the spinal column between the vertebral bodies.
        vertebral_body: the vertebral bodies.
        posterior_arch: the vertebrae's posterior arches.
        myocardium: the heart's wall.
        blood: the aorta, its branches and the heart blood pool.
        pulmonary_blood: the pulmonary arteries.
        calcification: range of the calcified plaques' values, one drawn per plaque (MR: signal
            voids, darker than the wall; CT: 600--1500 HU).
    """

    air: float
    soft_tissue: float
    lung: float
    disc: float
    vertebral_body: float
    posterior_arch: float
    myocardium: float
    blood: float
    pulmonary_blood: float
    calcification: tuple[float, float] = (600.0, 1500.0)

    @classmethod
    def for_modality(cls, modality: str) -> "PhantomIntensities":
        if modality == "MR":
            return cls(0.0, 200.0, 30.0, 250.0, 170.0, 120.0, 250.0, 1000.0, 950.0, (10.0, 60.0))
        if modality == "CT":
            return cls(-1000.0, 40.0, -850.0, 80.0, 650.0, 900.0, 60.0, 350.0, 330.0, (600.0, 1500.0))
        raise InputError(f"modality must be 'MR' or 'CT', got {modality!r}")


# =============================================================================================
# Analytic shapes (signed distance, outward unit normal)
# =============================================================================================
def _unit(v, axis=-1):
    n = np.sqrt(np.sum(v * v, axis=axis, keepdims=True))
    return v / np.where(n > 0, n, 1.0)


def _norm(v):
    return np.sqrt(np.einsum("...k,...k->...", v, v))


@dataclasses.dataclass(frozen=True)
class _Ellipsoid:
    """Ellipsoid ``|R^T (p - centre) / semi| = 1``; distance by the first-order estimate
    ``k0 (k0 - 1) / k1`` (k0 = |q / a|, k1 = |q / a^2|), accurate to O(d^2 kappa) near the wall."""

    centre: np.ndarray
    semi: np.ndarray
    rotation: np.ndarray  # columns: the ellipsoid's axes in LPS

    def distance(self, p):
        q = (p - self.centre) @ self.rotation
        k0 = _norm(q / self.semi)
        k1 = _norm(q / self.semi**2)
        return k0 * (k0 - 1.0) / np.maximum(k1, 1e-12)

    def normal(self, p):
        q = (p - self.centre) @ self.rotation
        return _unit((q / self.semi**2) @ self.rotation.T)

    def offset(self, t):
        return dataclasses.replace(self, semi=self.semi + t)

    def bbox(self):
        ext = np.sqrt(((self.rotation * self.semi) ** 2).sum(axis=1))
        return self.centre - ext, self.centre + ext


@dataclasses.dataclass(frozen=True)
class _EllipticCylinder:
    """Infinite elliptic cylinder along z (2D version of the ellipsoid estimate)."""

    centre_xy: np.ndarray
    semi_xy: np.ndarray

    def distance(self, p):
        q = p[..., :2] - self.centre_xy
        k0 = _norm(q / self.semi_xy)
        k1 = _norm(q / self.semi_xy**2)
        return k0 * (k0 - 1.0) / np.maximum(k1, 1e-12)

    def normal(self, p):
        q = (p[..., :2] - self.centre_xy) / self.semi_xy**2
        n = np.concatenate([q, np.zeros(q.shape[:-1] + (1,))], axis=-1)
        return _unit(n)

    def bbox(self):
        big = 1e6
        return (np.array([*(self.centre_xy - self.semi_xy), -big]), np.array([*(self.centre_xy + self.semi_xy), big]))


@dataclasses.dataclass(frozen=True)
class _Vertebrae:
    """Stack of vertebral bodies: elliptic cylinders of height ``height`` every ``pitch`` mm."""

    column: _EllipticCylinder
    z0: float
    pitch: float
    height: float

    def _parts(self, p):
        d2 = self.column.distance(p)
        zc = self.z0 + self.pitch * np.round((p[..., 2] - self.z0) / self.pitch)
        dz = np.abs(p[..., 2] - zc) - 0.5 * self.height
        return d2, dz, np.sign(p[..., 2] - zc)

    def distance(self, p):
        d2, dz, _ = self._parts(p)
        out = np.hypot(np.maximum(d2, 0.0), np.maximum(dz, 0.0))
        return out + np.minimum(np.maximum(d2, dz), 0.0)

    def normal(self, p):
        d2, dz, sz = self._parts(p)
        n2 = self.column.normal(p)
        nz = np.zeros_like(n2)
        nz[..., 2] = sz
        both = (d2 > 0) & (dz > 0)
        w2 = np.where(both, d2, (d2 >= dz).astype(float))
        wz = np.where(both, dz, (dz > d2).astype(float))
        return _unit(w2[..., None] * n2 + wz[..., None] * nz)

    def bbox(self):
        return self.column.bbox()


@dataclasses.dataclass(frozen=True)
class _Annulus:
    """Elliptic annulus cylinder along z: inside ``outer`` and outside ``inner``."""

    outer: _EllipticCylinder
    inner: _EllipticCylinder

    def distance(self, p):
        return np.maximum(self.outer.distance(p), -self.inner.distance(p))

    def normal(self, p):
        do, di = self.outer.distance(p), -self.inner.distance(p)
        return np.where((do >= di)[..., None], self.outer.normal(p), -self.inner.normal(p))

    def bbox(self):
        return self.outer.bbox()


# =============================================================================================
# Tubes (canal surfaces)
# =============================================================================================
def _rmf(points: np.ndarray, tangents: np.ndarray) -> np.ndarray:
    """Rotation-minimizing normal vectors along a polyline (double reflection method,
    Wang, Juettler, Zheng & Liu, ACM TOG 2008). Returns ``(n, 3)`` unit normals."""
    t0 = tangents[0]
    ref = np.array([0.0, 0.0, 1.0]) if abs(t0[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    r = _unit(ref - (ref @ t0) * t0)
    out = np.empty_like(points)
    out[0] = r
    for i in range(len(points) - 1):
        v1 = points[i + 1] - points[i]
        c1 = v1 @ v1
        if c1 < 1e-30:
            out[i + 1] = r
            continue
        rl = r - (2.0 / c1) * (v1 @ r) * v1
        tl = tangents[i] - (2.0 / c1) * (v1 @ tangents[i]) * v1
        v2 = tangents[i + 1] - tl
        c2 = v2 @ v2
        r = rl - (2.0 / c2) * (v2 @ rl) * v2 if c2 > 1e-30 else rl
        r = _unit(r - (r @ tangents[i + 1]) * tangents[i + 1])
        out[i + 1] = r
    return out


@dataclasses.dataclass(frozen=True, eq=False)
class TubeTruth:
    """A vessel as a canal surface around a dense centerline polyline (LPS mm).

    Attributes:
        name: e.g. ``"aorta"``, ``"brachiocephalic"``, ``"pulmonary_trunk"``.
        points: ``(n, 3)`` centerline samples ~0.25 mm apart (LPS mm), ordered from the
            proximal end (aortic root / origin) to the distal end.
        arclength: ``(n,)`` mm from ``points[0]``.
        radius: ``(n,)`` lumen radius ``r(s)`` in mm (the balls' radius).
        tangent: ``(n, 3)`` unit tangents ``c'(s)``.
        segment: ``(n,)`` int8 codes into :data:`SEGMENTS` (aorta only; ``-1`` for others).
    """

    name: str
    points: Float[np.ndarray, "n 3"]
    arclength: Float[np.ndarray, " n"]
    radius: Float[np.ndarray, " n"]
    tangent: Float[np.ndarray, "n 3"]
    segment: Int[np.ndarray, " n"]

    def __post_init__(self):
        # Coarse KD-tree (a sample every ~2 mm: dense trees are slow to search) and a window
        # of segments around its nearest sample wide enough for the exact minimizer (the
        # coarse nearest sample is within 1 mm of the Euclidean foot, which is within
        # r' h < 1.5 mm of the minimizer of |p - c| - r).
        stride = max(1, int(round(2.0 / _STEP_MM)))
        object.__setattr__(self, "_stride", stride)
        object.__setattr__(self, "_tree", cKDTree(self.points[::stride]))
        e = np.diff(self.points, axis=0)
        L = np.sqrt(np.einsum("ij,ij->i", e, e))
        k = np.diff(self.radius) / L
        object.__setattr__(self, "_seg", (e / L[:, None], L, k))
        kmax = float(np.max(np.abs(k))) if len(k) else 0.0
        if kmax >= 0.5:
            raise InputError(f"tube {self.name!r}: radius varies too fast along the centerline (|dr/ds| = {kmax:.2f})")
        reach = 0.5 * stride * _STEP_MM + 0.5 + kmax * (float(self.radius.max()) + 10.0) / math.sqrt(1 - kmax**2)
        object.__setattr__(self, "_window", int(math.ceil(reach / _STEP_MM)))

    @property
    def length(self) -> float:
        return float(self.arclength[-1])

    def bbox(self, margin: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        r = self.radius[:, None] + margin
        return (self.points - r).min(axis=0), (self.points + r).max(axis=0)

    # ---- continuous access by arclength ------------------------------------------------
    def _interp(self, s, values):
        s = np.asarray(s, dtype=np.float64)
        if values.ndim == 1:
            return np.interp(s, self.arclength, values)
        return np.stack([np.interp(s, self.arclength, values[:, k]) for k in range(values.shape[1])], -1)

    def point_at(self, s: Float[npt.ArrayLike, " *stations"]) -> Float[np.ndarray, "*stations 3"]:
        """Centerline point(s) ``c(s)``, ``(..., 3)`` LPS mm (s clipped to [0, length])."""
        return self._interp(s, self.points)

    def radius_at(self, s: Float[npt.ArrayLike, " *stations"]) -> Float[np.ndarray, " *stations"]:
        """Ball radius ``r(s)`` in mm."""
        return self._interp(s, self.radius)

    def tangent_at(self, s: Float[npt.ArrayLike, " *stations"]) -> Float[np.ndarray, "*stations 3"]:
        return _unit(self._interp(s, self.tangent))

    def radius_slope_at(
        self,
        s: Float[npt.ArrayLike, " *stations"],
    ) -> Float[np.ndarray, " *stations"]:
        """``dr/ds`` (dimensionless)."""
        return self._interp(s, np.gradient(self.radius, self.arclength))

    def diameter_at(self, s: Float[npt.ArrayLike, " *stations"]) -> Float[np.ndarray, " *stations"]:
        """Lumen diameter in the plane perpendicular to the centerline at ``s`` (mm):
        ``2 r / sqrt(1 - r'^2)`` (exact for a straight, linearly tapering section)."""
        k = self.radius_slope_at(s)
        return 2.0 * self.radius_at(s) / np.sqrt(1.0 - k**2)

    def segment_at(self, s: Float[npt.ArrayLike, " *stations"]) -> Int[np.ndarray, " *stations"]:
        """Segment code (index into :data:`SEGMENTS`, -1 if none) at arclength ``s``."""
        i = np.clip(np.searchsorted(self.arclength, np.asarray(s, dtype=np.float64)), 0, len(self.arclength) - 1)
        return self.segment[i]

    # ---- distance ------------------------------------------------------------------------
    def query(
        self,
        points: Float[npt.ArrayLike, "N 3"],
        upper: float | None = None,
        refine_band: tuple[float, float] | None = None,
    ) -> tuple[Float[np.ndarray, " N"], Float[np.ndarray, " N"], Float[np.ndarray, "N 3"]]:
        """Signed distance to the tube wall and closest centerline foot.

        ``d(p) = min_s |p - c(s)| - r(s)`` over the polyline with radius linear per segment,
        solved in closed form per segment (the minimizer along a segment of direction ``u``
        and radius slope ``k`` is ``tau = a + k h / sqrt(1 - k^2)``, clipped, with ``a`` the
        axial and ``h`` the radial coordinate of ``p``). Exact distance to the union of balls
        outside; inside, accurate to ``O(r'^2)``.

        Args:
            points: ``(N, 3)`` LPS mm.
            upper: points farther than ``upper`` mm from every centerline sample get
                ``d = inf`` (speed); ``None``: no bound.
            refine_band: only points with ``lo < d < hi`` for ``refine_band = (lo, hi)``
                (estimated from the nearest coarse sample, to ~0.1 mm) get the exact
                per-segment minimization; the others keep the coarse estimate. ``None``:
                refine all.

        Returns:
            ``(d (N,), s (N,), foot (N, 3))``: signed distance (mm, negative inside), the
            arclength of the minimizer and the minimizing centerline point.
        """
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        n = len(p)
        d = np.full(n, np.inf)
        s = np.full(n, np.nan)
        foot = np.full((n, 3), np.nan)
        if n == 0:
            return d, s, foot
        bound = np.inf if upper is None else upper + 1.0
        dist0, i0 = self._tree.query(p, distance_upper_bound=bound)
        ok = np.isfinite(dist0)
        if not np.any(ok):
            return d, s, foot
        idx = np.flatnonzero(ok)
        i_ok = np.minimum(i0[ok] * self._stride, len(self.points) - 1)
        d0 = dist0[ok] - self.radius[i_ok]
        d[idx] = d0
        s[idx] = self.arclength[i_ok]
        foot[idx] = self.points[i_ok]
        if refine_band is None:
            sel = np.arange(len(idx))
        else:
            sel = np.flatnonzero((d0 > refine_band[0] - 0.3) & (d0 < refine_band[1] + 0.3))
        P, R, S = self.points, self.radius, self.arclength
        nseg = len(P) - 1
        w = self._window
        offs = np.arange(-w, w)
        for start in range(0, len(sel), 20000):
            part = sel[start : start + 20000]
            pi = p[idx[part]]
            j = np.clip(i_ok[part, None] + offs, 0, nseg - 1)  # (m, 2w)
            c0 = P[j]
            u, L, k = self._seg[0][j], self._seg[1][j], self._seg[2][j]
            q = pi[:, None, :] - c0
            a = np.einsum("mwk,mwk->mw", q, u)
            h = np.sqrt(np.maximum(np.einsum("mwk,mwk->mw", q, q) - a * a, 0.0))
            tau = np.clip(a + k * h / np.sqrt(1.0 - k * k), 0.0, L)
            g = np.sqrt((a - tau) ** 2 + h * h) - (R[j] + k * tau)
            best = np.argmin(g, axis=1)
            rows = np.arange(len(part))
            jb = j[rows, best]
            tb = tau[rows, best]
            d[idx[part]] = g[rows, best]
            s[idx[part]] = S[jb] + tb / L[rows, best] * (S[jb + 1] - S[jb])
            foot[idx[part]] = c0[rows, best] + tb[:, None] * u[rows, best]
        return d, s, foot

    def signed_distance(
        self,
        points: Float[npt.ArrayLike, "*points 3"],
    ) -> Float[np.ndarray, " *points"]:
        """Signed distance (mm, negative inside) of ``(..., 3)`` LPS points to the wall."""
        p = np.asarray(points, dtype=np.float64)
        return self.query(p.reshape(-1, 3))[0].reshape(p.shape[:-1])

    def surface_points(self, step_mm: float = 1.0, s_range: tuple[float, float] | None = None):
        """Points on the true wall: the characteristic circles of the canal surface.

        For each station ``s`` (every ``step_mm`` of arclength) the envelope of the balls
        touches ball ``s`` on the circle ``c - r r' t + r sqrt(1 - r'^2) (cos phi n1 +
        sin phi n2)`` (``n1, n2`` a rotation-minimizing frame); ``ceil(2 pi r / step_mm)``
        angles per circle.

        Returns:
            ``(points (M, 3), normals (M, 3), s (M,))`` -- LPS mm, unit outward normals,
            arclength of each point's station.
        """
        if not step_mm > 0:
            raise InputError(f"step_mm must be positive, got {step_mm}")
        lo, hi = (0.0, self.length) if s_range is None else s_range
        lo, hi = max(lo, 0.0), min(hi, self.length)
        if not hi > lo:
            raise InputError(f"empty arclength range ({lo}, {hi}) for {self.name}")
        stations = np.arange(lo, hi + 1e-9, step_mm)
        c = self.point_at(stations)
        t = self.tangent_at(stations)
        r = self.radius_at(stations)
        k = self.radius_slope_at(stations)
        n1_all = _rmf(self.points, self.tangent)
        n1 = _unit(self._interp(stations, n1_all))
        n1 = _unit(n1 - np.sum(n1 * t, axis=-1, keepdims=True) * t)
        n2 = np.cross(t, n1)
        pts, nrm, ss = [], [], []
        for ci, ti, ri, ki, ai, bi, si in zip(c, t, r, k, n1, n2, stations):
            m = max(8, int(math.ceil(2 * math.pi * ri / step_mm)))
            phi = np.linspace(0.0, 2 * math.pi, m, endpoint=False)
            ring = ri * math.sqrt(max(1.0 - ki * ki, 0.0)) * (np.cos(phi)[:, None] * ai + np.sin(phi)[:, None] * bi)
            p = ci - ri * ki * ti + ring
            pts.append(p)
            nrm.append((p - ci) / ri)
            ss.append(np.full(m, si))
        return np.concatenate(pts), np.concatenate(nrm), np.concatenate(ss)


def _dense_curve(control: np.ndarray, step: float = _STEP_MM) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A clamped cubic B-spline with control polygon ``control``, re-sampled every ``step`` mm
    of arclength. Returns ``(points, arclength, tangents)``."""
    control = np.asarray(control, dtype=np.float64)
    n = len(control)
    deg = min(3, n - 1)
    knots = np.concatenate([np.zeros(deg), np.linspace(0.0, 1.0, n - deg + 1), np.ones(deg)])
    spl = BSpline(knots, control, deg)
    u = np.linspace(0.0, 1.0, 40001)
    fine = spl(u)
    seg = np.linalg.norm(np.diff(fine, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.arange(0.0, arc[-1] + 1e-12, step)
    us = np.interp(s, arc, u)
    pts = spl(us)
    tan = _unit(spl.derivative()(us))
    arc2 = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    return pts, arc2, tan


def _tube(name, control, radius_fn, segment=None) -> TubeTruth:
    pts, arc, tan = _dense_curve(control)
    r = np.asarray(radius_fn(arc), dtype=np.float64)
    seg = np.full(len(arc), -1, dtype=np.int8) if segment is None else segment(arc)
    return TubeTruth(name, pts, arc, r, tan, seg)


# =============================================================================================
# Pathology: calcified plaques and an aortic dissection
# =============================================================================================
_CALC_RADIUS_MM = (0.8, 2.0)  # plaque radii, drawn uniformly


@dataclasses.dataclass(frozen=True, eq=False)
class Calcification:
    """A calcified plaque: a ball in the aortic wall that touches the lumen from outside.

    Attributes:
        centre: ``(3,)`` LPS mm.
        radius: mm (0.8--2).
        arclength: aortic arclength ``s`` of the wall point it touches.
        angle_deg: its angle about the centerline in the aorta's rotation-minimizing frame.
        value: its voxel value (MR: a signal void below the wall's 200; CT: 600--1500 HU).
    """

    centre: np.ndarray
    radius: float
    arclength: float
    angle_deg: float
    value: float

    def distance(self, points) -> np.ndarray:
        """Signed distance (mm, negative inside) of ``(..., 3)`` points to the plaque's surface."""
        return _norm(np.asarray(points, dtype=np.float64) - self.centre) - self.radius


def _ball_box_fraction(p, centre, radius, edges, m: int = 8) -> np.ndarray:
    """Fraction of each voxel box (centres ``p``, edge vectors ``edges``) inside a ball: the box
    point-spread model evaluated by exact chord lengths along the box's longest edge, averaged
    over an ``m x m`` midpoint grid across the two others (exact along one axis; small balls
    are not planar at the voxel scale, so the tangent-plane formula is not used)."""
    L = np.linalg.norm(edges, axis=0)
    k3 = int(np.argmax(L))
    k1, k2 = (k for k in range(3) if k != k3)
    a1, a2, a3 = edges[:, k1], edges[:, k2], edges[:, k3]
    g = (np.arange(m) + 0.5) / m - 0.5
    u1, u2 = np.meshgrid(g, g, indexing="ij")
    off = u1.reshape(-1, 1) * a1 + u2.reshape(-1, 1) * a2  # (m^2, 3)
    q = (np.asarray(p, dtype=np.float64) - centre)[:, None, :] + off[None]  # column centres - ball centre
    A = float(a3 @ a3)
    B = 2.0 * (q @ a3)
    C = np.einsum("nmk,nmk->nm", q, q) - radius * radius
    disc = B * B - 4.0 * A * C
    sq = np.sqrt(np.maximum(disc, 0.0))
    t1 = (-B - sq) / (2.0 * A)
    t2 = (-B + sq) / (2.0 * A)
    chord = np.clip(np.minimum(t2, 0.5) - np.maximum(t1, -0.5), 0.0, 1.0)
    chord = np.where(disc > 0.0, chord, 0.0)
    return chord.mean(axis=1)


def _place_calcifications(aorta: TubeTruth, avoid: list, shapes: list, s_range, n: int, rng,
                          value_range) -> tuple[Calcification, ...]:
    """``n`` plaques at random stations of ``s_range`` and random angles: each centre lies on the
    outward normal of a characteristic-circle point of the canal surface at its own radius from
    it, so the ball touches the lumen there and stays outside it. Candidates that come within
    1 mm of another plaque, of a branch or pulmonary lumen (``avoid``) or of the heart blood
    pool or bone (``shapes``), or whose closest lumen point is not their own (the inner side of
    a bend), are drawn again."""
    if n == 0:
        return ()
    n1_all = _rmf(aorta.points, aorta.tangent)
    out: list[Calcification] = []
    for _ in range(200 * n):
        if len(out) == n:
            break
        s = float(rng.uniform(*s_range))
        phi = float(rng.uniform(0.0, 2.0 * math.pi))
        rc = float(rng.uniform(*_CALC_RADIUS_MM))
        value = float(rng.uniform(*value_range))
        c, t = aorta.point_at(s), aorta.tangent_at(s)
        r, k = float(aorta.radius_at(s)), float(aorta.radius_slope_at(s))
        e1 = _unit(aorta._interp(s, n1_all))
        e1 = _unit(e1 - (e1 @ t) * t)
        e2 = np.cross(t, e1)
        wall = c - r * k * t + r * math.sqrt(1.0 - k * k) * (math.cos(phi) * e1 + math.sin(phi) * e2)
        centre = wall + rc * (wall - c) / r
        if abs(float(aorta.signed_distance(centre[None])[0]) - rc) > 1e-3:
            continue
        if any(float(sh.distance(centre[None])[0]) < rc + 1.0 for sh in shapes):
            continue
        if any(float(tb.signed_distance(centre[None])[0]) < rc + 1.0 for tb in avoid):
            continue
        if any(np.linalg.norm(centre - o.centre) < rc + o.radius + 1.0 for o in out):
            continue
        out.append(Calcification(centre, rc, s, math.degrees(phi), value))
    if len(out) < n:
        raise InputError(f"could not place {n} calcifications without overlaps; ask for fewer")
    return tuple(out)


#: Lumen parts returned by :meth:`Dissection.classify` / :meth:`PhantomTruth.lumen_part`.
LUMEN_PARTS = {"outside": 0, "true_lumen": 1, "false_lumen": 2, "flap": 3}


@dataclasses.dataclass(frozen=True, eq=False)
class Dissection:
    """An intimal flap splitting the aortic lumen over an arclength range.

    In the normal plane at aortic arclength ``s`` the flap is the strip ``|eta| <= thickness / 2``
    of the lumen, ``eta = ((p - c(s)) . m(s) - offset(s)) / |grad|`` (``grad`` the gradient of the
    numerator, so that ``eta`` is the signed distance to the flap's mid-surface to first order):
    a plane at ``offset = offset_fraction r(s)`` from the axis, with unit normal
    ``m(s) = cos theta(s) e1(s) + sin theta(s) e2(s)`` (rotation-minimizing frame of the aortic
    centerline) turning linearly by ``twist_deg`` from ``s_range[0]`` to ``s_range[1]`` (a
    spiral). The true lumen is ``eta > thickness / 2`` (the smaller side, towards ``+m``), the
    false lumen ``eta < -thickness / 2``. Outside ``s_range`` the lumen is undivided (true).

    Attributes:
        aorta: the aortic :class:`TubeTruth`.
        s_range: ``(s1, s2)`` the flap's aortic arclength range (descending aorta).
        thickness: flap thickness (mm, soft tissue).
        false_lumen_factor: the false lumen's enhancement relative to the true lumen's:
            ``(v_false - v_tissue) = factor (v_blood - v_tissue)``.
        twist_deg: total turn of the flap about the centerline over ``s_range``.
        theta0: the flap normal's angle at ``s1`` (radians, in the frame); chosen so that the
            false lumen lies towards the patient's left-posterior (the outer curvature).
        offset_fraction: the flap plane's distance from the axis as a fraction of ``r(s)``.
    """

    aorta: TubeTruth
    s_range: tuple[float, float]
    thickness: float
    false_lumen_factor: float
    twist_deg: float
    theta0: float
    offset_fraction: float
    frame_e1: np.ndarray  # (n, 3) rotation-minimizing normals of the aortic polyline

    @classmethod
    def build(cls, aorta: TubeTruth, s_range, thickness, factor, twist_deg, offset_fraction=0.25):
        e1_all = _rmf(aorta.points, aorta.tangent)
        s1 = float(s_range[0])
        t = aorta.tangent_at(s1)
        e1 = _unit(aorta._interp(s1, e1_all))
        e1 = _unit(e1 - (e1 @ t) * t)
        e2 = np.cross(t, e1)
        f0 = np.array([1.0, 1.0, 0.0]) / math.sqrt(2.0)  # false lumen: left-posterior
        m0 = -_unit(f0 - (f0 @ t) * t)
        theta0 = math.atan2(float(m0 @ e2), float(m0 @ e1))
        return cls(aorta, (s1, float(s_range[1])), float(thickness), float(factor), float(twist_deg), theta0,
                   float(offset_fraction), e1_all)

    def _local(self, points):
        """``(d_lumen, s, eta, normal, t)``: lumen signed distance, foot arclength, the signed
        distance to the flap's mid-surface, its unit normal and the centerline tangent."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        d, s, foot = self.aorta.query(p)
        s1, s2 = self.s_range
        t = self.aorta.tangent_at(s)
        e1 = _unit(self.aorta._interp(s, self.frame_e1))
        e1 = _unit(e1 - np.sum(e1 * t, axis=-1, keepdims=True) * t)
        e2 = np.cross(t, e1)
        rate = math.radians(self.twist_deg) / (s2 - s1)
        th = self.theta0 + rate * np.clip(s - s1, 0.0, s2 - s1)
        m = np.cos(th)[:, None] * e1 + np.sin(th)[:, None] * e2
        q = p - foot
        off = self.offset_fraction * self.aorta.radius_at(s)
        eta = np.einsum("ij,ij->i", q, m) - off
        # gradient of eta along the centerline: the turning normal and the varying offset
        dth = np.where((s > s1) & (s < s2), rate, 0.0)
        deta_ds = dth * np.einsum("ij,ij->i", q, np.cross(t, m)) - self.offset_fraction * self.aorta.radius_slope_at(s)
        g = m + deta_ds[:, None] * t
        gn = _norm(g)
        return d, s, eta / gn, g / gn[:, None], t

    def classify(self, points) -> np.ndarray:
        """Lumen part (:data:`LUMEN_PARTS`) of ``(N, 3)`` points at their exact positions:
        0 outside the aortic lumen, 1 true lumen, 2 false lumen, 3 flap."""
        d, s, eta, _, _ = self._local(points)
        s1, s2 = self.s_range
        within = (s >= s1) & (s <= s2)
        h = 0.5 * self.thickness
        out = np.where(d < 0, 1, 0).astype(np.int8)
        out[(d < 0) & within & (eta < -h)] = 2
        out[(d < 0) & within & (np.abs(eta) <= h)] = 3
        return out

    def fractions(self, points, edges):
        """Box point-spread fractions of the voxels centred at ``points`` that are false lumen
        and flap *given* that they are lumen (products with the lumen occupancy give the
        occupancies): each is the flap slab's tangent-plane box fraction times the fraction of
        the box between the flap's end planes (normal to the centerline at ``s1``, ``s2``).
        Also returns the lumen part at the centres. Returns ``(f_false, f_flap, part)``."""
        d, s, eta, n, t = self._local(points)
        s1, s2 = self.s_range
        h = 0.5 * self.thickness
        f_axial = box_fraction(s - s2, t, edges) - box_fraction(s - s1, t, edges)
        below = box_fraction(eta + h, n, edges)  # eta < -h: false side
        f_flap = (box_fraction(eta - h, n, edges) - below) * f_axial
        f_false = below * f_axial
        within = (s >= s1) & (s <= s2)
        part = np.where(d < 0, 1, 0).astype(np.int8)
        part[(d < 0) & within & (eta < -h)] = 2
        part[(d < 0) & within & (np.abs(eta) <= h)] = 3
        return f_false, f_flap, part

    def bbox(self, margin: float = 0.0):
        m = (self.aorta.arclength >= self.s_range[0] - 5.0) & (self.aorta.arclength <= self.s_range[1] + 5.0)
        r = self.aorta.radius[m, None] + margin
        return (self.aorta.points[m] - r).min(axis=0), (self.aorta.points[m] + r).max(axis=0)


# =============================================================================================
# Truth
# =============================================================================================
@dataclasses.dataclass(frozen=True, eq=False)
class PhantomTruth:
    """Analytic truth of a phantom (all coordinates LPS mm).

    Attributes:
        aorta: the aortic lumen as a :class:`TubeTruth` (centerline from the root inside the
            heart to below the diaphragm, ``segment`` codes into :data:`SEGMENTS`).
        branches: ``{"brachiocephalic", "left_common_carotid", "left_subclavian"}`` tubes.
        pulmonary: ``{"pulmonary_trunk", "left_pulmonary", "right_pulmonary"}`` tubes.
        heart: blood-pool ellipsoid as ``{"centre": (3,), "semi_axes": (3,), "rotation":
            (3, 3)}`` (rotation columns = the ellipsoid axes in LPS).
        segment_ranges: ``{name: (s_start, s_end)}`` arclength range of each aortic segment
            (ascending: root to the brachiocephalic origin; arch: to 1.5 left-subclavian
            diameters past its origin, the isthmus; descending: below).
        path_range: ``(s_start, s_end)`` the evaluated path: from where the ascending aorta's
            cross-section clears the heart blood pool to the diaphragm or the field's end,
            whichever comes first (the cross-section stays inside the grid).
        diaphragm_z: z (mm) of the diaphragm at the aortic hiatus.
        seed_lps: ``(3,)`` a point on the centerline of the descending aorta ~20 mm above the
            path's distal end (a low axial slice); on axial grids exactly on a slice plane.
        seed_index: ``(3,)`` the same point as a fractional array index of the volume.
        pa_gap_mm: closest wall-to-wall distance of the pulmonary arteries to the aorta.
        shape, affine: the grid (as the :class:`Volume`).
        aorta_fraction: ``shape`` float32, the fraction of each voxel inside the aortic lumen
            and outside the heart blood pool (box point-spread model, see module docstring).
        aorta_mask: ``shape`` bool, voxel centres inside the aorta (``d < 0``) and outside the
            heart blood pool.
        path_mask: ``shape`` bool, ``aorta_mask`` restricted to the evaluated path (closest
            centerline arclength in ``path_range``).
        labels: ``shape`` uint8, the structure at each voxel centre (:data:`LABELS`).
        intensities: the noise-free tissue values; noise_sigma: the noise ``s`` (image units).
        modality: ``"MR"`` or ``"CT"``.
        parameters: the arguments of :func:`make_phantom`, ``anatomy``'s fields in place of it.
        pa_contact_range: ``(s_a, s_b)`` the aortic arclength range over which the pulmonary
            trunk runs at exactly ``pa_gap_mm`` from the ascending aorta (``pa_contact_mm``);
            ``None`` for the default one-point contact.
        calcifications: the calcified plaques (:class:`Calcification`: centre, radius,
            arclength, angle, value), outside the lumen, touching it.
        dissection: the :class:`Dissection` (flap geometry, :attr:`flap_range`), or ``None``.
            The aortic lumen (``signed_distance``, ``aorta_fraction``, ``aorta_mask``) is the
            whole lumen with or without a dissection; :meth:`true_lumen` / :meth:`lumen_part`
            split it.
    """

    aorta: TubeTruth
    branches: dict[str, TubeTruth]
    pulmonary: dict[str, TubeTruth]
    heart: dict[str, Float[np.ndarray, "..."]]
    segment_ranges: dict[str, tuple[float, float]]
    path_range: tuple[float, float]
    diaphragm_z: float
    seed_lps: Float[np.ndarray, " 3"]
    seed_index: Float[np.ndarray, " 3"]
    pa_gap_mm: float
    shape: tuple[int, int, int]
    affine: Float[np.ndarray, "4 4"]
    aorta_fraction: Float[np.ndarray, "n0 n1 n2"]
    aorta_mask: Bool[np.ndarray, "n0 n1 n2"]
    path_mask: Bool[np.ndarray, "n0 n1 n2"]
    labels: UInt8[np.ndarray, "n0 n1 n2"]
    intensities: PhantomIntensities
    noise_sigma: float
    modality: str
    parameters: dict[str, Any]
    pa_contact_range: tuple[float, float] | None = None
    calcifications: tuple[Calcification, ...] = ()
    dissection: Dissection | None = None

    @property
    def flap_range(self) -> tuple[float, float] | None:
        """``(s1, s2)`` aortic arclength range of the dissection flap (``None``: no dissection)."""
        return None if self.dissection is None else self.dissection.s_range

    def lumen_part(self, points: Float[npt.ArrayLike, "N 3"]) -> Int[np.ndarray, " N"]:
        """Per ``(N, 3)`` LPS point: 0 outside the aortic lumen (or inside the heart blood pool),
        1 true lumen, 2 false lumen, 3 dissection flap (:data:`LUMEN_PARTS`; without a
        dissection the whole lumen is true lumen). Agrees with :attr:`labels` at voxel centres."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if self.dissection is None:
            part = (self.aorta.signed_distance(p) < 0).astype(np.int8)
        else:
            part = self.dissection.classify(p)
        part[self.heart_distance(p) < 0] = 0
        return part

    def true_lumen(self, points: Float[npt.ArrayLike, "N 3"]) -> Bool[np.ndarray, " N"]:
        """Whether ``(N, 3)`` LPS points lie in the true lumen: the aortic lumen outside the heart
        blood pool, less the false lumen and the flap of a dissection."""
        return self.lumen_part(points) == LUMEN_PARTS["true_lumen"]

    @property
    def centerline(self) -> TubeTruth:
        """The aortic centerline (alias of :attr:`aorta`)."""
        return self.aorta

    def heart_distance(
        self,
        points: Float[npt.ArrayLike, "*points 3"],
    ) -> Float[np.ndarray, " *points"]:
        """Approximate signed distance (mm) to the heart blood pool (first-order estimate)."""
        h = _Ellipsoid(self.heart["centre"], self.heart["semi_axes"], self.heart["rotation"])
        return h.distance(np.asarray(points, dtype=np.float64))

    def signed_distance(
        self,
        points: Float[npt.ArrayLike, "*points 3"],
    ) -> Float[np.ndarray, " *points"]:
        """Signed distance (mm, negative inside) of ``(..., 3)`` LPS points to the true aortic
        lumen wall (the canal surface; see :meth:`TubeTruth.query`)."""
        return self.aorta.signed_distance(points)

    def closest(
        self, points: Float[npt.ArrayLike, "N 3"]
    ) -> tuple[Float[np.ndarray, " N"], Float[np.ndarray, " N"], Int[np.ndarray, " N"]]:
        """``(signed distance (N,), arclength s (N,), segment code (N,))`` of ``(N, 3)`` points."""
        d, s, _ = self.aorta.query(np.asarray(points, dtype=np.float64).reshape(-1, 3))
        return d, s, self.aorta.segment_at(s)

    def in_path(self, s: Float[npt.ArrayLike, " *stations"]) -> Bool[np.ndarray, " *stations"]:
        """Whether arclength(s) lie on the evaluated path."""
        s = np.asarray(s, dtype=np.float64)
        return (s >= self.path_range[0]) & (s <= self.path_range[1])

    def surface_points(self, step_mm: float = 1.0, s_range: tuple[float, float] | None = None):
        """True aortic wall samples on the evaluated path (default) -- see
        :meth:`TubeTruth.surface_points`; returns ``(points, normals, s)``."""
        return self.aorta.surface_points(step_mm, self.path_range if s_range is None else s_range)

    def path_centerline(self) -> tuple[Float[np.ndarray, "n 3"], Float[np.ndarray, " n"]]:

        """``(points (n, 3), s (n,))`` the centerline samples on the evaluated path."""
        m = self.in_path(self.aorta.arclength)
        return self.aorta.points[m], self.aorta.arclength[m]

    def volume_grid(self) -> Volume:
        """An empty :class:`Volume` on the phantom's grid (for index <-> LPS conversions)."""
        return Volume(np.zeros((1, 1, 1), np.uint8), self.affine)


# =============================================================================================
# Anatomy
# =============================================================================================
# Control polygon of the aortic centerline (LPS mm), root (inside the heart) -> abdomen.
_AORTA_CONTROL = np.array(
    [
        [4.0, -20.0, -58.0],
        [0.0, -26.0, -34.0],
        [-8.0, -32.0, -10.0],
        [-12.0, -32.0, 12.0],
        [-10.0, -24.0, 34.0],
        [0.0, -4.0, 56.0],
        [16.0, 22.0, 54.0],
        [26.0, 40.0, 28.0],
        [26.0, 43.0, -10.0],
        [20.0, 41.0, -60.0],
        [13.0, 37.0, -115.0],
        [7.0, 33.0, -170.0],
        [4.0, 31.0, -230.0],
        [3.0, 30.0, -290.0],
    ]
)

# Supra-aortic branches: (name, arclength offset from the arch apex [mm], radius [mm],
# offsets of the remaining Bezier control points from the origin [mm]).
_BRANCHES = (
    ("brachiocephalic", -20.0, 6.5, [[-4.0, -2.0, 20.0], [-18.0, -8.0, 60.0], [-28.0, -10.0, 140.0]]),
    ("left_common_carotid", -3.0, 4.0, [[1.0, -1.0, 20.0], [5.0, -6.0, 60.0], [10.0, -10.0, 140.0]]),
    ("left_subclavian", 14.0, 5.0, [[4.0, 1.0, 20.0], [20.0, 6.0, 55.0], [50.0, 10.0, 120.0]]),
)

# Realistic supra-aortic branches (make_phantom(branch_anatomy="realistic")). The default
# table above already has ostial diameters within one standard deviation of published CTA
# means (13 / 8 / 10 mm), but its branches leave the arch almost along its perpendicular
# (take-off angles of ~21, ~3 and ~-10 degrees, the left subclavian leaning back towards the
# heart). This table uses published means instead:
# * ostial diameters: brachiocephalic 12.50 +- 1.95, left common carotid 8.28 +- 1.51, left
#   subclavian 10.41 +- 2.20 mm, and ostium-to-ostium gaps of 4.39 +- 2.49 (brachiocephalic to
#   carotid) and 6.43 +- 3.98 mm (carotid to subclavian), CTA of 217 normal arches -- Yan Y.,
#   Yan Z., Deng K., Shen Y., "Aortic arch morphology relevant to thoracic endovascular
#   treatment" (Chinese), http://m.zgkjsz.com/page/2017/0915/14580039.shtml (the gaps are laid
#   out here along the centerline);
# * take-off angles: brachiocephalic 44.9 +- 15.9, left common carotid 25.7 +- 15.5, left
#   subclavian 28.8 +- 14.5 degrees, CT of 118 patients without aortic disease -- "Aortic arch
#   mapping by computed tomography for actual anatomic studies in times of emerging
#   endovascular therapies", https://discovery.researcher.life/article/aortic-arch-mapping-by-
#   computed-tomography-for-actual-anatomic-studies-in-times-of-emerging-endovascular-
#   therapies/f03e992c29ea391bb7e1da39ddcbeb09 . The abstract does not define the angle; it is
#   taken here as the angle between the branch's axis at its ostium and the arch's outward
#   perpendicular (the convex side's principal normal of the centerline), the branch leaning
#   to the patient's right and back (brachiocephalic: "obliquely up, back and to the right")
#   or to the left (carotid, subclavian).
# Each branch runs straight along its take-off direction through the aortic wall (its first
# control points are collinear, so the first B-spline span is a segment), then turns up to the
# neck (carotids) or out to the arm (subclavian).
# (name, arclength offset from the arch apex [mm], radius [mm], take-off angle [deg], lean
# direction (LPS), offsets of the distal control points from the end of the straight run [mm])
_BRANCHES_REALISTIC = (
    ("brachiocephalic", -3.0 - (6.25 + 4.39 + 4.14), 6.25, 44.9, (-1.0, 0.5, 0.0),
     [[-4.0, 0.0, 30.0], [-8.0, 0.0, 110.0]]),
    ("left_common_carotid", -3.0, 4.14, 25.7, (1.0, 0.0, 0.0), [[2.0, -2.0, 35.0], [4.0, -4.0, 110.0]]),
    ("left_subclavian", -3.0 + (4.14 + 6.43 + 5.2), 5.2, 28.8, (1.0, 0.0, 0.0),
     [[14.0, 2.0, 28.0], [50.0, 6.0, 90.0]]),
)
BRANCH_ANATOMIES = ("default", "realistic")


def _realistic_branch(name, aorta: TubeTruth, s0: float, r_b: float, angle_deg: float, lean, distal) -> TubeTruth:
    """A supra-aortic branch leaving the arch at ``s0`` at ``angle_deg`` from the arch's outward
    perpendicular, leaning towards ``lean`` (see :data:`_BRANCHES_REALISTIC`)."""
    c = CubicSpline(aorta.arclength, aorta.points)
    t = _unit(c.derivative()(s0))
    k = c.derivative(2)(s0)
    k = k - (k @ t) * t
    if np.linalg.norm(k) > 1e-3:
        n_out = -_unit(k)
    else:  # (nearly straight: the cranial perpendicular)
        n_out = _unit(np.array([0.0, 0.0, 1.0]) - t[2] * t)
    e = np.asarray(lean, dtype=np.float64)
    ell = _unit(e - (e @ n_out) * n_out)
    th = math.radians(angle_deg)
    b = math.cos(th) * n_out + math.sin(th) * ell
    # straight run: 4 collinear control points; the first cubic span (to 23/12 h from the
    # origin) then reaches 4 mm past the aortic wall
    wall = float(aorta.radius_at(s0)) / max(math.sqrt(max(1.0 - float(b @ t) ** 2, 0.0)), 0.3)
    h = (wall + 4.0) / (23.0 / 12.0)
    origin = c(s0)
    ctrl = [origin + k_ * h * b for k_ in range(4)]
    ctrl += [ctrl[-1] + np.asarray(o, dtype=np.float64) for o in distal]
    return _tube(name, np.array(ctrl), lambda s: np.full_like(s, r_b))


# Pulmonary tree (LPS mm, before the gap adjustment): trunk from the right ventricle to the
# bifurcation, left and right pulmonary arteries to the hila.
_PT_CONTROL = np.array([[28.0, -48.0, -60.0], [26.0, -44.0, -32.0], [22.0, -30.0, -8.0], [20.0, -12.0, 6.0]])
_LPA_CONTROL = np.array([[20.0, -12.0, 6.0], [40.0, -2.0, 8.0], [58.0, 10.0, 2.0], [78.0, 20.0, -8.0]])
_RPA_CONTROL = np.array([[20.0, -12.0, 6.0], [2.0, -2.0, 8.0], [-30.0, 2.0, 4.0], [-62.0, 8.0, -6.0]])


def _rot(axis: str, deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def phantom_orientation(orientation) -> np.ndarray:
    """LPS unit direction of each array axis (columns of a 3 x 3 matrix) for an orientation.

    * ``"axial"``: axis 0 = +z (inferior -> superior), axis 1 (rows) = +y, axis 2 (columns)
      = +x (ImageOrientationPatient ``1,0,0,0,1,0``).
    * ``"coronal"``: axis 0 = +y (anterior -> posterior), rows = -z, columns = +x
      (IOP ``1,0,0,0,0,-1``).
    * ``"sagittal"``: axis 0 = -x (left -> right), rows = -z, columns = +y (IOP
      ``0,1,0,0,0,-1``).
    * ``"oblique"``: the axial frame rotated 20 degrees about x, then 12 degrees about y.
    * a ``(3, 3)`` orthonormal matrix (columns = axis directions) is used as given.
    """
    if isinstance(orientation, str):
        o = orientation.lower()
        if o == "axial":
            m = np.array([[0, 0, 1], [0, 1, 0], [1, 0, 0]], float)
        elif o == "coronal":
            m = np.array([[0, 0, 1], [1, 0, 0], [0, -1, 0]], float)
        elif o == "sagittal":
            m = np.array([[-1, 0, 0], [0, 0, 1], [0, -1, 0]], float)
        elif o == "oblique":
            m = _rot("y", 12.0) @ _rot("x", 20.0) @ phantom_orientation("axial")
        else:
            raise InputError(
                f"orientation must be 'axial', 'coronal', 'sagittal', 'oblique' or a 3 x 3 "
                f"direction matrix, got {orientation!r}"
            )
        return m
    m = np.asarray(orientation, dtype=np.float64)
    if m.shape != (3, 3) or not np.all(np.isfinite(m)) or not np.allclose(m.T @ m, np.eye(3), atol=1e-9):
        raise InputError("an orientation matrix must be 3 x 3 orthonormal (columns = LPS axis directions)")
    return m


def _radius_profile(arc, s_bct, s_lsa, s_isthmus, s_dia, scale):
    """Aortic radius (mm) along arclength: 15 (d 30) ascending, tapering over the arch to
    12 (d 24) at the isthmus and 10.5 (d 21) at the diaphragm, 10 below (monotone PCHIP)."""
    knots_s = [0.0, s_bct, s_lsa, s_isthmus, s_dia, s_dia + 60.0]
    knots_r = [15.2, 14.8, 13.2, 12.0, 10.5, 10.0]
    s_arr = np.asarray(knots_s)
    if np.any(np.diff(s_arr) <= 0):
        raise InputError("aortic landmarks are out of order; reduce geometry_jitter_mm")
    f = PchipInterpolator(s_arr, np.asarray(knots_r) * scale, extrapolate=True)
    return f(np.clip(arc, 0.0, s_dia + 60.0))


def _bezier_control(origin, offsets):
    return np.vstack([origin, origin + np.asarray(offsets, dtype=np.float64)])


@dataclasses.dataclass
class _Anatomy:
    aorta: TubeTruth
    branches: dict
    pulmonary: dict
    heart: _Ellipsoid
    myocardium: _Ellipsoid
    lungs: list
    body: _EllipticCylinder
    spine_column: _EllipticCylinder
    vertebrae: _Vertebrae
    posterior: _Annulus
    segment_ranges: dict
    diaphragm_z: float
    pa_gap: float
    wall: float
    pa_contact_range: tuple[float, float] | None = None
    calcifications: tuple = ()
    dissection: "Dissection | None" = None


def _pulmonary_tree(shift):
    pt = _tube("pulmonary_trunk", _PT_CONTROL + shift, lambda s: np.full_like(s, 13.0))
    lpa = _tube("left_pulmonary", _LPA_CONTROL + shift, lambda s: np.interp(s, [0, 90], [10.5, 8.0]))
    rpa = _tube("right_pulmonary", _RPA_CONTROL + shift, lambda s: np.interp(s, [0, 90], [10.0, 7.5]))
    return {t.name: t for t in (pt, lpa, rpa)}


def _pa_min_gap(aorta: TubeTruth, heart: _Ellipsoid, tube: TubeTruth):
    """Closest wall-to-wall distance of a pulmonary tube to the aorta outside the heart blood
    pool: ``(gap, point on the tube's axis, foot on the aortic axis, arclength of the foot)``."""
    outside = heart.distance(tube.points) > 0.0
    if not np.any(outside):
        return np.inf, None, None, None
    d, s, foot = aorta.query(tube.points[outside])
    g = d - tube.radius[outside]
    k = int(np.argmin(g))
    return float(g[k]), tube.points[outside][k], foot[k], float(s[k])


def _pulmonary_shifted(aorta: TubeTruth, heart: _Ellipsoid, pa_gap: float):
    """The pulmonary tree translated so that its closest wall-to-wall distance to the aorta
    (outside the heart, where the lumina are separate) equals ``pa_gap`` exactly (fixed-point
    steps). Returns ``(tubes, shift)``."""
    shift = np.zeros(3)
    for _ in range(4):
        pul = _pulmonary_tree(shift)
        best = (np.inf, None, None)
        for t in pul.values():
            g, p_tube, p_foot, _ = _pa_min_gap(aorta, heart, t)
            if g < best[0]:
                best = (g, p_tube, p_foot)
        gap, p_pt, p_ao = best
        direction = _unit(p_pt - p_ao)
        shift = shift + (pa_gap - gap) * direction
    return _pulmonary_tree(shift), shift


# Extended contact (pa_contact_mm): the distal end of the trunk leaves the aorta over at least
# this much aortic arclength, and the left/right pulmonary arteries keep at least this gap.
_PA_RUNOUT_MM = 15.0
_PA_BRANCH_CLEARANCE_MM = 3.0


class _AorticCylinder:
    """Cylindrical coordinates ``(s, phi, delta)`` about the aortic centerline for a tube of
    radius ``r_pt`` at the wall-to-wall gap ``pa_gap + delta``: a point lies in the aorta's
    normal plane at arclength ``s``, at angle ``phi`` from ``ref`` (the side of the aorta the
    trunk lies on), at distance :meth:`rho` ``+ delta`` from the axis."""

    def __init__(self, aorta: TubeTruth, ref, pa_gap: float, r_pt: float):
        self.aorta, self.ref, self.pa_gap, self.r_pt = aorta, ref, pa_gap, r_pt
        self.c = CubicSpline(aorta.arclength, aorta.points)  # smooth c(s) and c'(s)
        self.dc = self.c.derivative()
        self.d2c = self.c.derivative(2)

    def frame(self, s):
        """``(t, e1, e2)`` the unit tangent and the normal-plane axes (``e1`` towards ``ref``)."""
        t = _unit(self.dc(s))
        e1 = _unit(self.ref - (t @ self.ref)[..., None] * t)
        return t, e1, np.cross(t, e1)

    def rho(self, s):
        """Axis-to-axis distance at zero extra gap (``delta = 0``)."""
        return self.aorta.radius_at(s) + self.pa_gap + self.r_pt

    def coordinates(self, p):
        """``(s, phi, delta)`` of one LPS point, with ``p`` exactly in the normal plane at ``s``
        (Newton steps on ``(p - c) . t``)."""
        _, sp, _ = self.aorta.query(np.asarray(p, dtype=np.float64)[None])
        sp = float(sp[0])
        for _ in range(30):
            v, d1, d2 = p - self.c(sp), self.dc(sp), self.d2c(sp)
            step = -float(v @ d1) / float(v @ d2 - d1 @ d1)
            sp += step
            if abs(step) < 1e-12:
                break
        _, e1, e2 = self.frame(sp)
        v = p - self.c(sp)
        return sp, float(math.atan2(v @ e2, v @ e1)), float(np.linalg.norm(v) - self.rho(sp))

    def points_and_radials(self, ss, phi, delta):
        """``(points, radial unit vectors)`` of the coordinates ``(ss, phi, delta)`` (arrays of one
        length)."""
        _, e1, e2 = self.frame(ss)
        radial = np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2
        return self.c(ss) + (self.rho(ss) + delta)[:, None] * radial, radial


def _wrap_angle(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


def _contact_start(cyl: _AorticCylinder, heart: _Ellipsoid, s_bct: float, s_touch: float, length: float) -> float:
    """Start ``s_a`` of the contact: where both cross-sections have cleared the heart blood pool
    by 1 mm, or half the length before the default tree's closest point, whichever is later."""
    grid = np.arange(0.0, s_bct, _STEP_MM)
    _, e1, _ = cyl.frame(grid)
    q = cyl.c(grid) + cyl.rho(grid)[:, None] * e1
    clear = (heart.distance(cyl.c(grid)) >= cyl.aorta.radius_at(grid) + 1.0) & (heart.distance(q) >= cyl.r_pt + 1.0)
    if not np.any(clear):
        raise InputError("pa_contact_mm: the ascending aorta never clears the heart")
    return max(float(grid[np.argmax(clear)]), s_touch - 0.5 * length)


def _bifurcation_lift(cyl: _AorticCylinder, heart: _Ellipsoid, shift, bif0, s_b: float, length: float):
    """Translation of the pulmonary bifurcation ``bif0``: lifted until the trunk has
    ``_PA_RUNOUT_MM`` past the contact's end ``s_b``, then moved posteriorly until the
    left/right pulmonary arteries clear the aorta."""
    aorta = cyl.aorta
    need = max(_PA_BRANCH_CLEARANCE_MM, cyl.pa_gap + 1.0)
    lift = np.zeros(3)
    ok = False
    for _ in range(200):
        s_x = cyl.coordinates(bif0 + lift)[0]
        if s_x < s_b + _PA_RUNOUT_MM:
            lift[2] += 0.5
            continue
        tree = _pulmonary_tree(shift + lift)
        gaps = [_pa_min_gap(aorta, heart, tree[n])[0] for n in ("left_pulmonary", "right_pulmonary")]
        if min(gaps) >= need:
            ok = True
            break
        lift[1] += 0.5
        if lift[1] > 20.0:
            break
    if not ok or lift[2] > 30.0:
        raise InputError(
            f"pa_contact_mm={length:g}: no room for the pulmonary bifurcation above the contact; "
            "use a shorter contact"
        )
    return lift


class _TrunkEnds(NamedTuple):
    """Cylindrical coordinates of the trunk's right-ventricular end (``p``) and of the
    bifurcation (``x``), and the contact ``[s_a, s_b]``."""

    s_p: float
    phi_p: float
    delta_p: float
    s_x: float
    phi_x: float
    delta_x: float
    s_a: float
    s_b: float


def _trunk_axis(cyl: _AorticCylinder, heart: _Ellipsoid, ends: _TrunkEnds):
    """The trunk's axis (LPS points, sampled finely in ``s``): ``delta = 0`` on the contact,
    quadratic (C1) towards the two ends, ``phi`` turning smoothly between them; raised where
    another part of the aorta is closer than the normal-plane foot. Returns ``(ss, fine)``."""
    s_p, phi_p, delta_p, s_x, phi_x, delta_x, s_a, s_b = ends
    ss = np.arange(s_p, s_x, 0.05)
    ss = np.append(ss, s_x)
    phi = np.full_like(ss, 0.0)
    delta = np.zeros_like(ss)
    lo = ss < s_a
    w = ((s_a - ss[lo]) / (s_a - s_p)) ** 2
    phi[lo] = _wrap_angle(phi_p) * w
    delta[lo] = delta_p * w
    up = ~lo
    u = (ss[up] - s_a) / (s_x - s_a)
    phi[up] = _wrap_angle(phi_x) * u * u * (3.0 - 2.0 * u)
    hi = ss > s_b
    delta[hi] = delta_x * ((ss[hi] - s_b) / (s_x - s_b)) ** 2
    fine, radial = cyl.points_and_radials(ss, phi, delta)
    # Where another part of the aorta is closer than the normal-plane foot (its bend towards the
    # arch) or the spline differs from the polyline truth, move out radially by the deficit:
    # raw on the contact (there it is ~1e-4 mm), smoothed beyond it (running maximum over 4 mm,
    # then a 1.5 mm Gaussian, blended in over 3 mm) so the axis stays smooth, tapered to zero
    # at the two ends.
    target = cyl.pa_gap + delta
    outside = heart.distance(fine) > 0.0
    ramp = np.clip(np.maximum(s_a - ss, ss - s_b) / 3.0, 0.0, 1.0)
    taper = np.clip(np.minimum(ss - s_p, s_x - ss) / 5.0, 0.0, 1.0)
    for _ in range(8):
        g = np.full(len(ss), np.inf)
        g[outside] = cyl.aorta.query(fine[outside])[0] - cyl.r_pt
        deficit = np.where(outside, np.maximum(target - g, 0.0), 0.0)
        if deficit.max() < 2e-4:
            break
        smooth = np.maximum(ndimage.gaussian_filter1d(ndimage.maximum_filter1d(deficit, 81), 30.0), deficit)
        delta = delta + (deficit + ramp * (smooth - deficit)) * taper
        fine = cyl.c(ss) + (cyl.rho(ss) + delta)[:, None] * radial
    return ss, fine


def _trunk_tube(fine, r_pt: float, length: float) -> TubeTruth:
    """The trunk as a tube of radius ``r_pt`` around the fine axis, resampled at ``_STEP_MM``;
    :class:`InputError` where it would fold (axis curvature > 0.25 / mm)."""
    seg = np.sqrt(np.sum(np.diff(fine, axis=0) ** 2, axis=1))
    arc_f = np.concatenate([[0.0], np.cumsum(seg)])
    arc = np.linspace(0.0, arc_f[-1], int(math.ceil(arc_f[-1] / _STEP_MM)) + 1)  # both ends kept
    pts = np.stack([np.interp(arc, arc_f, fine[:, k]) for k in range(3)], -1)
    # a fold: the offset beyond the aorta's radius of curvature on the concave side of a bend
    # (with geometry jitter the bifurcation can lie over a sharp bend of the aorta)
    chords = _unit(np.diff(pts, axis=0))
    turn = np.arccos(np.clip(np.sum(chords[1:] * chords[:-1], axis=1), -1.0, 1.0)) / np.diff(arc)[1:]
    if np.max(turn) > 0.25:  # curvature above 0.25 / mm (radius under 4 mm)
        raise InputError(
            f"pa_contact_mm={length:g}: the pulmonary trunk would fold around this aorta's bend; "
            "use a shorter contact or less geometry jitter"
        )
    tan_f = _unit(np.gradient(fine, arc_f, axis=0))
    tan = _unit(np.stack([np.interp(arc, arc_f, tan_f[:, k]) for k in range(3)], -1))
    arc = np.concatenate([[0.0], np.cumsum(np.sqrt(np.sum(np.diff(pts, axis=0) ** 2, axis=1)))])
    return TubeTruth("pulmonary_trunk", pts, arc, np.full(len(arc), r_pt), tan, np.full(len(arc), -1, np.int8))


def _check_pulmonary_clearance(tree: dict, aorta: TubeTruth, heart: _Ellipsoid, pa_gap: float, branches: dict):
    """The contact is the closest approach, and the tree stays clear of the branches."""
    for name, tube in tree.items():
        g = _pa_min_gap(aorta, heart, tube)[0]
        if g < pa_gap - 1e-3:
            raise InputError(f"pa_contact_mm: the {name} comes closer than pa_gap_mm to the aorta")
        for b in branches.values():
            if np.min(b.query(tube.points)[0] - tube.radius) < 1.0:
                raise InputError(f"pa_contact_mm: the {name} runs into the {b.name}")


def _pulmonary_contact(aorta: TubeTruth, heart: _Ellipsoid, pa_gap: float, length: float, shift, branches, seg_fn):
    """The pulmonary tree with its trunk pressed against the ascending aorta over ``length`` mm.

    The trunk's axis is written in cylindrical coordinates about the aortic centerline: at
    aortic arclength ``s`` it lies in the aorta's normal plane, at angle ``phi(s)`` and at
    distance ``r_ao(s) + pa_gap + r_pt + delta(s)`` from the axis, so that its wall-to-wall gap
    to the aorta is exactly ``pa_gap + delta(s)`` (to ``O(r_ao'^2)``). ``delta = 0`` on the
    contact ``[s_a, s_a + length]`` (``s_a``: where both cross-sections have cleared the heart
    blood pool by 1 mm, or half the length before the default tree's closest point, whichever
    is later) and grows quadratically (C1) towards the trunk's two ends: the right-ventricular
    end of the default trunk and the bifurcation, which is lifted (and moved posteriorly) by
    the least amount that leaves the trunk ``_PA_RUNOUT_MM`` of aortic arclength past the
    contact and the left/right pulmonary arteries ``_PA_BRANCH_CLEARANCE_MM`` from the aorta;
    ``phi`` turns smoothly (zero slope at both ends) from the side of the default closest point
    to the bifurcation's side, so the trunk winds slightly around the aorta as it rises. The
    left and right pulmonary arteries are translated with the bifurcation. Where the aorta's
    bend brings another part of it closer than the normal-plane foot (or the spline differs
    from the polyline truth), ``delta`` is raised by the measured deficit; a trunk that would
    still fold (axis curvature > 0.25 / mm) raises :class:`InputError`.

    Returns ``(tubes, (s_a, s_b))``.
    """
    pul0 = _pulmonary_tree(shift)
    pt0 = pul0["pulmonary_trunk"]
    r_pt = float(pt0.radius[0])
    _, p_touch, foot_touch, s_touch = _pa_min_gap(aorta, heart, pt0)
    cyl = _AorticCylinder(aorta, _unit(p_touch - foot_touch), pa_gap, r_pt)

    s_bct = float(aorta.arclength[np.flatnonzero(seg_fn(aorta.arclength) >= 1)[0]])
    s_a = _contact_start(cyl, heart, s_bct, s_touch, length)
    s_b = s_a + length
    bif0 = pul0["left_pulmonary"].points[0]  # the bifurcation control point (left and right start there)
    lift = _bifurcation_lift(cyl, heart, shift, bif0, s_b, length)
    s_x, phi_x, delta_x = cyl.coordinates(bif0 + lift)
    s_p, phi_p, delta_p = cyl.coordinates(pt0.points[0])  # right-ventricular end (in the heart)
    # (inside the heart the default trunk may come closer to the root than the contact; its
    # start is then moved out radially, still in the right ventricle)
    delta_p = max(delta_p, 3.0)
    if not (s_p < s_a - 5.0 and delta_x >= 0.0):
        raise InputError("pa_contact_mm: the pulmonary trunk's ends do not fit around the contact")

    _, fine = _trunk_axis(cyl, heart, _TrunkEnds(s_p, phi_p, delta_p, s_x, phi_x, delta_x, s_a, s_b))
    tree = _pulmonary_tree(shift + lift)
    tree["pulmonary_trunk"] = _trunk_tube(fine, r_pt, length)
    _check_pulmonary_clearance(tree, aorta, heart, pa_gap, branches)
    return {n: tree[n] for n in ("pulmonary_trunk", "left_pulmonary", "right_pulmonary")}, (float(s_a), float(s_b))


class _AorticTube(NamedTuple):
    """The aorta and its landmarks: ``s_branch`` the branch origins' arclengths by name,
    ``s_bct`` / ``s_isthmus`` the arch's ends, ``seg_fn`` arclength -> segment code."""

    tube: TubeTruth
    s_branch: dict
    s_bct: float
    s_isthmus: float
    seg_fn: Callable


def _aortic_tube(control, heart: _Ellipsoid, radius_scale: float, table, diaphragm_z: float) -> _AorticTube:
    """The aorta around the centerline of ``control``, with its branch origins (``table``:
    ``_BRANCHES`` or ``_BRANCHES_REALISTIC``)."""
    pts, arc, tan = _dense_curve(control)
    if heart.distance(pts[:1])[0] > -8.0:
        raise InputError("the jittered aortic root left the heart; reduce geometry_jitter_mm")
    i_apex = int(np.argmax(pts[:, 2]))
    s_apex = arc[i_apex]
    s_branch = {row[0]: s_apex + row[1] * radius_scale for row in table}
    s_bct, s_lsa = s_branch["brachiocephalic"], s_branch["left_subclavian"]
    r_lsa = [row[2] for row in table if row[0] == "left_subclavian"][0] * radius_scale
    s_isthmus = s_lsa + 1.5 * 2 * r_lsa
    below = np.flatnonzero((pts[:, 2] <= diaphragm_z) & (arc > s_apex))
    if len(below) == 0:
        raise InputError("the aortic centerline does not reach the diaphragm")
    s_dia = arc[below[0]]

    def seg_fn(a):
        return np.where(a < s_bct, 0, np.where(a <= s_isthmus, 1, 2)).astype(np.int8)

    radius = _radius_profile(arc, s_bct, s_lsa, s_isthmus, s_dia, radius_scale)
    return _AorticTube(TubeTruth("aorta", pts, arc, radius, tan, seg_fn(arc)), s_branch, s_bct, s_isthmus, seg_fn)


def _branch_tubes(aorta: TubeTruth, s_branch: dict, radius_scale: float, branch_anatomy: str) -> dict:
    """The supra-aortic branches, by name, starting at the arclengths ``s_branch``."""
    branches = {}
    if branch_anatomy == "default":
        for name, _, r_b, offsets in _BRANCHES:
            origin = aorta.point_at(s_branch[name])
            ctrl = _bezier_control(origin, offsets)
            branches[name] = _tube(name, ctrl, lambda s, r=r_b * radius_scale: np.full_like(s, r))
    else:
        for name, _, r_b, angle, lean, distal in _BRANCHES_REALISTIC:
            branches[name] = _realistic_branch(name, aorta, s_branch[name], r_b * radius_scale, angle, lean, distal)
    return branches


def _spine(aorta: TubeTruth):
    """Vertebral column, bodies and posterior arch, moved posteriorly until the vertebral
    bodies keep >= 3 mm (plus the aortic wall) from the aorta. Returns ``(column, vertebrae,
    posterior)``."""
    semi = np.array([21.0, 17.0])
    y_spine = 68.0
    for _ in range(3):
        col = _EllipticCylinder(np.array([0.0, y_spine]), semi)
        ang = np.linspace(0, 2 * np.pi, 90, endpoint=False)
        zz = np.arange(-250.0, 60.0, 5.0)
        ring = np.stack([semi[0] * np.cos(ang), y_spine + semi[1] * np.sin(ang)], -1)
        samples = np.concatenate([np.column_stack([ring, np.full(len(ang), z)]) for z in zz])
        d = aorta.query(samples, upper=60.0)[0]
        deficit = (3.0 + 2.0) - np.min(d)
        if deficit <= 0:
            break
        y_spine += deficit + 0.1
    col = _EllipticCylinder(np.array([0.0, y_spine]), semi)
    vertebrae = _Vertebrae(col, z0=-150.0, pitch=28.0, height=22.0)
    canal_c = np.array([0.0, y_spine + semi[1] + 8.0])
    posterior = _Annulus(_EllipticCylinder(canal_c, np.array([15.0, 14.0])), _EllipticCylinder(canal_c, np.array([8.0, 7.0])))
    return col, vertebrae, posterior


def _build_anatomy(anatomy: "PhantomAnatomy", rng) -> _Anatomy:
    """The phantom's structures for ``anatomy`` (values already checked), the centerline
    jittered with ``rng``."""
    radius_scale, jitter = float(anatomy.radius_scale), float(anatomy.geometry_jitter_mm)
    pa_gap, branch_anatomy = float(anatomy.pa_gap_mm), str(anatomy.branch_anatomy)
    control = _AORTA_CONTROL + (rng.normal(0.0, jitter, _AORTA_CONTROL.shape) if jitter else 0.0)
    heart = _Ellipsoid(np.array([22.0, -28.0, -90.0]), np.array([58.0, 46.0, 48.0]), _rot("z", -20.0))
    table = _BRANCHES if branch_anatomy == "default" else _BRANCHES_REALISTIC
    diaphragm_z = -160.0
    ao = _aortic_tube(control, heart, radius_scale, table, diaphragm_z)
    aorta, s_bct, s_isthmus = ao.tube, ao.s_bct, ao.s_isthmus
    branches = _branch_tubes(aorta, ao.s_branch, radius_scale, branch_anatomy)

    pulmonary, shift = _pulmonary_shifted(aorta, heart, pa_gap)
    pa_contact_range = None
    if anatomy.pa_contact_mm is not None:
        pulmonary, pa_contact_range = _pulmonary_contact(
            aorta, heart, pa_gap, float(anatomy.pa_contact_mm), shift, branches, ao.seg_fn
        )

    lungs = [
        _Ellipsoid(np.array([-85.0, 15.0, -45.0]), np.array([60.0, 85.0, 115.0]), np.eye(3)),
        _Ellipsoid(np.array([90.0, 20.0, -50.0]), np.array([58.0, 85.0, 110.0]), np.eye(3)),
    ]
    body = _EllipticCylinder(np.array([0.0, 10.0]), np.array([165.0, 120.0]))
    col, vertebrae, posterior = _spine(aorta)
    seg_ranges = {
        "ascending": (0.0, float(s_bct)),
        "arch": (float(s_bct), float(s_isthmus)),
        "descending": (float(s_isthmus), float(aorta.length)),
    }
    return _Anatomy(
        aorta, branches, pulmonary, heart, heart.offset(9.0), lungs, body, col, vertebrae, posterior,
        seg_ranges, diaphragm_z, float(pa_gap), 2.0, pa_contact_range,
    )


# =============================================================================================
# Rendering
# =============================================================================================
def _index_bbox(lo, hi, inv_affine, shape, margin_vox=1):
    """Index-space bounding box (per axis slice) of the LPS box [lo, hi]."""
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    idx = corners @ inv_affine[:3, :3].T + inv_affine[:3, 3]
    a = np.floor(idx.min(axis=0)).astype(int) - margin_vox
    b = np.ceil(idx.max(axis=0)).astype(int) + margin_vox + 1
    a = np.clip(a, 0, np.asarray(shape))
    b = np.clip(b, 0, np.asarray(shape))
    return a, b


class _LazyPoints:
    """LPS voxel centres of a box of the grid, computed only for the requested flat indices."""

    def __init__(self, origin, m, edges):
        self.m = tuple(int(v) for v in m)
        # per-axis offsets, so a point is three gathers and two additions
        self.a0 = np.arange(self.m[0])[:, None] * edges[:, 0] + origin
        self.a1 = np.arange(self.m[1])[:, None] * edges[:, 1]
        self.a2 = np.arange(self.m[2])[:, None] * edges[:, 2]

    def __len__(self):
        return int(np.prod(self.m))

    def __getitem__(self, flat):
        flat = np.asarray(flat)
        ij, k = np.divmod(flat, self.m[2])
        i, j = np.divmod(ij, self.m[1])
        return self.a0[i] + self.a1[j] + self.a2[k]


class _Blocks:
    """A grid cut into culling blocks of ``blk`` voxels (for 1-Lipschitz-bounded distances:
    a block whose centre lies farther than ``L r_b`` from a wall, ``r_b`` its half-diagonal,
    is wholly inside or outside, so only blocks that straddle a wall are evaluated per voxel).

    ``origin``: LPS of the grid's first voxel centre; ``m``: its shape; ``edges``: voxel edge
    vectors (columns). Voxel centres are computed on demand (``points[flat_indices]``).
    """

    def __init__(self, origin, m, blk, edges):
        m = np.asarray(m)
        self.points = _LazyPoints(np.asarray(origin, dtype=np.float64), m, edges)
        b = np.asarray(blk)
        nb = -(-m // b)
        ib = np.stack(np.meshgrid(*[np.arange(k) for k in nb], indexing="ij"), -1).reshape(-1, 3)
        cidx = ib * b + (b - 1) / 2.0  # full-size block centres (overhanging blocks: safe)
        self.centres = cidx @ edges.T + origin
        corners = np.array([[sx, sy, 1.0] for sx in (-1, 1) for sy in (-1, 1)]) * (b - 1) / 2.0
        self.r_b = float(np.max(_norm(corners @ edges.T)))
        ax = [np.arange(m[k]) // b[k] for k in range(3)]
        ax = [a.astype(np.int32) for a in ax]
        self.bid = ((ax[0][:, None, None] * int(nb[1]) + ax[1][None, :, None]) * int(nb[2]) + ax[2][None, None, :]).reshape(-1)

    def classify(self, d_centres, lo, hi, lipschitz=1.0):
        """Per voxel: ``-1`` wholly inside (d < lo everywhere in the block), ``+1`` wholly
        outside (d > hi), ``0`` to be evaluated."""
        r = lipschitz * self.r_b
        cls = np.zeros(len(d_centres), np.int8)
        cls[d_centres < lo - r] = -1
        cls[d_centres > hi + r] = 1
        return cls[self.bid]


def _shape_eval(obj, blocks: _Blocks, band, lipschitz):
    """Distance to an analytic shape on a culled grid: exact in straddling blocks, ``-inf``
    in blocks wholly inside and ``+inf`` in blocks wholly outside."""
    cls = blocks.classify(obj.distance(blocks.centres), -band, band, lipschitz)
    d = np.where(cls < 0, -np.inf, np.inf)
    sel = np.flatnonzero(cls == 0)
    if len(sel):
        d[sel] = obj.distance(blocks.points[sel])
    return d


def _paint(I, lab, d, layer: "_Layer", pts, edges, band):
    """Compose one analytic layer in place: ``I <- I (1 - f) + value f``, its label where
    ``d < 0``."""
    inside = d < -band
    I[inside] = layer.value
    near = np.flatnonzero(np.abs(d) <= band)
    if len(near):
        f = box_fraction(d[near], layer.solid.normal(pts[near]), edges)
        I[near] = I[near] * (1.0 - f) + layer.value * f
    lab[d < 0] = layer.code


class _TubeDistance(NamedTuple):
    """Signed distance to a tube on a culled grid: ``d`` per voxel (``inf`` outside reach,
    ``-inf`` in blocks wholly inside), and, for the refined voxels (sorted flat indices
    ``idx``), the foot point and axis tangent."""

    d: np.ndarray
    idx: np.ndarray
    foot: np.ndarray
    tangent: np.ndarray


class _TubeUnion(NamedTuple):
    """A union of tubes: ``d`` the least distance per voxel, ``owner`` the index (into
    ``members``) of the tube that attains it."""

    d: np.ndarray
    owner: np.ndarray
    members: list


def _tube_eval(tube: TubeTruth, blocks: _Blocks, band, margin) -> _TubeDistance:
    """A tube's :class:`_TubeDistance` on the grid of ``blocks``; exact only within ``band``
    of the lumen's wall and of the outer wall ``margin`` farther out."""
    pts = blocks.points
    d = np.full(len(pts), np.inf)
    reach = float(tube.radius.max() + margin + band + blocks.r_b + 1.0)
    # block centres: only those in the tube's box, and exact values only near the thresholds
    r = blocks.r_b + 0.5
    lo, hi = tube.bbox(margin + band + r)
    c = blocks.centres
    inb = np.flatnonzero(np.all((c >= lo) & (c <= hi), axis=1))
    dc = np.full(len(c), np.inf)
    if len(inb) == 0:
        return _TubeDistance(d, inb, np.zeros((0, 3)), np.zeros((0, 3)))
    dc[inb] = tube.query(c[inb], upper=reach, refine_band=(-band - r, margin + band + r))[0]
    cls = blocks.classify(dc, -band, margin + band)
    d[cls < 0] = -np.inf
    sel = np.flatnonzero(cls == 0)
    if len(sel) == 0:
        return _TubeDistance(d, sel, np.zeros((0, 3)), np.zeros((0, 3)))
    dd, ss, ff = tube.query(pts[sel], upper=float(tube.radius.max() + margin + band + 1.0), refine_band=(-band, margin + band))
    d[sel] = dd
    ok = np.isfinite(dd)
    sel, ss, ff = sel[ok], ss[ok], ff[ok]
    return _TubeDistance(d, sel, ff, tube.tangent_at(ss))


def _group(evals: list[_TubeDistance]) -> _TubeUnion:
    """The union of tubes."""
    d = evals[0].d.copy()
    owner = np.zeros(len(d), np.int8)
    for k, e in enumerate(evals[1:], start=1):
        better = e.d < d
        d[better] = e.d[better]
        owner[better] = k
    return _TubeUnion(d, owner, evals)


def _tube_fraction(group: _TubeUnion, rel, p, edges, band, offset=0.0):
    """Occupancy of ``{d < offset}`` at voxels ``rel`` (points ``p``) for a union of tubes
    (box model plus the mean circumferential-curvature correction
    ``sum_i (t . a_i)^2 / 12 / (2 rho)``)."""
    d_all, owner_all, evals = group
    dd = d_all[rel] - offset
    f = (dd < 0).astype(np.float64)
    near = np.flatnonzero(np.abs(dd) < band)
    if len(near) == 0:
        return f
    owner = owner_all[rel[near]]
    foot = np.zeros((len(near), 3))
    tan = np.zeros((len(near), 3))
    for k, (_, idx, fk, tk) in enumerate(evals):
        m = np.flatnonzero(owner == k)
        if len(m):
            pos = np.searchsorted(idx, rel[near[m]])
            foot[m], tan[m] = fk[pos], tk[pos]
    rad = p[near] - foot
    rho = _norm(rad)
    nrm = rad / np.maximum(rho, 1e-12)[:, None]
    circ = _unit(np.cross(tan, nrm))
    var = ((circ @ edges) ** 2).sum(axis=-1) / 12.0
    f[near] = box_fraction(dd[near] + var / (2.0 * np.maximum(rho, 1.0)), nrm, edges)
    return f


def _calc_eval(calcs, blocks: _Blocks, edges, band):
    """Calcified plaques on a grid box: sorted flat indices of the voxels they touch, their
    summed occupancy, occupancy-weighted value, and whether the voxel centre is inside one."""
    lp = blocks.points
    m = np.asarray(lp.m)
    origin = lp.a0[0]
    inv_e = np.linalg.inv(edges)
    per_axis = np.linalg.norm(inv_e, axis=1)  # index extent per mm along each axis
    idx, f, fv, inside = [], [], [], []
    for c in calcs:
        ci = inv_e @ (c.centre - origin)
        ext = (c.radius + band) * per_axis
        lo = np.maximum(np.floor(ci - ext).astype(int), 0)
        hi = np.minimum(np.ceil(ci + ext).astype(int) + 1, m)
        if np.any(hi <= lo):
            continue
        g = np.stack(np.meshgrid(*[np.arange(lo[k], hi[k]) for k in range(3)], indexing="ij"), -1).reshape(-1, 3)
        pts = g @ edges.T + origin
        fk = _ball_box_fraction(pts, c.centre, c.radius, edges)
        keep = fk > 0.0
        if not np.any(keep):
            continue
        idx.append(np.ravel_multi_index(tuple(g[keep].T), tuple(m)))
        f.append(fk[keep])
        fv.append(fk[keep] * c.value)
        inside.append(c.distance(pts[keep]) < 0.0)
    if not idx:
        return np.zeros(0, np.int64), np.zeros(0), np.zeros(0), np.zeros(0, bool)
    idx, f, fv, inside = (np.concatenate(v) for v in (idx, f, fv, inside))
    u, inv = np.unique(idx, return_inverse=True)
    return (u, np.bincount(inv, f, len(u)), np.bincount(inv, fv, len(u)),
            np.bincount(inv, inside.astype(float), len(u)) > 0)


def _lipschitz(obj) -> float:
    """Bound on the Lipschitz constant of a shape's first-order distance estimate."""
    semi = getattr(obj, "semi", None)
    if semi is None:
        cyl = getattr(obj, "column", None) or getattr(obj, "outer", obj)
        semi = cyl.semi_xy
    return float(np.max(semi) / np.min(semi)) + 0.25


class _RenderGrid:
    """The voxel grid as rendered: slabs of ``slab`` slices along axis 0 (bounded memory),
    culling blocks ``blk`` (voxels per axis, ~``_CULL_MM`` wide) and the partial-volume band
    ``band`` (mm: half the voxel's edge sum, plus a margin)."""

    def __init__(self, affine, shape):
        self.affine, self.shape = affine, shape
        self.edges = affine[:3, :3]
        self.inv = np.linalg.inv(affine)
        self.band = 0.5 * float(np.linalg.norm(self.edges, axis=0).sum()) + 0.05
        sp = np.linalg.norm(self.edges, axis=0)
        self.slab = int(max(1, min(shape[0], 2_000_000 // (shape[1] * shape[2]))))
        blk = np.maximum(1, np.round(_CULL_MM / sp)).astype(int)  # culling blocks ~3.5 mm wide
        blk[0] = min(blk[0], self.slab)
        self.blk = blk

    def block(self, box, k0, k1):
        """The part of an index box in slab ``[k0, k1)``: ``(slab slices, (lo0, hi0))``, or None."""
        a, b = box
        lo0, hi0 = max(a[0], k0), min(b[0], k1)
        if hi0 <= lo0 or b[1] <= a[1] or b[2] <= a[2]:
            return None
        return (slice(lo0 - k0, hi0 - k0), slice(a[1], b[1]), slice(a[2], b[2])), (lo0, hi0)

    def blocks_of(self, bk) -> "_Blocks":
        """The culling blocks of a slab block from :meth:`block`."""
        (_, s1, s2), (lo0, hi0) = bk
        origin = self.affine[:3, :3] @ np.array([lo0, s1.start, s2.start], float) + self.affine[:3, 3]
        return _Blocks(origin, (hi0 - lo0, s1.stop - s1.start, s2.stop - s2.start), self.blk, self.edges)


class _Layer(NamedTuple):
    """One analytic tissue layer: a solid (``distance``, ``normal``, ``bbox``), its value and label."""

    solid: Any
    value: float
    code: int


def _tissue_layers(anat: _Anatomy, iv: PhantomIntensities) -> list[_Layer]:
    """The tissues around the vessels, painted in this order (later ones over earlier)."""
    layers = [_Layer(anat.body, iv.soft_tissue, LABELS["body"])]
    layers += [_Layer(lung, iv.lung, LABELS["lung"]) for lung in anat.lungs]
    layers += [
        _Layer(anat.spine_column, iv.disc, LABELS["bone"]),
        _Layer(anat.vertebrae, iv.vertebral_body, LABELS["bone"]),
        _Layer(anat.posterior, iv.posterior_arch, LABELS["bone"]),
        _Layer(anat.myocardium, iv.myocardium, LABELS["myocardium"]),
    ]
    return layers


def _layer_boxes(layers, grid: _RenderGrid) -> list:
    """Index box of each layer's wall band."""
    band = grid.band
    return [_index_bbox(*(np.asarray(b) + np.array([[-band], [band]])), grid.inv, grid.shape)
            for b in (layer.solid.bbox() for layer in layers)]


def _paint_tissues(I, lab, layers, boxes, grid: _RenderGrid, k0: int, k1: int) -> None:
    """Paint the tissue layers (index ``boxes``) into slab ``[k0, k1)`` (``I``, ``lab``: the
    slab, in place)."""
    band = grid.band
    for layer, box in zip(layers, boxes):
        bk = grid.block(box, k0, k1)
        if bk is None:
            continue
        sub = bk[0]
        blocks = grid.blocks_of(bk)
        d = _shape_eval(layer.solid, blocks, band, _lipschitz(layer.solid))
        Is = I[sub].reshape(-1)
        ls = lab[sub].reshape(-1)
        _paint(Is, ls, d, layer, blocks.points, grid.edges, band)
        I[sub] = Is.reshape(I[sub].shape)
        lab[sub] = ls.reshape(lab[sub].shape)


def _vessel_box(anat: _Anatomy, grid: _RenderGrid):
    """Index box of everything the vessel pass paints: tubes with their walls, the heart blood
    pool and the plaques."""
    band = grid.band
    tubes = [anat.aorta, *anat.branches.values(), *anat.pulmonary.values()]
    extra = [(c.centre - c.radius, c.centre + c.radius) for c in anat.calcifications]
    lo_v = np.min([t.bbox(anat.wall)[0] for t in tubes] + [anat.heart.bbox()[0]] + [e[0] for e in extra], axis=0) - band
    hi_v = np.max([t.bbox(anat.wall)[1] for t in tubes] + [anat.heart.bbox()[1]] + [e[1] for e in extra], axis=0) + band
    return _index_bbox(lo_v, hi_v, grid.inv, grid.shape)


class _VesselGroups(NamedTuple):
    """Culled distances of one grid box: tube unions (:func:`_group`) of the aorta, the
    branches, the pulmonary tree and all of them, and the heart blood pool's distance."""

    aorta: _TubeUnion
    branches: _TubeUnion
    pulmonary: _TubeUnion
    all: _TubeUnion
    heart: np.ndarray


def _vessel_groups(anat: _Anatomy, blocks: _Blocks, band: float) -> _VesselGroups:
    """The vessels' and the heart blood pool's distances on the grid of ``blocks``."""
    ev_ao = _tube_eval(anat.aorta, blocks, band, anat.wall)
    ev_br = [_tube_eval(t, blocks, band, anat.wall) for t in anat.branches.values()]
    ev_pa = [_tube_eval(t, blocks, band, anat.wall) for t in anat.pulmonary.values()]
    g_ao, g_br, g_pa = _group([ev_ao]), _group(ev_br), _group(ev_pa)
    g_all = _group([ev_ao, *ev_br, *ev_pa])
    d_heart_all = _shape_eval(anat.heart, blocks, band, _lipschitz(anat.heart))
    return _VesselGroups(g_ao, g_br, g_pa, g_all, d_heart_all)


class _PlaqueFill(NamedTuple):
    """Plaques at the evaluated voxels: summed occupancy ``f``, occupancy-weighted value
    ``fv``, and the positions whose voxel centre lies inside one."""

    f: np.ndarray
    fv: np.ndarray
    inside: np.ndarray


def _plaques_at(rel, calc) -> _PlaqueFill:
    """:func:`_calc_eval`'s result ``calc`` spread onto the evaluated voxels ``rel``."""
    c_idx, c_f, c_fv, c_in = calc
    pos = np.searchsorted(rel, c_idx)
    f_c = np.zeros(len(rel))
    fv_c = np.zeros(len(rel))
    f_c[pos], fv_c[pos] = c_f, c_fv
    return _PlaqueFill(f_c, fv_c, pos[c_in])


class _Occupancy(NamedTuple):
    """Per evaluated voxel: lumen fractions of the aorta, the branches, the pulmonary tree
    and the heart blood pool."""

    aorta: np.ndarray
    branches: np.ndarray
    pulmonary: np.ndarray
    heart: np.ndarray


def _occupancy(groups: _VesselGroups, anat: _Anatomy, rel, p, grid: _RenderGrid) -> _Occupancy:
    """Lumen fractions at the evaluated voxels ``rel`` (LPS points ``p``, ``(len(rel), 3)``)."""
    edges, band = grid.edges, grid.band
    d_heart = groups.heart[rel]
    f_heart = np.where(d_heart < -band, 1.0, 0.0)
    hn = np.flatnonzero(np.abs(d_heart) <= band)
    if len(hn):
        f_heart[hn] = box_fraction(d_heart[hn], anat.heart.normal(p[hn]), edges)
    f_ao = _tube_fraction(groups.aorta, rel, p, edges, band)
    f_br = _tube_fraction(groups.branches, rel, p, edges, band)
    f_pa = _tube_fraction(groups.pulmonary, rel, p, edges, band)
    return _Occupancy(f_ao, f_br, f_pa, f_heart)


def _dissection_parts(dis: "Dissection", groups: _VesselGroups, rel, p, grid: _RenderGrid):
    """``(false-lumen fraction, flap fraction, lumen part)`` at the evaluated voxels near the
    aorta within the flap's box (zero elsewhere)."""
    band = grid.band
    dis_lo, dis_hi = dis.bbox(band + 1.0)
    ff = np.zeros(len(rel))
    fl = np.zeros(len(rel))
    part = np.zeros(len(rel), np.int8)
    cand = np.flatnonzero((groups.aorta.d[rel] < band) & np.all((p >= dis_lo) & (p <= dis_hi), axis=1))
    if len(cand):
        ff[cand], fl[cand], part[cand] = dis.fractions(p[cand], grid.edges)
    return ff, fl, part


def _blood_fill(iv: PhantomIntensities, occ: _Occupancy, dis, dis_parts, plaques: _PlaqueFill | None):
    """``(occupancy, mean value)`` of the blood (and plaques) per evaluated voxel.

    Overlapping members of one group: ``1 - prod(1 - f)`` (exact where they are disjoint or
    nested); the aortic group (aorta, branches, heart) and the pulmonary tree outside the heart
    are disjoint, so their occupancies add, as do the plaques'. The aortic group's false lumen
    and flap take other values."""
    f_ao, f_br, f_pa, f_heart = occ
    f_a = 1.0 - (1.0 - f_ao) * (1.0 - f_br) * (1.0 - f_heart)
    f_p = f_pa * (1.0 - f_heart)
    if plaques is None and dis is None:
        fb = np.minimum(f_a + f_p, 1.0)
        vb = (iv.blood * f_a + iv.pulmonary_blood * f_p) / np.maximum(f_a + f_p, 1e-12)
        return fb, vb
    num = iv.blood * f_a + iv.pulmonary_blood * f_p
    tot = f_a + f_p
    if dis is not None:
        ff, fl, _ = dis_parts
        lum = f_ao * (1.0 - f_heart)
        v_false = iv.soft_tissue + dis.false_lumen_factor * (iv.blood - iv.soft_tissue)
        num = num - (iv.blood - v_false) * lum * ff - (iv.blood - iv.soft_tissue) * lum * fl
    if plaques is not None:
        num = num + plaques.fv
        tot = tot + plaques.f
    return np.minimum(tot, 1.0), num / np.maximum(tot, 1e-12)


def _label_lumina(lr, groups: _VesselGroups, rel, part) -> None:
    """Blood labels at the evaluated voxels (in place): heart blood pool over the vessels,
    outside it the aorta over the branches over the pulmonary tree; dissection parts."""
    d_heart = groups.heart[rel]
    lr[d_heart < 0] = LABELS["heart_blood"]
    lr[(groups.pulmonary.d[rel] < 0) & (d_heart >= 0)] = LABELS["pulmonary_artery"]
    lr[(groups.branches.d[rel] < 0) & (d_heart >= 0)] = LABELS["branch"]
    lr[(groups.aorta.d[rel] < 0) & (d_heart >= 0)] = LABELS["aorta"]
    if part is not None:
        in_ao = lr == LABELS["aorta"]
        lr[in_ao & (part == 2)] = LABELS["false_lumen"]
        lr[in_ao & (part == 3)] = LABELS["dissection_flap"]


def _paint_vessels(I, lab, afrac, anat: _Anatomy, iv: PhantomIntensities, grid: _RenderGrid, bk) -> None:
    """Paint vessel walls, blood, plaques and the flap into the slab block ``bk`` (``I``,
    ``lab``, ``afrac``: the slab, in place), only at voxels touched by a vessel wall, a lumen,
    a plaque or the heart blood pool."""
    sub = bk[0]
    blocks = grid.blocks_of(bk)
    edges, band = grid.edges, grid.band
    groups = _vessel_groups(anat, blocks, band)
    touched = (groups.all.d < anat.wall + band) | (groups.heart < band)
    calc = _calc_eval(anat.calcifications, blocks, edges, band) if anat.calcifications else None
    if calc is not None:
        touched[calc[0]] = True
    rel = np.flatnonzero(touched)
    if not len(rel):
        return
    p = blocks.points[rel]
    Is = I[sub].reshape(-1)
    ls = lab[sub].reshape(-1)
    Ir, lr = Is[rel], ls[rel]
    # vessel walls (soft tissue) under the blood
    fw = _tube_fraction(groups.all, rel, p, edges, band, offset=anat.wall)
    Ir = Ir * (1 - fw) + iv.soft_tissue * fw
    lr[groups.all.d[rel] < anat.wall] = LABELS["vessel_wall"]
    plaques = None
    if calc is not None:
        plaques = _plaques_at(rel, calc)
        lr[plaques.inside] = LABELS["calcification"]
    occ = _occupancy(groups, anat, rel, p, grid)
    dis = anat.dissection
    dis_parts = _dissection_parts(dis, groups, rel, p, grid) if dis is not None else None
    fb, vb = _blood_fill(iv, occ, dis, dis_parts, plaques)
    Ir = Ir * (1 - fb) + vb * fb
    _label_lumina(lr, groups, rel, None if dis_parts is None else dis_parts[2])
    Is[rel], ls[rel] = Ir, lr
    I[sub] = Is.reshape(I[sub].shape)
    lab[sub] = ls.reshape(lab[sub].shape)
    af = np.zeros(len(Is), np.float32)
    af[rel] = occ.aorta * (1.0 - occ.heart)
    afrac[sub] = af.reshape(I[sub].shape)


def _add_noise(I, modality: str, noise_sigma: float, rng):
    """``I`` with noise of deviation ``noise_sigma``: Rician for MR, Gaussian for CT."""
    if noise_sigma <= 0:
        return I
    n_a = rng.standard_normal(I.shape, dtype=np.float32) * noise_sigma
    if modality == "MR":
        n_b = rng.standard_normal(I.shape, dtype=np.float32) * noise_sigma
        return np.sqrt((I + n_a) ** 2 + n_b**2)
    return I + n_a


def _render(anat: _Anatomy, affine, shape, iv: PhantomIntensities, modality, noise_sigma, rng):
    """Voxel values, aortic occupancy and labels, slab by slab along axis 0 (bounded memory);
    each structure is evaluated only inside its bounding box and, there, only in the culling
    blocks that straddle its wall."""
    grid = _RenderGrid(affine, shape)
    img = np.empty(shape, np.float32)
    afrac = np.zeros(shape, np.float32)
    labels = np.zeros(shape, np.uint8)
    layers = _tissue_layers(anat, iv)
    boxes = _layer_boxes(layers, grid)
    vbox = _vessel_box(anat, grid)
    for k0 in range(0, shape[0], grid.slab):
        k1 = min(k0 + grid.slab, shape[0])
        I = np.full((k1 - k0,) + shape[1:], iv.air)
        lab = np.zeros(I.shape, np.uint8)
        _paint_tissues(I, lab, layers, boxes, grid, k0, k1)
        bk = grid.block(vbox, k0, k1)
        if bk is not None:
            _paint_vessels(I, lab, afrac[k0:k1], anat, iv, grid, bk)
        img[k0:k1] = _add_noise(I, modality, noise_sigma, rng)
        labels[k0:k1] = lab
    return img, afrac, labels


# =============================================================================================
# Public API
# =============================================================================================
DEFAULT_SHAPE = (120, 160, 160)
DEFAULT_SPACING = (2.0, 1.6, 1.6)
DEFAULT_CENTRE = (0.0, 5.0, -40.0)


_ANATOMY_NUMBERS = ("radius_scale", "geometry_jitter_mm", "pa_gap_mm", "pa_contact_mm", "calcifications",
                    "calcification_seed", "flap_thickness_mm", "false_lumen_factor", "dissection_twist_deg")
_ANATOMY_OPTIONAL = ("pa_contact_mm", "calcification_seed")  # None: the default behaviour


@dataclasses.dataclass(frozen=True)
class PhantomAnatomy:
    """The phantom's anatomy and pathology (``anatomy`` of :func:`make_phantom`); the defaults
    are the standard phantom. Values are checked on construction (:class:`InputError`).

    Attributes:
        centre_lps: LPS mm position of the grid's centre.
        radius_scale: factor on the aortic and branch radii, in [0.5, 1.5].
        geometry_jitter_mm: standard deviation (mm) of random offsets of the aortic centerline's
            control points, in [0, 6] (anatomical variation).
        pa_gap_mm: wall-to-wall distance between the pulmonary arteries and the aorta, in
            (0, 10] (the default 0.6 mm is well below the voxel size: partial-volume contact).
        pa_contact_mm: ``None`` (default): the pulmonary tree touches the ascending aorta at
            one closest point. A length in [10, 45] mm (anatomically 20--40): the pulmonary
            trunk is pressed against the ascending aorta at the gap ``pa_gap_mm`` over that
            much aortic arclength (:attr:`PhantomTruth.pa_contact_range`; see the module
            docstring). With ``geometry_jitter_mm`` some aortas leave no room for a smooth
            trunk (``InputError``).
        branch_anatomy: ``"default"`` (the standard phantom's branches) or ``"realistic"``: supra-aortic
            branches with published ostial diameters, spacing and take-off angles (see the
            module docstring).
        calcifications: number of calcified plaques (0--200) in the wall of the arch and the
            descending aorta (above the diaphragm), radius 0.8--2 mm, touching the lumen from
            outside (:attr:`PhantomTruth.calcifications`); the lumen is unchanged.
        calcification_seed: seed of the plaques' positions, sizes and values (default: the
            phantom's ``seed``; an independent stream of it).
        dissection: split the descending aorta's lumen by an intimal flap into a true lumen
            (smaller, bright) and a false lumen (larger, darker); :attr:`PhantomTruth.dissection`.
        flap_thickness_mm: the flap's thickness, in [0.5, 3] mm (anatomically 1--2).
        false_lumen_factor: the false lumen's enhancement over soft tissue as a fraction of the
            true lumen's, in [0.2, 0.95] (anatomically 0.4--0.8).
        dissection_extent_mm: ``(a, b)`` the flap's extent in mm of aortic arclength below the
            start of the descending segment (the isthmus); it must end above the diaphragm
            (checked when the phantom is built).
        dissection_twist_deg: the flap's total spiral turn about the centerline, in
            [-720, 720] degrees.
    """

    centre_lps: Sequence[float] = DEFAULT_CENTRE
    radius_scale: float = 1.0
    geometry_jitter_mm: float = 0.0
    pa_gap_mm: float = 0.6
    pa_contact_mm: float | None = None
    branch_anatomy: str = "default"
    calcifications: int = 0
    calcification_seed: int | None = None
    dissection: bool = False
    flap_thickness_mm: float = 1.5
    false_lumen_factor: float = 0.6
    dissection_extent_mm: tuple[float, float] = (15.0, 150.0)
    dissection_twist_deg: float = 120.0

    def __post_init__(self):
        try:
            centre = np.asarray(self.centre_lps, dtype=np.float64)
        except (TypeError, ValueError):
            centre = np.zeros(0)
        if centre.shape != (3,):
            raise InputError("centre_lps must be three coordinates (mm)")
        for name in _ANATOMY_NUMBERS:
            value = getattr(self, name)
            if not isinstance(value, numbers.Real) and not (value is None and name in _ANATOMY_OPTIONAL):
                raise InputError(f"{name} must be a number, got {value!r}")
        if not (0.5 <= self.radius_scale <= 1.5):
            raise InputError(f"radius_scale must lie in [0.5, 1.5], got {self.radius_scale}")
        if not (0.0 <= self.geometry_jitter_mm <= 6.0):
            raise InputError(f"geometry_jitter_mm must lie in [0, 6] mm, got {self.geometry_jitter_mm}")
        if not (0.0 < self.pa_gap_mm <= 10.0):
            raise InputError(f"pa_gap_mm must lie in (0, 10] mm, got {self.pa_gap_mm}")
        if self.pa_contact_mm is not None and not (10.0 <= self.pa_contact_mm <= 45.0):
            raise InputError(f"pa_contact_mm must lie in [10, 45] mm, got {self.pa_contact_mm}")
        if self.branch_anatomy not in BRANCH_ANATOMIES:
            raise InputError(f"branch_anatomy must be one of {BRANCH_ANATOMIES}, got {self.branch_anatomy!r}")
        if not (0 <= self.calcifications <= 200):
            raise InputError(f"calcifications must lie in [0, 200], got {self.calcifications}")
        if self.dissection:
            self._check_dissection()

    def _check_dissection(self):
        if not (0.5 <= self.flap_thickness_mm <= 3.0):
            raise InputError(f"flap_thickness_mm must lie in [0.5, 3] mm, got {self.flap_thickness_mm}")
        if not (0.2 <= self.false_lumen_factor <= 0.95):
            raise InputError(f"false_lumen_factor must lie in [0.2, 0.95], got {self.false_lumen_factor}")
        if not (-720.0 <= self.dissection_twist_deg <= 720.0):
            raise InputError(f"dissection_twist_deg must lie in [-720, 720], got {self.dissection_twist_deg}")

    def parameters(self) -> dict[str, Any]:
        """The fields as plain Python values (part of :attr:`PhantomTruth.parameters`)."""
        return dict(
            centre_lps=tuple(np.asarray(self.centre_lps, dtype=np.float64).tolist()),
            radius_scale=float(self.radius_scale), geometry_jitter_mm=float(self.geometry_jitter_mm),
            pa_gap_mm=float(self.pa_gap_mm),
            pa_contact_mm=None if self.pa_contact_mm is None else float(self.pa_contact_mm),
            branch_anatomy=str(self.branch_anatomy), calcifications=int(self.calcifications),
            calcification_seed=self.calcification_seed, dissection=bool(self.dissection),
            flap_thickness_mm=float(self.flap_thickness_mm), false_lumen_factor=float(self.false_lumen_factor),
            dissection_extent_mm=tuple(float(v) for v in self.dissection_extent_mm),
            dissection_twist_deg=float(self.dissection_twist_deg),
        )


def _descending_end(anat: _Anatomy) -> float:
    """Arclength of the descending aorta at the diaphragm (the aorta's end if it stays above)."""
    a = anat.aorta
    below = np.flatnonzero((a.points[:, 2] <= anat.diaphragm_z) & (a.segment == 2))
    return float(a.arclength[below[0]]) if len(below) else a.length


def _add_pathology(anat: _Anatomy, iv: PhantomIntensities, anatomy: PhantomAnatomy, seed: int) -> None:
    """Place the calcified plaques and build the dissection on ``anat`` (in place); the
    plaques' stream is ``anatomy.calcification_seed``, or ``seed`` when that is None."""
    a = anat.aorta
    s_desc0 = anat.segment_ranges["descending"][0]
    s_dia = _descending_end(anat)
    n_calc = int(anatomy.calcifications)
    calc_seed = int(seed if anatomy.calcification_seed is None else anatomy.calcification_seed)
    if n_calc:
        rng = np.random.default_rng([calc_seed, 2])
        avoid = [*anat.branches.values(), *anat.pulmonary.values()]
        s_range = (anat.segment_ranges["arch"][0], s_dia)
        shapes = [anat.heart, anat.vertebrae, anat.posterior]
        anat.calcifications = _place_calcifications(a, avoid, shapes, s_range, n_calc, rng, iv.calcification)
    if anatomy.dissection:
        extent = anatomy.dissection_extent_mm
        e0, e1 = (float(v) for v in extent)
        s1, s2 = s_desc0 + e0, s_desc0 + e1
        if not (0.0 <= e0 and e1 - e0 >= 20.0 and s2 <= s_dia):
            raise InputError(
                f"dissection_extent_mm must be (a, b) with 0 <= a, b - a >= 20 and b <= {s_dia - s_desc0:.0f} "
                f"(the diaphragm), got {extent}"
            )
        anat.dissection = Dissection.build(
            a, (s1, s2), float(anatomy.flap_thickness_mm), float(anatomy.false_lumen_factor),
            float(anatomy.dissection_twist_deg),
        )


def _checked_acquisition(shape, spacing, noise) -> tuple[tuple[int, ...], np.ndarray]:
    """``(shape, spacing)`` as a tuple of ints and a float array, checked with the noise level."""
    shape = tuple(int(v) for v in shape)
    if len(shape) != 3 or min(shape) < 8:
        raise InputError(f"shape must be three sizes >= 8, got {shape}")
    if int(np.prod(shape)) > 64_000_000:
        raise InputError(f"shape {shape} is too large (> 64 M voxels)")
    sp = np.asarray(spacing, dtype=np.float64)
    if sp.shape != (3,) or not np.all(np.isfinite(sp)) or np.any(sp <= 0) or np.any(sp > 10):
        raise InputError(f"spacing must be three positive sizes <= 10 mm, got {spacing}")
    if not (0.0 <= noise <= 1.0):
        raise InputError(f"noise must lie in [0, 1], got {noise}")
    return shape, sp


def _evaluated_path(anat: _Anatomy, affine, shape, sp) -> tuple[float, float]:
    """Arclength range whose cross-section is clear of the heart and inside the grid, down to
    the diaphragm."""
    aorta = anat.aorta
    inv = np.linalg.inv(affine)
    cidx = aorta.points @ inv[:3, :3].T + inv[:3, 3]
    margin = aorta.radius[:, None] / sp[None, :] + 0.5
    inside = np.all((cidx >= margin) & (cidx <= np.asarray(shape) - 1 - margin), axis=1)
    clear = anat.heart.distance(aorta.points) >= aorta.radius
    ok = inside & clear & ~((aorta.points[:, 2] < anat.diaphragm_z) & (aorta.segment == 2))
    if not np.any(ok):
        raise InputError("the field of view misses the aorta; enlarge shape/spacing or move centre_lps")
    first = int(np.argmax(ok))
    run_end = first + (int(np.argmin(ok[first:])) if not np.all(ok[first:]) else len(ok) - first)
    return (float(aorta.arclength[first]), float(aorta.arclength[run_end - 1]))


def _tracking_seed(anat: _Anatomy, path, affine, directions):
    """Seed: 20 mm of arclength above the path's distal end (descending). On a grid whose
    slices are axial, moved along the centerline onto the nearest slice's plane, so that it
    is a voxel-exact point of one axial image. Returns ``(seed_lps, seed_index)``."""
    aorta = anat.aorta
    inv = np.linalg.inv(affine)
    s_seed = max(path[1] - 20.0, anat.segment_ranges["descending"][0])
    seed_lps = aorta.point_at(s_seed)
    if abs(directions[2, 0]) > 1 - 1e-9:
        k = np.round(seed_lps @ inv[0, :3] + inv[0, 3])
        z_k = float((affine[:3, :3] @ np.array([k, 0.0, 0.0]) + affine[:3, 3])[2])
        near = (np.abs(aorta.arclength - s_seed) < 10.0) & (aorta.segment == 2)
        zs, ss = aorta.points[near, 2], aorta.arclength[near]
        if zs.min() <= z_k <= zs.max():
            order = np.argsort(zs)
            seed_lps = aorta.point_at(float(np.interp(z_k, zs[order], ss[order])))
    return seed_lps, seed_lps @ inv[:3, :3].T + inv[:3, 3]


def _path_mask(aorta: TubeTruth, aorta_mask, affine, path) -> np.ndarray:
    """``aorta_mask`` restricted to voxels whose closest centerline arclength is on ``path``."""
    path_mask = np.zeros(aorta_mask.shape, bool)
    if np.any(aorta_mask):
        ii = np.argwhere(aorta_mask)
        pv = ii @ affine[:3, :3].T + affine[:3, 3]
        _, s_vox, _ = aorta.query(pv, refine_band=(np.inf, -np.inf))  # coarse s (+-1.5 mm)
        near_end = np.flatnonzero((np.abs(s_vox - path[0]) < 4.0) | (np.abs(s_vox - path[1]) < 4.0))
        s_vox[near_end] = aorta.query(pv[near_end])[1]
        path_mask[tuple(ii.T)] = (s_vox >= path[0]) & (s_vox <= path[1])
    return path_mask


def _grid_affine(shape, sp, directions, centre) -> np.ndarray:
    """The grid's affine: axes along ``directions`` scaled by the spacing, centred on ``centre``."""
    affine = np.eye(4)
    affine[:3, :3] = directions * sp
    affine[:3, 3] = centre - affine[:3, :3] @ ((np.asarray(shape) - 1) / 2.0)
    return affine


def _anatomy_truth(anat: _Anatomy) -> dict[str, Any]:
    """The :class:`PhantomTruth` fields that describe the anatomy alone."""
    return dict(
        aorta=anat.aorta,
        branches=anat.branches,
        pulmonary=anat.pulmonary,
        heart={"centre": anat.heart.centre, "semi_axes": anat.heart.semi, "rotation": anat.heart.rotation},
        segment_ranges=anat.segment_ranges,
        diaphragm_z=anat.diaphragm_z,
        pa_gap_mm=anat.pa_gap,
        pa_contact_range=anat.pa_contact_range,
        calcifications=anat.calcifications,
        dissection=anat.dissection,
    )


def make_phantom(
    shape: Sequence[int] = DEFAULT_SHAPE,
    spacing: Sequence[float] = DEFAULT_SPACING,
    orientation: str | Float[npt.ArrayLike, "3 3"] = "axial",
    modality: str = "MR",

    noise: float = 0.05,
    seed: int = 0,
    *,
    anatomy: PhantomAnatomy = PhantomAnatomy(),
) -> tuple[Volume, PhantomTruth]:
    """Render the synthetic thoracic phantom and its analytic truth.

    Args:
        shape: ``(n0, n1, n2)`` voxels in array axis order (axis 0 = slices). The default
            ``(120, 160, 160)`` at ``(2.0, 1.6, 1.6)`` mm covers 240 x 256 x 256 mm (fast:
            tests, demo); the scanner-like size is ``(96, 416, 512)`` at ``(2.5, 0.8, 0.8)``.
        spacing: mm per step along each array axis (anisotropic allowed).
        orientation: ``"axial"``, ``"coronal"``, ``"sagittal"``, ``"oblique"`` or a 3 x 3
            orthonormal matrix (see :func:`phantom_orientation`). The anatomy in LPS is the same
            whatever the orientation and spacing.
        modality: ``"MR"`` (CE-MRA: blood bright, bone dark, Rician noise) or ``"CT"`` (CTA in
            Hounsfield units: bone brighter than blood, Gaussian noise).
        noise: noise standard deviation as a fraction of the blood--soft-tissue contrast
            (0: noise free).
        seed: random seed (geometry jitter and noise use independent streams of it).
        anatomy: the grid's centre, the anatomy and the pathology (:class:`PhantomAnatomy`).

    Returns:
        ``(volume, truth)``: the image (float32, :class:`Volume` with the grid's affine) and
        its :class:`PhantomTruth`.

    Raises:
        InputError: bad shape/spacing/orientation/modality/parameters, or a field of view
            that misses the aorta's evaluated path.
    """
    shape, sp = _checked_acquisition(shape, spacing, noise)
    modality = str(modality).upper()
    iv = PhantomIntensities.for_modality(modality)
    directions = phantom_orientation(orientation)
    if not isinstance(anatomy, PhantomAnatomy):
        raise InputError(f"anatomy must be a PhantomAnatomy, got {type(anatomy).__name__}")
    centre = np.asarray(anatomy.centre_lps, dtype=np.float64)
    rng_geom = np.random.default_rng([int(seed), 0])
    rng_noise = np.random.default_rng([int(seed), 1])
    anat = _build_anatomy(anatomy, rng_geom)
    _add_pathology(anat, iv, anatomy, seed)

    affine = _grid_affine(shape, sp, directions, centre)
    noise_sigma = float(noise) * (iv.blood - iv.soft_tissue)
    img, afrac, labels = _render(anat, affine, shape, iv, modality, noise_sigma, rng_noise)
    path = _evaluated_path(anat, affine, shape, sp)
    seed_lps, seed_index = _tracking_seed(anat, path, affine, directions)

    vol = Volume(img, affine, modality=modality, manufacturer="aortaiga phantom",
                 series_description=f"aortaiga thoracic phantom {modality}",
                 meta={"source": "aortaiga.imaging.phantom"})
    aorta_mask = np.isin(labels, LUMEN_LABELS)  # true masks at voxel centres
    parameters = dict(
        shape=shape, spacing=tuple(sp.tolist()), orientation=orientation if isinstance(orientation, str) else "matrix",
        modality=modality, noise=float(noise), seed=int(seed), **anatomy.parameters(),
    )
    truth = PhantomTruth(
        **_anatomy_truth(anat),
        path_range=path,
        seed_lps=seed_lps,
        seed_index=seed_index,
        shape=shape,
        affine=affine,
        aorta_fraction=afrac,
        aorta_mask=aorta_mask,
        path_mask=_path_mask(anat.aorta, aorta_mask, affine, path),
        labels=labels,
        intensities=iv,
        noise_sigma=noise_sigma,
        modality=modality,
        parameters=parameters,
    )
    return vol, truth


def write_phantom_series(folder: str | os.PathLike, *, shuffle_names: bool = True, **kwargs) -> tuple[list[Path], PhantomTruth]:
    """Render a phantom (:func:`make_phantom`'s arguments, by keyword, ``anatomy`` included)
    and write it as a DICOM series with :func:`aortaiga.imaging.dicom_write.write_dicom_series`
    (one file per slice along array axis 0, shuffled file names by default).

    Returns:
        ``(paths, truth)``: the written files and the phantom's truth.
    """
    from .dicom_write import DicomWriteOptions, write_dicom_series

    volume, truth = make_phantom(**kwargs)
    options = DicomWriteOptions(
        series_description=volume.series_description,
        shuffle_names=shuffle_names,
        seed=truth.parameters["seed"],
        manufacturer=volume.manufacturer,
    )
    # orientation None: the phantom's own grid (axial, coronal, sagittal or oblique)
    paths = write_dicom_series(volume, folder, truth.modality, None, options=options)
    return [Path(p) for p in paths], truth
