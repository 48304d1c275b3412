"""Read a DICOM series (a folder of files, searched recursively) into a :class:`Volume`.

What the reader does, and why (see also the module docstring of :mod:`.volume`):

* Files are grouped by *SeriesInstanceUID* (0020,000E). A folder may hold several series; with
  more than one the caller picks one (``series=``) or the largest (by voxel count) is read, with a
  warning, and the choice is recorded in ``Volume.meta``.
* Files that are not DICOM (no ``DICM`` preamble) or DICOM files without an image (DICOMDIR,
  reports, ...) are skipped with a :class:`UserWarning`.
* Slices are ordered by their position along the slice normal,
  ``t = ImagePositionPatient . (row_cosine x column_cosine)``, never by file name or
  *InstanceNumber* (both are arbitrary in real exports). The slice step is taken from the
  positions (a least-squares line through them), never from *SliceThickness*, which is the
  reconstructed slab thickness and often differs from the spacing (the shared TotalSegmentator
  CT: 3 mm thickness, 2 mm spacing). Missing slices and uneven spacing raise
  :class:`SeriesGeometryError` unless ``resample_uneven=True`` (linear interpolation along the
  slice axis onto an even grid).
* Any orientation (axial, coronal, sagittal, oblique, gantry tilt) follows from
  *ImageOrientationPatient*; enhanced multi-frame files take the per-frame or shared
  functional groups (Plane Position / Plane Orientation / Pixel Measures / Pixel Value
  Transformation, DICOM PS3.3 C.7.6.16).
* Pixel data are decoded by pydicom's decoder plugins (JPEG 2000 via pylibjpeg-openjpeg, JPEG
  lossless via pylibjpeg-libjpeg or GDCM, RLE natively). When no plugin can decode the transfer
  syntax, :class:`MissingDecoderError` names the package to install.
* Stored values are mapped by *RescaleSlope*/*RescaleIntercept* (modality LUT); RGB images are
  converted to gray by the luminosity formula ``0.3 R + 0.6 G + 0.1 B`` (the reference's choice).

Array axis order of the result: ``(slice, row, column)`` with slices in increasing order along
the normal; ``affine[:3, 0]`` is the slice step vector, ``affine[:3, 1]`` = column cosine x
row spacing (moving down one row), ``affine[:3, 2]`` = row cosine x column spacing (moving right
one column); ``affine[:3, 3]`` is the centre of the first voxel. All LPS mm.

Privacy: only non-identifying header facts are read (modality, UIDs, series number, transfer
syntax, geometry). Patient names, IDs and birth dates are never read into a :class:`Volume`, a
:class:`SeriesInfo` or a description string. Free-text attributes (SeriesDescription,
Manufacturer) often carry identifiers too (the DICOM de-identification Basic Profile, PS3.15
Annex E, removes SeriesDescription; Manufacturer is free text a site may fill as it likes): they
are read only when asked for (``keep_descriptions=True``), otherwise left empty.

Bounds: every header value is checked before it is used (a malformed one raises
:class:`DicomError` naming the file), the voxel array is allocated only when it fits in the
memory available (:func:`aortaiga._resources.check_memory`), and voxels that the rescale makes
non-finite raise :class:`PixelValueError` naming the file.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import re
import struct
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from jaxtyping import Float, Real

from .._resources import check_memory
from ..errors import (
    DicomError,
    InputError,
    MissingDecoderError,
    NoDicomFilesError,
    PixelValueError,
    SeriesGeometryError,
)
from .volume import Volume

__all__ = [
    "SeriesInfo",
    "list_series",
    "describe_series",
    "load_series",
    "orientation_label",
    "rgb_to_gray",
]

#: Luminosity weights used for RGB -> gray (the reference thesis' choice).
RGB_WEIGHTS = (0.3, 0.6, 0.1)


# ============================================================================================
# Public records
# ============================================================================================
@dataclasses.dataclass(frozen=True)
class SeriesInfo:
    """Non-identifying summary of one series in a folder.

    Attributes:
        uid: SeriesInstanceUID (``""`` when the files carry none).
        modality: e.g. ``"CT"``, ``"MR"``.
        description: SeriesDescription (``""`` unless read with ``keep_descriptions=True``).
        manufacturer: Manufacturer (``""`` unless read with ``keep_descriptions=True``).
        series_number: SeriesNumber (``None`` if absent).
        n_files: number of files of the series.
        n_slices: number of 2D images (frames) in all those files.
        shape: ``(n_slices, rows, columns)`` (array axis order of :func:`load_series`).
        orientation: ``"axial"``, ``"coronal"``, ``"sagittal"`` or ``"oblique"`` (from the slice
            normal), ``"mixed"`` when the images are not parallel.
        spacing: ``(slice step, row spacing, column spacing)`` in mm from the positions, or
            ``None`` when the geometry is not a regular 3D grid.
        transfer_syntax: name of the transfer syntax (e.g. ``"JPEG 2000 Image Compression
            (Lossless Only)"``).
        multiframe: whether the images come from multi-frame (enhanced) files.
        slice_thickness: the header's SliceThickness in mm (``None`` if absent); informative
            only, it often differs from the slice spacing.
        problem: ``""`` when :func:`load_series` can read the series as is; otherwise why not
            (missing slices, uneven spacing, mixed sizes, a single image, ...).
    """

    uid: str
    modality: str
    description: str
    manufacturer: str
    series_number: int | None
    n_files: int
    n_slices: int
    shape: tuple[int, int, int]
    orientation: str
    spacing: tuple[float, float, float] | None
    transfer_syntax: str
    multiframe: bool
    slice_thickness: float | None
    problem: str

    @property
    def n_voxels(self) -> int:
        return int(np.prod(self.shape))

    @property
    def is_3d(self) -> bool:
        """Whether the series is a readable 3D grid (parallel, evenly spaced, >= 2 slices)."""
        return not self.problem


@dataclasses.dataclass
class _Frame:
    """One 2D image: a single-frame file, or frame ``frame`` of a multi-frame file."""

    path: Path
    frame: int | None
    position: np.ndarray  # (3,) LPS mm, centre of the first (top-left) pixel
    row_cosine: np.ndarray  # (3,) direction of increasing column index (IOP[0:3])
    col_cosine: np.ndarray  # (3,) direction of increasing row index (IOP[3:6])
    pixel_spacing: np.ndarray  # (2,) (between rows, between columns) mm
    rows: int
    cols: int
    slope: float
    intercept: float


@dataclasses.dataclass
class _Group:
    uid: str
    frames: list[_Frame]
    files: list[Path]
    header: dict[str, Any]  # non-identifying facts of the first file


@dataclasses.dataclass
class _Geometry:
    order: np.ndarray  # (n,) frame order along the normal
    affine: np.ndarray  # (4, 4)
    t: np.ndarray  # (n,) sorted positions along the normal, mm
    slice_index: np.ndarray  # (n,) fractional slice index of each sorted frame on the grid
    n_slices: int  # slices of the (possibly resampled) grid
    resampled: bool


# ============================================================================================
# Scanning
# ============================================================================================
def _iter_files(path: Path) -> list[Path]:
    if path.is_file():
        return [path]
    if not path.is_dir():
        raise NoDicomFilesError(f"{path} does not exist; give a folder of DICOM files or a DICOM file")
    files = []
    for root, dirs, names in os.walk(path):
        dirs.sort()
        for name in sorted(names):
            files.append(Path(root) / name)
    return files


def _has_preamble(path: Path) -> bool:
    try:
        with open(path, "rb") as handle:
            head = handle.read(132)
    except OSError:
        return False
    return len(head) == 132 and head[128:132] == b"DICM"


def _floats(value, n: int, what: str, path: Path) -> np.ndarray:
    try:
        arr = np.array([float(v) for v in value], dtype=np.float64)
    except (TypeError, ValueError):
        arr = np.array([], dtype=np.float64)
    if arr.shape != (n,) or not np.all(np.isfinite(arr)):
        raise SeriesGeometryError(
            f"{path.name}: {what} is missing or malformed ({value!r}); the image cannot be "
            "placed in patient coordinates"
        )
    return arr


def _get(ds, name: str, default=None):
    value = ds.get(name, default)
    return default if value is None or value == "" else value


def _first_item(ds, seq_name: str):
    seq = ds.get(seq_name)
    if seq is None or len(seq) == 0:
        return None
    return seq[0]


def _functional(frame_group, shared_group, seq_name: str, attr: str):
    """Attribute ``attr`` of ``seq_name`` in the per-frame group, else in the shared group."""
    for group in (frame_group, shared_group):
        if group is None:
            continue
        item = _first_item(group, seq_name)
        if item is not None and attr in item and item.get(attr) not in (None, ""):
            return item.get(attr)
    return None


def _rescale(value, name: str, path: Path) -> float:
    """A finite RescaleSlope / RescaleIntercept (a non-zero slope)."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        number = math.nan
    if not math.isfinite(number) or (name == "RescaleSlope" and number == 0.0):
        raise PixelValueError(
            f"{path.name}: {name} is {value!r}, not a usable number; the voxel values cannot be "
            "computed: fix the header or export the series again"
        )
    return number


def _count(ds, name: str, path: Path, default=None, limit: int = 1 << 20) -> int:
    """A positive integer header attribute (Rows, Columns, NumberOfFrames) up to ``limit``."""
    value = _get(ds, name, default)
    try:
        number = int(value)
    except (TypeError, ValueError, OverflowError):
        number = 0
    if not 1 <= number <= limit:
        raise DicomError(
            f"{path.name}: {name} is {value!r}, not a number of pixels or frames (1..{limit}); the "
            "header is corrupt: copy the file again from the archive or remove it"
        )
    return number


@contextlib.contextmanager
def _interpreting(path: Path):
    """Turn what pydicom and the conversions raise on a malformed header value into a
    :class:`DicomError` naming the file. pydicom converts values lazily, on first access, and
    raises exceptions of many unrelated types there (``BytesLengthException`` derives from
    ``Exception`` alone, unknown VRs raise ``NotImplementedError``), hence the wide net."""
    try:
        yield
    except DicomError:
        raise
    except Exception as exc:
        raise DicomError(
            f"{path.name}: the image header cannot be interpreted ({type(exc).__name__}: "
            f"{str(exc)[:120]}); the file is corrupt: copy it again from the archive or remove it"
        ) from None


def _frames_of(ds, path: Path) -> list[_Frame]:
    """The 2D images of one dataset with their geometry (no pixel data needed)."""
    rows = _count(ds, "Rows", path)
    cols = _count(ds, "Columns", path)
    n_frames = _count(ds, "NumberOfFrames", path, default=1)
    per_frame = ds.get("PerFrameFunctionalGroupsSequence")
    shared_seq = ds.get("SharedFunctionalGroupsSequence")
    shared = shared_seq[0] if shared_seq is not None and len(shared_seq) else None
    frames: list[_Frame] = []
    if per_frame is not None or shared is not None:
        # Enhanced multi-frame (PS3.3 C.7.6.16): geometry per frame or shared.
        if per_frame is not None and len(per_frame) != n_frames:
            raise SeriesGeometryError(
                f"{path.name}: NumberOfFrames is {n_frames} but PerFrameFunctionalGroupsSequence "
                f"has {len(per_frame)} items; the file is inconsistent"
            )
        for f in range(n_frames):
            fg = per_frame[f] if per_frame is not None else None
            pos = _functional(fg, shared, "PlanePositionSequence", "ImagePositionPatient")
            iop = _functional(fg, shared, "PlaneOrientationSequence", "ImageOrientationPatient")
            ps = _functional(fg, shared, "PixelMeasuresSequence", "PixelSpacing")
            slope = _functional(fg, shared, "PixelValueTransformationSequence", "RescaleSlope")
            icpt = _functional(fg, shared, "PixelValueTransformationSequence", "RescaleIntercept")
            iop = _floats(iop, 6, "ImageOrientationPatient (PlaneOrientationSequence)", path)
            frames.append(
                _Frame(
                    path=path,
                    frame=f,
                    position=_floats(pos, 3, "ImagePositionPatient (PlanePositionSequence)", path),
                    row_cosine=iop[:3],
                    col_cosine=iop[3:],
                    pixel_spacing=_floats(ps, 2, "PixelSpacing (PixelMeasuresSequence)", path),
                    rows=rows,
                    cols=cols,
                    slope=_rescale(slope if slope is not None else _get(ds, "RescaleSlope", 1.0), "RescaleSlope", path),
                    intercept=_rescale(icpt if icpt is not None else _get(ds, "RescaleIntercept", 0.0),
                                       "RescaleIntercept", path),
                )
            )
        return frames
    iop = _floats(_get(ds, "ImageOrientationPatient"), 6, "ImageOrientationPatient", path)
    pos0 = _floats(_get(ds, "ImagePositionPatient"), 3, "ImagePositionPatient", path)
    spacing = _get(ds, "PixelSpacing") or _get(ds, "ImagerPixelSpacing")
    spacing = _floats(spacing, 2, "PixelSpacing", path)
    slope = _rescale(_get(ds, "RescaleSlope", 1.0), "RescaleSlope", path)
    intercept = _rescale(_get(ds, "RescaleIntercept", 0.0), "RescaleIntercept", path)
    if n_frames == 1:
        offsets = [0.0]
    else:
        # Classic multi-frame (e.g. NM, RT dose): frames offset along the normal (C.8.8.3.2).
        gfov = _get(ds, "GridFrameOffsetVector")
        if gfov is None:
            raise SeriesGeometryError(
                f"{path.name}: a multi-frame image without per-frame positions "
                "(no PerFrameFunctionalGroupsSequence or GridFrameOffsetVector); cannot place its frames"
            )
        offsets = _floats(gfov, n_frames, "GridFrameOffsetVector", path)
    normal = np.cross(iop[:3], iop[3:])
    for f, off in enumerate(offsets):
        frames.append(
            _Frame(
                path=path,
                frame=None if n_frames == 1 else f,
                position=pos0 + float(off) * normal,
                row_cosine=iop[:3],
                col_cosine=iop[3:],
                pixel_spacing=spacing,
                rows=rows,
                cols=cols,
                slope=slope,
                intercept=intercept,
            )
        )
    return frames


def _optional_number(ds, name: str, kind):
    """``kind(value)`` of an optional attribute; ``None`` when absent, malformed or not finite."""
    value = _get(ds, name)
    try:
        number = kind(value)
    except (TypeError, ValueError, OverflowError):
        return None
    return number if math.isfinite(number) else None


def _header_facts(ds, keep_descriptions: bool = False) -> dict[str, Any]:
    """Non-identifying facts (never patient name/ID/birth date; the free-text SeriesDescription
    and Manufacturer only with ``keep_descriptions``)."""
    ts = getattr(getattr(ds, "file_meta", None), "TransferSyntaxUID", None)
    text = (lambda name: str(_get(ds, name, ""))) if keep_descriptions else (lambda name: "")
    return {
        "modality": str(_get(ds, "Modality", "")),
        "manufacturer": text("Manufacturer"),
        "series_description": text("SeriesDescription"),
        "series_number": _optional_number(ds, "SeriesNumber", int),
        "transfer_syntax_uid": str(ts) if ts else "",
        "transfer_syntax": ts.name if ts else "",
        "sop_class_uid": str(_get(ds, "SOPClassUID", "")),
        "photometric": str(_get(ds, "PhotometricInterpretation", "")),
        "slice_thickness": _optional_number(ds, "SliceThickness", float),
        "multiframe": (_optional_number(ds, "NumberOfFrames", int) or 1) > 1,
        "frame_of_reference_uid": str(_get(ds, "FrameOfReferenceUID", "")),
    }


def _truncated(file: Path, why) -> DicomError:
    return DicomError(
        f"{file} starts like a DICOM file but cannot be read ({why}); the file is truncated or "
        "corrupt: copy it again from the archive or remove it"
    )


def _scan(path, *, warn: bool = True, keep_descriptions: bool = False) -> tuple[list[_Group], list[Path]]:
    """Group the image files under ``path`` by SeriesInstanceUID.

    Returns the groups (sorted, largest first) and the skipped (non-DICOM / non-image) files.
    """
    import pydicom

    path = Path(path)
    files = _iter_files(path)
    groups: dict[str, _Group] = {}
    skipped: list[tuple[Path, str]] = []
    for file in files:
        if not _has_preamble(file):
            skipped.append((file, "not a DICOM file"))
            continue
        try:
            ds = pydicom.dcmread(file, stop_before_pixels=True)
        except Exception as exc:  # pydicom raises struct.error, EOFError, ... on truncation
            raise _truncated(file, exc) from None
        with _interpreting(file):
            if "Rows" not in ds or "Columns" not in ds:
                sop = getattr(getattr(ds, "file_meta", None), "MediaStorageSOPClassUID", None)
                if sop is not None and "image storage" in str(getattr(sop, "name", "")).lower():
                    # An image SOP class without Rows: pydicom stopped early at the end of the file.
                    raise _truncated(file, "the header ends before the image attributes")
                skipped.append((file, "a DICOM file without an image (e.g. DICOMDIR or a report)"))
                continue
            uid = str(_get(ds, "SeriesInstanceUID", ""))
            frames = _frames_of(ds, file)
            header = _header_facts(ds, keep_descriptions) if uid not in groups else None
        group = groups.get(uid)
        if group is None:
            groups[uid] = _Group(uid=uid, frames=frames, files=[file], header=header)
        else:
            group.frames.extend(frames)
            group.files.append(file)
    # Hidden files that are not DICOM (.DS_Store, AppleDouble ._* files, a run's own lock
    # files) are system files: skipped without a word.
    named = [(p, why) for p, why in skipped if not p.name.startswith(".")]
    if warn and named:
        shown = ", ".join(p.name for p, _ in named[:5]) + (" ..." if len(named) > 5 else "")
        warnings.warn(
            f"ignored {len(named)} file(s) under {path} that are not DICOM images: {shown}",
            UserWarning,
            stacklevel=3,
        )
    if not groups:
        what = "is empty" if not files else f"holds {len(files)} file(s) but no DICOM image"
        raise NoDicomFilesError(
            f"{path} {what}; point to the folder that holds the series' .dcm files "
            "(it is searched recursively)"
        )
    ordered = sorted(
        groups.values(),
        key=lambda g: (-len(g.frames) * g.frames[0].rows * g.frames[0].cols, g.uid),
    )
    return ordered, [p for p, _ in skipped]


# ============================================================================================
# Geometry
# ============================================================================================
def orientation_label(normal: Float[npt.ArrayLike, " 3"], tol: float = 1e-4) -> str:
    """``"sagittal"``/``"coronal"``/``"axial"`` when the slice normal is within ``tol`` of the
    LPS x/y/z axis (|component| >= 1 - tol), else ``"oblique"``."""
    n = np.asarray(normal, dtype=np.float64)
    n = n / np.linalg.norm(n)
    axis = int(np.argmax(np.abs(n)))
    if abs(n[axis]) >= 1.0 - tol:
        return ("sagittal", "coronal", "axial")[axis]
    return "oblique"


def _stack_axes(group: _Group, label: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(row cosine, column cosine, PixelSpacing)`` shared by all frames of ``group``;
    :class:`SeriesGeometryError` where the frames are not one 3D stack."""
    frames = group.frames
    sizes: dict[tuple[int, int], int] = {}
    for fr in frames:
        sizes[(fr.rows, fr.cols)] = sizes.get((fr.rows, fr.cols), 0) + 1
    if len(sizes) > 1:
        listing = ", ".join(f"{r} x {c} ({n} images)" for (r, c), n in sizes.items())
        raise SeriesGeometryError(
            f"{label} mixes image sizes: {listing}; it is not one 3D stack. Remove the odd "
            "images (e.g. a localizer) or export the series again"
        )
    iops = np.array([np.concatenate([f.row_cosine, f.col_cosine]) for f in frames])
    if np.max(np.abs(iops - iops[0])) > 1e-4:
        raise SeriesGeometryError(
            f"{label} holds images of different orientations (ImageOrientationPatient differs); "
            "it is not one 3D stack (a localizer or a multi-planar series?). Pick another series "
            "or export the stack alone"
        )
    pss = np.array([f.pixel_spacing for f in frames])
    if np.max(np.abs(pss - pss[0])) > 1e-4 * np.max(pss[0]):
        raise SeriesGeometryError(f"{label} holds images with different PixelSpacing; it is not one 3D stack")
    row_cos = frames[0].row_cosine / np.linalg.norm(frames[0].row_cosine)
    col_cos = frames[0].col_cosine / np.linalg.norm(frames[0].col_cosine)
    if abs(float(row_cos @ col_cos)) > 1e-4:
        raise SeriesGeometryError(f"{label}: ImageOrientationPatient row and column cosines are not orthogonal")
    return row_cos, col_cos, pss[0]


def _uneven_error(label: str, t: np.ndarray, step: float, tol: float) -> SeriesGeometryError:
    """The error for unevenly spaced slices ``t`` (sorted positions along the normal): missing
    slices where every uneven step is a whole multiple of ``step``, else uneven spacing."""
    dt = np.diff(t)
    uneven = np.abs(dt - step) > tol
    ratio = dt / step
    gaps = [
        (float(t[k]), float(t[k + 1]), int(round(ratio[k])) - 1)
        for k in np.nonzero(uneven)[0]
        if abs(ratio[k] - round(ratio[k])) * step <= tol and round(ratio[k]) >= 2
    ]
    if gaps and len(gaps) == int(np.sum(uneven)):
        detail = "; ".join(f"{m} slice(s) missing between {a:.3f} and {b:.3f} mm" for a, b, m in gaps)
        return SeriesGeometryError(
            f"{label}: slices are missing (regular step {step:.4g} mm along the normal; {detail}). "
            "Copy the complete series, or pass --resample-uneven (resample_uneven=True in Python) to "
            "interpolate across the gap"
        )
    return SeriesGeometryError(
        f"{label}: slices are unevenly spaced (steps from {np.min(dt):.4g} to {np.max(dt):.4g} mm "
        f"along the normal, median {step:.4g} mm). Pass --resample-uneven (resample_uneven=True in "
        "Python) to resample onto an even grid"
    )


def _slice_line(index: np.ndarray, p: np.ndarray, tol: float, label: str) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares line ``p = p0 + index * v`` through the positions: ``(v, p0)``, the slice
    step vector ``v`` (not necessarily along the normal: gantry tilt gives a sheared grid)."""
    # Centred normal equations: exact for exactly collinear, evenly spaced positions.
    k_mean = index.mean()
    p_mean = p.mean(axis=0)
    v = ((index - k_mean) @ (p - p_mean)) / np.sum((index - k_mean) ** 2)
    p0 = p_mean - k_mean * v
    residual = np.max(np.linalg.norm(p0 + index[:, None] * v - p, axis=1))
    if residual > tol:
        raise SeriesGeometryError(
            f"{label}: slice positions do not lie on a line (off by up to {residual:.3g} mm); "
            "the images are not one regular stack"
        )
    return v, p0


def _geometry(group: _Group, *, spacing_tolerance: float, resample_uneven: bool) -> _Geometry:
    """Order the frames along the normal and derive the grid affine (see module docstring)."""
    frames = group.frames
    label = f"series {group.uid or '(no SeriesInstanceUID)'}"
    row_cos, col_cos, pixel_spacing = _stack_axes(group, label)
    normal = np.cross(row_cos, col_cos)
    n = len(frames)
    if n < 2:
        raise SeriesGeometryError(
            f"{label} holds a single image; a 3D volume needs at least 2 parallel slices"
        )
    positions = np.array([f.position for f in frames])
    t_all = positions @ normal
    order = np.argsort(t_all, kind="stable")
    t = t_all[order]
    p = positions[order]
    dt = np.diff(t)
    step = float(np.median(dt))
    abs_tol = 1e-3  # mm: positions are often written with 3-4 decimals
    if np.min(dt) <= abs_tol or step <= abs_tol:
        k = int(np.argmin(dt))
        raise SeriesGeometryError(
            f"{label} has {int(np.sum(dt <= abs_tol)) + 1}+ images at the same position "
            f"({t[k]:.3f} mm along the normal): several echoes, phases or stacks in one series? "
            "Export one of them as its own series"
        )
    tol = max(spacing_tolerance * step, abs_tol)
    resampled = bool(np.any(np.abs(dt - step) > tol))
    if resampled and not resample_uneven:
        raise _uneven_error(label, t, step, tol)
    if resampled:
        n_slices = int(round((t[-1] - t[0]) / step)) + 1
        index = (t - t[0]) * (n_slices - 1) / (t[-1] - t[0])
    else:
        n_slices = n
        index = np.arange(n, dtype=np.float64)
    v, p0 = _slice_line(index, p, tol, label)
    affine = np.eye(4)
    affine[:3, 0] = v
    affine[:3, 1] = col_cos * pixel_spacing[0]
    affine[:3, 2] = row_cos * pixel_spacing[1]
    affine[:3, 3] = p0
    return _Geometry(order=order, affine=affine, t=t, slice_index=index, n_slices=n_slices, resampled=resampled)


def _info(group: _Group, spacing_tolerance: float = 0.01) -> SeriesInfo:
    fr = group.frames[0]
    problem = ""
    spacing = None
    try:
        geo = _geometry(group, spacing_tolerance=spacing_tolerance, resample_uneven=False)
        spacing = tuple(float(s) for s in np.linalg.norm(geo.affine[:3, :3], axis=0))
    except SeriesGeometryError as exc:
        problem = str(exc)
    iops = np.array([np.concatenate([f.row_cosine, f.col_cosine]) for f in group.frames])
    if np.max(np.abs(iops - iops[0])) > 1e-4:
        orientation = "mixed"
    else:
        orientation = orientation_label(np.cross(fr.row_cosine, fr.col_cosine))
    h = group.header
    return SeriesInfo(
        uid=group.uid,
        modality=h["modality"],
        description=h["series_description"],
        manufacturer=h["manufacturer"],
        series_number=h["series_number"],
        n_files=len(group.files),
        n_slices=len(group.frames),
        shape=(len(group.frames), fr.rows, fr.cols),
        orientation=orientation,
        spacing=spacing,
        transfer_syntax=h["transfer_syntax"],
        multiframe=h["multiframe"],
        slice_thickness=h["slice_thickness"],
        problem=problem,
    )


def list_series(path: str | os.PathLike, *, spacing_tolerance: float = 0.01, keep_descriptions: bool = False) -> list[SeriesInfo]:
    """The image series under ``path`` (a folder, searched recursively, or one file).

    Largest first (by voxel count). Non-DICOM files are skipped with a warning. The free-text
    ``description`` and ``manufacturer`` are empty unless ``keep_descriptions``.

    Raises:
        NoDicomFilesError: the folder is empty, missing, or holds no DICOM image.
        DicomError: a file looks like DICOM but its header is truncated/corrupt.
    """
    groups, _ = _scan(path, keep_descriptions=keep_descriptions)
    return [_info(g, spacing_tolerance) for g in groups]


def describe_series(path: str | os.PathLike, *, spacing_tolerance: float = 0.01, keep_descriptions: bool = False) -> str:
    """A human-readable listing of the series under ``path`` (for ``aortaiga info DIR``).

    One block per series: index, SeriesInstanceUID, modality, series number (with
    ``keep_descriptions`` also the free-text description and manufacturer), number of
    files/images, shape ``slices x rows x columns``, orientation, spacing in mm (from the
    positions), transfer syntax, and why it cannot be read when it cannot. No patient
    identifiers are read or shown.
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        groups, skipped = _scan(path, warn=False, keep_descriptions=keep_descriptions)
    infos = [_info(g, spacing_tolerance) for g in groups]
    default = next((i for i, s in enumerate(infos) if s.is_3d), None)
    lines = [
        f"DICOM {'file' if Path(path).is_file() else 'folder'} {Path(path).name or path}: {len(infos)} series in "
        f"{sum(s.n_files for s in infos)} file(s)"
        + (f"; {len(skipped)} non-DICOM file(s) ignored" if skipped else "")
    ]
    for i, s in enumerate(infos, start=1):
        spacing = " x ".join(f"{v:.4g}" for v in s.spacing) + " mm" if s.spacing else "irregular"
        mark = "  <- read by default" if default == i - 1 else ""
        lines.append(f"[{i}] {s.uid or '(no SeriesInstanceUID)'}{mark}")
        free_text = (f" | {s.description or '(no description)'} | {s.manufacturer or '(unknown manufacturer)'}"
                     if keep_descriptions else "")
        lines.append(
            f"    {s.modality or '?'}{free_text} | series number "
            f"{s.series_number if s.series_number is not None else '-'}"
        )
        lines.append(
            f"    {s.n_files} file(s), {s.n_slices} image(s){' (multi-frame)' if s.multiframe else ''}; "
            f"shape {s.shape[0]} x {s.shape[1]} x {s.shape[2]} (slices x rows x columns); {s.orientation}; "
            f"spacing {spacing} (slice, row, column)"
            + (f"; header SliceThickness {s.slice_thickness:.4g} mm" if s.slice_thickness is not None else "")
        )
        lines.append(f"    transfer syntax: {s.transfer_syntax or '(unknown)'}")
        if s.problem:
            lines.append(f"    cannot be read as a 3D volume: {s.problem}")
    if len(infos) > 1:
        lines.append("Pick a series with --series UID (or its [index]).")
    if not keep_descriptions:
        lines.append("Free-text header fields (description, manufacturer) are not shown; "
                     "--keep-descriptions shows them.")
    return "\n".join(lines)


# ============================================================================================
# Pixel data
# ============================================================================================
def _decoder_hint(ts) -> str:
    from pydicom import uid as U

    j2k = {U.JPEG2000Lossless, U.JPEG2000, U.HTJ2KLossless, U.HTJ2KLosslessRPCL, U.HTJ2K}
    jpeg_lossless = {U.JPEGLossless, U.JPEGLosslessSV1}
    jpeg_lossy = {U.JPEGBaseline8Bit, U.JPEGExtended12Bit}
    jpeg_ls = {U.JPEGLSLossless, U.JPEGLSNearLossless}
    if ts in j2k:
        return "pip install pylibjpeg pylibjpeg-openjpeg  (or: pip install python-gdcm)"
    if ts in jpeg_lossless:
        return "pip install pylibjpeg pylibjpeg-libjpeg  (or: pip install python-gdcm)"
    if ts in jpeg_lossy:
        return "pip install pylibjpeg pylibjpeg-libjpeg  (or: pip install pillow, or python-gdcm)"
    if ts in jpeg_ls:
        return "pip install pyjpegls  (or: pip install pylibjpeg pylibjpeg-libjpeg, or python-gdcm)"
    if ts == U.RLELossless:
        return "pydicom decodes RLE with numpy; or pip install pylibjpeg pylibjpeg-rle"
    return "pip install python-gdcm"


def _missing_decoder(ts, path: Path, detail: str) -> MissingDecoderError:
    return MissingDecoderError(
        f"{path.name}: pixel data are compressed as '{ts.name}' ({ts}) and no installed pydicom "
        f"decoder plugin can decode them ({detail}). Install one: {_decoder_hint(ts)}"
    )


def _corrupt_pixels(ts, path: Path, exc: BaseException) -> DicomError:
    """The pixel data of ``path`` could not be decoded although a decoder is installed."""
    text = re.sub(r" (object )?at 0x[0-9a-fA-F]+", "", str(exc))  # no run-dependent addresses
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    # pydicom lists each plugin's own error on the lines after its summary
    detail = "; ".join(lines[1:3] or lines[:1])[:200] or type(exc).__name__
    how = f"as '{ts.name}' " if ts.is_compressed else ""
    return DicomError(
        f"{path}: the pixel data cannot be decoded {how}({detail}); they are truncated or corrupt: "
        "copy the file again from the archive or remove it"
    )


def _decode(ds, path: Path) -> np.ndarray:
    """Stored pixel values, shape ``(frames, rows, cols)`` (gray) or ``(frames, rows, cols, 3)``."""
    from pydicom.pixels import get_decoder

    if "PixelData" not in ds and "FloatPixelData" not in ds and "DoubleFloatPixelData" not in ds:
        raise DicomError(
            f"{path} has an image header but no pixel data; the file is truncated or corrupt: "
            "copy it again or remove it"
        )
    ts = ds.file_meta.TransferSyntaxUID
    if ts.is_compressed:
        try:
            decoder = get_decoder(ts)
        except NotImplementedError:
            raise _missing_decoder(ts, path, "pydicom has no decoder for it") from None
        if not decoder.is_available:
            detail = "; ".join(decoder.missing_dependencies) or "no plugin available"
            raise _missing_decoder(ts, path, detail)
    try:
        arr = ds.pixel_array
    except (RuntimeError, ValueError, EOFError, OSError, KeyError, AttributeError, TypeError, IndexError,
            OverflowError, MemoryError, NotImplementedError, struct.error) as exc:
        # A decoder for the transfer syntax is available (checked above): it failed on the data.
        raise _corrupt_pixels(ts, path, exc) from None
    n_frames = int(_get(ds, "NumberOfFrames", 1) or 1)
    spp = int(_get(ds, "SamplesPerPixel", 1))
    photometric = str(_get(ds, "PhotometricInterpretation", ""))
    if photometric == "PALETTE COLOR":
        from pydicom.pixels import apply_color_lut

        arr = apply_color_lut(arr, ds)
        spp = 3
    if n_frames == 1:
        arr = arr[None]
    if spp == 3 and arr.shape[-1] != 3:
        raise DicomError(f"{path}: unexpected pixel array shape {arr.shape} for an RGB image")
    return arr


def rgb_to_gray(rgb: Real[npt.ArrayLike, " *shape 3"]) -> Float[np.ndarray, " *shape"]:
    """Luminosity gray value ``0.3 R + 0.6 G + 0.1 B`` of an ``(..., 3)`` array (float64)."""
    rgb = np.asarray(rgb, dtype=np.float64)
    return rgb @ np.asarray(RGB_WEIGHTS)


# ============================================================================================
# Loading
# ============================================================================================
def _select(groups: list[_Group], series, path) -> tuple[_Group, str]:
    if series is None:
        if len(groups) == 1:
            return groups[0], "the only series"
        infos = [_info(g) for g in groups]
        pick = next((i for i, s in enumerate(infos) if s.is_3d), 0)
        others = [g.uid or "(no SeriesInstanceUID)" for j, g in enumerate(groups) if j != pick]
        warnings.warn(
            f"{path} holds {len(groups)} series; reading the largest"
            f"{' 3D' if infos[pick].is_3d else ''} one, "
            f"{groups[pick].uid or '(no SeriesInstanceUID)'} ({infos[pick].n_slices} images); "
            f"choose another with --series UID (series= in Python): {', '.join(others)}",
            UserWarning,
            stacklevel=3,
        )
        return groups[pick], f"largest 3D series of {len(groups)}"
    if isinstance(series, (int, np.integer)) and not isinstance(series, bool):
        if not 1 <= series <= len(groups):
            raise InputError(f"series index {series} is out of range: {path} holds {len(groups)} series (1..{len(groups)})")
        return groups[series - 1], f"series [{series}] as requested"
    text = str(series).strip()
    if text.startswith("[") and text.endswith("]") and text[1:-1].isdigit():
        return _select(groups, int(text[1:-1]), path)
    exact = [g for g in groups if g.uid == text]
    if exact:
        return exact[0], "as requested"
    prefix = [g for g in groups if text and g.uid.startswith(text)]
    if len(prefix) == 1:
        return prefix[0], "as requested (UID prefix)"
    listing = ", ".join(g.uid or "(no SeriesInstanceUID)" for g in groups)
    raise InputError(
        f"no single series matches {text!r} under {path}; the series are: {listing} "
        "(run `aortaiga info` on the folder)"
    )


def load_series(
    path: str | os.PathLike,

    series: str | int | None = None,
    resample_uneven: bool = False,
    *,
    spacing_tolerance: float = 0.01,
    dtype: npt.DTypeLike = np.float32,
    keep_descriptions: bool = False,
) -> Volume:

    """Read one DICOM series into a :class:`Volume` (array ``(slice, row, column)``, LPS mm).

    Args:
        path: a folder (searched recursively) or a single (multi-frame) DICOM file.
        series: which series when there are several: a SeriesInstanceUID, a unique UID prefix,
            or the 1-based index shown by :func:`describe_series` (``3`` or ``"[3]"``). By
            default the largest readable 3D series, with a warning.
        resample_uneven: interpolate (linearly, along the slice axis) onto an even grid when
            slices are missing or unevenly spaced, instead of raising.
        spacing_tolerance: relative deviation of a slice step from the median step that still
            counts as even (default 1 %; at least 1e-3 mm).
        dtype: floating dtype of the voxel values after rescale (float32 by default: exact for
            12/16-bit data with integer slope; pass ``np.float64`` for more).
        keep_descriptions: read the free-text SeriesDescription and Manufacturer into the
            volume (left empty by default; see the module docstring).

    Returns:
        A :class:`Volume` whose ``array[k, r, c]`` is the rescaled value of slice ``k`` (in
        order along the normal), row ``r``, column ``c``; ``meta`` holds the transfer syntax,
        header SliceThickness, orientation label, the choice among several series, and whether
        the grid was resampled.

    Raises:
        NoDicomFilesError: empty folder, no DICOM image.
        SeriesGeometryError: mixed sizes/orientations, a single image, duplicates, missing
            slices or uneven spacing (without ``resample_uneven``).
        MissingDecoderError: no pydicom plugin decodes the transfer syntax (message names the
            package to install).
        PixelValueError: the rescale makes voxel values non-finite (file named).
        ResourceLimitError: the voxel array would not fit in the memory available.
        DicomError: a truncated/corrupt file (named in the message).
    """
    groups, skipped = _scan(path, keep_descriptions=keep_descriptions)
    group, choice = _select(groups, series, path)
    geo = _geometry(group, spacing_tolerance=spacing_tolerance, resample_uneven=resample_uneven)
    frames = [group.frames[i] for i in geo.order]
    fr0 = frames[0]
    _check_voxel_memory(max(len(frames), geo.n_slices), fr0.rows, fr0.cols, np.dtype(dtype).itemsize, geo.resampled)
    stack, rgb = _read_stack(frames, dtype, geo.resampled)
    if geo.resampled:
        stack = _resample_slices(stack, geo.slice_index, geo.n_slices)
    selection = {
        "series_choice": choice,
        "other_series": [g.uid for g in groups if g is not group],
        "n_ignored_files": len(skipped),
    }
    h = group.header
    return Volume(
        array=stack.astype(dtype, copy=False),
        affine=geo.affine,
        modality=h["modality"],
        manufacturer=h["manufacturer"],
        series_description=h["series_description"],
        series_uid=group.uid,
        meta=_volume_meta(group, frames, geo, rgb, selection),
    )


def _frame_pixels(fr: _Frame) -> np.ndarray:
    """The decoded pixel array of ``fr``'s file (frames first), checked against its header."""
    import pydicom

    try:
        ds = pydicom.dcmread(fr.path)
    except Exception as exc:  # truncated inside the header or pixel element
        raise DicomError(
            f"cannot read {fr.path} ({exc}); the file is truncated or corrupt: copy it "
            "again from the archive or remove it"
        ) from None
    with _interpreting(fr.path):  # e.g. an unknown transfer syntax UID
        pixels = _decode(ds, fr.path)
    if pixels.shape[1:3] != (fr.rows, fr.cols):
        raise DicomError(f"{fr.path}: pixel array {pixels.shape[1:3]} does not match Rows x Columns")
    return pixels


def _read_stack(frames: list[_Frame], dtype, resampled: bool) -> tuple[np.ndarray, bool]:
    """``(stack, rgb)``: the rescaled images of ``frames`` in order (float64 when they are to
    be resampled, else ``dtype``), and whether any was RGB (converted to gray)."""
    fr0 = frames[0]
    # Rescale in float64 per image, store in the output dtype (half the memory of a float64 stack).
    stack = np.empty((len(frames), fr0.rows, fr0.cols), dtype=np.float64 if resampled else dtype)
    cache: dict[Path, np.ndarray] = {}
    rgb = False
    for k, fr in enumerate(frames):
        pixels = cache.get(fr.path)
        if pixels is None:
            pixels = _frame_pixels(fr)
            if pixels.ndim == 4:
                rgb = True
            if fr.frame is not None:  # keep multi-frame files for their other frames
                cache[fr.path] = pixels
        image = pixels[fr.frame if fr.frame is not None else 0]
        if image.ndim == 3:
            image = rgb_to_gray(image)
        with np.errstate(over="ignore", invalid="ignore"):  # overflow is reported just below
            stack[k] = np.asarray(image, dtype=np.float64) * fr.slope + fr.intercept
        _require_finite(stack[k], fr)
    return stack, rgb


def _volume_meta(group: _Group, frames: list[_Frame], geo: _Geometry, rgb: bool, selection: dict) -> dict:
    """:attr:`Volume.meta` of a read series; ``selection``: ``series_choice``,
    ``other_series``, ``n_ignored_files``."""
    h = group.header
    fr0 = frames[0]
    return {
        "source_format": "dicom",
        "transfer_syntax": h["transfer_syntax"],
        "transfer_syntax_uid": h["transfer_syntax_uid"],
        "sop_class_uid": h["sop_class_uid"],
        "series_number": h["series_number"],
        "frame_of_reference_uid": h["frame_of_reference_uid"],
        "orientation": orientation_label(np.cross(fr0.row_cosine, fr0.col_cosine)),
        "header_slice_thickness": h["slice_thickness"],
        "n_files": len(group.files),
        "n_images": len(frames),
        "multiframe": h["multiframe"],
        "series_choice": selection["series_choice"],
        "other_series": selection["other_series"],
        "n_ignored_files": selection["n_ignored_files"],
        "resampled_uneven": geo.resampled,
        "rescale_applied": True,
        "rgb_to_gray": "0.3R+0.6G+0.1B" if rgb else None,
        "photometric": h["photometric"],
    }


def _check_voxel_memory(n_slices: int, rows: int, cols: int, itemsize: int, resampled: bool) -> None:
    """Refuse a series whose voxel array (plus one decoded image, and the float64 stack and
    its interpolation when resampled) would not fit in the memory available."""
    voxels = n_slices * rows * cols
    need = voxels * (itemsize + (3 * 8 if resampled else 0)) + rows * cols * 8 * 4
    check_memory(need, f"reading {n_slices} images of {rows} x {cols} pixels ({voxels:,} voxels)",
                 "read a smaller series, or crop or downsample it first")


def _require_finite(image: np.ndarray, frame: _Frame) -> None:
    """Raise :class:`PixelValueError` naming the file when rescaled voxels are not finite."""
    if np.isfinite(image).all():
        return
    raise PixelValueError(
        f"{frame.path}: RescaleSlope {frame.slope:g} and RescaleIntercept {frame.intercept:g} make "
        "voxel values infinite or not a number (beyond the range of the voxel type, or non-finite "
        "stored values); fix the header's rescale or export the series again"
    )


def _resample_slices(stack: np.ndarray, index: np.ndarray, n_slices: int) -> np.ndarray:
    """Linear interpolation along axis 0 from slices at fractional grid ``index`` (sorted) onto
    the integer grid ``0..n_slices-1``."""
    target = np.arange(n_slices, dtype=np.float64)
    hi = np.clip(np.searchsorted(index, target, side="right"), 1, len(index) - 1)
    lo = hi - 1
    w = ((target - index[lo]) / (index[hi] - index[lo]))[:, None, None]
    return stack[lo] * (1.0 - w) + stack[hi] * w
