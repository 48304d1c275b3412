"""Sub-voxel lumen surfaces (marching cubes on the intensities) and mesh files.

The reference (§4.1.4) runs marching cubes on its binary mask at iso-value 1, so its surface
sits on voxel faces (errors up to half a voxel). Here marching cubes (Lorensen & Cline 1987,
:func:`skimage.measure.marching_cubes`, Lewiner et al. 2003 tables) runs on the *intensity*
image at the lumen iso-level, the midpoint between lumen and background, where partial volume
puts the wall; other bright structures are excluded by restricting the field to the mask's
neighbourhood. Vertices are in LPS mm; faces are oriented with outward normals.
"""

from __future__ import annotations

import os

import numpy as np
import numpy.typing as npt
from jaxtyping import Bool, Float, Int, Real
from scipy import ndimage

from .. import _levels
from .._atomic import atomic_path
from ..errors import InputError, SegmentationError
from .volume import Volume

__all__ = ["lumen_surface", "estimate_lumen_level", "write_mesh", "mesh_signed_volume"]


def estimate_lumen_level(
    image: Real[np.ndarray, " *shape"],
    mask: Bool[npt.ArrayLike, " *shape"],
) -> float:
    """Lumen/background iso-level from the image: the midpoint between the median intensity of
    the mask eroded by one voxel (lumen) and that of a shell 2-3 voxels outside it (background).
    (:func:`aortaiga.geometry.wall_level_from_mask` takes its shell 3-4 voxels out.)

    Raises:
        SegmentationError: the mask is too thin to have an interior, or has no surroundings.
    """
    m = np.asarray(mask, bool)
    core = _levels.interior(m)
    shell = _levels.shell(m, 1, 3)
    if not core.any() or not shell.any():
        raise SegmentationError("the mask has no interior or no surroundings; cannot estimate the lumen level")
    return _levels.midpoint_level(image, core, shell)


