"""The ``iga`` (Scott et al. 2011) and ``aortaiga.bezier`` exports, checked by an independent
assembly: the files are parsed here, the Bernstein basis is built here (math.comb), times our
extraction operators, rationalised with the file's weights; the surface area of exact shapes
and the points of random rational surfaces (open and periodic) must come out right."""

from __future__ import annotations

import json
from math import comb

import numpy as np
import pytest

from aortaiga.errors import ExportError
from aortaiga.iga.export import export
from aortaiga.splines import NURBS, construct
from aortaiga.splines.knots import open_uniform_knot_vector, periodic_knot_vector
from aortaiga.splines.refine import refine


# --- an independent reader and assembly ---------------------------------------------------
def parse_iga(text: str) -> dict:
    """Minimal reader of the Scott et al. (2011) extraction text."""
    lines = [ln.split() for ln in text.splitlines() if ln.strip() and not ln.startswith("#")]
    out = {"nodes": [], "elements": [], "sets": {}}
    i = 0
    while i < len(lines):
        tok = lines[i]
        if tok[0] == "type":
            out["type"] = tok[1]
        elif tok[0] == "nodeN":
            out["nodeN"] = int(tok[1])
        elif tok[0] == "elemN":
            out["elemN"] = int(tok[1])
        elif tok[0] == "node":
            out["nodes"].append([float(x) for x in tok[1:5]])
        elif tok[0] == "belem":
            nshl, p, q = (int(x) for x in tok[1:4])
            ien = [int(x) for x in lines[i + 1]]
            C = [[float(x) for x in lines[i + 2 + a]] for a in range(nshl)]
            out["elements"].append({"p": p, "q": q, "ien": ien, "C": np.array(C)})
            i += 1 + nshl
        elif tok[0] == "set":
            n, name, kind = int(tok[1]), tok[2], tok[3]
            vals = [int(x) for x in tok[4:]]
            assert kind == "side" and len(vals) == 2 * n
            out["sets"][name] = list(zip(vals[::2], vals[1::2]))
        i += 1
    return out


def _bernstein_1d(p: int, t: np.ndarray):
    """Bernstein polynomials of degree p on [0, 1] and their derivatives: (M, p+1) each."""
    t = np.asarray(t, dtype=np.float64)[:, None]
    i = np.arange(p + 1)[None, :]
    c = np.array([comb(p, k) for k in range(p + 1)], dtype=np.float64)[None, :]
    B = c * t**i * (1 - t) ** (p - i)
    # d/dt t^i (1-t)^(p-i) = i t^(i-1) (1-t)^(p-i) - (p-i) t^i (1-t)^(p-i-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        a = np.where(i > 0, i * t ** np.maximum(i - 1, 0) * (1 - t) ** (p - i), 0.0)
        b = np.where(p - i > 0, (p - i) * t**i * (1 - t) ** np.maximum(p - i - 1, 0), 0.0)
    return B, c * (a - b)


def element_geometry(P, w, ien, C, p, q, xi, eta):
    """Points and tangents of one element at local (xi, eta) in [0, 1]^2: R = w N / W with
    N = C B, B the tensor Bernstein basis (u fastest)."""
    Bu, dBu = _bernstein_1d(p, xi)
    Bv, dBv = _bernstein_1d(q, eta)
    B = (Bu[:, None, :] * Bv[:, :, None]).reshape(len(xi), -1)  # index i + (p+1) j
    Bx = (dBu[:, None, :] * Bv[:, :, None]).reshape(len(xi), -1)
    By = (Bu[:, None, :] * dBv[:, :, None]).reshape(len(xi), -1)
    we, Pe = w[ien], P[ien]
    out = []
    for M in (B, Bx, By):
        N = M @ C.T  # (M, nshl): N_a = sum_b C[a, b] B_b
        out.append((N * we[None, :]) @ np.concatenate([Pe, np.ones((len(ien), 1))], 1))
    (H, Hx, Hy) = out  # homogeneous sums: (sum w N P, sum w N)
    X = H[:, :3] / H[:, 3:]
    Xx = (Hx[:, :3] - Hx[:, 3:] * X) / H[:, 3:]
    Xy = (Hy[:, :3] - Hy[:, 3:] * X) / H[:, 3:]
    return X, Xx, Xy


