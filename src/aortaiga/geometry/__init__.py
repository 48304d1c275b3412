"""aortaiga.geometry: centerline, rotation-minimizing frames and perpendicular lumen sections.

Takes plain arrays with a 4 x 4 affine (array index in axis order -> LPS mm, the convention of
:mod:`aortaiga.imaging.volume`; any object with ``.array`` and ``.affine`` works too) and builds
on :mod:`aortaiga.fitting` for every spline fit. All coordinates are LPS mm.
"""

from .centerline import Centerline, centerline_from_spline, default_knot_spacing, fit_centerline
from .frames import (
    default_reference_normal,
    double_reflection_frames,
    frame_twist,
    parallel_transport_frames,
)
from .reformat import ReformatCheck, sagittal_check
from .sections import (
    FLAG_BORDER,
    FLAG_CURVATURE,
    FLAG_INTERSECTS,
    FLAG_NAMES,
    FLAG_NEIGHBOUR,
    FLAG_NOT_STAR,
    FLAG_OUTSIDE,
    ContourResult,
    Sections,
    default_contour_control_points,
    estimate_lumen_level,
    label_segments,
    process_contour,
    process_contours,
    refine_centerline,
    sample_sections,
    sections_from_mesh,
)

__all__ = [
    "Centerline",
    "fit_centerline",
    "centerline_from_spline",
    "default_knot_spacing",
    "double_reflection_frames",
    "parallel_transport_frames",
    "default_reference_normal",
    "frame_twist",
    "Sections",
    "ContourResult",
    "sample_sections",
    "sections_from_mesh",
    "refine_centerline",
    "label_segments",
    "estimate_lumen_level",
    "process_contour",
    "process_contours",
    "default_contour_control_points",
    "FLAG_BORDER",
    "FLAG_CURVATURE",
    "FLAG_NEIGHBOUR",
    "FLAG_INTERSECTS",
    "FLAG_NOT_STAR",
    "FLAG_OUTSIDE",
    "FLAG_NAMES",
    "ReformatCheck",
    "sagittal_check",
]
