"""The command line's bad-input contract (issue 17), case by case: exit code 2, one error line
that names the problem and what to do, nothing left at ``-o`` or in the temp folder, and work
that cannot fit refused before it starts (within 10 s).

Memory limits follow from the machine; the tests pin them with ``AORTAIGA_MAX_MEMORY`` so that
they refuse the same jobs everywhere. Most cases call :func:`aortaiga.cli.main` in this process
(its exit code and standard error are the command's); the kill cases run the console command in
a child process.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pydicom
import pytest

from aortaiga import cli
from aortaiga.imaging.dicom_write import DicomWriteOptions, write_dicom_series
from aortaiga.imaging.phantom import make_phantom
from aortaiga.imaging.volume import Volume
from aortaiga.iga.files import write_nurbs
from aortaiga.splines import refine, torus_sector

REFUSED_WITHIN_S = 10.0
PLANTED = {"SeriesDescription": "PHITEST^DESCRIPTION", "Manufacturer": "PHITEST^MANUFACTURER"}


# --- helpers ---------------------------------------------------------------------------------
@pytest.fixture()
def temp_folder(tmp_path, monkeypatch):
    """A fresh, empty system temp folder for the command (and any child it starts)."""
    folder = tmp_path / "system-temp"
    folder.mkdir()
    monkeypatch.setenv("TMPDIR", str(folder))
    monkeypatch.setattr(tempfile, "tempdir", str(folder))
    return folder


def _run(capsys, *args) -> tuple[int, list[str], float]:
    """``aortaiga ARGS`` in this process: exit code, standard error lines, seconds taken."""
    code, err, seconds, _ = _run_with_output(capsys, *args)
    return code, err, seconds


def _run_with_output(capsys, *args) -> tuple[int, list[str], float, str]:
    capsys.readouterr()
    t0 = time.perf_counter()
    code = cli.main([str(a) for a in args])
    seconds = time.perf_counter() - t0
    captured = capsys.readouterr()
    return code, captured.err.strip().splitlines(), seconds, captured.out


def _assert_refused(code, err, command: str, *phrases: str) -> str:
    """Exit 2, exactly one error line (warnings aside), no traceback, naming ``phrases``."""
    assert code == 2, err
    assert not any("Traceback" in line for line in err), err
    errors = [line for line in err if line.startswith(f"aortaiga {command}: error: ")]
    assert len(errors) == 1 and all(line.startswith(f"aortaiga {command}: ") for line in err), err
    for phrase in phrases:
        assert phrase in errors[0], (phrase, errors[0])
    assert "np.float64" not in errors[0] and "internal error" not in errors[0]
    return errors[0]


def _nothing_left(out: Path, temp: Path) -> None:
    assert not out.exists() or not any(out.iterdir()), sorted(p.name for p in out.iterdir())
    assert not any(temp.iterdir()), sorted(p.name for p in temp.iterdir())


@pytest.fixture(scope="module")
def series(tmp_path_factory) -> Path:
    """A small phantom series that reconstructs in a few seconds, with planted free text."""
    folder = tmp_path_factory.mktemp("series") / "dicom"
    vol, _ = make_phantom(shape=(40, 64, 64), spacing=(3.0, 3.0, 3.0), modality="MR", seed=0)
    write_dicom_series(vol, folder, modality="MR", options=DicomWriteOptions(
        series_description=PLANTED["SeriesDescription"], manufacturer=PLANTED["Manufacturer"], seed=3))
    return folder


def _tiny_series(folder: Path, **options) -> list[Path]:
    rng = np.random.default_rng(0)
    return write_dicom_series(Volume(rng.random((4, 32, 32)).astype(np.float32) * 500, np.eye(4)), folder,
                              options=DicomWriteOptions(**options))


@pytest.fixture(scope="module")
def surface_file(tmp_path_factory) -> Path:
    """An aortaiga.nurbs surface of 20 x 60 elements, like a reconstruction's."""
    s = refine(torus_sector(40.0, 12.0, 2.0, periodic=True), h=[5, 30])
    return write_nurbs(tmp_path_factory.mktemp("surface") / "surface.json", s)


