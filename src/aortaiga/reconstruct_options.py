"""The options of :func:`aortaiga.pipeline.reconstruct`, checked when they are made.

A leaf module (it imports only :mod:`aortaiga.errors`), so that the command line can build and
check the options before anything heavy (JAX, the readers) is imported.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Sequence

from .errors import InputError

__all__ = ["ReconstructOptions"]

_INTEGER_FIELDS = ("first_slice", "last_slice", "n_sections", "points_per_section", "degree", "refine_subdivide")


@dataclasses.dataclass(frozen=True)
class ReconstructOptions:
    """How :func:`aortaiga.pipeline.reconstruct` reads, tracks, samples, fits and writes.

    The checks that need no input file are made on construction (and on
    :func:`dataclasses.replace`); the slice range is checked against the axial stack after
    loading, the seed when it is used.

    Attributes:
        seed_lps: ``(3,)`` LPS mm point inside the descending aorta; or
        seed_voxel: ``(I, J, K)`` = (column, row, slice) of the series as stored; neither: the
            seed is found automatically (:func:`aortaiga.imaging.seed.find_descending_aorta_seed`).
        first_slice, last_slice: axial slice range to track (indices of the axial stack,
            inferior first); ``None``: the whole stack.
        n_sections: number of perpendicular sections (``None``: one every half vessel radius,
            at least 2 mm apart).
        points_per_section: points per section at equal polar angles (20 = every 18 degrees);
            at least ``max(8, degree + 2)``.
        degree: degree of the surface in both directions, 1 to 5.
        series: SeriesInstanceUID when the folder holds several series.
        convex_hull: apply the reference's convex hull to each section (wrong for non-convex
            lumens; off by default).
        start_angle_deg: polar angle of section point 0 in the rotation-minimizing frame (the
            points are at ``start + k * 360 / points_per_section`` degrees); finite.
        figures: write ``report.html`` and its PNG figures.
        keep_descriptions: copy the series' free-text header fields (SeriesDescription,
            Manufacturer) into the report; by default they are never read (free text in DICOM
            often carries identifiers; PS3.15 Annex E, Basic Profile).
        allow_dicom_output: write into the output folder even if it is the input folder or
            holds DICOM files (refused by default).
        resample_uneven: interpolate a DICOM series with missing slices or uneven spacing onto
            an even grid (refused by default; :func:`aortaiga.imaging.dicom.load_series`).
        partial: write what was tracked when tracking stopped before an end of the aorta
            (``report.json`` then says ``"partial": true`` and where and why it stopped); by
            default that is a :class:`~aortaiga.errors.TrackingError` naming the place.
        trust_orientation: reconstruct even where the image contradicts the header's
            orientation strongly (:mod:`aortaiga.imaging.orientation_check`; refused by
            default), with a warning, in the header's frame as it is (never reoriented).
        refine_image: fit the lofted surface to the image's lumen edge
            (:func:`aortaiga.fitting.refine_to_image`) before anything is measured or written.
        refine_subdivide: with ``refine_image``, split each knot span of the lofted surface
            into this many (1-4) before the fit (``RefineOptions.subdivide``): the written
            surface has ``refine_subdivide**2`` times the control points. ``None`` (the
            default): 2 where the fit on the lofted net leaves residuals well above the
            image's noise (a real wall's detail the net cannot follow), else 1.
        volumes: also write the lumen as a five-patch solid O-grid (``lumen_volume.json``,
            :func:`aortaiga.iga.solid_lumen`) and the wall as a solid of 2 mm (``wall.json``,
            :func:`aortaiga.iga.solid_wall`), with their Jacobian and volume checks in
            ``report.json``'s ``volumes``.

    Raises:
        InputError: a value out of range, naming the command-line option and what to give.
    """

    seed_lps: Sequence[float] | None = None
    seed_voxel: Sequence[int] | None = None
    first_slice: int | None = None
    last_slice: int | None = None
    n_sections: int | None = None
    points_per_section: int = 20
    degree: int = 3
    series: str | None = None
    convex_hull: bool = False
    start_angle_deg: float = 0.0
    figures: bool = True
    keep_descriptions: bool = False
    allow_dicom_output: bool = False
    resample_uneven: bool = False
    partial: bool = False
    trust_orientation: bool = False
    refine_image: bool = False
    refine_subdivide: int | None = None
    volumes: bool = False

    def __post_init__(self) -> None:
        self._check_types()
        self._check_numbers()
        self._check_slices()

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        """The names of the options, in their order."""
        return tuple(f.name for f in dataclasses.fields(cls))

    def replace(self, **changes) -> ReconstructOptions:
        """These options with ``changes`` (field name -> value), checked again.

        Raises:
            InputError: a name that is no option (the message lists the valid ones), or a bad value.
        """
        unknown = sorted(set(changes) - set(self.field_names()))
        if unknown:
            raise InputError(f"unknown reconstruct option(s) {', '.join(unknown)}; the options are: "
                             f"{', '.join(self.field_names())}")
        return dataclasses.replace(self, **changes) if changes else self

    def _check_types(self) -> None:
        for name in _INTEGER_FIELDS:
            value = getattr(self, name)
            if value is not None and (isinstance(value, bool) or not isinstance(value, numbers.Integral)):
                raise InputError(f"{name} must be a whole number, got {value!r}")
        if not isinstance(self.start_angle_deg, numbers.Real) or isinstance(self.start_angle_deg, bool):
            raise InputError(f"start_angle_deg must be a number of degrees, got {self.start_angle_deg!r}")
        if self.series is not None and not isinstance(self.series, str):
            raise InputError(f"series must be a SeriesInstanceUID (text), got {self.series!r}")

    def _check_numbers(self) -> None:
        degree, points = self.degree, self.points_per_section
        if degree < 1 or degree > 5:
            raise InputError(f"--degree must be between 1 and 5, got {degree}")
        if points < max(8, degree + 2):
            raise InputError(f"--points-per-section must be at least {max(8, degree + 2)}, got {points}")
        if self.n_sections is not None and self.n_sections < degree + 2:
            raise InputError(f"--sections must be at least {degree + 2}, got {self.n_sections}")
        if self.refine_subdivide is not None and not 1 <= self.refine_subdivide <= 4:
            raise InputError(f"--refine-subdivide must be auto or between 1 and 4, got {self.refine_subdivide}")
        if self.refine_subdivide not in (None, 1) and not self.refine_image:
            raise InputError("--refine-subdivide splits the surface for the fit to the image: give --refine-to-image too")
        if not math.isfinite(self.start_angle_deg):
            raise InputError(f"--start-angle must be a finite number of degrees, got {self.start_angle_deg}")

    def _check_slices(self) -> None:
        first, last = self.first_slice, self.last_slice
        for name, value in (("--first-slice", first), ("--last-slice", last)):
            if value is not None and value < 0:
                raise InputError(f"{name} {value} is negative; slices are numbered from 0 (inferior first)")
        if first is not None and last is not None and first > last:
            raise InputError(
                f"--first-slice {first} lies above --last-slice {last} (slices are numbered "
                f"from the inferior end); swap them: --first-slice {last} --last-slice {first}"
            )
