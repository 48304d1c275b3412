"""IGES entity 128 export, checked twice: by an independent reader written here against
IGES 5.3 (fixed 80-column records, section counts, DE/PD pointers, entity 128 parameter layout)
whose surface is evaluated with scipy, and by a real CAD kernel (OpenCASCADE's IGES importer,
through the ``gmsh`` wheel from PyPI)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.interpolate import BSpline

from aortaiga.errors import ExportError
from aortaiga.iga.export import export
from aortaiga.splines import construct
from test_export_iga import random_surface, reference_points


def read_iges_128(text: str) -> dict:
    lines = text.splitlines()
    assert all(len(ln) == 80 for ln in lines)
    sections = {}
    for ln in lines:
        sections.setdefault(ln[72], []).append(ln)
    for letter, recs in sections.items():  # sequence numbers 1..n in each section
        assert [int(r[73:]) for r in recs] == list(range(1, len(recs) + 1))
    t = sections["T"][0]
    counts = {t[k * 8]: int(t[k * 8 + 1 : k * 8 + 8]) for k in range(4)}
    assert counts == {k: len(sections[k]) for k in "SGDP"}
    d1, d2 = sections["D"][:2]
    assert int(d1[0:8]) == 128 and int(d2[0:8]) == 128
    pd_start, pd_count = int(d1[8:16]), int(d2[24:32])
    data = "".join(r[:64] for r in sections["P"][pd_start - 1 : pd_start - 1 + pd_count])
    assert all(int(r[64:72]) == 1 for r in sections["P"])  # back-pointer to DE 1
    data = data.strip()
    assert data.endswith(";")
    tok = [x.strip() for x in data[:-1].split(",")]
    num = [float(x.replace("D", "e")) for x in tok]
    assert int(num[0]) == 128
    k1, k2, m1, m2 = (int(x) for x in num[1:5])
    props = [int(x) for x in num[5:10]]
    pos = 10
    n1, n2 = k1 + 1, k2 + 1
    U = np.array(num[pos : pos + n1 + m1 + 1]); pos += n1 + m1 + 1
    V = np.array(num[pos : pos + n2 + m2 + 1]); pos += n2 + m2 + 1
    W = np.array(num[pos : pos + n1 * n2]).reshape(n2, n1).T; pos += n1 * n2
    P = np.array(num[pos : pos + 3 * n1 * n2]).reshape(n2, n1, 3).transpose(1, 0, 2); pos += 3 * n1 * n2
    bounds = num[pos : pos + 4]
    assert pos + 4 == len(num)
    glob = "".join(r[:72].rstrip() for r in sections["G"])  # blanks pad records
    return {"degrees": (m1, m2), "props": props, "U": U, "V": V, "W": W, "P": P, "bounds": bounds,
            "global": glob}


def _evaluate(e, u, v):
    (p, q) = e["degrees"]
    Bu = BSpline(e["U"], np.eye(e["P"].shape[0]), p)(u)
    Bv = BSpline(e["V"], np.eye(e["P"].shape[1]), q)(v)
    h = np.concatenate([e["P"] * e["W"][..., None], e["W"][..., None]], -1)
    H = np.einsum("mi,mj,ijk->mk", Bu, Bv, h)
    return H[:, :3] / H[:, 3:]


@pytest.mark.parametrize("case", ["cylinder", "roof", "random_periodic", "random_open"])
def test_iges_entity_128_reads_back_to_our_surface(tmp_path, case):
    rng = np.random.default_rng(3)
    if case == "cylinder":
        s = construct.cylinder(4.0, 9.0, periodic=True)
    elif case == "roof":
        s = construct.scordelis_lo_roof()
    else:
        s = random_surface(rng, periodic_u=case == "random_periodic")
    e = read_iges_128(export(s, "iges", tmp_path / "s.igs").read_text(encoding="ascii"))
    assert e["degrees"] == s.degrees
    closed_u, closed_v, polynomial, periodic_u, periodic_v = e["props"]
    assert (periodic_u, periodic_v) == tuple(int(x) for x in s.periodic)
    assert closed_u == int(s.periodic[0]) and closed_v == 0
    assert polynomial == int(bool(np.all(np.asarray(s.weights) == 1)))
    (u0, u1), (v0, v1) = s.domain
    assert e["bounds"] == [u0, u1, v0, v1]
    assert ",2,2HMM," in e["global"]  # unit flag 2 = millimetres
    u = np.concatenate([[u0], rng.uniform(u0, u1, 60)])
    v = np.concatenate([[v0], rng.uniform(v0, v1, 60)])
    np.testing.assert_allclose(_evaluate(e, u, v), reference_points(s, u, v), atol=1e-12 * 50, rtol=0)


def test_iges_bad_input(tmp_path):
    with pytest.raises(ExportError, match="units"):
        export(construct.cylinder(1.0, 1.0), "iges", tmp_path / "a.igs", units="furlong")
    with pytest.raises(ExportError, match="surface"):
        export(construct.circle(1.0), "iges", tmp_path / "a.igs")
    assert not (tmp_path / "a.igs").exists()


@pytest.mark.parametrize("case", ["cylinder", "random_periodic", "random_open"])
def test_opencascade_reads_our_iges(tmp_path, case):
    """A real CAD kernel: gmsh's OpenCASCADE IGES importer loads the entity-128 surface and its
    evaluation agrees with ours."""
    gmsh = pytest.importorskip("gmsh")
    rng = np.random.default_rng(8)
    s = construct.cylinder(4.0, 9.0, periodic=True) if case == "cylinder" else \
        random_surface(rng, periodic_u=case == "random_periodic")
    path = export(s, "iges", tmp_path / "s.igs")
    gmsh.initialize()
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.model.occ.importShapes(str(path))
        gmsh.model.occ.synchronize()
        faces = gmsh.model.getEntities(2)
        assert len(faces) == 1
        tag = faces[0][1]
        assert "BSpline" in gmsh.model.getType(2, tag)
        lo, hi = gmsh.model.getParametrizationBounds(2, tag)
        (u0, u1), (v0, v1) = s.domain
        np.testing.assert_allclose([lo[0], hi[0], lo[1], hi[1]], [u0, u1, v0, v1], atol=1e-12)
        u, v = rng.uniform(u0, u1, 50), rng.uniform(v0, v1, 50)
        X = np.array(gmsh.model.getValue(2, tag, np.stack([u, v], 1).ravel().tolist())).reshape(-1, 3)
    finally:
        gmsh.finalize()
    scale = 1 + float(np.abs(np.asarray(s.control_points)).max())
    np.testing.assert_allclose(X, reference_points(s, u, v), atol=1e-10 * scale, rtol=0)
