"""B-spline / NURBS core in JAX (float64). Imports nothing of aortaiga's but ``errors`` and
``_config``. See the submodules for the conventions."""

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
from .spline import NURBS, curve, surface, volume

# Further names (basis, evaluate, refine, bezier, construct) are added below as they land.
from .basis import (
    basis_functions,
    design_matrix,
    design_matrix_csr,
    design_matrix_sparse,
    find_span,
    wrap_periodic_parameter,
)
from .refine import (
    RefinementPlan,
    clamp,
    elevate_degree,
    elevated_knot_vector,
    h_refine,
    insert_knot,
    insert_knots,
    inserted_knot_vector,
    refine,
    refinement_operator,
    refinement_plan,
    uniform_split_knots,
)
from .bezier import (
    BezierExtraction,
    bernstein,
    bezier_extraction,
    element_basis,
    extraction_operators,
    tensor_bernstein,
)
from .construct import (
    circle,
    circular_arc,
    cylinder,
    cylindrical_shell,
    ellipse,
    orthonormal_frame,
    scordelis_lo_roof,
    torus_sector,
)
from .basis import PiecewiseBasis, SpanLookup, horner
from .evaluate import (
    PiecewisePolynomial,
    curve_evaluator,
    piecewise_polynomial,
    derivatives,
    evaluate,
    evaluate_grid,
    normals,
)
