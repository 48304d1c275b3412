"""Bézier-extraction text file of Scott, Borden, Verhoosel, Sederberg & Hughes (2011),
"Isogeometric finite element data structures based on Bézier extraction of T-splines",
IJNME 88:126-156 (the ``.iga`` format of the T-spline plug-in), for surfaces.

Layout written (one token per field, blank-separated, ``#`` starts a comment line)::

    type surface
    nodeN N
    elemN E
    node x y z w                         # N lines: global control points (Cartesian) and weights
    belem nshl p q                       # E blocks: nshl = (p+1)(q+1) functions on the element
    i_1 ... i_nshl                       #   their global node indices (0-based)
    C[1][1] ... C[1][nshl]               #   nshl rows of the extraction operator C^e:
    ...                                  #   N^e_a = sum_b C^e[a][b] B_b (row a = function i_a)
    set n name side e_1 s_1 ... e_n s_n  # element sides on a named boundary

* Local orders: functions and Bernstein polynomials ``B_b`` (on the element's own parameter
  box mapped to ``[0, 1]^2``) are numbered ``u`` fastest, ``a = i + (p+1) j``.
* The rational basis is ``R_a = w_a N_a / sum_b w_b N_b`` with the node weights.
* A periodic direction stays periodic: the IEN of the elements next to the seam names the same
  global functions on both sides (duplicated control points are one node), so the basis stays
  ``C^{p-1}`` across the seam (no cut, unlike the MFEM/G+Smo/Kratos exports).
* Sides: 0 = ``v``-start, 1 = ``u``-end, 2 = ``v``-end, 3 = ``u``-start (counter-clockwise).
  Sets ``inlet`` (v-start: the ascending end of an aorta) and ``outlet`` (v-end) are written
  for an open ``v``; ``u_start`` / ``u_end`` for an open ``u``.
* Numbers are written with 17 significant digits (round-trip exact in float64).

:func:`write_bezier_json` writes the same data as an ``aortaiga.bezier`` JSON v1 file (with
:func:`aortaiga.iga.files.write_bezier`).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .._atomic import atomic_write_text
from .export_common import BezierData, bezier_data, check_surface, export_options

__all__ = ["iga_text", "write_iga", "write_bezier_json", "boundary_sides"]

SIDES = {"v_start": 0, "u_end": 1, "v_end": 2, "u_start": 3}


def _num(x: float) -> str:
    return f"{float(x):.17g}"


def boundary_sides(ex: BezierData) -> dict[str, list[tuple[int, int]]]:
    """Named boundary sets as lists of ``(element, side)``: ``inlet``/``outlet`` on the
    ``v``-start/``v``-end edges (if ``v`` is open) and ``u_start``/``u_end`` (if ``u`` is open)."""
    nu, nv = ex.grid_shape
    iu, iv = ex.element_grid[:, 0], ex.element_grid[:, 1]
    sets: dict[str, list[tuple[int, int]]] = {}
    if not ex.periodic[1]:
        sets["inlet"] = [(int(e), SIDES["v_start"]) for e in np.flatnonzero(iv == 0)]
        sets["outlet"] = [(int(e), SIDES["v_end"]) for e in np.flatnonzero(iv == nv - 1)]
    if not ex.periodic[0]:
        sets["u_start"] = [(int(e), SIDES["u_start"]) for e in np.flatnonzero(iu == 0)]
        sets["u_end"] = [(int(e), SIDES["u_end"]) for e in np.flatnonzero(iu == nu - 1)]
    return sets


def iga_text(spline) -> str:
    """The Scott et al. (2011) Bézier-extraction text of a surface (module docstring).

    Raises:
        ExportError: not a NURBS surface in 3-D.
    """
    check_surface(spline, "the iga exporter")
    ex = bezier_data(spline)
    p, q = ex.degrees
    nshl = (p + 1) * (q + 1)
    out = [
        "# Bezier extraction (Scott et al. 2011) written by aortaiga; units as in the source",
        "# local numbering u fastest; rows of C^e = element functions, columns = Bernstein",
        "type surface",
        f"nodeN {ex.control_points.shape[0]}",
        f"elemN {ex.ien.shape[0]}",
    ]
    for (x, y, z), w in zip(ex.control_points, ex.weights):
        out.append(f"node {_num(x)} {_num(y)} {_num(z)} {_num(w)}")
    for ien, C in zip(ex.ien, ex.operators):
        out.append(f"belem {nshl} {p} {q}")
        out.append(" ".join(str(int(i)) for i in ien))
        for row in C:
            out.append(" ".join(_num(c) for c in row))
    for name, members in boundary_sides(ex).items():
        flat = " ".join(f"{e} {s}" for e, s in members)
        out.append(f"set {len(members)} {name} side {flat}")
    return "\n".join(out) + "\n"


@export_options()
def write_iga(spline, path: str | os.PathLike) -> Path:
    """Write :func:`iga_text` to ``path`` atomically; returns the path."""
    return atomic_write_text(path, iga_text(spline))


@export_options("units", "frame", "meta")
def write_bezier_json(spline, path: str | os.PathLike, *, units: str = "mm", frame: str = "LPS",
                      meta: dict | None = None) -> Path:
    """Write the ``aortaiga.bezier`` v1 JSON of a surface (atomically; the file contract and
    writer are :func:`aortaiga.iga.files.write_bezier`); the named boundary sides of
    :func:`boundary_sides` go into ``meta["sides"]``. Returns the path."""
    from ..splines.bezier import bezier_extraction
    from .files import write_bezier

    check_surface(spline, "the bezier exporter")
    sides = {k: [list(m) for m in v] for k, v in boundary_sides(bezier_data(spline)).items()}
    meta = dict(meta or {})
    meta.setdefault("sides", sides)
    meta.setdefault("side_numbering", "0 v-start, 1 u-end, 2 v-end, 3 u-start")
    return write_bezier(path, bezier_extraction(spline), units=units, frame=frame, meta=meta)
