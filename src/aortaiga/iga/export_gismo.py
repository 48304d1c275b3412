"""G+Smo XML (read by ``gismo::gsFileData`` / pygismo ``gs.io.gsFileData``).

Written::

    <xml>
      <Geometry type="TensorNurbs2" id="k">            one per patch
        <Basis type="TensorNurbsBasis2">
          <Basis type="TensorBSplineBasis2">
            <Basis type="BSplineBasis" index="0"><KnotVector degree="p">U</KnotVector></Basis>
            <Basis type="BSplineBasis" index="1"><KnotVector degree="q">V</KnotVector></Basis>
          </Basis>
          <weights>w (u fastest)</weights>
        </Basis>
        <coefs geoDim="3">x y z per line (u fastest)</coefs>
      </Geometry>
      <MultiPatch parDim="2" id="m">
        <patches type="id_range">0 K-1</patches>
        <interfaces>p1 s1 p2 s2 0 1 0 1 ...</interfaces>     seams, same orientation
        <boundary>p s ...</boundary>                           open sides
      </MultiPatch>
    </xml>

* A periodic direction is cut into ``>= 3`` open ``C^0``-joined patches exactly as for MFEM
  (:mod:`aortaiga.iga.export_common`); each seam is an interface ``(a, east) - (a+1, west)``
  with the identity direction map and matching orientation (the format G+Smo itself writes:
  ``patch side patch side dirMap[2] dirOrientation[2]``).
* G+Smo side numbers: 1 west (``u`` start), 2 east (``u`` end), 3 south (``v`` start),
  4 north (``v`` end). The inlet (ascending end) is the south side of every patch, the outlet
  (descending end) the north side; both are listed in ``<boundary>`` and named in comments.
* Patches keep the source's parameters (knot values unchanged), so ``patch.eval([u, v])``
  equals the source surface at ``(u, v)``.
"""

from __future__ import annotations

import os
from pathlib import Path
from xml.sax.saxutils import escape

import numpy as np

from .._atomic import atomic_write_text
from .export_common import check_surface, export_options, split_into_patches

__all__ = ["gismo_xml_text", "write_gismo", "GISMO_SIDES"]

#: G+Smo boxSide numbers of the sides of a patch.
GISMO_SIDES = {"u_start": 1, "u_end": 2, "v_start": 3, "v_end": 4}


def _nums(values) -> str:
    return " ".join(f"{float(x):.17g}" for x in np.ravel(values))


def gismo_xml_text(spline, *, min_segments: int = 3) -> str:
    """The G+Smo XML of a NURBS surface (module docstring).

    Raises:
        ExportError: not a NURBS surface in 3-D, or ``min_segments < 3``.
    """
    check_surface(spline, "the G+Smo exporter")
    grid = split_into_patches(spline, min_segments=min_segments)
    mu, mv = grid.shape
    flat = grid.flat()
    out = ['<?xml version="1.0" encoding="UTF-8"?>',
           "<!-- written by aortaiga: NURBS surface in 3-D, units as in the source -->",
           "<xml>"]
    for k, patch in enumerate(flat):
        (U, V), (p, q) = patch.knots, patch.degrees
        nu, nv = patch.shape
        # u fastest: transpose (n_u, n_v) -> (n_v, n_u) before flattening
        w = patch.weights.T.ravel()
        coefs = patch.control_points.transpose(1, 0, 2).reshape(-1, 3)
        out += [
            f'  <Geometry type="TensorNurbs2" id="{k}">',
            '    <Basis type="TensorNurbsBasis2">',
            '      <Basis type="TensorBSplineBasis2">',
            f'        <Basis type="BSplineBasis" index="0"><KnotVector degree="{p}">{_nums(U)}'
            "</KnotVector></Basis>",
            f'        <Basis type="BSplineBasis" index="1"><KnotVector degree="{q}">{_nums(V)}'
            "</KnotVector></Basis>",
            "      </Basis>",
            f"      <weights>{_nums(w)}</weights>",
            "    </Basis>",
            '    <coefs geoDim="3">',
        ]
        out += [f"      {_nums(c)}" for c in coefs]
        out += ["    </coefs>", "  </Geometry>"]

    def pid(a: int, b: int) -> int:
        return (a % mu) + mu * (b % mv)

    interfaces, boundary = [], []
    for b in range(mv):
        for a in range(mu):
            if a + 1 < mu or grid.periodic[0]:
                interfaces.append((pid(a, b), GISMO_SIDES["u_end"], pid(a + 1, b), GISMO_SIDES["u_start"]))
            if b + 1 < mv or grid.periodic[1]:
                interfaces.append((pid(a, b), GISMO_SIDES["v_end"], pid(a, b + 1), GISMO_SIDES["v_start"]))
    named = []
    if not grid.periodic[1]:
        named.append(("inlet (v start)", [(pid(a, 0), GISMO_SIDES["v_start"]) for a in range(mu)]))
        named.append(("outlet (v end)", [(pid(a, mv - 1), GISMO_SIDES["v_end"]) for a in range(mu)]))
    if not grid.periodic[0]:
        named.append(("u start", [(pid(0, b), GISMO_SIDES["u_start"]) for b in range(mv)]))
        named.append(("u end", [(pid(mu - 1, b), GISMO_SIDES["u_end"]) for b in range(mv)]))
    for _, sides in named:
        boundary += sides
    n = len(flat)
    out.append(f'  <MultiPatch parDim="2" id="{n}">')
    out.append(f'    <patches type="id_range">0 {n - 1}</patches>')
    if interfaces:
        out.append("    <interfaces>")
        out += [f"      {a} {sa} {b} {sb} 0 1 0 1" for a, sa, b, sb in interfaces]
        out.append("    </interfaces>")
    if boundary:
        for name, sides in named:
            out.append(f"    <!-- {escape(name)}: " + ", ".join(f"patch {a} side {s}" for a, s in sides) + " -->")
        out.append("    <boundary>")
        out += [f"      {a} {s}" for a, s in boundary]
        out.append("    </boundary>")
    out += ["  </MultiPatch>", "</xml>"]
    return "\n".join(out) + "\n"


@export_options("min_segments")
def write_gismo(spline, path: str | os.PathLike, *, min_segments: int = 3) -> Path:
    """Write :func:`gismo_xml_text` to ``path`` atomically; returns the path."""
    return atomic_write_text(path, gismo_xml_text(spline, min_segments=min_segments))
