"""IGES 5.3 file with one Rational B-Spline Surface entity (type 128) for CAD tools.

Sections (fixed 80-column records; columns 73-80 hold the section letter and sequence
number): Start (S), Global (G, units flag 2 = mm by default), Directory Entry (D, two records
per entity), Parameter Data (P: 64 data columns, then the DE pointer), Terminate (T).

Entity 128 parameters (IGES 5.3 §4.25):
``128, K1, K2, M1, M2, PROP1..PROP5, S(-M1..N1+M1), T(-M2..N2+M2), W(0,0)..W(K1,K2),
X Y Z (0,0)..(K1,K2), U0, U1, V0, V1`` with ``K = n - 1`` (upper control-point index),
``M`` the degree, knots in full, weights and points with the first index fastest.

* ``PROP1``/``PROP2`` (closed in ``u``/``v``) are set from the geometry: 1 when the first and
  last control-point rows coincide (clamped closed) or the direction is periodic.
* ``PROP4``/``PROP5`` (periodic in ``u``/``v``) are 1 for aortaiga-periodic directions, which
  are written as they are stored: the wrapped net with the unclamped periodic knot vector, a
  valid B-spline on ``[U0, U1] = [U[p], U[n]]`` (exact geometry, ``C^{p-1}`` at the seam).
* ``PROP3`` = 0 (rational) unless all weights are 1; ``U0, U1, V0, V1`` = the domain.
"""

from __future__ import annotations

import datetime as _dt
import os
from pathlib import Path

import numpy as np

from .._atomic import atomic_write_text
from ..errors import ExportError
from .export_common import check_surface, export_options

__all__ = ["iges_text", "write_iges", "IGES_UNITS"]

#: IGES global unit flags for the unit names aortaiga uses.
IGES_UNITS = {"mm": (2, "MM"), "m": (6, "M"), "cm": (10, "CM"), "in": (1, "IN")}


def _hollerith(s: str) -> str:
    return f"{len(s)}H{s}"


def _num(x: float) -> str:
    # IGES reals: 'D' exponent marks double precision; repr is round-trip exact
    return repr(float(x)).replace("e", "D")


def _records(tokens: list[str], width: int, end: str) -> list[str]:
    """Pack ``tokens`` (joined by ``,``, terminated by ``end``) into lines of ``width``."""
    lines, cur = [], ""
    for k, tok in enumerate(tokens):
        tok = tok + (end if k == len(tokens) - 1 else ",")
        if len(tok) > width:
            raise ExportError(f"an IGES field is longer than {width} characters: {tok[:20]}...")
        if len(cur) + len(tok) > width:
            lines.append(cur)
            cur = ""
        cur += tok
    lines.append(cur)
    return lines


def _closed(cp: np.ndarray, axis: int) -> bool:
    first = np.take(cp, 0, axis=axis)
    last = np.take(cp, -1, axis=axis)
    scale = max(1.0, float(np.abs(cp).max()))
    return bool(np.allclose(first, last, rtol=0, atol=1e-12 * scale))


def iges_text(spline, *, units: str = "mm", name: str = "aortaiga surface") -> str:
    """The IGES text of a NURBS surface (module docstring).

    Args:
        spline: NURBS surface in 3-D.
        units: ``"mm"`` (default), ``"cm"``, ``"m"`` or ``"in"`` (the Global section unit flag).
        name: product identification written to the Global section.

    Raises:
        ExportError: not a NURBS surface in 3-D, or unknown units.
    """
    check_surface(spline, "the IGES exporter")
    if units not in IGES_UNITS:
        raise ExportError(f"IGES units must be one of {', '.join(IGES_UNITS)}, got {units!r}")
    flag, unit_name = IGES_UNITS[units]
    cp = np.asarray(spline.control_points, dtype=np.float64)
    w = np.asarray(spline.weights, dtype=np.float64)
    (U, V) = (np.asarray(k, dtype=np.float64) for k in spline.knots)
    (p, q) = spline.degrees
    nu, nv = w.shape
    (u0, u1), (v0, v1) = spline.domain
    closed = [spline.periodic[k] or _closed(cp, k) for k in range(2)]
    polynomial = int(bool(np.all(w == 1.0)))
    params = ["128", str(nu - 1), str(nv - 1), str(p), str(q), str(int(closed[0])),
              str(int(closed[1])), str(polynomial), str(int(spline.periodic[0])),
              str(int(spline.periodic[1]))]
    params += [_num(x) for x in U] + [_num(x) for x in V]
    params += [_num(w[i, j]) for j in range(nv) for i in range(nu)]
    for j in range(nv):
        for i in range(nu):
            params += [_num(c) for c in cp[i, j]]
    params += [_num(u0), _num(u1), _num(v0), _num(v1)]
    p_lines = _records(params, 64, ";")
    p_records = [f"{ln:<64}{1:>8}P{k + 1:>7}" for k, ln in enumerate(p_lines)]

    now = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%d.%H%M%S")
    extent = float(np.abs(cp).max()) if cp.size else 1.0
    glob = [
        "1H,", "1H;", _hollerith(name), _hollerith("aortaiga.igs"), _hollerith("aortaiga"),
        _hollerith("aortaiga IGES 128 writer"), "32", "38", "6", "308", "15", _hollerith(name),
        "1.0", str(flag), _hollerith(unit_name), "1", "0.0", _hollerith(now),
        _num(1e-9 * max(1.0, extent)), _num(extent), _hollerith("aortaiga"), _hollerith("aortaiga"),
        "11", "0", _hollerith(now),
    ]
    g_lines = _records(glob, 72, ";")
    start = ["NURBS surface exported by aortaiga (IGES 5.3, entity 128)."]
    out = [f"{s:<72}S{k + 1:>7}" for k, s in enumerate(start)]
    out += [f"{g:<72}G{k + 1:>7}" for k, g in enumerate(g_lines)]
    d1 = [128, 1, 0, 0, 0, 0, 0, 0]
    d2 = [128, 0, 0, len(p_records), 0, 0, 0]
    out.append("".join(f"{x:>8}" for x in d1) + f"{'00000000':>8}D{1:>7}")
    out.append("".join(f"{x:>8}" for x in d2) + f"{'NURBS':>8}{0:>8}D{2:>7}")
    out += p_records
    out.append(f"S{len(start):>7}G{len(g_lines):>7}D{2:>7}P{len(p_records):>7}{'':40}T{1:>7}")
    bad = [ln for ln in out if len(ln) != 80]
    if bad:
        raise ExportError(f"internal error: IGES record of length {len(bad[0])} != 80")
    return "\n".join(out) + "\n"


@export_options("units", "name")
def write_iges(spline, path: str | os.PathLike, *, units: str = "mm", name: str = "aortaiga surface") -> Path:
    """Write :func:`iges_text` to ``path`` atomically; returns the path."""
    return atomic_write_text(path, iges_text(spline, units=units, name=name))
