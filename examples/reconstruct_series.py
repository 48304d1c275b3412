"""Reconstruct a DICOM series into an analysis-ready NURBS surface, from Python.

    python examples/reconstruct_series.py DICOM_DIR OUT_DIR [--seed X Y Z]

Without arguments it writes the synthetic CT phantom (acquired coronally, anisotropic voxels)
as a DICOM series and reconstructs that, comparing the result with the phantom's analytic
truth. The same as ``aortaiga reconstruct``; this shows the objects behind the files.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from aortaiga.pipeline import reconstruct


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dicom_dir", nargs="?")
    ap.add_argument("out_dir", nargs="?", default="reconstruction")
    ap.add_argument("--seed", type=float, nargs=3, default=None, help="LPS mm inside the descending aorta")
    args = ap.parse_args()
    truth = None
    dicom_dir = args.dicom_dir
    if dicom_dir is None:
        from aortaiga.imaging.dicom_write import write_dicom_series
        from aortaiga.imaging.phantom import make_phantom

        vol, truth = make_phantom(shape=(150, 120, 150), spacing=(1.6, 2.2, 1.6), orientation="coronal",
                                  modality="CT", seed=4)
        dicom_dir = Path(tempfile.mkdtemp()) / "ct-phantom"
        write_dicom_series(vol, dicom_dir, modality="CT")
        print(f"wrote a coronal CT phantom to {dicom_dir}")
    res = reconstruct(dicom_dir, args.out_dir, seed_lps=args.seed, truth=truth, progress=print)
    surface = res.surface
    print(res.summary())
    print(f"surface: degrees {surface.degrees}, periodic {surface.periodic}, control net {surface.shape}")
    print(f"centerline: {res.centerline.length_mm:.1f} mm; sections: {len(res.sections)}")
    seg = np.asarray(res.sections.segments)
    for name in ("ascending", "arch", "descending"):
        sel = seg == name
        if sel.any():
            print(f"  {name:10s} d_max {res.sections.d_max_mm[sel].mean():5.1f} mm over {sel.sum()} sections")


if __name__ == "__main__":
    main()
