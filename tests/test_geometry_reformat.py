"""Sagittal-reformat check of a centerline (aortaiga.geometry.reformat)."""

from __future__ import annotations

import numpy as np
import pytest

from aortaiga.errors import GeometryError
from aortaiga.geometry import fit_centerline, sagittal_check

R, RADIUS = 30.0, 10.0


def sagittal_arch_mask(spacing=(1.5, 0.9, 0.9)):
    """A half-torus tube in the y-z (sagittal) plane on an axial grid (axis 2 = x)."""
    lo = np.array([-15.0, -R - 15, -20.0])
    shape = (int((R + 35) / spacing[0]), int((2 * R + 30) / spacing[1]), int(30 / spacing[2]))
    aff = np.eye(4)
    aff[:3, :3] = 0.0
    aff[2, 0], aff[1, 1], aff[0, 2] = spacing
    aff[:3, 3] = lo
    idx = np.indices(shape).reshape(3, -1).T.astype(float)
    x = idx @ aff[:3, :3].T + aff[:3, 3]
    rho = np.hypot(x[:, 1], x[:, 2])
    d = np.hypot(rho - R, x[:, 0]) - RADIUS
    return (d <= 0).reshape(shape), aff


def test_sagittal_midline_matches_the_true_centerline():
    mask, aff = sagittal_arch_mask()
    th = np.linspace(0.15, np.pi - 0.15, 80)
    path = np.stack([np.zeros_like(th), R * np.cos(th), R * np.sin(th)], 1)
    cl = fit_centerline(path, knot_spacing_mm=8.0)
    chk = sagittal_check(cl, mask, aff)
    print("sagittal check of the true centerline:", chk.summary())
    assert chk.projection_axis == 2
    assert chk.coverage > 0.9
    # a binary mask: its staircase limits the midline to ~a sixth of a voxel on average
    assert chk.mean_mm < 0.25 and chk.max_mm < 0.6
    # A centerline 2 mm too high is seen 2 mm off where the arch runs horizontally (top).
    shifted = fit_centerline(path + [0.0, 0.0, 2.0], knot_spacing_mm=8.0)
    chk2 = sagittal_check(shifted, mask, aff)
    top = chk2.centerline_lps[:, 2] > 28.0
    assert top.sum() >= 5 and abs(np.median(chk2.distances_mm[top]) - 2.0) < 0.3
    assert chk2.sagittal_lps.shape == chk2.centerline_lps.shape


def test_sagittal_check_rejects_bad_input():
    mask, aff = sagittal_arch_mask()
    th = np.linspace(0.15, np.pi - 0.15, 80)
    cl = fit_centerline(np.stack([np.zeros_like(th), R * np.cos(th), R * np.sin(th)], 1),
                        knot_spacing_mm=8.0)
    with pytest.raises(GeometryError, match="empty"):
        sagittal_check(cl, np.zeros_like(mask), aff)
    with pytest.raises(GeometryError, match="3D"):
        sagittal_check(cl, mask[0], aff)
    far = fit_centerline(np.stack([np.zeros_like(th), R * np.cos(th), R * np.sin(th) + 80], 1),
                         knot_spacing_mm=8.0)
    with pytest.raises(GeometryError, match="no station"):
        sagittal_check(far, mask, aff)  # the centerline lies outside the mask
