"""DICOM series reading and writing on real files written with pydicom, and on the shared
JPEG 2000 CT series (TotalSegmentator test data)."""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np
import pydicom
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydicom.dataset import Dataset, FileMetaDataset
from pydicom.uid import ExplicitVRLittleEndian, JPEG2000Lossless, JPEGLossless, generate_uid
from scipy.spatial.transform import Rotation

from aortaiga.errors import DicomError, InputError, MissingDecoderError, NoDicomFilesError, SeriesGeometryError
from aortaiga.imaging import (
    Volume,
    describe_series,
    list_series,
    load_series,
    load_volume,
    to_axial,
    write_dicom_series,
)
from aortaiga.imaging.dicom_write import ORIENTATIONS, DicomWriteOptions

PHI = "PHITEST^Secret^Name"


def _dicom_affine(rotation: np.ndarray, spacing, origin) -> np.ndarray:
    """A right-handed (slice, row, column) grid: slice step along row x column cosines."""
    row_cos, col_cos = rotation[:, 0], rotation[:, 1]
    normal = np.cross(row_cos, col_cos)
    a = np.eye(4)
    a[:3, 0] = normal * spacing[0]
    a[:3, 1] = col_cos * spacing[1]
    a[:3, 2] = row_cos * spacing[2]
    a[:3, 3] = origin
    return a


def _volume(shape=(6, 20, 24), spacing=(2.5, 0.7, 0.9), rotation=None, origin=(-100.123456789, 20.5, -300.25), seed=0):
    rng = np.random.default_rng(seed)
    arr = rng.integers(0, 4000, size=shape).astype(np.float32)
    rot = np.eye(3) if rotation is None else rotation
    return Volume(arr, _dicom_affine(rot, spacing, origin))


OBLIQUE = Rotation.from_euler("xyz", [20.0, -35.0, 50.0], degrees=True).as_matrix()


# --- round trip ------------------------------------------------------------------------------
@pytest.mark.parametrize("orientation", ["axial", "coronal", "sagittal"])
def test_round_trip_standard_orientations(tmp_path, orientation):
    """An LPS-aligned volume written axial/coronal/sagittal reads back to the same voxels at
    the same LPS positions (compared as axial stacks: exact values, affine to 1e-6 mm)."""
    arr = np.random.default_rng(1).integers(0, 3000, size=(9, 14, 11)).astype(np.float32)
    aff = np.diag([1.7, 0.8, 2.3, 1.0])
    aff[:3, 3] = [-50.25, 33.125, 12.0]
    vol = Volume(arr, aff)
    paths = write_dicom_series(vol, tmp_path, modality="MR", orientation=orientation,
                               options=DicomWriteOptions(seed=3))
    ds = pydicom.dcmread(paths[0])
    row_cos, col_cos = ORIENTATIONS[orientation]
    np.testing.assert_allclose([float(v) for v in ds.ImageOrientationPatient], [*row_cos, *col_cos], atol=0)
    back = load_series(tmp_path)
    assert back.meta["orientation"] == orientation
    a, b = to_axial(vol), to_axial(back)
    assert a.meta["axial_reformat"] == b.meta["axial_reformat"] == "permutation"
    np.testing.assert_array_equal(a.array, b.array)
    np.testing.assert_allclose(a.affine, b.affine, atol=1e-6, rtol=0)


