"""B-spline / NURBS core in JAX (float64). Imports nothing of aortaiga's but its leaf modules
(``errors``, ``_config``, ``_budget``). See the submodules for the conventions.

The names below are the public API. Building blocks of the evaluators and of refinement and
Bézier extraction (``basis.horner``, ``basis.SpanLookup``, ``basis.wrap_periodic_parameter``,
``basis.design_matrix_csr``, ``refine.inserted_knot_vector``, ``refine.elevated_knot_vector``,
``bezier.extraction_operators``, ``bezier.tensor_bernstein``, ``construct.orthonormal_frame``,
the primitives of ``span_ops`` and the host evaluators of ``host``) are imported from their
modules.
"""

from .basis import (
    PiecewiseBasis,
    basis_functions,
    design_matrix,
    design_matrix_sparse,
    find_span,
)
from .bezier import BezierExtraction, bernstein, bezier_extraction, element_basis
from .construct import (
    circle,
    circular_arc,
    cylinder,
    cylindrical_shell,
    ellipse,
    scordelis_lo_roof,
    torus_sector,
)
from .evaluate import (
    PiecewisePolynomial,
    curve_evaluator,
    derivatives,
    evaluate,
    evaluate_grid,
    normals,
    piecewise_polynomial,
)
from .knots import (
    domain,
    knot_multiplicities,
    n_control_points,
    open_knot_vector,
    open_uniform_knot_vector,
    periodic_knot_vector,
    uniform_periodic_knot_vector,
    unique_knots,
    validate_knot_vector,
)
from .refine import (
    RefinementPlan,
    clamp,
    elevate_degree,
    h_refine,
    insert_knot,
    insert_knots,
    refine,
    refinement_operator,
    refinement_plan,
    uniform_split_knots,
)
from .spline import NURBS, curve, surface, volume

__all__ = [
    # the spline object
    "NURBS",
    "curve",
    "surface",
    "volume",
    # knot vectors
    "domain",
    "knot_multiplicities",
    "n_control_points",
    "open_knot_vector",
    "open_uniform_knot_vector",
    "periodic_knot_vector",
    "uniform_periodic_knot_vector",
    "unique_knots",
    "validate_knot_vector",
    # basis functions and collocation matrices
    "basis_functions",
    "design_matrix",
    "design_matrix_sparse",
    "find_span",
    # evaluation
    "evaluate",
    "derivatives",
    "evaluate_grid",
    "normals",
    "PiecewiseBasis",
    "PiecewisePolynomial",
    "curve_evaluator",
    "piecewise_polynomial",
    # refinement
    "RefinementPlan",
    "clamp",
    "elevate_degree",
    "h_refine",
    "insert_knot",
    "insert_knots",
    "refine",
    "refinement_operator",
    "refinement_plan",
    "uniform_split_knots",
    # Bézier extraction
    "BezierExtraction",
    "bernstein",
    "bezier_extraction",
    "element_basis",
    # constructions
    "circle",
    "circular_arc",
    "cylinder",
    "cylindrical_shell",
    "ellipse",
    "scordelis_lo_roof",
    "torus_sector",
]
