"""Fit the lofted NURBS surface to the image itself: the loss, its gradient, the result.

    python examples/fit_surface_to_image.py [OUT.png]

The analytic MR phantom (a DICOM-free volume in LPS mm) is reconstructed as usual; then
:func:`aortaiga.fitting.refine_problem` poses the fit of the surface's control points to the
image's lumen edge and :func:`aortaiga.fitting.refine_to_image` solves it. The script prints
the loss at the lofted surface and along the negative gradient (``jax.grad`` through the
trilinear image sampling and the spline evaluation), checks one gradient entry against central
finite differences, and compares the lofted and the refined surface with the phantom's truth
(median / p95 distance per segment). With matplotlib it draws one cross-section of the image
with both surfaces' curves in it and the two distance histograms (``OUT.png``, default
``fit_surface_to_image.png``).
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import equinox as eqx
import jax
import numpy as np

from aortaiga.fitting import refine_problem, refine_to_image
from aortaiga.imaging import lumen_image, write_nifti
from aortaiga.imaging.phantom import make_phantom
from aortaiga.pipeline import reconstruct
from aortaiga.splines.host import evaluate_host


def distances(truth, surface, n_u=96, n_v=400):
    (u0, u1), (v0, v1) = surface.domain
    U, V = np.meshgrid(np.linspace(u0, u1, n_u, endpoint=False), np.linspace(v0, v1, n_v), indexing="ij")
    d, s, _ = truth.closest(np.asarray(evaluate_host(surface, U, V)).reshape(-1, 3))
    return np.abs(d[truth.in_path(s)])


def main(out_png: str = "fit_surface_to_image.png") -> None:
    volume, truth = make_phantom(modality="MR", seed=0)
    with tempfile.TemporaryDirectory() as tmp:
        write_nifti(volume, Path(tmp) / "mr.nii.gz")
        lofted = reconstruct(Path(tmp) / "mr.nii.gz", Path(tmp) / "out", figures=False).surface
    (u0, u1), (v0, v1) = lofted.domain
    grid = np.meshgrid(np.linspace(u0, u1, 24), np.linspace(v0, v1, 24))
    image = lumen_image(volume, np.asarray(evaluate_host(lofted, *grid)).reshape(-1, 3))

    problem, _ = refine_problem(lofted, image)
    loss = eqx.filter_jit(lambda q, a: q.loss(a))
    a0 = np.zeros(problem.start.shape[:2])
    g = np.asarray(jax.grad(problem.loss)(a0))
    print(f"loss at the lofted surface {float(loss(problem, a0)):.1f}; |grad| {np.linalg.norm(g):.1f} per mm")
    for step in (1e-5, 1e-4):
        print(f"  along -grad, {step:g} x grad: loss {float(loss(problem, -step * g)):.1f}")
    i, j = np.unravel_index(np.argmax(np.abs(g)), g.shape)
    e = np.zeros_like(a0)
    e[i, j] = 1e-5
    fd = (float(loss(problem, a0 + e)) - float(loss(problem, a0 - e))) / 2e-5
    print(f"  d loss / d a[{i},{j}]: jax.grad {g[i, j]:.6f}, central differences {fd:.6f}")

    result = refine_to_image(lofted, image)
    rep = result.report
    print(f"refined in {sum(rep.steps)} Levenberg-Marquardt steps ({rep.seconds:.1f} s): edge offset "
          f"{rep.edge_offset_before_mm:.3f} -> {rep.edge_offset_after_mm:.3f} mm, min |Su x Sv| / median "
          f"{rep.min_jacobian_relative:.2f}")
    d0, d1 = distances(truth, lofted), distances(truth, result.surface)
    print(f"distance to the truth: median {np.median(d0):.3f} -> {np.median(d1):.3f} mm, "
          f"p95 {np.percentile(d0, 95):.3f} -> {np.percentile(d1, 95):.3f} mm")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(11, 4.5))
    # one cross-section: the image's axial slice through the descending aorta's middle
    k = volume.shape[0] // 3
    ax0.imshow(volume.array[k], cmap="gray", origin="upper")
    for surf, colour, label in ((lofted, "tab:blue", "lofted"), (result.surface, "tab:orange", "refined")):
        U, V = np.meshgrid(np.linspace(u0, u1, 400), np.linspace(v0, v1, 800), indexing="ij")
        P = np.asarray(evaluate_host(surf, U, V)).reshape(-1, 3)
        idx = volume.lps_to_index(P)
        near = np.abs(idx[:, 0] - k) < 0.05
        ax0.plot(idx[near, 2], idx[near, 1], ".", ms=1, color=colour, label=label)
    ax0.set_title(f"slice {k}: surface curves")
    ax0.legend(markerscale=10)
    bins = np.linspace(0, np.percentile(d0, 99), 60)
    ax1.hist(d0, bins, alpha=0.6, label="lofted")
    ax1.hist(d1, bins, alpha=0.6, label="refined to the image")
    ax1.set_xlabel("distance to the phantom's true wall (mm)")
    ax1.legend()
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    print(f"wrote {out_png}")


if __name__ == "__main__":
    main(*sys.argv[1:])
