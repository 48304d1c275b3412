"""Poisson on the solid lumen in MFEM: the optimal rates under uniform refinement.

The O-grid (``aortaiga.iga.solid_lumen``) of an exact torus sector (a bent tube: R 40 mm, r 10 mm,
90 degrees, two arcs along), or with ``--shape phantom`` of the demo's phantom aorta
(reconstructed from its DICOM series, the surface refitted coarsely: 72 elements), is written as
an MFEM NURBS mesh, degree-elevated by MFEM to ``p`` and refined uniformly by MFEM;
``-Lap u + u = f`` with the exact normal flux as Neumann data (``u = sin(0.02 x + 0.3)
cos(0.015 y) exp(0.01 z)``, x in mm) is solved at each level (``--solver direct``: scipy's LU;
``cg``: MFEM's CG with Jacobi to 1e-13), and the L2 and H1-seminorm errors and their rates are
printed.

    python examples/poisson_on_solid_lumen.py --degree 2 --levels 4                  # ~15 s
    python examples/poisson_on_solid_lumen.py --degree 3 --levels 5 --solver cg      # 61 309 dofs
    python examples/poisson_on_solid_lumen.py --shape phantom --degree 3 --levels 4 --solver cg

Measured (docs/volumes.md): bent tube p = 2, last rates 3.08 / 2.08; p = 3, 4.09 / 3.04;
phantom aorta p = 3 (four levels) 4.01 / 3.02; p = 2 (six levels, 2 509 584 dofs, 13 GB) 3.11 / 2.04.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # mfem_support


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--degree", type=int, default=2)
    ap.add_argument("--levels", type=int, default=4)
    ap.add_argument("--shape", choices=["tube", "phantom"], default="tube")
    ap.add_argument("--solver", choices=["direct", "cg"], default="direct")
    args = ap.parse_args(argv)

    import mfem.ser as mfem
    import mfem_support

    from aortaiga.iga import SolidOptions, export, solid_lumen
    from aortaiga.splines import construct

    with tempfile.TemporaryDirectory() as tmp:
        if args.shape == "phantom":
            solid = mfem_support.phantom_aorta_solid(Path(tmp))
        else:
            tube = construct.torus_sector(40.0, 10.0, np.pi / 2, periodic=True, n_arcs=(4, 2))
            solid = solid_lumen(tube, SolidOptions(radial_elements=1))
        mesh = mfem.Mesh(str(export(solid, "mfem", Path(tmp) / "solid.mesh")), 1, 1)
    if args.degree > 2:
        mesh.DegreeElevate(args.degree - 2)
    coefficients = mfem_support._poisson_coefficients()
    errors = []
    print(f"{'level':>5} {'dofs':>8} {'L2 error':>12} {'H1 error':>12} {'L2 rate':>8} {'H1 rate':>8} {'s':>7}")
    for level in range(args.levels):
        if level:
            mesh.UniformRefinement()
        t = time.perf_counter()
        l2, h1, dofs = mfem_support.solve_neumann_poisson(mesh, args.degree, coefficients, args.solver)
        rates = ("", "") if not errors else (f"{np.log2(errors[-1][0] / l2):.3f}", f"{np.log2(errors[-1][1] / h1):.3f}")
        errors.append((l2, h1))
        print(f"{level:>5} {dofs:>8} {l2:>12.4e} {h1:>12.4e} {rates[0]:>8} {rates[1]:>8} {time.perf_counter() - t:>7.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
