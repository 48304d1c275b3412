"""The cohort's table: one record per study, ``OUT/cohort.csv`` (appended as studies finish)
and ``OUT/cohort.json`` (rewritten atomically), and whether a study's outputs are complete.

Diameters are read at fixed landmarks of each segment (``ascending``, ``arch``,
``descending``, as ``sections.csv`` labels them): ``<segment>_mid_d_mm`` is the
area-equivalent diameter ``2 sqrt(A / pi)`` of the section nearest the middle of the segment
(by arc length), ``<segment>_max_d_mm`` the largest ``d_max_mm`` of its sections.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from pathlib import Path

from .._atomic import atomic_write_text

__all__ = ["COLUMNS", "SEGMENTS", "summarize", "complete", "CohortTable"]

SEGMENTS = ("ascending", "arch", "descending")
#: the columns of cohort.csv, in order
COLUMNS = (
    "id", "status", "reason", "stage", "time_s", "peak_rss_mb", "reconstruct_s", "modality",
    "seed_source", "partial", "centerline_length_mm",
    *[f"{seg}_{what}_d_mm" for seg in SEGMENTS for what in ("mid", "max")],
    "surface_vs_mc_median_mm", "surface_vs_mc_p95_mm", "min_jacobian_relative", "regular",
    "sections_sensitivity", "sections_precision", "elements", "resumed",
)


def _diameters(sections_csv: Path) -> dict:
    """The landmark diameters (module docstring) from a study's ``sections.csv``."""
    out: dict[str, float | None] = {f"{s}_{w}_d_mm": None for s in SEGMENTS for w in ("mid", "max")}
    try:
        with open(sections_csv, newline="") as f:
            rows = list(csv.DictReader(f))
    except OSError:
        return out
    for seg in SEGMENTS:
        mine = [r for r in rows if r.get("segment") == seg]
        if not mine:
            continue
        s = [float(r["s_mm"]) for r in mine]
        middle = 0.5 * (min(s) + max(s))
        mid = min(mine, key=lambda r: abs(float(r["s_mm"]) - middle))
        out[f"{seg}_mid_d_mm"] = round(2.0 * math.sqrt(float(mid["area_mm2"]) / math.pi), 3)
        out[f"{seg}_max_d_mm"] = round(max(float(r["d_max_mm"]) for r in mine), 3)
    return out


def summarize(report: dict, files: dict, folder: Path) -> dict:
    """The record fields of a successful study: its table figures from ``report`` and
    ``sections.csv``, and ``files``: ``{name: size in bytes}`` of what it wrote (checked on resume)."""
    q = report.get("quality", {})
    dist = q.get("nurbs_to_marching_cubes_mm", {})
    overlap = q.get("sections_vs_segmentation", {}).get("all", {})
    sizes = {}
    for name, path in files.items():
        p = Path(path)
        if p.is_file():
            sizes[p.relative_to(folder).as_posix() if p.is_relative_to(folder) else p.name] = p.stat().st_size
    return {
        "reconstruct_s": report.get("timings_s", {}).get("total"),
        "modality": report.get("input", {}).get("modality"),
        "seed_source": report.get("parameters", {}).get("seed_source"),
        "partial": bool(report.get("partial")),
        "centerline_length_mm": _round(report.get("sizes", {}).get("centerline_length_mm")),
        **_diameters(folder / "sections.csv"),
        "surface_vs_mc_median_mm": _round(dist.get("median"), 4),
        "surface_vs_mc_p95_mm": _round(dist.get("p95"), 4),
        "min_jacobian_relative": _round(q.get("surface", {}).get("min_jacobian_relative"), 4),
        "regular": q.get("surface", {}).get("regular"),
        "sections_sensitivity": _round(overlap.get("sensitivity"), 4),
        "sections_precision": _round(overlap.get("precision"), 4),
        "elements": report.get("sizes", {}).get("elements"),
        "files": sizes,
    }


def _round(x, digits: int = 3):
    return None if x is None or not math.isfinite(float(x)) else round(float(x), digits)


def complete(record: dict | None, folder: Path, fingerprint: str) -> bool:
    """Whether ``record`` describes complete, valid outputs in ``folder`` made with the same
    options: status ok, the same fingerprint, every file it lists there with its size, and a
    ``report.json`` that parses as an aortaiga report."""
    if not record or record.get("status") != "ok" or record.get("fingerprint") != fingerprint:
        return False
    files = record.get("files") or {}
    if "report.json" not in files:
        return False
    for name, size in files.items():
        try:
            if os.stat(folder / name).st_size != size:
                return False
        except OSError:
            return False
    try:
        return json.loads((folder / "report.json").read_text()).get("format") == "aortaiga.report"
    except (OSError, ValueError):
        return False


def _cell(value) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    return str(value)


class CohortTable:
    """``OUT/cohort.csv``, one row per finished study, appended and flushed to disk as each
    finishes (a killed run loses no row it reported), and ``OUT/cohort.json``.

    :meth:`start` writes the header and the rows already known (a resumed run's skipped
    studies) atomically, so the file never holds a row twice."""

    def __init__(self, out: Path):
        self.csv_path = Path(out) / "cohort.csv"
        self.json_path = Path(out) / "cohort.json"
        self._file = None

    def start(self, records: list[dict]) -> None:
        text = io.StringIO()
        writer = csv.writer(text, lineterminator="\n")
        writer.writerow(COLUMNS)
        for record in records:
            writer.writerow(_cell(record.get(c)) for c in COLUMNS)
        atomic_write_text(self.csv_path, text.getvalue())
        self._file = open(self.csv_path, "a", newline="", encoding="utf-8")
        self._writer = csv.writer(self._file, lineterminator="\n")

    def add(self, record: dict) -> None:
        self._writer.writerow(_cell(record.get(c)) for c in COLUMNS)
        self._file.flush()
        os.fsync(self._file.fileno())

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    def write_json(self, document: dict) -> None:
        atomic_write_text(self.json_path, json.dumps(document, indent=1, allow_nan=False))