@pytest.mark.parametrize("transfer_syntax", ["explicit little endian", "implicit little endian", "rle", "jpeg2000 lossless"])
def test_round_trip_oblique_anisotropic_identical(tmp_path, transfer_syntax):
    vol = _volume(shape=(5, 40, 36), rotation=OBLIQUE)
    paths = write_dicom_series(vol, tmp_path, options=DicomWriteOptions(transfer_syntax=transfer_syntax, seed=2))
    assert len(paths) == 5
    back = load_series(tmp_path)
    np.testing.assert_array_equal(back.array, vol.array)
    np.testing.assert_allclose(back.affine, vol.affine, atol=1e-6, rtol=0)
    assert back.meta["orientation"] == "oblique"
    assert back.meta["transfer_syntax_uid"] == pydicom.dcmread(paths[0]).file_meta.TransferSyntaxUID


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    angles=st.lists(st.floats(-180, 180), min_size=3, max_size=3),
    spacing=st.lists(st.floats(0.3, 5.0), min_size=3, max_size=3),
    origin=st.lists(st.floats(-500, 500), min_size=3, max_size=3),
    tilt=st.floats(-0.4, 0.4),
)
def test_round_trip_property_any_orientation_and_tilt(tmp_path_factory, angles, spacing, origin, tilt):
    """Random orientation, spacing, origin and a gantry-tilt shear of the slice step."""
    rot = Rotation.from_euler("xyz", angles, degrees=True).as_matrix()
    vol = _volume(shape=(4, 7, 6), spacing=spacing, rotation=rot, origin=origin, seed=5)
    aff = vol.affine.copy()
    aff[:3, 0] += tilt * aff[:3, 1]  # slice step no longer along the normal
    vol = Volume(vol.array, aff)
    folder = tmp_path_factory.mktemp("prop")
    write_dicom_series(vol, folder, modality="CT", options=DicomWriteOptions(seed=7))
    back = load_series(folder)
    np.testing.assert_array_equal(back.array, vol.array)
    np.testing.assert_allclose(back.affine, vol.affine, atol=1e-6, rtol=0)


def test_shuffled_names_and_instance_numbers_do_not_decide_the_order(tmp_path):
    vol = _volume(shape=(8, 6, 5))
    paths = write_dicom_series(vol, tmp_path, options=DicomWriteOptions(seed=11, shuffle_names=True))
    numbers = [int(pydicom.dcmread(p).InstanceNumber) for p in paths]  # paths are in slice order
    assert numbers != sorted(numbers)
    names = [p.name for p in paths]
    assert names != sorted(names)
    back = load_series(tmp_path)
    np.testing.assert_array_equal(back.array, vol.array)


def test_float_data_are_rescaled_within_half_a_step(tmp_path):
    rng = np.random.default_rng(4)
    arr = rng.normal(100.0, 30.0, size=(4, 9, 8))
    vol = Volume(arr, _dicom_affine(np.eye(3), (1.5, 0.5, 0.5), (0, 0, 0)))
    paths = write_dicom_series(vol, tmp_path, modality="CT")
    ds = pydicom.dcmread(paths[0])
    slope = float(ds.RescaleSlope)
    assert slope != 1.0 and ds.RescaleType == "HU"
    back = load_series(tmp_path, dtype=np.float64)
    assert np.max(np.abs(back.array - arr)) <= 0.5 * slope * (1 + 1e-9)


def test_left_handed_volume_is_written_in_normal_order(tmp_path):
    vol = _volume(shape=(5, 6, 7))
    flipped = Volume(vol.array[::-1].copy(), vol.affine @ np.array([[-1, 0, 0, 4], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]]))
    write_dicom_series(flipped, tmp_path)
    back = load_series(tmp_path)
    np.testing.assert_array_equal(back.array, vol.array)
    np.testing.assert_allclose(back.affine, vol.affine, atol=1e-6)


