"""`aortaiga batch` / :func:`aortaiga.batch.run_cohort`: a cohort of generated phantoms of mixed
modality, orientation and size (DICOM series, one folder with two series, a NIfTI file) and two
broken inputs (an empty folder, a truncated series), run on a LocalCluster of 2 workers.

The CLI run is killed midway and resumed; every good study must come out byte-identical to a
single ``aortaiga reconstruct`` run, and no identifier planted in the inputs (headers and folder
names) may appear under OUT or in what the command prints."""

from __future__ import annotations

import csv
import gzip
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pydicom
import pytest

from aortaiga.batch import CohortOptions, discover_studies, file_study_id, run_cohort, series_study_id
from aortaiga.errors import InputError
from aortaiga.imaging.dicom_write import DicomWriteOptions, write_dicom_series
from aortaiga.imaging.formats import write_nifti
from aortaiga.imaging.phantom import make_phantom

PHI = {"PatientName": "PHITEST^JANE", "PatientID": "PHITEST-0042", "PatientBirthDate": "19510704",
       "StudyDate": "20240229", "InstitutionName": "PHITEST HOSPITAL", "SeriesDescription": "CTA JANE PHITEST",
       "Manufacturer": "PHITEST SCANNERS"}
#: folder names carry the patient's name too, as exports often do
FOLDER = "DOE^JOHN Q-PHI"
PLANTED = [*PHI.values(), "DOE^JOHN", "DOE_JOHN"]
SMALL = dict(shape=(40, 64, 64), spacing=(3.0, 3.0, 3.0))
CASES = [  # (modality, orientation, shape, spacing, seed): each reconstructs with an automatic seed
    ("MR", "axial", (40, 64, 64), (3.0, 3.0, 3.0), 0),
    ("CT", "coronal", (40, 64, 64), (3.0, 3.0, 3.0), 1),
    ("MR", "sagittal", (40, 64, 64), (3.0, 3.0, 3.0), 3),
    ("CT", "axial", (48, 80, 80), (2.5, 2.5, 2.5), 4),
    ("MR", "coronal", (36, 56, 56), (3.5, 3.5, 3.5), 5),
]
#: what a study writes that must equal a single run's, byte for byte (figures aside)
COMPARED = ("surface.json", "bezier.json", "sections.csv", "centerline.csv", "lumen.stl", "segmentation.nii.gz")


def _series(volume, folder: Path, modality: str, number: int) -> list[Path]:
    paths = write_dicom_series(volume, folder, modality=modality, options=DicomWriteOptions(
        patient_name=PHI["PatientName"], seed=number, series_number=number))
    for path in paths:
        ds = pydicom.dcmread(path)
        for key, value in PHI.items():
            setattr(ds, key, value)
        ds.save_as(path)
    return paths


