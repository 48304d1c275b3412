"""Lofting: reproduces a torus-sector tube to the interpolation error, never twists, and
rejects inconsistent sections."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

import aortaiga  # noqa: F401
from aortaiga.errors import FittingError
from aortaiga.fitting import interpolate_closed, loft
from aortaiga.splines.basis import design_matrix

R_MM, r_MM, N_U = 60.0, 12.0, 20


def _torus_sections(S, phi_max=np.pi / 2, offsets=None, m=N_U):
    """Exact samples of a torus (tube of radius r about a circle of radius R in the xy-plane):
    S sections at equal angles, m points each, counter-clockwise about the tube direction."""
    out = []
    for i, ph in enumerate(np.linspace(0, phi_max, S)):
        psi = 2 * np.pi * np.arange(m) / m + (0.0 if offsets is None else offsets[i])
        er = np.array([np.cos(ph), np.sin(ph), 0.0])
        ez = np.array([0.0, 0.0, 1.0])
        out.append(R_MM * er + r_MM * (np.cos(psi)[:, None] * er + np.sin(psi)[:, None] * ez))
    return np.stack(out)


def _surface_points(s, nu=201, nv=201):
    n_u = s.control_points.shape[0] - s.degrees[0]
    lo, hi = s.domain[0]
    Bu = design_matrix(s.knots[0], s.degrees[0], np.linspace(lo, hi, nu), periodic=True)
    Bv = design_matrix(s.knots[1], s.degrees[1], np.linspace(0, 1, nv))
    return np.asarray(jnp.einsum("ai,bj,ijd->abd", Bu, Bv, s.control_points[:n_u]))


def _torus_error(X):
    rho = np.hypot(X[..., 0], X[..., 1])
    return np.abs(np.hypot(rho - R_MM, X[..., 2]) - r_MM)


def test_loft_reproduces_torus_sector_to_interpolation_error():
    errors = {}
    for S in (7, 13):
        fit = interpolate_closed(_torus_sections(S))
        s = loft(fit)
        assert s.periodic == (True, False) and s.degrees == (3, 3)
        assert s.control_points.shape == (N_U + 3, S, 3)
        err = _torus_error(_surface_points(s)).max()
        # expected: section interpolation error (20 points on r) + cubic interpolation of arcs
        # of radius <= R + r with step h = dphi: (5/384) rho h^4 (x4 for the end spans)
        section = float(np.max(_torus_error(np.asarray(
            design_matrix(fit.knots[0], 3, np.linspace(0, N_U, 2001), periodic=True)
            @ fit.control_points[0, :N_U]))))
        dphi = (np.pi / 2) / (S - 1)
        bound = section + 4 * (5 / 384) * (R_MM + r_MM) * dphi**4
        assert err < bound, (S, err, bound)
        errors[S] = err
    assert errors[7] / errors[13] > 8.0  # fourth-order convergence along v (h halves)


def test_loft_never_twists():
    rng = np.random.default_rng(0)
    offsets = rng.uniform(-np.pi, np.pi, 9)  # every section starts somewhere else
    fit = interpolate_closed(_torus_sections(9, offsets=offsets))
    # "angle": every section starts at the carried direction. "shift": whole-span shifts leave
    # each section start within half a span (9 deg) of it; between sections the cubic column
    # interpolation of those jagged starts can overshoot somewhat (measured 10.2 deg), so allow
    # 1.5 half-spans - far from a twist (which would sweep the start line round the tube).
    for align, tol_deg in (("angle", 0.05), ("shift", 1.5 * 180.0 / N_U)):
        s = loft(fit, align=align)
        X = _surface_points(s, nu=1, nv=60)[0]  # the u = 0 line
        phi = np.arctan2(X[:, 1], X[:, 0])
        er = np.stack([np.cos(phi), np.sin(phi), np.zeros_like(phi)], axis=1)
        psi = np.degrees(np.arctan2(X[:, 2], np.einsum("ij,ij->i", X, er) - R_MM))
        # section 0 starts at its first point (psi = offsets[0]); the start line must stay there
        spread = np.max(np.abs(np.angle(np.exp(1j * (np.radians(psi) - offsets[0])), deg=True)))
        assert spread < tol_deg, (align, spread)
    # an aligned loft of misaligned sections still lies on the torus
    assert _torus_error(_surface_points(loft(fit), 101, 101)).max() < 5e-3


def test_loft_approximates_columns():
    fit = interpolate_closed(_torus_sections(13))
    s = loft(fit, n_control_v=8)
    assert s.control_points.shape == (N_U + 3, 8, 3)
    assert _torus_error(_surface_points(s, 101, 101)).max() < 0.05


def test_loft_rejects_inconsistent_sections():
    secs = _torus_sections(7)
    reversed_one = secs.copy()
    reversed_one[3] = reversed_one[3][::-1]
    with pytest.raises(FittingError, match="orientation"):
        loft(interpolate_closed(reversed_one))
    # section 3 tilted so far about the vertical axis that it cuts its neighbours
    tilted = secs.copy()
    c = tilted[3].mean(axis=0)
    ang = np.radians(60)
    rot = np.array([[np.cos(ang), -np.sin(ang), 0], [np.sin(ang), np.cos(ang), 0], [0, 0, 1]])
    tilted[3] = (tilted[3] - c) @ rot.T + c
    with pytest.raises(FittingError, match="cross"):
        loft(interpolate_closed(tilted))
    swapped = secs[[0, 1, 3, 2, 4, 5, 6]]
    with pytest.raises(FittingError):
        loft(interpolate_closed(swapped))
    with pytest.raises(FittingError, match="at least 2"):
        loft(interpolate_closed(secs[:1]))
    mixed = [interpolate_closed(secs[0]).curve(), interpolate_closed(secs[1], 2).curve()]
    with pytest.raises(FittingError, match="knot vector"):
        loft(mixed, align="none")
