"""Write a :class:`Volume` as a real DICOM series (pydicom): one single-frame MR or CT Image
Storage file per slice.

Geometry follows DICOM PS3.3 C.7.6.2 (Image Plane): for slice ``k`` of the written stack
``ImagePositionPatient = affine @ (k, 0, 0, 1)``, ``ImageOrientationPatient`` = (row cosine =
unit direction of the column index, column cosine = unit direction of the row index),
``PixelSpacing = (row spacing, column spacing)`` = (step between rows, step between columns).
:func:`aortaiga.imaging.load_series` reads such a series back to the identical array and
affine (to the 16-character precision of DICOM decimal strings, ~1e-10 mm).

Stored values are unsigned or signed 16-bit integers with ``RescaleSlope``/``RescaleIntercept``
(see :attr:`DicomWriteOptions.rescale`). Patient-module attributes are present (they are type 2) but empty unless a
``patient_name`` is given (tests use that to check that no identifier leaks).
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import os
from pathlib import Path
from typing import NamedTuple

import numpy as np

from .._atomic import atomic_write
from ..errors import InputError
from .reformat import lps_permutation, permute_axes
from .volume import Volume

__all__ = ["write_dicom_series", "DicomWriteOptions", "ORIENTATIONS"]

#: Standard in-plane layouts: (row cosine, column cosine) of ImageOrientationPatient (LPS).
#: axial: columns run to the patient's left, rows posterior, slices superior (normal +z);
#: coronal: columns left, rows inferior, slices posterior (normal +y);
#: sagittal: columns posterior, rows inferior, slices to the right (normal -x).
ORIENTATIONS = {
    "axial": ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0)),
    "coronal": ((1.0, 0.0, 0.0), (0.0, 0.0, -1.0)),
    "sagittal": ((0.0, 1.0, 0.0), (0.0, 0.0, -1.0)),
}

_SOP_CLASS = {
    "MR": "1.2.840.10008.5.1.4.1.1.4",  # MR Image Storage
    "CT": "1.2.840.10008.5.1.4.1.1.2",  # CT Image Storage
}

_TRANSFER_SYNTAXES = {
    "explicit little endian": "1.2.840.10008.1.2.1",
    "implicit little endian": "1.2.840.10008.1.2",
    "rle": "1.2.840.10008.1.2.5",
    "jpeg2000 lossless": "1.2.840.10008.1.2.4.90",
}


def _ds(value: float) -> str:
    """A DICOM decimal string (at most 16 characters) as close to ``value`` as possible."""
    from pydicom.valuerep import format_number_as_ds

    text = format_number_as_ds(float(value))
    return "0" if float(text) == 0.0 else text


def _arrange(volume: Volume, orientation: str | None) -> Volume:
    """Re-index the volume (exactly) so that axis 0 = slices, 1 = rows, 2 = columns."""
    if orientation is None:
        return volume
    key = orientation.lower()
    if key not in ORIENTATIONS:
        raise InputError(f"orientation must be one of {sorted(ORIENTATIONS)} or None, got {orientation!r}")
    row_cos, col_cos = (np.asarray(c) for c in ORIENTATIONS[key])
    normal = np.cross(row_cos, col_cos)
    target = []
    for vec in (normal, col_cos, row_cos):  # axes: slice, row, column
        target.append(int(np.argmax(np.abs(vec))))
    perm = lps_permutation(volume, tuple(target))
    if perm is None:
        raise InputError(
            f"orientation={orientation!r} needs a volume whose axes are along the LPS axes; this one "
            "is oblique: pass orientation=None to write its own geometry"
        )
    axes, flip = perm
    # lps_permutation aligns with +LPS; flip where the standard layout runs along -LPS.
    signs = [np.sign(vec[t]) for vec, t in zip((normal, col_cos, row_cos), target)]
    flip = tuple(f != (s < 0) for f, s in zip(flip, signs))
    return permute_axes(volume, axes, flip)


def _quantize(array: np.ndarray, rescale) -> tuple[np.ndarray, float, float]:
    """Stored 16-bit integers and (slope, intercept) with ``array ~= stored * slope + intercept``.

    ``rescale=None`` (auto): integer-valued data that fit in int16/uint16 are stored as they are
    (slope 1, intercept 0); other data are mapped linearly onto 0..65535 (error at most half a
    step, ``slope / 2``). A ``(slope, intercept)`` pair is used as given (values outside the
    16-bit range raise). Slope and intercept are rounded to DICOM decimal strings *before*
    quantizing, so a reader applying the written values gets exactly ``stored * slope +
    intercept``.
    """
    arr = np.asarray(array)
    if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
        raise InputError("the volume holds NaN or infinite values; DICOM cannot store them")
    lo, hi = float(arr.min()), float(arr.max())
    integral = arr.dtype.kind in "iub" or bool(np.array_equal(arr, np.rint(arr)))
    if rescale is None:
        if integral and lo >= -32768 and hi <= 65535 and (hi <= 32767 or lo >= 0):
            dtype = np.uint16 if lo >= 0 else np.int16
            return arr.astype(dtype), 1.0, 0.0
        intercept = float(_ds(lo))
        if intercept > lo:  # the DS rounding must not cut off the minimum
            intercept = float(_ds(lo - abs(lo) * 1e-9 - 1e-12))
        slope = float(_ds((hi - intercept) / 65535.0 if hi > intercept else 1.0))
        for _ in range(60):  # DS keeps >= ~10 significant digits: 1e-9 steps survive rounding
            if (hi - intercept) / slope <= 65535.0:
                break
            slope = float(_ds(slope * (1.0 + 1e-9)))
    else:
        slope, intercept = float(_ds(rescale[0])), float(_ds(rescale[1]))
        if slope == 0:
            raise InputError("RescaleSlope must not be 0")
    stored = np.rint((np.asarray(arr, dtype=np.float64) - intercept) / slope)
    smin, smax = float(stored.min()), float(stored.max())
    if smin >= 0 and smax <= 65535:
        return stored.astype(np.uint16), slope, intercept
    if smin >= -32768 and smax <= 32767:
        return stored.astype(np.int16), slope, intercept
    raise InputError(
        f"values {lo:.6g}..{hi:.6g} do not fit 16 bits with slope {slope} and intercept {intercept}; "
        "pass rescale=None (automatic) or a larger slope"
    )


@dataclasses.dataclass(frozen=True)
class DicomWriteOptions:
    """Header and encoding choices of :func:`write_dicom_series`.

    Attributes:
        series_description: SeriesDescription.
        shuffle_names: random file names and InstanceNumbers in random order (not in slice
            order), as real exports often have; else ``IM000001.dcm``... in slice order.
        rescale: ``(slope, intercept)``, or ``None`` for automatic (see :func:`_quantize`).
        patient_name: PatientName (empty by default; only tests set one).
        transfer_syntax: ``"explicit little endian"``, ``"implicit little endian"``, ``"rle"``
            (pydicom's RLE encoder) or ``"jpeg2000 lossless"`` (pylibjpeg-openjpeg encoder).
        seed: seed of the shuffling and of the UIDs' randomness (reproducible file names);
            ``None``: fresh randomness and pydicom-generated UIDs.
        manufacturer: Manufacturer.
        series_number: SeriesNumber.
    """

    series_description: str = "aortaiga synthetic series"
    shuffle_names: bool = True
    rescale: tuple[float, float] | None = None
    patient_name: str | None = None
    transfer_syntax: str = "explicit little endian"
    seed: int | None = None
    manufacturer: str = "aortaiga"
    series_number: int = 1

    def __post_init__(self):
        if str(self.transfer_syntax).lower() not in _TRANSFER_SYNTAXES:
            raise InputError(
                f"transfer_syntax must be one of {sorted(_TRANSFER_SYNTAXES)}, got {self.transfer_syntax!r}"
            )


class _SliceGeometry(NamedTuple):
    """The written stack: the volume re-indexed (axis 0 along the slice normal), its in-plane
    cosines and spacings (DICOM's row/column convention) and the slice normal."""

    volume: Volume
    row_cos: np.ndarray
    col_cos: np.ndarray
    row_spacing: float
    col_spacing: float
    normal: np.ndarray


def _slice_geometry(vol: Volume) -> _SliceGeometry:
    """DICOM in-plane geometry of ``vol``; a left-handed stack is reversed along axis 0."""
    a = vol.affine
    col_step, row_step = a[:3, 1], a[:3, 2]  # moving down one row / right one column
    row_spacing, col_spacing = np.linalg.norm(col_step), np.linalg.norm(row_step)
    row_cos, col_cos = row_step / col_spacing, col_step / row_spacing
    if abs(float(row_cos @ col_cos)) > 1e-9:
        raise InputError(
            "the volume's row and column axes (array axes 2 and 1) are not orthogonal; DICOM "
            "images need orthogonal in-plane axes (reformat the volume first)"
        )
    normal = np.cross(row_cos, col_cos)
    if float(a[:3, 0] @ normal) < 0:
        vol = permute_axes(vol, (0, 1, 2), (True, False, False))
    return _SliceGeometry(vol, row_cos, col_cos, row_spacing, col_spacing, normal)


def _uid_source(seed: int | None, entropy: int):
    """``uid(tag)``: a fresh UID, or with a ``seed`` a reproducible UUID-derived one
    (PS3.5 B.2: ``"2.25."`` + the UUID as an integer)."""
    from pydicom.uid import UID, generate_uid

    def uid(tag: str) -> UID:
        if seed is None:
            return generate_uid()
        digest = hashlib.sha256(f"aortaiga:{entropy}:{tag}".encode()).digest()[:16]
        return UID(f"2.25.{int.from_bytes(digest, 'big')}")

    return uid


class _SeriesHeader(NamedTuple):
    """What every slice of a series shares."""

    modality: str
    options: DicomWriteOptions
    geometry: _SliceGeometry
    study_uid: str
    series_uid: str
    frame_uid: str
    now: datetime.datetime
    pixel_representation: int
    slope: float
    intercept: float


def _patient_study_series(ds, head: _SeriesHeader) -> None:
    """Patient, study and series modules (patient attributes empty unless a name is given)."""
    opts = head.options
    ds.StudyDate = ds.SeriesDate = ds.ContentDate = head.now.strftime("%Y%m%d")
    ds.StudyTime = ds.SeriesTime = ds.ContentTime = head.now.strftime("%H%M%S")
    ds.AccessionNumber = ""
    ds.Modality = head.modality
    ds.Manufacturer = opts.manufacturer
    ds.ReferringPhysicianName = ""
    ds.SeriesDescription = opts.series_description
    ds.PatientName = opts.patient_name or ""
    ds.PatientID = ""
    ds.PatientBirthDate = ""
    ds.PatientSex = ""
    ds.StudyInstanceUID = head.study_uid
    ds.SeriesInstanceUID = head.series_uid
    ds.StudyID = ""
    ds.SeriesNumber = int(opts.series_number)


def _image_plane_pixel(ds, head: _SeriesHeader, position, rows: int, cols: int) -> None:
    """Image plane (PS3.3 C.7.6.2), image pixel and modality-specific attributes."""
    g = head.geometry
    thickness = float(np.linalg.norm(g.volume.affine[:3, 0]))
    ds.PatientPosition = "HFS"
    ds.FrameOfReferenceUID = head.frame_uid
    ds.PositionReferenceIndicator = ""
    ds.ImagePositionPatient = [_ds(v) for v in position]
    ds.ImageOrientationPatient = [_ds(v) for v in (*g.row_cos, *g.col_cos)]
    ds.PixelSpacing = [_ds(g.row_spacing), _ds(g.col_spacing)]
    ds.SliceThickness = _ds(thickness)
    ds.SpacingBetweenSlices = _ds(thickness)
    ds.SliceLocation = _ds(float(position @ g.normal))
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = "MONOCHROME2"
    ds.Rows, ds.Columns = rows, cols
    ds.BitsAllocated = ds.BitsStored = 16
    ds.HighBit = 15
    ds.PixelRepresentation = head.pixel_representation
    ds.RescaleIntercept = _ds(head.intercept)
    ds.RescaleSlope = _ds(head.slope)
    if head.modality == "CT":
        ds.RescaleType = "HU"
        ds.KVP = ""
        ds.AcquisitionNumber = 1
    else:
        ds.ScanningSequence = "GR"
        ds.SequenceVariant = "SP"
        ds.ScanOptions = ""
        ds.MRAcquisitionType = "3D"
        ds.RepetitionTime = ""
        ds.EchoTime = ""
        ds.EchoTrainLength = ""


def _slice_dataset(head: _SeriesHeader, pixels: np.ndarray, k: int, sop_uid, instance_number: int):
    """The dataset of slice ``k`` (``pixels``: its stored 16-bit values), uncompressed."""
    from pydicom.dataset import Dataset, FileMetaDataset
    from pydicom.uid import PYDICOM_IMPLEMENTATION_UID, UID

    a = head.geometry.volume.affine
    position = a[:3, 3] + k * a[:3, 0]
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = _SOP_CLASS[head.modality]
    meta.MediaStorageSOPInstanceUID = sop_uid
    meta.TransferSyntaxUID = UID(_TRANSFER_SYNTAXES["explicit little endian"])
    meta.ImplementationClassUID = PYDICOM_IMPLEMENTATION_UID
    ds = Dataset()
    ds.file_meta = meta
    ds.SpecificCharacterSet = "ISO_IR 100"
    ds.ImageType = ["DERIVED", "SECONDARY", "AXIAL"] if head.modality == "CT" else ["DERIVED", "SECONDARY"]
    ds.SOPClassUID = _SOP_CLASS[head.modality]
    ds.SOPInstanceUID = sop_uid
    _patient_study_series(ds, head)
    ds.InstanceNumber = int(instance_number)
    _image_plane_pixel(ds, head, position, *pixels.shape)
    ds.PixelData = np.ascontiguousarray(pixels).astype(pixels.dtype.newbyteorder("<")).tobytes()
    return ds


def _encode(ds, transfer_syntax: str) -> None:
    """Set ``ds``'s transfer syntax, compressing its pixels where the syntax asks (in place)."""
    from pydicom.uid import UID

    ts_key = transfer_syntax.lower()
    ts_uid = UID(_TRANSFER_SYNTAXES[ts_key])
    if ts_key == "implicit little endian":
        ds.file_meta.TransferSyntaxUID = ts_uid
    elif ts_key in ("rle", "jpeg2000 lossless"):
        plugin = "pylibjpeg" if ts_key == "jpeg2000 lossless" else ""
        try:
            ds.compress(ts_uid, encoding_plugin=plugin, generate_instance_uid=False)
        except (RuntimeError, ValueError) as exc:
            raise InputError(
                f"cannot encode the slices as {ts_uid.name}: {str(exc).splitlines()[-1].strip()} "
                "(JPEG 2000 needs images of at least 32 x 32 pixels and pylibjpeg-openjpeg); "
                "use transfer_syntax='explicit little endian'"
            ) from None


def _instance_numbers(n_slices: int, shuffle: bool, rng) -> np.ndarray:
    """InstanceNumbers in slice order, or shuffled (never the identity for two or more slices)."""
    instance_numbers = np.arange(1, n_slices + 1)
    if shuffle:
        instance_numbers = rng.permutation(instance_numbers)
        if n_slices > 1 and np.all(instance_numbers == np.arange(1, n_slices + 1)):
            instance_numbers = instance_numbers[::-1].copy()
    return instance_numbers


def write_dicom_series(
    volume: Volume,
    folder: str | os.PathLike,

    modality: str = "MR",
    orientation: str | None = None,
    *,
    options: DicomWriteOptions = DicomWriteOptions(),
) -> list[Path]:
    """Write ``volume`` as a DICOM series into ``folder`` (created if needed).

    Args:
        volume: the image; its axis 0 becomes the slices, 1 the rows, 2 the columns unless
            ``orientation`` re-indexes it. Rows and columns must be orthogonal.
        folder: output folder; one ``.dcm`` file per slice, each written atomically.
        modality: ``"MR"`` (MR Image Storage) or ``"CT"`` (CT Image Storage; RescaleType HU).
        orientation: ``None`` writes the volume's own geometry (any, oblique included);
            ``"axial"``/``"coronal"``/``"sagittal"`` first re-indexes an LPS-aligned volume
            (exactly: transpose/flip) to the standard layout of :data:`ORIENTATIONS`.
        options: header and encoding choices (:class:`DicomWriteOptions`).

    Returns:
        The written paths, in slice order (increasing along the slice normal).

    If the volume is left-handed in (slice, row, column) order (its slice step points against
    ``row cosine x column cosine``) the slice order is reversed before writing, since a reader
    orders slices along the normal; the written grid is then the same voxels with axis 0
    reversed.
    """
    import pydicom

    modality = modality.upper()
    if modality not in _SOP_CLASS:
        raise InputError(f"modality must be 'MR' or 'CT', got {modality!r}")
    if not isinstance(options, DicomWriteOptions):
        raise InputError(f"options must be a DicomWriteOptions, got {type(options).__name__}")
    geometry = _slice_geometry(_arrange(volume, orientation))
    stored, slope, intercept = _quantize(geometry.volume.array, options.rescale)
    n_slices = geometry.volume.shape[0]
    rng = np.random.default_rng(options.seed)
    instance_numbers = _instance_numbers(n_slices, options.shuffle_names, rng)
    uid = _uid_source(options.seed, int(rng.integers(0, 2**62)))
    head = _SeriesHeader(
        modality, options, geometry, uid("study"), uid("series"), uid("frame"),
        datetime.datetime.now(datetime.timezone.utc), 1 if stored.dtype == np.int16 else 0, slope, intercept,
    )
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths: list[Path] = []
    for k in range(n_slices):
        ds = _slice_dataset(head, stored[k], k, uid(f"sop{k}"), instance_numbers[k])
        _encode(ds, options.transfer_syntax)
        name = f"{rng.bytes(10).hex()}.dcm" if options.shuffle_names else f"IM{k + 1:06d}.dcm"
        path = folder / name
        with atomic_write(path, "wb") as handle:
            pydicom.dcmwrite(handle, ds, enforce_file_format=True)
        paths.append(path)
    return paths
