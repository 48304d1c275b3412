"""The span-polynomial primitives and their C++ kernels (aortaiga.splines.span_ops).

The kernels are checked against the XLA code they replace (which tests/test_fast_grad.py
checks against scipy's design matrices through the evaluator), on random knot vectors with
repeated knots, parameters exactly at knots and outside the domain, every degree and width
the kernels specialize and some they do not; the primitives' rules by the dot-product test,
by jacfwd against jacrev, under vmap and for derivatives with respect to the parameters and
the span centres.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import aortaiga  # noqa: F401  (float64)
from aortaiga import _exported
from aortaiga.splines import PiecewiseBasis, open_knot_vector
from aortaiga.splines import span_ops as so

needs_kernel = pytest.mark.skipif(not so.KERNEL["available"], reason=so.KERNEL["reason"])


def _basis(rng, p, n_interior=8, repeat=True, periodic=False):
    interior = np.sort(rng.uniform(0.0, 1.0, n_interior))
    if repeat and p >= 2:
        interior[3] = interior[2]  # a knot of multiplicity 2 (an empty span is skipped)
    U = open_knot_vector(interior, p) if p else np.r_[0.0, interior, 1.0]
    return U, PiecewiseBasis(U, p)


def _params(rng, U, m):
    u = rng.uniform(-0.2, 1.2, m)  # outside the domain: the end polynomials extrapolate
    k = m // 5
    u[:k] = rng.choice(U, k)  # exactly at knots: the span to the right
    return jnp.asarray(u)


def _rel(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300)) if b.size else 0.0


def test_a_built_kernel_is_used_where_a_compiler_exists():
    """CI installs with a C++ compiler: the extension must then be built and registered
    (setuptools builds it as optional, so a build failure would otherwise pass unnoticed)."""
    if not (shutil.which("c++") or shutil.which("g++") or shutil.which("clang++")):
        pytest.skip("no C++ compiler on this machine")
    if os.environ.get("AORTAIGA_DISABLE_KERNELS", "").strip() not in ("", "0"):
        pytest.skip("kernels disabled by AORTAIGA_DISABLE_KERNELS")
    assert so.KERNEL["available"], so.KERNEL["reason"]


def test_a_kernel_built_against_a_newer_jaxlib_is_refused():
    """An FFI handler runs on the jaxlib whose headers it was compiled against or a newer one:
    the kernel status says so instead of registering one built for a newer jaxlib."""
    import jaxlib

    from aortaiga.splines import _ffi

    reason = _ffi._jaxlib_mismatch("999.0.0")
    assert reason is not None and "999.0.0" in reason and jaxlib.__version__ in reason
    assert _ffi._jaxlib_mismatch(jaxlib.__version__) is None
    assert _ffi._jaxlib_mismatch("0.6.0") is None
    assert _ffi._jaxlib_mismatch("unknown") is None  # a build that did not record it
    if so.KERNEL["available"]:
        from aortaiga.splines import _span_kernels

        built = getattr(_span_kernels, "built_with_jaxlib", "unknown")  # older builds did not record it
        assert built == "unknown" or (
            _ffi._version_tuple(built) <= _ffi._version_tuple(jaxlib.__version__))


@pytest.mark.slow
@needs_kernel
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(p=st.integers(0, 7), nd=st.integers(0, 2), f=st.integers(1, 5),
       m=st.sampled_from([0, 1, 9, 1000, 3001]), seed=st.integers(0, 2**31 - 1))
def test_span_moments_kernel_matches_the_xla_code(p, nd, f, m, seed):
    rng = np.random.default_rng(seed)
    U, pb = _basis(rng, p)
    loc, n_steps = pb.locator
    u = _params(rng, U, m)
    ybar = jnp.asarray(rng.normal(size=(m, nd + 1, f)))
    kernel = jax.jit(lambda y, x: so.span_moments(y, x, loc, n_steps, p))(ybar, u)
    xla = jax.jit(lambda y, x: so.moments_xla(y, x, *loc, p=p, n_steps=n_steps))(ybar, u)
    assert kernel.shape == xla.shape == (loc[2].shape[0], (p + 1) * f)
    assert _rel(kernel, xla) < 1e-13


@pytest.mark.slow
@needs_kernel
@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(p=st.integers(1, 7), dim=st.integers(1, 5), m=st.sampled_from([0, 1, 9, 1000, 3001]),
       seed=st.integers(0, 2**31 - 1))
def test_rational_moments_kernel_matches_the_xla_code(p, dim, m, seed):
    rng = np.random.default_rng(seed)
    U, pb = _basis(rng, p)
    loc, n_steps = pb.locator
    u = jnp.asarray(rng.uniform(0.0, 1.0, m))
    ns = loc[2].shape[0]
    # homogeneous coefficients of a curve with weights in [1, 2]: constant weight terms only
    c = rng.normal(size=(ns, p + 1, dim + 1)) * 30.0
    c[:, :, dim] = 0.0
    c[:, 0, dim] = rng.uniform(1.0, 2.0, ns)
    coeffs = jnp.asarray(c.reshape(ns, -1))
    ybar = jnp.asarray(rng.normal(size=(m, dim)))
    kernel = jax.jit(lambda y, x: so.rational_moments(y, coeffs, x, loc, n_steps, p))(ybar, u)
    xla = jax.jit(lambda y, x: so.rational_moments_xla(y, coeffs, x, *loc, p=p, n_steps=n_steps))(ybar, u)
    assert _rel(kernel, xla) < 1e-13


@needs_kernel
def test_large_inputs_split_into_parts_give_the_same_table():
    """Above 2^16 parameters the kernel splits the work over XLA's thread pool."""
    rng = np.random.default_rng(3)
    U, pb = _basis(rng, 3, n_interior=40)
    loc, n_steps = pb.locator
    u = _params(rng, U, 400_003)
    ybar = jnp.asarray(rng.normal(size=(u.shape[0], 1, 3)))
    f = jax.jit(lambda y, x: so.span_moments(y, x, loc, n_steps, 3))
    kernel = f(ybar, u)
    xla = jax.jit(lambda y, x: so.moments_xla(y, x, *loc, p=3, n_steps=n_steps))(ybar, u)
    assert _rel(kernel, xla) < 1e-13
    np.testing.assert_array_equal(np.asarray(f(ybar, u)), np.asarray(kernel))  # deterministic


