"""Helpers of the reconstruct quality stage against independent references."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from matplotlib.path import Path

from aortaiga.metrics import inside_polygon as _inside_polygon


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n_vertices=st.integers(3, 200), star=st.booleans(),
       offset=st.floats(-8.0, 8.0))
def test_inside_polygon_matches_matplotlib(seed, n_vertices, star, offset):
    # star-shaped sections like the reconstruct's, and arbitrary (self-intersecting) polygons,
    # with the origin inside or outside
    rng = np.random.default_rng(seed)
    if star:
        th = np.sort(rng.uniform(0, 2 * np.pi, n_vertices))
        r = rng.uniform(0.2, 1.5, n_vertices) * rng.uniform(1, 20)
        poly = np.c_[r * np.cos(th), r * np.sin(th)] + offset
    else:
        poly = rng.normal(size=(n_vertices, 2)) * 5 + offset
    xy = rng.uniform(-30, 30, (3000, 2))
    np.testing.assert_array_equal(_inside_polygon(poly, xy), Path(poly).contains_points(xy))
