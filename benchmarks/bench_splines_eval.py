"""Spline evaluation speed against scipy (and splinepy if installed), measured in one run.

Case (issue 2): a cubic 3-D B-spline curve with 50 control points on a non-uniform open knot
vector, evaluated at 10^6 random parameters; the 10^6 x 50 basis in sparse form; the gradient
of a scalar loss ``sum(C(u) * g)`` with respect to the control points (and, for a rational
curve, the weights), as a ratio to the evaluation timed in the same run. Compile time (first
call of a new jitted function, including tracing) is reported separately from the steady
state (best of ``--repeat`` calls, all callables timed alternately so that machine load hits
them alike). Extra rows: the gradient by plain autodiff of the coefficient gather (what the
fast path did before its custom JVP rule) and evaluation/gradient at the same parameters
sorted (every chunk then hits one or two spans).

The gradients run through the C++ kernels of ``aortaiga.splines.span_ops`` when they were
built (the header line says); ``AORTAIGA_DISABLE_KERNELS=1`` times the XLA code instead.

Run:  python benchmarks/bench_splines_eval.py [--n-params 1000000] [--repeat 9]
Prints a table; writes nothing.
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
from scipy.interpolate import BSpline

import aortaiga  # noqa: F401  (float64)
from aortaiga.splines import (
    PiecewiseBasis,
    curve,
    curve_evaluator,
    design_matrix_sparse,
    evaluate,
    open_knot_vector,
    piecewise_polynomial,
)
from aortaiga.splines.basis import horner
from aortaiga.splines.host import host_spline
from aortaiga.splines.span_ops import KERNEL


def _block(x):
    return jax.block_until_ready(x)


def first_call(f, *args) -> float:
    t0 = time.perf_counter()
    _block(f(*args))
    return time.perf_counter() - t0


def steady(fns: dict, repeat: int) -> dict:
    """Best-of-``repeat`` wall time of each (already warm) callable, interleaved."""
    best = {k: np.inf for k in fns}
    for _ in range(repeat):
        for k, (f, args) in fns.items():
            t0 = time.perf_counter()
            _block(f(*args))
            best[k] = min(best[k], time.perf_counter() - t0)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n-params", type=int, default=1_000_000)
    ap.add_argument("--n-control", type=int, default=50)
    ap.add_argument("--degree", type=int, default=3)
    ap.add_argument("--repeat", type=int, default=9)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    rng = np.random.default_rng(args.seed)
    p, n, m = args.degree, args.n_control, args.n_params
    # non-uniform interior knots (so no method can exploit uniform spacing)
    interior = np.sort(rng.uniform(0.0, 1.0, n - p - 1))
    U = open_knot_vector(interior, p)
    P = rng.normal(size=(n, 3)) * 50.0  # mm
    u_np = rng.uniform(0.0, 1.0, m)
    u = jnp.asarray(u_np)
    g = jnp.asarray(rng.normal(size=(m, 3)))

    c = curve(U, P, p)
    ref = BSpline(U, P, p)

    rows = []  # (name, compile_s, steady_s, reference key)
    # --- evaluation ---------------------------------------------------------------------
    t0 = time.perf_counter()
    ev = curve_evaluator(c)
    _block(ev.coeffs)
    build_s = time.perf_counter() - t0
    ev_jit = jax.jit(lambda e, x: e(x))
    gen_jit = jax.jit(lambda s, x: evaluate(s, x))  # traced knots -> Cox-de Boor path
    comp = {
        "eval_fast": first_call(ev_jit, ev, u),
        "eval_coxdeboor": first_call(gen_jit, c, u),
    }
    err = float(np.max(np.abs(np.asarray(ev_jit(ev, u)) - ref(u_np))))
    err_gen = float(np.max(np.abs(np.asarray(gen_jit(c, u)) - ref(u_np))))

    # --- sparse basis ----------------------------------------------------------------------
    t0 = time.perf_counter()
    pb = PiecewiseBasis(U, p)
    _block(pb.coeffs)
    build_basis_s = time.perf_counter() - t0
    sp_fast = jax.jit(lambda b, x: b.sparse(x))
    sp_a22 = jax.jit(lambda K, x: design_matrix_sparse(K, p, x))
    comp["basis_fast"] = first_call(sp_fast, pb, u)
    comp["basis_a22"] = first_call(sp_a22, jnp.asarray(U), u)
    r_, c_, d_ = sp_fast(pb, u)
    csr = BSpline.design_matrix(u_np, U, p)
    err_b = float(np.max(np.abs(np.asarray(d_).reshape(m, p + 1) - csr.data.reshape(m, p + 1))))
    assert np.array_equal(np.asarray(c_).reshape(m, p + 1), csr.indices.reshape(m, p + 1))

    # --- gradient with respect to the control points -----------------------------------------
    def loss(Pc, x, gg):
        return jnp.sum(piecewise_polynomial(pb, Pc)(x) * gg)

    grad_jit = jax.jit(jax.grad(loss))
    comp["grad_fast"] = first_call(grad_jit, jnp.asarray(P), u, g)
    B = BSpline.design_matrix(u_np, U, p)
    gref = B.T @ np.asarray(g)
    err_g = float(np.max(np.abs(np.asarray(grad_jit(jnp.asarray(P), u, g)) - gref)) / np.abs(gref).max())

    def loss_plain(Pc, x, gg):  # plain autodiff of gather + Horner: one fused 10^6-row scatter
        pp = piecewise_polynomial(pb, Pc)
        s, t = jax.lax.optimization_barrier(pb._locate(x))
        rows = pp.coeffs[s].reshape(x.shape[0], p + 1, -1)
        return jnp.sum(horner(rows, t)[:, 0] * gg)

    grad_plain = jax.jit(jax.grad(loss_plain))
    comp["grad_plain"] = first_call(grad_plain, jnp.asarray(P), u, g)

    # rational curve: gradient with respect to control points and weights
    w = jnp.asarray(rng.uniform(0.5, 2.0, n))
    ev_rat = jax.jit(lambda Pc, wc, x: piecewise_polynomial(pb, Pc, wc)(x))
    comp["eval_rat"] = first_call(ev_rat, jnp.asarray(P), w, u)
    grad_rat = jax.jit(jax.grad(lambda Pc, wc, x, gg: jnp.sum(ev_rat(Pc, wc, x) * gg), argnums=(0, 1)))
    comp["grad_rat"] = first_call(grad_rat, jnp.asarray(P), w, u, g)
    Wm = B @ np.asarray(w)
    Rm = B.multiply(np.asarray(w)[None, :]).multiply(1.0 / Wm[:, None]).tocsr()
    err_gr = float(np.max(np.abs(np.asarray(grad_rat(jnp.asarray(P), w, u, g)[0]) - Rm.T @ np.asarray(g)))
                   / np.abs(Rm.T @ np.asarray(g)).max())

    # the same parameters, sorted
    u_sorted = jnp.sort(u)
    ev_sorted = jax.jit(lambda Pc, x: piecewise_polynomial(pb, Pc)(x))
    comp["eval_sorted"] = first_call(ev_sorted, jnp.asarray(P), u_sorted)
    grad_sorted = jax.jit(jax.grad(loss))
    comp["grad_sorted"] = first_call(grad_sorted, jnp.asarray(P), u_sorted, g)

    host = host_spline(c)  # NumPy, no compilation (the Centerline's and the section fits' path)
    err_h = float(np.max(np.abs(host.evaluate(u_np) - ref(u_np))))
    fns = {
        "scipy_call": (ref, (u_np,)),
        "host_eval": (host.evaluate, (u_np,)),
        "eval_fast": (ev_jit, (ev, u)),
        "eval_coxdeboor": (gen_jit, (c, u)),
        "scipy_design_matrix": (lambda x: BSpline.design_matrix(x, U, p), (u_np,)),
        "basis_fast": (sp_fast, (pb, u)),
        "basis_a22": (sp_a22, (jnp.asarray(U), u)),
        "grad_fast": (grad_jit, (jnp.asarray(P), u, g)),
        "grad_plain": (grad_plain, (jnp.asarray(P), u, g)),
        "eval_rat": (ev_rat, (jnp.asarray(P), w, u)),
        "grad_rat": (grad_rat, (jnp.asarray(P), w, u, g)),
        "eval_sorted": (ev_sorted, (jnp.asarray(P), u_sorted)),
        "grad_sorted": (grad_sorted, (jnp.asarray(P), u_sorted, g)),
    }
    try:
        import splinepy

        sp = splinepy.BSpline(degrees=[p], knot_vectors=[U.tolist()], control_points=P)
        x2 = u_np[:, None]
        err_sp = float(np.max(np.abs(sp.evaluate(x2) - ref(u_np))))
        fns["splinepy_evaluate"] = (lambda x: sp.evaluate(x), (x2,))
        fns["splinepy_basis"] = (lambda x: sp.basis_and_support(x), (x2,))
    except ImportError:
        splinepy = None
    best = steady(fns, args.repeat)

    def line(name, key, ref_key, note=""):
        cs = comp.get(key)
        cs = f"{cs:8.2f}" if cs is not None else "       -"
        ratio = best[key] / best[ref_key]
        print(f"{name:<44s} {cs} {best[key] * 1e3:10.1f} {ratio:8.2f}  {note}")

    load = os.getloadavg()
    print(f"cubic 3-D curve, {n} control points (non-uniform knots), {m:,} parameters; "
          f"jax {jax.__version__}, {jax.devices()[0].platform}, best of {args.repeat}; "
          f"load average {load[0]:.1f} {load[1]:.1f} {load[2]:.1f}")
    print(f"gradient kernels: {KERNEL['reason'] if KERNEL['available'] else 'XLA code: ' + KERNEL['reason']}")
    print(f"{'':<44s} {'compile':>8s} {'steady':>10s} {'ratio':>8s}")
    print(f"{'':<44s} {'[s]':>8s} {'[ms]':>10s} {'':>8s}")
    line("scipy BSpline.__call__", "scipy_call", "scipy_call", "(reference)")
    line("aortaiga curve_evaluator (fast path)", "eval_fast", "scipy_call",
         f"max |err| vs scipy {err:.1e} mm; build {build_s * 1e3:.0f} ms once")
    line("aortaiga evaluate, traced knots (A2.2)", "eval_coxdeboor", "scipy_call",
         f"max |err| {err_gen:.1e} mm")
    line("aortaiga HostSpline.evaluate (NumPy)", "host_eval", "scipy_call", f"max |err| {err_h:.1e} mm")
    if "splinepy_evaluate" in best:
        line("splinepy BSpline.evaluate", "splinepy_evaluate", "scipy_call",
             f"max |err| {err_sp:.1e} mm")
    line("scipy BSpline.design_matrix (CSR)", "scipy_design_matrix", "scipy_design_matrix",
         "(reference)")
    line("aortaiga PiecewiseBasis.sparse (fast path)", "basis_fast", "scipy_design_matrix",
         f"max |err| {err_b:.1e}; build {build_basis_s * 1e3:.0f} ms once")
    line("aortaiga design_matrix_sparse (A2.2)", "basis_a22", "scipy_design_matrix")
    if "splinepy_basis" in best:
        line("splinepy basis_and_support", "splinepy_basis", "scipy_design_matrix")
    line("aortaiga grad wrt control points (fast)", "grad_fast", "eval_fast",
         f"ratio to fast evaluation; max rel. err vs B^T g {err_g:.1e}")
    line("  same by plain autodiff of the gather", "grad_plain", "eval_fast", "ratio to fast evaluation")
    line("aortaiga rational curve, evaluation", "eval_rat", "eval_fast", "ratio to fast evaluation")
    line("aortaiga rational, grad wrt points+weights", "grad_rat", "eval_rat",
         f"ratio to rational evaluation; max rel. err vs R^T g {err_gr:.1e}")
    line("aortaiga sorted parameters, evaluation", "eval_sorted", "eval_fast", "ratio to fast evaluation")
    line("aortaiga sorted parameters, grad", "grad_sorted", "eval_sorted", "ratio to sorted evaluation")


if __name__ == "__main__":
    main()
