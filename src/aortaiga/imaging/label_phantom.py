"""Label-driven CTA/MRA phantoms: a real aorta's label, deformed, drawn as a scan with truth.

A :class:`~aortaiga.imaging.label_model.LabelAnatomy` (a real patient's thoracic aorta with its
supra-aortic branches, and the left ventricle it opens into) is placed in a synthetic thorax and
rendered as a CT angiogram (Hounsfield units) or a contrast-enhanced MR angiogram, through a
random smooth deformation, so that tests see many shapes, not one:

* **Deformation** (:class:`Warp`): target LPS ``x`` -> label LPS ``X = c_l + A^-1 (x - c_t) +
  v(x)``: a rotation and anisotropic scaling ``A`` plus a smooth displacement ``v`` (a few
  random sinusoidal modes, wavelengths 120-250 mm, ``|grad v| <= 0.2`` so the map stays
  one-to-one). Every structure is defined in label space and drawn through the same map.
* **Anatomy around the aorta** (:class:`Scene`, label space, placed from the aorta's own
  landmarks): the body (elliptic cylinder) with subcutaneous fat and a chest wall; the lungs
  (the thorax above the diaphragm dome, minus the mediastinum); mediastinal fat around the
  aorta; the spine behind the descending aorta (vertebral bodies with a cortical shell, discs,
  posterior arches: in CT brighter than blood); the left ventricle (the label) in a myocardial
  shell; right ventricle and left atrium (blood); the **pulmonary trunk** pressed against the
  ascending aorta (wall-to-wall gap 0.3-1.5 mm: partial volume makes the lumina touch) with its
  left and right branches (the right one behind the ascending aorta); the liver below the
  diaphragm; optional **calcifications** in the aortic wall and a **dissection flap** in the
  descending aorta (a false lumen of lower contrast).
* **Image physics**: partial volume of the aorta, ventricle, pulmonary arteries, heart chambers
  and spine by the box point-spread model (:func:`~aortaiga.imaging.partial_volume.box_fraction`, the
  label-space distance mapped through the local Jacobian), the other tissues through a 1.5 mm
  grid; CT noise Gaussian (sigma 25-60 HU by default), MR noise Rician (SNR = blood / sigma,
  8-20) under a smooth coil-sensitivity (bias) field; any orientation (axial, coronal, oblique)
  and spacing, thick slices included.
* **Truth** (:class:`LabelTruth`): the label's smoothed 0.5 level (a mesh), its centerline,
  segments, branch ostia and evaluated path, mapped into the target frame; the structure at
  every voxel centre; signed distances and the leak test of a mask.

Intensity ranges (drawn per case; CT in HU, MR in arbitrary units with blood = 1000):

===================  ===============  ==============
tissue                CT               MR
===================  ===============  ==============
aortic blood          250 .. 500       1000
left ventricle        0.92-1.05 x      0.9-1.05 x
pulmonary blood       0.6-1.1 x        0.7-1.05 x
fat                   -120 .. -80      60 .. 350
soft tissue / wall    35 .. 60         150 .. 250
lung                  -880 .. -800     15 .. 50
liver                 70 .. 120        250 .. 400
myocardium            80 .. 140        180 .. 300
vertebral body        180 .. 350       120 .. 300
cortical bone         700 .. 1200      10 .. 60
calcification         600 .. 1500      50 .. 150
===================  ===============  ==============
"""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from ..errors import InputError
from .label_model import Field, LabelAnatomy, load_label_anatomy
from .phantom import LABELS, TubeTruth, _Annulus, _dense_curve, _Ellipsoid, _EllipticCylinder, _rot, _Vertebrae, box_fraction, phantom_orientation
from .volume import Volume, apply_affine

__all__ = ["LabelPhantomOptions", "LabelTruth", "Warp", "make_label_phantom", "write_label_phantom_series",
           "default_label_files", "RESOLUTIONS"]

#: Spacing presets (mm, array axis order: slice, row, column).
RESOLUTIONS: dict[str, tuple[float, float, float]] = {
    "fine": (1.0, 0.75, 0.75),
    "medium": (1.5, 1.5, 1.5),
    "thick": (2.5, 1.0, 1.0),
}

_MAX_VOXELS = 110_000_000


def default_label_files() -> tuple[Path, Path] | None:
    """``(aorta, left_ventricle)`` label files of the real patient shape the project tests with
    (``$AORTAIGA_LABEL_DIR`` or ``../shared/data/saitta-aorta-label`` beside the checkout), or
    None where they are absent."""
    env = os.environ.get("AORTAIGA_LABEL_DIR")
    here = Path(__file__).resolve()
    candidates = [Path(env)] if env else []
    candidates += [p / "shared" / "data" / "saitta-aorta-label" for p in here.parents]
    for folder in candidates:
        a, v = folder / "aorta.nii.gz", folder / "left_ventricle.nii.gz"
        if a.is_file() and v.is_file():
            return a, v
    return None


@dataclasses.dataclass(frozen=True)
class LabelPhantomOptions:
    """How to draw one case (see module docstring).

    Attributes:
        modality: ``"CT"`` or ``"MR"``.
        spacing: mm per step along the array axes (slice, row, column).
        orientation: ``"axial"``, ``"coronal"``, ``"sagittal"``, ``"oblique"`` or a 3 x 3 matrix
            (:func:`~aortaiga.imaging.phantom.phantom_orientation`).
        shape: voxels per axis, or None: the field of view (body in-plane, the label's height;
            a coronal slab covers the aorta's depth) divided by the spacing.
        noise: CT: the noise sigma in HU; MR: the SNR (blood / sigma); None: drawn (25-60 HU,
            SNR 8-20).
        deform: draw a random rotation (<= 10 degrees), scaling (0.88-1.12, +-4 % per axis) and
            smooth displacement (<= ``deformation_mm``); False: the label as it is.
        deformation_mm: amplitude of the smooth displacement.
        pa_gap_mm: wall-to-wall gap of the pulmonary trunk to the ascending aorta (None: drawn
            in 0.3-1.5 mm).
        calcifications: number of wall calcifications (None: 0-10 in CT, 0-4 in MR).
        dissection: draw a dissection flap in the descending aorta.
        seed: random seed of everything drawn.
    """

    modality: str = "CT"
    spacing: tuple[float, float, float] = (1.0, 0.84375, 0.84375)
    orientation: Any = "axial"
    shape: tuple[int, int, int] | None = None
    noise: float | None = None
    deform: bool = True
    deformation_mm: float = 4.0
    pa_gap_mm: float | None = None
    calcifications: int | None = None
    dissection: bool = False
    seed: int = 0


