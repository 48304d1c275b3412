"""Sub-voxel lumen surfaces: spheres with exact partial volume on anisotropic, left-handed
grids; neighbours excluded by the mask; meshes written and read back with meshio."""

from __future__ import annotations

import meshio
import numpy as np
import pytest

from aortaiga.errors import InputError, SegmentationError
from aortaiga.imaging.surface import lumen_surface, mesh_signed_volume, write_mesh
from aortaiga.imaging.volume import Volume


def sphere_volume(spacing=(1.3, 0.9, 1.1), flip=True, radius=9.0, centre=(2.0, -3.0, 5.0), second=None,
                  noise=0.0, ss=4, lumen=1000.0, background=200.0, seed=0):
    """Spheres (LPS mm) rendered with box partial volume (ss^3 sub-samples per voxel) on a grid
    whose affine has det < 0 when ``flip`` (axis 2 runs to -x)."""
    sp = np.asarray(spacing)
    shape = tuple(int(np.ceil(44 / s)) for s in sp)
    A = np.diag(sp)
    if flip:
        A[:, 2] *= -1
    aff = np.eye(4)
    aff[:3, :3] = A
    aff[:3, 3] = np.asarray(centre) - A @ ((np.asarray(shape) - 1) / 2)
    vol = Volume(np.zeros(shape), aff)
    idx = np.indices(shape).reshape(3, -1).T.astype(float)
    o = (np.arange(ss) + 0.5) / ss - 0.5
    spheres = [(np.asarray(centre), radius)] + ([second] if second else [])
    frac = np.zeros(len(idx))
    for a in o:
        for b in o:
            for c in o:
                p = vol.index_to_lps(idx + [a, b, c])
                inside = np.zeros(len(p), bool)
                for c0, r0 in spheres:
                    inside |= np.linalg.norm(p - c0, axis=1) <= r0
                frac += inside
    frac = (frac / ss**3).reshape(shape)
    img = background + (lumen - background) * frac
    img += noise * (lumen - background) * np.random.default_rng(seed).standard_normal(shape)
    return vol.with_array(img), frac


@pytest.mark.parametrize("flip", [False, True])
def test_sphere_subvoxel_and_outward(flip):
    vol, frac = sphere_volume(flip=flip)
    mask = frac >= 0.5
    v, f = lumen_surface(vol, mask, level=600.0, smoothing_mm=0.0)
    d = np.linalg.norm(v - np.array([2.0, -3.0, 5.0]), axis=1) - 9.0
    # sub-voxel: far below the voxel size (a binary-mask surface is off by up to 0.5 voxel)
    assert np.mean(np.abs(d)) < 0.06 and np.max(np.abs(d)) < 0.25
    # outward normals whatever the affine's handedness
    vol_mm3 = mesh_signed_volume(v, f)
    # (a triangulated sphere with ~1 mm facets encloses ~1 % less than the sphere)
    assert abs(vol_mm3 - 4 / 3 * np.pi * 9.0**3) < 0.02 * 4 / 3 * np.pi * 9.0**3
    tri = v[f]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    out = np.einsum("ij,ij->i", n, tri.mean(axis=1) - [2.0, -3.0, 5.0])
    assert np.mean(out > 0) > 0.999


def test_binary_surface_would_be_worse():
    """The reference's binary marching cubes vs ours on the same data (the point of sub-voxel)."""
    from skimage.measure import marching_cubes

    vol, frac = sphere_volume(flip=False)
    mask = frac >= 0.5
    vb, _, _, _ = marching_cubes(mask.astype(float), 0.5)
    db = np.abs(np.linalg.norm(vol.index_to_lps(vb) - [2.0, -3.0, 5.0], axis=1) - 9.0)
    v, _ = lumen_surface(vol, mask, level=600.0, smoothing_mm=0.0)
    d = np.abs(np.linalg.norm(v - [2.0, -3.0, 5.0], axis=1) - 9.0)
    assert d.mean() < 0.4 * db.mean()


def test_touching_neighbour_excluded_and_noise():
    # a second sphere 0.6 mm from the first (partial volume bridges the gap)
    c2 = np.array([2.0 + 9.0 + 0.6 + 6.0, -3.0, 5.0])
    vol, frac = sphere_volume(flip=False, second=(c2, 6.0), noise=0.05)
    p = vol.index_to_lps(np.indices(vol.shape).reshape(3, -1).T.astype(float)).reshape(*vol.shape, 3)
    mask = np.linalg.norm(p - [2.0, -3.0, 5.0], axis=-1) <= 9.0
    v, f = lumen_surface(vol, mask, level=None)
    r = np.linalg.norm(v - [2.0, -3.0, 5.0], axis=1)
    assert r.max() < 9.0 + 1.6  # nothing of the neighbour beyond the neighbourhood cap
    assert np.linalg.norm(v - c2, axis=1).min() > 6.0 - 1.0  # the neighbour's far side absent
    assert np.median(np.abs(r - 9.0)) < 0.15  # sub-voxel with 5 % noise (light smoothing)


def test_errors():
    vol, frac = sphere_volume(flip=False, ss=1)
    with pytest.raises(SegmentationError):
        lumen_surface(vol, np.zeros(vol.shape, bool))
    with pytest.raises(InputError):
        lumen_surface(vol, np.zeros((3, 3, 3), bool))
    with pytest.raises(SegmentationError):
        lumen_surface(vol, frac >= 0.5, level=5000.0)


@pytest.mark.parametrize("ext", [".stl", ".vtu"])
def test_write_mesh_roundtrip(tmp_path, ext):
    vol, frac = sphere_volume(flip=True, ss=2)
    v, f = lumen_surface(vol, frac >= 0.5, level=600.0, smoothing_mm=0.0)
    path = tmp_path / f"lumen{ext}"
    write_mesh(path, v, f)
    back = meshio.read(path)
    tri = back.cells_dict["triangle"]
    assert len(tri) == len(f)
    # same geometry (STL stores float32 and may re-index points): compare areas and volume
    def area(pts, faces):
        t = pts[faces]
        return 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1).sum()

    assert np.isclose(area(back.points.astype(float), tri), area(v, f), rtol=1e-5)
    assert np.isclose(mesh_signed_volume(back.points, tri), mesh_signed_volume(v, f), rtol=1e-5)
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]
    with pytest.raises(InputError):
        write_mesh(tmp_path / "x.unknownext", v, f)
    with pytest.raises(InputError):
        write_mesh(tmp_path / "y.stl", v, f + len(v))