# --- enhanced multi-frame, RGB ---------------------------------------------------------------
def _write_enhanced(path: Path, vol: Volume, stored: np.ndarray, slopes, order):
    """An Enhanced MR Image file whose frames are stored in the permuted ``order``; the per-frame
    Pixel Value Transformation overrides the shared one where ``slopes[k]`` is not None."""
    a = vol.affine
    row_cos = a[:3, 2] / np.linalg.norm(a[:3, 2])
    col_cos = a[:3, 1] / np.linalg.norm(a[:3, 1])
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = "1.2.840.10008.5.1.4.1.1.4.1"
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = Dataset()
    ds.file_meta = meta
    ds.SOPClassUID = meta.MediaStorageSOPClassUID
    ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
    ds.SeriesInstanceUID = generate_uid()
    ds.Modality = "MR"
    ds.Manufacturer = "TestVendor"
    ds.SeriesDescription = "enhanced"
    ds.PatientName = PHI
    ds.NumberOfFrames = vol.shape[0]
    ds.Rows, ds.Columns = vol.shape[1], vol.shape[2]
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = "MONOCHROME2"
    ds.BitsAllocated = ds.BitsStored = 16
    ds.HighBit = 15
    ds.PixelRepresentation = 0
    shared = Dataset()
    pm = Dataset()
    pm.PixelSpacing = [f"{np.linalg.norm(a[:3, 1]):.12g}", f"{np.linalg.norm(a[:3, 2]):.12g}"]
    pm.SliceThickness = "9"
    shared.PixelMeasuresSequence = [pm]
    po = Dataset()
    po.ImageOrientationPatient = [f"{v:.14f}"[:16] for v in (*row_cos, *col_cos)]
    shared.PlaneOrientationSequence = [po]
    pvt = Dataset()
    pvt.RescaleSlope, pvt.RescaleIntercept, pvt.RescaleType = "2", "-100", "US"
    shared.PixelValueTransformationSequence = [pvt]
    ds.SharedFunctionalGroupsSequence = [shared]
    per = []
    for k in order:
        fg = Dataset()
        pp = Dataset()
        pp.ImagePositionPatient = [f"{v:.10f}"[:16] for v in a[:3, 3] + k * a[:3, 0]]
        fg.PlanePositionSequence = [pp]
        if slopes[k] is not None:
            t = Dataset()
            t.RescaleSlope, t.RescaleIntercept, t.RescaleType = str(slopes[k]), "0", "US"
            fg.PixelValueTransformationSequence = [t]
        per.append(fg)
    ds.PerFrameFunctionalGroupsSequence = per
    ds.PixelData = np.ascontiguousarray(stored[list(order)]).astype("<u2").tobytes()
    pydicom.dcmwrite(path, ds, enforce_file_format=True)


def test_enhanced_multiframe_oblique_with_per_frame_rescale(tmp_path):
    vol = _volume(shape=(5, 12, 10), spacing=(3.0, 0.6, 0.75), rotation=OBLIQUE, origin=(10.0, -20.0, 30.0))
    stored = vol.array.astype(np.uint16)
    slopes = [None, 3, None, 0.5, None]
    order = [3, 0, 4, 1, 2]  # frames not stored in position order
    _write_enhanced(tmp_path / "enhanced.dcm", vol, stored, slopes, order)
    back = load_series(tmp_path / "enhanced.dcm", dtype=np.float64)
    expected = np.stack([stored[k] * (slopes[k] if slopes[k] is not None else 2.0) + (0 if slopes[k] is not None else -100) for k in range(5)])
    np.testing.assert_array_equal(back.array, expected)
    np.testing.assert_allclose(back.affine, vol.affine, atol=1e-6)
    assert back.meta["multiframe"] and back.manufacturer == ""  # free text: read only when asked
    assert load_series(tmp_path / "enhanced.dcm", keep_descriptions=True).manufacturer == "TestVendor"
    (info,) = list_series(tmp_path)
    assert info.multiframe and info.n_files == 1 and info.n_slices == 5 and info.orientation == "oblique"
    assert PHI.split("^")[0] not in describe_series(tmp_path) + repr(back.meta) + repr(info)