def test_the_two_maps_are_transposes_of_each_other():
    rng = np.random.default_rng(4)
    p, nd, f = 3, 2, 3
    U, pb = _basis(rng, p)
    loc, n_steps = pb.locator
    u = _params(rng, U, 500)
    c = jnp.asarray(rng.normal(size=(loc[2].shape[0], (p + 1) * f)))
    y = jnp.asarray(rng.normal(size=(500, nd + 1, f)))
    lhs = jnp.vdot(so.span_gather(c, u, loc, n_steps, p, nd), y)
    rhs = jnp.vdot(c, so.span_moments(y, u, loc, n_steps, p))
    assert abs(float(lhs - rhs)) < 1e-12 * abs(float(lhs))
    # and span_gather agrees with the plain XLA code at the located spans
    ref = so.gather_at_spans(c, *pb._locate(u), p, nd)
    assert _rel(so.span_gather(c, u, loc, n_steps, p, nd), ref) < 1e-15


@pytest.mark.slow
def test_jacobians_vmap_and_parameter_derivatives_of_the_primitives():
    rng = np.random.default_rng(5)
    p, f, m = 3, 2, 40
    U, pb = _basis(rng, p)
    loc, n_steps = pb.locator
    u = jnp.asarray(rng.uniform(0.0, 1.0, m))
    ns = loc[2].shape[0]
    c = jnp.asarray(rng.normal(size=(ns, (p + 1) * f)))
    y = jnp.asarray(rng.normal(size=(m, 2, f)))

    g = lambda cc: so.span_gather(cc, u, loc, n_steps, p, 1)  # noqa: E731
    np.testing.assert_allclose(jax.jacrev(g)(c), jax.jacfwd(g)(c), rtol=0, atol=1e-13)
    h = lambda yy: so.span_moments(yy, u, loc, n_steps, p)  # noqa: E731
    np.testing.assert_allclose(jax.jacrev(h)(y), jax.jacfwd(h)(y), rtol=0, atol=1e-13)

    # vmap over tables (folded into columns), over parameters (one long axis), over both
    cs = jnp.asarray(rng.normal(size=(4, ns, (p + 1) * f)))
    us = jnp.asarray(rng.uniform(0.0, 1.0, (4, m)))
    ys = jnp.asarray(rng.normal(size=(4, m, 2, f)))
    for out, ref in [
        (jax.vmap(lambda cc: so.span_gather(cc, u, loc, n_steps, p, 1))(cs),
         [so.span_gather(cc, u, loc, n_steps, p, 1) for cc in cs]),
        (jax.vmap(lambda x: so.span_gather(c, x, loc, n_steps, p, 1))(us),
         [so.span_gather(c, x, loc, n_steps, p, 1) for x in us]),
        (jax.vmap(lambda cc, x: so.span_gather(cc, x, loc, n_steps, p, 1))(cs, us),
         [so.span_gather(cc, x, loc, n_steps, p, 1) for cc, x in zip(cs, us)]),
        (jax.vmap(lambda yy: so.span_moments(yy, u, loc, n_steps, p), in_axes=2)(jnp.moveaxis(ys, 0, 2)),
         [so.span_moments(yy, u, loc, n_steps, p) for yy in ys]),
        (jax.vmap(lambda yy, x: so.span_moments(yy, x, loc, n_steps, p))(ys, us),
         [so.span_moments(yy, x, loc, n_steps, p) for yy, x in zip(ys, us)]),
    ]:
        np.testing.assert_allclose(np.asarray(out), np.stack(ref), rtol=1e-14, atol=1e-13)

    # d/du of the value rows is the first-derivative rows (u away from the knots)
    du = jnp.asarray(rng.normal(size=m))
    _, tangent = jax.jvp(lambda x: so.span_gather(c, x, loc, n_steps, p, 0), (u,), (du,))
    ders = so.span_gather(c, u, loc, n_steps, p, 1)[:, 1]
    np.testing.assert_allclose(tangent[:, 0], ders * du[:, None], rtol=1e-13, atol=1e-13)
    # and the moments' derivative in u matches central differences (the table is smooth in u)
    yv = y[:, :1]
    _, tm = jax.jvp(lambda x: so.span_moments(yv, x, loc, n_steps, p), (u,), (du,))
    eps = 1e-6
    fd = (so.span_moments(yv, u + eps * du, loc, n_steps, p)
          - so.span_moments(yv, u - eps * du, loc, n_steps, p)) / (2 * eps)
    np.testing.assert_allclose(tm, fd, rtol=1e-6, atol=1e-6)
    # moving the centres moves t = u - c_s the other way
    dcent = jnp.asarray(rng.normal(size=ns))
    s, _ = pb._locate(u)
    _, tc = jax.jvp(lambda cen: so.span_gather(c, u, (*loc[:2], cen, *loc[3:]), n_steps, p, 0),
                    (loc[2],), (dcent,))
    np.testing.assert_allclose(tc[:, 0], -ders * dcent[s][:, None], rtol=1e-13, atol=1e-13)


