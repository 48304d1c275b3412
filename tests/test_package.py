import jax.numpy as jnp
import pytest

import aortaiga
from aortaiga import errors
from aortaiga.splines import (
    curve,
    open_uniform_knot_vector,
    periodic_knot_vector,
    uniform_periodic_knot_vector,
    validate_knot_vector,
)


def test_float64_on_import():
    assert jnp.zeros(3).dtype == jnp.float64
    aortaiga.require_x64()


def test_reference_periodic_knots():
    # The reference's closed cubic: t_i = i - 3, i = 0..n+6 for n segments.
    n = 20
    u = uniform_periodic_knot_vector(n, 3)
    assert u.tolist() == [float(i - 3) for i in range(n + 7)]


def test_nonuniform_periodic_knots():
    u = periodic_knot_vector([0, 1, 3, 4, 7], 2)
    assert u.tolist() == [-4, -3, 0, 1, 3, 4, 7, 8, 10]


@pytest.mark.parametrize(
    "knots, degree, n, match",
    [
        ([0, 0, 1, 0.5, 1, 1], 1, None, "non-decreasing"),
        ([0, 0, float("nan"), 1, 1], 1, None, "NaN"),
        ([0, 0, 0, 0.5, 0.5, 0.5, 1, 1, 1], 2, None, "multiplicity"),
        ([0, 0, 0, 0, 0, 1, 1, 1, 1], 3, None, "end knot"),
        ([0, 0, 0, 1, 1, 1], 2, 4, "need 7 knots"),
    ],
)
def test_bad_knot_vectors(knots, degree, n, match):
    with pytest.raises(errors.KnotVectorError, match=match):
        validate_knot_vector(knots, degree, n_control=n)


def test_bad_periodic_knots():
    with pytest.raises(errors.KnotVectorError, match="not periodic"):
        validate_knot_vector([-2, -1, 0, 1, 2, 5, 6, 7], 2, periodic=True)


def test_spline_validation():
    u = open_uniform_knot_vector(5, 3)
    with pytest.raises(errors.KnotVectorError, match="need 8 knots"):
        curve(u, jnp.zeros((4, 3)), 3)
    with pytest.raises(errors.ShapeError, match="axes"):
        curve(u, jnp.zeros(5), 3)
    with pytest.raises(errors.WeightError):
        curve(u, jnp.zeros((5, 3)), 3, weights=[1, 1, 0, 1, 1])
    with pytest.raises(errors.ShapeError, match="repeat"):
        curve(uniform_periodic_knot_vector(4, 3), jnp.arange(21.0).reshape(7, 3), 3, periodic=True)


def test_degree_zero_knots_are_valid():
    u = validate_knot_vector([0, 0.5, 1], 0, n_control=2)
    assert u.tolist() == [0, 0.5, 1]
    with pytest.raises(errors.KnotVectorError, match="multiplicity"):
        validate_knot_vector([0, 0.5, 0.5, 1], 0)
