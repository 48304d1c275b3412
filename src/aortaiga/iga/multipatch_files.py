"""The ``aortaiga.multipatch`` JSON file (version 1): a conforming multi-patch solid.

One JSON object::

    {"format": "aortaiga.multipatch", "version": 1, "kind": "volume" | "surface",
     "names": ["core", "outer_0", ...],
     "boundaries": {"wall": [[1, "v_end"], ...], "inlet": [[0, "w_start"], ...], ...},
     "patches": [<aortaiga.nurbs v1 object>, ...],
     "units": "mm", "frame": "LPS", "meta": {...}   (meta optional)}

Each entry of ``patches`` is a complete ``aortaiga.nurbs`` v1 object (so any reader of that
format reads one patch), open in every direction; patches that touch share the control points
and weights of their common face exactly. ``boundaries`` names faces by patch index and side
(``u_start``, ``u_end``, ``v_start``, ``v_end``, ``w_start``, ``w_end``). Written atomically;
read strictly (:class:`~aortaiga.errors.FileFormatError` naming the file and the problem).
"""

from __future__ import annotations

import os
from pathlib import Path

from .._atomic import atomic_write_text
from ..errors import FileFormatError, InputError
from ._document_json import FORMAT_VERSION, MULTIPATCH_FORMAT
from ._document_json import JsonReader as _Reader
from ._document_json import load_json as _load_json
from .files import _dumps, nurbs_from_dict, nurbs_to_dict
from .multipatch import SIDES, MultiPatch

__all__ = ["MULTIPATCH_FORMAT", "multipatch_to_dict", "multipatch_from_dict", "write_multipatch",
           "read_multipatch"]


def multipatch_to_dict(solid: MultiPatch, units: str = "mm", frame: str = "LPS",
                       meta: dict | None = None) -> dict:
    """The ``aortaiga.multipatch`` v1 object of ``solid``."""
    if not isinstance(solid, MultiPatch):
        raise InputError(f"expected an aortaiga.iga.MultiPatch, got {type(solid).__name__}")
    obj = {
        "format": MULTIPATCH_FORMAT,
        "version": FORMAT_VERSION,
        "kind": solid.kind,
        "names": list(solid.names),
        "boundaries": {k: [[int(i), s] for i, s in v] for k, v in solid.boundaries.items()},
        "patches": [nurbs_to_dict(p, units, frame) for p in solid.patches],
        "units": units,
        "frame": frame,
    }
    if meta is not None:
        obj["meta"] = meta
    return obj


def write_multipatch(path: str | os.PathLike, solid: MultiPatch, *, units: str = "mm",
                     frame: str = "LPS", meta: dict | None = None) -> Path:
    """Write ``solid`` as an ``aortaiga.multipatch`` v1 file (atomically); returns the path."""
    return atomic_write_text(path, _dumps(multipatch_to_dict(solid, units, frame, meta)))


def multipatch_from_dict(obj, source: str = "<aortaiga.multipatch object>") -> MultiPatch:
    """Validate an ``aortaiga.multipatch`` v1 object and build the :class:`MultiPatch`.

    Raises:
        FileFormatError: naming ``source`` and the problem.
    """
    r = _Reader(source)
    r.header(obj, MULTIPATCH_FORMAT)
    r.keys(obj, {"format", "version", "kind", "names", "boundaries", "patches", "units", "frame"},
           {"meta"}, "the object")
    patches_in, names = obj["patches"], obj["names"]
    if not isinstance(patches_in, list) or not patches_in:
        r.fail("'patches' must be a non-empty list of aortaiga.nurbs objects")
    if (not isinstance(names, list) or len(names) != len(patches_in)
            or not all(isinstance(n, str) and n for n in names) or len(set(names)) != len(names)):
        r.fail(f"'names' must be {len(patches_in)} distinct non-empty strings, one per patch")
    patches = [nurbs_from_dict(p, f"{source}: patches[{i}]").spline for i, p in enumerate(patches_in)]
    kinds = {p.kind for p in patches}
    if kinds != {obj["kind"]}:
        r.fail(f"kind {obj['kind']!r} does not match the patches ({', '.join(sorted(kinds))})")
    for i, p in enumerate(patches):
        if any(p.periodic):
            r.fail(f"patches[{i}] is periodic; the patches of a multi-patch are open")
    bnd = obj["boundaries"]
    if not isinstance(bnd, dict):
        r.fail("'boundaries' must be an object {label: [[patch, side], ...]}")
    boundaries = {}
    for label, faces in bnd.items():
        if not isinstance(faces, list):
            r.fail(f"boundaries[{label!r}] must be a list of [patch, side] pairs")
        out = []
        for face in faces:
            ok = (isinstance(face, list) and len(face) == 2 and isinstance(face[0], int)
                  and not isinstance(face[0], bool) and 0 <= face[0] < len(patches) and face[1] in SIDES)
            if not ok:
                r.fail(f"boundaries[{label!r}] has a bad face {face!r}: expected [patch index < "
                       f"{len(patches)}, one of {', '.join(SIDES)}]")
            out.append((face[0], face[1]))
        boundaries[label] = tuple(out)
    r.text(obj, "units", True)
    r.text(obj, "frame", True)
    r.meta(obj)
    try:
        return MultiPatch(tuple(patches), tuple(names), boundaries)
    except InputError as exc:
        raise FileFormatError(f"{source}: {exc}") from None


def read_multipatch(path: str | os.PathLike) -> MultiPatch:
    """Read an ``aortaiga.multipatch`` v1 file (strict; see module docstring)."""
    obj, source = _load_json(path)
    return multipatch_from_dict(obj, source)
