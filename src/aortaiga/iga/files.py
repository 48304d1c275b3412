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
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .._atomic import atomic_write_text
from .._resources import check_memory
from ..errors import FileFormatError, InputError, ShapeError
from ..splines.bezier import BezierExtraction
from ..splines.spline import NURBS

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
    "write_nurbs",
    "read_nurbs",
    "read_nurbs_document",
    "write_bezier",
    "read_bezier",
    "read_bezier_document",
    "read_json_file",
]

#: Peak memory of reading a JSON file, per byte of it (text, parsed objects, arrays).
JSON_PARSE_FACTOR = 8
NURBS_FORMAT = "aortaiga.nurbs"
BEZIER_FORMAT = "aortaiga.bezier"
FORMAT_VERSION = 1
_KINDS = {1: "curve", 2: "surface", 3: "volume"}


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
# Reading (strict)
# =========================================================================================
class _Reader:
    """Validation helpers that raise one-line FileFormatErrors prefixed with the source."""

    def __init__(self, source: str):
        self.source = source

    def fail(self, message: str):
        raise FileFormatError(f"{self.source}: {message}")

    def keys(self, obj: dict, required: set, optional: set, what: str) -> None:
        missing = sorted(required - obj.keys())
        if missing:
            self.fail(f"{what} is missing the key(s) {', '.join(map(repr, missing))}")
        extra = sorted(obj.keys() - required - optional)
        if extra:
            self.fail(f"{what} has unknown key(s) {', '.join(map(repr, extra))}")

    def header(self, obj, expected: str) -> None:
        if not isinstance(obj, dict):
            self.fail(f"expected a JSON object, got {type(obj).__name__}")
        fmt = obj.get("format")
        if fmt != expected:
            hint = ""
            if fmt in (NURBS_FORMAT, BEZIER_FORMAT):
                hint = f" (this is an {fmt} file)"
            self.fail(f"format is {fmt!r}, expected {expected!r}{hint}")
        ver = obj.get("version")
        if isinstance(ver, bool) or not isinstance(ver, int) or ver != FORMAT_VERSION:
            self.fail(f"unsupported version {ver!r} of {expected} (this aortaiga reads version {FORMAT_VERSION})")

    def text(self, obj: dict, key: str, required: bool):
        if key not in obj:
            if required:
                self.fail(f"missing {key!r}")
            return None
        v = obj[key]
        if not isinstance(v, str) or not v:
            self.fail(f"{key!r} must be a non-empty string, got {v!r}")
        return v

    def meta(self, obj: dict):
        if "meta" not in obj:
            return None
        if not isinstance(obj["meta"], dict):
            self.fail(f"'meta' must be a JSON object, got {type(obj['meta']).__name__}")
        return obj["meta"]

    def int_list(self, v, name: str, length: int | None = None, minimum: int = 0,
                 maximum: int | None = None) -> list[int]:
        if not isinstance(v, list) or not all(isinstance(x, int) and not isinstance(x, bool) for x in v):
            self.fail(f"{name!r} must be a list of integers, got {_short(v)}")
        if length is not None and len(v) != length:
            self.fail(f"{name!r} must have {length} entries, got {len(v)}")
        if any(x < minimum for x in v):
            self.fail(f"{name!r} entries must be >= {minimum}, got {_short(v)}")
        if maximum is not None and any(x > maximum for x in v):
            self.fail(f"{name!r} entries must be <= {maximum}, got {_short(v)}")
        return v

    def bool_list(self, v, name: str, length: int) -> list[bool]:
        if not isinstance(v, list) or not all(isinstance(x, bool) for x in v):
            self.fail(f"{name!r} must be a list of booleans (true/false), got {_short(v)}")
        if len(v) != length:
            self.fail(f"{name!r} must have {length} entries (one per direction), got {len(v)}")
        return v

    def array(self, v, name: str, shape: tuple) -> np.ndarray:
        """Nested lists of numbers of exactly ``shape`` (``None`` entries: any length >= 1)."""
        got = _nested_shape(v, len(shape))
        if got is None:
            self.fail(f"{name!r} must be nested lists of numbers of shape "
                      f"{_fmt_shape(shape)} with equal lengths at each level")
        for g, s in zip(got, shape):
            if (s is not None and g != s) or g < 1:
                self.fail(f"{name!r} has shape {list(got)}, expected {_fmt_shape(shape)}")
        try:
            a = np.asarray(v, dtype=np.float64)
        except OverflowError:  # a JSON integer beyond the float64 range
            a = np.array([np.inf])
        if not np.all(np.isfinite(a)):
            self.fail(f"{name!r} contains non-finite values (or numbers beyond the float64 range)")
        return a


