"""The tracked aorta's mask (:func:`aortaiga.imaging._track_mask.build_mask`) keeps out what lies
beyond the tracked tube (issue 15: no branch or ventricle in the mask beyond 2 mm of the aortic
wall), on hand-made planes through a synthetic image (no phantom to render: fast)."""

from __future__ import annotations

import numpy as np

from aortaiga.imaging._track_mask import build_mask
from aortaiga.imaging._track_state import TrackedPlane
from aortaiga.imaging.tube_section import N_RAYS, TubeSection
from aortaiga.imaging.volume import Volume

R_TUBE = 8.0  # mm
LUMEN, TISSUE = 1000.0, 100.0


def _grid(shape=(80, 48, 48)):
    """An axial 1 mm grid (axis 0 = z, 1 = y, 2 = x) and the LPS points of its voxels."""
    aff = np.array([[0, 0, 1, -24.0], [0, 1, 0, -24.0], [1, 0, 0, 0.0], [0, 0, 0, 1]], float)
    idx = np.indices(shape).reshape(3, -1).T.astype(float)
    pts = idx @ aff[:3, :3].T + aff[:3, 3]
    return aff, shape, pts


def _plane(centre, normal, profile) -> TrackedPlane:
    normal = np.asarray(normal, float) / np.linalg.norm(normal)
    a = np.array([1.0, 0, 0]) if abs(normal[0]) < 0.9 else np.array([0, 1.0, 0])
    u = a - (a @ normal) * normal
    u /= np.linalg.norm(u)
    sec = TubeSection(ok=True, profile=np.asarray(profile, float), lumen=LUMEN, background=TISSUE,
                      band_background=TISSUE, u=u, w=np.cross(normal, u))
    return TrackedPlane(np.asarray(centre, float), normal, sec)


def _mask_points(aff, image, planes, margin=0.35):
    vol = Volume(image, aff)
    mask = build_mask(vol, image, planes, margin_mm=margin)
    return np.argwhere(mask) @ aff[:3, :3].T + aff[:3, 3]


def test_root_end_cut_across_the_path_not_only_by_a_tilted_end_plane():
    """A tube along z opening below z = 20 mm into a bright chamber (the ventricle, no wall
    between them): the first tracked plane at z = 20 is tilted 40 degrees from the path, as the
    root's last re-cut plane is where its centroids are pulled towards the opening. Nothing
    beyond the plane across the path at the end centre is the tracked aorta."""
    aff, shape, pts = _grid()
    rho = np.hypot(pts[:, 0], pts[:, 1])
    z = pts[:, 2]
    bright = (rho <= R_TUBE) | ((z < 20.0) & (z > 2.0) & (rho < 22.0))
    image = np.where(bright, LUMEN, TISSUE).reshape(shape).astype(np.float32)
    circle = np.full(N_RAYS, R_TUBE)
    tilt = np.radians(40.0)
    planes = [_plane([0, 0, 20.0], [np.sin(tilt), 0, np.cos(tilt)], circle)]
    planes += [_plane([0, 0, zc], [0, 0, 1], circle) for zc in np.arange(22.0, 70.0, 2.0)]
    got = _mask_points(aff, image, planes)
    assert len(got) > 0.8 * np.pi * R_TUBE**2 * 48
    assert got[:, 2].min() >= 20.0 - 0.5  # (before: the wedge reached ~5 mm into the chamber)
    # the end is square to the path: the tube's whole last slab is in, up to the cut, on both
    # sides of the tilted plane (cut by it, the mask left the root's wall out on one side)
    slab = got[(got[:, 2] >= 20.0) & (got[:, 2] <= 21.0)]
    assert len(slab) > 0.8 * np.pi * R_TUBE**2 * 2
    assert slab[:, 0].min() < -0.8 * R_TUBE and slab[:, 0].max() > 0.8 * R_TUBE
    from aortaiga.imaging._track_mask import mask_end_cuts

    cuts = mask_end_cuts(Volume(image, aff), planes)
    assert cuts.shape == (2, 1, 3)
    np.testing.assert_allclose(cuts[:, 0], [[0, 0, -1.0], [0, 0, 1.0]], atol=1e-9)


def test_branch_base_kept_by_a_section_stays_out_of_the_mask():
    """A 3.5 mm branch leaves the tube sideways at z = 40 mm; the sections about it kept its
    base (profiles bulging 6 mm over 30 degrees, as a bridged ostium's can). The mask follows
    the tube's own wall there, within a voxel and the margin."""
    aff, shape, pts = _grid((80, 56, 56))
    x, y, z = pts.T
    tube = np.hypot(x, y) <= R_TUBE
    branch = (np.hypot(y, z - 40.0) <= 3.5) & (x > 0)
    image = np.where(tube | branch, LUMEN, TISSUE).reshape(shape).astype(np.float32)
    planes = []
    for zc in np.arange(4.0, 76.0, 2.0):
        pl = _plane([0, 0, zc], [0, 0, 1], np.full(N_RAYS, R_TUBE))
        if abs(zc - 40.0) <= 4.0:  # the bump towards +x
            th = np.arange(N_RAYS) * 2 * np.pi / N_RAYS
            d = np.cos(th) * pl.sec.u[0] + np.sin(th) * pl.sec.w[0]  # the ray's x component
            pl.sec.profile = np.where(d > np.cos(np.radians(15.0)), R_TUBE + 6.0, R_TUBE)
        planes.append(pl)
    got = _mask_points(aff, image, planes)
    rho = np.hypot(got[:, 0], got[:, 1])
    assert rho.max() <= R_TUBE + 1.0 + 0.35 + 0.5  # (before: the branch's first 6 mm)
    assert np.count_nonzero(np.abs(got[:, 2] - 40.0) <= 4.0) > 0.8 * np.pi * R_TUBE**2 * 9


def test_wide_short_branch_base_clipped_along_the_path():
    """A branch base wide around (a third of a turn, wider than the quarter turn of the median
    around) but short along the path (two planes, as the brachiocephalic trunk's can be): each
    ray's median along the path clips it."""
    aff, shape, pts = _grid((80, 56, 56))
    x, y, z = pts.T
    tube = np.hypot(x, y) <= R_TUBE
    branch = (np.abs(z - 41.0) <= 1.5) & (x > 0) & (np.abs(np.arctan2(y, x)) <= np.radians(60.0))
    image = np.where(tube | branch, LUMEN, TISSUE).reshape(shape).astype(np.float32)
    planes = []
    for zc in np.arange(4.0, 76.0, 2.0):
        pl = _plane([0, 0, zc], [0, 0, 1], np.full(N_RAYS, R_TUBE))
        if zc in (40.0, 42.0):
            th = np.arange(N_RAYS) * 2 * np.pi / N_RAYS
            d = np.cos(th) * pl.sec.u[0] + np.sin(th) * pl.sec.w[0]
            pl.sec.profile = np.where(d > np.cos(np.radians(60.0)), R_TUBE + 4.0, R_TUBE)
        planes.append(pl)
    got = _mask_points(aff, image, planes)
    rho = np.hypot(got[:, 0], got[:, 1])
    assert rho.max() <= R_TUBE + 1.0 + 0.35 + 0.5  # (around only: the base's 4 mm stay)
