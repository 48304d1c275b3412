"""Read NIfTI, MetaImage and NRRD volumes (and DICOM folders) into a :class:`Volume`; write
NIfTI.

Every reader returns the file's voxel grid with an affine from array index (array axis order)
to **LPS** mm:

* NIfTI (``.nii``, ``.nii.gz``; nibabel): the sform/qform maps ``(i, j, k)`` to RAS mm, so
  ``A_lps = diag(-1, -1, 1, 1) @ A_ras``. The array keeps nibabel's ``(i, j, k)`` order.
* MetaImage (``.mha``, ``.mhd`` + raw; our own reader): ITK's convention is LPS. Voxel ``(i, j,
  k)`` (``i`` fastest in the file) is at ``Offset + D @ (spacing * (i, j, k))`` where the
  direction of image axis ``a`` is row ``a`` of the row-major ``TransformMatrix`` (as ITK's
  ``MetaImageIO::ReadImageInformation`` reads it). The array is returned in memory order
  ``(k, j, i)`` (no copy), so ``affine[:3, 0]`` is the k direction.
  ``AnatomicalOrientation`` is informative only (ITK ignores it too) and is kept in ``meta``.
* NRRD (pynrrd): ``space directions`` rows are the axis vectors, ``space origin`` the first
  voxel centre, ``space`` one of left-posterior-superior / right-anterior-superior /
  left-anterior-superior (or the 3-letter forms) and is converted to LPS. Array order
  ``(k, j, i)`` (pynrrd ``index_order="C"``).

Every reader checks the header's sizes before reading the data (the array must fit in the
memory available, :func:`aortaiga._resources.check_memory`) and refuses voxel values that are
not finite (NaN, infinity, or a scaling that overflows), naming the file: such values would
make every later stage fail in ways that do not point back to the file.
"""

from __future__ import annotations

import os
import warnings
import zlib
from pathlib import Path

import numpy as np
import numpy.typing as npt
from jaxtyping import Float, Shaped

from .._atomic import atomic_path
from .._resources import check_memory
from ..errors import InputError, VolumeFormatError
from .volume import Volume

__all__ = ["load_volume", "read_metaimage", "read_nifti", "read_nrrd", "write_nifti", "describe_volume_file",
           "VOLUME_SUFFIXES", "RAS_FROM_LPS"]

#: file name endings read as volume files (not DICOM)
VOLUME_SUFFIXES = (".nii.gz", ".nii", ".mha", ".mhd", ".nrrd", ".nhdr")

#: diag(-1, -1, 1, 1): converts LPS <-> RAS (its own inverse).
RAS_FROM_LPS = np.diag([-1.0, -1.0, 1.0, 1.0])


def _suffix(path: Path) -> str:
    name = path.name.lower()
    for ext in (".nii.gz", ".nii", ".mha", ".mhd", ".nrrd", ".nhdr", ".dcm"):
        if name.endswith(ext):
            return ext
    return path.suffix.lower()


def load_volume(path: str | os.PathLike, **dicom_options) -> Volume:
    """Read a volume, dispatching on what ``path`` is.

    * a folder, a ``.dcm`` file, or a file with the DICOM preamble -> :func:`load_series`
      (``dicom_options`` such as ``series=`` and ``resample_uneven=`` are passed on);
    * ``.nii`` / ``.nii.gz`` -> :func:`read_nifti`; ``.mha`` / ``.mhd`` -> :func:`read_metaimage`;
      ``.nrrd`` / ``.nhdr`` -> :func:`read_nrrd`.

    Raises:
        FileNotFoundError (as :class:`NoDicomFilesError` for folders): nothing at ``path``.
        VolumeFormatError: an unknown extension or an unreadable file.
    """
    from .dicom import _has_preamble, load_series

    path = Path(path)
    if path.is_dir():
        return load_series(path, **dicom_options)
    if not path.exists():
        raise VolumeFormatError(f"{path} does not exist; give a DICOM folder or a .nii/.nii.gz/.mha/.mhd/.nrrd file")
    ext = _suffix(path)
    if ext in (".nii.gz", ".nii"):
        return read_nifti(path)
    if ext in (".mha", ".mhd"):
        return read_metaimage(path)
    if ext in (".nrrd", ".nhdr"):
        return read_nrrd(path)
    if ext == ".dcm" or _has_preamble(path):
        return load_series(path, **dicom_options)

    raise VolumeFormatError(
        f"{path}: unknown volume format {ext!r}; aortaiga reads DICOM folders, .nii, .nii.gz, .mha, "
        ".mhd, .nrrd and .nhdr"
    )


