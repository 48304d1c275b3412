"""Refine a NURBS surface for an h/p refinement study, checking that the geometry is unchanged.

    python examples/refine_hp_study.py [surface.json] [-o OUT_DIR] [--levels 4] [--degrees 2 3 4]

Without a file it uses an exact torus sector (a bent tube, like an aortic arch). For each
requested degree the surface is first elevated (k-refinement: elevate, then insert, so the new
knots keep C^{p-1}) and then h-refined into 1, 2, 4, ... elements per original element. Every
level is written as ``aortaiga.nurbs`` and its Bézier extraction as ``aortaiga.bezier``, and
the table printed here is the mesh data of the study (elements, functions, max deviation from
the input geometry in mm — round-off only).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from aortaiga.iga.files import read_nurbs, write_bezier, write_nurbs
from aortaiga.splines import bezier_extraction, refine, torus_sector


def max_deviation(a, b, n: int = 41) -> float:
    """Largest distance (mm) between two surfaces on the same parametric grid."""
    (u0, u1), (v0, v1) = a.domain
    U, V = np.meshgrid(np.linspace(u0, u1, n), np.linspace(v0, v1, n), indexing="ij")
    return float(np.max(np.linalg.norm(np.asarray(a(U, V)) - np.asarray(b(U, V)), axis=-1)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("surface", nargs="?", help="aortaiga.nurbs surface (default: exact torus sector)")
    ap.add_argument("-o", "--output", default="hp-study", help="output folder")
    ap.add_argument("--levels", type=int, default=4, help="h-levels: 1, 2, 4, ... 2**(levels-1) splits")
    ap.add_argument("--degrees", type=int, nargs="+", default=None, help="target degrees (default p..p+2)")
    args = ap.parse_args()

    base = read_nurbs(args.surface) if args.surface else torus_sector(60.0, 12.0, np.pi / 2)
    p0 = min(base.degrees)
    degrees = args.degrees or [p0, p0 + 1, p0 + 2]
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    print(f"{'degree':>6} {'split':>5} {'elements':>8} {'functions':>9} {'max dev [mm]':>13}  file")
    for p in degrees:
        if p < p0:
            print(f"skipping degree {p} < the input's {p0} (degree reduction is not exact)")
            continue
        elevated = refine(base, elevate=[p - d for d in base.degrees], order="k")
        for level in range(args.levels):
            n = 2**level
            spline = refine(elevated, h=n) if n > 1 else elevated
            ext = bezier_extraction(spline)
            name = out / f"surface_p{p}_h{n}.json"
            write_nurbs(name, spline)
            write_bezier(out / f"surface_p{p}_h{n}.bezier.json", ext)
            dev = max_deviation(base, spline)
            print(f"{p:>6} {n:>5} {ext.ien.shape[0]:>8} {ext.control_points.shape[0]:>9} {dev:>13.2e}  {name}")


if __name__ == "__main__":
    main()
