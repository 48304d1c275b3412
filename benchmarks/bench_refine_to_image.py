"""Cost and effect of ``reconstruct --refine-to-image`` (issue 16), measured in one run.

    python benchmarks/bench_refine_to_image.py [--shape 96 416 512] [--modality MR] [--subdivide auto] [--json out.json]

Writes the analytic phantom as a DICOM series, then runs the CLI as fresh processes (imports
and JIT compilation included), alternating without and with ``--refine-to-image``, each
twice on a shared JAX compilation cache (the first pair fills it; the second is a user's
usual cold start). Reports the refinement's seconds against the rest of ``reconstruct``
(the acceptance: <= 30 %), and, from an in-process run against the phantom's truth, the
surface's median / p95 distance per segment before and after. Absolute seconds drift from day
to day on shared machines; the ratio within one run does not.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def run_cli(dicom: Path, out: Path, cache: Path, refine: bool, subdivide: str = "auto") -> dict:
    env = dict(os.environ, AORTAIGA_JAX_CACHE=str(cache))
    cmd = [sys.executable, "-m", "aortaiga.cli", "reconstruct", str(dicom), "-o", str(out), "--quiet", "--no-figures"]
    t0 = time.perf_counter()
    flags = ["--refine-to-image", "--refine-subdivide", subdivide] if refine else []
    proc = subprocess.run(cmd + flags, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"reconstruct failed ({proc.returncode}): {proc.stderr[-2000:]}")
    report = json.loads((out / "report.json").read_text())
    t = report["timings_s"]
    return {"wall_s": round(wall, 2), "total_s": t["total"], "refine_s": t.get("refine_to_image", 0.0),
            "steps": (report.get("refine_to_image") or {}).get("steps")}


def accuracy(dicom: Path, out: Path, truth, subdivide: str = "auto") -> dict:
    from aortaiga.pipeline import reconstruct

    split = None if subdivide == "auto" else int(subdivide)
    res = reconstruct(dicom, out, truth=truth, refine_image=True, refine_subdivide=split, figures=False)
    t = res.report["truth"]
    seg = {name: {"lofted_median": t["lofted"]["surface_by_segment_mm"][name]["median"],
                  "refined_median": v["median"],
                  "lofted_p95": t["lofted"]["surface_by_segment_mm"][name]["p95"], "refined_p95": v["p95"]}
           for name, v in t["surface_by_segment_mm"].items()}
    return {"segments": seg, "refine": res.report["refine_to_image"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--shape", type=int, nargs=3, default=[96, 416, 512])
    ap.add_argument("--spacing", type=float, nargs=3, default=[2.5, 0.8, 0.8])
    ap.add_argument("--modality", default="MR")
    ap.add_argument("--subdivide", default="auto", help="--refine-subdivide of the runs with the fit (auto or 1-4)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    from aortaiga.imaging.dicom_write import DicomWriteOptions, write_dicom_series
    from aortaiga.imaging.phantom import make_phantom

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        vol, truth = make_phantom(shape=args.shape, spacing=args.spacing, modality=args.modality, seed=1)
        write_dicom_series(vol, tmp / "dicom", modality=args.modality, options=DicomWriteOptions(seed=1))
        cache = tmp / "cache"
        for rep in range(2):
            for refine in (False, True):
                r = run_cli(tmp / "dicom", tmp / f"out-{rep}-{int(refine)}", cache, refine, args.subdivide)
                r.update(repeat=rep, refine=refine)
                rows.append(r)
                print(json.dumps(r))
        acc = accuracy(tmp / "dicom", tmp / "acc", truth, args.subdivide)
    warm = [r for r in rows if r["repeat"] == 1]
    base = next(r for r in warm if not r["refine"])
    with_refine = next(r for r in warm if r["refine"])
    rest = with_refine["total_s"] - with_refine["refine_s"]
    summary = {
        "shape": args.shape, "modality": args.modality, "subdivide": args.subdivide,
        "refine_s": with_refine["refine_s"], "rest_of_reconstruct_s": round(rest, 2),
        "refine_share_of_rest": round(with_refine["refine_s"] / rest, 3),
        "baseline_total_s": base["total_s"], "runs": rows, "accuracy": acc,
    }
    print(json.dumps({k: v for k, v in summary.items() if k != "runs"}, indent=1))
    if args.json:
        args.json.write_text(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