def _curve_file(path: Path, n: int) -> Path:
    """A cubic open curve with ``n`` control points, written straight as JSON (fast)."""
    p = 3
    knots = np.concatenate([np.zeros(p), np.linspace(0.0, 1.0, n - p + 1), np.ones(p)])
    t = np.linspace(0.0, 20 * np.pi, n)
    doc = {"format": "aortaiga.nurbs", "version": 1, "kind": "curve", "degrees": [p], "knots": [knots.tolist()],
           "periodic": [False], "control_points": np.stack([np.cos(t), np.sin(t), t], 1).tolist(),
           "weights": np.ones(n).tolist(), "units": "mm", "frame": "LPS"}
    path.write_text(json.dumps(doc))
    return path


# --- 1. infinite voxels ------------------------------------------------------------------------
def test_a_rescale_to_infinite_voxels_names_the_file(tmp_path, temp_folder, capsys):
    paths = _tiny_series(tmp_path / "dicom")
    for path in paths:
        ds = pydicom.dcmread(path)
        ds.RescaleSlope = "1e308"
        ds.save_as(path)
    out = tmp_path / "out"
    code, err, _ = _run(capsys, "reconstruct", tmp_path / "dicom", "-o", out, "--seed-voxel", 10, 10, 2, "-q")
    line = _assert_refused(code, err, "reconstruct", "RescaleSlope", "infinite")
    assert any(p.name in line for p in paths)
    _nothing_left(out, temp_folder)


# --- 2. work that cannot fit is refused up front -------------------------------------------------
@pytest.mark.parametrize("extra, phrase", [
    (["--sections", "100000"], "at most --sections"),
    (["--points-per-section", "100000"], "at most --points-per-section"),
    (["--points-per-section", "1000", "--sections", "60"], "at most --points-per-section"),
])
def test_reconstruct_beyond_memory_is_refused_before_loading(tmp_path, temp_folder, capsys, monkeypatch,
                                                             extra, phrase):
    monkeypatch.setenv("AORTAIGA_MAX_MEMORY", "1G")
    out = tmp_path / "out"
    code, err, seconds = _run(capsys, "reconstruct", tmp_path / "no-series-needed", "-o", out, "-q", *extra)
    _assert_refused(code, err, "reconstruct", extra[0], "of memory", "AORTAIGA_MAX_MEMORY=1G", phrase)
    assert seconds < REFUSED_WITHIN_S
    _nothing_left(out, temp_folder)


def test_points_per_section_are_checked_again_once_the_default_sections_are_known(
        series, tmp_path, temp_folder, capsys, monkeypatch):
    monkeypatch.setenv("AORTAIGA_MAX_MEMORY", "1G")
    out = tmp_path / "out"
    code, err, seconds = _run(capsys, "reconstruct", series, "-o", out, "-q", "--points-per-section", "1000")
    _assert_refused(code, err, "reconstruct", "the default", "sections", "at most --points-per-section")
    assert seconds < REFUSED_WITHIN_S  # before the sections, the loft and the files
    _nothing_left(out, temp_folder)


def test_refine_beyond_memory_names_the_largest_h(surface_file, tmp_path, temp_folder, capsys, monkeypatch):
    monkeypatch.setenv("AORTAIGA_MAX_MEMORY", "2G")
    out = tmp_path / "fine.json"
    for h in ("100", "200"):
        code, err, seconds = _run(capsys, "refine", surface_file, "-o", out, "--h", h)
        _assert_refused(code, err, "refine", "control points", "at most --h")
        assert seconds < REFUSED_WITHIN_S and not out.exists()
    # the suggestion is what fits: asking for it succeeds
    most = int(err[-1].split("at most --h ")[1].split()[0])
    assert 2 <= most < 100
    code, err, _ = _run(capsys, "refine", surface_file, "-o", out, "--h", str(min(most, 4)))
    assert code == 0 and out.exists()
    _nothing_left(tmp_path / "nothing", temp_folder)


