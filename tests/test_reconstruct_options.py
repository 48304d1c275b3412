"""ReconstructOptions: every option of reconstruct, checked on construction."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from aortaiga import ReconstructOptions
from aortaiga.errors import InputError


def test_defaults_and_replace():
    options = ReconstructOptions()
    assert (options.degree, options.points_per_section, options.figures) == (3, 20, True)
    changed = options.replace(figures=False, degree=np.int64(2))
    assert changed.figures is False and changed.degree == 2 and options.figures is True
    assert options.replace() is options
    with pytest.raises(dataclasses.FrozenInstanceError):
        options.degree = 4


def test_an_unknown_option_lists_the_valid_ones():
    with pytest.raises(InputError, match="unknown reconstruct option.*figure.*the options are:.*figures"):
        ReconstructOptions().replace(figure=False)


@pytest.mark.parametrize("changes, message", [
    ({"degree": 0}, "--degree must be between 1 and 5"),
    ({"degree": 2.5}, "degree must be a whole number"),
    ({"points_per_section": 5}, "--points-per-section must be at least 8"),
    ({"n_sections": 3}, "--sections must be at least 5"),
    ({"start_angle_deg": float("inf")}, "--start-angle must be a finite"),
    ({"first_slice": -1}, "--first-slice -1 is negative"),
    ({"first_slice": 9, "last_slice": 3}, "swap them"),
    ({"series": 12}, "series must be a SeriesInstanceUID"),
])
def test_bad_values_are_input_errors(changes, message):
    with pytest.raises(InputError, match=message):
        ReconstructOptions(**changes)
    with pytest.raises(InputError, match=message):
        ReconstructOptions().replace(**changes)


def test_reconstruct_takes_options_and_changes(tmp_path):
    from aortaiga.pipeline import reconstruct

    with pytest.raises(InputError, match="unknown reconstruct option"):
        reconstruct(tmp_path / "in", tmp_path / "out", figurez=False)
    with pytest.raises(InputError, match="options must be a ReconstructOptions"):
        reconstruct(tmp_path / "in", tmp_path / "out", {"degree": 3})
    with pytest.raises(InputError, match="--degree"):
        reconstruct(tmp_path / "in", tmp_path / "out", ReconstructOptions(), degree=7)
    assert not (tmp_path / "out").exists()