def _short(v) -> str:
    """A value from a parsed JSON file, cut to 60 characters for a one-line message."""
    return json.dumps(v)[:60]


def _fmt_shape(shape) -> str:
    return "[" + "][".join("n" if s is None else str(s) for s in shape) + "]"


def _nested_shape(v, depth: int) -> tuple | None:
    """Shape of nested lists of numbers with uniform lengths at every level, else None."""
    shape = []
    level = [v]
    for _ in range(depth):
        if not all(isinstance(x, list) for x in level):
            return None
        lengths = {len(x) for x in level}
        if len(lengths) != 1:
            return None
        shape.append(lengths.pop())
        level = [y for x in level for y in x]
    if not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in level):
        return None
    return tuple(shape)


def _reject_constant(name: str):
    raise ValueError(f"{name} is not allowed (numbers must be finite)")


def _load_json(path: str | os.PathLike) -> tuple[Any, str]:
    path = Path(path)
    source = str(path)
    if path.is_dir():
        raise FileFormatError(f"{source}: is a folder, expected an aortaiga JSON file")
    if path.is_file():
        # parsed, every number becomes a Python float in a list: several times the text's size
        size = path.stat().st_size
        check_memory(size * JSON_PARSE_FACTOR, f"reading {path.name} ({size:,} bytes of JSON)",
                     "read a smaller file")
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise FileFormatError(f"{source}: no such file") from None
    except UnicodeDecodeError:
        raise FileFormatError(
            f"{source}: not an aortaiga.nurbs/aortaiga.bezier file (it is not UTF-8 text; a binary file "
            "such as an image?)"
        ) from None
    except OSError as exc:
        raise FileFormatError(f"{source}: cannot be read ({exc.strerror or exc.__class__.__name__})") from None
    try:
        obj = json.loads(text, parse_constant=_reject_constant)
    except RecursionError:
        raise FileFormatError(f"{source}: not an aortaiga file: its JSON is nested too deeply") from None
    except ValueError as exc:
        msg = str(exc).splitlines()[0] if str(exc) else exc.__class__.__name__
        raise FileFormatError(f"{source}: not valid JSON: {msg}") from None
    return obj, source


