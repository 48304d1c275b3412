"""The schema of the ``aortaiga.nurbs`` and ``aortaiga.bezier`` JSON objects (version 1), checked
on plain Python and NumPy: no spline is built and JAX is not imported.

:func:`check_nurbs_object` and :func:`check_bezier_object` return the checked content as NumPy
arrays (:class:`NurbsFields`, :class:`BezierFields`); :mod:`aortaiga.iga.files` builds the
:class:`~aortaiga.splines.NURBS` or :class:`~aortaiga.splines.BezierExtraction` from them when a
command computes, and the command line's ``info`` describes a file from them alone. Every
problem raises :class:`aortaiga.errors.FileFormatError` with a one-line message naming the source.

The checks of a spline's knot vectors against its net (multiplicities, periodic spacing, the
seam of a periodic net) belong to :class:`aortaiga.splines.NURBS` and run when it is built.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from .._resources import check_memory
from .._spline_checks import check_periodic_seam, validate_knot_vector
from ..errors import FileFormatError, InputError

__all__ = [
    "NURBS_FORMAT",
    "BEZIER_FORMAT",
    "MULTIPATCH_FORMAT",
    "FORMAT_VERSION",
    "JSON_PARSE_FACTOR",
    "KINDS",
    "NurbsFields",
    "BezierFields",
    "JsonReader",
    "load_json",
    "check_nurbs_object",
    "check_bezier_object",
]

#: Peak memory of reading a JSON file, per byte of it (text, parsed objects, arrays).
JSON_PARSE_FACTOR = 8
NURBS_FORMAT = "aortaiga.nurbs"
BEZIER_FORMAT = "aortaiga.bezier"
#: the format name of :mod:`aortaiga.iga.multipatch_files` (whose patches are ``aortaiga.nurbs`` objects)
MULTIPATCH_FORMAT = "aortaiga.multipatch"
FORMAT_VERSION = 1
#: parametric dimension -> the ``kind`` of the spline
KINDS = {1: "curve", 2: "surface", 3: "volume"}


class NurbsFields(NamedTuple):
    """The checked content of an ``aortaiga.nurbs`` v1 object, ``d`` parametric directions.

    Attributes:
        knots: ``d`` float64 knot vectors, each ``(n_k + p_k + 1,)``, non-decreasing.
        control_points: float64 ``(n_1, ..., n_d, 3)``, finite (periodic duplicates included).
        degrees: ``d`` ints ``>= 0``.
        weights: float64 ``(n_1, ..., n_d)``, finite and strictly positive.
        periodic: ``d`` bools.
        units, frame: the file's non-empty strings (``"mm"``, ``"LPS"``).
        meta: the ``meta`` object, or ``None`` if absent.
    """

    knots: tuple[np.ndarray, ...]
    control_points: np.ndarray
    degrees: tuple[int, ...]
    weights: np.ndarray
    periodic: tuple[bool, ...]
    units: str
    frame: str
    meta: dict | None

    @property
    def kind(self) -> str:
        """``"curve"``, ``"surface"`` or ``"volume"``."""
        return KINDS[len(self.degrees)]


class BezierFields(NamedTuple):
    """The checked content of an ``aortaiga.bezier`` v1 object: ``E`` elements, ``N`` control
    points, ``d`` directions, ``n_loc = prod(p_k + 1)`` functions per element.

    Attributes:
        degrees: ``d`` ints ``>= 0``.
        periodic: ``d`` bools.
        control_points: float64 ``(N, 3)``, finite.
        weights: float64 ``(N,)``, finite and strictly positive.
        ien: int64 ``(E, n_loc)``, indices into the control points.
        operators: float64 ``(E, n_loc, n_loc)``, the extraction operator of each element.
        param_bounds: float64 ``(E, d, 2)``, ``u0 < u1`` of each element in each direction.
        n_elements: elements per direction, ``d`` ints (distinct ``u0`` of the bounds).
        units, frame: the file's strings, ``None`` if absent.
        meta: the ``meta`` object, or ``None`` if absent.
    """

    degrees: tuple[int, ...]
    periodic: tuple[bool, ...]
    control_points: np.ndarray
    weights: np.ndarray
    ien: np.ndarray
    operators: np.ndarray
    param_bounds: np.ndarray
    n_elements: tuple[int, ...]
    units: str | None
    frame: str | None
    meta: dict | None


class JsonReader:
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


def load_json(path: str | os.PathLike) -> tuple[Any, str]:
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


def check_nurbs_object(obj, source: str = "<aortaiga.nurbs object>") -> NurbsFields:
    """Check an ``aortaiga.nurbs`` v1 object (parsed JSON) against the schema.

    Raises:
        FileFormatError: naming ``source`` and the problem.
    """
    r = JsonReader(source)
    r.header(obj, NURBS_FORMAT)
    r.keys(obj, {"format", "version", "kind", "degrees", "knots", "periodic", "control_points",
                 "weights", "units", "frame"}, {"meta"}, "the object")
    degrees = r.int_list(obj["degrees"], "degrees")
    d = len(degrees)
    if d not in KINDS:
        r.fail(f"'degrees' must have 1, 2 or 3 entries, got {d}")
    if obj["kind"] != KINDS[d]:
        r.fail(f"kind {obj['kind']!r} does not match {d} parametric direction(s) (expected {KINDS[d]!r})")
    periodic = r.bool_list(obj["periodic"], "periodic", d)
    knots = obj["knots"]
    if not isinstance(knots, list) or len(knots) != d:
        r.fail(f"'knots' must be a list of {d} knot vector(s)")
    kv = [r.array(u, f"knots[{k}]", (None,)) for k, u in enumerate(knots)]
    for k, u in enumerate(kv):
        if np.any(np.diff(u) < 0):
            i = int(np.flatnonzero(np.diff(u) < 0)[0])
            r.fail(f"knots[{k}] is not non-decreasing "
                   f"(knot {i + 1} = {float(u[i + 1])!r} < knot {i} = {float(u[i])!r})")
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
    _check_spline(kv, cp, degrees, w, periodic, source)
    return NurbsFields(tuple(kv), cp, tuple(degrees), w, tuple(periodic), units, frame, meta)


def _check_spline(kv, cp, degrees, w, periodic, source: str) -> None:
    """The spline's own checks (knot multiplicities, periodic spacing, the seam of a periodic
    net), as :class:`aortaiga.splines.NURBS` runs them when it is built, in the same order and
    with the same messages, but without JAX (:mod:`aortaiga._spline_checks`)."""
    try:
        for k, (u, p, per) in enumerate(zip(kv, degrees, periodic)):
            validate_knot_vector(u, p, n_control=cp.shape[k], periodic=per, name=f"knot vector {k}")
        for k, (p, per) in enumerate(zip(degrees, periodic)):
            if per and p > 0:
                check_periodic_seam(cp, w, k, p)
    except InputError as exc:
        raise FileFormatError(f"{source}: {exc}") from None


def check_bezier_object(obj, source: str = "<aortaiga.bezier object>") -> BezierFields:
    """Check an ``aortaiga.bezier`` v1 object (parsed JSON) against the schema.

    Raises:
        FileFormatError: naming ``source`` and the problem.
    """
    r = JsonReader(source)
    r.header(obj, BEZIER_FORMAT)
    r.keys(obj, {"format", "version", "degrees", "periodic", "control_points", "weights", "elements"},
           {"units", "frame", "meta"}, "the object")
    degrees = r.int_list(obj["degrees"], "degrees")
    d = len(degrees)
    if d not in KINDS:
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
    ien, ops, bounds = _bezier_elements(r, elements, math.prod(p + 1 for p in degrees), d, N)
    n_el = tuple(int(np.unique(bounds[:, k, 0]).size) for k in range(d))
    return BezierFields(tuple(degrees), tuple(periodic), cp, w, ien, ops, bounds, n_el,
                        r.text(obj, "units", False), r.text(obj, "frame", False), r.meta(obj))


def _bezier_elements(r: JsonReader, elements: list, nloc: int, d: int, N: int):
    """``(ien, operators, param_bounds)`` of the ``elements`` list, each entry checked: ``nloc``
    indices below ``N``, an ``(nloc, nloc)`` operator, ``(d, 2)`` bounds with ``u0 < u1``."""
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
    return np.asarray(ien, dtype=np.int64), np.stack(ops), np.stack(bounds)