# =============================================================================================
# the deformation
# =============================================================================================
@dataclasses.dataclass(frozen=True, eq=False)
class Warp:
    """Target LPS -> label LPS: ``X = c_l + A_inv (x - c_t) + sum_m a_m sin(k_m . (x - c_t) + p_m)``
    (mm). ``A_inv`` (3, 3), modes ``a`` (m, 3) mm, ``k`` (m, 3) rad/mm, ``p`` (m,)."""

    c_t: np.ndarray
    c_l: np.ndarray
    A_inv: np.ndarray
    a: np.ndarray
    k: np.ndarray
    p: np.ndarray

    def _affine(self) -> np.ndarray:
        M = np.eye(4)
        M[:3, :3] = self.A_inv
        M[:3, 3] = self.c_l - self.A_inv @ self.c_t
        return M

    def _phases(self, x: np.ndarray) -> np.ndarray:
        """``k_m . (x - c_t) + p_m``, ``(N, m)``, by broadcasting (no tall BLAS product)."""
        y = x - self.c_t
        return y[:, :1] * self.k[:, 0] + y[:, 1:2] * self.k[:, 1] + y[:, 2:3] * self.k[:, 2] + self.p

    def __call__(self, x) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64).reshape(-1, 3)
        X = apply_affine(self._affine(), x)
        if len(self.a):
            s = np.sin(self._phases(x))
            for m in range(len(self.a)):
                X += s[:, m : m + 1] * self.a[m]
        return X

    def jacobian(self, x) -> np.ndarray:
        """``dX/dx`` at ``(N, 3)`` points, ``(N, 3, 3)``."""
        x = np.asarray(x, dtype=np.float64).reshape(-1, 3)
        J = np.broadcast_to(self.A_inv, (len(x), 3, 3)).copy()
        if len(self.a):
            c = np.cos(self._phases(x))  # (N, m)
            J += np.einsum("nm,mi,mj->nij", c, self.a, self.k)
        return J

    def inverse(self, X, iterations: int = 40) -> np.ndarray:
        """Target points of label points ``(N, 3)`` (fixed point; ``|grad v| <= 0.2`` makes it
        a contraction)."""
        Xa = np.asarray(X, dtype=np.float64).reshape(-1, 3)
        A = np.linalg.inv(self.A_inv)
        M = np.eye(4)
        M[:3, :3] = A
        M[:3, 3] = self.c_t - A @ self.c_l
        x = apply_affine(M, Xa)
        if not len(self.a):
            return x
        for _ in range(iterations):
            v = np.sin(self._phases(x)) @ self.a
            x = apply_affine(M, Xa - v)
        return x

    @property
    def scale(self) -> float:
        """Mean length scale target / label."""
        return float(abs(np.linalg.det(np.linalg.inv(self.A_inv))) ** (1 / 3))


def _random_rotation(rng, max_deg: float) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    ang = math.radians(rng.uniform(-max_deg, max_deg))
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(ang) * K + (1 - math.cos(ang)) * K @ K


