"""Orthogonal-distance fitting: lowers the geometric residual, and is closer to the true curve
than least squares when the parametrization is poor."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

import aortaiga  # noqa: F401
from aortaiga.errors import FittingError
from aortaiga.fitting import FitOptions, OdfOptions, approximate_closed, fit_orthogonal_closed
from aortaiga.splines.basis import design_matrix

A_MM, B_MM = 15.0, 12.0  # ellipse 30 x 24 mm
_TRUE = cKDTree(np.c_[A_MM * np.cos(np.linspace(0, 2 * np.pi, 100001)),
                      B_MM * np.sin(np.linspace(0, 2 * np.pi, 100001))])


def _noisy_ellipses(seed, count, m=40, noise=0.1):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        th = np.sort(rng.uniform(0, 2 * np.pi, m))  # uneven spacing
        out.append(np.c_[A_MM * np.cos(th), B_MM * np.sin(th)] + rng.normal(0, noise, (m, 2)))
    return np.stack(out)


def _true_max_distance(fit, i):
    n = fit.control_points.shape[-2] - fit.degree
    s = np.linspace(0, n, 2001)
    C = np.asarray(design_matrix(fit.knots[i], fit.degree, s, periodic=True) @ fit.control_points[i, :n])
    return _TRUE.query(C)[0].max()


@pytest.mark.slow
def test_odf_lowers_geometric_residual_and_distance_to_truth():
    pts = _noisy_ellipses(3, 6)
    for par in ("uniform", "chord"):
        lsq = approximate_closed(pts, 12, parametrization=par, options=FitOptions(n_project=4))
        odf = fit_orthogonal_closed(pts, 12, parametrization=par)
        assert np.all(np.asarray(odf.success))
        assert np.all(np.asarray(odf.distance_rms) < np.asarray(lsq.distance_rms))
        # parameters are foot points: residual at the parameters == geometric distance
        np.testing.assert_allclose(odf.residual_rms, odf.distance_rms, rtol=1e-6)
        if par == "uniform":  # poor parametrization of unevenly spaced data: ODF repairs it
            t_lsq = [_true_max_distance(lsq, i) for i in range(6)]
            t_odf = [_true_max_distance(odf, i) for i in range(6)]
            assert np.all(np.array(t_odf) < np.array(t_lsq))
            assert np.median(np.array(t_lsq) / np.array(t_odf)) > 2.0


def test_odf_bad_input():
    pts = _noisy_ellipses(1, 1)[0]
    with pytest.raises(FittingError, match="tangential_weight"):
        fit_orthogonal_closed(pts, 12, options=OdfOptions(tangential_weight=0.0))
    with pytest.raises(FittingError, match="cannot determine"):
        fit_orthogonal_closed(pts[:10], 12)
    bad = pts.copy()
    bad[3] = np.nan
    with pytest.raises(FittingError, match="NaN"):
        fit_orthogonal_closed(bad, 12)