def assembled_area(P, w, elements, n_gauss: int = 10) -> float:
    g, gw = np.polynomial.legendre.leggauss(n_gauss)
    t, tw = (g + 1) / 2, gw / 2
    XI, ETA = np.meshgrid(t, t, indexing="ij")
    W = np.outer(tw, tw).ravel()
    total = 0.0
    for el in elements:
        _, Xx, Xy = element_geometry(P, w, el["ien"], el["C"], el["p"], el["q"], XI.ravel(), ETA.ravel())
        total += float(np.linalg.norm(np.cross(Xx, Xy), axis=1) @ W)
    return total  # Jacobian of the element's parameter box cancels: dX/dxi already includes it


def reference_points(spline: NURBS, u, v) -> np.ndarray:
    """Direct evaluation with scipy's B-spline basis (periodic functions folded)."""
    from scipy.interpolate import BSpline

    mats = []
    for k, x in enumerate((u, v)):
        U, p = np.asarray(spline.knots[k]), spline.degrees[k]
        n = U.size - p - 1
        x = np.asarray(x, dtype=np.float64)
        if spline.periodic[k]:  # wrap into [U[p], U[n]): U[n] is the seam, i.e. U[p]
            x = U[p] + np.mod(x - U[p], U[n] - U[p])
        B = np.nan_to_num(BSpline(U, np.eye(n), p, extrapolate=False)(x))
        if spline.periodic[k]:
            B[:, :p] += B[:, n - p :]
            B = B[:, : n - p]
        mats.append(B)
    nu, nv = mats[0].shape[1], mats[1].shape[1]
    wt = np.asarray(spline.weights)[:nu, :nv]
    h = np.concatenate([np.asarray(spline.control_points)[:nu, :nv] * wt[..., None], wt[..., None]], -1)
    H = np.einsum("mi,mj,ijk->mk", mats[0], mats[1], h)
    return H[:, :3] / H[:, 3:]


def random_surface(rng, periodic_u: bool) -> NURBS:
    p, q = int(rng.integers(1, 4)), int(rng.integers(1, 4))
    nv = int(rng.integers(q + 1, q + 4))
    V = open_uniform_knot_vector(nv, q)
    if periodic_u:
        m_seg = int(rng.integers(max(2, p), 6))
        br = np.sort(np.concatenate([[0.0, 1.0], rng.uniform(0, 1, m_seg - 1)]))
        U = periodic_knot_vector(br, p)
        m = U.size - 2 * p - 1
        cp = rng.normal(size=(m + p, nv, 3))
        w = rng.uniform(0.5, 2.0, size=(m + p, nv))
        for k in range(p):
            cp[m + k], w[m + k] = cp[k], w[k]
    else:
        nu = int(rng.integers(p + 1, p + 5))
        U = open_uniform_knot_vector(nu, p)
        cp = rng.normal(size=(nu, nv, 3))
        w = rng.uniform(0.5, 2.0, size=(nu, nv))
    return NURBS((U, V), cp, (p, q), weights=w, periodic=(periodic_u, False))


# --- tests -------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "shape, exact",
    [
        (lambda: refine(construct.cylinder(2.0, 5.0, periodic=True), elevate=[1, 2], h=[2, 3]),
         2 * np.pi * 2.0 * 5.0),
        (lambda: construct.torus_sector(10.0, 3.0, np.deg2rad(120), periodic=True),
         2 * np.pi * 3.0 * 10.0 * np.deg2rad(120)),
        (lambda: construct.scordelis_lo_roof(), 25.0 * np.deg2rad(80) * 50.0),
    ],
    ids=["cylinder", "torus_sector", "roof"],
)
def test_independent_assembly_integrates_exact_area(tmp_path, shape, exact):
    s = shape()
    iga = parse_iga(export(s, "iga", tmp_path / "s.iga").read_text())
    assert iga["type"] == "surface"
    assert len(iga["nodes"]) == iga["nodeN"] and len(iga["elements"]) == iga["elemN"]
    nodes = np.array(iga["nodes"])
    area = assembled_area(nodes[:, :3], nodes[:, 3], iga["elements"])
    assert abs(area / exact - 1) < 1e-12, (area, exact)
    # the same from the aortaiga.bezier JSON
    obj = json.loads(export(s, "bezier", tmp_path / "s.bezier.json").read_text())
    assert obj["format"] == "aortaiga.bezier" and obj["version"] == 1
    els = [{"ien": e["ien"], "C": np.array(e["extraction"]), "p": obj["degrees"][0], "q": obj["degrees"][1]}
           for e in obj["elements"]]
    area_json = assembled_area(np.array(obj["control_points"]), np.array(obj["weights"]), els)
    assert abs(area_json / exact - 1) < 1e-12
    if s.periodic[0]:
        assert set(iga["sets"]) == {"inlet", "outlet"}
    else:
        assert set(iga["sets"]) == {"inlet", "outlet", "u_start", "u_end"}


