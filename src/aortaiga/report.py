"""Figures and the HTML report of a reconstruction (matplotlib, Agg backend).

Plain arrays in, PNG/HTML files out; all coordinates LPS mm. Used by :mod:`aortaiga.pipeline`.
The HTML file embeds its figures (base64 PNG), so it is one self-contained file.
"""

from __future__ import annotations

import base64
import dataclasses
import html
import io
import json
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from ._atomic import atomic_write_bytes, atomic_write_text

__all__ = [
    "SectionSignals",
    "ConvergenceSignal",
    "signals_figure",
    "sections_overlay_figure",
    "orthogonal_views_figure",
    "write_html_report",
]

_SEGMENT_COLOURS = {"ascending": "tab:red", "arch": "tab:orange", "descending": "tab:blue"}


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    buf = io.BytesIO()
    # No bbox_inches="tight": every figure is laid out by tight_layout already, and a tight
    # bounding box renders the whole figure a second time.
    fig.savefig(buf, format="png", dpi=110)
    _pyplot().close(fig)
    return atomic_write_bytes(path, buf.getvalue())


@dataclasses.dataclass(frozen=True)
class SectionSignals:
    """The sections' signals along the vessel.

    Attributes:
        s_mm: arclength of each section from the ascending end, shape ``(S,)``.
        d_min_mm, d_max_mm: section diameters, ``(S,)``.
        centres_lps: section centres, ``(S, 3)`` LPS mm.
        segments: ``S`` labels (ascending/arch/descending).
    """

    s_mm: np.ndarray
    d_min_mm: np.ndarray
    d_max_mm: np.ndarray
    centres_lps: np.ndarray
    segments: Sequence[str]


@dataclasses.dataclass(frozen=True)
class ConvergenceSignal:
    """The tracker's convergence signal: per-slice centroid distance ``values`` (mm) at the
    axial slices ``slice_index`` (``None``: 0, 1, ...), and the first arch slice K
    (``arch_index``, marked on the plot; ``None``: not found)."""

    values: np.ndarray
    slice_index: np.ndarray | None = None
    arch_index: int | None = None


def signals_figure(sections: SectionSignals, path: str | Path, convergence: ConvergenceSignal | None = None) -> Path:
    """Diameters and centroid coordinates along the vessel (the reference's Figs. 5.1-5.4) and
    the tracker's convergence signal (distance between consecutive centroids), as a PNG file
    at ``path``."""
    plt = _pyplot()
    n_rows = 3 if convergence is not None else 2
    fig, axes = plt.subplots(n_rows, 1, figsize=(8, 3.0 * n_rows))
    _plot_diameters(axes[0], sections)
    _plot_centres(axes[1], sections)
    if convergence is not None:
        _plot_convergence(axes[2], convergence)
    fig.tight_layout()
    return _save(fig, Path(path))


def _plot_diameters(ax, sections: SectionSignals) -> None:
    seg = np.asarray(sections.segments)
    s_mm, d_min_mm, d_max_mm = sections.s_mm, sections.d_min_mm, sections.d_max_mm
    for name, colour in _SEGMENT_COLOURS.items():
        sel = seg == name
        if np.any(sel):
            ax.plot(s_mm[sel], d_max_mm[sel], "o", ms=3, color=colour, label=f"{name} d_max")
            ax.plot(s_mm[sel], d_min_mm[sel], "x", ms=3, color=colour, label=f"{name} d_min")
    ax.set_xlabel("arclength from the ascending end s [mm]")
    ax.set_ylabel("diameter [mm]")
    ax.legend(fontsize=7, ncol=3)
    ax.grid(alpha=0.3)


def _plot_centres(ax, sections: SectionSignals) -> None:
    for k, name in enumerate("xyz"):
        ax.plot(sections.s_mm, sections.centres_lps[:, k], label=f"{name} (LPS)")
    ax.set_xlabel("s [mm]")
    ax.set_ylabel("centre [mm]")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)


def _plot_convergence(ax, convergence: ConvergenceSignal) -> None:
    values, arch_index = convergence.values, convergence.arch_index
    idx = np.arange(len(values)) if convergence.slice_index is None else convergence.slice_index
    ax.plot(idx, values, ".-")
    if arch_index is not None:
        ax.axvline(arch_index, color="tab:orange", ls="--", label=f"first arch slice K={arch_index}")
        ax.legend(fontsize=7)
    ax.set_xlabel("axial slice index")
    ax.set_ylabel("centroid step [mm]")
    ax.set_title("convergence signal")
    ax.grid(alpha=0.3)


