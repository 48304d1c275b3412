"""Benchmark: tracking + marching cubes on a scanner-sized volume (issue 4: 512 x 416 x 96
within 10 s on 2 cores).

Renders the project's phantom at 96 x 416 x 512 voxels (2.5 x 0.8 x 0.8 mm; rendering is not
timed), then times, in the same run:

* ``aortaiga``: :func:`aortaiga.imaging.track_aorta` from the truth's seed + sub-voxel
  :func:`aortaiga.imaging.lumen_surface` on the result;
* ``peer`` (scikit-image/scipy, what the reference does): a global threshold at the same lumen
  level, 3D connected component of the seed (:func:`scipy.ndimage.label`) and
  :func:`skimage.measure.marching_cubes` on the binary mask.

Prints wall times, the ratio, and the quality of each (Dice on the evaluated path, mask voxels
outside the aorta) so the speed is not bought with leaks.

Usage: ``python benchmarks/bench_tracking.py [--repeat N] [--modality MR|CT]``
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--modality", default="MR")
    ap.add_argument("--shape", type=int, nargs=3, default=(96, 416, 512))
    ap.add_argument("--spacing", type=float, nargs=3, default=(2.5, 0.8, 0.8))
    args = ap.parse_args()

    from scipy import ndimage
    from skimage.measure import marching_cubes

    from aortaiga.imaging.phantom import LABELS, make_phantom
    from aortaiga.imaging.surface import lumen_surface
    from aortaiga.imaging.track import track_aorta

    t0 = time.perf_counter()
    vol, truth = make_phantom(shape=tuple(args.shape), spacing=tuple(args.spacing), modality=args.modality)
    print(f"phantom {vol.shape} at {tuple(args.spacing)} mm, {args.modality}: rendered in "
          f"{time.perf_counter() - t0:.1f} s (not timed); cores available: {os.cpu_count()}")

    def ours():
        res = track_aorta(vol, seed_lps=truth.seed_lps)
        v, f = lumen_surface(vol, res.mask, level=res.lumen_level)
        return res.mask, v, f, res.lumen_level

    def peer(level):
        mask = vol.array >= level
        lab, _ = ndimage.label(mask)
        k = tuple(np.rint(truth.seed_index).astype(int))
        mask = lab == lab[k]
        v, f, _, _ = marching_cubes(mask.astype(np.float32), 0.5)
        return mask, v, f

    def quality(mask):
        t = truth.path_mask
        idx = np.argwhere(mask)
        _, s, _ = truth.closest(vol.index_to_lps(idx.astype(np.float64)))
        on = np.zeros(mask.shape, bool)
        on[tuple(idx[truth.in_path(s)].T)] = True
        dice = 2 * np.sum(on & t) / (on.sum() + t.sum())
        outside = int(np.sum(mask & ~np.isin(truth.labels, [LABELS["aorta"], LABELS["vessel_wall"]])))
        return dice, outside

    times_ours, times_peer, cpu_ours, cpu_peer = [], [], [], []
    level = None
    for _ in range(args.repeat):
        t, c = time.perf_counter(), time.process_time()
        m_ours, v, f, level = ours()
        times_ours.append(time.perf_counter() - t)
        cpu_ours.append(time.process_time() - c)
        t, c = time.perf_counter(), time.process_time()
        m_peer, vp, fp = peer(level)
        times_peer.append(time.perf_counter() - t)
        cpu_peer.append(time.process_time() - c)
    to, tp = min(times_ours), min(times_peer)
    # CPU seconds of this process: the wall time on an otherwise idle machine (the pipeline is
    # single-threaded), whatever else runs on the machine now.
    try:
        load = os.getloadavg()[0]
    except OSError:
        load = float("nan")
    print(f"load average {load:.1f} on {os.cpu_count()} cores during the run")
    d_o, out_o = quality(m_ours)
    d_p, out_p = quality(m_peer)
    print(f"aortaiga track+surface: best {to:.2f} s wall, {min(cpu_ours):.2f} s CPU "
          f"(runs {', '.join(f'{x:.2f}' for x in times_ours)}); "
          f"{len(f)} faces; Dice(path) {d_o:.4f}; voxels outside the aorta {out_o}")
    print(f"peer threshold+label+MC: best {tp:.2f} s wall, {min(cpu_peer):.2f} s CPU; {len(fp)} faces; Dice(path) {d_p:.4f}; "
          f"voxels outside the aorta {out_p}")
    print(f"ratio aortaiga / peer: {to / tp:.2f} wall, {min(cpu_ours) / min(cpu_peer):.2f} CPU; "
          f"target <= 10 s: {'met' if to <= 10 else 'NOT met'} (wall), {'met' if min(cpu_ours) <= 10 else 'NOT met'} (CPU)")


if __name__ == "__main__":
    main()
