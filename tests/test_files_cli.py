"""aortaiga.nurbs / aortaiga.bezier v1 files (aortaiga.iga.files) and the refine / extract /
info commands (aortaiga.cli)."""

from __future__ import annotations

import copy
import json
import os
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_refine import random_spline, same_geometry, scipy_eval

import aortaiga  # noqa: F401
from aortaiga import errors
from aortaiga.cli import main
from aortaiga.iga import (
    read_bezier_document,
    read_nurbs,
    read_nurbs_document,
    write_bezier,
    write_nurbs,
)
from aortaiga.splines import bezier_extraction, element_basis, torus_sector


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**32 - 1), periodic=st.lists(st.booleans(), min_size=1, max_size=3),
       rational=st.booleans())
def test_nurbs_round_trip_is_bit_exact(tmp_path, seed, periodic, rational):
    rng = np.random.default_rng(seed)
    s = random_spline(rng, tuple(periodic), rational=rational)
    meta = {"source": "synthetic", "seed": seed, "nested": {"a": [1, 2.5, None, True]}}
    path = write_nurbs(tmp_path / "s.json", s, meta=meta)
    doc = read_nurbs_document(path)
    t = doc.spline
    assert (t.degrees, t.periodic, t.rational) == (s.degrees, s.periodic, s.rational)
    for a, b in zip(t.knots, s.knots):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(np.asarray(t.control_points), np.asarray(s.control_points))
    np.testing.assert_array_equal(np.asarray(t.weights), np.asarray(s.weights))
    assert (doc.units, doc.frame, doc.meta) == ("mm", "LPS", meta)


def test_nurbs_file_layout_follows_the_spec(tmp_path):
    s = torus_sector(20.0, 3.0, 1.0, periodic=True)
    path = write_nurbs(tmp_path / "t.json", s, units="mm", frame="LPS")
    obj = json.loads(path.read_text())
    assert list(obj) == ["format", "version", "kind", "degrees", "knots", "periodic",
                         "control_points", "weights", "units", "frame"]
    assert obj["format"] == "aortaiga.nurbs" and obj["version"] == 1 and obj["kind"] == "surface"
    assert obj["degrees"] == [2, 2] and obj["periodic"] == [True, False]
    assert np.array(obj["control_points"]).shape == (10, 3, 3)
    assert np.array(obj["weights"]).shape == (10, 3)
    assert [len(k) for k in obj["knots"]] == [13, 6]
    # wrapped net: the last p entries in the periodic direction repeat the first p
    assert obj["control_points"][-2:] == obj["control_points"][:2]
    # control point (i, j) goes with N_i(u) M_j(v): a Cox-de Boor evaluation of the raw lists
    u, v = 0.3, 0.7
    ref = scipy_eval(s, [[u], [v]]).reshape(3)
    import scipy.interpolate as si

    Nu = si.BSpline.design_matrix([u], np.array(obj["knots"][0]), 2).toarray()[0]
    Nv = si.BSpline.design_matrix([v], np.array(obj["knots"][1]), 2).toarray()[0]
    P, W = np.array(obj["control_points"]), np.array(obj["weights"])
    num = np.einsum("i,j,ijc->c", Nu, Nv, P * W[..., None])
    den = np.einsum("i,j,ij->", Nu, Nv, W)
    np.testing.assert_allclose(num / den, ref, rtol=0, atol=1e-13)