def sections_overlay_figure(
    image: np.ndarray,
    affine: np.ndarray,
    section_points_lps: np.ndarray,
    path: str | Path,
    n_panels: int = 6,
) -> Path:
    """Sections drawn over the axial slices they lie closest to.

    Args:
        image: axial stack ``(n_slices, n_rows, n_cols)`` (axis 0 inferior -> superior).
        affine: its ``(4, 4)`` index -> LPS affine.
        section_points_lps: ``(S, N, 3)`` resampled section points.
    """
    return draw_sections_overlay(sections_overlay_panels(image, affine, section_points_lps, n_panels), path)


def sections_overlay_panels(image, affine, section_points_lps, n_panels: int = 6) -> list[dict]:
    """The data of :func:`sections_overlay_figure`'s panels: per chosen section the crop of its
    axial slice (``"crop"``, 2-D), the crop's ``"extent"`` in voxel indices, the section's
    fractional ``"rows"`` and ``"cols"`` and a ``"title"``. Small arrays, so the drawing can
    happen in another process."""
    inv = np.linalg.inv(affine)
    pts = np.asarray(section_points_lps, dtype=np.float64)
    idx = pts @ inv[:3, :3].T + inv[:3, 3]  # (S, N, 3) fractional (slice, row, col)
    # Prefer sections that are nearly axial (small spread in slice index) so the overlay is honest.
    spread = idx[..., 0].max(axis=1) - idx[..., 0].min(axis=1)
    order = np.argsort(spread)
    chosen = np.sort(order[: max(1, min(n_panels, len(order)))])
    panels = []
    for s in chosen:
        k = int(np.clip(np.rint(idx[s, :, 0].mean()), 0, image.shape[0] - 1))
        r, c = idx[s, :, 1], idx[s, :, 2]
        pad = max(10.0, 1.5 * (r.max() - r.min()))
        r0, r1 = int(max(0, r.min() - pad)), int(min(image.shape[1], r.max() + pad))
        c0, c1 = int(max(0, c.min() - pad)), int(min(image.shape[2], c.max() + pad))
        panels.append({
            "crop": np.array(image[k, r0:r1, c0:c1]),
            "extent": (c0 - 0.5, c1 - 0.5, r1 - 0.5, r0 - 0.5),
            "rows": r, "cols": c,
            "title": f"section {s} on slice {k} (spread {spread[s]:.1f} slices)",
        })
    return panels


