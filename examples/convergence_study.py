"""h- and p-refinement sweeps of a Laplace–Beltrami problem on a NURBS surface, solved by MFEM.

The surface (default: the demo aorta reconstructed by ``aortaiga demo``; or any
``aortaiga.nurbs`` surface given with ``--surface``) is exported with
:func:`aortaiga.iga.export.export` (MFEM NURBS mesh, periodic direction cut into C0-joined
patches), refined exactly with :mod:`aortaiga.splines.refine` (h: every element split in 2, 4,
8...; p: degree raised 1, 2, 3...), loaded by PyMFEM and solved for

    -Lap_G u + u = f,   f(x) = sin(x / 17) cos(y / 23) + z / 40   (x in mm),

with natural boundary conditions. There is no closed-form solution on an anatomical surface, so
the measure of convergence is the energy ``J_h = -1/2 (f, u_h)``: it decreases monotonically to
``J`` and ``J_h - J ~ h^(2p)``; the plot shows ``J_h - J_ref`` (``J_ref`` from the finest run)
against the element size ``h = sqrt(area / elements)``. It also prints MFEM's surface area
against ours.

    python examples/convergence_study.py [--surface FILE] [--out DIR]

Writes ``DIR/convergence.png`` and ``DIR/convergence.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
from pathlib import Path

import numpy as np


def _surface(path: str | None, out: Path):
    from aortaiga.iga.files import read_nurbs

    if path:
        return read_nurbs(path), str(path)
    from aortaiga import pipeline

    demo_dir = out / "demo"
    print(f"no --surface given: reconstructing the demo aorta into {demo_dir} (a few minutes)")
    pipeline.demo(demo_dir)
    return read_nurbs(demo_dir / "surface.json"), str(demo_dir / "surface.json")


def _solve(spline, workdir: Path, tag: str):
    import mfem.ser as mfem

    from aortaiga.iga.export import export

    mesh = mfem.Mesh(str(export(spline, "mfem", workdir / f"{tag}.mesh")), 1, 1)

    class F(mfem.PyCoefficient):
        def EvalValue(self, x):
            return math.sin(x[0] / 17.0) * math.cos(x[1] / 23.0) + x[2] / 40.0

    p = max(spline.degrees)
    fes = mfem.FiniteElementSpace(mesh, mfem.NURBSFECollection(p))
    f = F()
    b = mfem.LinearForm(fes)
    b.AddDomainIntegrator(mfem.DomainLFIntegrator(f))
    b.Assemble()
    x = mfem.GridFunction(fes)
    x.Assign(0.0)
    a = mfem.BilinearForm(fes)
    one = mfem.ConstantCoefficient(1.0)
    a.AddDomainIntegrator(mfem.DiffusionIntegrator(one))
    a.AddDomainIntegrator(mfem.MassIntegrator(one))
    a.Assemble()
    A, B, X = mfem.OperatorPtr(), mfem.Vector(), mfem.Vector()
    a.FormLinearSystem(mfem.intArray(), x, b, A, X, B)
    AA = mfem.OperatorHandle2SparseMatrix(A)
    mfem.PCG(AA, mfem.GSSmoother(AA), B, X, -1, 20000, 1e-28, 0.0)
    a.RecoverFEMSolution(X, b, x)
    area = 0.0
    for e in range(mesh.GetNE()):
        T = mesh.GetElementTransformation(e)
        ir = mfem.IntRules.Get(mesh.GetElementBaseGeometry(e), 2 * p + 12)
        for i in range(ir.GetNPoints()):
            ip = ir.IntPoint(i)
            T.SetIntPoint(ip)
            area += ip.weight * T.Weight()
    energy = -0.5 * float(np.dot(b.GetDataArray(), x.GetDataArray()))
    return {"elements": mesh.GetNE(), "dofs": fes.GetNDofs(), "energy": energy, "area": area,
            "h": math.sqrt(area / mesh.GetNE()), "degree": p}


def _our_area(spline, n_gauss: int = 12) -> float:
    """Area by Gauss-Legendre on the Bézier elements (aortaiga's extraction and Bernstein basis)."""
    from aortaiga.iga.export_common import bezier_data
    from aortaiga.splines.bezier import bernstein

    ex = bezier_data(spline)
    p, q = ex.degrees
    g, gw = np.polynomial.legendre.leggauss(n_gauss)
    t = (g + 1) / 2
    Bu, Bv = np.asarray(bernstein(p, t, 1)), np.asarray(bernstein(q, t, 1))
    pts, wts = ex.bezier_points()
    hom = np.concatenate([pts * wts[..., None], wts[..., None]], -1).reshape(len(wts), q + 1, p + 1, 4)
    H = np.einsum("ai,bj,ejik->eabk", Bu[0], Bv[0], hom)
    Hu = np.einsum("ai,bj,ejik->eabk", Bu[1], Bv[0], hom)
    Hv = np.einsum("ai,bj,ejik->eabk", Bu[0], Bv[1], hom)
    X = H[..., :3] / H[..., 3:]
    Xu = (Hu[..., :3] - Hu[..., 3:] * X) / H[..., 3:]
    Xv = (Hv[..., :3] - Hv[..., 3:] * X) / H[..., 3:]
    J = np.linalg.norm(np.cross(Xu, Xv), axis=-1)
    return float(np.einsum("eab,a,b->", J, gw / 2, gw / 2))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--surface", help="aortaiga.nurbs surface (default: the demo aorta)")
    ap.add_argument("--out", default="convergence-out", help="output folder")
    ap.add_argument("--levels", type=int, default=3, help="refinement levels per sweep")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    from aortaiga.splines.refine import h_refine, refine

    spline, source = _surface(args.surface, out)
    # both directions at least quadratic: MFEM's NURBS space uses one degree per mesh
    base_degree = max(spline.degrees)
    spline = refine(spline, elevate=[base_degree - d for d in spline.degrees])
    print(f"surface {source}: degrees {spline.degrees}, net {spline.shape}")
    ours = _our_area(spline)
    results = {"source": source, "our_area": ours, "h": [], "p": []}
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        for level in range(args.levels + 1):  # h-sweep at the surface's degree
            s = h_refine(spline, 2**level) if level else spline
            r = _solve(s, work, f"h{level}")
            results["h"].append(r)
            print(f"h-sweep level {level}: {r}")
        for t in range(args.levels + 1):  # p-sweep on the once-refined mesh
            s = refine(h_refine(spline, 2), elevate=[t, t]) if t else h_refine(spline, 2)
            r = _solve(s, work, f"p{t}")
            results["p"].append(r)
            print(f"p-sweep +{t}: {r}")
    mfem_area = results["h"][0]["area"]
    print(f"surface area: ours {ours!r} mm^2, MFEM {mfem_area!r} mm^2, "
          f"relative difference {abs(mfem_area / ours - 1):.2e}")
    (out / "convergence.json").write_text(json.dumps(results, indent=1))

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    for key, axis, xlabel in (("h", ax[0], "element size h (mm)"), ("p", ax[1], "degrees of freedom")):
        runs = results[key]
        ref = min(r["energy"] for r in results["h"] + results["p"])
        e = np.array([r["energy"] - ref for r in runs[:-1]])
        x = np.array([r["h"] if key == "h" else r["dofs"] for r in runs[:-1]])
        axis.loglog(x, np.maximum(e, 1e-300), "o-")
        axis.set_xlabel(xlabel)
        axis.set_ylabel("J_h - J_ref")
        axis.set_title(f"{key}-refinement (MFEM, degree {runs[0]['degree']}{'+' if key == 'p' else ''})")
        axis.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "convergence.png", dpi=120)
    print(f"wrote {out / 'convergence.png'} and {out / 'convergence.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
