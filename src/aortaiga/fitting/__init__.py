"""aortaiga.fitting: differentiable B-spline fitting in JAX (float64, mm).

Closed (periodic) section curves, open curves (centerlines), orthogonal-distance fitting and
lofting, built on :mod:`aortaiga.splines`. Every fit takes a batch ``B + (m, dim)`` of point
sets and runs as one jitted, vmapped call; linear fits default to a direct lineax solve and
accept any optimistix solver (:class:`FitOptions`); gradients pass through the solves (lineax /
the optimistix implicit adjoint). Bad input raises :class:`aortaiga.errors.FittingError`.
"""

from ._common import (
    Anchor,
    CurveFit,
    FitOptions,
    OpenFitOptions,
    closed_parameters,
    open_parameters,
    project_points,
)
from .closed import approximate_closed, closed_breakpoints, closed_lsq_system, interpolate_closed
from .image import RefineOptions, RefineProblem, RefineReport, RefineResult, refine_problem, refine_to_image
from .loft import LoftOptions, loft
from .odf import OdfOptions, fit_orthogonal_closed
from .open import approximate_open, approximation_knots, averaging_knots, interpolate_open

__all__ = [
    # results and options
    "CurveFit",
    "FitOptions",
    "OpenFitOptions",
    "OdfOptions",
    "LoftOptions",
    "RefineOptions",
    # curve fits
    "interpolate_closed",
    "approximate_closed",
    "fit_orthogonal_closed",
    "interpolate_open",
    "approximate_open",
    # surfaces
    "loft",
    "refine_to_image",
    "refine_problem",
    "RefineProblem",
    "RefineReport",
    "RefineResult",
    # building blocks
    "closed_parameters",
    "open_parameters",
    "closed_breakpoints",
    "closed_lsq_system",
    "averaging_knots",
    "approximation_knots",
    "project_points",
    "Anchor",
]