@pytest.mark.parametrize("seed", range(6))
def test_independent_assembly_reproduces_direct_evaluation(tmp_path, seed):
    rng = np.random.default_rng(100 + seed)
    s = random_surface(rng, periodic_u=bool(seed % 2))
    iga = parse_iga(export(s, "iga", tmp_path / "r.iga").read_text())
    obj = json.loads(export(s, "bezier", tmp_path / "r.bezier.json").read_text())
    nodes = np.array(iga["nodes"])
    P, w = nodes[:, :3], nodes[:, 3]
    n_unique = (s.shape[0] - (s.degrees[0] if s.periodic[0] else 0)) * s.shape[1]
    assert P.shape[0] == n_unique  # periodic duplicates are one node
    for el_iga, el_json in zip(iga["elements"], obj["elements"]):
        assert el_iga["ien"] == el_json["ien"]
        np.testing.assert_array_equal(el_iga["C"], np.array(el_json["extraction"]))
        (u0, u1), (v0, v1) = el_json["param_bounds"]
        xi, eta = rng.uniform(0, 1, 25), rng.uniform(0, 1, 25)
        X, _, _ = element_geometry(P, w, el_iga["ien"], el_iga["C"], el_iga["p"], el_iga["q"], xi, eta)
        ref = reference_points(s, u0 + (u1 - u0) * xi, v0 + (v1 - v0) * eta)
        np.testing.assert_allclose(X, ref, atol=1e-12 * (1 + np.abs(ref).max()), rtol=0)


def test_periodic_seam_shares_functions(tmp_path):
    """C^{p-1} across the seam: on a periodic spline with a simple seam knot, the first and the
    last element of a row share p functions per v-function (as any two neighbours do)."""
    rng = np.random.default_rng(7)
    while True:
        r = random_surface(rng, periodic_u=True)
        if r.degrees[0] >= 2:
            break
    obj = json.loads(export(r, "bezier", tmp_path / "r.bezier.json").read_text())
    lows = np.array([e["param_bounds"][0][0] for e in obj["elements"]])
    vlo = np.array([e["param_bounds"][1][0] for e in obj["elements"]])
    row = vlo == vlo.min()
    first = int(np.flatnonzero(row & (lows == lows[row].min()))[0])
    last = int(np.flatnonzero(row & (lows == lows[row].max()))[0])
    shared = set(obj["elements"][first]["ien"]) & set(obj["elements"][last]["ien"])
    assert len(shared) == r.degrees[0] * (r.degrees[1] + 1)
    iga = parse_iga(export(r, "iga", tmp_path / "r.iga").read_text())
    assert iga["elements"][first]["ien"] == obj["elements"][first]["ien"]


def test_bad_input_writes_nothing(tmp_path):
    with pytest.raises(ExportError, match="surface"):
        export(construct.circle(1.0), "iga", tmp_path / "c.iga")
    with pytest.raises(ExportError, match="NURBS"):
        export({"format": "aortaiga.nurbs"}, "bezier", tmp_path / "d.json")
    assert list(tmp_path.iterdir()) == []


def test_cli_export_every_format(tmp_path, capsys):
    """`aortaiga export IN.json --to FORMAT -o FILE` for every format, in-process; a bad input
    file exits 2 with one line and writes nothing."""
    from aortaiga.cli import main
    from aortaiga.iga.export import FORMATS, default_suffix
    from aortaiga.iga.files import write_nurbs

    src = write_nurbs(tmp_path / "tube.json", construct.cylinder(5.0, 20.0, periodic=True))
    for fmt in FORMATS:
        out = tmp_path / f"tube{default_suffix(fmt)}"
        assert main(["export", str(src), "--to", fmt, "-o", str(out)]) == 0
        assert out.exists() and out.stat().st_size > 0
    assert (tmp_path / "tube.physics.iga.json").exists()  # Kratos companions
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "aortaiga.nurbs", "version": 1, "kind": "surface"}')
    capsys.readouterr()
    assert main(["export", str(bad), "--to", "mfem", "-o", str(tmp_path / "bad.mesh")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("aortaiga export: error:")
    assert not (tmp_path / "bad.mesh").exists()
    assert main(["export", str(src), "--to", "abaqus", "-o", str(tmp_path / "x.inp")]) == 2