def nurbs_from_dict(obj, source: str = "<aortaiga.nurbs object>") -> NurbsDocument:
    """Validate an ``aortaiga.nurbs`` v1 object and build the spline.

    Raises:
        FileFormatError: naming ``source`` and the problem.
    """
    r = _Reader(source)
    r.header(obj, NURBS_FORMAT)
    r.keys(obj, {"format", "version", "kind", "degrees", "knots", "periodic", "control_points",
                 "weights", "units", "frame"}, {"meta"}, "the object")
    degrees = r.int_list(obj["degrees"], "degrees")
    d = len(degrees)
    if d not in _KINDS:
        r.fail(f"'degrees' must have 1, 2 or 3 entries, got {d}")
    if obj["kind"] != _KINDS[d]:
        r.fail(f"kind {obj['kind']!r} does not match {d} parametric direction(s) (expected {_KINDS[d]!r})")
    periodic = r.bool_list(obj["periodic"], "periodic", d)
    knots = obj["knots"]
    if not isinstance(knots, list) or len(knots) != d:
        r.fail(f"'knots' must be a list of {d} knot vector(s)")
    kv = [r.array(u, f"knots[{k}]", (None,)) for k, u in enumerate(knots)]
    for k, u in enumerate(kv):
        if np.any(np.diff(u) < 0):
            i = int(np.flatnonzero(np.diff(u) < 0)[0])
            r.fail(f"knots[{k}] is not non-decreasing (knot {i + 1} = {float(u[i + 1])!r} < knot {i} = {float(u[i])!r})")
    cp = r.array(obj["control_points"], "control_points", (None,) * d + (3,))
    w = r.array(obj["weights"], "weights", cp.shape[:-1])
    if np.any(w <= 0):
        r.fail("'weights' must be strictly positive")
    for k in range(d):
        need = cp.shape[k] + degrees[k] + 1
        if kv[k].size != need:
            r.fail(f"knots[{k}] has {kv[k].size} knots, but {cp.shape[k]} control points of degree "
                   f"{degrees[k]} need {need}")
    units = r.text(obj, "units", True)
    frame = r.text(obj, "frame", True)
    meta = r.meta(obj)
    try:
        spline = NURBS(tuple(kv), cp, tuple(degrees), weights=w, periodic=tuple(periodic))
    except InputError as exc:
        r.fail(str(exc))
    return NurbsDocument(spline, units, frame, meta)


def bezier_from_dict(obj, source: str = "<aortaiga.bezier object>") -> BezierDocument:
    """Validate an ``aortaiga.bezier`` v1 object.

    Raises:
        FileFormatError: naming ``source`` and the problem.
    """
    r = _Reader(source)
    r.header(obj, BEZIER_FORMAT)
    r.keys(obj, {"format", "version", "degrees", "periodic", "control_points", "weights", "elements"},
           {"units", "frame", "meta"}, "the object")
    degrees = r.int_list(obj["degrees"], "degrees")
    d = len(degrees)
    if d not in _KINDS:
        r.fail(f"'degrees' must have 1, 2 or 3 entries, got {d}")
    periodic = r.bool_list(obj["periodic"], "periodic", d)
    cp = r.array(obj["control_points"], "control_points", (None, 3))
    N = cp.shape[0]
    w = r.array(obj["weights"], "weights", (N,))
    if np.any(w <= 0):
        r.fail("'weights' must be strictly positive")
    elements = obj["elements"]
    if not isinstance(elements, list) or not elements:
        r.fail("'elements' must be a non-empty list")
    nloc = math.prod(p + 1 for p in degrees)
    # Arrays grow with the elements actually read: the declared degrees alone allocate nothing.
    ien, ops, bounds = [], [], []
    for e, el in enumerate(elements):
        what = f"elements[{e}]"
        if not isinstance(el, dict):
            r.fail(f"{what} must be a JSON object")
        r.keys(el, {"ien", "extraction", "param_bounds"}, set(), what)
        indices = r.int_list(el["ien"], f"{what}.ien", nloc)
        if any(i >= N for i in indices):
            r.fail(f"{what}.ien refers to a control point >= the {N} given")
        ien.append(indices)
        ops.append(r.array(el["extraction"], f"{what}.extraction", (nloc, nloc)))
        bounds.append(r.array(el["param_bounds"], f"{what}.param_bounds", (d, 2)))
        if np.any(bounds[e][:, 1] <= bounds[e][:, 0]):
            r.fail(f"{what}.param_bounds must have u0 < u1 in every direction, got {bounds[e].tolist()}")
    ien, ops, bounds = np.asarray(ien, dtype=np.int64), np.stack(ops), np.stack(bounds)
    n_el = tuple(int(np.unique(bounds[:, k, 0]).size) for k in range(d))
    ext = BezierExtraction(tuple(degrees), tuple(periodic), np.asarray(cp), np.asarray(w), ien, ops, bounds,
                           None, n_el)
    return BezierDocument(ext, r.text(obj, "units", False), r.text(obj, "frame", False), r.meta(obj))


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