def _make_warp(rng, anat: LabelAnatomy, opts: LabelPhantomOptions) -> Warp:
    c_l = 0.5 * (anat.centerline.min(axis=0) + anat.centerline.max(axis=0))
    if not opts.deform:
        return Warp(c_l.copy(), c_l, np.eye(3), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0))
    R = _random_rotation(rng, 10.0)
    s = rng.uniform(0.88, 1.12) * rng.uniform(0.96, 1.04, size=3)
    A = R @ np.diag(s)
    m = 3
    lam = rng.uniform(120.0, 250.0, size=m)
    dirs = rng.normal(size=(m, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    k = dirs * (2 * np.pi / lam)[:, None]
    amp = rng.normal(size=(m, 3))
    amp /= np.linalg.norm(amp, axis=1, keepdims=True)
    mag = rng.uniform(0.4, 1.0, size=m) * float(opts.deformation_mm)
    # |grad v| <= sum |a_m| |k_m| <= 0.2 keeps the map one-to-one and the inverse a contraction
    total = float(np.sum(mag * np.linalg.norm(k, axis=1)))
    if total > 0.2:
        mag *= 0.2 / total
    return Warp(c_l.copy(), c_l, np.linalg.inv(A), amp * mag[:, None], k, rng.uniform(0, 2 * np.pi, size=m))


# =============================================================================================
# the anatomy around the aorta (label space)
# =============================================================================================
@dataclasses.dataclass(frozen=True, eq=False)
class Scene:
    """Everything drawn around the aorta, in label LPS mm (see module docstring)."""

    body: _EllipticCylinder
    fat_mm: float
    chest_wall_mm: float
    diaphragm: tuple  # (z_hiatus, height, x0, y0, a, b): z_d(x, y) = z_h + h max(0, 1 - q)
    lung_top_z: float
    midline: tuple  # (x_mid, half_width, y_max)
    spine: _EllipticCylinder
    vertebrae: _Vertebrae
    posterior: _Annulus
    cortex_mm: float
    rv: _Ellipsoid
    la: _Ellipsoid
    pulmonary: dict
    pa_gap_mm: float
    myocardium_mm: float
    fat_around_aorta_mm: float
    wall_mm: float
    calcifications: np.ndarray  # (K, 4): centre xyz, radius
    dissection: dict | None
    values: dict

    def diaphragm_z(self, xy) -> np.ndarray:
        z_h, h, x0, y0, a, b = self.diaphragm
        q = ((xy[..., 0] - x0) / a) ** 2 + ((xy[..., 1] - y0) / b) ** 2
        return z_h + h * np.maximum(0.0, 1.0 - q)


def _values(rng, modality: str) -> dict:
    u = rng.uniform
    if modality == "CT":
        blood = u(250, 500)
        v = dict(air=-1000.0, fat=u(-120, -80), soft=u(35, 60), lung=u(-880, -800), liver=u(70, 120),
                 myocardium=u(80, 140), blood=blood, ventricle=blood * u(0.92, 1.05), pulmonary=blood * u(0.6, 1.1),
                 la=blood * u(0.9, 1.02), vertebral_body=u(180, 350), cortex=u(700, 1200), posterior=u(400, 800),
                 disc=u(70, 100), calcification=u(600, 1500))
    elif modality == "MR":
        v = dict(air=0.0, fat=u(60, 350), soft=u(150, 250), lung=u(15, 50), liver=u(250, 400), myocardium=u(180, 300),
                 blood=1000.0, ventricle=1000.0 * u(0.9, 1.05), pulmonary=1000.0 * u(0.7, 1.05),
                 la=1000.0 * u(0.85, 1.02), vertebral_body=u(120, 300), cortex=u(10, 60), posterior=u(80, 200),
                 disc=u(180, 300), calcification=u(50, 150))
    else:
        raise InputError(f"modality must be 'CT' or 'MR', got {modality!r}")
    v["rv"] = v["pulmonary"] * u(0.95, 1.05)
    v["false_lumen"] = v["blood"] * u(0.4, 0.8)
    return v


def _aorta_distance(anat: LabelAnatomy, X: np.ndarray) -> np.ndarray:
    """Signed distance (mm) to the label's wall: the fine inverse-Gaussian estimate near the
    wall, the coarse 2 mm distance map farther out."""
    coarse = anat.d_label(X)
    near = np.abs(coarse) < 3.0
    out = coarse.copy()
    if np.any(near):
        out[near] = anat.signed_distance_near_wall(X[near])
    return out


def _ellipsoid_gap(ell: _Ellipsoid, dist_fn, n: int = 400, rng=None) -> float:
    """Smallest value of ``dist_fn`` over points of the ellipsoid's surface."""
    g = np.random.default_rng(0) if rng is None else rng
    d = g.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    pts = ell.centre + (d * ell.semi) @ ell.rotation.T
    return float(np.min(dist_fn(pts)))


def _clear_ellipsoid(ell: _Ellipsoid, dist_fn, gap: float) -> _Ellipsoid:
    """Shrink an ellipsoid (about its centre) until its surface is ``gap`` mm clear of the
    aorta (``dist_fn``: signed distance to it)."""
    for _ in range(40):
        if _ellipsoid_gap(ell, dist_fn) >= gap:
            return ell
        ell = dataclasses.replace(ell, semi=ell.semi * 0.93)
    raise InputError("could not place a heart chamber clear of the aorta; the label's root is unusual")


def _tube_gaps(tube: TubeTruth, dist_fn) -> np.ndarray:
    return dist_fn(tube.points) - tube.radius


def _place_tube(name, control, radius, dist_fn, target_gap, contact_rows=(), iterations=40) -> TubeTruth:
    """A tube through ``control`` whose wall keeps ``target_gap`` mm from the aorta; the control
    points in ``contact_rows`` are also pulled in until the wall is at that gap (contact)."""
    ctrl = np.array(control, dtype=np.float64)
    for _ in range(iterations):
        tube = _tube_from(name, ctrl, radius)
        g = _tube_gaps(tube, dist_fn)
        moved = False
        tree = cKDTree(tube.points)
        for i in range(1, len(ctrl)):
            _, j = tree.query(ctrl[i])
            lo, hi = max(0, j - 60), min(len(g), j + 61)
            k = lo + int(np.argmin(g[lo:hi]))
            gk = g[k]
            want = gk < target_gap - 0.05 or (i in contact_rows and gk > target_gap + 0.05)
            if want:
                p = tube.points[k]
                grad = np.array([(dist_fn((p + h)[None]) - dist_fn((p - h)[None]))[0] for h in np.eye(3) * 0.5])
                nrm = grad / max(np.linalg.norm(grad), 1e-9)
                ctrl[i] += (target_gap - gk) * nrm * 0.8
                moved = True
        if not moved:
            break
    tube = _tube_from(name, ctrl, radius)
    if np.min(_tube_gaps(tube, dist_fn)) < 0.5 * target_gap - 0.1:
        raise InputError(f"could not place the {name.replace('_', ' ')} clear of the aorta")
    return tube


def _tube_from(name, ctrl, radius) -> TubeTruth:
    pts, arc, tan = _dense_curve(ctrl)
    r = np.interp(arc, [0.0, arc[-1]], radius) if np.ndim(radius) else np.full(len(arc), float(radius))
    return TubeTruth(name, pts, arc, r, tan, np.full(len(arc), -1, np.int8))


def _pulmonary(rng, anat: LabelAnatomy, dist_fn, gap: float) -> dict:
    """Pulmonary trunk along the left-anterior side of the ascending aorta (in contact over
    2-4 cm), bifurcating under the arch; the right branch passes behind the ascending aorta."""
    c, s, r, t = anat.centerline, anat.arclength, anat.radius, anat.tangent
    at = lambda v: np.clip(np.searchsorted(s, v), 0, len(s) - 1)  # noqa: E731
    s_bct = anat.segment_ranges["ascending"][1]
    r_pt = rng.uniform(11.0, 14.0)
    r_br = rng.uniform(8.5, 10.5)

    def side(i, d):
        d = np.asarray(d, float) - np.dot(d, t[i]) * t[i]
        return d / np.linalg.norm(d)

    i0, i1, i2 = at(12.0), at(0.35 * s_bct), at(0.6 * s_bct)
    al = (0.5, -0.85, 0.0)
    q0 = c[i0] + side(i0, al) * (r[i0] + r_pt + 6.0) - 15.0 * t[i0]
    q1 = c[i1] + side(i1, al) * (r[i1] + r_pt + gap)
    q2 = c[i2] + side(i2, (0.8, -0.4, 0.0)) * (r[i2] + r_pt + gap)
    # bifurcation under the arch: between the ascending and the descending limbs
    z_apex = float(c[:, 2].max())
    desc = np.flatnonzero(s > anat.segment_ranges["arch"][1])
    z_b = z_apex - rng.uniform(45.0, 60.0)
    i_a = int(np.argmin(np.abs(c[: at(s_bct), 2] - z_b)))
    i_d = desc[int(np.argmin(np.abs(c[desc, 2] - z_b)))]
    B = 0.55 * c[i_a] + 0.45 * c[i_d] + np.array([0.0, -8.0, 0.0])
    trunk = _place_tube("pulmonary_trunk", [q0, q1, q2, B], r_pt, dist_fn, gap, contact_rows=(1,))
    B = trunk.points[-1]
    lpa_ctrl = [B, B + [25.0, 12.0, -2.0], B + [45.0, 22.0, -8.0], B + [70.0, 28.0, -18.0]]
    lpa = _place_tube("left_pulmonary", lpa_ctrl, (r_br, 0.8 * r_br), dist_fn, max(gap, 1.5))
    back = c[i_a] + np.array([0.0, 1.0, 0.0]) * (r[i_a] + r_br + max(gap, 1.0))
    rpa_ctrl = [B, 0.5 * (B + back) + [0.0, 6.0, 0.0], back + [-20.0, 2.0, -4.0], back + [-55.0, 4.0, -14.0]]
    rpa = _place_tube("right_pulmonary", rpa_ctrl, (r_br, 0.8 * r_br), dist_fn, max(gap, 1.0))
    return {t.name: t for t in (trunk, lpa, rpa)}


def _spine(rng, anat: LabelAnatomy, dist_fn):
    s, c, r = anat.arclength, anat.centerline, anat.radius
    desc = s > anat.segment_ranges["arch"][1] + 20.0
    xd, yd = np.median(c[desc, 0]), np.median(c[desc, 1])
    rd = float(np.median(r[desc]))
    semi = np.array([rng.uniform(18.0, 23.0), rng.uniform(15.0, 19.0)])
    gap = rng.uniform(1.5, 5.0) + 2.0  # + the aortic wall
    centre = np.array([xd - rd - 0.3 * semi[0], yd + 0.5 * rd + semi[1]])
    zz = np.arange(c[:, 2].min(), c[:, 2].max(), 4.0)
    ang = np.linspace(0, 2 * np.pi, 72, endpoint=False)
    for _ in range(30):
        ring = centre + semi * np.stack([np.cos(ang), np.sin(ang)], -1)
        pts = np.concatenate([np.column_stack([ring, np.full(len(ang), z)]) for z in zz])
        deficit = gap - float(np.min(dist_fn(pts)))
        if deficit <= 0:
            break
        centre = centre + np.array([-0.3, 1.0]) * (deficit + 0.2)
    col = _EllipticCylinder(centre, semi)
    pitch = rng.uniform(26.0, 30.0)
    verts = _Vertebrae(col, z0=float(rng.uniform(0, pitch)), pitch=pitch, height=pitch - rng.uniform(4.0, 7.0))
    canal = centre + np.array([0.0, semi[1] + 8.0])
    post = _Annulus(_EllipticCylinder(canal, np.array([15.0, 14.0])), _EllipticCylinder(canal, np.array([8.0, 7.0])))
    return col, verts, post


def _calcifications(rng, anat: LabelAnatomy, n: int) -> np.ndarray:
    if n <= 0:
        return np.zeros((0, 4))
    v = anat.mesh_vertices[~anat.vertex_branch]
    s = anat.closest_s(v)
    ok = np.flatnonzero(s > anat.segment_ranges["ascending"][1] * 0.5)
    pick = v[rng.choice(ok, size=n, replace=False)]
    radius = rng.uniform(0.8, 2.0, size=n)
    # outward normal from the smoothed label's gradient: centred one radius outside the wall
    g = anat.phi.gradient(pick)
    nrm = -g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-9)
    centres = pick + nrm * (radius + 0.3)[:, None]
    return np.column_stack([centres, radius])


def _dissection(rng, anat: LabelAnatomy) -> dict:
    s0 = anat.segment_ranges["arch"][1] + rng.uniform(10.0, 25.0)
    s1 = min(anat.arclength[-1] - 5.0, s0 + rng.uniform(120.0, 220.0))
    return dict(s0=float(s0), s1=float(s1), offset=float(rng.uniform(0.1, 0.35)), twist=float(rng.uniform(-0.01, 0.01)),
                angle=float(rng.uniform(0, 2 * np.pi)), thickness=float(rng.uniform(1.0, 2.0)))


def build_scene(rng, anat: LabelAnatomy, opts: LabelPhantomOptions) -> Scene:
    """Draw the anatomy around the aorta (label space) -- see :class:`Scene`."""
    values = _values(rng, opts.modality.upper())
    dist = lambda X: _aorta_distance(anat, np.asarray(X, float).reshape(-1, 3))  # noqa: E731
    gap = float(opts.pa_gap_mm) if opts.pa_gap_mm is not None else float(rng.uniform(0.3, 1.5))
    pulmonary = _pulmonary(rng, anat, dist, gap)
    col, verts, post = _spine(rng, anat, dist)
    c, r, s = anat.centerline, anat.radius, anat.arclength
    root = c[np.searchsorted(s, 15.0)]
    t0 = anat.tangent[0]
    # heart chambers, each kept clear of the aorta
    trunk0 = pulmonary["pulmonary_trunk"].points[0]
    rv = _Ellipsoid(trunk0 - 20.0 * t0 + np.array([-10.0, -5.0, 0.0]), np.array([32.0, 22.0, 30.0]), _rot("z", rng.uniform(-20, 20)))
    rv = _clear_ellipsoid(rv, dist, 1.0)
    la = _Ellipsoid(root + np.array([10.0, r[0] + 28.0, 5.0]), np.array([30.0, 18.0, 22.0]), _rot("z", rng.uniform(-15, 15)))
    la = _clear_ellipsoid(la, dist, 1.5)
    # body: around the spine, from behind it to in front of the ascending aorta
    y_post = col.centre_xy[1] + col.semi_xy[1] + rng.uniform(60.0, 90.0)
    y_ant = float(anat.mesh_vertices[:, 1].min()) - rng.uniform(30.0, 50.0)
    x_c = float(col.centre_xy[0])
    half_x = max(rng.uniform(150.0, 180.0), float(np.abs(anat.mesh_vertices[:, 0] - x_c).max()) + 20.0)
    body = _EllipticCylinder(np.array([x_c, 0.5 * (y_post + y_ant)]), np.array([half_x, 0.5 * (y_post - y_ant)]))
    lv_low = float(anat.mesh_vertices[:, 2].min()) if anat.d_ventricle is None else _ventricle_bottom(anat)
    z_h = lv_low - rng.uniform(40.0, 70.0)
    h = lv_low - z_h + rng.uniform(-5.0, 5.0)
    diaphragm = (z_h, h, x_c - 30.0, col.centre_xy[1] - 80.0, 160.0, 120.0)
    n_calc = opts.calcifications
    if n_calc is None:
        n_calc = int(rng.integers(0, 11 if opts.modality.upper() == "CT" else 5))
    return Scene(
        body=body, fat_mm=float(rng.uniform(6.0, 25.0)), chest_wall_mm=float(rng.uniform(18.0, 32.0)),
        diaphragm=diaphragm, lung_top_z=float(c[:, 2].max() + rng.uniform(25.0, 45.0)),
        midline=(x_c, float(rng.uniform(15.0, 22.0)), float(col.centre_xy[1])),
        spine=col, vertebrae=verts, posterior=post, cortex_mm=float(rng.uniform(1.0, 2.0)),
        rv=rv, la=la, pulmonary=pulmonary, pa_gap_mm=gap, myocardium_mm=float(rng.uniform(8.0, 12.0)),
        fat_around_aorta_mm=float(rng.uniform(3.0, 8.0)), wall_mm=2.0,
        calcifications=_calcifications(rng, anat, n_calc), dissection=_dissection(rng, anat) if opts.dissection else None,
        values=values,
    )


def _ventricle_bottom(anat: LabelAnatomy) -> float:
    f = anat.phi_ventricle
    idx = np.argwhere(f.values >= 0.5)
    z = idx @ f.affine[:3, :3].T[:, 2] + f.affine[2, 3]
    return float(z.min())


# =============================================================================================
# the grid
# =============================================================================================
def _fov_box(anat: LabelAnatomy, scene: Scene, orientation) -> tuple[np.ndarray, np.ndarray]:
    """Label-space box the scan covers: the body in-plane and the label's height; for a
    coronal slab only the aorta's depth (+-15 mm)."""
    b = scene.body
    lo = np.array([*(b.centre_xy - b.semi_xy - 5.0), anat.bounds[0][2] + 1.0])
    hi = np.array([*(b.centre_xy + b.semi_xy + 5.0), anat.bounds[1][2] - 1.0])
    lo = np.maximum(lo, anat.bounds[0])
    hi = np.minimum(hi, anat.bounds[1])
    if isinstance(orientation, str) and orientation.lower() == "coronal":
        v = anat.mesh_vertices[:, 1]
        lo[1], hi[1] = max(lo[1], v.min() - 15.0), min(hi[1], v.max() + 15.0)
    return lo, hi


def _target_grid(anat, scene, warp: Warp, opts: LabelPhantomOptions) -> tuple[np.ndarray, tuple[int, int, int]]:
    D = phantom_orientation(opts.orientation)
    sp = np.asarray(opts.spacing, dtype=np.float64)
    if sp.shape != (3,) or not np.all(np.isfinite(sp)) or np.any(sp <= 0.2) or np.any(sp > 6.0):
        raise InputError(f"spacing must be three sizes in (0.2, 6] mm, got {opts.spacing}")
    lo, hi = _fov_box(anat, scene, opts.orientation)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    ct = warp.inverse(corners)
    proj = ct @ D  # coordinates along the array axes
    centre_t = warp.inverse(0.5 * (lo + hi)[None])[0]
    if opts.shape is None:
        shape = tuple(int(v) for v in np.floor((proj.max(axis=0) - proj.min(axis=0)) / sp) + 1)
    else:
        shape = tuple(int(v) for v in opts.shape)
    if len(shape) != 3 or min(shape) < 8 or int(np.prod(shape)) > _MAX_VOXELS:
        raise InputError(f"the grid {shape} must have >= 8 voxels per axis and <= {_MAX_VOXELS} in all")
    affine = np.eye(4)
    affine[:3, :3] = D * sp
    affine[:3, 3] = centre_t - affine[:3, :3] @ ((np.asarray(shape) - 1) / 2.0)
    return affine, shape


# =============================================================================================
# the background (label space, 1.5 mm grid)
# =============================================================================================
_BG_MM = 1.5


def _ramp(d: np.ndarray) -> np.ndarray:
    """Partial-volume fraction of a soft background edge (1.5 mm wide)."""
    return np.clip(0.5 - d / _BG_MM, 0.0, 1.0)


def _tube_distance(tubes, P: np.ndarray, reach: float = 30.0) -> np.ndarray:
    out = np.full(len(P), np.inf)
    for t in tubes:
        lo, hi = t.bbox(reach)
        sel = np.flatnonzero(np.all((P >= lo) & (P <= hi), axis=1))
        if len(sel):
            out[sel] = np.minimum(out[sel], t.query(P[sel], upper=reach)[0])
    return out


def _background_chunk(P: np.ndarray, anat: LabelAnatomy, sc: Scene) -> tuple[np.ndarray, np.ndarray]:
    v = sc.values
    z = P[:, 2]
    d_body = sc.body.distance(P)
    zd = sc.diaphragm_z(P[:, :2])
    I = np.full(len(P), v["air"])
    lab = np.zeros(len(P), np.uint8)

    def paint(d, value, code=None):
        nonlocal I
        f = _ramp(d)
        I = I * (1 - f) + value * f
        if code is not None:
            lab[d < 0] = code

    paint(d_body, v["soft"], LABELS["body"])
    paint(np.maximum(d_body, -(d_body + sc.fat_mm)), v["fat"])
    d_thorax = np.maximum.reduce([d_body + sc.chest_wall_mm, zd - z, z - sc.lung_top_z])
    x_mid, half_w, y_max = sc.midline
    d_vent = anat.d_ventricle(P)
    d_med = np.minimum.reduce([
        anat.d_label(P) - sc.fat_around_aorta_mm,
        d_vent - (sc.myocardium_mm + 5.0),
        np.maximum(np.abs(P[:, 0] - x_mid) - half_w, P[:, 1] - y_max),
        sc.spine.distance(P) - 5.0,
        sc.rv.distance(P) - 4.0,
        sc.la.distance(P) - 4.0,
        _tube_distance(sc.pulmonary.values(), P) - 4.0,
    ])
    paint(np.maximum(d_thorax, -d_med), v["lung"], LABELS["lung"])
    d_abdomen = np.maximum(d_body + 0.6 * sc.chest_wall_mm, z - zd)
    paint(np.maximum(d_abdomen, P[:, 0] - (sc.body.centre_xy[0] + 30.0)), v["liver"])
    paint(np.maximum(d_vent - sc.myocardium_mm, -d_vent), v["myocardium"], LABELS["myocardium"])
    return I.astype(np.float32), lab


def _background(anat: LabelAnatomy, sc: Scene, lo: np.ndarray, hi: np.ndarray) -> tuple[Field, Field]:
    n = np.ceil((hi - lo) / _BG_MM).astype(int) + 1
    aff = np.eye(4)
    aff[:3, :3] *= _BG_MM
    aff[:3, 3] = lo
    I = np.empty(tuple(n), np.float32)
    L = np.empty(tuple(n), np.uint8)
    jj, kk = np.meshgrid(np.arange(n[1]), np.arange(n[2]), indexing="ij")
    for i in range(n[0]):
        idx = np.column_stack([np.full(jj.size, i), jj.ravel(), kk.ravel()]).astype(np.float64)
        P = idx * _BG_MM + lo
        a, b = _background_chunk(P, anat, sc)
        I[i], L[i] = a.reshape(n[1], n[2]), b.reshape(n[1], n[2])
    return Field(I, aff, float(sc.values["air"])), Field(L, aff, 0.0)


# =============================================================================================
# rendering (target grid, slab by slab)
# =============================================================================================
@dataclasses.dataclass
class _Slab:
    """Voxel centres of one slab in target and label space, and its values and labels."""

    x: np.ndarray
    X: np.ndarray
    I: np.ndarray
    lab: np.ndarray
    warp: Warp
    edges: np.ndarray

    def fraction(self, rows, d_label, n_label, offset: float = 0.0) -> np.ndarray:
        """Box-model fraction of ``{d_label < offset}`` at ``rows``: the label-space distance
        and normal mapped through the local Jacobian of the warp."""
        J = self.warp.jacobian(self.x[rows])
        g = np.einsum("nij,ni->nj", J, n_label)
        gn = np.maximum(np.linalg.norm(g, axis=1), 1e-12)
        return box_fraction((d_label - offset) / gn, g / gn[:, None], self.edges)

    def paint(self, rows, f, value) -> None:
        self.I[rows] = self.I[rows] * (1.0 - f) + value * f


def _paint_shape(sl: _Slab, obj, value, code, band, offset: float = 0.0, rows=None) -> np.ndarray:
    """Paint an analytic label-space shape (``distance``/``normal``); returns its distance at
    the rows evaluated (``inf`` elsewhere)."""
    lo, hi = obj.bbox()
    lo, hi = np.asarray(lo) - band - abs(offset), np.asarray(hi) + band + abs(offset)
    cand = np.flatnonzero(np.all((sl.X >= lo) & (sl.X <= hi), axis=1)) if rows is None else rows
    d_all = np.full(len(sl.X), np.inf)
    if len(cand) == 0:
        return d_all
    d = obj.distance(sl.X[cand]) - offset
    d_all[cand] = d + offset
    inside, near = cand[d < -band], cand[np.abs(d) <= band]
    sl.I[inside] = value
    if len(near):
        f = sl.fraction(near, d[np.abs(d) <= band], obj.normal(sl.X[near]))
        sl.paint(near, f, value)
    if code is not None:
        sl.lab[cand[d < 0]] = code
    return d_all


def _paint_tubes(sl: _Slab, tubes, v, wall, band) -> None:
    for t in tubes:
        lo, hi = t.bbox(wall + band)
        cand = np.flatnonzero(np.all((sl.X >= lo) & (sl.X <= hi), axis=1))
        if len(cand) == 0:
            continue
        d, s, foot = t.query(sl.X[cand], upper=float(t.radius.max()) + wall + band + 1.0)
        ok = np.isfinite(d)
        cand, d, foot = cand[ok], d[ok], foot[ok]
        nrm = sl.X[cand] - foot
        nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
        for off, value, code in ((wall, v["soft"], LABELS["vessel_wall"]), (0.0, v["pulmonary"], LABELS["pulmonary_artery"])):
            dd = d - off
            sl.I[cand[dd < -band]] = value
            near = np.abs(dd) <= band
            if np.any(near):
                sl.paint(cand[near], sl.fraction(cand[near], dd[near], nrm[near]), value)
            sl.lab[cand[dd < 0]] = code


def _phi_layer(sl: _Slab, field: Field, sigma: float):
    """Rows where a smoothed label is neither ~0 nor ~1, with its inverse-Gaussian distance and
    outward normal there, and the rows wholly inside."""
    from scipy.special import ndtri

    lo, hi = field.bounds
    cand = np.flatnonzero(np.all((sl.X >= lo) & (sl.X <= hi), axis=1))
    phi = field(sl.X[cand]) if len(cand) else np.zeros(0)
    near = (phi > 3e-5) & (phi < 1 - 3e-5)
    rows = cand[near]
    d = -sigma * ndtri(phi[near])
    g = field.gradient(sl.X[rows]) if len(rows) else np.zeros((0, 3))
    n = -g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-12)
    return rows, d, n, cand[phi >= 1 - 3e-5], cand, phi


