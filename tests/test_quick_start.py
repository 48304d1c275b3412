"""The package and the command line start without JAX: ``import aortaiga`` is lazy (PEP 562),
and ``--help``, a bad argument and the checks before a command's work import neither JAX nor
matplotlib, pyvista or the solvers."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

import aortaiga

SRC = str(Path(aortaiga.__file__).resolve().parent.parent)
HEAVY = ("jax", "matplotlib", "pyvista", "optimistix", "lineax", "equinox")

_WRAPPER = """
import json, sys
from aortaiga import cli
try:
    code = cli.main(sys.argv[1:])
except SystemExit as exc:
    code = exc.code
print(json.dumps({"code": code, "loaded": [m for m in %r if m in sys.modules]}), file=sys.__stderr__)
""" % (HEAVY,)


def _python(*args, cwd=None) -> subprocess.CompletedProcess:
    env = {"PYTHONPATH": SRC, "PATH": "/usr/bin:/bin", "AORTAIGA_JAX_CACHE": "off"}
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, env=env, cwd=cwd, timeout=120)


def _cli(*argv, cwd=None) -> dict:
    """Run ``aortaiga ARGV`` in a fresh interpreter: its exit code and the heavy modules it loaded."""
    done = _python("-c", _WRAPPER, *map(str, argv), cwd=cwd)
    return json.loads(done.stderr.strip().splitlines()[-1])


def test_import_aortaiga_leaves_jax_out():
    done = _python("-c", "import sys, aortaiga, aortaiga.errors; print(sorted(m for m in %r if m in sys.modules))"
                   % (HEAVY,))
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]"


def test_every_public_name_resolves():
    done = _python("-c", "import aortaiga; [getattr(aortaiga, n) for n in aortaiga.__all__]; "
                         "print(set(aortaiga.__all__) <= set(dir(aortaiga)))")
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "True"
    for name in aortaiga.__all__:
        assert getattr(aortaiga, name) is not None
    with pytest.raises(AttributeError, match="attribute '?nonsense"):
        aortaiga.nonsense  # noqa: B018


# ``iga`` and ``imaging`` import their JAX-using names on first access: the check imports one
# of those (and the iga modules on their own: none may rely on its package importing _config).
@pytest.mark.parametrize("statement", [
    "import aortaiga.splines",
    "import aortaiga.fitting",
    "from aortaiga.iga import solid_wall",
    "from aortaiga.iga import read_nurbs",
    "import aortaiga.iga.files",
    "import aortaiga.iga.multipatch",
    "import aortaiga.geometry",
    "from aortaiga.imaging import ImageField",
    "import aortaiga.imaging.image_field",
])
def test_x64_is_on_once_a_jax_subpackage_is_imported(statement):
    done = _python("-c", f"{statement}; import jax, jax.numpy as jnp; "
                         "print(jax.config.read('jax_enable_x64'), jnp.zeros(1).dtype)")
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "True float64"


@pytest.mark.parametrize("argv, code", [
    (["--help"], 0),
    (["reconstruct", "--help"], 0),
    (["reconstruct"], 2),  # argparse: the folder and -o are missing
    (["reconstruct", "no-such-folder", "-o", "out", "--degree", "9"], 2),
    (["reconstruct", "no-such-folder", "-o", "out", "--first-slice", "8", "--last-slice", "2"], 2),
    (["--version"], 0),
])
def test_quick_answers_import_nothing_heavy(argv, code, tmp_path):
    result = _cli(*argv, cwd=tmp_path)
    assert result == {"code": code, "loaded": []}
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("package", ["iga", "imaging"])
def test_lazy_subpackage_names_resolve(package):
    done = _python("-c", f"import aortaiga.{package} as m; [getattr(m, n) for n in m.__all__]; "
                         "print(set(m.__all__) <= set(dir(m)), callable(m.__dict__.get('export', len)))")
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "True True"


def test_iga_export_is_the_function_after_its_submodule_loads():
    done = _python("-c", "import aortaiga.iga.export_stl; from aortaiga.iga import export; "
                         "import aortaiga; print(export.__name__, aortaiga.export is export)")
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "export True"


@pytest.mark.parametrize("kind", ["nurbs", "bad-knots", "dicom", "not-json"])
def test_info_and_file_checks_import_no_jax(kind, tmp_path):
    if kind in ("nurbs", "bad-knots"):
        # bad-knots: valid JSON schema, but an interior knot of multiplicity 2 > degree 1, which
        # only the spline's own checks see: info refuses it as reading the file would
        path = tmp_path / "line.json"
        knots = [0, 0, 1, 1] if kind == "nurbs" else [0, 0, 0.5, 0.5, 1, 1]
        path.write_text(json.dumps({
            "format": "aortaiga.nurbs", "version": 1, "kind": "curve", "degrees": [1], "knots": [knots],
            "periodic": [False], "control_points": [[i, 0, 0] for i in range(len(knots) - 2)],
            "weights": [1] * (len(knots) - 2), "units": "mm", "frame": "LPS"}))
        result = _cli("info", path)
        assert result["code"] == (0 if kind == "nurbs" else 2)
    elif kind == "dicom":
        (tmp_path / "empty").mkdir()
        result = _cli("info", tmp_path / "empty")
    else:
        path = tmp_path / "broken.json"
        path.write_text("{not json")
        result = _cli("export", path, "--to", "stl", "-o", tmp_path / "x.stl")
    assert result["loaded"] == []


def test_python_m_aortaiga():
    done = _python("-m", "aortaiga", "--help")
    assert done.returncode == 0, done.stderr
    assert "reconstruct" in done.stdout