def test_refine_of_a_long_curve_names_its_dense_operator(tmp_path, temp_folder, capsys):
    curve = _curve_file(tmp_path / "curve.json", 200_000)
    code, err, seconds = _run(capsys, "refine", curve, "-o", tmp_path / "fine.json", "--h", "2")
    _assert_refused(code, err, "refine", "direction u has 200,000 control points", "dense", "operator")
    assert seconds < REFUSED_WITHIN_S and not (tmp_path / "fine.json").exists()


def test_extract_beyond_memory_is_refused_up_front(tmp_path, temp_folder, capsys, monkeypatch):
    monkeypatch.setenv("AORTAIGA_MAX_MEMORY", "512M")
    curve = _curve_file(tmp_path / "curve.json", 200_000)
    code, err, seconds = _run(capsys, "extract", curve, "-o", tmp_path / "b.json")
    _assert_refused(code, err, "extract", "199,997 Bézier elements", "elements fit")
    assert seconds < REFUSED_WITHIN_S and not (tmp_path / "b.json").exists()


def test_stl_tolerance_beyond_memory_names_one_that_fits(surface_file, tmp_path, temp_folder, capsys):
    code, err, seconds = _run(capsys, "export", surface_file, "--to", "stl", "--tolerance", "1e-12",
                              "-o", tmp_path / "a.stl")
    line = _assert_refused(code, err, "export", "--tolerance", "fits")
    assert "max_subdivisions" not in line
    assert seconds < REFUSED_WITHIN_S and not (tmp_path / "a.stl").exists()


# --- 3. nothing left behind by a killed run -----------------------------------------------------
_KILLED_OWNER = """
import os, signal, sys
from aortaiga._atomic import StagedOutputs
outputs = StagedOutputs(sys.argv[1]).open()
outputs.path("surface.json").write_text("half written")
os.kill(os.getpid(), signal.SIGKILL)
"""


def _python(code: str, *args, **popen) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", code, *map(str, args)], **popen)