def draw_sections_overlay(panels: Sequence[dict], path: str | Path) -> Path:
    """Draw :func:`sections_overlay_panels` into a PNG (written atomically)."""
    plt = _pyplot()
    cols = min(3, len(panels))
    rows = int(np.ceil(len(panels) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 4 * rows), squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for ax, panel in zip(axes.ravel(), panels):
        r, c = panel["rows"], panel["cols"]
        ax.imshow(panel["crop"], cmap="gray", extent=panel["extent"])
        ax.plot(np.r_[c, c[:1]], np.r_[r, r[:1]], "-", color="tab:red", lw=1)
        ax.plot(c[0], r[0], "o", color="yellow", ms=4)
        ax.set_title(panel["title"], fontsize=8)
    fig.tight_layout()
    return _save(fig, Path(path))


def orthogonal_views_figure(
    image: np.ndarray,
    affine: np.ndarray,
    surface_points_lps: np.ndarray,
    path: str | Path,
) -> Path:
    """Maximum-intensity projections of the axial stack in the three LPS planes with the NURBS
    surface sample points projected on top."""
    return draw_orthogonal_views(orthogonal_views(image, affine, surface_points_lps), path)


def orthogonal_views(image, affine, surface_points_lps) -> list[dict]:
    """The data of :func:`orthogonal_views_figure`: per view the MIP (``"image"``), the points'
    fractional pixel coordinates (``"x"``, ``"y"``), the pixel ``"aspect"``, whether the rows
    run upwards (``"flip"``) and a ``"title"``."""
    inv = np.linalg.inv(affine)
    idx = np.asarray(surface_points_lps, dtype=np.float64).reshape(-1, 3) @ inv[:3, :3].T + inv[:3, 3]
    sp = np.linalg.norm(affine[:3, :3], axis=0)
    views = [
        ("axial MIP (x right->left, y)", 0, idx[:, 2], idx[:, 1], sp[1] / sp[2], False),
        ("coronal MIP (x, z)", 1, idx[:, 2], idx[:, 0], sp[0] / sp[2], True),
        ("sagittal MIP (y, z)", 2, idx[:, 1], idx[:, 0], sp[0] / sp[1], True),
    ]
    return [{"title": title, "image": np.asarray(image).max(axis=axis), "x": px, "y": py,
             "aspect": float(aspect), "flip": flip}
            for title, axis, px, py, aspect, flip in views]


def draw_orthogonal_views(views: Sequence[dict], path: str | Path) -> Path:
    """Draw :func:`orthogonal_views` into a PNG (written atomically)."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(15, 5))
    for ax, v in zip(axes, views):
        ax.imshow(v["image"], cmap="gray", aspect=v["aspect"], origin="lower" if v["flip"] else "upper")
        ax.plot(v["x"], v["y"], ",", color="tab:red", alpha=0.5)
        ax.set_title(v["title"], fontsize=9)
        ax.axis("off")
    fig.tight_layout()
    return _save(fig, Path(path))


def _img_tag(path: Path) -> str:
    data = base64.b64encode(Path(path).read_bytes()).decode("ascii")
    return f'<img alt="{html.escape(Path(path).name)}" src="data:image/png;base64,{data}" style="max-width:100%">'


def write_html_report(path: str | Path, report: Mapping, figures: Mapping[str, Path]) -> Path:
    """One self-contained HTML page: the quality table from ``report`` and the figures."""
    quality = report.get("quality", {})
    rows = []

    def flatten(prefix: str, obj) -> None:
        for k, v in obj.items():
            if isinstance(v, Mapping):
                flatten(f"{prefix}{k}.", v)
            else:
                rows.append((f"{prefix}{k}", v))

    flatten("", quality)
    table = "\n".join(
        f"<tr><td>{html.escape(str(k))}</td><td>{html.escape(_fmt(v))}</td></tr>" for k, v in rows
    )
    parts = [
        "<!DOCTYPE html><html><head><meta charset='utf-8'><title>aortaiga reconstruction report</title>",
        "<style>body{font-family:sans-serif;max-width:1100px;margin:auto}td{padding:2px 8px;border-bottom:1px solid #ddd}</style>",
        "</head><body><h1>aortaiga reconstruction report</h1>",
        f"<p>aortaiga {html.escape(str(report.get('software', {}).get('aortaiga', '')))}; "
        "all coordinates in mm, DICOM patient coordinates (LPS).</p>",
    ]
    warning = report.get("input", {}).get("orientation_warning")
    if warning:
        parts.append("<p style='border:2px solid #c00;padding:6px;color:#900'><b>Orientation warning:</b> "
                     f"{html.escape(str(warning))}</p>")
    parts += [
        "<h2>Quality</h2><table>", table, "</table>",
    ]
    if report.get("refine_to_image"):
        parts.append(_refinement_section(report["refine_to_image"], report.get("truth")))
    for title, fig in figures.items():
        parts.append(f"<h2>{html.escape(title)}</h2>{_img_tag(fig)}")
    parts.append("<h2>report.json</h2><pre>" + html.escape(json.dumps(report, indent=1)[:20000]) + "</pre>")
    parts.append("</body></html>")
    return atomic_write_text(path, "\n".join(parts))


def _refinement_section(refinement: Mapping, truth: Mapping | None) -> str:
    """The fit to the image: its solve, and (with a phantom's truth) the surface's distance to
    the truth before and after, per segment, as an inline SVG bar chart."""
    rows = "".join(f"<tr><td>{html.escape(k)}</td><td>{html.escape(_fmt(v))}</td></tr>"
                   for k, v in refinement.items())
    out = f"<h2>Refinement to the image</h2><table>{rows}</table>"
    if not truth or "lofted" not in truth:
        return out
    before = truth["lofted"]["surface_by_segment_mm"]
    after = truth.get("surface_by_segment_mm", {})
    names = [n for n in before if n in after]
    return out + _before_after_svg(names, [before[n] for n in names], [after[n] for n in names])


def _before_after_svg(names, before, after, width: int = 640, height: int = 220) -> str:
    """Bars of the median and p95 distance to the truth (mm) per segment, lofted vs refined."""
    vals = [v for b, a in zip(before, after) for v in (b["median"], b["p95"], a["median"], a["p95"]) if v is not None]
    top = max(vals + [1e-6]) * 1.1
    group = (width - 60) / max(len(names), 1)
    bar = group / 5.0
    items = []
    colours = ("#9ecae1", "#3182bd", "#fdae6b", "#e6550d")
    for g, (name, b, a) in enumerate(zip(names, before, after)):
        x0 = 50 + g * group
        for k, v in enumerate((b["median"], a["median"], b["p95"], a["p95"])):
            h = 0.0 if v is None else (height - 40) * v / top
            items.append(f'<rect x="{x0 + k * bar:.1f}" y="{height - 20 - h:.1f}" width="{bar * 0.9:.1f}" '
                         f'height="{h:.1f}" fill="{colours[(k % 2) * 2 + k // 2]}"><title>{_fmt(v)} mm</title></rect>')
        items.append(f'<text x="{x0 + 2 * bar:.1f}" y="{height - 5}" text-anchor="middle" font-size="12">{html.escape(name)}</text>')
    items.append(f'<text x="5" y="15" font-size="12">distance to the truth, mm (max {top / 1.1:.3g}): '
                 'median lofted / refined, p95 lofted / refined</text>')
    return f'<svg width="{width}" height="{height}" xmlns="http://www.w3.org/2000/svg">{"".join(items)}</svg>'


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)