def test_rgb_is_converted_by_luminosity(tmp_path):
    rng = np.random.default_rng(8)
    rgb = rng.integers(0, 256, size=(3, 6, 7, 3)).astype(np.uint8)
    uid = generate_uid()
    for k in range(3):
        meta = FileMetaDataset()
        meta.MediaStorageSOPClassUID = "1.2.840.10008.5.1.4.1.1.7"  # Secondary Capture
        meta.MediaStorageSOPInstanceUID = generate_uid()
        meta.TransferSyntaxUID = ExplicitVRLittleEndian
        ds = Dataset()
        ds.file_meta = meta
        ds.SOPClassUID, ds.SOPInstanceUID = meta.MediaStorageSOPClassUID, meta.MediaStorageSOPInstanceUID
        ds.SeriesInstanceUID, ds.Modality = uid, "OT"
        ds.ImagePositionPatient = [0, 0, 2 * k]
        ds.ImageOrientationPatient = [1, 0, 0, 0, 1, 0]
        ds.PixelSpacing = [1, 1]
        ds.Rows, ds.Columns = 6, 7
        ds.SamplesPerPixel, ds.PhotometricInterpretation, ds.PlanarConfiguration = 3, "RGB", 0
        ds.BitsAllocated = ds.BitsStored = 8
        ds.HighBit, ds.PixelRepresentation = 7, 0
        ds.PixelData = rgb[k].tobytes()
        pydicom.dcmwrite(tmp_path / f"sc{k}.dcm", ds, enforce_file_format=True)
    back = load_series(tmp_path, dtype=np.float64)
    gray = 0.3 * rgb[..., 0] + 0.6 * rgb[..., 1] + 0.1 * rgb[..., 2]
    np.testing.assert_allclose(back.array, gray, rtol=0, atol=1e-9)
    assert back.meta["rgb_to_gray"] == "0.3R+0.6G+0.1B"


# --- the shared JPEG 2000 CT -----------------------------------------------------------------
def test_shared_jpeg2000_ct_series(shared_data):
    folder = shared_data / "totalseg-ct-dicom" / "dicom"
    vol = load_series(folder)
    assert vol.shape == (20, 512, 512)
    assert vol.modality == "CT" and vol.manufacturer == ""  # free text: read only when asked
    assert load_series(folder, keep_descriptions=True).manufacturer == "SIEMENS"
    assert vol.meta["transfer_syntax_uid"] == "1.2.840.10008.1.2.4.90"
    np.testing.assert_allclose(vol.spacing, [2.0, 0.9765625, 0.9765625], rtol=0, atol=1e-9)
    assert vol.meta["header_slice_thickness"] == 3.0  # differs from the real spacing
    # slices increase along the normal (+z here), whatever the file order
    assert vol.affine[2, 0] == pytest.approx(2.0) and vol.affine[2, 3] == pytest.approx(-804.5)
    # rescale applied: compare one slice against pydicom's own decoding + intercept
    files = sorted(folder.iterdir())
    ds = pydicom.dcmread(files[0])
    z = float(ds.ImagePositionPatient[2])
    k = int(round((z - vol.affine[2, 3]) / 2.0))
    np.testing.assert_array_equal(vol.array[k], ds.pixel_array.astype(np.float32) * float(ds.RescaleSlope) + float(ds.RescaleIntercept))
    assert vol.array.min() == -1024.0
    # same grid as TotalSegmentator's segmentation (NIfTI, RAS): identical axial affines
    seg = load_volume(shared_data / "totalseg-ct-dicom" / "example_seg_dicom.nii.gz")
    a_ct, a_seg = to_axial(vol), to_axial(seg)
    assert a_ct.shape == a_seg.shape == (20, 512, 512)
    np.testing.assert_allclose(a_ct.affine, a_seg.affine, atol=1e-6)
    # and the same voxels: the aorta label (52) is contrast-filled blood, bright in HU
    aorta = a_seg.array == 52
    assert aorta.sum() > 500
    assert np.median(a_ct.array[aorta]) > 120.0
    assert np.median(a_ct.array[a_seg.array == 0]) < -500.0


def test_shared_ct_missing_decoder_names_the_package(shared_data, monkeypatch):
    from pydicom.pixels import get_decoder

    decoder = get_decoder(JPEG2000Lossless)
    monkeypatch.setattr(decoder, "_available", {})
    with pytest.raises(MissingDecoderError, match="pylibjpeg-openjpeg") as info:
        load_series(shared_data / "totalseg-ct-dicom" / "dicom")
    assert "JPEG 2000" in str(info.value) and isinstance(info.value, ImportError)


