"""Where the tracked mask leaks into a branch, the ventricle or the pulmonary artery on the
label-driven cases (issue 15's "no leak beyond 2 mm" target): per case, the leaked voxels by
structure, by where along the tracked path they lie (the root end, the distal end, near a
branch ostium, elsewhere), whether the plane test or the hole filling put them in, and how far
beyond the aortic wall they are.

Runs only the tracker (no NURBS stages) on the phantom in memory::

    PYTHONPATH=src python benchmarks/diag_leaks.py --cases 0:CT:medium 1:MR:medium --seeds label auto
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


def _capture_build_mask():
    """Patch the tracker's build_mask to keep its inputs (the planes) of the last call."""
    import aortaiga.imaging.track as track

    seen = {}
    orig = track.build_mask

    def wrapped(vol, image, planes, margin_mm, smoothing_mm=0.0):
        seen.update(vol=vol, image=image, planes=planes, margin_mm=margin_mm, smoothing_mm=smoothing_mm)
        return orig(vol, image, planes, margin_mm, smoothing_mm)

    track.build_mask = wrapped
    return seen


def _per_voxel(vol, planes, margin_mm, pts):
    """For LPS points: the nearest plane index (the mask's densified centreline rounded to its
    plane), the signed distance along that plane's normal, and the radius beyond its profile."""
    from scipy.spatial import cKDTree

    from aortaiga.imaging._track_mask import tube_position

    C = np.array([p.centre for p in planes])
    T = np.array([p.normal for p in planes])
    U = np.array([p.sec.u for p in planes])
    R = np.array([p.sec.profile for p in planes])
    seg = np.linalg.norm(np.diff(C, axis=0), axis=1)
    fine = 0.25 * float(np.min(vol.spacing))
    I, F = [], []
    for i in range(len(C) - 1):
        m = max(1, int(np.ceil(seg[i] / fine)))
        I.append(np.full(m, i))
        F.append(np.arange(m) / m)
    I.append([len(C) - 1])
    F.append([0.0])
    I, F = np.concatenate(I).astype(int), np.concatenate(F)
    J = np.minimum(I + 1, len(C) - 1)

    def lerp(A):
        return (1 - F)[:, None] * A[I] + F[:, None] * A[J]

    Cd, Td, Ud, Rd = lerp(C), lerp(T), lerp(U), lerp(R)
    Td /= np.linalg.norm(Td, axis=1, keepdims=True)
    Ud -= np.sum(Ud * Td, axis=1, keepdims=True) * Td
    Ud /= np.linalg.norm(Ud, axis=1, keepdims=True)
    Wd = np.cross(Td, Ud)
    _, j = cKDTree(Cd).query(pts)
    along, rho, r_th = tube_position(pts, (Cd, Td, Ud, Wd, Rd), j)  # the mask's own rule
    s_path = np.concatenate([[0.0], np.cumsum(seg)])
    s_d = (1 - F) * s_path[I] + F * s_path[J]
    return dict(plane=np.rint(I[j] + F[j]).astype(int), along=along, beyond=rho - r_th - margin_mm,
                s=s_d[j], rmax=Rd[j].max(axis=1), r_th=r_th, rho=rho)


