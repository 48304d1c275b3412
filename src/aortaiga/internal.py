"""Building blocks for code that extends aortaiga, without the promise of the public API.

As ``lineax.internal`` does, this module hands on pieces that are useful beyond their one
user but are not part of :mod:`aortaiga`'s public names (``docs/api.md``): they may change
between releases without notice. Everything here is float64, in the units of its caller
(geometry in mm LPS).
"""

from __future__ import annotations

from ._config import device_array, host_or_traced, is_traced
from ._plane_sampling import PlaneSample, PlaneSampler
from .splines.basis import SpanLookup, design_matrix_csr, horner, wrap_periodic_parameter
from .splines.bezier import extraction_operators, tensor_bernstein
from .splines.construct import orthonormal_frame
from .splines.refine import elevated_knot_vector, inserted_knot_vector

__all__ = [
    # JAX plumbing
    "device_array",
    "host_or_traced",
    "is_traced",
    # image sampling in planes (LPS mm)
    "PlaneSample",
    "PlaneSampler",
    # spline kernels
    "SpanLookup",
    "design_matrix_csr",
    "horner",
    "wrap_periodic_parameter",
    "extraction_operators",
    "tensor_bernstein",
    "orthonormal_frame",
    "elevated_knot_vector",
    "inserted_knot_vector",
]