def mesh_signed_volume(
    vertices: Float[npt.ArrayLike, "V 3"],
    faces: Int[npt.ArrayLike, "F 3"],
) -> float:
    """Signed enclosed volume (mm^3) by the divergence theorem: positive when the faces are
    oriented counter-clockwise seen from outside (outward normals)."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def _largest_component(vertices: np.ndarray, faces: np.ndarray):
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n = len(vertices)
    rows = np.concatenate([faces[:, 0], faces[:, 1], faces[:, 2]])
    cols = np.concatenate([faces[:, 1], faces[:, 2], faces[:, 0]])
    graph = coo_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(n, n))
    ncomp, lab = connected_components(graph, directed=False)
    if ncomp == 1:
        return vertices, faces
    big = np.argmax(np.bincount(lab[faces[:, 0]], minlength=ncomp))
    keep_v = lab == big
    new_index = -np.ones(n, np.int64)
    new_index[keep_v] = np.arange(int(keep_v.sum()))
    keep_f = keep_v[faces[:, 0]]
    return vertices[keep_v], new_index[faces[keep_f]]


def lumen_surface(
    volume: Volume,
    mask: Bool[npt.ArrayLike, "n0 n1 n2"],
    level: float | None = None,
    smoothing_mm: float | None = None,
    neighbourhood_mm: float | None = None,
    largest_only: bool = True,
) -> tuple[Float[np.ndarray, "V 3"], Int[np.ndarray, "F 3"]]:
    """Sub-voxel triangulated lumen surface of a segmented vessel.

    The field ``F = min(I_s, level + (level - b) * (1 - d / d0))`` is contoured at ``level``,
    with ``I_s`` the lightly smoothed intensities, ``d`` the distance (mm) of each voxel outside
    the mask (0 inside) and ``d0 = neighbourhood_mm``: where the image falls below the level
    within ``d0`` of the mask (the normal case) the surface is the intensity iso-surface; where
    another bright structure touches the vessel, the second term caps the field so that the
    surface closes at ``d0`` outside the mask instead of running into the neighbour.

    Args:
        volume: the image (any orientation; the mask is on its grid).
        mask: boolean lumen mask of ``volume.shape`` (e.g. :attr:`TrackingResult.mask`).
        level: the lumen iso-level (image units), e.g. :attr:`TrackingResult.lumen_level`;
            default :func:`estimate_lumen_level`.
        smoothing_mm: Gaussian smoothing (mm) of the intensities against noise; default half the
            smallest voxel spacing.
        neighbourhood_mm: ``d0`` above; default the largest voxel spacing.
        largest_only: keep only the largest connected piece of the mesh.

    Returns:
        ``(vertices, faces)``: ``(V, 3)`` float64 LPS mm and ``(F, 3)`` int64 triangles with
        outward normals (positive :func:`mesh_signed_volume`).

    Raises:
        InputError: the mask does not match the volume.
        SegmentationError: the mask is empty or no surface exists at the level.
    """
    from skimage.measure import marching_cubes

    m = np.asarray(mask, bool)
    if m.shape != volume.shape:
        raise InputError(f"mask shape {m.shape} differs from the volume's {volume.shape}")
    if not m.any():
        raise SegmentationError("the mask is empty: nothing to triangulate")
    sp = volume.spacing
    d0 = float(np.max(sp)) if neighbourhood_mm is None else float(neighbourhood_mm)
    sm = 0.5 * float(np.min(sp)) if smoothing_mm is None else float(smoothing_mm)
    pad = int(np.ceil(d0 / np.min(sp))) + 2 + int(np.ceil(3 * sm / np.min(sp)))
    idx = np.argwhere(m)
    a = np.maximum(idx.min(axis=0) - pad, 0)
    b = np.minimum(idx.max(axis=0) + pad + 1, np.asarray(m.shape))
    sl = tuple(slice(int(lo), int(hi)) for lo, hi in zip(a, b))
    img = np.asarray(volume.array[sl], np.float64)
    sub = m[sl]
    if sm > 0:
        img = ndimage.gaussian_filter(img, sm / sp)
    if level is None:
        level = estimate_lumen_level(img, sub)
    level = float(level)
    background = float(np.median(img[~ndimage.binary_dilation(sub, iterations=2)])) if (~sub).any() else level - 1
    drop = max(level - background, 1e-6 * max(abs(level), 1.0))
    dist = ndimage.distance_transform_edt(~sub, sampling=sp)
    cap = level + drop * (1.0 - dist / d0)
    field = np.minimum(img, cap)
    # Close the surface at the crop's border.
    field = np.pad(field, 1, mode="constant", constant_values=level - drop)
    if not (field.max() > level > field.min()):
        raise SegmentationError(f"no surface at level {level:.4g}: the image inside the mask is not above it")
    verts, faces, _, _ = marching_cubes(field, level=level, allow_degenerate=False)
    verts = verts - 1.0 + a  # undo the pad and the crop: array indices of the volume
    verts_lps = volume.index_to_lps(verts)
    faces = faces.astype(np.int64)
    if largest_only:
        verts_lps, faces = _largest_component(verts_lps, faces)
    # skimage orients faces for its index space; the affine may flip handedness (det < 0).
    if mesh_signed_volume(verts_lps, faces) < 0:
        faces = faces[:, ::-1].copy()
    return verts_lps, faces


def write_mesh(
    path: str | os.PathLike, vertices: Float[npt.ArrayLike, "V 3"], faces: Int[npt.ArrayLike, "F 3"]
) -> os.PathLike:

    """Write a triangle mesh (LPS mm) with meshio, atomically. The format follows the
    extension: ``.stl`` (binary), ``.vtu``, ``.vtk``, ``.ply``, ``.obj``, ...

    Raises:
        InputError: bad arrays or an unknown extension.
    """
    import meshio

    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or not np.all(np.isfinite(v)):
        raise InputError(f"vertices must be a finite (V, 3) array, got shape {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or (f.size and (f.min() < 0 or f.max() >= len(v))):
        raise InputError("faces must be a (F, 3) array of vertex indices")
    ext = os.path.splitext(os.fspath(path))[1].lower()
    try:
        meshio.extension_to_filetypes[ext]
    except KeyError:
        raise InputError(f"unknown mesh format {ext!r}; use .stl or .vtu (or another meshio format)") from None
    mesh = meshio.Mesh(v, [("triangle", f.astype(np.int64))])
    with atomic_path(path) as tmp:
        kwargs = {"binary": True} if ext == ".stl" else {}
        meshio.write(tmp, mesh, file_format=meshio.extension_to_filetypes[ext][0], **kwargs)
    return path
