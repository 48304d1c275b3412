"""Per-slice segmentation of a vessel cross-section (the reference's §3.3.3 and §4.1.2):
Canny edges, edge linking that closes small gaps, seeded region growing inside the closed
contour from an inner point, and the properties of the resulting cross-section.

Plain numpy arrays in, plain arrays out (scikit-image style). A 2D slice is indexed
``image[row, col]``; a seed or centroid is ``(row, col)`` in (fractional) pixel indices; a
``spacing`` is ``(row_mm, col_mm)``, the length in mm of one step along each axis, so that
areas (mm^2) and diameters (mm) are right for anisotropic pixels.

Pipeline (reference Fig. 4.9)::

    edges = canny_edges(img)                       # Canny 1986, thresholds from the noise level
    edges = link_edges(edges, img)                 # bridge + gradient-similarity linking
    region = fill_from_seed(edges, seed_rc)        # region growing inside the closed contour
    props = section_properties(region, spacing)    # centroid, area, two diameters
"""

from __future__ import annotations

import dataclasses

import numpy as np
import numpy.typing as npt
from jaxtyping import Bool, Float, Real
from scipy import ndimage

from ..errors import InputError, SeedError, SegmentationError

__all__ = [
    "SectionProperties",
    "gradient",
    "canny_edges",
    "bridge_gaps",
    "link_edges",
    "fill_from_seed",
    "region_grow",
    "section_properties",
    "segment_cross_section",
]


def _as_slice(image, name="image") -> np.ndarray:
    arr = np.asarray(image)
    if arr.ndim != 2 or min(arr.shape) < 3:
        raise InputError(f"{name} must be a 2D slice of at least 3 x 3 pixels, got shape {arr.shape}")
    if not np.issubdtype(arr.dtype, np.number) and arr.dtype != bool:
        raise InputError(f"{name} must be numeric, got dtype {arr.dtype}")
    arr = arr.astype(np.float64)
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name} holds NaN or infinite values")
    return arr


def _seed_pixel(seed_rc, shape) -> tuple[int, int]:
    s = np.asarray(seed_rc, dtype=np.float64).reshape(-1)
    if s.shape != (2,) or not np.all(np.isfinite(s)):
        raise SeedError(f"a seed is a (row, col) pair of finite numbers, got {seed_rc!r}")
    r, c = (int(round(v)) for v in s)
    if not (0 <= r < shape[0] and 0 <= c < shape[1]):
        raise SeedError(
            f"seed (row {s[0]:.1f}, col {s[1]:.1f}) lies outside the {shape[0]} x {shape[1]} slice; "
            "give a point inside the vessel"
        )
    return r, c


