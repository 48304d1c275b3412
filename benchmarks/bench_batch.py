"""Cohort throughput: ``aortaiga batch`` on 2 workers against the same studies run as
sequential ``aortaiga reconstruct`` processes, in the same run (issue 13: >= 1.6x on 2 cores,
per-study overhead of the batch layer <= 0.5 s).

    python benchmarks/bench_batch.py [--studies 16] [--small] [--workers 2] [--json results.json]

Writes ``--studies`` phantom series (MR and CT; axial, coronal, sagittal and oblique; three
sizes and spacings) into a temporary folder, warms the compilation cache with one
``reconstruct`` (not counted: both sides then find compiled code on disk, as on a machine that
has run aortaiga before), then times

1. one ``aortaiga reconstruct`` process per study, one after the other (the way nnU-Net or
   TotalSegmentator users script a cohort);
2. one ``aortaiga batch`` process on the whole folder (LocalCluster start-up included).

and checks that both wrote byte-identical surfaces. The per-study overhead of the batch layer is
what a study costs beyond its reconstruction: ``time_s - reconstruct_s`` of each record (the
worker side: watchdog, summary, record), plus the driver's discovery time per study.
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

#: (modality, orientation, shape, spacing) cycled over the studies; seeds differ per study
KINDS = [
    ("MR", "axial", (120, 160, 160), (2.0, 1.6, 1.6)),
    ("CT", "coronal", (120, 160, 160), (2.0, 1.6, 1.6)),
    ("MR", "sagittal", (96, 128, 128), (2.5, 2.0, 2.0)),
    ("CT", "axial", (80, 128, 128), (3.0, 2.0, 2.0)),
]
SMALL = [("MR", "axial", (40, 64, 64), (3.0, 3.0, 3.0)), ("CT", "coronal", (40, 64, 64), (3.0, 3.0, 3.0))]


def _cli(*args) -> list[str]:
    return [sys.executable, "-m", "aortaiga.cli", *map(str, args)]


def write_studies(root: Path, n: int, small: bool) -> list[Path]:
    from aortaiga.imaging.phantom import write_phantom_series

    kinds = SMALL if small else KINDS
    folders = []
    for k in range(n):
        modality, orientation, shape, spacing = kinds[k % len(kinds)]
        folder = root / f"study-{k:02d}"
        write_phantom_series(folder, modality=modality, orientation=orientation, shape=shape, spacing=spacing, seed=k)
        folders.append(folder)
    return folders


def run(cmd: list[str], env: dict, may_refuse: bool = False) -> float:
    """Seconds of the command; a refusal (exit 2: a study the tracker cannot follow) is allowed
    where ``may_refuse``: a cohort has such studies, and both sides must then fail it."""
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if proc.returncode != 0 and not (may_refuse and proc.returncode == 2):
        raise SystemExit(f"{' '.join(cmd[3:5])} failed ({proc.returncode}): {proc.stderr.strip()[-2000:]}")
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--studies", type=int, default=16)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--small", action="store_true", help="small phantoms (40 x 64 x 64 at 3 mm): a quick check")
    ap.add_argument("--no-figures", action="store_true", help="both sides without the report figures")
    ap.add_argument("--json", default=None, help="write the figures to this file")
    args = ap.parse_args()

    with tempfile.TemporaryDirectory(prefix="aortaiga-bench-batch-") as tmp:
        tmp = Path(tmp)
        env = dict(os.environ, AORTAIGA_JAX_CACHE=str(tmp / "cache"))
        t0 = time.perf_counter()
        folders = write_studies(tmp / "in", args.studies, args.small)
        print(f"{len(folders)} studies written in {time.perf_counter() - t0:.1f} s; cores: {os.cpu_count()}")
        extra = ["--no-figures"] if args.no_figures else []
        run(_cli("reconstruct", folders[0], "-o", tmp / "warm", "-q", *extra), env)  # fills the cache

        seq = []
        for folder in folders:
            seq.append(run(_cli("reconstruct", folder, "-o", tmp / "seq" / folder.name, "-q", *extra), env, True))
        refused = {f.name for f in folders if not (tmp / "seq" / f.name / "surface.json").exists()}
        seq_total = sum(seq)
        print(f"sequential reconstruct processes: {seq_total:.1f} s ({seq_total / len(seq):.2f} s per study)")

        batch_wall = run(_cli("batch", tmp / "in", "-o", tmp / "batch", "--workers", args.workers, "-q", *extra), env)
        doc = json.loads((tmp / "batch" / "cohort.json").read_text())
        records = doc["studies"]
        ok = [r for r in records if r["status"] == "ok"]
        from aortaiga.batch import discover_studies

        t0 = time.perf_counter()
        studies = discover_studies(tmp / "in")
        discover_s = time.perf_counter() - t0
        by_source = {s.source.name: s.id for s in studies}
        failed = {f.name for f in folders if not (tmp / "batch" / by_source[f.name] / "surface.json").exists()}
        if failed != refused:
            raise SystemExit(f"batch failed {sorted(failed)}, the single runs {sorted(refused)}")
        same = all((tmp / "seq" / f.name / "surface.json").read_bytes() ==
                   (tmp / "batch" / by_source[f.name] / "surface.json").read_bytes()
                   for f in folders if f.name not in failed)
        worker_overhead = sum(r["time_s"] - r["reconstruct_s"] for r in ok) / len(ok)
        overhead = worker_overhead + discover_s / len(ok)
        result = {
            "studies": len(folders), "workers": args.workers, "cores": os.cpu_count(), "small": args.small,
            "figures": not args.no_figures,
            "sequential_s": round(seq_total, 2), "sequential_per_study_s": round(seq_total / len(seq), 3),
            "batch_wall_s": round(batch_wall, 2), "cohort_wall_s": doc["timing"]["wall_s"],
            "throughput_ratio": round(seq_total / batch_wall, 3),
            "sum_study_s": doc["timing"]["sum_study_s"], "cohort_ratio_wall_to_sum": doc["timing"]["ratio"],
            "mean_reconstruct_in_worker_s": round(sum(r["reconstruct_s"] for r in ok) / len(ok), 3),
            "overhead_per_study_s": round(overhead, 4), "worker_overhead_per_study_s": round(worker_overhead, 4),
            "discover_per_study_s": round(discover_s / len(ok), 4), "identical_surfaces": same,
            "failed_both_ways": sorted(failed),
        }
        print(f"aortaiga batch ({args.workers} workers): {batch_wall:.1f} s wall (cohort {doc['timing']['wall_s']:.1f} s "
              f"after start-up): {result['throughput_ratio']:.2f}x the sequential throughput")
        print(f"per-study overhead of the batch layer: {overhead * 1000:.0f} ms "
              f"(worker {worker_overhead * 1000:.0f} ms, discovery {discover_s / len(ok) * 1000:.0f} ms); "
              f"surfaces identical: {same}")
        if args.json:
            Path(args.json).write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
