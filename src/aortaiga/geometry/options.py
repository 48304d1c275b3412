"""How perpendicular lumen sections are placed, sampled and processed."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence

import numpy as np
from jaxtyping import ArrayLike, Float

from ..errors import GeometryError

__all__ = ["SectionOptions"]


def _positive(name: str, value) -> None:
    if value is not None and not (math.isfinite(float(value)) and float(value) > 0):
        raise GeometryError(f"{name} must be a positive number (mm), got {value!r}")


@dataclasses.dataclass(frozen=True, eq=False)
class SectionOptions:
    """Options of :func:`aortaiga.geometry.sample_sections` and
    :func:`aortaiga.geometry.sections_from_mesh` (the mesh source ignores the image-only
    ones: ``plane_radius_mm``, ``max_plane_radius_mm``, ``pixel_mm``, ``order``,
    ``mask_margin_mm``).

    Attributes:
        stations: the stations (arclength mm, at least 2, strictly increasing); takes
            precedence over ``n_sections`` and ``spacing_mm``.
        n_sections: the number of stations spread over ``[0, L]``, or
        spacing_mm: their spacing (mm); one of the three is required.
        n_points: points per section ``N`` (default 20, i.e. every 18 degrees; at least 3).
        start_angle_deg: polar angle of point 0 in the frame (degrees).
        reference: root reference direction ``(3,)`` of the frames (see
            :meth:`aortaiga.geometry.Centerline.frames`).
        plane_radius_mm: half-width of the sampling plane; default twice a ray-cast estimate
            of the local radius, doubled while the contour touches the plane's edge.
        max_plane_radius_mm: cap on the half-width (default 8 times the first estimate).
        pixel_mm: in-plane sampling step (default half the smallest voxel spacing).
        order: interpolation order of the intensity (0..5; 1 trilinear, 3 cubic spline).
        mask_margin_mm: how far outside the mask the wall may lie (default: half the sum of
            the voxel's edges projected on the section plane, the partial-volume rim; the
            interpolated mask already reaches half a voxel out).
        ordering: ``"contour"`` or ``"atan2"``, see :func:`aortaiga.geometry.process_contours`.
        convex_hull: replace each contour by its convex hull, see
            :func:`aortaiga.geometry.process_contours`.
        contour_knot_spacing_mm: arclength per control point of the circular regression
            (default for an image three times the largest voxel spacing: the iso-contour of a
            sampled image carries a ripple at the voxel scale, which a spline with knots
            farther apart than the voxels averages out; for a mesh three times the median
            edge length).
        contour_control_points: the regression's control points per section, overriding the
            knot spacing (the same for every section; see
            :func:`aortaiga.geometry.default_contour_control_points`).
        neighbour_tolerance: ``FLAG_NEIGHBOUR`` when a section's area deviates from the median
            of the three sections on either side by more than this fraction, or when its
            solidity (area / convex-hull area) is below ``1 - neighbour_tolerance / 4``
            (default 0.35: solidity 0.9125), or when the polar radius at some angle departs
            from the median of the neighbouring sections' radii at that angle by more than
            ``neighbour_tolerance / 3`` of its median radius (a bump: branch origin, touching
            vessel).
        segments: labels passed through: a sequence of one string per station, or a callable
            ``f(stations_mm) -> S strings``; default all ``""`` (see
            :func:`aortaiga.geometry.label_segments`).
        on_failure: ``"drop"`` a station whose contour cannot be found (recorded in
            ``warnings``) or ``"raise"`` :class:`aortaiga.errors.GeometryError`.

    Raises:
        GeometryError: a value out of its range.
    """

    stations: Sequence[float] | Float[np.ndarray, " S"] | None = None
    n_sections: int | None = None
    spacing_mm: float | None = None
    n_points: int = 20
    start_angle_deg: float = 0.0
    reference: Float[ArrayLike, " 3"] | None = None
    plane_radius_mm: float | None = None
    max_plane_radius_mm: float | None = None
    pixel_mm: float | None = None
    order: int = 1
    mask_margin_mm: float | None = None
    ordering: str = "contour"
    convex_hull: bool = False
    contour_knot_spacing_mm: float | None = None
    contour_control_points: int | None = None
    neighbour_tolerance: float = 0.35
    segments: Sequence[str] | Callable[[Float[np.ndarray, " S"]], Sequence[str]] | None = None

    on_failure: str = "drop"

    def __post_init__(self):
        if self.on_failure not in ("drop", "raise"):
            raise GeometryError(f"on_failure must be 'drop' or 'raise', got {self.on_failure!r}")
        if self.order not in (0, 1, 2, 3, 4, 5):
            raise GeometryError(f"order must be 0..5, got {self.order!r}")
        if self.ordering not in ("contour", "atan2"):
            raise GeometryError(f"ordering must be 'contour' or 'atan2', got {self.ordering!r}")
        if int(self.n_points) < 3:
            raise GeometryError(f"n_points must be at least 3, got {self.n_points}")
        for name in ("spacing_mm", "plane_radius_mm", "max_plane_radius_mm", "pixel_mm",
                     "contour_knot_spacing_mm"):
            _positive(name, getattr(self, name))
        if self.mask_margin_mm is not None and not float(self.mask_margin_mm) >= 0:
            raise GeometryError(f"mask_margin_mm must be >= 0, got {self.mask_margin_mm!r}")
        if not float(self.neighbour_tolerance) >= 0:
            raise GeometryError(f"neighbour_tolerance must be >= 0, got {self.neighbour_tolerance!r}")
