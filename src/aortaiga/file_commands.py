"""The file commands of the command line: refine, extract, export and describe (``info``)
``aortaiga.nurbs`` / ``aortaiga.bezier`` / ``aortaiga.multipatch`` files, DICOM series and volumes.

Every command writes its output atomically (nothing is written on error). A file's schema is
checked first, on plain NumPy (:func:`check_input`, :mod:`aortaiga.iga._document_json`), and
``info`` describes an ``aortaiga.nurbs``/``aortaiga.bezier`` file or a DICOM series from that
alone; the splines, solids and writers (:mod:`aortaiga.iga`) are imported inside the commands
that compute: they import JAX, which a command that only validates or describes should not
wait for.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ._atomic import check_writable
from ._budget import check_extract
from ._spline_checks import knot_multiplicities
from .errors import AortaigaError, ExportError, FileFormatError, InputError
from .iga._document_json import (
    BEZIER_FORMAT,
    MULTIPATCH_FORMAT,
    NURBS_FORMAT,
    BezierFields,
    NurbsFields,
    check_bezier_object,
    check_nurbs_object,
    load_json,
)

__all__ = ["CheckedFile", "check_input", "refine_file", "extract_file", "export_file", "describe",
           "patch_elements"]


class CheckedFile(NamedTuple):
    """An aortaiga JSON file, read and its schema checked without JAX (:func:`check_input`).

    Attributes:
        source: the path as text (error messages name it).
        content: the :class:`~aortaiga.iga._document_json.NurbsFields` of an ``aortaiga.nurbs``
            file, the :class:`~aortaiga.iga._document_json.BezierFields` of an
            ``aortaiga.bezier`` file, or the parsed object of an ``aortaiga.multipatch`` file
            (checked when the solid is built: its patches are splines).
    """

    source: str
    content: NurbsFields | BezierFields | dict


def check_input(path: str | os.PathLike, output: str | os.PathLike | None = None, *,
                formats: tuple[str, ...] = (NURBS_FORMAT,)) -> CheckedFile:
    """Read the JSON file ``path`` and check its schema (without JAX), after checking that
    ``output`` (if given) can be written.

    Args:
        path: an ``aortaiga.nurbs``, ``aortaiga.bezier`` or ``aortaiga.multipatch`` file.
        output: the file the command will write.
        formats: the format names the command reads; ``aortaiga.nurbs`` is the default, and any
            other file is checked as one (its error names what the file is).

    Raises:
        FileFormatError: naming the file and the problem.
        OSError: ``output`` cannot be written.
    """
    if output is not None:
        check_writable(output)
    obj, source = load_json(path)
    fmt = obj.get("format") if isinstance(obj, dict) else None
    if fmt == MULTIPATCH_FORMAT and fmt in formats:
        return CheckedFile(source, obj)
    if BEZIER_FORMAT in formats:
        if fmt == BEZIER_FORMAT:
            return CheckedFile(source, check_bezier_object(obj, source))
        if fmt != NURBS_FORMAT:
            raise FileFormatError(f"{source}: format is {fmt!r}, expected {NURBS_FORMAT!r} or {BEZIER_FORMAT!r}")
    return CheckedFile(source, check_nurbs_object(obj, source))


def _nurbs_document(input, output):
    """The :class:`~aortaiga.iga.NurbsDocument` of ``input`` (a path, or what
    :func:`check_input` returned for it), ``output`` checked writable first."""
    from .iga.files import nurbs_document

    checked = input if isinstance(input, CheckedFile) else check_input(input, output)
    return nurbs_document(checked.content, checked.source)


def refine_file(input, output, insert=None, elevate=None, h: int = 1, k_refine: bool = False):
    """Read an ``aortaiga.nurbs`` file, refine it exactly and write the result.

    Args:
        input: the path, or what :func:`check_input` returned for it and ``output``.
        output: the path to write (atomically; nothing is written on error).
        insert: ``{'u': [knots] | None, 'v': ..., 'w': ...}`` knots to insert.
        elevate: ``{'u': t, ...}`` degree elevation per direction.
        h: split every element into ``h`` parts (all directions).
        k_refine: elevate first, then insert (k-refinement); default p-refinement.

    Returns:
        The output path. Units, frame and meta are carried over unchanged.
    """
    doc = _nurbs_document(input, output)
    from .iga.files import write_nurbs
    from .splines.refine import check_refinement_memory, refine

    order = "k" if k_refine else "p"
    check_refinement_memory(doc.spline, insert, h, elevate, write_json=True)
    out = refine(doc.spline, insert=insert, h=h, elevate=elevate, order=order)
    return Path(write_nurbs(output, out, units=doc.units, frame=doc.frame, meta=doc.meta))


def extract_file(input, output):
    """Read an ``aortaiga.nurbs`` file (``input``: its path, or what :func:`check_input`
    returned for it and ``output``) and write its Bézier extraction as ``aortaiga.bezier``
    (refused up front when it would not fit in memory: :func:`aortaiga._budget.check_extract`)."""
    doc = _nurbs_document(input, output)
    from .iga.files import write_bezier
    from .splines.bezier import bezier_extraction, element_count

    check_extract(element_count(doc.spline), doc.spline.degrees, "extracting this spline")
    ext = bezier_extraction(doc.spline)
    return Path(write_bezier(output, ext, units=doc.units, frame=doc.frame, meta=doc.meta))


def _describe_nurbs(fields: NurbsFields) -> str:
    """``info`` of an ``aortaiga.nurbs`` file: per direction degree, knots, continuity, counts."""
    rational = not bool(np.all(fields.weights == 1.0))
    shape = [int(n) for n in fields.control_points.shape[:-1]]
    lines = [
        f"aortaiga.nurbs v1: {fields.kind}, {'rational' if rational else 'non-rational'}, "
        f"units {fields.units}, frame {fields.frame}, control net {shape} (stored)"
    ]
    n_fun, n_el = [], []
    for k, (u, p, per) in enumerate(zip(fields.knots, fields.degrees, fields.periodic)):
        n = u.size - p - 1
        lo, hi = float(u[p]), float(u[n])
        vals, mult = knot_multiplicities(u)
        inner = (vals > lo) & (vals < hi)
        cont = [f"C^{p - int(mu)} at {float(v)!r}" for v, mu in zip(vals[inner], mult[inner])]
        if per:
            # multiplicity of the seam within one period
            seam = int(np.count_nonzero(u[p:n] == lo) + np.count_nonzero(u[p:n] == hi))
            cont.append(f"C^{p - seam} at the seam {lo!r} = {hi!r}")
        elements = int(np.count_nonzero(np.diff(vals[(vals >= lo) & (vals <= hi)]) > 0))
        funcs = n - p if per else n
        n_fun.append(funcs)
        n_el.append(elements)
        lines.append(
            f"direction {'uvw'[k]}: degree {p}, {'periodic (closed)' if per else 'open'}, "
            f"domain [{lo!r}, {hi!r}], {elements} elements, {funcs} functions"
            + (f" ({n} stored control points, last {p} wrapped)" if per else "")
        )
        lines.append(f"  knots: {u.tolist()}")
        lines.append(f"  continuity: {', '.join(cont) if cont else 'no interior knots (one polynomial piece)'}")
    lines.append(f"total: {int(np.prod(n_el))} elements, {int(np.prod(n_fun))} functions")
    if fields.meta:
        lines.append(f"meta keys: {', '.join(sorted(fields.meta))}")
    return "\n".join(lines)


def _describe_bezier(fields: BezierFields) -> str:
    """``info`` of an ``aortaiga.bezier`` file: degrees, elements, functions."""
    n_local = int(np.prod([p + 1 for p in fields.degrees]))
    return "\n".join([
        f"aortaiga.bezier v1: degrees {list(fields.degrees)}, periodic {list(fields.periodic)}, "
        f"units {fields.units}, frame {fields.frame}",
        f"elements: {fields.ien.shape[0]} ({' x '.join(map(str, fields.n_elements))}), "
        f"{n_local} functions per element, {fields.control_points.shape[0]} global functions",
    ])


def _describe_series_orientation(path) -> str:
    """``info``'s orientation check of the series ``reconstruct`` would read from ``path``
    (:mod:`aortaiga.imaging.orientation_check`), or why it could not be made."""
    from .imaging import load_series
    from .imaging.orientation_check import describe_orientation

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            volume = load_series(path)
    except AortaigaError as exc:
        return f"\norientation check: not made, the default series cannot be read ({exc})"
    return "\n" + "\n".join(describe_orientation(volume, path))


def describe(path, *, keep_descriptions: bool = False) -> str:
    """A human-readable description of an ``aortaiga.nurbs``/``aortaiga.bezier``/
    ``aortaiga.multipatch`` file (degrees,
    knot vectors, continuity at each interior knot, element and function counts), of a
    folder of DICOM files or one DICOM file (delegated to
    :func:`aortaiga.imaging.describe_series`; free-text header fields only with
    ``keep_descriptions``), or of a NIfTI/MetaImage/NRRD file
    (:func:`aortaiga.imaging.formats.describe_volume_file`). A series or volume is described
    with the check of its header's orientation against the image
    (:mod:`aortaiga.imaging.orientation_check`)."""
    from .imaging import describe_series
    from .imaging.dicom import _has_preamble
    from .imaging.formats import VOLUME_SUFFIXES, describe_volume_file

    p = Path(path)
    if p.is_dir() or p.suffix.lower() == ".dcm" or (p.is_file() and _has_preamble(p)):
        return describe_series(p, keep_descriptions=keep_descriptions) + _describe_series_orientation(p)
    if p.name.lower().endswith(VOLUME_SUFFIXES):
        return describe_volume_file(p)
    checked = check_input(p, formats=(NURBS_FORMAT, BEZIER_FORMAT, MULTIPATCH_FORMAT))
    if isinstance(checked.content, NurbsFields):
        return _describe_nurbs(checked.content)
    if isinstance(checked.content, BezierFields):
        return _describe_bezier(checked.content)
    return _describe_solid(_multipatch(checked))


def _describe_solid(solid) -> str:
    """Patches (degrees, elements, control net), named boundaries and the topology of an
    ``aortaiga.multipatch`` solid."""
    from .iga.multipatch import global_numbering, patch_topology

    lines = [f"aortaiga.multipatch v1: {solid.kind}, {len(solid.patches)} patches"]
    for name, patch in zip(solid.names, solid.patches):
        lines.append(f"  {name}: degrees {list(patch.degrees)}, control net {list(patch.shape)}, "
                     f"{patch_elements([patch])} elements{', rational' if patch.rational else ''}")
    for label, faces in solid.boundaries.items():
        lines.append(f"boundary {label}: " + ", ".join(f"{solid.names[i]}.{side}" for i, side in faces))
    if solid.kind == "volume":
        top = patch_topology(solid.patches)
        lines.append(f"topology: {top.n_vertices} vertices, {len(top.edges)} edges, "
                     f"{len(top.interfaces)} shared faces, {len(top.boundary_faces)} boundary faces")
    n = global_numbering(solid.patches).control_points.shape[0]
    lines.append(f"total: {patch_elements(solid.patches)} elements, {n} distinct control points")
    return "\n".join(lines)


def patch_elements(patches) -> int:
    """The number of elements (non-empty knot spans, all directions) of ``patches``, summed."""
    return sum(int(np.prod([np.unique(np.asarray(k)).size - 1 for k in p.knots])) for p in patches)


def _multipatch(checked: CheckedFile):
    """The :class:`~aortaiga.iga.MultiPatch` of a checked ``aortaiga.multipatch`` file."""
    from .iga.multipatch_files import multipatch_from_dict

    return multipatch_from_dict(checked.content, checked.source)


#: the formats :func:`export_file` reads
EXPORT_INPUTS = (NURBS_FORMAT, MULTIPATCH_FORMAT)


def export_file(input, format: str, output, *, tolerance: float | None = None):
    """Read an ``aortaiga.nurbs`` surface (or volume) or an ``aortaiga.multipatch`` solid and
    write it in a solver's format.

    Args:
        input: ``aortaiga.nurbs`` v1 file (a surface in 3-D; a volume such as ``wall.json`` for
            ``mfem``/``vtu``), or ``aortaiga.multipatch`` v1 (``lumen_volume.json``: ``mfem``
            or ``vtu``); or what :func:`check_input` returned for it and ``output``.
        format: ``mfem | iga | bezier | gismo | kratos | vtu | iges | stl`` (see
            :mod:`aortaiga.iga.export`).
        output: the file to write (atomically; nothing is written on error).
        tolerance: ``stl`` only: the largest distance between the surface and its triangles
            (units of the file; default 1/1000 of the control net's diagonal).

    Returns:
        The output path.

    Raises:
        FileFormatError: the input is not a valid ``aortaiga.nurbs`` file.
        ExportError: unknown format, or the spline cannot be written in it.
    """
    checked = input if isinstance(input, CheckedFile) else check_input(input, output, formats=EXPORT_INPUTS)
    from .iga.export import export

    fmt = str(format).strip().lower()
    if not isinstance(checked.content, NurbsFields):
        solid = _multipatch(checked)
        if fmt not in ("mfem", "vtu"):
            raise ExportError(f"{checked.source} is a multi-patch solid: it can be written as mfem or vtu, not {fmt}")
        return Path(export(solid, fmt, output))
    doc = _nurbs_document(checked, output)
    options = {}
    if fmt in ("iges", "bezier"):
        options["units"] = doc.units
    if fmt == "bezier":  # carry the frame and meta over, as `aortaiga extract` does
        options["frame"] = doc.frame
        options["meta"] = doc.meta
    if tolerance is not None:
        if fmt != "stl":
            raise InputError(f"--tolerance applies to --to stl only, not to --to {fmt}")
        options["tolerance"] = tolerance
    _check_export_memory(doc.spline, fmt)
    return Path(export(doc.spline, format, output, **options))


def _check_export_memory(spline, fmt: str) -> None:
    """Exports build the Bézier extraction (or an equally large patch set): refuse those that
    cannot fit, before the work (:func:`aortaiga._budget.check_extract`)."""
    from .splines.bezier import element_count

    check_extract(element_count(spline), spline.degrees, f"exporting this spline to {fmt}", verb="export")