def test_missing_decoder_on_a_written_jpeg2000_series(tmp_path, monkeypatch):
    from pydicom.pixels import get_decoder

    write_dicom_series(_volume(shape=(3, 40, 40)), tmp_path,
                       options=DicomWriteOptions(transfer_syntax="jpeg2000 lossless"))
    decoder = get_decoder(JPEG2000Lossless)
    monkeypatch.setattr(decoder, "_available", {})
    with pytest.raises(MissingDecoderError, match="pip install pylibjpeg pylibjpeg-openjpeg"):
        load_series(tmp_path)
    monkeypatch.undo()
    assert load_series(tmp_path).shape == (3, 40, 40)


def test_jpeg_lossless_without_decoder_names_libjpeg(tmp_path):
    from pydicom.encaps import encapsulate
    from pydicom.pixels import get_decoder

    if get_decoder(JPEGLossless).is_available:
        pytest.skip("a JPEG lossless decoder is installed here")
    paths = write_dicom_series(_volume(shape=(2, 8, 8)), tmp_path, options=DicomWriteOptions(shuffle_names=False))
    for p in paths:
        ds = pydicom.dcmread(p)
        ds.file_meta.TransferSyntaxUID = JPEGLossless
        ds.PixelData = encapsulate([b"\xff\xd8\xff\xd9"])
        ds["PixelData"].is_undefined_length = True
        ds["PixelData"].VR = "OB"
        ds.save_as(p, enforce_file_format=True)
    with pytest.raises(MissingDecoderError, match="pylibjpeg-libjpeg"):
        load_series(tmp_path)


# --- bad input -------------------------------------------------------------------------------
def test_empty_folder(tmp_path):
    with pytest.raises(NoDicomFilesError, match="empty"):
        load_series(tmp_path)
    with pytest.raises(NoDicomFilesError, match="does not exist"):
        load_series(tmp_path / "nope")


def test_no_dicom_files(tmp_path):
    (tmp_path / "notes.txt").write_text("not an image\n")
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "image.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 200)
    with pytest.warns(UserWarning, match="not DICOM"), pytest.raises(NoDicomFilesError, match="no DICOM image"):
        load_series(tmp_path)


def test_non_dicom_files_are_ignored_with_a_warning_and_folders_searched_recursively(tmp_path):
    vol = _volume(shape=(4, 6, 5))
    write_dicom_series(vol, tmp_path / "a" / "b")
    (tmp_path / "README.txt").write_text("hello")
    (tmp_path / "a" / "DICOMDIR.bak").write_bytes(b"\0" * 10)
    (tmp_path / "a" / ".DS_Store").write_bytes(b"\0" * 10)  # a hidden system file: skipped silently
    with pytest.warns(UserWarning, match="ignored 2 file"):
        back = load_series(tmp_path)
    np.testing.assert_array_equal(back.array, vol.array)
    assert back.meta["n_ignored_files"] == 3  # the hidden one too


def test_mixed_series_pick_largest_or_requested(tmp_path):
    big = _volume(shape=(6, 8, 8), seed=1)
    small = _volume(shape=(3, 8, 8), seed=2, rotation=OBLIQUE)
    write_dicom_series(big, tmp_path, options=DicomWriteOptions(series_description="big", series_number=1))
    write_dicom_series(small, tmp_path, options=DicomWriteOptions(series_description="small", series_number=2))
    infos = list_series(tmp_path, keep_descriptions=True)
    assert [i.description for i in infos] == ["big", "small"]
    assert [i.description for i in list_series(tmp_path)] == ["", ""]  # free text: only when asked
    assert infos[0].shape == (6, 8, 8) and infos[1].orientation == "oblique"
    with pytest.warns(UserWarning, match="holds 2 series"):
        chosen = load_series(tmp_path, keep_descriptions=True)
    assert chosen.series_description == "big" and "largest" in chosen.meta["series_choice"]
    assert chosen.meta["other_series"] == [infos[1].uid]
    other = load_series(tmp_path, series=infos[1].uid)
    np.testing.assert_array_equal(other.array, small.array)
    assert load_series(tmp_path, series=2, keep_descriptions=True).series_description == "small"
    assert load_series(tmp_path, series="[2]", keep_descriptions=True).series_description == "small"
    with pytest.raises(InputError, match="no single series"):
        load_series(tmp_path, series="1.2.3.4.5")
    text = describe_series(tmp_path)
    assert "2 series" in text and infos[1].uid in text and "<- read by default" in text


