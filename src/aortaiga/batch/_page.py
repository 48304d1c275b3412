"""``OUT/cohort.html``: the cohort at a glance (counts, the diameter distributions per segment,
the failures by reason) and a row per study linking to its own report."""

from __future__ import annotations

import collections
import html
import io
from pathlib import Path

from .._atomic import atomic_write_text
from ._table import SEGMENTS

__all__ = ["write_page"]


def _histograms(records: list[dict]) -> str:
    """Inline SVG: one histogram per segment of the mid and maximum diameters."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    ok = [r for r in records if r.get("status") == "ok"]
    fig = Figure(figsize=(3.2 * len(SEGMENTS), 2.6))
    for k, seg in enumerate(SEGMENTS):
        ax = fig.add_subplot(1, len(SEGMENTS), k + 1)
        for what, colour in (("mid", "tab:blue"), ("max", "tab:orange")):
            values = [r[f"{seg}_{what}_d_mm"] for r in ok if r.get(f"{seg}_{what}_d_mm") is not None]
            if values:
                ax.hist(values, bins=min(20, max(3, len(values))), alpha=0.6, color=colour,
                        label=f"{what} (n={len(values)})")
        ax.set_title(seg)
        ax.set_xlabel("diameter (mm)")
        if ax.has_data():
            ax.legend(fontsize=7)
        else:
            ax.text(0.5, 0.5, "no study", ha="center", va="center", transform=ax.transAxes)
    fig.tight_layout()
    buffer = io.StringIO()
    fig.savefig(buffer, format="svg")
    text = buffer.getvalue()
    return text[text.find("<svg"):]


def _failures(records: list[dict]) -> str:
    by_reason = collections.Counter((r.get("stage", ""), r.get("reason", "")) for r in records if r.get("status") != "ok")
    if not by_reason:
        return "<p>No study failed.</p>"
    rows = "".join(f"<tr><td>{n}</td><td>{html.escape(stage)}</td><td>{html.escape(reason)}</td></tr>"
                   for (stage, reason), n in by_reason.most_common())
    return f"<table><tr><th>studies</th><th>stage</th><th>reason</th></tr>{rows}</table>"


def _fmt(value, spec: str) -> str:
    return "" if value is None else format(value, spec)


def _study_rows(records: list[dict], out: Path) -> str:
    cells = []
    for r in records:
        sid = html.escape(r["id"])
        link = f'<a href="{sid}/report.html">{sid}</a>' if (out / r["id"] / "report.html").exists() else sid
        d = " / ".join(_fmt(r.get(f"{s}_mid_d_mm"), ".1f") for s in SEGMENTS)
        cells.append(
            f"<tr><td>{link}</td><td>{html.escape(r.get('status', ''))}</td>"
            f"<td>{_fmt(r.get('centerline_length_mm'), '.1f')}</td><td>{d}</td>"
            f"<td>{_fmt(r.get('surface_vs_mc_median_mm'), '.3f')}</td><td>{_fmt(r.get('time_s'), '.1f')}</td>"
            f"<td>{html.escape(r.get('reason', ''))}</td></tr>")
    return ("<table><tr><th>study</th><th>status</th><th>centerline (mm)</th>"
            "<th>mid diameter asc / arch / desc (mm)</th><th>surface vs marching cubes, median (mm)</th>"
            "<th>time (s)</th><th>reason</th></tr>" + "".join(cells) + "</table>")


def write_page(out, records: list[dict], timing: dict) -> Path:
    """Write ``OUT/cohort.html`` (atomically) and return its path."""
    out = Path(out)
    ok = sum(r.get("status") == "ok" for r in records)
    ratio = timing.get("ratio")
    page = f"""<!DOCTYPE html>
<html><head><meta charset="utf-8"><title>aortaiga cohort</title>
<style>body{{font-family:sans-serif;margin:2em}} table{{border-collapse:collapse}}
td,th{{border:1px solid #ccc;padding:2px 6px;font-size:90%}}</style></head><body>
<h1>aortaiga cohort</h1>
<p>{len(records)} studies: {ok} reconstructed, {len(records) - ok} failed. Wall time {timing.get('wall_s', 0):.1f} s
for {timing.get('sum_study_s', 0):.1f} s of study time on {timing.get('workers', 0)} workers
{'' if ratio is None else f'(ratio {ratio:.2f})'}. Geometry in mm; diameters as in cohort.csv.</p>
<h2>Diameters per segment</h2>
{_histograms(records)}
<h2>Failures by reason</h2>
{_failures(records)}
<h2>Studies</h2>
{_study_rows(records, out)}
</body></html>
"""
    return atomic_write_text(out / "cohort.html", page)
