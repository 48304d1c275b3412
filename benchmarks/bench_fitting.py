"""Benchmark of aortaiga.fitting (issue 3): 100 sections x 20 points, closed cubic interpolation
and least squares with 12 control points in one batched call, against a Python loop over
scipy.interpolate.make_interp_spline(bc_type="periodic") measured in the same run.

Also measures the solver choices behind the defaults (direct lineax QR / Cholesky / LU vs
optimistix Gauss-Newton / Levenberg-Marquardt) and orthogonal-distance fitting.

Run: OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_fitting.py
[--repeats N]  (one BLAS thread: on a shared machine scipy's multithreaded BLAS calls otherwise
vary by two orders of magnitude from run to run).
Timings are wall-clock medians (CPU; the machine's load matters - ratios are measured in the
same run and are the figures to quote).
"""

from __future__ import annotations

import argparse
import time

import jax
import lineax as lx
import numpy as np
import optimistix as optx
from scipy.interpolate import make_interp_spline
from scipy.spatial import cKDTree

import aortaiga  # noqa: F401
from aortaiga.fitting import (
    FitOptions,
    approximate_closed,
    fit_orthogonal_closed,
    interpolate_closed,
)
from aortaiga.splines.basis import design_matrix


def sections(count=100, m=20, seed=0, noise=0.2):
    """Aorta-like elliptical sections (mm), 3-D, points at 18 degree steps plus noise."""
    rng = np.random.default_rng(seed)
    th = np.arange(m) * 2 * np.pi / m
    out = []
    for _ in range(count):
        a, b = rng.uniform(10, 16), rng.uniform(9, 14)
        c = rng.normal(0, 50, 3)
        pts = np.c_[a * np.cos(th), b * np.sin(th), np.zeros(m)] + rng.normal(0, noise, (m, 3))
        out.append(pts + c)
    return np.stack(out)


def timed(fn, repeats):
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t0)
    return first, float(np.median(ts)), float(np.min(ts))


def scipy_loop(batch):
    m = batch.shape[1]
    x = np.arange(m + 1, dtype=float)
    return [make_interp_spline(x, np.r_[p, p[:1]], k=3, bc_type="periodic") for p in batch]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=30)
    args = ap.parse_args()
    R = args.repeats
    D = sections()
    print(f"jax {jax.__version__}, devices {jax.devices()}, batch {D.shape}")

    runs = []
    for _ in range(5):
        t0 = time.perf_counter()
        scipy_loop(D)
        runs.append(time.perf_counter() - t0)
    t_scipy, t_scipy_min = float(np.median(runs)), float(np.min(runs))
    print(f"scipy make_interp_spline(bc_type='periodic') loop over 100 sections: median "
          f"{t_scipy * 1e3:.2f} ms, min {t_scipy_min * 1e3:.2f} ms")

    rows = []
    for name, fn in [
        ("interpolate_closed uniform (reference)", lambda: interpolate_closed(D, 3, "uniform")),
        ("interpolate_closed chord", lambda: interpolate_closed(D, 3, "chord")),
        ("approximate_closed n=12 chord (Cholesky, default)", lambda: approximate_closed(D, 12)),
        ("approximate_closed n=12 chord (QR)", lambda: approximate_closed(D, 12,
                                                                          options=FitOptions(linear_solver=lx.QR()))),
        ("approximate_closed n=12 + smoothing", lambda: approximate_closed(D, 12, smoothing=1e-6)),
        ("approximate_closed n=12 optx GaussNewton", lambda: approximate_closed(D, 12,
                                                                                options=FitOptions(solver=optx.GaussNewton(rtol=1e-10, atol=1e-10)))),
        ("approximate_closed n=12 optx LevenbergMarquardt", lambda: approximate_closed(D, 12,
                                                                                       options=FitOptions(solver=optx.LevenbergMarquardt(rtol=1e-10, atol=1e-10)))),
    ]:
        first, steady, best = timed(fn, R)
        rows.append((name, first, steady))
        print(f"{name:50s} compile+first {first:7.2f} s   steady median {steady * 1e3:8.3f} ms "
              f"(min {best * 1e3:7.3f})   scipy/ours median {t_scipy / steady:6.1f}x, "
              f"min/min {t_scipy_min / best:6.1f}x")

    # orthogonal-distance fitting: 100 sections x 40 unevenly spaced noisy ellipse points
    rng = np.random.default_rng(1)
    a, b = 15.0, 12.0
    ell = []
    for _ in range(100):
        th = np.sort(rng.uniform(0, 2 * np.pi, 40))
        ell.append(np.c_[a * np.cos(th), b * np.sin(th)] + rng.normal(0, 0.1, (40, 2)))
    E = np.stack(ell)
    tree = cKDTree(np.c_[a * np.cos(np.linspace(0, 2 * np.pi, 100001)), b * np.sin(np.linspace(0, 2 * np.pi, 100001))])

    def true_max(fit):
        s = np.linspace(0, 12, 1201)
        B = np.asarray(design_matrix(fit.knots[0], 3, s, periodic=True))
        return np.array([tree.query(B @ np.asarray(fit.control_points[i, :12]))[0].max() for i in range(100)])

    for par in ("uniform", "chord"):
        first, steady, _ = timed(lambda: fit_orthogonal_closed(E, 12, parametrization=par), max(3, R // 10))
        lsq = approximate_closed(E, 12, parametrization=par, options=FitOptions(n_project=4))
        odf = fit_orthogonal_closed(E, 12, parametrization=par)
        tl, to = true_max(lsq), true_max(odf)
        print(f"fit_orthogonal_closed {par:8s} 100x40: compile+first {first:6.2f} s steady {steady * 1e3:7.1f} ms "
              f"steps median {int(np.median(odf.num_steps))} max {int(np.max(odf.num_steps))}; "
              f"geometric rms to data: LSQ {np.mean(lsq.distance_rms):.4f} -> ODF {np.mean(odf.distance_rms):.4f} mm; "
              f"max distance to TRUE curve (median over sections): LSQ {np.median(tl):.3f} -> ODF {np.median(to):.3f} mm")


if __name__ == "__main__":
    main()
