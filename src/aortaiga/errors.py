"""Typed exceptions. Every invalid input raises one of these with a message that names the
problem and says what to do; the CLI turns them into a one-line message and exit code 2.
Bad arguments are :class:`InputError` (a :class:`ValueError`); a failure of one of
``reconstruct``'s stages names that stage (:attr:`AortaigaError.stage`, printed by the CLI).

All subclass :class:`AortaigaError`; input problems also subclass :class:`ValueError` so that
generic ``except ValueError`` code keeps working.
"""

from __future__ import annotations

__all__ = [
    "AortaigaError",
    "InputError",
    "PrecisionError",
    "KnotVectorError",
    "ShapeError",
    "WeightError",
    "FileFormatError",
    "FittingError",
    "DicomError",
    "NoDicomFilesError",
    "MissingDecoderError",
    "SeriesGeometryError",
    "PixelValueError",
    "VolumeFormatError",
    "OrientationError",
    "SegmentationError",
    "SeedError",
    "TrackingError",
    "GeometryError",
    "ExportError",
    "OutputFolderError",
    "ResourceLimitError",
    "MetricError",
    "EmptyMaskError",
]


class AortaigaError(Exception):
    """Base class of every error aortaiga raises on purpose.

    Attributes:
        stage: the stage of :func:`aortaiga.reconstruct` it was raised in (``"load"``,
            ``"tracking"``, ``"sections"``, ``"loft"``, ...; the ``timings_s`` keys of
            report.json), set by ``reconstruct``; ``None`` outside it or before its stages.
    """

    stage: str | None = None


class InputError(AortaigaError, ValueError):
    """An argument has the wrong value, shape or type."""


class PrecisionError(AortaigaError, RuntimeError):
    """JAX is not computing in float64."""


# --- splines -------------------------------------------------------------------------------
class KnotVectorError(InputError):
    """A knot vector is not non-decreasing, not finite, has too high a multiplicity, or does
    not match the number of control points and the degree."""


class ShapeError(InputError):
    """Arrays (control net, weights, knots, parameters) have inconsistent shapes."""


class WeightError(InputError):
    """NURBS weights are not finite and strictly positive."""


class FileFormatError(AortaigaError, ValueError):
    """A file is not a valid aortaiga.nurbs / aortaiga.bezier (or other) file."""


# --- fitting -------------------------------------------------------------------------------
class FittingError(InputError):
    """Data cannot be fitted: too few points, duplicates, NaN, collinear points, sections that
    cross or are inconsistently oriented."""


# --- imaging -------------------------------------------------------------------------------
class DicomError(AortaigaError):
    """A DICOM series cannot be read into a volume."""


class NoDicomFilesError(DicomError, FileNotFoundError):
    """A folder holds no readable DICOM image files."""


class MissingDecoderError(DicomError, ImportError):
    """Pixel data use a compressed transfer syntax for which no decoder plugin is installed."""


class SeriesGeometryError(DicomError, ValueError):
    """Slices are missing, unevenly spaced, not parallel, or of different sizes."""


class PixelValueError(DicomError, ValueError):
    """Pixel data or their rescale (RescaleSlope/RescaleIntercept) give voxel values that are
    not finite numbers."""


class VolumeFormatError(AortaigaError, ValueError):
    """A NIfTI/MetaImage/NRRD volume is unreadable or has an unsupported layout."""


class OrientationError(InputError):
    """The header's orientation contradicts the image: e.g. coronal slices whose header says
    axial, so that the body's long axis is labelled anterior-posterior (see
    :mod:`aortaiga.imaging.orientation_check`)."""


class SegmentationError(AortaigaError):
    """A cross-section could not be segmented."""


class SeedError(SegmentationError, ValueError):
    """A seed point lies outside the volume, outside the body, or outside any bright region."""


class TrackingError(SegmentationError):
    """Slice-by-slice tracking of the aorta failed."""


# --- geometry / export / output folder --------------------------------------------------------
class GeometryError(InputError):
    """Centerline or cross-section construction failed, or was given arguments it cannot use
    (an :class:`InputError`, like :class:`FittingError`: bad geometry arguments are bad input)."""


class ExportError(AortaigaError):
    """A spline cannot be written in the requested solver format."""


class OutputFolderError(InputError):
    """The output folder cannot take a run's files: it cannot be created or written, or it is
    the input folder or holds DICOM files (refused unless asked for)."""


class ResourceLimitError(InputError):
    """The requested work would need more memory than this machine has available; refused
    before it starts."""


# --- metrics ---------------------------------------------------------------------------------
class MetricError(InputError):
    """Masks, point sets or meshes cannot be compared (shape mismatch, non-finite values,
    bad faces, mismatched spacing)."""


class EmptyMaskError(MetricError):
    """A metric is undefined because a mask or surface is empty (e.g. sensitivity with an
    empty reference)."""