def describe_volume_file(path) -> str:
    """``aortaiga info`` of a NIfTI/MetaImage/NRRD file: format, array axes, spacing, what the
    header says about the orientation and what the image shows
    (:mod:`aortaiga.imaging.orientation_check`). Only geometry and voxel values are read."""
    from .orientation_check import axis_names, describe_orientation, header_claim

    path = Path(path)
    volume = load_volume(path)
    names = axis_names(volume)
    spacing = " x ".join(f"{v:.4g}" for v in volume.spacing)
    axes = ", ".join(
        f"{n} along {'+-'[int(d[np.argmax(np.abs(d))] < 0)]}{'xyz'[int(np.argmax(np.abs(d)))]}"
        for n, d in zip(names, volume.directions.T)
    )
    lines = [
        f"{volume.meta.get('source_format', 'volume')} file {path.name}: array {' x '.join(map(str, volume.shape))} "
        f"({', '.join(names)}), spacing {spacing} mm, {volume.array.dtype}"
        + (f", modality {volume.modality}" if volume.modality else ""),
        f"header: {header_claim(volume)}; axes {axes} (LPS)",
        *describe_orientation(volume, path),
    ]
    return "\n".join(lines)


def _check_size(path: Path, shape, itemsize: int, what: str) -> None:
    """Refuse a volume whose array (``shape`` of ``itemsize``-byte values) would not fit."""
    voxels = int(np.prod([int(n) for n in shape], dtype=object))
    check_memory(voxels * itemsize * 2, f"reading the {what} {path.name} ({voxels:,} voxels)",
                 "read a smaller volume, or crop or downsample it first")


def _require_finite(array: np.ndarray, path: Path, why: str) -> np.ndarray:
    """``array`` if every voxel is finite (checked slab by slab, no full-size temporary)."""
    if array.dtype.kind in "fc":
        for k in range(0, array.shape[0], 8):
            if not np.isfinite(array[k : k + 8]).all():
                raise VolumeFormatError(
                    f"{path}: the volume holds voxel values that are not finite (NaN or infinity{why}); "
                    "replace them (e.g. by the background value) before reconstructing"
                )
    return array


# ============================================================================================
# NIfTI
# ============================================================================================
def read_nifti(path: str | os.PathLike) -> Volume:
    """A NIfTI-1/2 file -> :class:`Volume` (array ``(i, j, k)``, affine to LPS mm).

    The scaled data (``scl_slope``/``scl_inter`` applied by nibabel) keep their dtype when
    unscaled (a label map stays integer). A trailing time axis of length 1 is dropped.
    """
    import nibabel as nib

    path = Path(path)
    try:
        img = nib.load(str(path))
        shape = tuple(int(n) for n in img.shape)
    except Exception as exc:
        raise VolumeFormatError(f"{path}: not a readable NIfTI file ({_first_line(exc)})") from None
    _check_size(path, shape, 8, "NIfTI volume")
    try:
        data = np.asanyarray(img.dataobj)
    except Exception as exc:
        raise VolumeFormatError(f"{path}: the NIfTI data cannot be read ({_first_line(exc)})") from None
    while data.ndim > 3 and data.shape[-1] == 1:
        data = data[..., 0]
    if data.ndim != 3 or min(data.shape) < 1:
        raise VolumeFormatError(f"{path}: a 3D volume is needed, the file holds shape {data.shape}")
    _require_finite(data, path, ", or a scl_slope/scl_inter scaling that overflows")
    units = img.header.get_xyzt_units()[0] if hasattr(img.header, "get_xyzt_units") else "mm"
    scale = {"meter": 1000.0, "micron": 1e-3}.get(units, 1.0)
    affine = RAS_FROM_LPS @ np.asarray(img.affine, dtype=np.float64)
    affine[:3, :] *= scale
    _volume_affine(affine, path, "the NIfTI sform/qform")
    return Volume(
        array=np.asarray(data),
        affine=affine,
        meta={"source_format": "nifti", "nifti_spatial_units": units},
    )


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return (text[0] if text else type(exc).__name__)[:200]


