"""MFEM NURBS mesh v1.0, ``patches`` layout (read by ``mfem::Mesh`` / PyMFEM ``mfem.ser.Mesh``).

Layout written (MFEM ``mesh/nurbs.cpp``, ``NURBSExtension(std::istream&)`` and
``NURBSPatch(std::istream&)``)::

    MFEM NURBS mesh v1.0
    dimension 2                      # parametric dimension of the patch topology
    elements N                       # one quadrilateral (geometry 3) per patch: attr 3 v0 v1 v2 v3
    boundary M                       # patch edges on the boundary: attr 1 v0 v1 (geometry 1)
    edges K                          # every patch edge: knot-vector index, v0, v1
    vertices V                       # patch corners (topological only)
    patches                          # per patch: knotvectors 2 / "p n knots" x2 /
                                     #   dimension 3 / controlpoints_cartesian / x y z w lines

* The patch corners go counter-clockwise in the parameter plane: ``v0 = (u0, v0)``,
  ``v1 = (u1, v0)``, ``v2 = (u1, v1)``, ``v3 = (u0, v1)``; MFEM's local edges 0/2 run along
  ``u`` and 1/3 along ``v``.
* An ``edges`` line ``k a b`` gives the edge from vertex ``a`` to ``b`` the knot vector ``k`` in
  that direction (MFEM flips it when ``a > b``). Every edge is listed in the direction of its
  patch's parameter, so the orientation is consistent by construction; all ``u`` edges of a
  patch column share one knot vector, all ``v`` edges of a row another.
* Control points are ``x y z w`` in Cartesian form (MFEM multiplies by ``w``), ``u`` fastest.
* A periodic direction is cut into ``>= 3`` patches joined ``C^0`` (see
  :mod:`aortaiga.iga.export_common`); the seam edges are shared, so the solver's function
  space is continuous across them.
* Boundary attributes: 1 = ``v``-start edge (the inlet: the ascending end of the aorta),
  2 = ``v``-end (the outlet: the descending end), 3 = ``u``-start, 4 = ``u``-end (only for a
  direction that is open). Elements have attribute 1.

MFEM's ``UniformRefinement`` on this mesh is knot insertion (each element halved), so it
refines exactly like :func:`aortaiga.splines.refine` does.
"""

from __future__ import annotations

import os
from pathlib import Path


from .._atomic import atomic_write_text
from .export_common import PatchGrid, check_surface, split_into_patches

__all__ = ["mfem_mesh_text", "write_mfem", "BOUNDARY_ATTRIBUTES"]

#: Boundary attribute of each side of the surface in the MFEM file.
BOUNDARY_ATTRIBUTES = {"v_start": 1, "v_end": 2, "u_start": 3, "u_end": 4}
_INLET, _OUTLET = BOUNDARY_ATTRIBUTES["v_start"], BOUNDARY_ATTRIBUTES["v_end"]


def _num(x: float) -> str:
    return repr(float(x))


def _topology(grid: PatchGrid):
    """Vertex numbering, elements, edges and boundary of the patch grid."""
    mu, mv = grid.shape
    pu, pv = grid.periodic
    nvu = mu if pu else mu + 1
    nvv = mv if pv else mv + 1

    def vid(i: int, j: int) -> int:
        return (i % nvu) + nvu * (j % nvv)

    elements = []
    for b in range(mv):
        for a in range(mu):
            elements.append((vid(a, b), vid(a + 1, b), vid(a + 1, b + 1), vid(a, b + 1)))
    edges = []  # (knot-vector index, v_from, v_to)
    for b in range(nvv):  # u-direction edges: knot vector of patch column a
        for a in range(mu):
            edges.append((a, vid(a, b), vid(a + 1, b)))
    for b in range(mv):  # v-direction edges: knot vector of patch row b
        for a in range(nvu):
            edges.append((mu + b, vid(a, b), vid(a, b + 1)))
    boundary = []
    if not pv:
        boundary += [(_INLET, vid(a, 0), vid(a + 1, 0)) for a in range(mu)]
        boundary += [(_OUTLET, vid(a + 1, mv), vid(a, mv)) for a in range(mu)]
    if not pu:
        boundary += [(BOUNDARY_ATTRIBUTES["u_start"], vid(0, b + 1), vid(0, b)) for b in range(mv)]
        boundary += [(BOUNDARY_ATTRIBUTES["u_end"], vid(mu, b), vid(mu, b + 1)) for b in range(mv)]
    return nvu * nvv, elements, edges, boundary


def mfem_mesh_text(spline, *, min_segments: int = 3) -> str:
    """The MFEM NURBS mesh file of a surface, as text (module docstring).

    Args:
        spline: :class:`~aortaiga.splines.NURBS` surface in 3-D (mm); a periodic direction is
            cut into ``min_segments >= 3`` patches.

    Raises:
        ExportError: not a 3-D surface, or ``min_segments < 3``.
    """
    check_surface(spline, "the MFEM exporter")
    grid = split_into_patches(spline, min_segments=min_segments)
    nv, elements, edges, boundary = _topology(grid)
    out = [
        "MFEM NURBS mesh v1.0",
        "",
        "# written by aortaiga: NURBS surface (dimension 2) in 3-D space, units as in the source",
        f"# {grid.shape[0]} x {grid.shape[1]} patches; periodic directions cut into C0-joined "
        "patches; boundary attributes 1 = v-start (inlet), 2 = v-end (outlet)",
        "",
        "dimension",
        "2",
        "",
        "elements",
        str(len(elements)),
    ]
    out += [f"1 3 {a} {b} {c} {d}" for a, b, c, d in elements]
    out += ["", "boundary", str(len(boundary))]
    out += [f"{attr} 1 {a} {b}" for attr, a, b in boundary]
    out += ["", "edges", str(len(edges))]
    out += [f"{k} {a} {b}" for k, a, b in edges]
    out += ["", "vertices", str(nv), "", "patches", ""]
    for index, patch in enumerate(grid.flat()):
        (U, V), (p, q) = patch.knots, patch.degrees
        nu, nvp = patch.shape
        out += [f"# patch {index}", "knotvectors", "2"]
        out.append(" ".join([str(p), str(nu)] + [_num(x) for x in U]))
        out.append(" ".join([str(q), str(nvp)] + [_num(x) for x in V]))
        out += ["", "dimension", "3", "", "controlpoints_cartesian"]
        cp, w = patch.control_points, patch.weights
        for j in range(nvp):
            for i in range(nu):
                x, y, z = cp[i, j]
                out.append(f"{_num(x)} {_num(y)} {_num(z)} {_num(w[i, j])}")
        out.append("")
    return "\n".join(out) + "\n"


def write_mfem(spline, path: str | os.PathLike, *, min_segments: int = 3) -> Path:
    """Write :func:`mfem_mesh_text` to ``path`` atomically and return the path."""
    return atomic_write_text(path, mfem_mesh_text(spline, min_segments=min_segments))
