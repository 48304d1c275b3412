"""Accuracy of ``reconstruct`` on label-driven CTA/MRA cases (real aorta shape, many shapes).

Each case is the real patient's thoracic aorta label (``../shared/data/saitta-aorta-label``)
through a random smooth deformation, rotation and scaling (one per shape index), drawn as a CT
or MR angiogram at a resolution preset (:data:`aortaiga.imaging.label_phantom.RESOLUTIONS`) and
orientation, written as a DICOM series and reconstructed by ``aortaiga.pipeline.reconstruct``
with the seed from the label and with the automatic seed. Per case it records, against the
truth (the label's smoothed 0.5 level):

* wall coverage: area fraction of the aortic wall on the evaluated path (branches left out)
  within 1.5 mm of the NURBS surface, overall and per segment;
* surface distance of the NURBS surface to the true wall: median and p95, per segment;
* centerline: mean/max distance to the true centerline, fraction inside the lumen;
* leaks: mask volume (mm^3) inside a branch, the ventricle, a heart chamber or a pulmonary
  artery more than 2 mm outside the aortic wall;
* stop reasons, branch ostia found, time.

Run (the full set takes a few hours on two cores)::

    python benchmarks/bench_label_accuracy.py --json out.json --markdown docs/accuracy.md
    python benchmarks/bench_label_accuracy.py --shapes 2 --resolutions medium   # a quick look
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
import traceback
from pathlib import Path

import numpy as np

ORIENTATIONS = {"CT": ("axial", "axial", "oblique"), "MR": ("coronal", "axial", "oblique")}
TARGETS = {"wall_within_1_5mm": 0.95, "surface_median_mm": 0.25, "surface_p95_mm": 0.8, "leak_mm3": 0.0}


def run_case(shape: int, modality: str, resolution: str, seeds: list[str], work: Path, anatomy) -> list[dict]:
    from aortaiga.imaging.label_phantom import RESOLUTIONS, write_label_phantom_series
    from aortaiga.pipeline import reconstruct

    orientation = ORIENTATIONS[modality][shape % 3]
    folder = work / f"{modality}-{resolution}-{shape}"
    t0 = time.perf_counter()
    try:
        _, truth = write_label_phantom_series(folder / "dicom", anatomy=anatomy, modality=modality,
                                              spacing=RESOLUTIONS[resolution], orientation=orientation, seed=shape)
    except Exception as exc:  # noqa: BLE001 - a case the generator cannot draw is a row, not the end
        shutil.rmtree(folder, ignore_errors=True)
        return [{"shape": shape, "modality": modality, "resolution": resolution, "orientation": orientation,
                 "seed": how, "status": "not drawn", "error": f"{type(exc).__name__}: {exc}"} for how in seeds]
    t_render = time.perf_counter() - t0
    rows = []
    for how in seeds:
        row = {"shape": shape, "modality": modality, "resolution": resolution, "orientation": orientation,
               "seed": how, "grid": list(truth.shape), "noise": round(truth.noise_sigma, 1),
               "pa_gap_mm": round(truth.pa_gap_mm, 2), "render_s": round(t_render, 1)}
        out = folder / f"out-{how}"
        t1 = time.perf_counter()
        try:
            res = reconstruct(folder / "dicom", out, truth=truth, figures=False,
                              seed_lps=truth.seed_lps if how == "label" else None)
        except Exception as exc:  # noqa: BLE001 - a benchmark records every failure
            row.update(status="failed", error=f"{type(exc).__name__}: {exc}")
            if not hasattr(exc, "__module__") or "aortaiga" not in type(exc).__module__:
                row["traceback"] = traceback.format_exc()
            rows.append(row)
            continue
        row["reconstruct_s"] = round(time.perf_counter() - t1, 1)
        rows.append(row | _metrics(res, truth))
        shutil.rmtree(out, ignore_errors=True)
    shutil.rmtree(folder, ignore_errors=True)
    return rows


def _metrics(res, truth) -> dict:
    t = res.report["truth"]
    seg = t["surface_by_segment_mm"]
    leaks = truth.leaks(res.tracking.mask_axial, res.tracking.volume.affine)
    return {
        "status": "ok",
        "stop": res.report["tracking"]["stop_reasons"],
        "wall_within_1_5mm": t["wall_within_1_5mm"],
        "surface_median_mm": t["surface_median_mm"],
        "surface_p95_mm": t["surface_p95_mm"],
        "surface_by_segment": {k: {"median": v["median"], "p95": v["p95"]} for k, v in seg.items()},
        "centerline_mean_mm": t["centerline_mean_mm"],
        "centerline_max_mm": t["centerline_max_mm"],
        "centerline_inside_lumen": t["centerline_inside_lumen"],
        "path_coverage": t["path_coverage"],
        "leak_mm3": leaks,
        "branches_found": len(res.report["tracking"].get("branch_ostia", [])),
        "branches_true": len(truth.branches),
    }


def _not_drawn(rows: list[dict]) -> str:
    cases = sorted({(r["shape"], r["modality"], r["resolution"], r.get("error", "")) for r in rows
                    if r.get("status") == "not drawn"})
    return "; ".join(f"shape {s} {m} {res} ({err[:80]})" for s, m, res, err in cases)


def _fmt(v, nd=3):
    return "—" if v is None else f"{v:.{nd}f}"


def markdown(rows: list[dict], command: str) -> str:
    ok = [r for r in rows if r.get("status") == "ok"]
    drawn = [r for r in rows if r.get("status") != "not drawn"]
    lines = [
        "# Accuracy on label-driven CTA/MRA cases",
        "",
        "A real patient's thoracic aorta label (Saitta et al. 2022, `../shared/data/saitta-aorta-label`) through "
        "random smooth deformations, rotations and scalings (one per shape), drawn as CT (noise sigma 25-60 HU) and "
        "MR (SNR 8-20, bias field) angiograms with the spine, lungs, heart, the pulmonary trunk pressed against "
        "the ascending aorta, calcifications, at three resolutions (`aortaiga.imaging.label_phantom`). Truth: "
        "the label's smoothed 0.5 level. Produced by:",
        "",
        f"    {command}",
        "",
        f"{len(ok)} of {len(drawn)} runs reconstructed"
        + (f" ({len(rows) - len(drawn)} cases the generator could not draw: {_not_drawn(rows)})." if len(drawn) < len(rows) else "."),
        "",
        "Targets: wall within 1.5 mm of the surface >= 95 % per segment; surface median <= 0.25 mm, p95 <= 0.8 mm; "
        "no branch, ventricle or pulmonary artery in the mask beyond 2 mm of the aortic wall. The aortic root "
        "(from 5 mm above the valve plane to the sinotubular junction, the narrowest section above the sinuses) "
        "is reported apart from the ascending aorta (sinotubular junction to the brachiocephalic ostium).",
        "",
        "| shape | mod | res | orient. | seed | wall<=1.5 mm root / asc / arch / desc | median mm | p95 mm | cl in lumen | leak mm3 (br/ven/PA) | stops |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in drawn:
        head = f"| {r['shape']} | {r['modality']} | {r['resolution']} | {r['orientation']} | {r['seed']} |"
        if r.get("status") != "ok":
            lines.append(f"{head} failed: {r.get('error', '')[:90]} | | | | | |")
            continue
        w = r["wall_within_1_5mm"]
        lk = r["leak_mm3"]
        lines.append(
            f"{head} {_fmt(w.get('root'), 2)} / {_fmt(w.get('ascending'), 3)} / {_fmt(w.get('arch'), 3)} / {_fmt(w.get('descending'), 3)} | "
            f"{_fmt(r['surface_median_mm'])} | {_fmt(r['surface_p95_mm'])} | {_fmt(r['centerline_inside_lumen'], 3)} | "
            f"{lk['branch']:.0f} / {lk['ventricle'] + lk['heart']:.0f} / {lk['pulmonary_artery']:.0f} | {', '.join(r['stop'])} |"
        )
    if ok:
        def col(f):
            return np.array([f(r) for r in ok], dtype=float)
        lines += ["", "Summary over the reconstructed runs (min / median / max):", ""]
        for name, f in [
            ("wall <= 1.5 mm, root (valve + 5 mm to the sinotubular junction)", lambda r: r["wall_within_1_5mm"].get("root") or np.nan),
            ("wall <= 1.5 mm, ascending (sinotubular junction to the brachiocephalic ostium)", lambda r: r["wall_within_1_5mm"].get("ascending") or np.nan),
            ("wall <= 1.5 mm, arch", lambda r: r["wall_within_1_5mm"].get("arch") or np.nan),
            ("wall <= 1.5 mm, descending", lambda r: r["wall_within_1_5mm"].get("descending") or np.nan),
            ("surface median (mm)", lambda r: r["surface_median_mm"]),
            ("surface p95 (mm)", lambda r: r["surface_p95_mm"]),
            ("centerline inside lumen", lambda r: r["centerline_inside_lumen"]),
            ("leak (mm^3, all structures)", lambda r: sum(r["leak_mm3"].values())),
        ]:
            v = col(f)
            lines.append(f"- {name}: {np.nanmin(v):.3f} / {np.nanmedian(v):.3f} / {np.nanmax(v):.3f}")
        lines += ["", "Runs meeting each target (of the reconstructed runs):", ""]
        for name, f in [
            ("ascending, arch and descending wall <= 1.5 mm >= 95 %",
             lambda r: min(r["wall_within_1_5mm"].get(k) or 0.0 for k in ("ascending", "arch", "descending")) >= 0.95),
            ("root wall <= 1.5 mm >= 95 %", lambda r: (r["wall_within_1_5mm"].get("root") or 0.0) >= 0.95),
            ("surface median <= 0.25 mm", lambda r: r["surface_median_mm"] <= TARGETS["surface_median_mm"]),
            ("surface p95 <= 0.8 mm", lambda r: r["surface_p95_mm"] <= TARGETS["surface_p95_mm"]),
            ("no leak", lambda r: sum(r["leak_mm3"].values()) <= TARGETS["leak_mm3"]),
            ("centerline inside the lumen everywhere", lambda r: r["centerline_inside_lumen"] >= 1.0),
        ]:
            lines.append(f"- {name}: {sum(bool(f(r)) for r in ok)} of {len(ok)}")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shapes", type=int, default=12, help="number of random shapes (0..N-1)")
    ap.add_argument("--first-shape", type=int, default=0)
    ap.add_argument("--modalities", nargs="+", default=["CT", "MR"])
    ap.add_argument("--resolutions", nargs="+", default=["fine", "medium", "thick"])
    ap.add_argument("--seeds", nargs="+", default=["label", "auto"])
    ap.add_argument("--json", type=Path, help="write the rows as JSON (appended to, if it exists)")
    ap.add_argument("--markdown", type=Path, help="write the table as Markdown")
    args = ap.parse_args(argv)

    from aortaiga.imaging.label_model import load_label_anatomy
    from aortaiga.imaging.label_phantom import default_label_files

    files = default_label_files()
    if files is None:
        print("no label files: set AORTAIGA_LABEL_DIR to ../shared/data/saitta-aorta-label", file=sys.stderr)
        return 2
    anatomy = load_label_anatomy(str(files[0]), str(files[1]))
    rows = json.loads(args.json.read_text()) if args.json and args.json.exists() else []
    done = {(r["shape"], r["modality"], r["resolution"], r["seed"]) for r in rows}
    work = Path(tempfile.mkdtemp(prefix="aortaiga-accuracy-"))
    try:
        for shape in range(args.first_shape, args.first_shape + args.shapes):
            for modality in args.modalities:
                for res in args.resolutions:
                    seeds = [s for s in args.seeds if (shape, modality, res, s) not in done]
                    if not seeds:
                        continue
                    new = run_case(shape, modality, res, seeds, work, anatomy)
                    for r in new:
                        print(json.dumps({k: v for k, v in r.items() if k != "traceback"}), flush=True)
                    rows += new
                    if args.json:
                        args.json.write_text(json.dumps(rows, indent=1))
    finally:
        shutil.rmtree(work, ignore_errors=True)
    if args.markdown:
        args.markdown.write_text(markdown(rows, "python benchmarks/bench_label_accuracy.py " + " ".join(argv or sys.argv[1:])))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