def test_bezier_file_round_trip_and_spec(tmp_path):
    rng = np.random.default_rng(4)
    s = random_spline(rng, (True, False))
    ext = bezier_extraction(s)
    path = write_bezier(tmp_path / "b.bezier.json", ext, meta={"k": 1})
    obj = json.loads(path.read_text())
    assert obj["format"] == "aortaiga.bezier" and obj["version"] == 1
    assert set(obj) == {"format", "version", "degrees", "periodic", "control_points", "weights",
                        "elements", "units", "frame", "meta"}
    el = obj["elements"][0]
    nloc = (s.degrees[0] + 1) * (s.degrees[1] + 1)
    assert set(el) == {"ien", "extraction", "param_bounds"}
    assert len(el["ien"]) == nloc and np.array(el["extraction"]).shape == (nloc, nloc)
    assert np.array(el["param_bounds"]).shape == (2, 2)
    back = read_bezier_document(path).extraction
    np.testing.assert_array_equal(back.operators, ext.operators)
    np.testing.assert_array_equal(back.ien, ext.ien)
    np.testing.assert_array_equal(back.param_bounds, ext.param_bounds)
    np.testing.assert_array_equal(np.asarray(back.control_points), np.asarray(ext.control_points))
    assert back.n_elements == ext.n_elements
    # the file alone reproduces the geometry: R_a = w_a N_a / sum_b w_b N_b
    e = 3
    b = back.param_bounds[e]
    x = b[:, 0] + np.array([[0.25, 0.6]]) * (b[:, 1] - b[:, 0])
    R, _ = element_basis(back, e, x)
    np.testing.assert_allclose(np.asarray(R) @ np.asarray(back.control_points)[back.ien[e]],
                               scipy_eval(s, [[x[0, 0]], [x[0, 1]]]).reshape(1, 3), rtol=0, atol=1e-12)


def _valid_obj():
    rng = np.random.default_rng(11)
    s = random_spline(rng, (False, True), degrees=[2, 2])
    from aortaiga.iga import nurbs_to_dict

    return nurbs_to_dict(s)


def _set(path, value):
    def mutate(obj):
        target = obj
        for key in path[:-1]:
            target = target[key]
        target[path[-1]] = value
        return obj
    return mutate


def _nan_text(obj):
    return json.dumps(obj).replace('"weights": [[', '"weights": [[NaN, ', 1)


BAD = [
    ("format", _set(["format"], "aortaiga.mesh"), "format is 'aortaiga.mesh'"),
    ("bezier-format", _set(["format"], "aortaiga.bezier"), "this is an aortaiga.bezier file"),
    ("version", _set(["version"], 2), "unsupported version 2"),
    ("version-bool", _set(["version"], True), "unsupported version True"),
    ("kind", _set(["kind"], "volume"), "kind 'volume' does not match"),
    ("ragged", lambda o: (o["control_points"][0].pop(), o)[1], "control_points"),
    ("dim2", lambda o: _set(["control_points"], [[p[:2] for p in row] for row in o["control_points"]])(o),
     "shape"),
    ("weights-shape", lambda o: _set(["weights"], o["weights"][:-1])(o), "'weights' has shape"),
    ("knots-decreasing", lambda o: (o["knots"][0].__setitem__(3, o["knots"][0][5] + 1.0), o)[1],
     "not non-decreasing"),
    ("knots-length", lambda o: (o["knots"][0].append(o["knots"][0][-1]), o)[1], "knots[0] has"),
    ("weight-zero", lambda o: (o["weights"][1].__setitem__(0, 0.0), o)[1], "strictly positive"),
    ("weight-negative", lambda o: (o["weights"][1].__setitem__(0, -1.0), o)[1], "strictly positive"),
    ("string-number", lambda o: (o["weights"][1].__setitem__(0, "1.0"), o)[1], "'weights'"),
    ("bool-degree", _set(["degrees"], [True, 2]), "'degrees'"),
    ("unknown-key", _set(["colour"], "red"), "unknown key(s) 'colour'"),
    ("missing-key", lambda o: (o.pop("units"), o)[1], "missing the key(s) 'units'"),
    ("periodic-type", _set(["periodic"], [0, 1]), "booleans"),
    ("not-wrapped", lambda o: (o["control_points"][0].__setitem__(-1, [9e3, 9e3, 9e3]), o)[1], "repeat"),
    ("meta", _set(["meta"], [1, 2]), "'meta' must be a JSON object"),
]


