"""NIfTI / MetaImage / NRRD readers and the NIfTI writer: LPS affines checked against the
shared VMTK MRA (README facts, reference centerline and level set), nibabel and pynrrd."""

from __future__ import annotations

import base64
import struct
import xml.etree.ElementTree as ET
import zlib

import nibabel as nib
import nrrd
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from aortaiga.errors import InputError, VolumeFormatError
from aortaiga.imaging import Volume, load_volume, read_metaimage, to_axial, write_nifti
from aortaiga.imaging.formats import RAS_FROM_LPS


def _vtp_points(path) -> np.ndarray:
    """Points of a VTK XML PolyData file (binary, zlib-compressed, UInt32 headers)."""
    root = ET.parse(path).getroot()
    assert root.get("compressor") == "vtkZLibDataCompressor" and root.get("header_type") == "UInt32"
    arr = root.find(".//Points/DataArray")
    raw = base64.b64decode(arr.text.strip())
    nblocks = struct.unpack("<I", raw[:4])[0]
    header_len = 4 * (3 + nblocks)
    header = struct.unpack(f"<{3 + nblocks}I", raw[:header_len])
    # the header is base64-encoded on its own, then the compressed blocks
    head_b64 = 4 * ((header_len + 2) // 3)
    payload = base64.b64decode(arr.text.strip()[head_b64:])
    data, pos = b"", 0
    for size in header[3:]:
        data += zlib.decompress(payload[pos : pos + size])
        pos += size
    dtype = {"Float32": "<f4", "Float64": "<f8"}[arr.get("type")]
    return np.frombuffer(data, dtype=dtype).reshape(-1, 3)


# --- MetaImage: the shared VMTK MRA --------------------------------------------------------
def test_vmtk_mra_header_facts(shared_data):
    vol = load_volume(shared_data / "vmtk-aorta-mra" / "aorta.mha")
    assert vol.shape == (34, 393, 157)  # memory order (k, j, i) of DimSize 157 x 393 x 34
    assert vol.array.dtype == np.float32
    assert vol.array.min() == 0.0 and 2570.0 < vol.array.max() < 2571.0
    np.testing.assert_allclose(vol.spacing, [1.50009, 0.878906, 0.878906])
    expected = np.array(
        [[0, 0, -0.878906, -156.445], [0, -0.878906, 0, -24.6094], [1.50009, 0, 0, 0], [0, 0, 0, 1]]
    )
    np.testing.assert_array_equal(vol.affine, expected)
    assert vol.meta["metaimage_anatomical_orientation"] == "LPI"
    level = read_metaimage(shared_data / "vmtk-aorta-mra" / "aorta-final-levelset.mha")
    assert int((level.array < 0).sum()) == 11590
    np.testing.assert_array_equal(level.affine, vol.affine)


def test_vmtk_mra_reference_centerline_lies_on_the_lumen(shared_data):
    """The README's check, with our reader: RAS centerline points -> LPS -> our index land on
    bright lumen (median ~1891, far above the image's 99th percentile), in the raw and in the
    axial-reformatted volume; surface points all map inside the grid."""
    d = shared_data / "vmtk-aorta-mra"
    vol = load_volume(d / "aorta.mha")
    centerline = _vtp_points(d / "aorta-centerline.vtp") * np.array([-1.0, -1.0, 1.0])
    assert centerline.shape == (409, 3)
    for v in (vol, to_axial(vol)):
        idx = np.rint(v.lps_to_index(centerline)).astype(int)
        assert all(v.contains_index(i) for i in idx)
        median = float(np.median(v.array[tuple(idx.T)]))
        assert median > np.percentile(v.array, 99) and 1700 < median < 2100
    surface = _vtp_points(d / "aorta-surface.vtp") * np.array([-1.0, -1.0, 1.0])
    assert surface.shape == (6468, 3)
    assert all(vol.contains_index(i) for i in vol.lps_to_index(surface))
    level = read_metaimage(d / "aorta-final-levelset.mha")
    # trilinear level-set value at the surface points is near zero (the level-set range is +-3.5)
    from scipy.ndimage import map_coordinates

    values = map_coordinates(level.array.astype(np.float64), level.lps_to_index(surface).T, order=1)
    inside_region = np.abs(values) < 3.0
    assert np.median(np.abs(values[inside_region])) < 0.3


def _write_mhd(tmp_path, array_kji, spacing, offset, matrix, *, compressed, msb, local):
    nz, ny, nx = array_kji.shape
    dt = array_kji.dtype.newbyteorder(">" if msb else "<")
    data = array_kji.astype(dt).tobytes()
    if compressed:
        data = zlib.compress(data)
    header = [
        "ObjectType = Image",
        "NDims = 3",
        "BinaryData = True",
        f"BinaryDataByteOrderMSB = {msb}",
        f"CompressedData = {compressed}",
        "TransformMatrix = " + " ".join(repr(float(v)) for v in np.asarray(matrix).ravel()),
        "Offset = " + " ".join(repr(float(v)) for v in offset),
        "ElementSpacing = " + " ".join(repr(float(v)) for v in spacing),
        f"DimSize = {nx} {ny} {nz}",
        "ElementType = MET_SHORT",
    ]
    if local:
        path = tmp_path / "img.mha"
        path.write_bytes(("\n".join(header + ["ElementDataFile = LOCAL"]) + "\n").encode() + data)
    else:
        path = tmp_path / "img.mhd"
        (tmp_path / "img.raw").write_bytes(data)
        path.write_text("\n".join(header + ["ElementDataFile = img.raw"]) + "\n")
    return path


@pytest.mark.parametrize("compressed,msb,local", [(True, False, True), (False, True, False), (False, False, True)])
def test_metaimage_oblique_follows_itk_convention(tmp_path, compressed, msb, local):
    """ITK MetaImageIO: axis a direction = row a of the row-major TransformMatrix; physical
    point of (i, j, k) = Offset + sum_a spacing_a * index_a * direction_a (LPS)."""
    rng = np.random.default_rng(0)
    arr = rng.integers(-1000, 1000, size=(4, 5, 6)).astype(np.int16)  # (k, j, i)
    rot = Rotation.from_euler("zyx", [30, 10, -20], degrees=True).as_matrix()
    matrix = rot.T  # rows = axis directions
    spacing, offset = np.array([0.7, 0.8, 2.5]), np.array([10.0, -20.0, 5.0])
    path = _write_mhd(tmp_path, arr, spacing, offset, matrix, compressed=compressed, msb=msb, local=local)
    vol = load_volume(path)
    np.testing.assert_array_equal(vol.array, arr)
    for (i, j, k) in [(0, 0, 0), (5, 0, 0), (0, 4, 0), (0, 0, 3), (5, 4, 3)]:
        expected = offset + i * spacing[0] * matrix[0] + j * spacing[1] * matrix[1] + k * spacing[2] * matrix[2]
        np.testing.assert_allclose(vol.index_to_lps([k, j, i]), expected, atol=1e-12)


def test_metaimage_bad_files(tmp_path):
    arr = np.zeros((3, 4, 5), np.int16)
    path = _write_mhd(tmp_path, arr, [1, 1, 1], [0, 0, 0], np.eye(3), compressed=False, msb=False, local=True)
    path.write_bytes(path.read_bytes()[:-10])
    with pytest.raises(VolumeFormatError, match="truncated"):
        load_volume(path)
    (tmp_path / "h.mha").write_text("ObjectType = Image\nNDims = 2\nDimSize = 3 3\nElementType = MET_SHORT\nElementDataFile = LOCAL\n")
    with pytest.raises(VolumeFormatError, match="3D"):
        load_volume(tmp_path / "h.mha")
    (tmp_path / "x.xyz").write_text("?")
    with pytest.raises(VolumeFormatError, match="unknown volume format"):
        load_volume(tmp_path / "x.xyz")


# --- NIfTI -----------------------------------------------------------------------------------
def _oblique_volume(dtype=np.float32):
    rng = np.random.default_rng(3)
    rot = Rotation.from_euler("xyz", [15, -25, 40], degrees=True).as_matrix()
    aff = np.eye(4)
    aff[:3, :3] = rot @ np.diag([0.8, 1.1, 2.4])
    aff[:3, 3] = [-30.0, 45.5, 120.25]
    return Volume(rng.normal(size=(6, 7, 5)).astype(dtype), aff)


def test_write_nifti_has_the_ras_affine_and_reads_back(tmp_path):
    vol = _oblique_volume()
    out = write_nifti(vol, tmp_path / "scan.nii.gz")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scan.nii.gz"]  # atomic: no temp left
    img = nib.load(str(out))
    np.testing.assert_allclose(img.affine, RAS_FROM_LPS @ vol.affine, atol=1e-6)
    assert int(img.header["sform_code"]) == 1 and int(img.header["qform_code"]) == 1
    # nibabel's own world coordinates (RAS) of a voxel == ours (LPS) with x, y flipped
    ijk = np.array([4, 2, 3])
    ras = nib.affines.apply_affine(img.affine, ijk)
    np.testing.assert_allclose(ras * [-1, -1, 1], vol.index_to_lps(ijk), atol=1e-5)
    back = load_volume(out)
    np.testing.assert_array_equal(back.array, vol.array)
    np.testing.assert_allclose(back.affine, vol.affine, atol=1e-5)


def test_write_nifti_mask_over_scan(tmp_path):
    vol = _oblique_volume()
    mask = vol.array > 0.5
    write_nifti(vol.with_array(mask), tmp_path / "mask.nii")
    img = nib.load(str(tmp_path / "mask.nii"))
    assert img.get_data_dtype() == np.uint8
    np.testing.assert_array_equal(np.asanyarray(img.dataobj), mask.astype(np.uint8))
    write_nifti(mask, tmp_path / "mask2.nii.gz", affine=vol.affine)
    np.testing.assert_allclose(nib.load(str(tmp_path / "mask2.nii.gz")).affine, img.affine)
    with pytest.raises(InputError, match="affine"):
        write_nifti(mask, tmp_path / "m.nii")
    with pytest.raises(InputError, match=".nii"):
        write_nifti(vol, tmp_path / "m.mha")


# --- NRRD ------------------------------------------------------------------------------------
@pytest.mark.parametrize("space", ["right-anterior-superior", "left-posterior-superior"])
def test_nrrd_matches_nifti_positions(tmp_path, space):
    """The same voxels written as NRRD (pynrrd, in ``space``) and as NIfTI (nibabel) read back
    with the same LPS position for every voxel value."""
    vol = _oblique_volume()
    flip = np.array([-1.0, -1.0, 1.0]) if space.startswith("right") else np.ones(3)
    header = {
        "space": space,
        "space directions": (vol.affine[:3, :3] * flip[:, None]).T,  # row a = axis a vector
        "space origin": vol.affine[:3, 3] * flip,
    }
    nrrd.write(str(tmp_path / "v.nrrd"), vol.array, header, index_order="F")
    write_nifti(vol, tmp_path / "v.nii.gz")
    a, b = load_volume(tmp_path / "v.nrrd"), load_volume(tmp_path / "v.nii.gz")
    assert a.shape == tuple(reversed(b.shape))  # NRRD read in C order (k, j, i)
    for ijk in [(0, 0, 0), (5, 6, 4), (2, 3, 1)]:
        kji = tuple(reversed(ijk))
        assert a.array[kji] == b.array[ijk]
        np.testing.assert_allclose(a.index_to_lps(kji), b.index_to_lps(ijk), atol=1e-5)
    ax_a, ax_b = to_axial(a), to_axial(b)
    np.testing.assert_allclose(ax_a.affine, ax_b.affine, atol=1e-5)
    np.testing.assert_allclose(ax_a.array, ax_b.array, atol=1e-6)


def test_nrrd_without_space_warns(tmp_path):
    nrrd.write(str(tmp_path / "bare.nrrd"), np.zeros((3, 4, 5), np.float32), {"spacings": [1.0, 2.0, 3.0]})
    with pytest.warns(UserWarning, match="assuming LPS"):
        v = load_volume(tmp_path / "bare.nrrd")
    np.testing.assert_allclose(v.spacing, [3.0, 2.0, 1.0])