def _paint_aorta(sl: _Slab, anat: LabelAnatomy, sc: Scene, band: float) -> None:
    v = sc.values
    rows, d, n, deep, cand, phi = _phi_layer(sl, anat.phi, anat.sigma_mm)
    # the wall: soft tissue out to wall_mm beyond the lumen
    f_wall = sl.fraction(rows, d, n, offset=sc.wall_mm) if len(rows) else np.zeros(0)
    sl.paint(rows, f_wall, v["soft"])
    sl.lab[rows[d < sc.wall_mm]] = LABELS["vessel_wall"]
    f = sl.fraction(rows, d, n) if len(rows) else np.zeros(0)
    blood = np.full(len(rows), v["blood"])
    blood_deep = np.full(len(deep), v["blood"])
    if sc.dissection is not None:
        blood = _dissection_blood(sl, anat, sc, rows, blood)
        blood_deep = _dissection_blood(sl, anat, sc, deep, blood_deep)
    sl.I[deep] = blood_deep
    sl.paint(rows, f, blood)
    inside = cand[phi >= 0.5]
    if len(inside):
        branch = anat.proper.excess(sl.X[inside], open_end=True) > 1.5  # (see ProperTube.excess)
        sl.lab[inside] = np.where(branch, LABELS["branch"], LABELS["aorta"])
    # the ventricle (blood of its own brightness; the aortic root opens into it: no wall)
    rows, d, n, deep, cand, phi = _phi_layer(sl, anat.phi_ventricle, anat.sigma_mm)
    sl.I[deep] = v["ventricle"]
    if len(rows):
        sl.paint(rows, sl.fraction(rows, d, n), v["ventricle"])
    sl.lab[cand[phi >= 0.5]] = LABELS["heart_blood"]


