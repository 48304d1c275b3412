"""Segmentation and surface metrics (voxel counts, Dice, surface distances in mm).

Overlap metrics follow the reference thesis (§5.2) on boolean masks ``prediction`` ("the
approximation truth") and ``reference`` ("the ground truth"):

* TP = |P ∩ R|, FP = |P \\ R|, FN = |R \\ P|, TN = |region \\ (P ∪ R)|;
* sensitivity = TP / (TP + FN), precision (PPV) = TP / (TP + FP),
  accuracy = (TP + TN) / (TP + TN + FP + FN) **within a region**;
* Dice = 2 TP / (2 TP + FP + FN), Jaccard = TP / (TP + FP + FN).

Accuracy depends on the region: over a whole image it is dominated by TN. The reference's
worked example (TP 199, FP 18, FN 2, accuracy 0.90) counts no true negatives, i.e. its region
is the union P ∪ R, where accuracy equals the Jaccard index; pass ``region="union"`` for that
convention, a boolean mask for another region, or ``None`` for the whole array.

Surface distances are in mm. Between masks, the surface of a mask is its border voxels (in
the mask, with a 6-neighbour outside it or outside the array), placed at their voxel centres
by the affine (index -> LPS mm), so any spacing or orientation is handled. Between meshes,
surfaces are sampled uniformly (area-weighted points on every triangle) and each sample's
distance to the other mesh is the exact point-to-triangle distance (Ericson, *Real-Time
Collision Detection*, 2005, §5.1.5), with the nearest triangles found by a KD-tree search that
is certified exact (see :func:`points_to_mesh_distance`). The mean symmetric surface distance
is the (area-)weighted mean of both directed distance sets together, and HD95 the weighted
95th percentile of the same pooled distances (the convention of ``medpy.metric.hd95``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree
from skimage.measure import points_in_poly

from .errors import EmptyMaskError, MetricError

__all__ = [
    "Confusion",
    "confusion",
    "sensitivity",
    "precision",
    "accuracy",
    "dice",
    "jaccard",
    "SurfaceDistances",
    "mask_surface_points",
    "mask_surface_distances",
    "sample_mesh",
    "points_to_mesh_distance",
    "points_to_polyline_distance",
    "surface_distances",
    "TruthDistances",
    "distances_to_truth",
    "centerline_distance",
    "SectionPlane",
    "PlaneGrid",
    "PlaneCurves",
    "distance_stats",
    "inside_polygon",
    "section_overlap",
    "confusion_summary",
    "surface_regularity",
    "grid_mesh",
    "sections_against_mask",
    "segment_masks",
    "wall_coverage",
    "lofted_truth",
    "reconstruction_quality",
    "truth_metrics",
]


# =============================================================================================
# overlap
# =============================================================================================
def _masks(prediction, reference) -> tuple[np.ndarray, np.ndarray]:
    p = np.asarray(prediction)
    r = np.asarray(reference)
    if p.shape != r.shape:
        raise MetricError(f"prediction and reference masks differ in shape: {p.shape} vs {r.shape}; resample one onto the other's grid first")
    if p.dtype != bool or r.dtype != bool:
        for name, m in (("prediction", p), ("reference", r)):
            if m.dtype != bool and not np.all(np.isin(m, (0, 1))):
                raise MetricError(f"the {name} mask must be boolean or 0/1 (threshold a probability map first)")
        p, r = p.astype(bool), r.astype(bool)
    return p, r


@dataclasses.dataclass(frozen=True)
class Confusion:
    """Voxel counts of a prediction against a reference (see the module docstring)."""

    tp: int
    fp: int
    fn: int
    tn: int

    @property
    def sensitivity(self) -> float:
        if self.tp + self.fn == 0:
            raise EmptyMaskError("sensitivity is undefined: the reference mask is empty")
        return self.tp / (self.tp + self.fn)

    @property
    def precision(self) -> float:
        if self.tp + self.fp == 0:
            raise EmptyMaskError("precision is undefined: the prediction mask is empty")
        return self.tp / (self.tp + self.fp)

    @property
    def accuracy(self) -> float:
        n = self.tp + self.tn + self.fp + self.fn
        if n == 0:
            raise EmptyMaskError("accuracy is undefined: the region is empty")
        return (self.tp + self.tn) / n

    @property
    def dice(self) -> float:
        den = 2 * self.tp + self.fp + self.fn
        if den == 0:
            raise EmptyMaskError("Dice is undefined: both masks are empty")
        return 2 * self.tp / den

    @property
    def jaccard(self) -> float:
        den = self.tp + self.fp + self.fn
        if den == 0:
            raise EmptyMaskError("Jaccard is undefined: both masks are empty")
        return self.tp / den

    def as_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"tp": self.tp, "fp": self.fp, "fn": self.fn, "tn": self.tn}
        for k in ("sensitivity", "precision", "accuracy", "dice", "jaccard"):
            try:
                out[k] = getattr(self, k)
            except EmptyMaskError:
                out[k] = None
        return out


def confusion(prediction, reference, region=None) -> Confusion:
    """Voxel counts TP, FP, FN, TN of boolean masks of the same shape.

    Args:
        prediction, reference: boolean (or 0/1) arrays of one shape.
        region: where to count -- ``None`` (the whole array), ``"union"`` (P ∪ R: no true
            negatives, the reference thesis's convention) or a boolean mask of the same shape.

    Raises:
        MetricError: shapes differ or a mask is not boolean.
    """
    p, r = _masks(prediction, reference)
    if region is None:
        tp = int(np.count_nonzero(p & r))
        fp = int(np.count_nonzero(p & ~r))
        fn = int(np.count_nonzero(~p & r))
        return Confusion(tp, fp, fn, int(p.size) - tp - fp - fn)
    if isinstance(region, str):
        if region != "union":
            raise MetricError(f"region must be None, 'union' or a boolean mask, got {region!r}")
        c = confusion(p, r)
        return Confusion(c.tp, c.fp, c.fn, 0)
    g = np.asarray(region)
    if g.shape != p.shape:
        raise MetricError(f"the region mask's shape {g.shape} differs from the masks' {p.shape}")
    g = g.astype(bool)
    return confusion(p[g], r[g])


def sensitivity(prediction, reference, region=None) -> float:
    """TP / (TP + FN). Raises :class:`EmptyMaskError` for an empty reference."""
    return confusion(prediction, reference, region).sensitivity


def precision(prediction, reference, region=None) -> float:
    """TP / (TP + FP) (positive predictive value). Raises :class:`EmptyMaskError` for an empty
    prediction."""
    return confusion(prediction, reference, region).precision


def accuracy(prediction, reference, region=None) -> float:
    """(TP + TN) / (TP + TN + FP + FN) within ``region`` (see :func:`confusion`)."""
    return confusion(prediction, reference, region).accuracy


def dice(prediction, reference) -> float:
    """2 TP / (2 TP + FP + FN). Raises :class:`EmptyMaskError` when both masks are empty."""
    return confusion(prediction, reference).dice


def jaccard(prediction, reference) -> float:
    """TP / (TP + FP + FN)."""
    return confusion(prediction, reference).jaccard


# =============================================================================================
# surface distances
# =============================================================================================
@dataclasses.dataclass(frozen=True, eq=False)
class SurfaceDistances:
    """Directed distances between two surfaces A and B (mm).

    Attributes:
        a_to_b: ``(n,)`` distance of each sample of A to surface B.
        b_to_a: ``(m,)`` distance of each sample of B to surface A.
        weight_a, weight_b: ``(n,)`` / ``(m,)`` sample weights (area in mm^2 for mesh
            samples, 1 for voxels or bare points).
    """

    a_to_b: np.ndarray
    b_to_a: np.ndarray
    weight_a: np.ndarray
    weight_b: np.ndarray

    def _pooled(self):
        return np.concatenate([self.a_to_b, self.b_to_a]), np.concatenate([self.weight_a, self.weight_b])

    @property
    def mean_a_to_b(self) -> float:
        return float(np.average(self.a_to_b, weights=self.weight_a))

    @property
    def mean_b_to_a(self) -> float:
        return float(np.average(self.b_to_a, weights=self.weight_b))

    @property
    def mean_symmetric(self) -> float:
        """Mean symmetric (average) surface distance: the weighted mean of both sets pooled."""
        d, w = self._pooled()
        return float(np.average(d, weights=w))

    def percentile(self, q: float) -> float:
        """Weighted ``q``-th percentile of the pooled distances (inverted weighted CDF)."""
        d, w = self._pooled()
        return _weighted_percentile(d, w, q)

    @property
    def hd95(self) -> float:
        """95th-percentile Hausdorff distance (pooled, as ``medpy.metric.hd95``)."""
        return self.percentile(95.0)

    @property
    def hausdorff(self) -> float:
        """Hausdorff distance: the largest directed distance."""
        return float(max(self.a_to_b.max(), self.b_to_a.max()))

    @property
    def median(self) -> float:
        return self.percentile(50.0)

    def as_dict(self) -> dict[str, float]:
        return {
            "mean_symmetric_mm": self.mean_symmetric,
            "mean_a_to_b_mm": self.mean_a_to_b,
            "mean_b_to_a_mm": self.mean_b_to_a,
            "median_mm": self.median,
            "hd95_mm": self.hd95,
            "hausdorff_mm": self.hausdorff,
        }


def _weighted_percentile(d, w, q) -> float:
    if not 0.0 <= q <= 100.0:
        raise MetricError(f"a percentile must lie in [0, 100], got {q}")
    order = np.argsort(d)
    d, w = d[order], w[order]
    cw = np.cumsum(w)
    if np.all(w == w[0]):
        return float(np.percentile(d, q))
    k = int(np.searchsorted(cw, q / 100.0 * cw[-1], side="left"))
    return float(d[min(k, len(d) - 1)])


def _affine_of(shape, spacing, affine) -> np.ndarray:
    if affine is not None and spacing is not None:
        raise MetricError("give either spacing or affine, not both")
    if affine is not None:
        a = np.asarray(affine, dtype=np.float64)
        if a.shape != (4, 4) or not np.all(np.isfinite(a)) or abs(np.linalg.det(a[:3, :3])) < 1e-12:
            raise MetricError("affine must be a finite, invertible 4 x 4 matrix (index -> mm)")
        return a
    sp = np.ones(len(shape)) if spacing is None else np.asarray(spacing, dtype=np.float64)
    if sp.shape != (len(shape),) or not np.all(np.isfinite(sp)) or np.any(sp <= 0):
        raise MetricError(f"spacing must be {len(shape)} positive sizes (mm), got {spacing}")
    a = np.eye(len(shape) + 1)
    a[: len(shape), : len(shape)] = np.diag(sp)
    return a


def mask_surface_points(mask, spacing=None, affine=None) -> np.ndarray:
    """Border voxels of a 2D or 3D mask as points in mm, ``(n, ndim)``.

    A border voxel is in the mask and has a face neighbour outside it (or outside the array).
    Points are voxel centres mapped by ``affine`` (``(ndim+1, ndim+1)``, index -> mm) or
    scaled by ``spacing``.
    """
    m = np.asarray(mask)
    if m.ndim not in (2, 3):
        raise MetricError(f"a mask must be 2D or 3D, got shape {m.shape}")
    m = m.astype(bool)
    if not np.any(m):
        raise EmptyMaskError("the mask is empty: it has no surface")
    a = _affine_of(m.shape, spacing, affine)
    inner = ndimage.binary_erosion(m, structure=ndimage.generate_binary_structure(m.ndim, 1), border_value=0)
    idx = np.argwhere(m & ~inner).astype(np.float64)
    return idx @ a[: m.ndim, : m.ndim].T + a[: m.ndim, m.ndim]


def mask_surface_distances(prediction, reference, spacing=None, affine=None) -> SurfaceDistances:
    """Surface distances (mm) between the borders of two masks on one grid.

    Args:
        prediction, reference: boolean arrays of one shape (2D or 3D).
        spacing: voxel size per axis in mm, or ``affine``: ``(4, 4)`` index -> mm (e.g. a
            :class:`~aortaiga.imaging.Volume`'s affine, any orientation).

    Returns:
        :class:`SurfaceDistances` (A = prediction, B = reference; unit weights): read
        ``.mean_symmetric``, ``.hd95``, ``.hausdorff``.

    Raises:
        MetricError: shapes differ; EmptyMaskError: a mask is empty.
    """
    p, r = _masks(prediction, reference)
    pa = mask_surface_points(p, spacing, affine)
    pb = mask_surface_points(r, spacing, affine)
    dab = cKDTree(pb).query(pa)[0]
    dba = cKDTree(pa).query(pb)[0]
    return SurfaceDistances(dab, dba, np.ones(len(dab)), np.ones(len(dba)))


def _check_mesh(vertices, faces) -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise MetricError(f"mesh vertices must be a non-empty (n, 3) array, got shape {v.shape}")
    if not np.all(np.isfinite(v)):
        raise MetricError("mesh vertices contain NaN or infinite coordinates")
    if f.size == 0:
        raise EmptyMaskError("the mesh has no triangles")
    if f.ndim != 2 or f.shape[1] != 3:
        raise MetricError(f"mesh faces must be an (m, 3) integer array of triangles, got shape {f.shape}")
    if not np.issubdtype(f.dtype, np.integer):
        if not np.all(f == np.round(f)):
            raise MetricError("mesh faces must hold integer vertex indices")
        f = f.astype(np.int64)
    if f.min() < 0 or f.max() >= len(v):
        raise MetricError(f"mesh faces index vertices outside 0..{len(v) - 1}")
    return v, f


def _check_points(points, what="points") -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise MetricError(f"{what} must be an (n, 3) array in mm, got shape {p.shape}")
    if len(p) == 0:
        raise EmptyMaskError(f"{what}: the point set is empty")
    if not np.all(np.isfinite(p)):
        raise MetricError(f"{what} contain NaN or infinite coordinates")
    return p


def _sample_triangles(A, B, C, longest, h):
    """Centroids of the ``n^2`` congruent sub-triangles of each triangle (``n = ceil(longest /
    h)``): ``(points (N, 3), areas (N,), owner triangle (N,))``."""
    area = 0.5 * np.linalg.norm(np.cross(B - A, C - A), axis=1)
    n = np.maximum(1, np.ceil(longest / h)).astype(int)
    pts, wts, own = [], [], []
    for k in np.unique(n):
        sel = np.flatnonzero(n == k)
        bary = []  # barycentric centroids of the upward and downward sub-triangles
        for i in range(k):
            for j in range(k - i):
                bary.append(((i + 1 / 3) / k, (j + 1 / 3) / k))
                if i + j < k - 1:
                    bary.append(((i + 2 / 3) / k, (j + 2 / 3) / k))
        bc = np.asarray(bary)
        u, w_ = bc[:, 0], bc[:, 1]
        p = A[sel, None] + u[None, :, None] * (B[sel, None] - A[sel, None]) + w_[None, :, None] * (C[sel, None] - A[sel, None])
        pts.append(p.reshape(-1, 3))
        wts.append(np.repeat(area[sel] / (k * k), len(bc)))
        own.append(np.repeat(sel, len(bc)))
    return np.concatenate(pts), np.concatenate(wts), np.concatenate(own)


def sample_mesh(vertices, faces, spacing_mm: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Uniform samples of a triangle mesh with their areas.

    Each triangle is split into ``n^2`` congruent sub-triangles, ``n = ceil(longest edge /
    spacing_mm)``, and sampled at their centroids (the midpoint rule of the surface integral).

    Returns:
        ``(points (N, 3), weights (N,))`` -- weights are the sub-triangle areas (mm^2); they
        sum to the mesh area exactly.
    """
    if not spacing_mm > 0:
        raise MetricError(f"spacing_mm must be positive, got {spacing_mm}")
    _, _, A, B, C, edges = _mesh_arrays(vertices, faces)
    pts, wts, _ = _sample_triangles(A, B, C, edges.max(axis=0), float(spacing_mm))
    return pts, wts


def _closest_on_triangles(p, a, b, c):
    """Closest points on triangles ``(a, b, c)`` to ``p`` (all ``(..., 3)``), by the Voronoi
    region tests of Ericson (2005), §5.1.5; degenerate triangles fall back to edges."""
    ab, ac, ap = b - a, c - a, p - a
    d1 = np.einsum("...k,...k->...", ab, ap)
    d2 = np.einsum("...k,...k->...", ac, ap)
    bp = p - b
    d3 = np.einsum("...k,...k->...", ab, bp)
    d4 = np.einsum("...k,...k->...", ac, bp)
    cp = p - c
    d5 = np.einsum("...k,...k->...", ab, cp)
    d6 = np.einsum("...k,...k->...", ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        den = va + vb + vc
        v_in = vb / den
        w_in = vc / den
        t_ab = d1 / (d1 - d3)
        t_ac = d2 / (d2 - d6)
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
    out = a + v_in[..., None] * ab + w_in[..., None] * ac  # interior by default
    # edge and vertex regions, in reverse priority so that earlier tests win
    r_bc = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
    out = np.where(r_bc[..., None], b + np.nan_to_num(t_bc)[..., None] * (c - b), out)
    r_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    out = np.where(r_ac[..., None], a + np.nan_to_num(t_ac)[..., None] * ac, out)
    r_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    out = np.where(r_ab[..., None], a + np.nan_to_num(t_ab)[..., None] * ab, out)
    r_c = (d6 >= 0) & (d5 <= d6)
    out = np.where(r_c[..., None], c, out)
    r_b = (d3 >= 0) & (d4 <= d3)
    out = np.where(r_b[..., None], b, out)
    r_a = (d1 <= 0) & (d2 <= 0)
    out = np.where(r_a[..., None], a, out)
    bad = ~np.all(np.isfinite(out), axis=-1) | (~np.isfinite(den) | (np.abs(den) < 1e-300))
    if np.any(bad):
        # degenerate (zero-area) triangles: the closest of the three edges
        best = None
        for s, e in ((a, b), (b, c), (c, a)):
            q = _closest_on_segments(p, s, e)
            dq = np.einsum("...k,...k->...", p - q, p - q)
            if best is None:
                best, bestd = q, dq
            else:
                m = dq < bestd
                best = np.where(m[..., None], q, best)
                bestd = np.where(m, dq, bestd)
        out = np.where(bad[..., None], best, out)
    return out


def _closest_on_segments(p, a, b):
    ab = b - a
    L2 = np.einsum("...k,...k->...", ab, ab)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.clip(np.einsum("...k,...k->...", p - a, ab) / L2, 0.0, 1.0)
    t = np.where(L2 > 0, t, 0.0)
    return a + t[..., None] * ab


def _certified_nearest(points, centres, owner, radius, exact, boxes=None, k0=32, chunk=20000):
    """Exact nearest-primitive distances by a certified k-nearest search.

    ``centres`` are sample points of the primitives (``owner[i]`` = the primitive of sample
    ``i``) such that every point of primitive ``j`` lies within ``radius[j]`` of one of its
    own samples; a primitive is then at least ``|p - c_i| - radius[j]`` away for each of its
    samples ``c_i``. Per point: the exact distance ``u`` to the primitive of the nearest
    sample is an upper bound; only the candidates among the k nearest samples whose lower
    bound is below ``u`` are evaluated; and once the k-th nearest sample satisfies
    ``|p - c_k| - max(radius) >= best`` no unseen primitive can be closer (otherwise k
    doubles for that point). ``exact(point_index, primitive_index) -> distance``;
    ``boxes = (lo, hi)`` (per primitive bounding boxes) tighten the lower bound.
    """
    tree = cKDTree(centres)
    n_c = len(centres)
    r_max = float(np.max(radius))
    best = np.full(len(points), np.inf)
    arg = np.zeros(len(points), dtype=np.int64)
    todo = np.arange(len(points))
    k = min(k0, n_c)
    while len(todo):
        still = []
        for start in range(0, len(todo), chunk):
            ids = todo[start : start + chunk]
            dc, jc = tree.query(points[ids], k=k)
            dc = dc.reshape(len(ids), -1)
            prim = owner[jc.reshape(len(ids), -1)]
            u = exact(ids, prim[:, 0])
            a = prim[:, 0].copy()
            lb = dc - radius[prim]
            if boxes is not None:
                q = points[ids][:, None, :]
                gap = np.maximum(np.maximum(boxes[0][prim] - q, q - boxes[1][prim]), 0.0)
                lb = np.maximum(lb, np.sqrt(np.einsum("nkj,nkj->nk", gap, gap)))
            cand = (lb < u[:, None]) & (prim != prim[:, :1])
            r, c = np.nonzero(cand)
            if len(r):
                d = exact(ids[r], prim[r, c])
                order = np.lexsort((d, r))  # per row, the smallest first
                r, d, jj = r[order], d[order], prim[r, c][order]
                first = np.r_[True, r[1:] != r[:-1]]
                r, d, jj = r[first], d[first], jj[first]
                better = d < u[r]
                u[r[better]] = d[better]
                a[r[better]] = jj[better]
            best[ids] = u
            arg[ids] = a
            if k < n_c:
                still.append(ids[dc[:, -1] - r_max < u])
        todo = np.concatenate(still) if still else np.zeros(0, dtype=np.int64)
        k = min(2 * k, n_c)
    return best, arg


def _mesh_arrays(vertices, faces):
    v, f = _check_mesh(vertices, faces)
    A, B, C = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    edges = np.stack([np.linalg.norm(B - A, axis=1), np.linalg.norm(C - B, axis=1), np.linalg.norm(A - C, axis=1)])
    return v, f, A, B, C, edges


def points_to_mesh_distance(points, vertices, faces, return_closest: bool = False):
    """Exact unsigned distance (mm) from points to a triangle mesh.

    Args:
        points: ``(n, 3)``; vertices: ``(v, 3)``; faces: ``(m, 3)`` vertex indices.
        return_closest: also return the closest points on the mesh ``(n, 3)`` and the index of
            the closest triangle ``(n,)``.

    Returns:
        ``(n,)`` distances (and optionally the closest points and triangles).

    Each triangle is sampled (:func:`sample_mesh` with ``h`` = the median edge length), so
    every point of it lies within ``2 h / 3`` of one of its samples; the nearest samples (a
    KD-tree) give candidate triangles whose exact distances (Ericson 2005, §5.1.5) are
    certified by that bound (see :func:`_certified_nearest`): the result is exact, not a
    sampling approximation.
    """
    p = _check_points(points)
    v, f, A, B, C, edges = _mesh_arrays(vertices, faces)
    h = max(2.0 * float(np.median(edges)), 1e-9 * max(1.0, float(np.ptp(v))))
    longest = edges.max(axis=0)
    samples, _, owner = _sample_triangles(A, B, C, longest, h)
    # a sub-triangle's edges are <= longest / n, so each of its points lies within 2/3 of
    # its longest median (<= its longest edge) of its centroid
    n_sub = np.maximum(1, np.ceil(longest / h))
    radius = (2.0 / 3.0) * longest / n_sub * (1.0 + 1e-9) + 1e-12

    def exact(i, j):
        q = _closest_on_triangles(p[i], A[j], B[j], C[j])
        return np.sqrt(np.einsum("ij,ij->i", p[i] - q, p[i] - q))

    boxes = (np.minimum(np.minimum(A, B), C), np.maximum(np.maximum(A, B), C))
    d, tri = _certified_nearest(p, samples, owner, radius, exact, boxes)
    if not return_closest:
        return d
    q = _closest_on_triangles(p, A[tri], B[tri], C[tri])
    return d, q, tri


def points_to_polyline_distance(points, polyline, return_parameter: bool = False):
    """Exact distance (mm) from points ``(n, 3)`` to an open polyline ``(k, 3)``.

    With ``return_parameter`` also returns the arclength (mm from ``polyline[0]``) of the
    closest point on the polyline.
    """
    p = _check_points(points)
    P = _check_points(polyline, "polyline")
    if len(P) < 2:
        raise MetricError("a polyline needs at least two points")
    a, b = P[:-1], P[1:]
    L = np.linalg.norm(b - a, axis=1)
    arc = np.concatenate([[0.0], np.cumsum(L)])
    mid = 0.5 * (a + b)
    R = 0.5 * L * (1.0 + 1e-9) + 1e-12

    def exact(i, j):
        q = _closest_on_segments(p[i], a[j], b[j])
        return np.sqrt(np.einsum("ij,ij->i", p[i] - q, p[i] - q))

    d, seg = _certified_nearest(p, mid, np.arange(len(mid)), R, exact, (np.minimum(a, b), np.maximum(a, b)))
    if not return_parameter:
        return d
    q = _closest_on_segments(p, a[seg], b[seg])
    return d, arc[seg] + np.linalg.norm(q - a[seg], axis=1)


def _as_surface(x, spacing_mm):
    """(points, weights, mesh or None) of a surface given as points or (vertices, faces)."""
    if isinstance(x, (tuple, list)) and len(x) == 2 and np.asarray(x[1]).ndim == 2 and np.asarray(x[0]).ndim == 2:
        v, f = _check_mesh(*x)
        pts, w = sample_mesh(v, f, spacing_mm)
        return pts, w, (v, f)
    if hasattr(x, "points") and hasattr(x, "cells_dict"):  # a meshio.Mesh
        tri = x.cells_dict.get("triangle")
        if tri is None:
            raise MetricError("the meshio mesh has no triangle cells")
        return _as_surface((np.asarray(x.points)[:, :3], tri), spacing_mm)
    p = _check_points(x, "surface points")
    return p, np.ones(len(p)), None


def surface_distances(a, b, spacing_mm: float = 0.5) -> SurfaceDistances:
    """Symmetric distances between two surfaces, each given as a triangle mesh ``(vertices,
    faces)`` (or a ``meshio.Mesh``) or as a point set ``(n, 3)`` (mm).

    Meshes are sampled every ~``spacing_mm`` (area weights) and measured against the other
    surface exactly (point-to-triangle); a point set is measured point-to-triangle against a
    mesh, or nearest-point against another point set (then the sets should be dense).
    """
    pa, wa, ma = _as_surface(a, spacing_mm)
    pb, wb, mb = _as_surface(b, spacing_mm)
    dab = points_to_mesh_distance(pa, *mb) if mb is not None else cKDTree(pb).query(pa)[0]
    dba = points_to_mesh_distance(pb, *ma) if ma is not None else cKDTree(pa).query(pb)[0]
    return SurfaceDistances(dab, dba, wa, wb)


# =============================================================================================
# against the phantom's analytic truth
# =============================================================================================
_SEGMENTS = ("ascending", "arch", "descending")


@dataclasses.dataclass(frozen=True, eq=False)
class TruthDistances:
    """Distances of surface samples to the phantom's true lumen wall.

    Attributes:
        signed: ``(n,)`` signed distance in mm (negative inside the true lumen).
        s: ``(n,)`` arclength (mm) of each sample's closest true centerline point.
        segment: ``(n,)`` segment code (0 ascending, 1 arch, 2 descending).
        on_path: ``(n,)`` whether ``s`` lies on the truth's evaluated path.
        weights: ``(n,)`` sample weights (areas for mesh samples, else 1).
        path_range: the truth's ``(s_start, s_end)``.
    """

    signed: np.ndarray
    s: np.ndarray
    segment: np.ndarray
    on_path: np.ndarray
    weights: np.ndarray
    path_range: tuple[float, float]

    def coverage(self, tolerance_mm: float = 2.0, bin_mm: float = 1.0) -> float:
        """Fraction of the evaluated path (``bin_mm`` arclength bins) holding at least one
        sample within ``tolerance_mm`` of the true wall."""
        s0, s1 = self.path_range
        bins = np.arange(s0, s1 + bin_mm, bin_mm)
        ok = self.on_path & (np.abs(self.signed) < tolerance_mm)
        hit = np.histogram(self.s[ok], bins=bins)[0] > 0
        return float(hit.mean()) if hit.size else 0.0

    def summary(self, tolerance_mm: float = 2.0) -> dict[str, Any]:
        """``{"all": stats, "ascending": stats, "arch": stats, "descending": stats,
        "coverage": float, "off_path_fraction": float}`` with ``stats`` = mean, median, p95
        and max of ``|signed|`` (mm, weighted) and the sample count, on the evaluated path."""
        out: dict[str, Any] = {}

        def stats(sel):
            if not np.any(sel):
                return {"n": 0, "mean": None, "median": None, "p95": None, "max": None}
            d, w = np.abs(self.signed[sel]), self.weights[sel]
            return {
                "n": int(sel.sum()),
                "mean": float(np.average(d, weights=w)),
                "median": _weighted_percentile(d, w, 50.0),
                "p95": _weighted_percentile(d, w, 95.0),
                "max": float(d.max()),
            }

        out["all"] = stats(self.on_path)
        for k, name in enumerate(_SEGMENTS):
            out[name] = stats(self.on_path & (self.segment == k))
        out["coverage"] = self.coverage(tolerance_mm)
        out["off_path_fraction"] = float(1.0 - self.on_path.mean())
        return out


def distances_to_truth(surface, truth, spacing_mm: float = 0.5) -> TruthDistances:
    """Signed distances of a reconstructed surface to a phantom's true aortic wall.

    Args:
        surface: a triangle mesh ``(vertices, faces)``/``meshio.Mesh`` (sampled every
            ``spacing_mm``, area-weighted) or points ``(n, 3)`` in LPS mm.
        truth: a :class:`aortaiga.imaging.phantom.PhantomTruth` (anything with ``closest``,
            ``in_path`` and ``path_range``).
    """
    pts, w, _ = _as_surface(surface, spacing_mm)
    d, s, seg = truth.closest(pts)
    return TruthDistances(d, s, np.asarray(seg), truth.in_path(s), w, tuple(truth.path_range))


def centerline_distance(points, truth) -> dict[str, Any]:
    """Distance (mm) of centerline points ``(n, 3)`` to the true centerline polyline, over the
    points whose closest true point lies on the evaluated path: ``{"mean", "median", "max",
    "n", "distances"}``."""
    p = _check_points(points, "centerline points")
    d, s = points_to_polyline_distance(p, truth.aorta.points, return_parameter=True)
    sel = truth.in_path(s)
    if not np.any(sel):
        raise EmptyMaskError("no centerline point lies along the truth's evaluated path")
    dd = d[sel]
    return {"mean": float(dd.mean()), "median": float(np.median(dd)), "max": float(dd.max()), "n": int(sel.sum()), "distances": dd}


# =============================================================================================
# the quality of a reconstruction (report.json's "quality" and "truth")
# =============================================================================================
class SectionPlane(NamedTuple):
    """A section's plane: ``centre`` ``(3,)`` LPS mm and the in-plane unit axes ``e1``, ``e2``
    ``(3,)`` (the first two columns of the section's frame)."""

    centre: np.ndarray
    e1: np.ndarray
    e2: np.ndarray


class PlaneGrid(NamedTuple):
    """A square pixel grid about a plane's centre: pixels of ``pixel_mm``, ``half_mm`` from the
    centre to each side."""

    pixel_mm: float
    half_mm: float


class PlaneCurves(NamedTuple):
    """Curves where a surface meets the section planes: ``points`` ``(S, n_u, 3)`` LPS mm and
    ``valid`` ``(S, n_u)`` bool (see :func:`aortaiga.pipeline.plane_sections`)."""

    points: np.ndarray
    valid: np.ndarray


def distance_stats(d) -> dict:
    """``{"mean", "median", "p95", "max", "n"}`` of ``|d|`` (mm); ``None`` entries when empty."""
    d = np.abs(np.asarray(d, dtype=np.float64))
    if d.size == 0:
        return {"mean": None, "median": None, "p95": None, "max": None, "n": 0}
    return {"mean": float(d.mean()), "median": float(np.median(d)), "p95": float(np.percentile(d, 95)),
            "max": float(d.max()), "n": int(d.size)}


def inside_polygon(poly, xy) -> np.ndarray:
    """Even-odd point-in-polygon test of the points ``xy (M, 2)`` for the closed polygon
    ``poly (V, 2)``, in plane coordinates centred near the polygon's middle: ``(M,)`` bool.

    The exact test (:func:`skimage.measure.points_in_poly`) costs O(V) per point; it is run
    only for points in the annulus that can contain the boundary: a point nearer the origin
    than the boundary's nearest edge has the origin's status, and one beyond the farthest
    vertex is outside.
    """
    a, b = poly, np.roll(poly, -1, axis=0)
    ab = b - a
    L2 = np.einsum("ij,ij->i", ab, ab)
    t = np.clip(np.einsum("ij,ij->i", -a, ab) / np.where(L2 > 0, L2, 1.0), 0.0, 1.0)
    r_in = float(np.min(np.linalg.norm(a + t[:, None] * ab, axis=1)))  # origin -> boundary
    r_out = float(np.max(np.linalg.norm(poly, axis=1)))
    r = np.hypot(xy[:, 0], xy[:, 1])
    inner = r < r_in * (1.0 - 1e-9)
    outer = r > r_out * (1.0 + 1e-9)
    out = np.zeros(len(xy), dtype=bool)
    if np.any(inner):
        out[inner] = bool(points_in_poly(np.zeros((1, 2)), poly)[0])
    band = ~(inner | outer)
    out[band] = points_in_poly(xy[band], poly)
    return out


def section_overlap(curve_points, valid, plane: SectionPlane, reference_fn, grid: PlaneGrid,
                    band_mm: float | None = None) -> Confusion:
    """Confusion counts of the region bounded by one section curve (``curve_points (n_u, 3)``
    LPS mm, where ``valid (n_u,)``) against a reference region ``reference_fn(points (M, 3))
    -> bool (M,)`` on the pixel grid ``grid`` in the section's ``plane``.

    With ``band_mm``, ``reference_fn`` (an expensive exact test) is evaluated only within
    ``band_mm`` of the curve and on every 7th pixel elsewhere; away from the band the reference
    is taken to agree with the curve, and if any of those checked pixels disagrees the whole
    grid is evaluated (so the shortcut can never hide an error).
    """
    centre, e1, e2 = plane
    q = curve_points[valid] - centre
    poly = np.stack([q @ e1, q @ e2], axis=1)
    n = int(np.ceil(2 * grid.half_mm / grid.pixel_mm))
    ax = (np.arange(n) + 0.5) * grid.pixel_mm - grid.half_mm
    X, Y = np.meshgrid(ax, ax, indexing="ij")
    xy = np.stack([X.ravel(), Y.ravel()], axis=1)
    ours = inside_polygon(poly, xy)
    pts3 = centre + xy[:, :1] * e1 + xy[:, 1:] * e2
    if band_mm is None:
        ref = reference_fn(pts3)
    else:
        dense = np.concatenate([poly, 0.5 * (poly + np.roll(poly, -1, axis=0))])
        near = cKDTree(dense).query(xy, distance_upper_bound=band_mm)[0] < band_mm
        probe = near | (np.arange(len(xy)) % 7 == 0)
        ref = ours.copy()
        ref[probe] = reference_fn(pts3[probe])
        if np.any(ref[probe & ~near] != ours[probe & ~near]):
            ref = reference_fn(pts3)
    return confusion(ours, ref)


def confusion_summary(counts: Sequence[Confusion], segments) -> dict:
    """Pooled and worst sensitivity, precision and accuracy of per-section ``counts``, over all
    sections and per segment (``segments``: one name per section)."""
    c = np.asarray([[k.tp, k.fp, k.fn, k.tn] for k in counts], dtype=np.float64).reshape(-1, 4)
    seg = np.asarray(segments)

    def stats(sel):
        # The reference's accuracy counts no true negatives (the region is the union of the two
        # areas), so it equals the Jaccard index: TP / (TP + FP + FN); see the module docstring.
        tp, fp, fn, tn = c[sel].T
        sens = tp / np.maximum(tp + fn, 1)
        prec = tp / np.maximum(tp + fp, 1)
        acc = tp / np.maximum(tp + fp + fn, 1)
        T = c[sel].sum(axis=0)
        return {
            "sensitivity": float(T[0] / max(T[0] + T[2], 1)),
            "precision": float(T[0] / max(T[0] + T[1], 1)),
            "accuracy": float(T[0] / max(T[0] + T[1] + T[2], 1)),
            "sensitivity_min": float(sens.min()) if sens.size else None,
            "precision_min": float(prec.min()) if prec.size else None,
            "accuracy_min": float(acc.min()) if acc.size else None,
            "sections": int(sel.sum()),
        }

    out = {"all": stats(np.ones(len(c), bool))}
    for name in _SEGMENTS:
        sel = seg == name
        if np.any(sel):
            out[name] = stats(sel)
    return out


def surface_regularity(samples, centerline) -> dict:
    """Regularity of a lofted surface from its samples (``samples.S``, ``samples.Su``,
    ``samples.Sv``: points and first derivatives ``(n_u, n_v, 3)``): min |S_u x S_v| relative to
    its median, and whether the normals point consistently outward (away from the centerline)."""
    S = samples.S
    cross = np.cross(samples.Su, samples.Sv)
    jac = np.linalg.norm(cross, axis=-1)
    med = float(np.median(jac))
    # Outward: the normal points away from the closest centerline point.
    c = centerline.closest_points(S.reshape(-1, 3)).reshape(S.shape)
    outward = np.einsum("...k,...k->...", cross, S - c)
    frac_out = float(np.mean(outward > 0))
    rel = float(jac.min() / med) if med > 0 else 0.0
    return {
        "min_jacobian_relative": rel,
        "median_jacobian_mm2": med,
        "normals_outward_fraction": frac_out,
        # A fold or a collapsed patch shows as a tiny |S_u x S_v| or as normals that flip.
        "regular": bool(rel > 1e-3 and (frac_out > 0.999 or frac_out < 0.001)),
        "normals_orientation": "outward" if frac_out >= 0.5 else "inward",
        "samples": int(jac.size),
    }


def grid_mesh(S) -> tuple[np.ndarray, np.ndarray]:
    """Triangles of a surface sample grid ``(n_u, n_v, 3)``, periodic in u: ``(V, F)``."""
    n_u, n_v = S.shape[:2]
    i, j = np.meshgrid(np.arange(n_u), np.arange(n_v - 1), indexing="ij")
    a = i * n_v + j
    b = ((i + 1) % n_u) * n_v + j
    F = np.concatenate([np.stack([a, b, b + 1], -1).reshape(-1, 3), np.stack([a, b + 1, a + 1], -1).reshape(-1, 3)])
    return S.reshape(-1, 3), F


def _mask_lookup(mask, affine):
    """``points (M, 3) LPS mm -> (M,) bool``: the nearest voxel of ``mask`` (floor(x + 1/2), as
    order-0 interpolation), False outside the volume; a direct lookup, without converting a
    large mask to float."""
    inv = np.linalg.inv(affine)
    shape = np.asarray(mask.shape)

    def in_mask(p):
        idx = np.floor(p @ inv[:3, :3].T + inv[:3, 3] + 0.5).astype(np.intp)
        inside = np.all((idx >= 0) & (idx < shape), axis=1)
        out = np.zeros(len(p), dtype=bool)
        out[inside] = mask[tuple(idx[inside].T)]
        return out

    return in_mask


def _segment_diameters(sections) -> dict:
    """Mean and largest section diameters and areas per segment."""
    seg = np.asarray(sections.segments)
    diam = {}
    for name in _SEGMENTS:
        sel = seg == name
        if np.any(sel):
            diam[name] = {
                "d_min_mm_mean": float(np.mean(sections.d_min_mm[sel])),
                "d_max_mm_mean": float(np.mean(sections.d_max_mm[sel])),
                "d_max_mm_max": float(np.max(sections.d_max_mm[sel])),
                "area_mm2_mean": float(np.mean(sections.areas_mm2[sel])),
                "sections": int(sel.sum()),
            }
    return diam


def sections_against_mask(curves: PlaneCurves, sections, axial, mask) -> dict:
    """Sensitivity / precision / accuracy of the surface's plane sections against the
    segmentation ``mask`` on the grid of ``axial`` (the reference's Table: B-spline sections vs
    voxel contours), on a plane grid of a quarter of the finest voxel spacing (at most 200 x 200
    samples per section)."""
    frames = np.asarray(sections.frames)
    in_mask = _mask_lookup(mask, axial.affine)
    counts = []
    for i in range(len(sections)):
        half = 0.75 * float(sections.d_max_mm[i]) + 2 * float(axial.spacing.max())
        pixel = max(float(axial.spacing.min()) / 4.0, 2 * half / 200.0)
        plane = SectionPlane(sections.centres[i], frames[i, :, 0], frames[i, :, 1])
        counts.append(section_overlap(curves.points[i], curves.valid[i], plane, in_mask, PlaneGrid(pixel, half)))
    return confusion_summary(counts, sections.segments)


def segment_masks(truth, s, code) -> dict:
    """``{name: mask}`` of samples per segment; with a truth that knows its aortic root
    (``root_range``: valve plane to the sinotubular junction) the root is its own entry and the
    ascending aorta starts above it."""
    out = {name: np.asarray(code) == k for k, name in enumerate(_SEGMENTS)}
    root = getattr(truth, "root_range", None)
    if root is not None:
        in_root = (np.asarray(s) >= root[0]) & (np.asarray(s) < root[1])
        out = {"root": out["ascending"] & in_root, "ascending": out["ascending"] & ~in_root,
               "arch": out["arch"], "descending": out["descending"]}
    return out


def wall_coverage(truth, samples, tolerance_mm: float) -> dict:
    """Area fraction of the true aortic wall on the evaluated path (branches left out) within
    ``tolerance_mm`` of the surface sampled by ``samples.S`` ``(n_u, n_v, 3)``, overall and per
    segment."""
    pts, w, s, seg = truth.wall_samples()
    V, F = grid_mesh(np.asarray(samples.S))
    d = points_to_mesh_distance(pts, V, F)
    hit = d <= tolerance_mm
    out = {"all": float(np.sum(w * hit) / np.sum(w))}
    for name, m in segment_masks(truth, s, seg).items():
        out[name] = float(np.sum(w[m] * hit[m]) / np.sum(w[m])) if np.any(m) else None
    return out


def lofted_truth(truth, points) -> dict:
    """Distances of the lofted surface's sample ``points (n, 3)`` to the truth (before the fit
    to the image), overall and per segment, on the same sample grid as the final surface's."""
    d, s, code = truth.closest(points)
    on = truth.in_path(s)
    dd = np.abs(d[on])
    out = {"surface_median_mm": float(np.median(dd)) if dd.size else None,
           "surface_p95_mm": float(np.percentile(dd, 95)) if dd.size else None, "surface_by_segment_mm": {}}
    for name, m in segment_masks(truth, s, code).items():
        if np.any(on & m):
            out["surface_by_segment_mm"][name] = distance_stats(d[on & m])
    return out


def reconstruction_quality(samples, curves: PlaneCurves, centerline, sections, mesh, axial, mask,
                           sagittal_check: dict) -> dict:
    """The quality section of a reconstruction's report.

    Args:
        samples: surface samples (``points`` ``(n, 3)``, ``S``/``Su``/``Sv`` ``(n_u, n_v, 3)``).
        curves: the surface's plane sections (:class:`PlaneCurves`).
        centerline: the fitted centerline (``closest_points``; :mod:`aortaiga.geometry`).
        sections: the sampled sections (:class:`aortaiga.geometry.Sections`).
        mesh: the marching-cubes lumen ``(vertices (V, 3), faces (F, 3))``.
        axial, mask: the axial stack (``affine``, ``spacing``) and the segmentation on its grid.
        sagittal_check: the centerline against the one of sagittal reformats, as the reference
            matches them (:func:`aortaiga.geometry.reformat.sagittal_check`'s summary, or
            ``{"error": why}``).
    """
    vertices, faces = mesh
    q = {}
    q["nurbs_to_marching_cubes_mm"] = distance_stats(points_to_mesh_distance(samples.points, vertices, faces))
    q["surface"] = surface_regularity(samples, centerline)
    q["sections_vs_segmentation"] = sections_against_mask(curves, sections, axial, mask)
    q["plane_section_valid_fraction"] = float(curves.valid.mean())
    q["sagittal_centerline_check_mm"] = sagittal_check
    q["diameters"] = _segment_diameters(sections)
    return q


def _truth_surface(truth, points) -> dict:
    """Surface distance to the truth (median/p95/max, per segment) and the fraction of the
    evaluated path (1 mm bins) that the surface reaches."""
    d, s, code = truth.closest(points)
    on_path = truth.in_path(s)
    out = {}
    dd = np.abs(d[on_path])
    out["surface_median_mm"] = float(np.median(dd)) if dd.size else None
    out["surface_p95_mm"] = float(np.percentile(dd, 95)) if dd.size else None
    out["surface_max_mm"] = float(dd.max()) if dd.size else None
    per = {}
    for name, m in segment_masks(truth, s, code).items():
        sel = on_path & m
        if np.any(sel):
            per[name] = distance_stats(d[sel])
    out["surface_by_segment_mm"] = per
    s0, s1 = truth.path_range
    bins = np.arange(s0, s1 + 1.0, 1.0)
    hit = np.histogram(s[on_path & (np.abs(d) < 2.0)], bins=bins)[0] > 0
    out["path_coverage"] = float(hit.mean()) if hit.size else 0.0
    return out


def _truth_centerline(truth, centerline, inside) -> dict:
    """The centerline's samples against the true centerline on the path, and the fraction of
    the whole centerline (path or not) inside the true lumen."""
    cs = np.linspace(0.0, centerline.length_mm, max(100, int(centerline.length_mm)))
    cp = centerline.points(cs)
    _, s_true, _ = truth.closest(cp)
    sel = truth.in_path(s_true)
    cl_err = np.linalg.norm(cp - truth.aorta.point_at(s_true), axis=1)[sel]
    return {"centerline_mean_mm": float(cl_err.mean()) if cl_err.size else None,
            "centerline_max_mm": float(cl_err.max()) if cl_err.size else None,
            "centerline_inside_lumen": float(np.mean(inside(cp)))}


def _truth_sections(truth, curves: PlaneCurves, sections, inside) -> dict:
    """The sections' diameters against the true diameter at the same place, and the surface's
    plane sections against the true lumen (sensitivity / precision)."""
    _, s_sec, _ = truth.closest(np.asarray(sections.centres))
    sel = truth.in_path(s_sec)
    D = truth.aorta.diameter_at(s_sec)
    err = 0.5 * (np.abs(sections.d_min_mm - D) + np.abs(sections.d_max_mm - D))
    out = {"diameter_mean_error_mm": float(err[sel].mean()) if np.any(sel) else None}
    frames = np.asarray(sections.frames)
    counts = []
    for i in np.flatnonzero(sel):
        half = 0.75 * float(sections.d_max_mm[i]) + 3.0
        plane = SectionPlane(sections.centres[i], frames[i, :, 0], frames[i, :, 1])
        counts.append(section_overlap(curves.points[i], curves.valid[i], plane, inside, PlaneGrid(0.2, half),
                                      band_mm=1.0))
    out["sections_vs_truth"] = confusion_summary(counts, np.asarray(sections.segments)[sel]) if counts else {}
    return out


def truth_metrics(truth, samples, curves: PlaneCurves, centerline, sections) -> dict:
    """Errors of a reconstruction against an analytic phantom (``truth``:
    :class:`aortaiga.imaging.phantom.PhantomTruth`): surface distance (median/p95/max, per
    segment), coverage of the evaluated path, centerline distance, diameter error, sensitivity /
    precision of the plane sections against the true lumen, and (where the truth has wall
    samples) the wall's coverage within 1.5 mm."""
    inside = getattr(truth, "inside", None) or (lambda p: truth.signed_distance(p) < 0)
    out = _truth_surface(truth, samples.points)
    out.update(_truth_centerline(truth, centerline, inside))
    out.update(_truth_sections(truth, curves, sections, inside))
    if hasattr(truth, "wall_samples"):
        out["wall_within_1_5mm"] = wall_coverage(truth, samples, 1.5)
    return out
