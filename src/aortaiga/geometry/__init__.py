"""aortaiga.geometry: centerline, rotation-minimizing frames and perpendicular lumen sections.

Takes plain arrays with a 4 x 4 affine (array index in axis order -> LPS mm, the convention of
:mod:`aortaiga.imaging.volume`; any object with ``.array`` and ``.affine`` works too) and builds
on :mod:`aortaiga.fitting` for every spline fit. All coordinates are LPS mm.

Modules, one idea each: :mod:`.centerline` (the fitted centerline by arclength),
:mod:`.frames` (rotation-minimizing frames), :mod:`.sections` (sections from an image or mask),
:mod:`.mesh_sections` (sections from a surface mesh), :mod:`.options` (how sections are
sampled), :mod:`.flags` (what is wrong with a section), :mod:`.segments` (ascending / arch /
descending labels), :mod:`.reformat` (the sagittal-projection check); private:
``_contour`` (per-contour processing), ``_plane`` (the image crop sampler), ``_assemble``
(contours to :class:`Sections`), ``_result`` (:class:`Sections`).
"""

from .. import _config  # noqa: F401  (float64 JAX: every spline fit geometry asks for runs in JAX)
from ._contour import ContourResult, default_contour_control_points, process_contour, process_contours
from ._result import Sections
from .centerline import Centerline, centerline_from_spline, default_knot_spacing, fit_centerline
from .flags import (
    FLAG_BORDER,
    FLAG_CURVATURE,
    FLAG_INTERSECTS,
    FLAG_NAMES,
    FLAG_NEIGHBOUR,
    FLAG_NOT_STAR,
    FLAG_OUTSIDE,
    SectionFlag,
)
from .frames import (
    default_reference_normal,
    double_reflection_frames,
    frame_twist,
    parallel_transport_frames,
)
from .mesh_sections import sections_from_mesh
from .options import SectionOptions
from .reformat import ReformatCheck, sagittal_check
from .sections import refine_centerline, sample_sections, wall_level_from_mask
from .segments import label_segments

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
    "SectionOptions",
    "SectionFlag",
    "ContourResult",
    "sample_sections",
    "sections_from_mesh",
    "refine_centerline",
    "label_segments",
    "wall_level_from_mask",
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