def diagnose(vol, truth, seed_how: str) -> dict:
    from scipy import ndimage

    from aortaiga.imaging.reformat import to_axial
    from aortaiga.imaging.seed import find_descending_aorta_seed
    from aortaiga.imaging.track import track_aorta

    seen = _capture_build_mask()
    ax = to_axial(vol)
    seed = truth.seed_lps if seed_how == "label" else find_descending_aorta_seed(ax)
    t0 = time.perf_counter()
    res = track_aorta(vol, seed_lps=seed, axial=ax)
    t_track = time.perf_counter() - t0
    mask = res.mask_axial
    aff = res.volume.affine
    vox = abs(float(np.linalg.det(aff[:3, :3])))
    idx = np.argwhere(mask)
    pts = idx @ aff[:3, :3].T + aff[:3, 3]
    kind = truth.structure_outside_aorta(pts, 2.0)
    leak = kind != ""
    excess = truth.anatomy.proper.excess(truth.warp(pts[leak]))
    planes = seen["planes"]
    info = _per_voxel(seen["vol"], planes, seen["margin_mm"], pts[leak])
    n = len(planes)
    # which leaked voxels the hole filling added (outside every plane's profile + margin, or
    # beyond an end plane)
    by_fill = info["beyond"] > 1e-6
    # where: near the root end (first 2 planes' reach), the distal end, a branch ostium, else
    s_tot = info["s"].max() if len(info["s"]) else 0.0
    path = np.array([p.centre for p in planes])
    s_path = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    r0 = float(np.max(planes[0].sec.profile))
    ost = np.array([b.origin for b in truth.branches]) if truth.branches else np.zeros((0, 3))
    rows = []
    where = np.full(leak.sum(), "elsewhere", dtype=object)
    where[info["s"] <= s_path[0] + 2 * r0] = "root end"
    where[info["s"] >= s_path[-1] - 2 * float(np.max(planes[-1].sec.profile))] = "distal end"
    if len(ost):
        dost = np.min(np.linalg.norm(pts[leak][:, None, :] - ost[None], axis=2), axis=1)
        near = (dost <= 2.5 * np.array([b.diameter_mm for b in truth.branches]).max()) & (where == "elsewhere")
        where[near] = "branch ostia"
    for k in ("branch", "ventricle", "heart", "pulmonary_artery"):
        for w in ("root end", "branch ostia", "elsewhere", "distal end"):
            sel = (kind[leak] == k) & (where == w)
            if not sel.any():
                continue
            rows.append(dict(structure=k, where=w, mm3=round(float(sel.sum() * vox), 1),
                             by_fill_mm3=round(float((sel & by_fill).sum() * vox), 1),
                             excess_mm_med=round(float(np.median(excess[sel])), 2),
                             excess_mm_max=round(float(np.max(excess[sel])), 2),
                             along_mm_med=round(float(np.median(info["along"][sel])), 2),
                             planes=sorted(set(np.unique(info["plane"][sel]).tolist()))[:12],
                             s_mm=[round(float(np.min(info["s"][sel])), 1), round(float(np.max(info["s"][sel])), 1)],
                             rho_minus_rmax_med=round(float(np.median(info["rho"][sel] - info["rmax"][sel])), 2)))
    return dict(seed=seed_how, planes=n, path_mm=round(float(s_path[-1]), 1), stops=list(res.stop_reasons),
                voxel_mm3=round(vox, 3), spacing=[round(float(x), 3) for x in res.volume.spacing],
                track_s=round(t_track, 1), root_r0=round(r0, 2),
                ostia_found=[(o.name, round(float(o.s_mm), 1), round(float(o.diameter_mm), 1)) for o in res.branch_ostia],
                leak_mm3={k: round(float(np.count_nonzero(kind == k) * vox), 1) for k in ("branch", "ventricle", "heart", "pulmonary_artery")},
                rows=rows)


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--cases", nargs="+", default=["0:CT:medium"], help="shape:modality:resolution")
    ap.add_argument("--seeds", nargs="+", default=["label", "auto"])
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    from aortaiga.imaging.label_model import load_label_anatomy
    from aortaiga.imaging.label_phantom import RESOLUTIONS, default_label_files, make_label_phantom

    files = default_label_files()
    anat = load_label_anatomy(str(files[0]), str(files[1]))
    orient = {"CT": ("axial", "axial", "oblique"), "MR": ("coronal", "axial", "oblique")}
    out = []
    for c in args.cases:
        shape, mod, res = c.split(":")
        shape = int(shape)
        t0 = time.perf_counter()
        vol, truth = make_label_phantom(anat, modality=mod, spacing=RESOLUTIONS[res],
                                        orientation=orient[mod][shape % 3], seed=shape)
        t_r = time.perf_counter() - t0
        for how in args.seeds:
            try:
                d = diagnose(vol, truth, how)
            except Exception as exc:  # noqa: BLE001
                d = dict(seed=how, error=f"{type(exc).__name__}: {exc}")
            d = dict(case=c, render_s=round(t_r, 1)) | d
            print(json.dumps(d), flush=True)
            out.append(d)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
