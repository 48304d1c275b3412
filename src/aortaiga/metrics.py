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
from typing import Any

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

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