def _volume_affine(affine: np.ndarray, path: Path, what: str) -> np.ndarray:
    """``affine`` if it is finite and invertible (what :class:`Volume` requires)."""
    if not np.all(np.isfinite(affine)) or abs(np.linalg.det(affine[:3, :3])) < 1e-12:
        raise VolumeFormatError(
            f"{path}: {what} does not place the voxels in space (not finite, or zero spacing / "
            "parallel axes); the file's geometry is corrupt"
        )
    return affine


def write_nifti(
    volume_or_mask: Volume | Shaped[npt.ArrayLike, "n0 n1 n2"],
    path: str | os.PathLike,
    *,
    affine: Float[npt.ArrayLike, "4 4"] | None = None,
    dtype: npt.DTypeLike | None = None,
) -> Path:

    """Write a volume or a mask as NIfTI (``.nii`` or ``.nii.gz``) atomically.

    The sform and qform (code 1, scanner) hold ``diag(-1, -1, 1, 1) @ affine_lps``, the RAS
    affine NIfTI expects, so the file lies over the DICOM scan in 3D Slicer, ITK-SNAP or
    nibabel. The array is written in its axis order (axis 0 = NIfTI ``i``).

    Args:
        volume_or_mask: a :class:`Volume`, or an array with ``affine=`` (index -> LPS mm).
        path: output file name; must end in ``.nii`` or ``.nii.gz``.
        affine: the LPS affine when ``volume_or_mask`` is an array.
        dtype: stored dtype (default: bool -> uint8, float64 -> float32, else unchanged).
    """
    import nibabel as nib

    path = Path(path)
    if _suffix(path) not in (".nii", ".nii.gz"):
        raise InputError(f"{path}: a NIfTI file name must end in .nii or .nii.gz")
    if isinstance(volume_or_mask, Volume):
        array, lps = volume_or_mask.array, volume_or_mask.affine
    else:
        if affine is None:
            raise InputError("write_nifti needs affine= (index -> LPS mm) when given a bare array")
        array, lps = np.asarray(volume_or_mask), np.asarray(affine, dtype=np.float64)
        Volume(array=array, affine=lps)  # validates shape and affine
    array = np.asarray(array)
    if dtype is None:
        dtype = np.uint8 if array.dtype == bool else (np.float32 if array.dtype == np.float64 else array.dtype)
    ras = RAS_FROM_LPS @ lps
    img = nib.Nifti1Image(array.astype(dtype, copy=False), ras)
    img.header.set_sform(ras, code=1)
    img.header.set_qform(ras, code=1)
    img.header.set_xyzt_units("mm")
    with atomic_path(path) as tmp:
        nib.save(img, str(tmp))
    return path


# ============================================================================================
# MetaImage
# ============================================================================================
_MET_TYPES = {
    "MET_UCHAR": np.uint8,
    "MET_CHAR": np.int8,
    "MET_USHORT": np.uint16,
    "MET_SHORT": np.int16,
    "MET_UINT": np.uint32,
    "MET_INT": np.int32,
    "MET_ULONG": np.uint32,
    "MET_LONG": np.int32,
    "MET_ULONG_LONG": np.uint64,
    "MET_LONG_LONG": np.int64,
    "MET_FLOAT": np.float32,
    "MET_DOUBLE": np.float64,
}