def _flap_coordinate(anat: LabelAnatomy, diss: dict, X: np.ndarray):
    """Signed distance (mm) of lumen points to the flap sheet (> 0: false lumen side) and the
    flap's strength in [0, 1] (tapered over 5 mm at its ends)."""
    s = anat.closest_s(X)
    i = np.clip(np.searchsorted(anat.arclength, s), 0, len(anat.arclength) - 1)
    c, t, r = anat.centerline[i], anat.tangent[i], anat.radius[i]
    a = np.array([1.0, 0.0, 0.0])
    u = np.cross(t, a)
    u /= np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-12)
    w = np.cross(t, u)
    ang = diss["angle"] + diss["twist"] * (s - diss["s0"])
    m = np.cos(ang)[:, None] * u + np.sin(ang)[:, None] * w
    h = np.einsum("ij,ij->i", X - c, m) - diss["offset"] * r
    strength = np.clip(np.minimum(s - diss["s0"], diss["s1"] - s) / 5.0, 0.0, 1.0)
    return h, strength


def _dissection_blood(sl: _Slab, anat, sc: Scene, rows, blood) -> np.ndarray:
    """Blood values with the flap (soft tissue, ``thickness`` mm) and the darker false lumen."""
    diss = sc.dissection
    if len(rows) == 0:
        return blood
    h, strength = _flap_coordinate(anat, diss, sl.X[rows])
    th = diss["thickness"]
    # fractions along the flap normal with the voxel's extent (a 1D box of the mean voxel size)
    wv = float(np.mean(np.linalg.norm(sl.edges, axis=0)))
    f_false = np.clip(0.5 + (h - 0.5 * th) / wv, 0.0, 1.0)
    f_flap = np.clip(0.5 + (0.5 * th - np.abs(h)) / wv, 0.0, 1.0) * strength
    v = sc.values
    out = blood * (1 - f_false * strength) + v["false_lumen"] * f_false * strength
    return out * (1 - f_flap) + v["soft"] * f_flap


