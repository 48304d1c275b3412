"""Kratos Multiphysics IgaApplication input: CAD geometry json plus physics, materials and
project-parameter templates for a Kirchhoff–Love shell (``Shell3pElement``, Kiendl et al. 2009).

Files written for ``write_kratos(spline, "NAME.cad.json")`` (all in one folder, referring to
each other by file name, so run Kratos from that folder)::

    NAME.cad.json              CadIoModeler geometry: breps / faces / surface (degrees, full knot
                               vectors, control points [id, [x, y, z, w]] Cartesian + weight,
                               u fastest), trimming loops = the four parameter-domain edges,
                               3-D edge curves with their topology (face, trim, direction)
    NAME.physics.iga.json      IgaModeler: Shell3pElement on every face ("StructuralAnalysis"),
                               LoadCondition on every face ("Load"), GeometrySurfaceNodes for
                               every named support (and GeometrySurfaceVariationNodes for a
                               clamped one)
    NAME.materials.json        LinearElasticPlaneStress2DLaw with E, nu, thickness
    NAME.project_parameters.json
                               linear static StructuralMechanicsAnalysis (sparse LU), the
                               supports as DISPLACEMENT Dirichlet processes, the load as
                               SURFACE_LOAD (force per area) or PRESSURE (along the normal)

* One patch, in the stored form. A periodic direction stays periodic: the unclamped periodic
  knot vector is written as it is, the trimming loop is the domain ``[U[p], U[n]]``, and the
  ``p`` wrapped control points carry the node ids of the first ``p``, so Kratos assembles one
  closed surface that is ``C^{p-1}`` across the seam (no seam edge, no coupling). (Cutting
  into patches coupled by ``CouplingPenaltyCondition`` on ``SurfaceEdgeSurfaceEdge`` edges was
  tried: with Kratos 10.4.4 those conditions assembled to zero stiffness for our breps, so the
  patches stayed unconnected; it is not offered.)
* Kirchhoff–Love shells need a ``C^1`` surface: rotations are not coupled across ``C^0``
  lines (e.g. the arc joints of the exact rational circle), which act as hinges.
* Supports are the control points of a side (``GeometrySurfaceNodes`` with
  ``local_parameters`` ``[-1, 0]`` = v-start, ``[-1, 1]`` = v-end, ``[0, -1]`` = u-start,
  ``[1, -1]`` = u-end, on every patch touching that side) with chosen displacement components
  fixed. The shell has no rotational degrees of freedom, so fixing that one row is a *hinge*
  (the edge may rotate about itself); a *clamped* side ``("clamped", side)`` also fixes the
  next row inwards (``GeometrySurfaceVariationNodes``, same ``local_parameters``), which fixes
  the slope across the edge — the standard IGA clamp of a Kirchhoff–Love shell (Kiendl et
  al. 2009). Default: the tube ends ``inlet`` (v-start) and ``outlet`` (v-end) clamped.
* Units are the spline's (mm for anatomy): give E, loads and thickness consistently (e.g. MPa,
  N/mm^2 pressure, mm).
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from .._atomic import StagedOutputs
from ..errors import ExportError
from .export_common import OpenPatch, PatchGrid, check_surface, export_options

__all__ = ["kratos_files", "write_kratos", "run_kratos", "KratosRun", "KRATOS_SIDES"]

#: GeometrySurfaceNodes local_parameters of each side of a patch.
KRATOS_SIDES = {"v_start": [-1, 0], "v_end": [-1, 1], "u_start": [0, -1], "u_end": [1, -1]}


class _Ids:
    def __init__(self, start: int = 1):
        self.next = start

    def __call__(self) -> int:
        self.next += 1
        return self.next - 1


def _cp_list(points: np.ndarray, weights: np.ndarray, ids) -> list:
    """``[[id, [x, y, z, w]], ...]``; ``ids`` is an id source or an explicit id sequence."""
    seq = [ids() for _ in range(len(weights))] if callable(ids) else [int(i) for i in ids]
    return [[i, [float(x), float(y), float(z), float(w)]] for i, (x, y, z), w in zip(seq, points, weights)]


def _patch_breps(patch: OpenPatch, face_id: int, trim_start: int, node_ids: _Ids,
                 id_grid: np.ndarray | None = None):
    """Face json and its four boundary trims (bottom, right, top, left: counter-clockwise).

    ``id_grid`` ``(n_u, n_v)`` gives the node id of every control point (a periodic net
    repeats ids, so its wrapped duplicates are the same Kratos node); the trims follow
    ``patch.source_bounds``, the parameter domain."""
    (U, V), (p, q) = patch.knots, patch.degrees
    cp, w = patch.control_points, patch.weights
    nu, nv = patch.shape
    pts = cp.transpose(1, 0, 2).reshape(-1, 3)  # u fastest
    wts = w.T.reshape(-1)
    if id_grid is None:
        id_grid = np.array([node_ids() for _ in range(nu * nv)]).reshape(nv, nu).T
    (u0, u1), (v0, v1) = patch.source_bounds
    corners = [(u0, v0), (u1, v0), (u1, v1), (u0, v1)]
    trims, curves = [], []
    # 3-D boundary curves in loop direction: bottom (u up), right (v up), top (u down), left (v down)
    rows = [
        (p, U, cp[:, 0], w[:, 0], False),
        (q, V, cp[-1, :], w[-1, :], False),
        (p, U, cp[:, -1], w[:, -1], True),
        (q, V, cp[0, :], w[0, :], True),
    ]
    for k in range(4):
        a, b = corners[k], corners[(k + 1) % 4]
        length = abs(b[0] - a[0]) + abs(b[1] - a[1])
        trims.append({
            "trim_index": trim_start + k,
            "curve_direction": True,
            "parameter_curve": {
                "is_rational": False,
                "degree": 1,
                "knot_vector": [0.0, 0.0, length, length],
                "active_range": [0.0, length],
                "control_points": [[node_ids(), [a[0], a[1], 0.0, 1.0]], [node_ids(), [b[0], b[1], 0.0, 1.0]]],
            },
        })
        deg, kv, P, W, rev = rows[k]
        kv = np.asarray(kv, dtype=np.float64)
        rng = [u0, u1] if k in (0, 2) else [v0, v1]
        if rev:  # same curve run backwards: knots -reversed, points reversed
            kv, P, W, rng = -kv[::-1], P[::-1], W[::-1], [-rng[1], -rng[0]]
        curves.append({"degree": int(deg), "knot_vector": kv.tolist(),
                       "active_range": [float(x) for x in rng], "points": (P, W)})
    face = {
        "brep_id": face_id,
        "swapped_surface_normal": False,
        "surface": {
            "is_trimmed": True,
            "is_rational": bool(not np.all(wts == 1.0)),
            "degrees": [int(p), int(q)],
            "knot_vectors": [np.asarray(U, float).tolist(), np.asarray(V, float).tolist()],
            "control_points": _cp_list(pts, wts, id_grid.T.reshape(-1)),
        },
        "boundary_loops": [{"loop_type": "outer", "trimming_curves": trims}],
        "embedded_loops": [],
        "embedded_edges": [],
        "embedded_points": [],
    }
    return face, curves


def _is_point(side) -> bool:
    return isinstance(side, (tuple, list)) and len(side) > 0 and side[0] == "point"


def _is_clamped(side) -> bool:
    return isinstance(side, (tuple, list)) and len(side) > 0 and side[0] == "clamped"


def _check_support(mp_name: str, side, fixed, grid: PatchGrid) -> None:
    """Raise :class:`ExportError` unless ``(side, fixed)`` is a support :func:`kratos_files`
    can write on ``grid`` (its docstring lists the forms)."""
    mu, mv = grid.shape
    n_patches = mu * mv
    if _is_point(side):
        ok = (len(side) == 3 and int(side[1]) in range(n_patches)
              and all(x in (0, 1) for x in side[2]))
        if not ok:
            raise ExportError(
                f"support {mp_name!r}: a point support is ('point', patch index < {n_patches}, "
                f"(0|1, 0|1)), got {side!r}")
    else:
        if _is_clamped(side):
            if len(side) != 2:
                raise ExportError(f"support {mp_name!r}: a clamped side is ('clamped', side), got {side!r}")
            side = side[1]
        elif isinstance(side, (tuple, list)):
            raise ExportError(f"support {mp_name!r}: a side is a name, ('clamped', name) or "
                              f"('point', ...), got {side!r}")
        if side not in KRATOS_SIDES:
            raise ExportError(f"support {mp_name!r}: unknown side {side!r}; "
                              f"use one of {', '.join(KRATOS_SIDES)}")
        axis = 0 if side.startswith("u") else 1
        if grid.periodic[axis]:
            raise ExportError(f"support {mp_name!r}: side {side!r} lies in a periodic (closed) direction")
    if len(fixed) != 3:
        raise ExportError(f"support {mp_name!r}: give three booleans (fix x, y, z), got {fixed!r}")


def kratos_files(
    spline,
    name: str = "aortaiga",
    *,
    thickness: float = 1.0,
    young_modulus: float = 1.0,
    poisson_ratio: float = 0.0,
    supports: Mapping[str, tuple[str, Sequence[bool]]] | None = None,
    surface_load: Sequence[float] | None = None,
    pressure: float | None = None,
) -> dict[str, dict]:
    """The four Kratos json objects of a surface (module docstring), keyed by file name.

    Args:
        spline: NURBS surface in 3-D.
        name: file stem: ``NAME.cad.json``, ``NAME.physics.iga.json``, ...
        thickness, young_modulus, poisson_ratio: shell material (units of the spline).
        supports: ``{model part name: (side, (fix_x, fix_y, fix_z))}`` with side one of
            ``v_start | v_end | u_start | u_end`` (the control points of that side: a hinge),
            ``("clamped", side)`` (that row and the next one inwards, the chosen components
            fixed on both: a clamp, rotations fixed too), or ``("point", 0, (i, j))``: the
            corner control point ``i, j`` (0 = first, 1 = last of the stored net) — e.g. to
            remove a rigid-body mode. Default: ``inlet`` = v-start and ``outlet`` = v-end
            clamped, all components fixed (a periodic direction has no sides).
        surface_load: force per unit area ``(fx, fy, fz)`` (``SURFACE_LOAD``), or
        pressure: along the surface normal (``PRESSURE``).

    Raises:
        ExportError: bad material values, unknown side, side on a periodic direction.
    """
    check_surface(spline, "the Kratos exporter")
    _check_material(thickness, young_modulus, poisson_ratio, surface_load, pressure)
    node_ids = _Ids(1)
    grid, id_grids = _single_patch(spline, node_ids)
    if supports is None:
        supports = {} if grid.periodic[1] else {
            "inlet": (("clamped", "v_start"), (True, True, True)),
            "outlet": (("clamped", "v_end"), (True, True, True))}
    for mp_name, (side, fixed) in supports.items():
        _check_support(mp_name, side, fixed, grid)
    cad, face_ids = _cad_json(grid, node_ids, id_grids)
    loaded = surface_load is not None or pressure is not None
    physics = {"element_condition_list": _physics_elements(grid, face_ids, supports, loaded)}
    props = [{"model_part_name": "IgaModelPart.StructuralAnalysis", "properties_id": 1,
              "Material": {"name": "shell", "constitutive_law": {"name": "LinearElasticPlaneStress2DLaw"},
                           "Variables": {"THICKNESS": float(thickness), "YOUNG_MODULUS": float(young_modulus),
                                         "POISSON_RATIO": float(poisson_ratio)},
                           "Tables": {}}}]
    materials = {"properties": props}
    project = _project_parameters(name, supports, surface_load, pressure)
    return {f"{name}.cad.json": cad, f"{name}.physics.iga.json": physics,
            f"{name}.materials.json": materials, f"{name}.project_parameters.json": project}


def _check_material(thickness, young_modulus, poisson_ratio, surface_load, pressure) -> None:
    for label, val in (("thickness", thickness), ("young_modulus", young_modulus)):
        if not (np.isfinite(val) and val > 0):
            raise ExportError(f"Kratos {label} must be a positive number, got {val!r}")
    if not (np.isfinite(poisson_ratio) and -1 < poisson_ratio < 0.5):
        raise ExportError(f"Kratos poisson_ratio must be in (-1, 0.5), got {poisson_ratio!r}")
    if surface_load is not None and pressure is not None:
        raise ExportError("give either surface_load or pressure, not both")


def _single_patch(spline, node_ids: _Ids) -> tuple[PatchGrid, dict]:
    """The surface as one patch in the stored form, and its control points' node ids: in a
    periodic direction the ``p`` wrapped control points reuse the node ids of the first ``p``,
    so Kratos sees one closed ``C^{p-1}`` surface (no seam)."""
    cp = np.asarray(spline.control_points, dtype=np.float64)
    w = np.asarray(spline.weights, dtype=np.float64)
    shape = cp.shape[:2]
    uniq = [n - p if per else n for n, p, per in zip(shape, spline.degrees, spline.periodic)]
    base = np.array([node_ids() for _ in range(uniq[0] * uniq[1])]).reshape(uniq[1], uniq[0]).T
    id_grids = {(0, 0): base[np.ix_(np.arange(shape[0]) % uniq[0], np.arange(shape[1]) % uniq[1])]}
    patch = OpenPatch(knots=tuple(np.asarray(k, dtype=np.float64) for k in spline.knots),
                      degrees=tuple(spline.degrees), control_points=cp, weights=w,
                      source_bounds=spline.domain)
    return PatchGrid([[patch]], tuple(bool(x) for x in spline.periodic)), id_grids


def _cad_json(grid: PatchGrid, node_ids: _Ids, id_grids: dict) -> tuple[dict, dict]:
    """The CadIoModeler geometry (faces, trims and edge curves) and ``{(a, b): face brep id}``."""
    mu, mv = grid.shape
    per_u, per_v = grid.periodic
    faces, edges = [], []
    face_ids = {}
    brep_ids = _Ids(2)
    curves_of = {}
    for b in range(mv):
        for a in range(mu):
            fid = brep_ids()
            face_ids[(a, b)] = fid
            face, curves = _patch_breps(grid.patches[a][b], fid, 4 * len(faces), node_ids,
                                        id_grids.get((a, b)))
            faces.append(face)
            curves_of[(a, b)] = curves
    # trims: 0 bottom (v start), 1 right (u end), 2 top (v end), 3 left (u start)
    for b in range(mv):
        for a in range(mu):
            fid, base = face_ids[(a, b)], 4 * (a + mu * b)
            for k in range(4):
                if (k in (1, 3) and per_u) or (k in (0, 2) and per_v):
                    continue  # a closed direction has no edge there (shared nodes)
                topo = [{"brep_id": fid, "trim_index": base + k, "relative_direction": True}]
                c = curves_of[(a, b)][k]
                P, W = c["points"]
                eid = brep_ids()
                edges.append({
                    "brep_id": eid,
                    "3d_curve": {"degree": c["degree"], "knot_vector": c["knot_vector"],
                                 "active_range": c["active_range"],
                                 "control_points": _cp_list(P, W, node_ids)},
                    "topology": topo,
                })
    cad = {"tolerances": {"model_tolerance": 1e-3}, "version_number": 1,
           "breps": [{"brep_id": 1, "faces": faces, "edges": edges, "vertices": []}]}
    return cad, face_ids


def _physics_elements(grid: PatchGrid, face_ids: dict, supports, loaded: bool) -> list:
    """The IgaModeler's element and condition list: the shell on every face, the load (when
    ``loaded``) and the support nodes of every named support."""
    mu, mv = grid.shape
    all_faces = sorted(face_ids.values())
    elements = [{"brep_ids": all_faces, "geometry_type": "GeometrySurface",
                 "iga_model_part": "StructuralAnalysis",
                 "parameters": {"type": "element", "name": "Shell3pElement",
                                "shape_function_derivatives_order": 3}}]
    if loaded:
        elements.append({"brep_ids": all_faces, "geometry_type": "GeometrySurface", "iga_model_part": "Load",
                         "parameters": {"type": "condition", "name": "LoadCondition",
                                        "shape_function_derivatives_order": 2}})
    side_faces = {"v_start": [(a, 0) for a in range(mu)], "v_end": [(a, mv - 1) for a in range(mu)],
                  "u_start": [(0, b) for b in range(mv)], "u_end": [(mu - 1, b) for b in range(mv)]}
    for mp_name, (side, _) in supports.items():
        # the boundary row of control points; a clamp adds the row next to it
        kinds = ["GeometrySurfaceNodes"]
        if _is_point(side):  # one corner control point of one patch
            k = int(side[1])
            targets = [((k % mu, k // mu), [int(x) for x in side[2]])]
        else:
            if _is_clamped(side):
                side = side[1]
                kinds.append("GeometrySurfaceVariationNodes")
            targets = [(key, KRATOS_SIDES[side]) for key in side_faces[side]]
        for key, local in targets:
            for kind in kinds:
                elements.append({"brep_ids": [face_ids[key]], "geometry_type": kind,
                                 "iga_model_part": f"Support_{mp_name}",
                                 "parameters": {"local_parameters": list(local)}})
    return elements


def _load_processes(supports, surface_load, pressure) -> tuple[list, list]:
    """The Dirichlet (supports) and Neumann (load) process lists of the project parameters."""
    dirichlet = []
    for mp_name, (side, fixed) in supports.items():
        dirichlet.append({
            "python_module": "assign_vector_variable_process", "kratos_module": "KratosMultiphysics",
            "Parameters": {"model_part_name": f"IgaModelPart.Support_{mp_name}", "variable_name": "DISPLACEMENT",
                           "constrained": [bool(f) for f in fixed],
                           "value": [0.0 if f else None for f in fixed], "interval": [0.0, "End"]}})
    neumann = []
    if surface_load is not None:
        neumann.append({"python_module": "assign_vector_variable_to_conditions_process",
                        "kratos_module": "KratosMultiphysics",
                        "Parameters": {"model_part_name": "IgaModelPart.Load", "variable_name": "SURFACE_LOAD",
                                       "value": [float(x) for x in surface_load], "interval": [0.0, "End"]}})
    if pressure is not None:
        neumann.append({"python_module": "assign_scalar_variable_to_conditions_process",
                        "kratos_module": "KratosMultiphysics",
                        "Parameters": {"model_part_name": "IgaModelPart.Load", "variable_name": "PRESSURE",
                                       "value": float(pressure), "interval": [0.0, "End"]}})
    return dirichlet, neumann


def _project_parameters(name: str, supports, surface_load, pressure) -> dict:
    """The linear static StructuralMechanicsAnalysis of the files named ``name``."""
    dirichlet, neumann = _load_processes(supports, surface_load, pressure)
    return {
        "problem_data": {"problem_name": name, "echo_level": 0, "parallel_type": "OpenMP",
                         "start_time": 0.0, "end_time": 1.0},
        "solver_settings": {
            "model_part_name": "IgaModelPart", "domain_size": 1, "echo_level": 0, "buffer_size": 2,
            "analysis_type": "linear", "solver_type": "static",
            "model_import_settings": {"input_type": "use_input_model_part"},
            "material_import_settings": {"materials_filename": f"{name}.materials.json"},
            "time_stepping": {"time_step": 1.0},
            "rotation_dofs": False, "reform_dofs_at_each_step": False, "line_search": False,
            "compute_reactions": True, "block_builder": True, "clear_storage": False,
            "move_mesh_flag": False, "convergence_criterion": "residual_criterion",
            "displacement_relative_tolerance": 1e-4, "displacement_absolute_tolerance": 1e-9,
            "residual_relative_tolerance": 1e-4, "residual_absolute_tolerance": 1e-9, "max_iteration": 1,
            "linear_solver_settings": {"solver_type": "LinearSolversApplication.sparse_lu"},
            "auxiliary_variables_list": [], "auxiliary_dofs_list": [], "auxiliary_reaction_list": [],
        },
        "modelers": [
            {"modeler_name": "CadIoModeler",
             "Parameters": {"echo_level": 0, "cad_model_part_name": "IgaModelPart",
                            "geometry_file_name": f"{name}.cad.json"}},
            {"modeler_name": "IgaModeler",
             "Parameters": {"echo_level": 0, "cad_model_part_name": "IgaModelPart",
                            "analysis_model_part_name": "IgaModelPart",
                            "physics_file_name": f"{name}.physics.iga.json"}},
        ],
        "processes": {"dirichlet_process_list": dirichlet, "neumann_process_list": neumann,
                      "additional_processes_list": []},
        "output_processes": {},
    }


@export_options("thickness", "young_modulus", "poisson_ratio", "supports",
                "surface_load", "pressure")
def write_kratos(spline, path: str | os.PathLike, **options) -> Path:
    """Write the Kratos files of :func:`kratos_files` beside ``path`` (which must end in
    ``.cad.json``; its stem names the other files). All four appear together or none
    (:class:`aortaiga._atomic.StagedOutputs`). Returns the path of the CAD json."""
    path = Path(path)
    if not path.name.endswith(".cad.json"):
        raise ExportError(f"the Kratos geometry file name must end in .cad.json, got {path.name!r}")
    name = path.name[: -len(".cad.json")]
    files = kratos_files(spline, name, **options)
    with StagedOutputs(path.parent) as staged:
        for fname, obj in files.items():
            staged.path(fname).write_text(json.dumps(obj, indent=1), encoding="utf-8")
    return path


# --- running the files ------------------------------------------------------------------------
_RUNNER = r'''
import json, sys
import KratosMultiphysics as KM
import KratosMultiphysics.IgaApplication  # noqa: F401
import KratosMultiphysics.StructuralMechanicsApplication  # noqa: F401
import KratosMultiphysics.LinearSolversApplication  # noqa: F401
from KratosMultiphysics.StructuralMechanicsApplication.structural_mechanics_analysis import (
    StructuralMechanicsAnalysis)
KM.Logger.GetDefaultOutput().SetSeverity(KM.Logger.Severity.WARNING)
name = sys.argv[1]
with open(name + ".project_parameters.json") as f:
    params = KM.Parameters(f.read())
model = KM.Model()
StructuralMechanicsAnalysis(model, params).Run()
mp = model["IgaModelPart"]
d = {int(n.Id): [n.GetSolutionStepValue(v) for v in (KM.DISPLACEMENT_X, KM.DISPLACEMENT_Y,
     KM.DISPLACEMENT_Z)] for n in mp.Nodes}
json.dump({"displacements": d, "kratos": KM.KratosGlobals.Kernel.Version()},
          open(name + ".displacements.json", "w"))
'''


@dataclasses.dataclass(frozen=True)
class KratosRun:
    """What :func:`run_kratos` brings back.

    Attributes:
        displacements: ``{node id: (3,) displacement}`` of every control point (units of the
            spline, mm for anatomy); node ids as in ``NAME.cad.json``.
        version: the Kratos kernel's version string.
    """

    displacements: dict
    version: str


def run_kratos(folder: str | os.PathLike, name: str, *, timeout_s: float = 600.0) -> KratosRun:
    """Run the linear static analysis of files written by :func:`write_kratos` (``NAME.*.json``
    in ``folder``) in a Kratos subprocess (its applications register globally, so not in this
    process) and return the control points' displacements.

    Raises:
        ExportError: Kratos is not installed, failed on the files (its last error lines are in
            the message) or ran past ``timeout_s``.
    """
    import subprocess
    import sys

    folder = Path(folder)
    script = folder / "run_kratos.py"
    script.write_text(_RUNNER)
    try:
        proc = subprocess.run([sys.executable, script.name, name], cwd=folder, capture_output=True,
                              text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        raise ExportError(f"Kratos ran past {timeout_s:g} s on {folder / name}.*.json") from None
    if proc.returncode != 0:
        raise ExportError(f"Kratos failed on {folder / name}.*.json (exit {proc.returncode}):\n"
                          f"{proc.stderr[-3000:]}")
    out = json.loads((folder / f"{name}.displacements.json").read_text())
    disp = {int(k): np.asarray(v, dtype=np.float64) for k, v in out["displacements"].items()}
    return KratosRun(disp, str(out["kratos"]).replace('"', ""))  # Kratos quotes its patch number
