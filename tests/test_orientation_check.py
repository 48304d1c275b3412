"""A header whose orientation contradicts the image (coronal slices labelled axial) is named
clearly and early: :mod:`aortaiga.imaging.orientation_check`, ``reconstruct``'s refusal
(``OrientationError``, exit 2, one line, nothing written) unless ``--trust-orientation``, and
``aortaiga info``'s finding.

Cases: the real abdominal MRA of ``../shared/data/vmtk-aorta-mra`` (a coronal acquisition whose
MetaImage header says axial: flagged); the synthetic phantom in every orientation with its
right affine (not flagged) and with a wrong one (the direction columns of a coronal or sagittal
acquisition replaced by axial ones: flagged); structureless noise (never flagged).
"""

from __future__ import annotations

import functools
import json

import numpy as np
import pytest

from aortaiga import cli
from aortaiga.errors import OrientationError, SeedError
from aortaiga.imaging import Volume, load_volume, make_phantom, write_nifti
from aortaiga.imaging.dicom_write import DicomWriteOptions, write_dicom_series
from aortaiga.imaging.orientation_check import check_orientation, header_claim
from aortaiga.imaging.phantom import phantom_orientation

MRA = "vmtk-aorta-mra/aorta.mha"
# The phantom's default field of view (240 x 256 x 256 mm) on coarse voxels: renders in ~1 s.
SMALL = dict(shape=(60, 80, 80), spacing=(4.0, 3.2, 3.2))


@functools.lru_cache(maxsize=None)
def _phantom(orientation: str, modality: str = "MR") -> Volume:
    return make_phantom(orientation=orientation, modality=modality, **SMALL)[0]


def _relabelled(volume: Volume, claim: str = "axial") -> Volume:
    """The same voxels with a header that claims ``claim`` slices: the direction columns of the
    affine replaced (a mislabelled export), spacing and origin kept."""
    affine = volume.affine.copy()
    affine[:3, :3] = phantom_orientation(claim) * volume.spacing
    return Volume(volume.array, affine, modality=volume.modality)


def _refusal(capsys, *args) -> tuple[int, list[str]]:
    capsys.readouterr()
    code = cli.main([str(a) for a in args])
    err = capsys.readouterr().err.strip().splitlines()
    return code, err


def _assert_one_line_refusal(code, err, *phrases) -> str:
    assert code == 2, err
    assert not any("Traceback" in line for line in err), err
    errors = [line for line in err if line.startswith("aortaiga reconstruct: error: ")]
    assert len(errors) == 1 and len(err) == 1, err
    for phrase in phrases:
        assert phrase in errors[0], (phrase, errors[0])
    return errors[0]


# --- the real, mislabelled MRA -------------------------------------------------------------------
def test_the_real_coronal_mra_labelled_axial_is_flagged(shared_data):
    volume = load_volume(shared_data / MRA)
    finding = check_orientation(volume)
    assert header_claim(volume) == "axial slices (k along +z)"
    assert not finding.consistent and finding.strong
    assert finding.si_axis == "y" and finding.si_volume_axis == 1  # j, 393 px = 345 mm
    assert finding.evidence["tube_share"][1] > 0.8 and finding.evidence["tube_share"][2] < 0.1
    assert "along j" in finding.explanation and "coronal or sagittal" in finding.explanation
    assert finding.evidence["seconds"] < 2.0
    json.dumps(finding.to_dict())  # report-ready


@pytest.mark.parametrize("seed", [[], ["--seed", "-222.36", "-288.28", "25.5"]], ids=["auto-seed", "seed"])
def test_reconstruct_refuses_the_real_mra_before_the_seed(shared_data, tmp_path, capsys, seed):
    out = tmp_path / "out"
    code, err = _refusal(capsys, "reconstruct", shared_data / MRA, "-o", out, "-q", *seed)
    line = _assert_one_line_refusal(code, err, "aorta.mha: ", "axial slices (k along +z)", "along j",
                                    "coronal or sagittal", "TransformMatrix", "--trust-orientation")
    assert "descending aorta" not in line
    assert not out.exists()


def test_info_reports_the_finding_for_a_volume_file(shared_data, capsys):
    capsys.readouterr()
    assert cli.main(["info", str(shared_data / MRA)]) == 0
    shown = capsys.readouterr().out
    assert "metaimage file aorta.mha: array 34 x 393 x 157 (k, j, i)" in shown
    assert "header: axial slices (k along +z)" in shown
    assert "CONTRADICTED" in shown and "--trust-orientation" in shown