@dataclasses.dataclass(frozen=True)
class _Sphere:
    centre: np.ndarray
    radius: float

    def distance(self, p):
        return np.linalg.norm(p - self.centre, axis=-1) - self.radius

    def normal(self, p):
        d = p - self.centre
        return d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-12)

    def bbox(self):
        return self.centre - self.radius, self.centre + self.radius


def _render_slab(sl: _Slab, anat: LabelAnatomy, sc: Scene, band: float) -> None:
    v = sc.values
    _paint_shape(sl, sc.spine, v["disc"], LABELS["bone"], band)
    _paint_shape(sl, sc.vertebrae, v["cortex"], LABELS["bone"], band)
    _paint_shape(sl, sc.vertebrae, v["vertebral_body"], None, band, offset=-sc.cortex_mm)
    _paint_shape(sl, sc.posterior, v["posterior"], LABELS["bone"], band)
    _paint_shape(sl, sc.rv, v["rv"], LABELS["heart_blood"], band)
    _paint_shape(sl, sc.la, v["la"], LABELS["heart_blood"], band)
    _paint_tubes(sl, sc.pulmonary.values(), v, sc.wall_mm, band)
    _paint_aorta(sl, anat, sc, band)
    for c in sc.calcifications:
        _paint_shape(sl, _Sphere(c[:3], float(c[3])), v["calcification"], LABELS["bone"], band)


def _bias_field(rng, affine, shape):
    """A smooth multiplicative coil-sensitivity field (MR): ``exp(beta * sum_j sin(...))`` over
    three modes (wavelengths 250-500 mm), ``beta`` in 0.03-0.08: the sensitivity varies by
    +-10-25 % over the thorax, as a phased-array body coil's does after its intensity correction
    (three modes at up to 0.2 each would swing it by a factor of three)."""
    beta = rng.uniform(0.03, 0.08)
    lam = rng.uniform(250.0, 500.0, size=3)
    k = rng.normal(size=(3, 3))
    k = k / np.linalg.norm(k, axis=1, keepdims=True) * (2 * np.pi / lam)[:, None]
    p = rng.uniform(0, 2 * np.pi, size=3)
    return lambda x: np.exp(beta * np.sin(x @ k.T + p).sum(axis=1))


