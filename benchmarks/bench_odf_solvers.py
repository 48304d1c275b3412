"""Benchmark of orthogonal-distance fitting with each optimistix solver family (issue 3, item 3):
100 sections x 40 unevenly spaced points of an ellipse 30 x 24 mm with 0.1 mm noise (the data of
benchmarks/bench_fitting.py), 12 control points, one batched call per solver.

Reports, per solver: compile + first call, steady time (median), optimistix steps (median /
max over the sections; under vmap the batch runs until its slowest member stops), the max
distance to the TRUE ellipse (median over the sections) against plain least squares, and the
largest control-point difference to a tightly converged alternation (the solvers minimise the
same objective, so they should agree to their tolerances).

Run: OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_odf_solvers.py
[--repeats N] [--anchors 0.3,0.1,0.03] (the anchor sweep uses the alternation only).
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np
import optimistix as optx
from scipy.spatial import cKDTree

import aortaiga  # noqa: F401
from aortaiga.errors import FittingError
from aortaiga.fitting import FitOptions, OdfOptions, approximate_closed, fit_orthogonal_closed
from aortaiga.splines.basis import design_matrix

A_MM, B_MM = 15.0, 12.0


def ellipse_sections(count=100, m=40, seed=1, noise=0.1):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        th = np.sort(rng.uniform(0, 2 * np.pi, m))
        out.append(np.c_[A_MM * np.cos(th), B_MM * np.sin(th)] + rng.normal(0, noise, (m, 2)))
    return np.stack(out)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--anchors", default="")
    ap.add_argument("--parametrizations", default="uniform,chord")
    ap.add_argument("--solvers", default="all", help="comma-separated names or 'all'/'none'")
    args = ap.parse_args()
    E = ellipse_sections()
    s = np.linspace(0, 12, 1201)
    tree = cKDTree(np.c_[A_MM * np.cos(np.linspace(0, 2 * np.pi, 100001)),
                         B_MM * np.sin(np.linspace(0, 2 * np.pi, 100001))])

    def true_max(fit):
        B = np.asarray(design_matrix(fit.knots[0], 3, s, periodic=True))
        cp = np.asarray(fit.control_points)
        return np.array([tree.query(B @ cp[i, :12])[0].max() for i in range(cp.shape[0])])

    def timed(fn):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn())
        first = time.perf_counter() - t0
        ts = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(fn())
            ts.append(time.perf_counter() - t0)
        return out, first, float(np.median(ts))

    tol = 1e-6  # as the default alternation's; 1e-8 left Dogleg cycling on one section of 100
    solvers = {
        "FixedPointIteration (default, alternation)": None,
        "GaussNewton": optx.GaussNewton(rtol=tol, atol=tol),
        "LevenbergMarquardt": optx.LevenbergMarquardt(rtol=tol, atol=tol),
        "Dogleg": optx.Dogleg(rtol=tol, atol=tol),
        "BFGS": optx.BFGS(rtol=tol, atol=tol),
        "NonlinearCG": optx.NonlinearCG(rtol=tol, atol=tol),
        "Newton (root of the gradient)": optx.Newton(rtol=tol, atol=tol),
        "Chord (root of the gradient)": optx.Chord(rtol=tol, atol=tol),
    }
    for par in args.parametrizations.split(","):
        lsq = approximate_closed(E, 12, parametrization=par, options=FitOptions(n_project=4))
        ref = fit_orthogonal_closed(E, 12, parametrization=par,
                                    options=OdfOptions(max_steps=4000,
                                                       solver=optx.FixedPointIteration(rtol=1e-11, atol=1e-11)))
        print(f"[{par}] LSQ: max distance to the true ellipse, median {np.median(true_max(lsq)):.3f} mm")
        for name, solver in solvers.items():
            if args.solvers != "all" and name.split()[0] not in args.solvers.split(","):
                continue
            try:
                fit, first, steady = timed(lambda: fit_orthogonal_closed(E, 12, parametrization=par,
                                                                         options=OdfOptions(solver=solver,
                                                                                            max_steps=1000)))
            except FittingError as exc:
                print(f"[{par}] {name:44s} FAILED: {str(exc)[:90]}", flush=True)
                continue
            dp = float(np.abs(np.asarray(fit.control_points) - np.asarray(ref.control_points)).max())
            st = np.asarray(fit.num_steps)
            print(f"[{par}] {name:44s} compile+first {first:6.2f} s  steady {steady * 1e3:8.1f} ms  "
                  f"steps {int(np.median(st))}/{int(st.max())}  true max (median) "
                  f"{np.median(true_max(fit)):.3f} mm  |P - P_ref| {dp:.1e} mm", flush=True)
        for mu in [float(x) for x in args.anchors.split(",") if x]:
            fit, first, steady = timed(lambda: fit_orthogonal_closed(E, 12, parametrization=par,
                                                                     options=OdfOptions(anchor_weight=mu,
                                                                                        max_steps=1000)))
            st = np.asarray(fit.num_steps)
            print(f"[{par}] alternation anchor_weight={mu:<6g} steady {steady * 1e3:8.1f} ms  steps "
                  f"{int(np.median(st))}/{int(st.max())}  true max (median) {np.median(true_max(fit)):.3f} mm  "
                  f"geometric rms {np.mean(np.asarray(fit.distance_rms)):.4f} mm", flush=True)


if __name__ == "__main__":
    main()