@pytest.mark.slow
def test_disabling_the_kernels_selects_the_xla_code_with_the_same_numbers(tmp_path):
    code = (
        "import json, numpy as np, jax, jax.numpy as jnp; import aortaiga;"
        "from aortaiga.splines import span_ops as so, curve, piecewise_polynomial, PiecewiseBasis;"
        "from aortaiga.splines import open_knot_vector;"
        "rng = np.random.default_rng(7); U = open_knot_vector(np.sort(rng.uniform(0, 1, 20)), 3);"
        "P = jnp.asarray(rng.normal(size=(24, 3))); u = jnp.asarray(rng.uniform(0, 1, 5000));"
        "g = jnp.asarray(rng.normal(size=(5000, 3))); pb = PiecewiseBasis(U, 3);"
        "G = jax.grad(lambda P: jnp.sum(piecewise_polynomial(pb, P)(u) * g))(P);"
        "print(json.dumps([so.KERNEL, np.asarray(G).tolist()]))"
    )
    runs = {}
    for flag in ("0", "1"):
        env = dict(os.environ, AORTAIGA_DISABLE_KERNELS=flag)
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                             check=True, env=env).stdout.strip().splitlines()[-1]
        runs[flag] = json.loads(out)
    assert runs["1"][0] == {"available": False, "reason": "disabled by AORTAIGA_DISABLE_KERNELS"}
    if not so.KERNEL["reason"].startswith("disabled"):  # (this process may run disabled too)
        assert runs["0"][0]["available"] == so.KERNEL["available"]
    np.testing.assert_allclose(runs["0"][1], runs["1"][1], rtol=1e-13, atol=1e-12)


@needs_kernel
def test_an_exported_program_with_a_kernel_call_runs_after_reloading(tmp_path):
    rng = np.random.default_rng(8)
    U, pb = _basis(rng, 3)
    loc, n_steps = pb.locator
    u = _params(rng, U, 2000)
    ybar = jnp.asarray(rng.normal(size=(2000, 1, 3)))

    def fn(y, x):
        return so.span_moments(y, x, loc, n_steps, 3)

    before = _exported.directory()
    try:
        _exported.set_directory(tmp_path)
        _exported._programs.clear()
        first = _exported.call(fn, (ybar, u), jnp.zeros(()))
        _exported._programs.clear()
        again = _exported.call(fn, (ybar, u), jnp.zeros(()))
    finally:
        _exported.set_directory(before)
        _exported._programs.clear()
    assert len(list(tmp_path.glob("*.jaxexport"))) == 1
    np.testing.assert_array_equal(np.asarray(again), np.asarray(first))
    assert _rel(first, fn(ybar, u)) == 0.0
