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


import numpy as np

from .._atomic import atomic_write_text
from ..errors import ExportError
from .export_common import PatchGrid, check_surface, export_options, split_into_patches

__all__ = ["mfem_mesh_text", "mfem_volume_text", "write_mfem", "BOUNDARY_ATTRIBUTES",
           "VOLUME_BOUNDARY_ATTRIBUTES"]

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


@export_options("min_segments")
def write_mfem(spline, path: str | os.PathLike, *, min_segments: int = 3) -> Path:
    """Write :func:`mfem_mesh_text` (a surface) or :func:`mfem_volume_text` (a NURBS volume or
    a :class:`~aortaiga.iga.multipatch.MultiPatch` solid) to ``path`` atomically and return
    the path. ``min_segments`` applies to surfaces."""
    if hasattr(spline, "patches") or getattr(spline, "pdim", 2) == 3:
        return atomic_write_text(path, mfem_volume_text(spline))
    return atomic_write_text(path, mfem_mesh_text(spline, min_segments=min_segments))


# --- volumes --------------------------------------------------------------------------------
#: Boundary attribute of each named part of a solid's boundary in the MFEM file; other names
#: get the next free numbers in the order they come.
VOLUME_BOUNDARY_ATTRIBUTES = {"inlet": 1, "outlet": 2, "wall": 3, "inner": 3, "outer": 4}


def _as_multipatch(solid):
    """A MultiPatch of open, right-handed volume patches (periodic directions cut in four)."""
    from ..splines.spline import NURBS
    from .multipatch import SWAPPED_SIDE, MultiPatch, right_handed, split_periodic

    if isinstance(solid, NURBS):
        if solid.pdim != 3 or solid.dim != 3:
            raise ExportError(f"expected a NURBS volume in 3-D, got a {solid.kind} in {solid.dim}-D")
        pieces = [solid]
        for axis in range(3):
            if solid.periodic[axis]:
                pieces = [q for p in pieces for q in split_periodic(p, axis, 4)]
        names = tuple(f"patch_{i}" for i in range(len(pieces)))
        # the tube convention of a wall (aortaiga.iga.solid_wall): v along, w through the wall
        labels = {"v_start": "inlet", "v_end": "outlet", "w_start": "inner", "w_end": "outer",
                  "u_start": "u_start", "u_end": "u_end"}
        if solid.periodic[0]:
            del labels["u_start"], labels["u_end"]
        bnd = {label: tuple((i, side) for i in range(len(pieces))) for side, label in labels.items()}
        solid = MultiPatch(tuple(pieces), names, bnd)
    if not hasattr(solid, "patches"):
        raise ExportError(f"expected a NURBS volume or a MultiPatch, got {type(solid).__name__}")
    patches, boundaries = [], {k: list(v) for k, v in solid.boundaries.items()}
    for i, patch in enumerate(solid.patches):
        fixed, swapped = right_handed(patch)
        patches.append(fixed)
        if swapped:
            for label, faces in boundaries.items():
                boundaries[label] = [(j, SWAPPED_SIDE[s] if j == i else s) for j, s in faces]
    return MultiPatch(tuple(patches), solid.names, {k: tuple(v) for k, v in boundaries.items()})


def _edge_knot_vectors(patches, topo):
    """Knot-vector index of every (patch, axis) and the direction each distinct edge is listed
    in, by propagating one orientation through the patches that share edges (an edge shared
    by patches running it in opposite directions gets the reversed knot vector in one)."""
    from .multipatch import HEX_EDGES

    n_p = len(patches)
    group = -np.ones((n_p, 3), dtype=np.int64)
    sense = np.zeros((n_p, 3), dtype=np.int64)  # +1: the group's direction, -1: reversed
    edge_dir: dict[int, tuple[int, int]] = {}
    kv: list[np.ndarray] = []
    by_edge: dict[int, list[tuple[int, int, int]]] = {}
    for i in range(n_p):
        for e, (a, b, axis) in enumerate(HEX_EDGES):
            by_edge.setdefault(int(topo.edge_axis[i, e]), []).append((i, e, axis))
    for i0 in range(n_p):
        for ax0 in range(3):
            if group[i0, ax0] >= 0:
                continue
            g = len(kv)
            U = np.asarray(patches[i0].knots[ax0], dtype=np.float64)
            kv.append((U - U[0]) / (U[-1] - U[0]))
            group[i0, ax0], sense[i0, ax0] = g, 1
            todo = [(i0, ax0)]
            while todo:
                i, ax = todo.pop()
                for e, (a, b, axis) in enumerate(HEX_EDGES):
                    if axis != ax:
                        continue
                    va, vb = int(topo.corners[i, a]), int(topo.corners[i, b])
                    fwd = (va, vb) if sense[i, ax] > 0 else (vb, va)
                    eid = int(topo.edge_axis[i, e])
                    if edge_dir.setdefault(eid, fwd) != fwd:
                        raise ExportError("the patches' edge orientations are inconsistent")
                    for j, f, axj in by_edge[eid]:
                        ca, cb = HEX_EDGES[f][:2]
                        s = 1 if (int(topo.corners[j, ca]), int(topo.corners[j, cb])) == fwd else -1
                        if group[j, axj] < 0:
                            group[j, axj], sense[j, axj] = g, s
                            todo.append((j, axj))
                        elif group[j, axj] != g or sense[j, axj] != s:
                            raise ExportError("the patches' edge orientations are inconsistent")
    for i, patch in enumerate(patches):
        for ax in range(3):
            U = np.asarray(patch.knots[ax], dtype=np.float64)
            Un = (U - U[0]) / (U[-1] - U[0])
            ref = kv[group[i, ax]] if sense[i, ax] > 0 else 1.0 - kv[group[i, ax]][::-1]
            if Un.shape != ref.shape or np.max(np.abs(Un - ref)) > 1e-10:
                raise ExportError(
                    f"patch {i} and a neighbour have different knots along a shared edge "
                    f"(axis {ax}): the multi-patch is not conforming")
    return edge_dir, group