def test_mixed_sizes_in_one_series(tmp_path):
    paths = write_dicom_series(_volume(shape=(4, 8, 8)), tmp_path, options=DicomWriteOptions(shuffle_names=False))
    ds = pydicom.dcmread(paths[2])
    ds.Rows, ds.Columns = 4, 4
    ds.PixelData = np.zeros((4, 4), np.uint16).tobytes()
    ds.save_as(paths[2], enforce_file_format=True)
    with pytest.raises(SeriesGeometryError, match="mixes image sizes"):
        load_series(tmp_path)
    assert "mixes image sizes" in list_series(tmp_path)[0].problem


@pytest.mark.parametrize("where", ["pixels", "header"])
def test_truncated_file_is_named(tmp_path, where):
    paths = write_dicom_series(_volume(shape=(4, 32, 32)), tmp_path, options=DicomWriteOptions(shuffle_names=False))
    data = paths[1].read_bytes()
    cut = len(data) - 700 if where == "pixels" else 400
    paths[1].write_bytes(data[:cut])
    with pytest.raises(DicomError, match=r"IM000002\.dcm.*truncated") as info:
        load_series(tmp_path)
    assert not isinstance(info.value, SeriesGeometryError)


def test_missing_slice(tmp_path):
    paths = write_dicom_series(_volume(shape=(7, 6, 6)), tmp_path, options=DicomWriteOptions(shuffle_names=False))
    os.remove(paths[3])
    with pytest.raises(SeriesGeometryError, match="1 slice\\(s\\) missing"):
        load_series(tmp_path)
    info = list_series(tmp_path)[0]
    assert not info.is_3d and info.spacing is None


def _uneven_series(folder: Path, z_positions, values):
    """An axial series (one SeriesInstanceUID) with slices at ``z_positions`` and constant
    images ``values``: written evenly, then the positions edited."""
    n = len(z_positions)
    vol = Volume(np.ones((n, 5, 4)), _dicom_affine(np.eye(3), (1.0, 0.5, 0.5), (0.0, 0.0, 0.0)))
    paths = write_dicom_series(vol, folder, options=DicomWriteOptions(shuffle_names=False, rescale=(1.0, 0.0)))
    for p, z, val in zip(paths, z_positions, values):
        ds = pydicom.dcmread(p)
        ds.ImagePositionPatient = [0, 0, z]
        ds.PixelData = np.full((5, 4), val, np.uint16).tobytes()
        ds.save_as(p, enforce_file_format=True)


def test_uneven_spacing_raises_or_resamples(tmp_path):
    z = [0.0, 2.0, 4.0, 7.0, 9.0]
    values = [10.0 * t for t in z]  # linear in z: resampling must reproduce it exactly
    _uneven_series(tmp_path, z, values)
    with pytest.raises(SeriesGeometryError, match="unevenly spaced"):
        load_series(tmp_path)
    vol = load_series(tmp_path, resample_uneven=True, dtype=np.float64)
    assert vol.meta["resampled_uneven"]
    n = vol.shape[0]
    zs = vol.index_to_lps(np.stack([np.arange(n), np.zeros(n), np.zeros(n)], axis=1))[:, 2]
    assert zs[0] == pytest.approx(0.0) and zs[-1] == pytest.approx(9.0)
    np.testing.assert_allclose(np.diff(zs), np.diff(zs)[0])
    np.testing.assert_allclose(vol.array[:, 2, 2], 10.0 * zs, atol=1e-9)