@pytest.mark.parametrize("name, mutate, match", BAD, ids=[b[0] for b in BAD])
def test_strict_reader_rejects(tmp_path, name, mutate, match):
    obj = mutate(copy.deepcopy(_valid_obj()))
    path = tmp_path / f"{name}.json"
    path.write_text(json.dumps(obj))
    with pytest.raises(errors.FileFormatError) as info:
        read_nurbs(path)
    msg = str(info.value)
    assert match in msg and "\n" not in msg and str(path) in msg


@pytest.mark.parametrize("text, match", [
    ("", "not valid JSON"),
    ("[1, 2]", "expected a JSON object"),
    ("{\"format\": \"aortaiga.nurbs\", \"version\": 1, \"x\": NaN}", "NaN is not allowed"),
])
def test_reader_rejects_non_json_and_nan(tmp_path, text, match):
    path = tmp_path / "x.json"
    path.write_text(text)
    with pytest.raises(errors.FileFormatError, match=match):
        read_nurbs(path)
    path.write_text(_nan_text(_valid_obj()))
    with pytest.raises(errors.FileFormatError, match="NaN"):
        read_nurbs(path)


def test_failed_write_leaves_nothing(tmp_path):
    s = random_spline(np.random.default_rng(0), (False,))
    with pytest.raises(errors.InputError, match="meta"):
        write_nurbs(tmp_path / "out.json", s, meta={"bad": object()})
    s2 = random_spline(np.random.default_rng(0), (False,), dim=2)
    with pytest.raises(errors.ShapeError, match="3D"):
        write_nurbs(tmp_path / "out.json", s2)
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------


@pytest.fixture
def tube_file(tmp_path):
    return write_nurbs(tmp_path / "tube.json", torus_sector(20.0, 3.0, 1.5, periodic=True), meta={"case": "cli"})