def _write_cohort(root: Path) -> dict:
    """The cohort's inputs; returns ``{"good": [(source, series uid or None)], "empty", "truncated"}``."""
    good = []
    for k, (mod, ori, shape, spacing, seed) in enumerate(CASES):
        vol, _ = make_phantom(shape=shape, spacing=spacing, orientation=ori, modality=mod, seed=seed)
        folder = root / f"{FOLDER}-{k}" / "study" / "series"
        _series(vol, folder, mod, k + 1)
        good.append((root / f"{FOLDER}-{k}", None))
    vol, _ = make_phantom(modality="MR", seed=8, **SMALL)
    write_nifti(vol, root / f"{FOLDER}-scan.nii.gz")
    good.append((root / f"{FOLDER}-scan.nii.gz", None))
    for j, (mod, seed) in enumerate([("CT", 9), ("MR", 10)]):  # one study folder, two series
        vol, _ = make_phantom(orientation="axial", modality=mod, seed=seed, **SMALL)
        paths = _series(vol, root / f"{FOLDER}-pair" / f"s{j}", mod, 20 + j)
        good.append((root / f"{FOLDER}-pair", str(pydicom.dcmread(paths[0]).SeriesInstanceUID)))
    (root / f"{FOLDER}-empty").mkdir()
    vol, _ = make_phantom(modality="MR", seed=12, **SMALL)
    paths = sorted(_series(vol, root / f"{FOLDER}-truncated", "MR", 30))
    data = paths[5].read_bytes()
    paths[5].write_bytes(data[: len(data) // 2])  # a transfer cut short, in the pixel data
    return {"good": good, "empty": root / f"{FOLDER}-empty", "truncated": root / f"{FOLDER}-truncated"}


def _cli(*args) -> list[str]:
    return [sys.executable, "-m", "aortaiga.cli", *map(str, args)]


def _records(out: Path) -> dict:
    return {p.stem: json.loads(p.read_text()) for p in (out / ".batch" / "records").glob("*.json")}


def _kill_midway(cmd: list[str], out: Path, at_least: int, timeout: float = 300.0) -> str:
    """Start the batch, kill it (and its workers) once ``at_least`` studies are recorded ok."""
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
    t0 = time.monotonic()
    try:
        while time.monotonic() - t0 < timeout and proc.poll() is None:
            if sum(r["status"] == "ok" for r in _records(out).values()) >= at_least:
                break
            time.sleep(0.2)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        text = proc.communicate()[0].decode()
    return text


def _stamp(folder: Path) -> dict:
    return {p.name: (p.stat().st_ino, p.stat().st_mtime_ns) for p in folder.iterdir() if p.is_file()}


def _run_cohort_cli(root: Path) -> dict:
    """The cohort run through the CLI: killed after 3 studies, then resumed."""
    inputs = _write_cohort(root / "in")
    out = root / "out"
    cmd = _cli("batch", root / "in", "-o", out, "--workers", 2, "--no-figures", "-q")
    first = _kill_midway(cmd, out, at_least=3)
    done_before = {sid: _stamp(out / sid) for sid, r in _records(out).items() if r["status"] == "ok"}
    second = subprocess.run([*cmd, "--resume"], capture_output=True, text=True, timeout=600)
    return {"root": root, "inputs": inputs, "out": out, "done_before": done_before,
            "logs": first + second.stdout + second.stderr, "returncode": second.returncode}


def _every_study_has_a_record_and_a_row(cohort):
    out = cohort["out"]
    assert cohort["returncode"] == 0, cohort["logs"][-3000:]
    doc = json.loads((out / "cohort.json").read_text())
    assert doc["format"] == "aortaiga.cohort" and doc["counts"] == {"ok": 8, "failed": 2, "total": 10}
    assert doc["timing"]["workers"] == 2 and doc["timing"]["sum_study_s"] > 0
    with open(out / "cohort.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert sorted(r["id"] for r in rows) == sorted(r["id"] for r in doc["studies"])  # once each
    for row in rows:
        if row["status"] == "ok":
            assert float(row["centerline_length_mm"]) > 80
            assert 15 < float(row["descending_mid_d_mm"]) < 35 and float(row["descending_max_d_mm"]) >= 15
            assert float(row["surface_vs_mc_median_mm"]) < 0.5 and row["regular"] == "true"
            assert float(row["time_s"]) > 0 and float(row["peak_rss_mb"]) > 100
            assert (out / row["id"] / "surface.json").is_file()
    page = (out / "cohort.html").read_text()
    assert "<svg" in page and "Failures by reason" in page and all(r["id"] in page for r in rows)


def _broken_inputs_fail_with_their_reason(cohort):
    out = cohort["out"]
    by_id = {r["id"]: r for r in json.loads((out / "cohort.json").read_text())["studies"]}
    failed = [r for r in by_id.values() if r["status"] == "failed"]
    assert len(failed) == 2
    empty = next(r for r in failed if r["stage"] == "discover")
    assert "is empty" in empty["reason"] and empty["id"].startswith("e-")
    truncated = next(r for r in failed if r["stage"] == "load")
    assert "truncated or corrupt" in truncated["reason"] and truncated["error"] == "DicomError"
    for r in failed:
        assert not (out / r["id"]).exists()  # a failed study leaves nothing


def _studies_equal_single_reconstruct_runs(cohort, tmp_path: Path):
    """Byte-identical to ``aortaiga reconstruct`` of the same series (two runs at a time)."""
    out = cohort["out"]
    jobs = []
    for source, uid in cohort["inputs"]["good"]:
        sid = series_study_id(uid) if uid else None
        if sid is None:
            found = [s for s in discover_studies([source]) if not s.problem]
            assert len(found) == 1
            sid = found[0].id
        extra = ["--series", uid] if uid else []
        jobs.append((sid, _cli("reconstruct", source, "-o", tmp_path / sid, "--no-figures", "-q", *extra)))
    assert len({sid for sid, _ in jobs}) == 8
    running = []
    for sid, cmd in jobs:
        running.append((sid, subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)))
        if len(running) == 2 or sid == jobs[-1][0]:
            for _, proc in running:
                assert proc.wait(timeout=300) == 0, proc.stderr.read().decode()[-2000:]
            running = []
    for sid, _ in jobs:
        for name in COMPARED:
            assert (tmp_path / sid / name).read_bytes() == (out / sid / name).read_bytes(), (sid, name)


def _resume_redoes_nothing_that_was_complete(cohort):
    out, before = cohort["out"], cohort["done_before"]
    assert len(before) >= 3
    records = _records(out)
    for sid, stamp in before.items():
        assert _stamp(out / sid) == stamp, sid  # not one file rewritten
        assert records[sid]["status"] == "ok"
    doc = json.loads((out / "cohort.json").read_text())
    resumed = {r["id"] for r in doc["studies"] if r.get("resumed")}
    assert resumed == set(before)
    assert doc["timing"]["studies_resumed"] == len(before)
    left = [p for p in out.rglob(".aortaiga-staging-*")]
    assert not left, left  # the killed run's staging folders are gone


def _no_planted_identifier_anywhere_under_out(cohort):
    out = cohort["out"]
    for path in out.rglob("*"):
        if not path.is_file():
            continue
        data = path.read_bytes()
        if path.name.endswith(".gz"):
            data = gzip.decompress(data)
        for value in PLANTED:
            assert value.encode() not in data, (path.relative_to(out), value)
    for value in PLANTED:
        assert value not in cohort["logs"], value
    assert not any(part for p in out.rglob("*") for part in p.parts if "DOE" in part)


def test_cohort_of_phantoms_killed_midway_and_resumed(tmp_path):
    """One test, not five sharing a module fixture: under pytest-xdist each worker would run the
    fixture's cohort again."""
    cohort = _run_cohort_cli(tmp_path / "cohort")
    _every_study_has_a_record_and_a_row(cohort)
    _broken_inputs_fail_with_their_reason(cohort)
    _resume_redoes_nothing_that_was_complete(cohort)
    _no_planted_identifier_anywhere_under_out(cohort)
    _studies_equal_single_reconstruct_runs(cohort, tmp_path / "single")


def test_discovery_ids_carry_no_path(tmp_path):
    vol, _ = make_phantom(modality="MR", seed=8, **SMALL)
    a = write_nifti(vol, tmp_path / "DOE^JOHN.nii.gz")
    b = tmp_path / "other" / "renamed.nii.gz"
    b.parent.mkdir()
    b.write_bytes(Path(a).read_bytes())
    assert file_study_id(a) == file_study_id(b) and "DOE" not in file_study_id(a)  # content, not name
    assert series_study_id("1.2.3") != series_study_id("1.2.4")
    assert len(discover_studies(tmp_path)) == 1  # the same file twice: one study


def test_manifest_ids_series_and_seeds(tmp_path):
    vol, _ = make_phantom(modality="MR", seed=8, **SMALL)
    write_nifti(vol, tmp_path / "a.nii.gz")
    (tmp_path / "empty").mkdir()
    (tmp_path / "m.csv").write_text("input,id,seed_x,seed_y,seed_z\na.nii.gz,case-1,1,2,3\nempty,case-2,,,\n")
    studies = discover_studies(tmp_path / "m.csv")
    assert [s.id for s in studies] == ["case-1", "case-2"]
    assert studies[0].seed_lps == (1.0, 2.0, 3.0) and studies[0].source == tmp_path / "a.nii.gz"
    assert studies[1].problem and "empty" in studies[1].problem
    (tmp_path / "seeds.csv").write_text("id,seed_i,seed_j,seed_k\ncase-2,4,5,6\n")
    seeded = discover_studies(tmp_path / "m.csv", tmp_path / "seeds.csv")
    assert seeded[1].seed_voxel == (4, 5, 6)
    from aortaiga.batch._study import StudyJob, study_fingerprint

    job = StudyJob(reconstruct={}, fingerprint="f")
    assert study_fingerprint(job, seeded[1]) != study_fingerprint(job, studies[1])  # resume reruns it
    (tmp_path / "seeds.csv").write_text("id,seed_i,seed_j,seed_k\nnobody,4,5,6\n")
    with pytest.raises(InputError, match="match no study"):
        discover_studies(tmp_path / "m.csv", tmp_path / "seeds.csv")
    for text, phrase in [("input,id\na.nii.gz,x\na.nii.gz,x\n", "given twice"),
                         ("path\na.nii.gz\n", "no column 'input'"),
                         ("input,id\na.nii.gz,../up\n", "must be 1-64"),
                         ("input,seed_x\na.nii.gz,1\n", "all three")]:
        (tmp_path / "bad.csv").write_text(text)
        with pytest.raises(InputError, match=phrase):
            discover_studies(tmp_path / "bad.csv")


def _exit_on_the_volume_file(study, out, job):
    """A study function whose worker dies on one study (a crash no handler sees)."""
    if study.id.startswith("v-"):
        os._exit(1)
    from aortaiga.batch._study import run_study

    return run_study(study, out, job)


def test_a_dead_worker_or_a_time_limit_fails_the_study_and_the_cohort_goes_on(tmp_path):
    import cloudpickle
    import dask
    import distributed  # noqa: F401  (its config defaults must exist before dask.config.set: it restores them)

    vol, _ = make_phantom(modality="MR", seed=8, **SMALL)
    write_nifti(vol, tmp_path / "in" / "a.nii.gz")
    _series(make_phantom(modality="MR", seed=0, **SMALL)[0], tmp_path / "in" / "b", "MR", 1)
    cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the workers cannot import tests/
    try:
        with dask.config.set({"distributed.scheduler.allowed-failures": 0}):
            result = run_cohort(tmp_path / "in", tmp_path / "out", options=CohortOptions(
                workers=1, reconstruct={"figures": False}), _study_fn=_exit_on_the_volume_file)
    finally:
        cloudpickle.unregister_pickle_by_value(sys.modules[__name__])
    by_kind = {r["id"][0]: r for r in result.records}
    assert by_kind["v"]["status"] == "failed" and "worker died" in by_kind["v"]["reason"]
    assert by_kind["s"]["status"] == "ok"  # on the worker that replaced the dead one
    try:
        frame = result.dataframe()
    except ImportError as exc:  # pandas is optional
        assert "pip install pandas" in str(exc)
    else:
        assert len(frame) == 2 and "descending_mid_d_mm" in frame.columns

    result = run_cohort(tmp_path / "in", tmp_path / "out2", options=CohortOptions(
        workers=1, time_limit_s=1.0, reconstruct={"figures": False}))
    assert [r["status"] for r in result.records] == ["failed", "failed"]
    for r in result.records:
        assert r["reason"] == "exceeded the time limit of 1 s" and r["error"] == "LimitExceeded"
        assert not (tmp_path / "out2" / r["id"]).exists()

    # below what the process itself holds: refused up front or ended by the watchdog
    result = run_cohort(tmp_path / "in", tmp_path / "out3", options=CohortOptions(
        workers=1, memory_limit="200M", reconstruct={"figures": False}))
    for r in result.records:
        assert r["status"] == "failed" and "memory" in r["reason"], r
        assert not (tmp_path / "out3" / r["id"]).exists()


def test_cli_refusals(tmp_path, capsys):
    from aortaiga import cli

    assert cli.main(["batch", str(tmp_path / "missing"), "-o", str(tmp_path / "o")]) == 2
    assert "does not exist" in capsys.readouterr().err
    (tmp_path / "in").mkdir()
    np.save(tmp_path / "in" / "x.npy", np.zeros(3))
    assert cli.main(["batch", str(tmp_path / "in"), "-o", str(tmp_path / "in" / "out")]) == 2
    assert "inside the cohort's input" in capsys.readouterr().err
    (tmp_path / "o" / ".batch" / "records").mkdir(parents=True)
    vol, _ = make_phantom(modality="MR", seed=8, **SMALL)
    write_nifti(vol, tmp_path / "in" / "a.nii.gz")
    assert cli.main(["batch", str(tmp_path / "in"), "-o", str(tmp_path / "o")]) == 2
    assert "--resume" in capsys.readouterr().err
    for extra, phrase in [(["--workers", "0"], "at least 1"), (["--time-limit", "inf"], "finite"),
                          (["--worker-memory", "lots"], "not a size"), (["--memory-limit", "x"], "not a size")]:
        assert cli.main(["batch", str(tmp_path / "in"), "-o", str(tmp_path / "o2"), *extra]) == 2
        assert phrase in capsys.readouterr().err
    import fcntl

    (tmp_path / "o3" / ".batch").mkdir(parents=True)
    with open(tmp_path / "o3" / ".batch" / "lock", "a") as held:  # another driver on the folder
        fcntl.flock(held, fcntl.LOCK_EX)
        assert cli.main(["batch", str(tmp_path / "in"), "-o", str(tmp_path / "o3")]) == 2
        assert "another `aortaiga batch` is running" in capsys.readouterr().err


def test_scrubber_takes_names_out_of_messages():
    from aortaiga.batch._privacy import Scrubber

    scrub = Scrubber(["/data/cohort"], ["Smith John", "Smith, John", "IM0001.dcm", "series", "a.txt", "b.txt"])
    assert scrub("/data/cohort/Smith John/IM0001.dcm: truncated") == "<input>/<name>/<name>: truncated"
    assert scrub("/data/cohort/Smith, John/x") == "<input>/<name>/x"
    assert scrub("ignored 2 file(s) under /data/cohort: a.txt, b.txt") == "ignored 2 file(s) under <input>: <name>, <name>"
    assert scrub("the series is uneven; spacing 1.5 mm") == "the series is uneven; spacing 1.5 mm"
    assert scrub("cannot read 'IM0001.dcm' (bad)") == "cannot read '<name>' (bad)"
    assert Scrubber(["."], ["x"])("spacing 1.5 mm") == "spacing 1.5 mm"  # a relative root is never matched