def test_the_next_run_removes_what_a_killed_run_left(series, tmp_path, temp_folder, capsys):
    out = tmp_path / "out"
    # a live run's staging folder (its owner still running) must survive
    live = _python(_KILLED_OWNER.replace("os.kill(os.getpid(), signal.SIGKILL)",
                                         "print(outputs._folder(), flush=True); sys.stdin.read()"),
                   out, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    live_stage = Path(live.stdout.readline().strip())
    killed = _python(_KILLED_OWNER, out)
    assert killed.wait(timeout=120) == -signal.SIGKILL
    abandoned = [p for p in out.iterdir() if p != live_stage]
    assert len(abandoned) == 1 and (abandoned[0] / "surface.json").exists()
    # an old version's figure folder in the system temp, two hours old
    old_figures = temp_folder / "aortaiga-figures-old"
    old_figures.mkdir()
    (old_figures / "job.pickle").write_bytes(b"image data")
    os.utime(old_figures, (time.time() - 7200, time.time() - 7200))
    try:
        code, err, _ = _run(capsys, "reconstruct", series, "-o", out, "-q", "--first-slice", "100000")
        _assert_refused(code, err, "reconstruct", "--first-slice 100000")
        assert not abandoned[0].exists() and not old_figures.exists()
        assert live_stage.exists()
    finally:
        live.stdin.close()
        live.wait(timeout=120)
    assert sorted(p.name for p in out.iterdir()) == [live_stage.name]


@pytest.mark.slow
def test_sigkill_while_writing_then_a_successful_run(series, tmp_path):
    """The issue's case: SIGKILL while ``write ...`` is shown, then a successful run into the
    same folder; nothing of the killed run remains, in ``-o`` or in the temp folder."""
    out, temp = tmp_path / "out", tmp_path / "system-temp"
    temp.mkdir()
    env = {**os.environ, "TMPDIR": str(temp)}
    command = [sys.executable, "-m", "aortaiga.cli", "reconstruct", str(series), "-o", str(out)]
    proc = subprocess.Popen(command, env=env, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
    for line in proc.stderr:
        if line.rstrip().endswith("write ..."):
            proc.send_signal(signal.SIGKILL)
            break
    proc.wait(timeout=300)
    assert proc.returncode == -signal.SIGKILL
    assert [p.name for p in out.iterdir() if p.name.startswith(".aortaiga-staging-")]
    done = subprocess.run(command + ["-q"], env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    assert not [p.name for p in out.iterdir() if p.name.startswith(".")]
    assert not any(temp.iterdir()), sorted(p.name for p in temp.iterdir())


# --- 4. the output folder is checked before loading -----------------------------------------------
@pytest.mark.skipif(not Path("/proc").is_dir(), reason="needs /proc (Linux)")
def test_an_unwritable_output_folder_is_refused_before_loading(series, temp_folder, capsys):
    code, err, seconds = _run(capsys, "reconstruct", series, "-o", "/proc/aortaiga-x", "-q")
    _assert_refused(code, err, "reconstruct", "cannot write the output folder", "-o")
    assert seconds < REFUSED_WITHIN_S
    assert not any(temp_folder.iterdir())


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="needs /proc (Linux)")
@pytest.mark.parametrize("command", [["refine", "--h", "8"], ["extract"], ["export", "--to", "mfem"]])
def test_file_commands_check_their_output_before_the_work(surface_file, temp_folder, capsys, command):
    code, err, seconds = _run(capsys, command[0], surface_file, "-o", "/proc/aortaiga-x/out.json", *command[1:])
    _assert_refused(code, err, command[0], "cannot write", "/proc/aortaiga-x/out.json", "-o")
    assert seconds < REFUSED_WITHIN_S
    code, err, _ = _run(capsys, command[0], surface_file, "-o", temp_folder, *command[1:])
    _assert_refused(code, err, command[0], "is a folder")
    assert not any(temp_folder.iterdir())


def test_the_input_folder_and_dicom_folders_are_refused_as_output(tmp_path, temp_folder, capsys):
    paths = _tiny_series(tmp_path / "dicom")
    before = sorted(p.name for p in (tmp_path / "dicom").iterdir())
    code, err, _ = _run(capsys, "reconstruct", tmp_path / "dicom", "-o", tmp_path / "dicom", "-q")
    _assert_refused(code, err, "reconstruct", "is the input folder", "--allow-dicom-output")
    code, err, _ = _run(capsys, "reconstruct", tmp_path / "dicom", "-o", tmp_path / "dicom" / "out", "-q")
    _assert_refused(code, err, "reconstruct", "inside the input folder")
    other = tmp_path / "other"
    _tiny_series(other)
    code, err, _ = _run(capsys, "reconstruct", tmp_path / "dicom", "-o", other, "-q")
    _assert_refused(code, err, "reconstruct", "holds DICOM files")
    assert sorted(p.name for p in (tmp_path / "dicom").iterdir()) == before == sorted(p.name for p in paths)
    # a folder of earlier outputs is fine; one DICOM file among them, whatever its name, is not
    earlier = tmp_path / "earlier"
    earlier.mkdir()
    (earlier / "report.json").write_text("{}")
    code, err, _ = _run(capsys, "reconstruct", tmp_path / "dicom", "-o", earlier, "-q", "--first-slice", "1000")
    _assert_refused(code, err, "reconstruct", "--first-slice 1000")
    (earlier / "IM000001").write_bytes(paths[0].read_bytes())
    code, err, _ = _run(capsys, "reconstruct", tmp_path / "dicom", "-o", earlier, "-q")
    _assert_refused(code, err, "reconstruct", "holds DICOM files (IM000001, ...)")
    # asked for: the folder is accepted (and the run fails later, on the seed, leaving nothing new)
    code, err, _ = _run(capsys, "reconstruct", tmp_path / "dicom", "-o", other, "-q", "--allow-dicom-output",
                        "--first-slice", "1000")
    _assert_refused(code, err, "reconstruct", "--first-slice 1000")
    assert len(list(other.iterdir())) == 4
    assert not any(temp_folder.iterdir())


# --- 5. export of an open surface with unclamped knots --------------------------------------------
@pytest.mark.parametrize("fmt, name", [("mfem", "a.mesh"), ("gismo", "a.xml")])
def test_an_open_surface_with_periodic_knots_exports(surface_file, tmp_path, temp_folder, capsys, fmt, name):
    doc = json.loads(surface_file.read_text())
    doc["periodic"] = [False, False]  # first and last control points coincide, knots unclamped
    src = tmp_path / "open.json"
    src.write_text(json.dumps(doc))
    code, err, _ = _run(capsys, "export", src, "--to", fmt, "-o", tmp_path / name)
    assert code == 0, err
    assert (tmp_path / name).stat().st_size > 0


# --- 6. messages in the user's terms ---------------------------------------------------------------
@pytest.mark.parametrize("extra, phrases", [
    (["--start-angle", "nan"], ["--start-angle", "finite"]),
    (["--first-slice", "80", "--last-slice", "20"], ["swap them", "--first-slice 20 --last-slice 80"]),
    (["--first-slice", "-3"], ["--first-slice -3", "from 0"]),
])
def test_bad_numbers_are_refused_before_loading(tmp_path, temp_folder, capsys, extra, phrases):
    out = tmp_path / "out"
    code, err, seconds = _run(capsys, "reconstruct", tmp_path / "not-read", "-o", out, "-q", *extra)
    _assert_refused(code, err, "reconstruct", *phrases)
    assert seconds < REFUSED_WITHIN_S
    _nothing_left(out, temp_folder)


def _corrupt_jpeg_baseline(folder: Path) -> None:
    from pydicom.encaps import encapsulate
    from pydicom.uid import JPEGBaseline8Bit

    for path in _tiny_series(folder):
        ds = pydicom.dcmread(path)
        ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 8, 8, 7, 0
        ds.PixelData = encapsulate([b"\xff\xd8\xff\xe0" + b"\x13" * 200])
        ds.file_meta.TransferSyntaxUID = JPEGBaseline8Bit
        ds.save_as(path, enforce_file_format=True)


def _corrupt_jpeg2000(folder: Path) -> None:
    from pydicom.encaps import encapsulate, generate_frames

    rng = np.random.default_rng(0)
    paths = write_dicom_series(Volume(rng.random((3, 40, 40)).astype(np.float32) * 900, np.eye(4)), folder,
                               options=DicomWriteOptions(transfer_syntax="jpeg2000 lossless"))
    for path in paths:
        ds = pydicom.dcmread(path)
        (frame,) = generate_frames(ds.PixelData, number_of_frames=1)
        ds.PixelData = encapsulate([frame[:40] + b"\x00" * 40 + frame[80:]])
        ds.save_as(path)


@pytest.mark.parametrize("corrupt", [_corrupt_jpeg_baseline, _corrupt_jpeg2000])
def test_corrupt_compressed_pixels_are_not_a_missing_decoder(tmp_path, temp_folder, capsys, corrupt):
    corrupt(tmp_path / "dicom")
    out = tmp_path / "out"
    code, err, _ = _run(capsys, "reconstruct", tmp_path / "dicom", "-o", out, "-q")
    line = _assert_refused(code, err, "reconstruct", "cannot be decoded", "corrupt")
    assert "install" not in line and " at 0x" not in line
    _nothing_left(out, temp_folder)


def test_info_on_one_dicom_file_describes_its_series(tmp_path, capsys):
    paths = _tiny_series(tmp_path / "dicom")
    code, err, _, shown = _run_with_output(capsys, "info", paths[0])
    assert code == 0, err
    assert f"DICOM file {paths[0].name}: 1 series" in shown and "1 image(s)" in shown

def test_messages_show_numbers_not_numpy_reprs(surface_file, tmp_path, capsys):
    doc = json.loads(surface_file.read_text())
    doc["knots"][1][5], doc["knots"][1][6] = doc["knots"][1][6], doc["knots"][1][5]
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(doc))
    for command in (["info", bad], ["extract", bad, "-o", tmp_path / "b.json"]):
        code, err, _ = _run(capsys, *command)
        _assert_refused(code, err, command[0], "not non-decreasing")


def test_a_missing_slice_names_the_option_that_resamples(tmp_path, temp_folder, capsys):
    rng = np.random.default_rng(2)
    paths = write_dicom_series(Volume(rng.random((6, 32, 32)).astype(np.float32), np.eye(4)), tmp_path / "dicom",
                               options=DicomWriteOptions(shuffle_names=False))
    paths[2].unlink()
    args = ["reconstruct", tmp_path / "dicom", "-o", tmp_path / "out", "-q", "--first-slice", "1000"]
    code, err, _ = _run(capsys, *args)
    line = _assert_refused(code, err, "reconstruct", "slices are missing", "--resample-uneven")
    assert "resample_uneven=True in Python" in line
    code, err, _ = _run(capsys, *args, "--resample-uneven")  # read now; refused later, on the slice
    _assert_refused(code, err, "reconstruct", "--first-slice 1000", "outside the axial stack")
    _nothing_left(tmp_path / "out", temp_folder)


def test_warnings_are_one_line_and_name_the_option(tmp_path, temp_folder, capsys):
    _tiny_series(tmp_path / "dicom", series_number=1)
    rng = np.random.default_rng(1)
    write_dicom_series(Volume(rng.random((3, 32, 32)).astype(np.float32), np.eye(4)), tmp_path / "dicom",
                       options=DicomWriteOptions(series_number=2))
    code, err, _ = _run(capsys, "reconstruct", tmp_path / "dicom", "-o", tmp_path / "out", "-q",
                        "--first-slice", "1000")
    _assert_refused(code, err, "reconstruct", "--first-slice 1000")
    (warning,) = [line for line in err if ": warning: " in line]
    assert warning.startswith("aortaiga reconstruct: warning: ") and "--series UID" in warning
    assert ".py:" not in warning and "UserWarning" not in warning


# --- 7. free text is not copied unless asked ------------------------------------------------------
def test_info_leaves_free_text_out_unless_asked(series, capsys):
    code, err, _, shown = _run_with_output(capsys, "info", series)
    assert code == 0, err
    assert "MR" in shown and not any(v in shown for v in PLANTED.values())
    code, err, _, shown = _run_with_output(capsys, "info", series, "--keep-descriptions")
    assert code == 0 and all(v in shown for v in PLANTED.values())


@pytest.mark.slow
def test_reconstruct_leaves_free_text_out_unless_asked(series, tmp_path):
    for keep, out in ((False, tmp_path / "plain"), (True, tmp_path / "kept")):
        args = ["reconstruct", str(series), "-o", str(out), "-q"] + (["--keep-descriptions"] if keep else [])
        assert cli.main(args) == 0
        for name in ("report.json", "report.html"):
            text = (out / name).read_text()
            assert all((v in text) == keep for v in PLANTED.values()), (name, keep)


def test_a_stage_failure_names_its_stage(series, tmp_path, capsys):
    # a seed in the air around the body: the tracker refuses it, and the error and the command
    # line's message name the stage
    from aortaiga import reconstruct
    from aortaiga.errors import SeedError

    vol_corner = (-1e3, -1e3, -1e3)
    with pytest.raises(SeedError) as caught:
        reconstruct(series, tmp_path / "out", seed_lps=vol_corner, figures=False)
    assert caught.value.stage == "tracking"
    code = cli.main(["reconstruct", str(series), "-o", str(tmp_path / "out2"), "--seed", *map(str, vol_corner),
                     "--no-figures", "-q"])
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert code == 2 and err.startswith("aortaiga reconstruct: error: ") and err.endswith("(stage: tracking)")