def test_cli_refine_extract_info(tmp_path, tube_file, capsys):
    out = tmp_path / "fine.json"
    assert main(["refine", str(tube_file), "-o", str(out), "--h", "2", "--elevate-v", "1",
                 "--insert-u", "0.1,0.1", "--k-refine"]) == 0
    fine = read_nurbs_document(out)
    orig = read_nurbs(tube_file)
    assert fine.spline.degrees == (2, 3) and fine.meta == {"case": "cli"}
    assert same_geometry(orig, fine.spline, np.random.default_rng(0)) < 1e-12
    # k-refinement: the inserted v-knot 0.5 is simple in the cubic direction (C^2)
    assert np.count_nonzero(np.asarray(fine.spline.knots[1]) == 0.5) == 1
    capsys.readouterr()
    assert main(["info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "direction u: degree 2, periodic (closed)" in text and "direction v: degree 3, open" in text
    assert "C^0 at 0.1," in text and "C^1 at 0.125," in text  # 0.1 inserted twice, p = 2
    assert "C^2 at 0.5" in text and "C^0 at the seam" in text
    assert "total: 18 elements" in text  # u: 4 elements x 2 + the split at 0.1; v: 2
    bez = tmp_path / "fine.bezier.json"
    assert main(["extract", str(out), "-o", str(bez)]) == 0
    ext = read_bezier_document(bez).extraction
    assert ext.ien.shape == (18, 12)
    capsys.readouterr()
    assert main(["info", str(bez)]) == 0
    assert "aortaiga.bezier v1" in capsys.readouterr().out


@pytest.mark.parametrize("args, match", [
    (["--insert-w", "0.5"], "direction 'w' does not exist"),
    (["--insert-u", "7"], "outside the periodic domain"),
    (["--h", "0"], "n >= 1"),
])
def test_cli_bad_requests_write_nothing(tmp_path, tube_file, capsys, args, match):
    out = tmp_path / "never.json"
    assert main(["refine", str(tube_file), "-o", str(out)] + args) == 2
    err = capsys.readouterr().err.strip()
    assert match in err and "\n" not in err
    assert not out.exists()


@pytest.mark.parametrize("command", ["refine", "extract", "info"])
def test_cli_bad_file_exits_nonzero(tmp_path, capsys, command):
    bad = tmp_path / "bad.json"
    obj = _valid_obj()
    obj["weights"][0][0] = -2.0
    bad.write_text(json.dumps(obj))
    out = tmp_path / "out.json"
    argv = [command, str(bad)] + ([] if command == "info" else ["-o", str(out)])
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"aortaiga {command}: error:") and "strictly positive" in err and "\n" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.json"]


def test_cli_info_on_a_folder_without_dicom(tmp_path, capsys):
    assert main(["info", str(tmp_path)]) == 2
    assert "\n" not in capsys.readouterr().err.strip()


def test_cli_as_subprocess(tmp_path, tube_file):
    out = tmp_path / "sub.json"
    run = subprocess.run([sys.executable, "-m", "aortaiga.cli", "refine", str(tube_file), "-o", str(out),
                          "--elevate-u", "1"], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    assert read_nurbs(out).degrees == (3, 2)
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "aortaiga.nurbs", "version": 7}')
    run = subprocess.run([sys.executable, "-m", "aortaiga.cli", "extract", str(bad), "-o", str(tmp_path / "x.json")],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 2
    assert run.stderr.strip().count("\n") == 0 and "unsupported version 7" in run.stderr
    assert not (tmp_path / "x.json").exists()


def test_cli_entry_compiles_quickly_unless_told_otherwise(monkeypatch):
    import os

    from aortaiga import cli

    monkeypatch.delenv("XLA_FLAGS", raising=False)
    cli._quick_xla_compiles()
    assert os.environ["XLA_FLAGS"] == "--xla_backend_optimization_level=0"
    user = "--xla_force_host_platform_device_count=2 --xla_backend_optimization_level=3"
    monkeypatch.setenv("XLA_FLAGS", user)
    cli._quick_xla_compiles()  # the user's level stays
    assert os.environ["XLA_FLAGS"] == user


def test_cli_entry_turns_numpy_huge_pages_off_unless_told_otherwise(tmp_path):
    # the console command in a fresh process: NumPy's own switch (NUMPY_MADVISE_HUGEPAGE, read
    # when NumPy is imported) is off by default, and a user's setting is kept
    script = ("import os, sys; from aortaiga import cli; cli._no_numpy_hugepages(); "
              "assert 'numpy' not in sys.modules; "
              "from numpy._core.multiarray import _get_madvise_hugepage; "
              "print(os.environ['NUMPY_MADVISE_HUGEPAGE'], _get_madvise_hugepage())")
    for user, expected in ((None, "0 False"), ("1", "1 True")):
        env = {k: v for k, v in os.environ.items() if k != "NUMPY_MADVISE_HUGEPAGE"}
        if user is not None:
            env["NUMPY_MADVISE_HUGEPAGE"] = user
        done = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True)
        assert done.returncode == 0, done.stderr
        assert done.stdout.strip() == expected


def test_checked_input_feeds_the_file_commands(tmp_path, tube_file):
    from aortaiga.file_commands import CheckedFile, check_input, export_file, extract_file

    checked = check_input(tube_file, tmp_path / "a.bezier.json")
    assert isinstance(checked, CheckedFile) and checked.source == str(tube_file)
    assert checked.content.kind == "surface" and checked.content.meta == {"case": "cli"}
    extract_file(checked, tmp_path / "a.bezier.json")
    extract_file(tube_file, tmp_path / "b.bezier.json")
    assert (tmp_path / "a.bezier.json").read_bytes() == (tmp_path / "b.bezier.json").read_bytes()
    export_file(check_input(tube_file, tmp_path / "a.stl"), "stl", tmp_path / "a.stl")
    export_file(tube_file, "stl", tmp_path / "b.stl")
    assert (tmp_path / "a.stl").read_bytes() == (tmp_path / "b.stl").read_bytes()
    with pytest.raises(errors.FileFormatError, match="this is an aortaiga.bezier file"):
        check_input(tmp_path / "a.bezier.json")