def _render(anat, sc: Scene, warp: Warp, affine, shape, opts, rng_noise, noise_sigma):
    edges = affine[:3, :3]
    band = 0.5 * float(np.linalg.norm(edges, axis=0).sum()) * 1.25 + 0.05
    # the label-space region the grid samples, for the background grid
    n = np.asarray(shape) - 1
    corners = np.array([[a, b, c] for a in (0, n[0]) for b in (0, n[1]) for c in (0, n[2])], float)
    Xc = warp(corners @ edges.T + affine[:3, 3])
    bgI, bgL = _background(anat, sc, Xc.min(axis=0) - 10.0, Xc.max(axis=0) + 10.0)
    bias = _bias_field(rng_noise, affine, shape) if opts.modality.upper() == "MR" else None
    img = np.empty(shape, np.float32)
    labels = np.empty(shape, np.uint8)
    slab = int(max(1, 1_500_000 // (shape[1] * shape[2])))
    jj, kk = np.meshgrid(np.arange(shape[1]), np.arange(shape[2]), indexing="ij")
    for k0 in range(0, shape[0], slab):
        k1 = min(k0 + slab, shape[0])
        ii = np.repeat(np.arange(k0, k1), jj.size)
        idx = np.column_stack([ii, np.tile(jj.ravel(), k1 - k0), np.tile(kk.ravel(), k1 - k0)]).astype(np.float64)
        x = apply_affine(affine, idx)
        X = warp(x)
        sl = _Slab(x, X, bgI(X), np.asarray(bgL.values)[_nearest(bgL, X)], warp, edges)
        _render_slab(sl, anat, sc, band)
        I = sl.I
        if bias is not None:
            I = I * bias(x)
        if noise_sigma > 0:
            na = rng_noise.standard_normal(len(I)) * noise_sigma
            if opts.modality.upper() == "MR":
                nb = rng_noise.standard_normal(len(I)) * noise_sigma
                I = np.sqrt((I + na) ** 2 + nb**2)
            else:
                I = I + na
        img[k0:k1] = I.reshape(k1 - k0, shape[1], shape[2])
        labels[k0:k1] = sl.lab.reshape(k1 - k0, shape[1], shape[2])
    return img, labels


def _nearest(field: Field, X: np.ndarray):
    idx = np.rint(field.index(X)).astype(np.int64)
    idx = np.clip(idx, 0, np.asarray(field.values.shape) - 1)
    return tuple(idx.T)


# =============================================================================================
# truth
# =============================================================================================
@dataclasses.dataclass(frozen=True, eq=False)
class LabelTruth:
    """The truth of a label-driven phantom, in the target frame (LPS mm) unless named.

    Attributes:
        aorta: the aortic centerline as a :class:`~aortaiga.imaging.phantom.TubeTruth` (root ->
            distal end; ``radius`` the sections' equivalent radius, ``segment`` codes 0/1/2).
        mesh_vertices, mesh_faces: the true lumen wall (the label's smoothed 0.5 level,
            branches included), ``(V, 3)`` and ``(F, 3)``.
        vertex_branch: ``(V,)`` the vertex lies on a branch, not on the aorta proper.
        vertex_s: ``(V,)`` arclength of each vertex's closest centerline point.
        branches: the ostia (:class:`~aortaiga.imaging.label_model.BranchTruth`).
        segment_ranges: ``{name: (s0, s1)}`` along ``aorta``.
        root_range: ``(s0, s1)`` the aortic root on the evaluated path: from its start to the
            sinotubular junction (:attr:`LabelAnatomy.stj_mm`); the ascending aorta is above it.
        path_range: the evaluated path ``(s0, s1)``: from 5 mm above the valve plane (see
            :attr:`LabelAnatomy.path_start_mm`) to the diaphragm or the field's end, whichever comes first.
        diaphragm_s: arclength where the descending aorta crosses the diaphragm.
        seed_lps, seed_index: a point on the descending centerline 30 mm above the path's
            distal end (on an axial grid, on a slice plane), and its index.
        shape, affine: the grid; labels: ``shape`` uint8 structure codes
            (:data:`~aortaiga.imaging.phantom.LABELS`) at the voxel centres.
        modality, noise_sigma (image units), pa_gap_mm, parameters: how it was drawn.
        dissection: the flap's parameters (label-space arclength) or None.
        anatomy, scene, warp: the label model, the drawn anatomy and the deformation.
    """

    aorta: TubeTruth
    mesh_vertices: np.ndarray
    mesh_faces: np.ndarray
    vertex_branch: np.ndarray
    vertex_s: np.ndarray
    branches: tuple
    segment_ranges: dict
    path_range: tuple
    root_range: tuple
    diaphragm_s: float
    seed_lps: np.ndarray
    seed_index: np.ndarray
    shape: tuple
    affine: np.ndarray
    labels: np.ndarray
    modality: str
    noise_sigma: float
    pa_gap_mm: float
    parameters: dict
    dissection: dict | None
    anatomy: LabelAnatomy
    scene: Scene
    warp: Warp

    @property
    def centerline(self) -> TubeTruth:
        return self.aorta

    def inside(self, points) -> np.ndarray:
        """Whether ``(N, 3)`` points lie inside the true lumen (smoothed label >= 0.5)."""
        return self.anatomy.phi(self.warp(points)) >= 0.5

    def signed_distance(self, points) -> np.ndarray:
        """Signed distance (mm, negative inside) of ``(..., 3)`` points to the true wall."""
        from ..metrics import points_to_mesh_distance

        p = np.asarray(points, dtype=np.float64)
        flat = p.reshape(-1, 3)
        d = points_to_mesh_distance(flat, self.mesh_vertices, self.mesh_faces)
        return np.where(self.inside(flat), -d, d).reshape(p.shape[:-1])

    def closest(self, points) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(signed distance, arclength s, segment code)`` of ``(N, 3)`` points."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        d = self.signed_distance(p)
        _, i = self._tree.query(p)
        s = self.aorta.arclength[i]
        return d, s, self.aorta.segment[i]

    @property
    def _tree(self):
        t = getattr(self, "_tree_cache", None)
        if t is None:
            t = cKDTree(self.aorta.points)
            object.__setattr__(self, "_tree_cache", t)
        return t

    def in_path(self, s) -> np.ndarray:
        s = np.asarray(s, dtype=np.float64)
        return (s >= self.path_range[0]) & (s <= self.path_range[1])

    def wall_samples(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The aortic wall on the evaluated path (branches left out): ``(points (n, 3), area
        weights (n,) mm^2, s (n,), segment (n,))`` -- the mesh's vertices."""
        V, F = self.mesh_vertices, self.mesh_faces
        area = 0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)
        w = np.bincount(F.ravel(), weights=np.repeat(area / 3.0, 3), minlength=len(V))
        sel = ~self.vertex_branch & self.in_path(self.vertex_s)
        seg = self.aorta.segment_at(self.vertex_s[sel])
        return V[sel], w[sel], self.vertex_s[sel], seg

    def structure_outside_aorta(self, points, beyond_mm: float = 2.0) -> np.ndarray:
        """Per point: the structure it lies in when that is not the aorta and the point is more
        than ``beyond_mm`` outside the aortic wall -- ``"branch"``, ``"ventricle"``,
        ``"pulmonary_artery"``, ``"heart"`` -- else ``""``."""
        X = self.warp(points)
        out = np.full(len(X), "", dtype=object)
        # (the aorta's distal end is open: the label's lumen past its centerline's last
        # station is the descending aorta, cut by the label's volume, not a branch)
        far = self.anatomy.proper.excess(X, open_end=True) > beyond_mm
        far &= _aorta_distance(self.anatomy, X) > -1e9
        a = self.anatomy
        in_label = a.phi(X) >= 0.5
        out[far & in_label] = "branch"
        out[far & (a.phi_ventricle(X) >= 0.5)] = "ventricle"
        out[far & ((self.scene.rv.distance(X) < 0) | (self.scene.la.distance(X) < 0))] = "heart"
        out[far & (_tube_distance(self.scene.pulmonary.values(), X, reach=2.0) < 0)] = "pulmonary_artery"
        return out

    def leaks(self, mask: np.ndarray, affine: np.ndarray, beyond_mm: float = 2.0) -> dict:
        """Volume (mm^3) of a mask's voxels (on the grid ``affine``) inside a branch, the
        ventricle, a heart chamber or a pulmonary artery more than ``beyond_mm`` outside the
        aortic wall."""
        idx = np.argwhere(np.asarray(mask, bool))
        vox = abs(float(np.linalg.det(affine[:3, :3])))
        if len(idx) == 0:
            return {k: 0.0 for k in ("branch", "ventricle", "heart", "pulmonary_artery")}
        pts = idx @ affine[:3, :3].T + affine[:3, 3]
        kind = self.structure_outside_aorta(pts, beyond_mm)
        return {k: float(np.count_nonzero(kind == k) * vox) for k in ("branch", "ventricle", "heart", "pulmonary_artery")}

    def volume_grid(self) -> Volume:
        return Volume(np.zeros((1, 1, 1), np.uint8), self.affine)


def _target_centerline(anat: LabelAnatomy, warp: Warp) -> tuple[TubeTruth, np.ndarray]:
    """The centerline in the target frame, with the radius mapped by the local Jacobian
    (section area x |det J^-1| / |J^-1 t|); returns it and the target arclength of each label
    sample (the same indices)."""
    pts = warp.inverse(anat.centerline)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    tan = np.gradient(pts, axis=0)
    tan /= np.linalg.norm(tan, axis=1, keepdims=True)
    Jinv = np.linalg.inv(warp.jacobian(pts))  # d x / d X
    det = np.abs(np.linalg.det(Jinv))
    stretch = np.linalg.norm(np.einsum("nij,nj->ni", Jinv, anat.tangent), axis=1)
    r = _slope_limited(anat.radius * np.sqrt(det / stretch), arc, 0.45)
    seg = anat.segment_at(anat.arclength)
    return TubeTruth("aorta", pts, arc, r, tan, seg), arc


def _slope_limited(r: np.ndarray, s: np.ndarray, k: float) -> np.ndarray:
    """``r`` with ``|dr/ds| <= k`` (the equivalent radius drops fast at the valve plane; a tube
    model needs ``|r'| < 1``): clipped against both neighbours, forwards then backwards."""
    out = r.copy()
    ds = np.diff(s)
    for i in range(1, len(out)):
        out[i] = min(max(out[i], out[i - 1] - k * ds[i - 1]), out[i - 1] + k * ds[i - 1])
    for i in range(len(out) - 2, -1, -1):
        out[i] = min(max(out[i], out[i + 1] - k * ds[i]), out[i + 1] + k * ds[i])
    return out


def _path_range(anat, sc: Scene, aorta: TubeTruth, s_of, affine, shape) -> tuple[tuple[float, float], float]:
    s_l = anat.arclength
    start = float(np.interp(anat.path_start_mm, s_l, s_of))
    desc = s_l > anat.segment_ranges["arch"][1]
    below = np.flatnonzero(desc & (anat.centerline[:, 2] < sc.diaphragm_z(anat.centerline[:, :2])))
    s_dia = float(s_of[below[0]]) if len(below) else float(s_of[-1])
    inv = np.linalg.inv(affine)
    cidx = aorta.points @ inv[:3, :3].T + inv[:3, 3]
    sp = np.linalg.norm(affine[:3, :3], axis=0)
    margin = aorta.radius[:, None] / sp[None, :] + 0.5
    ok = np.all((cidx >= margin) & (cidx <= np.asarray(shape) - 1 - margin), axis=1)
    ok &= (aorta.arclength >= start) & (aorta.arclength <= s_dia)
    if not np.any(ok):
        raise InputError("the field of view misses the aorta's evaluated path")
    first = int(np.argmax(ok))
    run = ok[first:]
    last = first + (int(np.argmin(run)) - 1 if not np.all(run) else len(run) - 1)
    return (float(aorta.arclength[first]), float(aorta.arclength[last])), s_dia


def _truth(anat, sc, warp, affine, shape, labels, opts, noise_sigma) -> LabelTruth:
    from .label_model import BranchTruth

    aorta, s_of = _target_centerline(anat, warp)
    seg_ranges = {k: (float(np.interp(a, anat.arclength, s_of)), float(np.interp(b, anat.arclength, s_of)))
                  for k, (a, b) in anat.segment_ranges.items()}
    path, s_dia = _path_range(anat, sc, aorta, s_of, affine, shape)
    verts = warp.inverse(anat.mesh_vertices)
    vs = np.interp(anat.closest_s(anat.mesh_vertices), anat.arclength, s_of)
    branches = []
    for b in anat.branches:
        o = warp.inverse(b.origin[None])[0]
        d = np.linalg.solve(warp.jacobian(o[None])[0], b.direction)
        branches.append(BranchTruth(b.name, o, d / np.linalg.norm(d), b.diameter_mm * warp.scale,
                                    float(np.interp(b.s_mm, anat.arclength, s_of))))
    s_seed = max(path[1] - 30.0, seg_ranges["descending"][0] + 20.0)
    seed = aorta.point_at(s_seed)
    D = affine[:3, :3] / np.linalg.norm(affine[:3, :3], axis=0)
    inv = np.linalg.inv(affine)
    if abs(D[2, 0]) > 1 - 1e-9:  # axial grid: the seed on the nearest slice plane
        k = np.round(seed @ inv[0, :3] + inv[0, 3])
        z_k = float((affine[:3, :3] @ np.array([k, 0.0, 0.0]) + affine[:3, 3])[2])
        near = np.flatnonzero(np.abs(aorta.arclength - s_seed) < 10.0)
        zs = aorta.points[near, 2]
        if zs.min() <= z_k <= zs.max():
            o = np.argsort(zs)
            seed = aorta.point_at(float(np.interp(z_k, zs[o], aorta.arclength[near][o])))
    return LabelTruth(
        aorta=aorta, mesh_vertices=verts, mesh_faces=anat.mesh_faces, vertex_branch=anat.vertex_branch, vertex_s=vs,
        branches=tuple(branches), segment_ranges=seg_ranges, path_range=path, diaphragm_s=s_dia,
        root_range=(path[0], max(path[0], float(np.interp(anat.stj_mm, anat.arclength, s_of)))),
        seed_lps=seed, seed_index=seed @ inv[:3, :3].T + inv[:3, 3], shape=tuple(shape), affine=affine, labels=labels,
        modality=opts.modality.upper(), noise_sigma=float(noise_sigma), pa_gap_mm=sc.pa_gap_mm,
        parameters=dataclasses.asdict(opts) | {"orientation": opts.orientation if isinstance(opts.orientation, str) else "matrix"},
        dissection=sc.dissection, anatomy=anat, scene=sc, warp=warp,
    )


# =============================================================================================
# public API
# =============================================================================================
def make_label_phantom(anatomy: LabelAnatomy | None = None, options: LabelPhantomOptions | None = None, **kwargs) -> tuple[Volume, LabelTruth]:
    """Draw one label-driven CTA/MRA case (see module docstring).

    Args:
        anatomy: the label model (default: the project's real patient label, see
            :func:`default_label_files`).
        options: a :class:`LabelPhantomOptions`; or its fields as keyword arguments.

    Returns:
        ``(volume, truth)``: the image (float32; CT in HU) on its grid, and its truth.

    Raises:
        InputError: bad options, no label files, or a field of view that misses the aorta.
    """
    opts = options if options is not None else LabelPhantomOptions(**kwargs)
    if options is not None and kwargs:
        opts = dataclasses.replace(options, **kwargs)
    modality = str(opts.modality).upper()
    if modality not in ("CT", "MR"):
        raise InputError(f"modality must be 'CT' or 'MR', got {opts.modality!r}")
    if anatomy is None:
        files = default_label_files()
        if files is None:
            raise InputError("no label files: set AORTAIGA_LABEL_DIR to the folder of aorta.nii.gz and left_ventricle.nii.gz")
        anatomy = load_label_anatomy(str(files[0]), str(files[1]))
    rng = np.random.default_rng([int(opts.seed), 0])
    rng_noise = np.random.default_rng([int(opts.seed), 1])
    warp = _make_warp(rng, anatomy, opts)
    scene = build_scene(rng, anatomy, opts)
    affine, shape = _target_grid(anatomy, scene, warp, opts)
    if opts.noise is None:
        noise_sigma = rng.uniform(25.0, 60.0) if modality == "CT" else scene.values["blood"] / rng.uniform(8.0, 20.0)
    else:
        if not opts.noise >= 0:
            raise InputError(f"noise must be >= 0, got {opts.noise}")
        noise_sigma = float(opts.noise) if modality == "CT" else (scene.values["blood"] / opts.noise if opts.noise > 0 else 0.0)
    img, labels = _render(anatomy, scene, warp, affine, shape, opts, rng_noise, noise_sigma)
    truth = _truth(anatomy, scene, warp, affine, shape, labels, opts, noise_sigma)
    vol = Volume(img, affine, modality=modality, manufacturer="aortaiga label phantom",
                 series_description=f"aortaiga label-driven phantom {modality}",
                 meta={"source": "aortaiga.imaging.label_phantom"})
    return vol, truth


def write_label_phantom_series(folder: str | os.PathLike, *, anatomy: LabelAnatomy | None = None, shuffle_names: bool = True, **kwargs) -> tuple[list[Path], LabelTruth]:
    """Draw a case (:class:`LabelPhantomOptions` fields as keyword arguments) and write it as a
    DICOM series (:func:`~aortaiga.imaging.dicom_write.write_dicom_series`).

    Returns:
        ``(paths, truth)``.
    """
    from .dicom_write import DicomWriteOptions, write_dicom_series

    volume, truth = make_label_phantom(anatomy, **kwargs)
    options = DicomWriteOptions(series_description=volume.series_description, shuffle_names=shuffle_names,
                                seed=int(kwargs.get("seed", 0)), manufacturer=volume.manufacturer)
    paths = write_dicom_series(volume, folder, modality=truth.modality, orientation=None, options=options)
    return [Path(p) for p in paths], truth