def _parse_metaheader(raw: bytes, path: Path) -> tuple[dict[str, str], int]:
    """Header fields and the byte offset where LOCAL data start (after ElementDataFile)."""
    fields: dict[str, str] = {}
    pos = 0
    while True:
        end = raw.find(b"\n", pos)
        if end < 0:
            raise VolumeFormatError(f"{path}: MetaImage header has no ElementDataFile line")
        line = raw[pos:end].decode("latin-1").strip()
        pos = end + 1
        if not line:
            continue
        key, sep, value = line.partition("=")
        if not sep:
            raise VolumeFormatError(f"{path}: malformed MetaImage header line {line!r}")
        key = key.strip()
        fields[key] = value.strip()
        if key == "ElementDataFile":
            return fields, pos
        if pos > 1 << 20:
            raise VolumeFormatError(f"{path}: no MetaImage header found in the first MiB")


def _numbers(fields, key, n, path, default=None) -> np.ndarray:
    if key not in fields:
        if default is None:
            raise VolumeFormatError(f"{path}: MetaImage header lacks {key}")
        return np.asarray(default, dtype=np.float64)
    try:
        vals = np.array([float(t) for t in fields[key].split()], dtype=np.float64)
    except ValueError:
        raise VolumeFormatError(f"{path}: MetaImage {key} = {fields[key]!r} is not numeric") from None
    if vals.shape != (n,) or not np.all(np.isfinite(vals)):
        raise VolumeFormatError(f"{path}: MetaImage {key} needs {n} finite numbers, got {fields[key]!r}")
    return vals


def _integer(fields, key: str, default: int, path: Path, minimum: int) -> int:
    """An integer MetaImage field (``default`` when absent), at least ``minimum``."""
    text = fields.get(key, str(default))
    try:
        value = int(text)
    except ValueError:
        value = minimum - 1
    if value < minimum:
        raise VolumeFormatError(f"{path}: MetaImage {key} = {text!r} is not an integer >= {minimum}")
    return value


def _inflate(payload: bytes, n_bytes: int, path: Path) -> bytes:
    """zlib-decompress at most ``n_bytes`` (+1, to tell a longer stream): a small corrupt or
    hostile file cannot expand beyond the size its header declares."""
    try:
        return zlib.decompressobj().decompress(payload, n_bytes + 1)
    except zlib.error as exc:
        raise VolumeFormatError(f"{path}: the zlib-compressed data are corrupt or truncated ({exc})") from None


def _true(value: str | None) -> bool:
    return str(value).strip().lower() in {"true", "1", "yes"}


def _metaimage_grid(fields, path: Path) -> tuple[np.ndarray, np.ndarray]:
    """``(dims, affine)``: DimSize (i, j, k) and the LPS affine of the array ``(k, j, i)``
    from a MetaImage header (the affine not yet checked)."""
    ndims = _integer(fields, "NDims", 0, path, 0)
    if ndims != 3:
        raise VolumeFormatError(f"{path}: a 3D MetaImage is needed, NDims = {ndims}")
    dims = _numbers(fields, "DimSize", 3, path)
    if np.any(dims < 1) or np.any(dims != np.round(dims)) or np.any(dims > 1 << 24):
        raise VolumeFormatError(f"{path}: MetaImage DimSize = {fields['DimSize']!r} is not three positive integers")
    dims = dims.astype(int)
    spacing = _numbers(fields, "ElementSpacing", 3, path, default=None) if "ElementSpacing" in fields else _numbers(
        fields, "ElementSize", 3, path, default=[1.0, 1.0, 1.0]
    )
    origin_key = next((k for k in ("Offset", "Position", "Origin") if k in fields), None)
    origin = _numbers(fields, origin_key, 3, path) if origin_key else np.zeros(3)
    matrix_key = next((k for k in ("TransformMatrix", "Rotation", "Orientation") if k in fields), None)
    matrix = _numbers(fields, matrix_key, 9, path).reshape(3, 3) if matrix_key else np.eye(3)
    # Direction of image axis a = row a of the row-major TransformMatrix (ITK MetaImageIO).
    directions = matrix  # directions[a] = unit vector of axis a (i, j, k)
    affine = np.eye(4)
    for col, axis in enumerate((2, 1, 0)):  # array axes (k, j, i)
        affine[:3, col] = directions[axis] * spacing[axis]
    affine[:3, 3] = origin
    return dims, affine