def mfem_volume_text(solid) -> str:
    """The MFEM NURBS mesh (dimension 3, ``patches`` layout) of a solid.

    Args:
        solid: a :class:`~aortaiga.iga.multipatch.MultiPatch` of volume patches that share
            their interface control points (e.g. :func:`aortaiga.iga.solid_lumen`), or one
            NURBS volume (a periodic direction is cut into four patches, e.g. the wall of
            :func:`aortaiga.iga.solid_wall`; its sides are named as a wall's: ``v_start`` inlet,
            ``v_end`` outlet, ``w_start`` inner (the lumen), ``w_end`` outer).

    One hexahedron per patch, with corners in MFEM's order; each distinct edge is listed once,
    from its lower to its higher vertex, with the index of the knot vector its patches share
    (checked here to agree, up to orientation, in every patch); patches whose parametrization is
    left-handed are written with their first two axes swapped (MFEM integrates with det J as
    it comes). Each patch's knots are written normalized to ``[0, 1]``; control points are
    ``x y z w``, ``u`` fastest, then ``v``, then ``w``. Boundary attributes:
    :data:`VOLUME_BOUNDARY_ATTRIBUTES` (unnamed outer faces get the next free number).

    Raises:
        ExportError: not a volume, a non-conforming multi-patch, a degenerate patch.
    """
    from .multipatch import HEX_EDGES, HEX_FACES, patch_topology

    mp = _as_multipatch(solid)
    topo = patch_topology(mp.patches)
    edge_dir, group = _edge_knot_vectors(mp.patches, topo)
    kv_of_edge = {}
    for i in range(len(mp.patches)):
        for e, (_, _, axis) in enumerate(HEX_EDGES):
            kv_of_edge[int(topo.edge_axis[i, e])] = int(group[i, axis])
    attrs = dict(VOLUME_BOUNDARY_ATTRIBUTES)
    named = {}
    for label, faces in mp.boundaries.items():
        attr = attrs.setdefault(label, max(attrs.values()) + 1)
        for face in faces:
            named[tuple(face)] = attr
    other = max(attrs.values()) + 1
    bdr = []
    for i, side in topo.boundary_faces:
        quad = [int(topo.corners[i, c]) for c in HEX_FACES[side]]
        bdr.append((named.get((i, side), other), quad))
    out = ["MFEM NURBS mesh v1.0", "",
           "# written by aortaiga: NURBS solid (dimension 3), units as in the source (mm)",
           "# boundary attributes: " + ", ".join(f"{v} = {k}" for k, v in attrs.items()
                                                 if k in mp.boundaries or k in ("inlet", "outlet")),
           "", "dimension", "3", "", "elements", str(len(mp.patches))]
    out += ["1 5 " + " ".join(str(int(v)) for v in c) for c in topo.corners]
    out += ["", "boundary", str(len(bdr))]
    out += [f"{a} 3 " + " ".join(map(str, q)) for a, q in bdr]
    out += ["", "edges", str(len(edge_dir))]
    # listed low -> high vertex: MFEM orients each patch's knot vectors against its own corner
    # order (a line "k b a" with b > a marks k as flipped on top of that, which mangles a
    # non-symmetric knot vector shared by patches running the edge both ways)
    out += [f"{kv_of_edge[e]} {min(a, b)} {max(a, b)}" for e, (a, b) in sorted(edge_dir.items())]
    out += ["", "vertices", str(topo.n_vertices), "", "patches", ""]
    for index, (name, patch) in enumerate(zip(mp.names, mp.patches)):
        out += [f"# patch {index}: {name}", "knotvectors", "3"]
        for U, p in zip(patch.knots, patch.degrees):
            U = np.asarray(U, dtype=np.float64)
            Un = (U - U[0]) / (U[-1] - U[0])
            out.append(" ".join([str(p), str(U.size - p - 1)] + [_num(x) for x in Un]))
        out += ["", "dimension", "3", "", "controlpoints_cartesian"]
        cp = np.asarray(patch.control_points, dtype=np.float64)
        w = np.asarray(patch.weights, dtype=np.float64)
        cpw = np.concatenate([cp, w[..., None]], axis=-1).transpose(2, 1, 0, 3).reshape(-1, 4)
        out += [" ".join(_num(x) for x in row) for row in cpw]
        out.append("")
    return "\n".join(out) + "\n"
