"""Check a centerline against the centerline of a sagittal reformat (thesis §4.2, Fig. 4.20).

The reference matched the centerline from axial slices with "the central line of the segmented
aorta from a corresponding sagittal slice". The thoracic aorta curves in a roughly sagittal
plane (ascending anterior, descending posterior), so its sagittal projection is the familiar
candy cane. Here the mask is projected along the array axis closest to the patient's left-right
direction (a maximum-intensity projection of the mask: a sagittal reformat slab through the
whole vessel); the silhouette of a tube under orthographic projection is a band of width
``2 r`` around the projected centerline, whatever the tube's tilt. So for each station the
silhouette is sampled (bilinearly) along the in-plane normal of the projected centerline; the
midpoint of the two 0.5 crossings is the sagittal centerline point, and its in-plane distance to
the projected 3D centerline is the mismatch reported.

Stations where the vessel runs nearly along the projection direction (projected tangent shorter
than ``min_projected_tangent``) or where the chord does not leave the silhouette are skipped and
counted in ``coverage``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from jaxtyping import ArrayLike, Float
from scipy import ndimage as _ndi

from ..errors import GeometryError
from .centerline import Centerline

__all__ = ["ReformatCheck", "sagittal_check"]


@dataclasses.dataclass(frozen=True)
class ReformatCheck:
    """Axial (3D) versus sagittal-reformat centerline.

    Attributes:
        stations_mm: stations that could be compared, shape ``(K,)``.
        centerline_lps: the 3D centerline points there, shape ``(K, 3)``, LPS mm.
        sagittal_lps: the sagittal-reformat centerline points, shape ``(K, 3)``: the 3D point
            moved within the projection plane to the silhouette's midline (LPS mm).
        distances_mm: in-plane distance between the two, shape ``(K,)``.
        coverage: compared stations / stations tried.
        projection_axis: the array axis projected along (0, 1 or 2).
    """

    stations_mm: Float[np.ndarray, " K"]
    centerline_lps: Float[np.ndarray, "K 3"]
    sagittal_lps: Float[np.ndarray, "K 3"]
    distances_mm: Float[np.ndarray, " K"]
    coverage: float
    projection_axis: int

    @property
    def mean_mm(self) -> float:
        return float(np.mean(self.distances_mm)) if self.distances_mm.size else float("nan")

    @property
    def p95_mm(self) -> float:
        return float(np.percentile(self.distances_mm, 95)) if self.distances_mm.size else float("nan")

    @property
    def max_mm(self) -> float:
        return float(np.max(self.distances_mm)) if self.distances_mm.size else float("nan")

    def summary(self) -> dict:
        """``{"mean_mm", "p95_mm", "max_mm", "coverage", "n"}`` for report.json."""
        return {"mean_mm": self.mean_mm, "p95_mm": self.p95_mm, "max_mm": self.max_mm,
                "coverage": float(self.coverage), "n": int(self.distances_mm.size)}


def sagittal_check(
    centerline: Centerline,
    mask,
    affine: Float[ArrayLike, "4 4"] | None = None,
    *,
    step_mm: float = 2.0,

    axis: int | None = None,
    half_length_mm: float = 40.0,
    min_projected_tangent: float = 0.5,
) -> ReformatCheck:
    """Compare ``centerline`` with the midline of the mask's sagittal projection.

    Args:
        centerline: the 3D centerline (LPS mm).
        mask: boolean lumen mask ``(n0, n1, n2)`` (or an object with ``.array`` and
            ``.affine``).
        affine: ``(4, 4)`` array index (axis order) -> LPS mm.
        step_mm: station spacing along the centerline.
        axis: array axis to project along (default: the one closest to LPS x, left-right).
        half_length_mm: half-length of the sampled chord across the silhouette.
        min_projected_tangent: skip stations whose unit tangent projects shorter than this.

    Returns:
        :class:`ReformatCheck`.

    Raises:
        GeometryError: bad shapes, an empty mask, or no station that could be compared.
    """
    m, aff = _mask_and_affine(mask, affine)
    cols = aff[:3, :3]
    spacing = np.linalg.norm(cols, axis=0)
    unit = cols / spacing
    k = int(np.argmax(np.abs(unit[0]))) if axis is None else int(axis)
    if k not in (0, 1, 2):
        raise GeometryError(f"axis must be 0, 1 or 2, got {axis!r}")
    others = [a for a in range(3) if a != k]
    basis = _projection_basis(unit, k)
    mip = m.max(axis=k).astype(np.float64)
    # 2D index (others) -> in-plane mm: columns of the affine projected on the basis.
    to_mm = basis.T @ cols[:, others]  # (2, 2)
    from_mm = np.linalg.inv(to_mm)
    origin = basis.T @ aff[:3, 3]

    s = centerline.sample(step_mm)[0]
    p = centerline.points(s)
    t = centerline.tangents(s)
    q = p @ basis - origin  # in-plane mm (relative to the index origin)
    tq = t @ basis
    lengths = np.linalg.norm(tq, axis=1)
    r = np.linspace(-half_length_mm, half_length_mm, int(2 * half_length_mm / (0.25 * spacing.min())) + 1)
    keep, mids = [], []
    for i in range(s.size):
        if lengths[i] < min_projected_tangent:
            continue
        n2 = np.array([-tq[i, 1], tq[i, 0]]) / lengths[i]
        line = q[i] + r[:, None] * n2
        idx = line @ from_mm.T
        v = _ndi.map_coordinates(mip, idx.T, order=1, mode="constant", cval=0.0)
        mid = _silhouette_midpoint(v, r)
        if mid is None:
            continue
        keep.append(i)
        mids.append(mid * n2)
    if not keep:
        raise GeometryError(
            "no station could be compared with the sagittal projection (the vessel runs along "
            "the projection axis, or the centerline lies outside the mask)"
        )
    keep = np.asarray(keep)
    off = np.asarray(mids)
    sag = p[keep] + off @ basis.T
    return ReformatCheck(s[keep], p[keep], sag, np.linalg.norm(off, axis=1),
                         keep.size / s.size, k)


def _mask_and_affine(mask, affine) -> tuple[np.ndarray, np.ndarray]:
    """The boolean 3D mask and its float64 4 x 4 affine (taken from a ``.array``/``.affine``
    object when ``affine`` is omitted)."""
    if hasattr(mask, "array") and hasattr(mask, "affine"):
        affine = mask.affine if affine is None else affine
        mask = mask.array
    m = np.asarray(mask, dtype=bool)
    if m.ndim != 3:
        raise GeometryError(f"the mask must be 3D, got shape {m.shape}")
    if affine is None:
        raise GeometryError("sagittal_check needs the 4 x 4 affine (index -> LPS mm)")
    aff = np.asarray(affine, dtype=np.float64)
    if not m.any():
        raise GeometryError("the mask is empty; no sagittal centerline to compare with")
    return m, aff


def _projection_basis(unit: np.ndarray, k: int) -> np.ndarray:
    """In-plane orthonormal basis ``(3, 2)`` of the projection along array axis ``k``: the two
    remaining axes (unit columns of the affine, ``unit``) made orthogonal to the projection
    direction (exact for the usual orthogonal grids)."""
    d = unit[:, k]
    basis = []
    for a in [a for a in range(3) if a != k]:
        v = unit[:, a] - np.dot(unit[:, a], d) * d
        for b in basis:
            v = v - np.dot(v, b) * b
        basis.append(v / np.linalg.norm(v))
    return np.stack(basis, 1)


def _silhouette_midpoint(v: np.ndarray, r: np.ndarray) -> float | None:
    """Midpoint (mm along the chord) of the silhouette's crossing of the profile ``v`` sampled
    at chord positions ``r`` (both ``(R,)``, the centre at ``R // 2``); ``None`` when the
    centre lies outside the silhouette or the chord does not leave it on both sides."""
    c = r.size // 2
    if not v[c] >= 0.5:
        return None
    out = v < 0.5
    lo = np.flatnonzero(out[:c])
    hi = np.flatnonzero(out[c:])
    if lo.size == 0 or hi.size == 0:
        return None
    j0, j1 = lo[-1], c + hi[0]
    # sub-sample crossings by linear interpolation of the profile
    a = r[j0] + (0.5 - v[j0]) / (v[j0 + 1] - v[j0]) * (r[j0 + 1] - r[j0])
    b = r[j1 - 1] + (0.5 - v[j1 - 1]) / (v[j1] - v[j1 - 1]) * (r[j1] - r[j1 - 1])
    return 0.5 * (a + b)
