"""The ``aortaiga.nurbs`` and ``aortaiga.bezier`` JSON files (version 1): writers and strict
readers. See ``docs/formats.md`` for the specification.

``aortaiga.nurbs`` v1, one JSON object::

    {"format": "aortaiga.nurbs", "version": 1, "kind": "curve" | "surface" | "volume",
     "degrees": [p, q, ...], "knots": [[...], [...], ...], "periodic": [false, true, ...],
     "control_points": [n1][n2]...[3], "weights": [n1][n2]...,
     "units": "mm", "frame": "LPS", "meta": {...}   (meta optional)}

A periodic direction stores the wrapped net (its last ``p`` entries repeat its first ``p``) and
an unclamped periodic knot vector; index ``(i, j, ...)`` goes with ``N_i(u) M_j(v) ...``.

``aortaiga.bezier`` v1::

    {"format": "aortaiga.bezier", "version": 1, "degrees": [...], "periodic": [...],
     "control_points": [N][3], "weights": [N],
     "elements": [{"ien": [...], "extraction": [[...], ...], "param_bounds": [[u0, u1], ...]}, ...],
     "units": "mm", "frame": "LPS", "meta": {...}   (units, frame, meta optional when reading)}

Floats are written with ``repr`` precision (shortest round-trip form), so write -> read is exact.
Writes are atomic (a failed write leaves no file). Readers are strict: any deviation raises
:class:`aortaiga.errors.FileFormatError` with a one-line message naming the file and the
problem; NaN/Infinity tokens are rejected.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .._atomic import atomic_write_text
from ..errors import FileFormatError, InputError, ShapeError
from ..splines.bezier import BezierExtraction
from ..splines.spline import NURBS
from ._document_json import (
    BEZIER_FORMAT,
    FORMAT_VERSION,
    NURBS_FORMAT,
    BezierFields,
    NurbsFields,
    check_bezier_object,
    check_nurbs_object,
)
from ._document_json import load_json as _load_json

__all__ = [
    "NURBS_FORMAT",
    "BEZIER_FORMAT",
    "FORMAT_VERSION",
    "NurbsDocument",
    "BezierDocument",
    "nurbs_to_dict",
    "nurbs_from_dict",
    "bezier_to_dict",
    "bezier_from_dict",
    "nurbs_document",
    "bezier_document",
    "write_nurbs",
    "read_nurbs",
    "read_nurbs_document",
    "write_bezier",
    "read_bezier",
    "read_bezier_document",
    "read_json_file",
]

@dataclass(frozen=True)
class NurbsDocument:
    """Content of an ``aortaiga.nurbs`` file: the spline plus its units, frame and meta."""

    spline: NURBS
    units: str = "mm"
    frame: str = "LPS"
    meta: dict | None = field(default=None)


@dataclass(frozen=True)
class BezierDocument:
    """Content of an ``aortaiga.bezier`` file (``units``/``frame`` are ``None`` if absent)."""

    extraction: BezierExtraction
    units: str | None = "mm"
    frame: str | None = "LPS"
    meta: dict | None = field(default=None)


# =========================================================================================
# Writing
# =========================================================================================
def _check_text(value, name: str) -> str:
    if not isinstance(value, str) or not value or "\n" in value:
        raise InputError(f"{name} must be a non-empty one-line string, got {value!r}")
    return value


def _check_meta(meta) -> dict | None:
    if meta is None:
        return None
    if not isinstance(meta, dict):
        raise InputError(f"meta must be a dict, got {type(meta).__name__}")
    try:
        json.dumps(meta, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise InputError(f"meta is not JSON serializable (plain str/number/bool/list/dict only): {exc}") from None
    return meta


def _with_units_frame_meta(obj: dict, units: str, frame: str, meta) -> dict:
    """Append the common ``units``, ``frame`` and optional ``meta`` keys (validated)."""
    obj["units"] = _check_text(units, "units")
    obj["frame"] = _check_text(frame, "frame")
    meta = _check_meta(meta)
    if meta is not None:
        obj["meta"] = meta
    return obj


def _floats(a) -> list:
    return np.asarray(a, dtype=np.float64).tolist()


def nurbs_to_dict(spline: NURBS, units: str = "mm", frame: str = "LPS", meta: dict | None = None) -> dict:
    """The ``aortaiga.nurbs`` v1 object for ``spline`` (control points must be 3D)."""
    if not isinstance(spline, NURBS):
        raise InputError(f"expected an aortaiga.splines.NURBS, got {type(spline).__name__}")
    if spline.dim != 3:
        raise ShapeError(
            f"the aortaiga.nurbs format stores 3D control points, this spline has dim {spline.dim} "
            "(pad 2D control points with z = 0)"
        )
    obj = {
        "format": NURBS_FORMAT,
        "version": FORMAT_VERSION,
        "kind": spline.kind,
        "degrees": [int(p) for p in spline.degrees],
        "knots": [_floats(u) for u in spline.knots],
        "periodic": [bool(x) for x in spline.periodic],
        "control_points": _floats(spline.control_points),
        "weights": _floats(spline.weights),
    }
    return _with_units_frame_meta(obj, units, frame, meta)


def bezier_to_dict(extraction: BezierExtraction, units: str = "mm", frame: str = "LPS",
                   meta: dict | None = None) -> dict:
    """The ``aortaiga.bezier`` v1 object for ``extraction``."""
    cp = np.asarray(extraction.control_points, dtype=np.float64)
    if cp.ndim != 2 or cp.shape[1] != 3:
        raise ShapeError(f"the aortaiga.bezier format stores 3D control points, got shape {cp.shape}")
    # one tolist() per array, not per element (a million elements: seconds)
    elements = [
        {"ien": ien, "extraction": ops, "param_bounds": bounds}
        for ien, ops, bounds in zip(np.asarray(extraction.ien, dtype=np.int64).tolist(),
                                    _floats(extraction.operators), _floats(extraction.param_bounds))
    ]
    obj = {
        "format": BEZIER_FORMAT,
        "version": FORMAT_VERSION,
        "degrees": [int(p) for p in extraction.degrees],
        "periodic": [bool(x) for x in extraction.periodic],
        "control_points": cp.tolist(),
        "weights": _floats(extraction.weights),
        "elements": elements,
    }
    return _with_units_frame_meta(obj, units, frame, meta)


#: One encoder for every value: ``json.dumps`` with options builds a new one per call.
_COMPACT = json.JSONEncoder(separators=(",", ":"), allow_nan=False)


def _dumps(obj: dict) -> str:
    """One top-level key per line (and one element per line); values compact. ``json`` writes
    floats with ``repr``, the shortest string that reads back to the same float."""
    compact = _COMPACT.encode

    lines = []
    for key, value in obj.items():
        if key == "elements":
            body = ",\n".join(f"  {compact(el)}" for el in value)
            lines.append(f' {json.dumps(key)}: [\n{body}\n ]')
        else:
            lines.append(f" {json.dumps(key)}: {compact(value)}")
    return "{\n" + ",\n".join(lines) + "\n}\n"


def write_nurbs(path: str | os.PathLike, spline: NURBS, *, units: str = "mm", frame: str = "LPS",
                meta: dict | None = None) -> Path:
    """Write ``spline`` as an ``aortaiga.nurbs`` v1 file (atomically) and return the path."""
    return atomic_write_text(path, _dumps(nurbs_to_dict(spline, units, frame, meta)))


def write_bezier(path: str | os.PathLike, extraction: BezierExtraction, *, units: str = "mm",
                 frame: str = "LPS", meta: dict | None = None) -> Path:
    """Write a Bézier extraction as an ``aortaiga.bezier`` v1 file (atomically)."""
    return atomic_write_text(path, _dumps(bezier_to_dict(extraction, units, frame, meta)))


# =========================================================================================
# Reading (strict: the schema in ._document_json, the spline's own checks in NURBS)
# =========================================================================================
def nurbs_document(fields: NurbsFields, source: str = "<aortaiga.nurbs object>") -> NurbsDocument:
    """The spline of checked ``aortaiga.nurbs`` content (:func:`check_nurbs_object`), with its
    units, frame and meta.

    Raises:
        FileFormatError: naming ``source`` and what the spline's own checks found (knot
            multiplicities, periodic spacing, the seam of a periodic net).
    """
    try:
        spline = NURBS(fields.knots, fields.control_points, fields.degrees, weights=fields.weights,
                       periodic=fields.periodic)
    except InputError as exc:
        raise FileFormatError(f"{source}: {exc}") from None
    return NurbsDocument(spline, fields.units, fields.frame, fields.meta)


def nurbs_from_dict(obj, source: str = "<aortaiga.nurbs object>") -> NurbsDocument:
    """Validate an ``aortaiga.nurbs`` v1 object and build the spline.

    Raises:
        FileFormatError: naming ``source`` and the problem.
    """
    return nurbs_document(check_nurbs_object(obj, source), source)


def bezier_document(fields: BezierFields) -> BezierDocument:
    """The :class:`BezierExtraction` of checked ``aortaiga.bezier`` content
    (:func:`check_bezier_object`), with its units, frame and meta."""
    ext = BezierExtraction(fields.degrees, fields.periodic, fields.control_points, fields.weights, fields.ien,
                           fields.operators, fields.param_bounds, None, fields.n_elements)
    return BezierDocument(ext, fields.units, fields.frame, fields.meta)


def bezier_from_dict(obj, source: str = "<aortaiga.bezier object>") -> BezierDocument:
    """Validate an ``aortaiga.bezier`` v1 object.

    Raises:
        FileFormatError: naming ``source`` and the problem.
    """
    return bezier_document(check_bezier_object(obj, source))


def read_nurbs_document(path: str | os.PathLike) -> NurbsDocument:
    """Read an ``aortaiga.nurbs`` v1 file: spline, units, frame and meta."""
    obj, source = _load_json(path)
    return nurbs_from_dict(obj, source)


def read_nurbs(path: str | os.PathLike) -> NURBS:
    """Read the spline of an ``aortaiga.nurbs`` v1 file (strict; see module docstring)."""
    return read_nurbs_document(path).spline


def read_bezier_document(path: str | os.PathLike) -> BezierDocument:
    """Read an ``aortaiga.bezier`` v1 file."""
    obj, source = _load_json(path)
    return bezier_from_dict(obj, source)


def read_bezier(path: str | os.PathLike) -> BezierExtraction:
    """Read the extraction of an ``aortaiga.bezier`` v1 file (``n_functions`` is ``None``)."""
    return read_bezier_document(path).extraction


def read_json_file(path: str | os.PathLike) -> NurbsDocument | BezierDocument:
    """Read either format, dispatching on its ``"format"`` key."""
    obj, source = _load_json(path)
    fmt = obj.get("format") if isinstance(obj, dict) else None
    if fmt == BEZIER_FORMAT:
        return bezier_from_dict(obj, source)
    if fmt == NURBS_FORMAT:
        return nurbs_from_dict(obj, source)
    raise FileFormatError(f"{source}: format is {fmt!r}, expected {NURBS_FORMAT!r} or {BEZIER_FORMAT!r}")