def gradient(image, sigma: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Gradient magnitude and direction of the Gaussian-smoothed slice (derivative-of-Gaussian
    filters, per pixel step).

    Returns:
        ``(magnitude, angle)``, both of the slice's shape; ``angle`` in radians in
        ``(-pi, pi]``, measured from the +col axis towards +row.
    """
    arr = _as_slice(image)
    g_r = ndimage.gaussian_filter(arr, sigma, order=(1, 0))
    g_c = ndimage.gaussian_filter(arr, sigma, order=(0, 1))
    return np.hypot(g_r, g_c), np.arctan2(g_r, g_c)


def _noise_gradient_scale(magnitude: np.ndarray) -> float:
    """Scale of the gradient magnitude produced by noise alone.

    Most pixels of a medical slice lie in flat regions, where the smoothed gradient is noise: a
    2D Gaussian gradient vector with per-component std s has a Rayleigh magnitude whose median
    is ``s * sqrt(2 ln 2)``; the median of all magnitudes therefore estimates ``s`` robustly.
    """
    return float(np.median(magnitude)) / np.sqrt(2.0 * np.log(2.0))


def canny_edges(
    image: Real[npt.ArrayLike, "rows cols"],
    sigma: float = 1.0,
    low_threshold: float | None = None,
    high_threshold: float | None = None,
    mask: Bool[npt.ArrayLike, "rows cols"] | None = None,
) -> Bool[np.ndarray, "rows cols"]:
    """Canny edges (Canny 1986: Gaussian smoothing, gradient, non-maximum suppression,
    hysteresis) via :func:`skimage.feature.canny`.

    Args:
        image: 2D slice.
        sigma: Gaussian smoothing in pixels.
        low_threshold, high_threshold: hysteresis thresholds on the gradient magnitude (in
            intensity per pixel, as scikit-image computes it). Default: derived from the slice,
            ``high = max(4 s, 0.05 * G_99)`` and ``low = high / 2``, with ``s`` the noise scale of
            the gradient (see :func:`_noise_gradient_scale`) and ``G_99`` the 99th percentile of
            the gradient magnitude (so a noise-free image still gets a non-zero threshold).
        mask: optional boolean array: edges only where True.

    Returns:
        boolean edge map of the slice's shape (one pixel thin).
    """
    from skimage.feature import canny
    from skimage.filters import sobel

    arr = _as_slice(image)
    if high_threshold is None or low_threshold is None:
        # skimage.canny measures the gradient with Sobel on the smoothed image: use the same.
        mag = np.hypot(
            sobel(ndimage.gaussian_filter(arr, sigma), axis=0),
            sobel(ndimage.gaussian_filter(arr, sigma), axis=1),
        )
        # skimage's sobel is normalised by 1/4 per axis; canny uses ndi.sobel (unnormalised).
        mag *= 4.0
        high = max(4.0 * _noise_gradient_scale(mag), 0.05 * float(np.percentile(mag, 99)))
        if high_threshold is None:
            high_threshold = high
        if low_threshold is None:
            low_threshold = 0.5 * high_threshold
    if not (0 <= low_threshold <= high_threshold):
        raise InputError(f"need 0 <= low_threshold <= high_threshold, got {low_threshold}, {high_threshold}")
    return canny(
        arr,
        sigma=sigma,
        low_threshold=low_threshold,
        high_threshold=high_threshold,
        mask=None if mask is None else np.asarray(mask, bool),
    )


# Lookup table for the bridge rule: for each of the 256 configurations of the 8-neighbourhood,
# how many 8-connected groups its set pixels form (the centre excluded). A background pixel is
# set when it has >= 2 such groups: it joins edge pieces that do not touch each other.
_RING = [(-1, -1), (-1, 0), (-1, 1), (0, 1), (1, 1), (1, 0), (1, -1), (0, -1)]


def _ring_groups(code: int) -> int:
    on = [i for i in range(8) if code >> i & 1]
    parent = {i: i for i in on}

    def find(i):
        while parent[i] != i:
            i = parent[i]
        return i

    for a in on:
        for b in on:
            if a < b:
                da = _RING[a]
                db = _RING[b]
                if max(abs(da[0] - db[0]), abs(da[1] - db[1])) == 1:
                    parent[find(a)] = find(b)
    return len({find(i) for i in on})


_BRIDGE_LUT = np.array([_ring_groups(c) >= 2 for c in range(256)], dtype=bool)
_RING_WEIGHTS = np.zeros((3, 3), dtype=np.int64)
for _i, (_dr, _dc) in enumerate(_RING):
    _RING_WEIGHTS[1 + _dr, 1 + _dc] = 1 << _i


def bridge_gaps(edges: Bool[npt.ArrayLike, "rows cols"]) -> Bool[np.ndarray, "rows cols"]:
    """The reference's bridging rule (§3.3.3.2, like MATLAB ``bwmorph(.., 'bridge')``): set a
    0-pixel to 1 when its 8 neighbours hold two or more edge pieces that are not connected to
    each other, e.g. ``[[1,0,0],[1,0,1],[0,0,1]] -> centre set``.

    Returns:
        boolean array, ``edges`` plus the bridging pixels (one pass).
    """
    e = np.asarray(edges, dtype=bool)
    if e.ndim != 2:
        raise InputError(f"edges must be a 2D boolean map, got shape {e.shape}")
    # correlate: the neighbour at offset (dr, dc) contributes weight W[1+dr, 1+dc].
    code = ndimage.correlate(e.astype(np.int64), _RING_WEIGHTS, mode="constant", cval=0)
    return e | (~e & _BRIDGE_LUT[code])


def _endpoints(edges: np.ndarray) -> np.ndarray:
    """Edge pixels with exactly one 8-neighbour on the edge map: ``(K, 2)`` (row, col)."""
    n = ndimage.convolve(edges.astype(np.int64), np.ones((3, 3), np.int64), mode="constant") - 1
    return np.argwhere(edges & (n == 1))


def link_edges(
    edges: Bool[npt.ArrayLike, "rows cols"],
    image: Real[npt.ArrayLike, "rows cols"] | None = None,
    sigma: float = 1.0,
    max_gap: float = 4.0,
    magnitude_tolerance: float = 0.5,
    angle_tolerance: float = np.pi / 4,
) -> Bool[np.ndarray, "rows cols"]:
    """Close small gaps of an edge map (reference §3.3.3.2 and Fig. 4.7).

    1. :func:`bridge_gaps` (one-pixel gaps between pieces that nearly touch).
    2. Endpoint linking by gradient similarity: every end of an edge chain is joined by a
       straight segment to the nearest edge pixel of *another* chain within ``max_gap`` pixels
       whose gradient is similar: ``|G(p) - G(q)| <= magnitude_tolerance * max(G(p), G(q))``
       and ``|angle(p) - angle(q)| <= angle_tolerance`` (Gonzalez & Woods, local processing).
       Without ``image`` only step 1 is done.

    Args:
        edges: 2D boolean edge map (e.g. from :func:`canny_edges`).
        image: the slice the edges came from (for the gradient), or None.
        sigma: smoothing of the gradient in pixels (use Canny's).
        max_gap: longest gap to close, in pixels.
        magnitude_tolerance: relative tolerance on the gradient magnitude.
        angle_tolerance: tolerance on the gradient direction, radians.

    Returns:
        boolean edge map with the gaps closed.
    """
    from scipy.spatial import cKDTree
    from skimage.draw import line

    e = bridge_gaps(edges)
    if image is None:
        return e
    arr = _as_slice(image)
    if arr.shape != e.shape:
        raise InputError(f"image shape {arr.shape} differs from the edge map's {e.shape}")
    mag, ang = gradient(arr, sigma)
    ends = _endpoints(e)
    if len(ends) == 0:
        return e
    labels, _ = ndimage.label(e, structure=np.ones((3, 3)))
    pix = np.argwhere(e)
    tree = cKDTree(pix)
    out = e.copy()
    for r, c in ends:
        own = labels[r, c]
        best, best_d = None, np.inf
        for j in tree.query_ball_point((r, c), max_gap):
            q = pix[j]
            if labels[q[0], q[1]] == own:
                continue
            d = float(np.hypot(q[0] - r, q[1] - c))
            if d >= best_d:
                continue
            m1, m2 = mag[r, c], mag[q[0], q[1]]
            if abs(m1 - m2) > magnitude_tolerance * max(m1, m2):
                continue
            da = abs((ang[r, c] - ang[q[0], q[1]] + np.pi) % (2 * np.pi) - np.pi)
            if da > angle_tolerance:
                continue
            best, best_d = q, d
        if best is not None:
            rr, cc = line(int(r), int(c), int(best[0]), int(best[1]))
            out[rr, cc] = True
    return out


def fill_from_seed(
    edges: Bool[npt.ArrayLike, "rows cols"],
    seed_rc: Real[npt.ArrayLike, " 2"],
    include_contour: bool = True,
) -> Bool[np.ndarray, "rows cols"]:
    """Seeded region growing inside a closed contour (reference §4.1.2): the 4-connected region
    of non-edge pixels that contains the seed, plus (by default) the contour pixels that bound it.

    Raises:
        SeedError: the seed lies on an edge pixel or outside the slice.
        SegmentationError: the region reaches the slice border (the contour is open).
    """
    e = np.asarray(edges, dtype=bool)
    if e.ndim != 2:
        raise InputError(f"edges must be a 2D boolean map, got shape {e.shape}")
    r, c = _seed_pixel(seed_rc, e.shape)
    if e[r, c]:
        raise SeedError(f"seed (row {r}, col {c}) lies on an edge pixel; give a point inside the contour")
    labels, _ = ndimage.label(~e)  # 4-connectivity: an 8-connected contour is closed for it
    region = labels == labels[r, c]
    if region[0].any() or region[-1].any() or region[:, 0].any() or region[:, -1].any():
        raise SegmentationError(
            "the region grown from the seed reaches the slice border: the contour around the seed is "
            "not closed (increase max_gap of link_edges, or smooth more)"
        )
    if include_contour:
        region |= ndimage.binary_dilation(region, structure=np.ones((3, 3))) & e
    return region


def region_grow(
    image: Real[npt.ArrayLike, " *shape"],
    seed_rc: Real[npt.ArrayLike, " ndim"],
    low: float,
    high: float = np.inf,
    connectivity: int = 1,
) -> Bool[np.ndarray, " *shape"]:
    """Seeded region growing on intensities (reference §3.3.3.3): the connected set of pixels
    with ``low <= image <= high`` that contains the seed (4-connected for ``connectivity=1``,
    8-connected for 2). Works on 2D or 3D arrays (seed of matching length).

    Raises:
        SeedError: the seed is outside the array or its intensity is outside ``[low, high]``.
    """
    arr = np.asarray(image, dtype=np.float64)
    s = np.asarray(seed_rc, dtype=np.float64).reshape(-1)
    if s.shape != (arr.ndim,):
        raise SeedError(f"the seed needs {arr.ndim} coordinates, got {seed_rc!r}")
    idx = tuple(int(round(v)) for v in s)
    if not all(0 <= i < n for i, n in zip(idx, arr.shape)):
        raise SeedError(f"seed {idx} lies outside the array of shape {arr.shape}")
    if not (low <= arr[idx] <= high):
        raise SeedError(
            f"the seed's intensity {arr[idx]:.4g} is outside [{low:.4g}, {high:.4g}]: it is not in the "
            "bright region; move the seed into the vessel"
        )
    inside = (arr >= low) & (arr <= high)
    structure = ndimage.generate_binary_structure(arr.ndim, connectivity)
    labels, _ = ndimage.label(inside, structure=structure)
    return labels == labels[idx]


@dataclasses.dataclass(frozen=True)
class SectionProperties:
    """Geometry of one binary cross-section.

    Attributes:
        centroid_rc: ``(2,)`` centroid in fractional pixel indices ``(row, col)``.
        area_mm2: area, ``n_pixels * row_mm * col_mm``.
        d_min_mm, d_max_mm: minor and major axis lengths (mm) of the ellipse with the same
            second moments as the region (the pixels' own extent included), so a digitised disc
            of diameter D gives ~D for both.
        orientation: angle (radians) of the major axis from the +col axis towards +row.
        solidity: area / convex-hull area (1 for convex sections; low for open/kinked ones).
        n_pixels: number of pixels.
    """

    centroid_rc: Float[np.ndarray, " 2"]
    area_mm2: float
    d_min_mm: float
    d_max_mm: float
    orientation: float
    solidity: float
    n_pixels: int


def _solidity(mask: np.ndarray) -> float:
    """Pixel count / area of the convex hull of the pixel centres, at most 1 (~1 for a
    digitised convex region; two touching discs give ~0.8)."""
    from scipy.spatial import ConvexHull, QhullError

    edge = mask & ~ndimage.binary_erosion(mask)
    pts = np.argwhere(edge).astype(np.float64)
    if len(pts) < 3:
        return 1.0
    try:
        hull = ConvexHull(pts)
    except QhullError:
        return 1.0
    # Pick's theorem: lattice points in a lattice polygon = area + perimeter/2 + 1.
    lattice = hull.volume + 0.5 * hull.area + 1.0
    return float(min(1.0, mask.sum() / lattice))


def section_properties(
    mask: Bool[npt.ArrayLike, "rows cols"], spacing: Float[npt.ArrayLike, " 2"] = (1.0, 1.0)
) -> SectionProperties:
    """Centroid, area and the two diameters of a binary cross-section (mm with ``spacing``).

    Raises:
        SegmentationError: the mask is empty.
    """
    m = np.asarray(mask, dtype=bool)
    if m.ndim != 2:
        raise InputError(f"a cross-section mask is 2D, got shape {m.shape}")
    sp = np.asarray(spacing, dtype=np.float64).reshape(-1)
    if sp.shape != (2,) or not np.all(sp > 0):
        raise InputError(f"spacing must be two positive numbers (row_mm, col_mm), got {spacing!r}")
    pts = np.argwhere(m).astype(np.float64)
    if len(pts) == 0:
        raise SegmentationError("the cross-section is empty")
    centroid = pts.mean(axis=0)
    mm = (pts - centroid) * sp
    cov = mm.T @ mm / len(pts) + np.diag(sp**2 / 12.0)  # + each pixel's own uniform spread
    evals, evecs = np.linalg.eigh(cov)
    d_min, d_max = 4.0 * np.sqrt(np.maximum(evals, 0.0))
    major = evecs[:, 1]
    orientation = float(np.arctan2(major[0], major[1]))
    solidity = _solidity(m)
    return SectionProperties(
        centroid_rc=centroid,
        area_mm2=float(len(pts) * sp[0] * sp[1]),
        d_min_mm=float(d_min),
        d_max_mm=float(d_max),
        orientation=orientation,
        solidity=solidity,
        n_pixels=int(len(pts)),
    )


def segment_cross_section(
    image: Real[npt.ArrayLike, "rows cols"],
    seed_rc: Real[npt.ArrayLike, " 2"],
    spacing: Float[npt.ArrayLike, " 2"] = (1.0, 1.0),
    sigma: float = 1.0,
    max_gap: float = 4.0,
) -> tuple[Bool[np.ndarray, "rows cols"], SectionProperties]:

    """The reference's per-slice pipeline: Canny -> edge linking -> region growing inside the
    closed contour from ``seed_rc`` -> properties.

    Returns:
        ``(mask, properties)``: boolean cross-section of the slice's shape and its
        :class:`SectionProperties`.

    Raises:
        SeedError, SegmentationError: see :func:`fill_from_seed`.
    """
    arr = _as_slice(image)
    edges = canny_edges(arr, sigma=sigma)
    edges = link_edges(edges, arr, sigma=sigma, max_gap=max_gap)
    region = fill_from_seed(edges, seed_rc)
    return region, section_properties(region, spacing)
