"""End-to-end speed of ``aortaiga reconstruct`` (issue 5: <= 20 s wall from a cold start on
2 cores for a 512 x 416 x 96 series, peak memory <= 2 GB).

    python benchmarks/bench_reconstruct.py [--shape 96 416 512] [--orientation coronal] [--modality MR]

Writes the phantom as a DICOM series into a temporary folder, then runs the CLI three times as
fresh processes (process start, imports and JIT compilation included every time):

1. with an empty JAX compilation cache (the very first run on a machine);
2. with the cache the first run filled (every later run: the usual cold start);
3. once more, to see the spread;
4. on a *different* scan (another modality, orientation, shape and spacing) with the cache the
   first scan filled: fits pad their sizes to shape buckets, so a new patient should find its
   compiled code in the cache too (``--no-other`` skips this).

Prints wall time, peak resident memory of the child process (and of the figure process it
starts, from ``report.json``; the two run side by side, so their sum bounds the total) and the
stage timings from ``report.json``. Nothing is written outside the temporary folder.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def run_cli(dicom: Path, out: Path, cache: Path) -> tuple[float, float, dict]:
    env = dict(os.environ, AORTAIGA_JAX_CACHE=str(cache))
    t0 = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-m", "aortaiga.cli", "reconstruct", str(dicom), "-o", str(out), "--quiet"],
        env=env, capture_output=True, text=True,
    )
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"reconstruct failed ({proc.returncode}): {proc.stderr.strip()}")
    peak_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0
    report = json.loads((out / "report.json").read_text())
    return wall, peak_mb, report


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shape", type=int, nargs=3, default=[96, 416, 512], help="slices, rows, columns")
    ap.add_argument("--spacing", type=float, nargs=3, default=None, help="mm per axis (default covers ~ the thorax)")
    ap.add_argument("--orientation", default="coronal")
    ap.add_argument("--modality", default="MR")
    ap.add_argument("--no-other", action="store_true", help="skip the run on a different scan")
    args = ap.parse_args()

    from aortaiga.imaging.dicom_write import write_dicom_series
    from aortaiga.imaging.phantom import make_phantom

    shape = tuple(args.shape)
    if args.spacing is None:
        # A coronal MRA: 96 slices of 2.5 mm front to back, 0.6 mm in-plane over 250 x 310 mm.
        spacing = (2.5, 0.6, 0.6) if args.orientation == "coronal" else (2.5, 0.6, 0.6)
    else:
        spacing = tuple(args.spacing)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        t0 = time.perf_counter()
        vol, truth = make_phantom(shape=shape, spacing=spacing, orientation=args.orientation,
                                  modality=args.modality, seed=0)
        write_dicom_series(vol, tmp / "dicom", modality=args.modality)
        print(f"phantom {shape} at {spacing} mm ({args.orientation}, {args.modality}) written in "
              f"{time.perf_counter() - t0:.1f} s")
        cache = tmp / "jax-cache"
        rows = []
        for label in ("empty compilation cache", "warm compilation cache", "warm compilation cache (again)"):
            wall, peak, report = run_cli(tmp / "dicom", tmp / f"out-{len(rows)}", cache)
            rows.append((label, wall, peak, report["timings_s"], report.get("figures_process_peak_rss_mb")))
        if not args.no_other:
            # another patient: CT, axial, 120 x 400 x 448 at 2.0 x 0.7 x 0.7 mm, other noise seed
            other_mod = "CT" if args.modality == "MR" else "MR"
            vol2, _ = make_phantom(shape=(120, 400, 448), spacing=(2.0, 0.7, 0.7), orientation="axial",
                                   modality=other_mod, seed=1)
            write_dicom_series(vol2, tmp / "dicom-other", modality=other_mod)
            wall, peak, report = run_cli(tmp / "dicom-other", tmp / "out-other", cache)
            rows.append((f"other scan ({other_mod} axial), same cache", wall, peak, report["timings_s"],
                         report.get("figures_process_peak_rss_mb")))
        print(f"\n{'run':40} {'wall [s]':>9} {'peak RSS [MB]':>14} {'+ figure process [MB]':>22}")
        for label, wall, peak, _, fig_mb in rows:
            fig = "-" if fig_mb is None else f"{fig_mb:.0f} (sum {peak + fig_mb:.0f})"
            print(f"{label:40} {wall:9.1f} {peak:14.0f} {fig:>22}")
        for label, _, _, timings, _ in rows[2:]:
            print(f"\nstage timings, {label} [s]:")
            for k, v in timings.items():
                print(f"  {k:18} {v:8.2f}")
        print("\ntarget: <= 20 s wall from a cold process start, peak memory <= 2048 MB")


if __name__ == "__main__":
    main()
