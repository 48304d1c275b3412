"""Bad input that once slipped through: each must give a typed error / exit 2 and write nothing."""

from __future__ import annotations

import json

import numpy as np
import pytest

from aortaiga import cli, errors
from aortaiga.iga.files import nurbs_to_dict, write_nurbs
from aortaiga.splines import NURBS, cylinder, uniform_periodic_knot_vector


def _periodic_curve(weights=None):
    u = uniform_periodic_knot_vector(5, 3)
    rng = np.random.default_rng(0)
    cp = rng.normal(size=(5, 3))
    cp = np.concatenate([cp, cp[:3]])
    return NURBS((u,), cp, (3,), weights=weights, periodic=(True,))


def test_periodic_weights_must_wrap():
    w = np.ones(8)
    _periodic_curve(w)  # wrapped: fine
    w[0] = 0.5  # the duplicate at index 5 still says 1.0: the seam would open
    with pytest.raises(errors.WeightError, match="weights must repeat"):
        _periodic_curve(w)


def test_seam_knot_multiplicity_is_limited():
    from aortaiga.splines import validate_knot_vector

    # p = 2, seam knot 0 (and its image 1) with multiplicity 3: C^-1 at a closed seam.
    u = [-0.25, 0, 0, 0, 0.25, 0.5, 0.75, 1, 1, 1, 1.25]
    with pytest.raises(errors.KnotVectorError, match="seam"):
        validate_knot_vector(u, 2, periodic=True)


@pytest.fixture()
def tube_file(tmp_path):
    path = tmp_path / "tube.json"
    write_nurbs(path, cylinder(10.0, 50.0), frame="RAS", units="mm")
    return path


def _files(folder):
    return sorted(p.name for p in folder.iterdir())


def test_refine_onto_the_seam_fails_cleanly(tube_file, tmp_path, capsys):
    before = _files(tmp_path)
    # the exact circle already has C0 joints (multiplicity 2); two more at the seam is too many
    rc = cli.main(["refine", str(tube_file), "-o", str(tmp_path / "out.json"), "--insert-u", "0,0"])
    assert rc == 2
    assert _files(tmp_path) == before
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_output_that_is_a_folder(tube_file, tmp_path):
    (tmp_path / "adir").mkdir()
    assert cli.main(["refine", str(tube_file), "-o", str(tmp_path / "adir"), "--h", "2"]) == 2


def test_absurd_refinement_is_refused(tube_file, tmp_path):
    assert cli.main(["refine", str(tube_file), "-o", str(tmp_path / "o.json"), "--elevate-v", "1000000"]) == 2
    assert cli.main(["refine", str(tube_file), "-o", str(tmp_path / "o.json"), "--h", "100000"]) == 2
    assert not (tmp_path / "o.json").exists()


def test_export_bezier_keeps_frame_and_meta(tube_file, tmp_path):
    out = tmp_path / "t.bezier.json"
    assert cli.main(["export", str(tube_file), "--to", "bezier", "-o", str(out)]) == 0
    assert json.loads(out.read_text())["frame"] == "RAS"