@pytest.mark.slow
def test_trusted_the_real_mra_reconstructs_with_the_warning_in_the_report(shared_data, tmp_path, capsys):
    out = tmp_path / "out"
    capsys.readouterr()
    code = cli.main(["reconstruct", str(shared_data / MRA), "-o", str(out), "-q", "--trust-orientation",
                     "--seed", "-222.36", "-288.28", "25.5"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 0, err
    (warning,) = [line for line in err if ": warning: " in line]
    assert warning.startswith("aortaiga reconstruct: warning: aorta.mha: the header claims axial slices")
    report = json.loads((out / "report.json").read_text())
    assert "--trust-orientation" in report["input"]["orientation_warning"]
    assert "aorta.mha" not in report["input"]["orientation_warning"]  # a folder's name may identify
    assert report["input"]["orientation_check"]["strong"] is True
    assert "Orientation warning" in (out / "report.html").read_text()


# --- the phantom with its right affine: never flagged --------------------------------------------
@pytest.mark.parametrize("orientation", ["axial", "coronal", "sagittal", "oblique"])
def test_the_phantom_with_its_own_affine_is_not_flagged(orientation):
    finding = check_orientation(_phantom(orientation))
    assert finding.consistent and not finding.strong, finding.explanation
    assert finding.si_axis == "z" and finding.confidence > 0.4
    assert "agrees" in finding.explanation


@pytest.mark.slow
@pytest.mark.parametrize("orientation", ["axial", "coronal", "sagittal", "oblique"])
def test_the_ct_phantom_with_its_own_affine_is_not_flagged(orientation):
    finding = check_orientation(_phantom(orientation, "CT"))
    assert finding.consistent and finding.si_axis == "z", finding.explanation


# --- the phantom with a wrong affine: flagged ----------------------------------------------------
@pytest.mark.parametrize("acquired", ["coronal", "sagittal"])
def test_a_phantom_whose_header_claims_axial_is_flagged(acquired):
    volume = _relabelled(_phantom(acquired))
    assert header_claim(volume) == "axial slices (k along +z)"
    finding = check_orientation(volume)
    assert not finding.consistent and finding.strong, finding.explanation
    assert finding.si_volume_axis == 1  # the rows: where the phantom's superior-inferior axis is


def test_an_axial_phantom_whose_header_claims_coronal_is_flagged():
    finding = check_orientation(_relabelled(_phantom("axial"), "coronal"))
    assert not finding.consistent and finding.strong
    assert finding.si_volume_axis == 0 and "these look like axial slices" in finding.explanation


def test_reconstruct_refuses_a_mislabelled_series_and_writes_nothing(tmp_path, capsys):
    write_dicom_series(_relabelled(_phantom("coronal")), tmp_path / "dicom", modality="MR",
                       options=DicomWriteOptions(seed=1))
    out = tmp_path / "out"
    code, err = _refusal(capsys, "reconstruct", tmp_path / "dicom", "-o", out, "-q")
    _assert_one_line_refusal(code, err, "dicom (series ", "axial slices (k along +z)", "along j",
                             "ImageOrientationPatient", "--trust-orientation")
    assert not out.exists()
    # trusted, the automatic seed fails on the 'axial' slices, and says why
    code, err = _refusal(capsys, "reconstruct", tmp_path / "dicom", "-o", out, "-q", "--trust-orientation")
    assert code == 2 and not any("Traceback" in line for line in err), err
    warning, error = err
    assert warning.startswith("aortaiga reconstruct: warning: dicom (series ") and "as asked" in warning
    assert error.startswith("aortaiga reconstruct: error: could not find the descending aorta")
    assert "this image's long axis runs along j, not along the header's z" in error
    assert not out.exists()


def test_python_raises_the_typed_error(tmp_path):
    from aortaiga.pipeline import reconstruct

    for acquired in ("sagittal", "coronal"):
        path = write_nifti(_relabelled(_phantom(acquired)), tmp_path / f"{acquired}.nii.gz")
        with pytest.raises(OrientationError, match=rf"{acquired}\.nii\.gz: .*\(sform/qform\)"):
            reconstruct(path, tmp_path / "out", figures=False)
    assert issubclass(OrientationError, ValueError)
    with pytest.warns(UserWarning, match="as asked"), pytest.raises(SeedError, match="not along the header's z"):
        reconstruct(path, tmp_path / "out", figures=False, trust_orientation=True)
    assert not (tmp_path / "out").exists()


def test_info_on_a_mislabelled_nifti(tmp_path, capsys):
    path = write_nifti(_relabelled(_phantom("coronal")), tmp_path / "m.nii.gz")
    capsys.readouterr()
    assert cli.main(["info", str(path)]) == 0
    shown = capsys.readouterr().out
    assert "nifti file m.nii.gz" in shown and "CONTRADICTED" in shown


# --- no structure, too small: never flagged ------------------------------------------------------
@pytest.mark.parametrize("shape", [(20, 200, 200), (200, 20, 200), (200, 200, 20), (34, 393, 157), (4, 32, 32)])
def test_noise_is_never_flagged(shape):
    """Smoothing leaves little curvature across a thin slab, so its normal looks tube-like by
    itself: the shares are taken against the grid's own noise, and nothing is flagged."""
    for seed in range(3):
        volume = Volume(np.random.default_rng(seed).random(shape).astype(np.float32) * 500, np.eye(4))
        finding = check_orientation(volume)
        assert finding.consistent and not finding.strong, (shape, seed, finding.evidence)


def test_a_tiny_field_of_view_is_not_judged():
    volume = Volume(np.ones((4, 32, 32), np.float32), np.eye(4))
    finding = check_orientation(volume)
    assert finding.consistent and finding.confidence == 0.0
    assert finding.explanation.startswith("orientation not checked: the field of view")