def test_duplicate_positions_and_single_image(tmp_path):
    _uneven_series(tmp_path, [0.0], [1.0])
    with pytest.raises(SeriesGeometryError, match="single image"):
        load_series(tmp_path)
    paths = write_dicom_series(_volume(shape=(3, 6, 6)), tmp_path / "dup",
                               options=DicomWriteOptions(shuffle_names=False))
    ds = pydicom.dcmread(paths[2])
    ds.ImagePositionPatient = pydicom.dcmread(paths[1]).ImagePositionPatient
    ds.save_as(paths[2], enforce_file_format=True)
    with pytest.raises(SeriesGeometryError, match="same position"):
        load_series(tmp_path / "dup")


# --- privacy ---------------------------------------------------------------------------------
def test_patient_identifiers_never_leak(tmp_path):
    vol = _volume(shape=(3, 6, 6))
    paths = write_dicom_series(vol, tmp_path, options=DicomWriteOptions(patient_name=PHI))
    for p in paths:  # make the files carry identifiers like a real export
        ds = pydicom.dcmread(p)
        assert str(ds.PatientName) == PHI
        ds.PatientID = "PHITEST-ID-4711"
        ds.PatientBirthDate = "19010101"
        ds.save_as(p, enforce_file_format=True)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        back = load_series(tmp_path)
        text = describe_series(tmp_path)
        infos = list_series(tmp_path)
    exposed = " ".join(
        [text, repr(back.meta), repr(infos), back.modality, back.manufacturer, back.series_description, back.series_uid]
        + [str(w.message) for w in caught]
    )
    assert "PHITEST" not in exposed and "19010101" not in exposed and "4711" not in exposed


def test_writer_rejects_bad_input(tmp_path):
    vol = _volume(shape=(3, 6, 6))
    with pytest.raises(InputError, match="modality"):
        write_dicom_series(vol, tmp_path, modality="US")
    with pytest.raises(InputError, match="oblique"):
        write_dicom_series(_volume(shape=(3, 6, 6), rotation=OBLIQUE), tmp_path, orientation="axial")
    with pytest.raises(InputError, match="NaN"):
        write_dicom_series(vol.with_array(np.full(vol.shape, np.nan)), tmp_path)
    with pytest.raises(InputError, match="32 x 32"):
        write_dicom_series(vol, tmp_path, options=DicomWriteOptions(transfer_syntax="jpeg2000 lossless"))
    with pytest.raises(InputError, match="transfer_syntax"):
        DicomWriteOptions(transfer_syntax="jpeg-ls")
    with pytest.raises(InputError, match="DicomWriteOptions"):
        write_dicom_series(vol, tmp_path, options={"seed": 1})


@pytest.mark.parametrize("name", ["MR_small_RLE.dcm", "MR_small_jp2klossless.dcm"])
def test_third_party_compressed_files_decode_like_the_uncompressed_original(tmp_path, name):
    """pydicom's bundled vendor files (RLE, JPEG 2000 lossless) of the same MR image, made into
    two-slice series by a shifted copy, read back to the uncompressed original's values."""
    from pydicom.data import get_testdata_file

    def series(src, folder):
        folder.mkdir()
        ds = pydicom.dcmread(src)
        ds.save_as(folder / "a.dcm")
        normal = np.cross([float(v) for v in ds.ImageOrientationPatient[:3]], [float(v) for v in ds.ImageOrientationPatient[3:]])
        ds.ImagePositionPatient = [f"{float(p) + 1.5 * n:.6f}" for p, n in zip(ds.ImagePositionPatient, normal)]
        ds.SOPInstanceUID = generate_uid()
        ds.save_as(folder / "b.dcm")
        return load_series(folder)

    ref = series(get_testdata_file("MR_small.dcm"), tmp_path / "ref")
    vol = series(get_testdata_file(name), tmp_path / "cmp")
    assert vol.meta["transfer_syntax_uid"] != ref.meta["transfer_syntax_uid"]
    np.testing.assert_array_equal(vol.array, ref.array)
    np.testing.assert_allclose(vol.affine, ref.affine, atol=1e-9)
    assert vol.spacing[0] == pytest.approx(1.5, abs=1e-5)