def _metaimage_dtype(fields, path: Path) -> tuple[np.dtype, bool]:
    """``(dtype, msb)``: the stored element type (with its byte order) of a scalar binary
    MetaImage, and whether it is big-endian."""
    channels = _integer(fields, "ElementNumberOfChannels", 1, path, 1)
    if channels != 1:
        raise VolumeFormatError(f"{path}: {channels}-channel MetaImage; aortaiga reads scalar images")
    etype = fields.get("ElementType", "")
    if etype not in _MET_TYPES:
        raise VolumeFormatError(f"{path}: unsupported MetaImage ElementType {etype!r}")
    msb = _true(fields.get("BinaryDataByteOrderMSB", fields.get("ElementByteOrderMSB", "False")))
    dtype = np.dtype(_MET_TYPES[etype]).newbyteorder(">" if msb else "<")
    if "BinaryData" in fields and not _true(fields["BinaryData"]):
        raise VolumeFormatError(f"{path}: ASCII MetaImage data (BinaryData = False) are not supported")
    return dtype, msb


def _metaimage_payload(fields, raw: bytes, data_start: int, path: Path, n_bytes: int) -> bytes:
    """The ``n_bytes`` or more of voxel data: LOCAL (after the header) or in the data file,
    past ``HeaderSize``, inflated where compressed."""
    data_file = fields["ElementDataFile"]
    if data_file.upper() == "LOCAL":
        payload = raw[data_start:]
    elif data_file.upper().startswith("LIST") or "%" in data_file:
        raise VolumeFormatError(f"{path}: multi-file MetaImage data ({data_file!r}) are not supported")
    else:
        target = path.parent / data_file
        try:
            payload = target.read_bytes()
        except OSError as exc:
            raise VolumeFormatError(f"{path}: data file {target} cannot be read ({exc})") from None
    header_size = _integer(fields, "HeaderSize", 0, path, -1)
    compressed = _true(fields.get("CompressedData", "False"))
    if compressed:
        payload = _inflate(payload[max(header_size, 0):], n_bytes, path)
    elif header_size == -1:
        payload = payload[len(payload) - n_bytes :]
    else:
        payload = payload[header_size:]
    if len(payload) < n_bytes:
        raise VolumeFormatError(
            f"{path}: the data hold {len(payload)} bytes, DimSize x ElementType needs {n_bytes}; the "
            "file is truncated"
        )
    return payload


