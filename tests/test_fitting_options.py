"""The fits' options objects: frozen, checked on construction, the wrong kind refused with a
FittingError, and a plain FitOptions accepted where a fit has a richer options class."""

import dataclasses

import numpy as np
import pytest

import aortaiga  # noqa: F401
from aortaiga.errors import FittingError
from aortaiga.fitting import (
    FitOptions,
    LoftOptions,
    OdfOptions,
    OpenFitOptions,
    approximate_closed,
    approximate_open,
    fit_orthogonal_closed,
    loft,
)


def _ring(m=24):
    th = np.linspace(0, 2 * np.pi, m, endpoint=False)
    return np.stack([10 * np.cos(th), 7 * np.sin(th)], -1)


def test_options_are_frozen_and_checked():
    with pytest.raises(dataclasses.FrozenInstanceError):
        FitOptions().bucket = True  # type: ignore[misc]
    with pytest.raises(FittingError, match="n_project"):
        FitOptions(n_project=-1)
    with pytest.raises(FittingError, match="anchor_weight"):
        OdfOptions(anchor_weight=-0.1)
    with pytest.raises(FittingError, match="n_foot"):
        OdfOptions(n_foot=0)


def test_the_wrong_options_class_is_a_fitting_error():
    with pytest.raises(FittingError, match="options must be a FitOptions"):
        approximate_closed(_ring(), 8, options=OdfOptions())
    with pytest.raises(FittingError, match="options must be an OdfOptions"):
        fit_orthogonal_closed(_ring(), 8, options=FitOptions())
    with pytest.raises(FittingError, match="LoftOptions"):
        loft([], options=FitOptions())


def test_a_plain_fit_options_serves_the_open_fit_with_its_defaults():
    x = np.cumsum(np.random.default_rng(0).normal(size=(30, 3)), axis=0)
    plain = approximate_open(x, 8, options=FitOptions(bucket=True))
    full = approximate_open(x, 8, options=OpenFitOptions(bucket=True, fix_ends=True, smoothing_order=2))
    np.testing.assert_array_equal(np.asarray(plain.control_points), np.asarray(full.control_points))