def read_metaimage(path: str | os.PathLike) -> Volume:
    """A MetaImage file (``.mha`` with LOCAL data, or ``.mhd`` with a separate data file; raw or
    zlib-compressed) -> :class:`Volume` with array ``(k, j, i)`` in memory order and the LPS
    affine (see module docstring).

    Supports 3D scalar images (``ElementNumberOfChannels`` 1), ``HeaderSize`` (including -1:
    data at the end of the file), ``BinaryDataByteOrderMSB``/``ElementByteOrderMSB``.
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise VolumeFormatError(f"{path}: cannot read ({exc})") from None
    fields, data_start = _parse_metaheader(raw, path)
    if fields.get("ObjectType", "Image").lower() != "image":
        raise VolumeFormatError(f"{path}: MetaImage ObjectType {fields.get('ObjectType')!r} is not an image")
    dims, affine = _metaimage_grid(fields, path)
    dtype, msb = _metaimage_dtype(fields, path)
    n_bytes = int(np.prod(dims, dtype=object)) * dtype.itemsize
    _check_size(path, dims, dtype.itemsize, "MetaImage")
    payload = _metaimage_payload(fields, raw, data_start, path, n_bytes)
    # x (i) varies fastest in the file: C order (k, j, i).
    array = np.frombuffer(payload[:n_bytes], dtype=dtype).reshape(dims[2], dims[1], dims[0])
    if msb:
        array = array.astype(dtype.newbyteorder("="))
    _require_finite(array, path, "")
    return Volume(
        array=array,
        affine=_volume_affine(affine, path, "the MetaImage ElementSpacing/TransformMatrix"),
        modality=fields.get("Modality", "").replace("MET_MOD_", "") if fields.get("Modality") not in (None, "MET_MOD_UNKNOWN") else "",
        meta={
            "source_format": "metaimage",
            "metaimage_anatomical_orientation": fields.get("AnatomicalOrientation", ""),
            "metaimage_dimsize_xyz": tuple(int(d) for d in dims),
        },
    )


# ============================================================================================
# NRRD
# ============================================================================================
_SPACE_TO_LPS = {
    "left-posterior-superior": np.array([1.0, 1.0, 1.0]),
    "lps": np.array([1.0, 1.0, 1.0]),
    "right-anterior-superior": np.array([-1.0, -1.0, 1.0]),
    "ras": np.array([-1.0, -1.0, 1.0]),
    "left-anterior-superior": np.array([1.0, -1.0, 1.0]),
    "las": np.array([1.0, -1.0, 1.0]),
    "scanner-xyz": np.array([1.0, 1.0, 1.0]),
}


def read_nrrd(path: str | os.PathLike) -> Volume:
    """An NRRD file (``.nrrd``/``.nhdr``) -> :class:`Volume`, array ``(k, j, i)``, LPS affine.

    Without ``space``/``space directions`` (a bare grid) the axes are taken as LPS with the
    ``spacings`` field, with a warning, since the file does not say where the patient is.
    """
    import nrrd

    path = Path(path)
    try:
        header = nrrd.read_header(str(path))
        sizes = [int(n) for n in np.atleast_1d(header.get("sizes", []))]
    except Exception as exc:
        raise VolumeFormatError(f"{path}: not a readable NRRD file ({_first_line(exc)})") from None
    if len(sizes) != 3 or min(sizes) < 1:
        raise VolumeFormatError(f"{path}: a 3D scalar NRRD is needed, the header gives sizes {sizes}")
    _check_size(path, sizes, 8, "NRRD volume")  # 8 bytes: the widest scalar type
    try:
        data, header = nrrd.read(str(path), index_order="C")
    except Exception as exc:
        raise VolumeFormatError(f"{path}: not a readable NRRD file ({_first_line(exc)})") from None
    if data.ndim != 3:
        raise VolumeFormatError(f"{path}: a 3D scalar NRRD is needed, the file holds shape {data.shape}")
    space = str(header.get("space", "")).lower()
    dirs = header.get("space directions")
    if dirs is not None and space:
        if space not in _SPACE_TO_LPS:
            raise VolumeFormatError(f"{path}: NRRD space {space!r} is not supported (use LPS or RAS)")
        flip = _SPACE_TO_LPS[space]
        dirs = _nrrd_numbers(dirs, (3, 3), "space directions (three 3-vectors)", path)
        origin = _nrrd_numbers(header.get("space origin", np.zeros(3)), (3,), "space origin", path) * flip
        axis_vectors = dirs * flip  # row a = vector of file axis a (fastest first)
        meta = {"source_format": "nrrd", "nrrd_space": space}
    else:
        spacings = _nrrd_numbers(header.get("spacings", [1.0, 1.0, 1.0]), (3,), "spacings", path)
        warnings.warn(f"{path.name}: NRRD without space/space directions; assuming LPS axes", UserWarning,
                      stacklevel=2)
        axis_vectors = np.diag(spacings)
        origin = np.zeros(3)
        meta = {"source_format": "nrrd", "nrrd_space": "", "orientation_assumed": True}
    affine = np.eye(4)
    for col, axis in enumerate((2, 1, 0)):  # C order: array axis 0 = slowest file axis
        affine[:3, col] = axis_vectors[axis]
    affine[:3, 3] = origin
    array = _require_finite(np.asarray(data), path, "")
    return Volume(array=array, affine=_volume_affine(affine, path, "the NRRD space directions"), meta=meta)


def _nrrd_numbers(value, shape: tuple, what: str, path: Path) -> np.ndarray:
    """A header field as finite float64 numbers of ``shape``."""
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        array = np.zeros(0)
    if array.shape != shape or not np.all(np.isfinite(array)):
        raise VolumeFormatError(f"{path}: NRRD {what} must be {int(np.prod(shape))} finite numbers")
    return array
