"""Composition of the stages as plain function calls: imaging -> geometry -> fitting -> iga.

The only module (with :mod:`aortaiga.cli`) that reaches across layers.
"""

from __future__ import annotations


# === NURBS files: refine / extract / describe (aortaiga.nurbs, aortaiga.bezier) ============
def refine_file(input, output, insert=None, elevate=None, h: int = 1, k_refine: bool = False):
    """Read an ``aortaiga.nurbs`` file, refine it exactly and write the result.

    Args:
        input, output: paths (``output`` is written atomically; nothing is written on error).
        insert: ``{'u': [knots] | None, 'v': ..., 'w': ...}`` knots to insert.
        elevate: ``{'u': t, ...}`` degree elevation per direction.
        h: split every element into ``h`` parts (all directions).
        k_refine: elevate first, then insert (k-refinement); default p-refinement.

    Returns:
        The output path. Units, frame and meta are carried over unchanged.
    """
    from pathlib import Path

    from ._atomic import check_writable
    from .iga.files import read_nurbs_document, write_nurbs
    from .splines.refine import check_refinement_memory, refine

    check_writable(output)
    doc = read_nurbs_document(input)
    order = "k" if k_refine else "p"
    check_refinement_memory(doc.spline, insert, h, elevate, write_json=True)
    out = refine(doc.spline, insert=insert, h=h, elevate=elevate, order=order)
    return Path(write_nurbs(output, out, units=doc.units, frame=doc.frame, meta=doc.meta))


def extract_file(input, output):
    """Read an ``aortaiga.nurbs`` file and write its Bézier extraction as ``aortaiga.bezier``
    (refused up front when it would not fit in memory: :func:`aortaiga._budget.check_extract`)."""
    from pathlib import Path

    from ._atomic import check_writable
    from ._budget import check_extract
    from .iga.files import read_nurbs_document, write_bezier
    from .splines.bezier import bezier_extraction, element_count

    check_writable(output)
    doc = read_nurbs_document(input)
    check_extract(element_count(doc.spline), doc.spline.degrees, "extracting this spline")
    ext = bezier_extraction(doc.spline)
    return Path(write_bezier(output, ext, units=doc.units, frame=doc.frame, meta=doc.meta))


def _describe_nurbs(doc) -> str:
    import numpy as np

    from .splines.knots import knot_multiplicities

    s = doc.spline
    lines = [
        f"aortaiga.nurbs v1: {s.kind}, {'rational' if s.rational else 'non-rational'}, "
        f"units {doc.units}, frame {doc.frame}, control net {list(s.shape)} (stored)"
    ]
    n_fun, n_el = [], []
    for k, (u, p, per) in enumerate(zip(s.knots, s.degrees, s.periodic)):
        u = np.asarray(u)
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
    if doc.meta:
        lines.append(f"meta keys: {', '.join(sorted(doc.meta))}")
    return "\n".join(lines)


def _describe_bezier(doc) -> str:
    ext = doc.extraction
    return "\n".join([
        f"aortaiga.bezier v1: degrees {list(ext.degrees)}, periodic {list(ext.periodic)}, "
        f"units {doc.units}, frame {doc.frame}",
        f"elements: {ext.ien.shape[0]} ({' x '.join(map(str, ext.n_elements))}), "
        f"{ext.n_local} functions per element, {ext.control_points.shape[0]} global functions",
    ])


def _describe_series_orientation(path) -> str:
    """``info``'s orientation check of the series ``reconstruct`` would read from ``path``
    (:mod:`aortaiga.imaging.orientation_check`), or why it could not be made."""
    import warnings

    from .errors import AortaigaError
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
    from pathlib import Path

    from .iga.files import BezierDocument, read_json_file
    from .imaging.dicom import _has_preamble

    p = Path(path)
    if p.is_dir() or p.suffix.lower() == ".dcm" or (p.is_file() and _has_preamble(p)):
        from .imaging import describe_series

        return describe_series(p, keep_descriptions=keep_descriptions) + _describe_series_orientation(p)
    from .imaging.formats import VOLUME_SUFFIXES, describe_volume_file

    if p.name.lower().endswith(VOLUME_SUFFIXES):
        return describe_volume_file(p)
    solid = _read_solid(p)
    if solid is not None:
        return _describe_solid(solid)
    doc = read_json_file(p)
    return _describe_bezier(doc) if isinstance(doc, BezierDocument) else _describe_nurbs(doc)


def _describe_solid(solid) -> str:
    """Patches (degrees, elements, control net), named boundaries and the topology of an
    ``aortaiga.multipatch`` solid."""
    from .iga.multipatch import global_numbering, patch_topology

    lines = [f"aortaiga.multipatch v1: {solid.kind}, {len(solid.patches)} patches"]
    for name, patch in zip(solid.names, solid.patches):
        lines.append(f"  {name}: degrees {list(patch.degrees)}, control net {list(patch.shape)}, "
                     f"{_elements([patch])} elements{', rational' if patch.rational else ''}")
    for label, faces in solid.boundaries.items():
        lines.append(f"boundary {label}: " + ", ".join(f"{solid.names[i]}.{side}" for i, side in faces))
    if solid.kind == "volume":
        top = patch_topology(solid.patches)
        lines.append(f"topology: {top.n_vertices} vertices, {len(top.edges)} edges, "
                     f"{len(top.interfaces)} shared faces, {len(top.boundary_faces)} boundary faces")
    n = global_numbering(solid.patches).control_points.shape[0]
    lines.append(f"total: {_elements(solid.patches)} elements, {n} distinct control points")
    return "\n".join(lines)


# === reconstruct / demo ====================================================================
import dataclasses as _dc  # noqa: E402
import time as _time  # noqa: E402
from collections.abc import Callable as _Callable  # noqa: E402


def _quiet(message: str) -> None:
    pass


@_dc.dataclass
class ReconstructionResult:
    """What :func:`reconstruct` produced.

    Attributes:
        out_dir: the output folder.
        files: ``{name: path}`` of every file written.
        surface: the lofted lumen surface (:class:`aortaiga.splines.NURBS`, LPS mm; u periodic
            around the vessel, v from the ascending end to the descending end).
        report: the ``report.json`` content.
        tracking, centerline, sections: the intermediate results (see their modules).
    """

    out_dir: object
    files: dict
    surface: object
    report: dict
    tracking: object = None
    centerline: object = None
    sections: object = None

    def summary(self) -> str:
        q = self.report.get("quality", {})
        dist = q.get("nurbs_to_marching_cubes_mm", {})
        lines = [
            f"aortaiga: reconstruction written to {self.out_dir}",
            f"  surface: {self.report['sizes']['control_net']} control points, "
            f"{self.report['sizes']['elements']} Bezier elements, centerline "
            f"{self.report['sizes']['centerline_length_mm']:.1f} mm",
        ]
        if dist:
            lines.append(
                f"  NURBS vs marching cubes: mean {dist['mean']:.3f} mm, p95 {dist['p95']:.3f} mm, max {dist['max']:.3f} mm"
            )
        if "truth" in self.report:
            t = self.report["truth"]
            lines.append(
                f"  vs phantom truth: surface median {t['surface_median_mm']:.3f} mm, p95 {t['surface_p95_mm']:.3f} mm, "
                f"centerline mean {t['centerline_mean_mm']:.3f} mm"
            )
        surf = q.get("surface", {})
        if surf:
            lines.append(
                f"  surface regular: {surf.get('regular')} (min |Su x Sv| / median {surf.get('min_jacobian_relative', 0):.3f}, "
                f"normals {surf.get('normals_orientation')})"
            )
        ref = self.report.get("refine_to_image")
        if ref and ref.get("applied"):
            lines.append(f"  refined to the image: edge offset {ref['edge_offset_before_mm']:.3f} -> "
                         f"{ref['edge_offset_after_mm']:.3f} mm (median), {ref['seconds']:.1f} s")
        if self.report.get("input", {}).get("orientation_warning"):
            lines.append("  warning: the image contradicts the header's orientation; the results are in the "
                         "header's frame (report.json input.orientation_warning)")
        left_out = self.report.get("parameters", {}).get("sections_left_out_s_mm") or []
        if left_out:
            lines.append(f"  {len(left_out)} flagged sections left out of the loft (see report.json)")
        if self.report.get("partial"):
            for st in self.report["tracking"]["stops"]:
                if not st["natural"]:
                    lines.append(f"  PARTIAL: tracking stopped early, {st['description']}")
        lines.append(f"  total {self.report['timings_s']['total']:.1f} s")
        for name in sorted(self.files):
            lines.append(f"  {name}")
        return "\n".join(lines)


def _software_versions() -> dict:
    import importlib.metadata as md

    out = {}
    for name in ["aortaiga", "jax", "jaxlib", "optimistix", "lineax", "equinox", "numpy", "scipy",
                 "pydicom", "scikit-image", "meshio", "nibabel"]:
        try:
            out[name] = md.version(name)
        except md.PackageNotFoundError:
            out[name] = None
    import platform

    out["python"] = platform.python_version()
    return out


def _seed_from_args(volume, axial, seed_lps, seed_voxel):
    """The seed in LPS mm from ``--seed`` (LPS) or ``--seed-voxel I J K`` (column, row, slice
    of the series as stored), or found automatically on the axial stack."""
    import numpy as np

    from .errors import SeedError
    from .imaging.seed import find_descending_aorta_seed

    if seed_lps is not None:
        seed = np.asarray(seed_lps, dtype=np.float64)
        if seed.shape != (3,) or not np.all(np.isfinite(seed)):
            raise SeedError("--seed needs three finite numbers X Y Z (LPS mm)")
        return seed, "given (LPS)"
    if seed_voxel is not None:
        i, j, k = (int(v) for v in seed_voxel)
        index = np.array([k, j, i], dtype=np.float64)  # array axis order (slice, row, column)
        if not volume.contains_index(index):
            raise SeedError(
                f"--seed-voxel {i} {j} {k} (column, row, slice) lies outside the series of "
                f"{volume.shape[2]} columns x {volume.shape[1]} rows x {volume.shape[0]} slices"
            )
        return volume.index_to_lps(index), "given (voxel)"
    return find_descending_aorta_seed(axial), "automatic"


def _higher_automatic_seed(axial, seed, seed_how: str):
    """Where an automatic seed gave no path, the same tube one diameter above the field's lower
    edge (:func:`aortaiga.imaging.seed.find_descending_aorta_seed`, ``above_edge``), or ``None``
    (a given seed, or no other point)."""
    import numpy as np

    from .imaging.seed import find_descending_aorta_seed

    if seed_how != "automatic":
        return None
    higher = find_descending_aorta_seed(axial, above_edge=True)
    return None if np.allclose(higher, seed) else higher


def _check_orientation(volume, source, trust: bool, say):
    """The header's orientation against the image, right after loading (before the seed and
    the tracking, which take the header's z as superior): ``(finding, the report's warning text
    or None)``; the warning shown names the input, the report's copy does not.

    Raises:
        OrientationError: strong evidence against the header, unless ``trust``.
    """
    import warnings

    from .errors import OrientationError
    from .imaging.orientation_check import check_orientation, refusal_message, warning_message

    finding = check_orientation(volume)
    if finding.consistent:
        say(f"orientation: {finding.explanation}")
        return finding, None
    if finding.strong and not trust:
        raise OrientationError(refusal_message(finding, volume, source))
    warnings.warn(warning_message(finding, volume, source, trusted=trust), UserWarning, stacklevel=3)
    return finding, warning_message(finding, volume, None, trusted=trust)


def _local_levels(track, centerline):
    """The lumen iso-level along the centerline: the tracked sections' own levels (midway
    between their lumen and what borders it), a running median over seven of them, linearly
    interpolated in arclength: ``level(s_mm) -> levels``. (One level for the whole aorta is
    wrong where an MR coil's sensitivity or the tissue around the aorta changes.)"""
    import numpy as np
    from scipy.ndimage import median_filter

    s_rec = centerline.closest(np.asarray(track.path_lps))[0]
    lv = np.array([r.level for r in track.records], dtype=np.float64)
    order = np.argsort(s_rec)
    s_rec, lv = s_rec[order], median_filter(lv[order], size=min(7, len(lv)), mode="nearest")
    return lambda s: np.interp(s, s_rec, lv)


def _segment_labels(centerline, track, radius):
    """``stations -> labels``: anatomical when the tracker found the three supra-aortic ostia
    (ascending to the brachiocephalic ostium, arch to 1.5 left-subclavian diameters past its
    ostium), else the axial-slice definition (:func:`aortaiga.geometry.label_segments`)."""
    import numpy as np

    from .geometry import label_segments
    from .imaging.branches import SUPRA_AORTIC_NAMES

    named = {o.name: o for o in track.branch_ostia}
    if not all(n in named for n in SUPRA_AORTIC_NAMES):
        return lambda st: label_segments(centerline, st, radius)
    first = float(centerline.closest(named[SUPRA_AORTIC_NAMES[0]].position_lps[None])[0][0])
    last = named[SUPRA_AORTIC_NAMES[-1]]
    isthmus = float(centerline.closest(last.position_lps[None])[0][0]) + 1.5 * last.diameter_mm
    return lambda st: np.where(np.asarray(st) < first, "ascending",
                               np.where(np.asarray(st) <= isthmus, "arch", "descending")).astype(object)


def _crossing_pairs(points, centres, normals, idx, margin: float = 0.1):
    """Consecutive pairs ``(a, b)`` of the sections ``idx`` whose planes come closer to the
    other's section than ``margin`` times their spacing (0.1: they cut it, give or take the
    swing of the closed curves fitted through the points, which the loft checks)."""
    import numpy as np

    out = []
    for a, b in zip(idx[:-1], idx[1:]):
        ahead = (points[b] - centres[a]) @ normals[a]
        behind = (points[a] - centres[b]) @ normals[b]
        gap = margin * float(np.linalg.norm(centres[b] - centres[a]))
        if not (np.min(ahead) > gap and np.max(behind) < -gap):
            out.append((int(a), int(b)))
    return out


#: Neighbouring planes closer than this fraction of their spacing to each other's section are
#: tilted apart: at 0.1 (a cut) the loft through them still creased on real ascending aortas.
_UNTANGLE_MARGIN = 0.3


def _untangled_frames(centerline, stations, sections, hard, frames=None):
    """Frames for every station with the interior section of each too-close pair of kept
    sections (:data:`_UNTANGLE_MARGIN`) tilted to the mean normal of its kept neighbours
    (in-plane x axis carried over); ``None`` when no pair is too close."""
    import numpy as np

    keep = (np.asarray(sections.flags) & hard) == 0
    keep[[0, -1]] = True
    trimmed = sections.without_bumps()
    pts, cen = np.asarray(trimmed.points), np.asarray(trimmed.centres)
    fr = np.asarray(sections.frames)
    idx = np.flatnonzero(keep)
    pairs = _crossing_pairs(pts, cen, fr[:, :, 2], idx, _UNTANGLE_MARGIN)
    if not pairs:
        return None
    st = np.asarray(stations, dtype=np.float64)
    frames = centerline.frames(st) if frames is None else np.array(frames)
    where = {float(x): i for i, x in enumerate(st)}
    pos = {int(j): k for k, j in enumerate(idx)}
    tilted = 0
    for a, b in pairs:
        j = b if b != idx[-1] else a
        k = pos[j]
        if k == 0 or k == len(idx) - 1:
            continue
        n = fr[idx[k - 1], :, 2] + fr[idx[k + 1], :, 2]
        n /= np.linalg.norm(n)
        x = fr[j, :, 0] - (fr[j, :, 0] @ n) * n
        x /= np.linalg.norm(x)
        frames[where[float(np.asarray(sections.stations_mm)[j])]] = np.stack([x, np.cross(n, x), n], axis=1)
        tilted += 1
    return frames if tilted else None


def _crossing_sections(points, centres, normals, keep):
    """Interior sections to leave out so that no two consecutive kept sections cut each other
    (a loft through crossing sections folds): ``(S,)`` bool. Of a crossing pair the interior
    one goes (the ends stay); the test is repeated on the sections that remain."""
    import numpy as np

    keep = np.asarray(keep, bool).copy()
    out = np.zeros(len(keep), bool)
    changed = True
    while changed:
        changed = False
        idx = np.flatnonzero(keep)
        for a, b in _crossing_pairs(points, centres, normals, idx):
            drop = b if b != idx[-1] else a
            if drop == idx[0] or np.count_nonzero(keep) <= 4:
                continue
            keep[drop] = False
            out[drop] = True
            changed = True
            break
    return out


def _descriptions(volume, keep: bool) -> dict:
    """The report's free-text header fields: only when asked for (``--keep-descriptions``)."""
    if not keep:
        return {}
    return {"manufacturer": volume.manufacturer, "series_description": volume.series_description}


def _finite(obj):
    """JSON has no NaN/inf: write them as null."""
    import math

    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


def _write_csv(path, header: list[str], rows) -> None:
    import csv

    from ._atomic import atomic_write

    with atomic_write(path, "w") as handle:
        writer = csv.writer(handle, lineterminator="\n")
        writer.writerow(header)
        for row in rows:
            writer.writerow(row)


@_dc.dataclass
class _SurfaceSamples:
    """One grid of surface samples shared by every quality figure (one evaluation, one
    compiled shape): points ``S``, first derivatives ``Su``, ``Sv``, all ``(n_u, n_v, 3)``."""

    u: object
    v: object
    S: object
    Su: object
    Sv: object

    @property
    def points(self):
        return self.S.reshape(-1, 3)


def _sample_surface(surface, n_u: int = 96, per_element_v: int = 8) -> _SurfaceSamples:
    import numpy as np

    # Host evaluation: the grid size depends on the run, and a JAX evaluation would compile
    # for each new shape on every cold start.
    from .splines.host import derivatives_host as derivatives

    (u0, u1), (v0, v1) = surface.domain
    n_el = max(1, len(np.unique(np.asarray(surface.knots[1]))) - 1)
    uu = np.linspace(u0, u1, n_u, endpoint=False)
    vv = np.linspace(v0, v1, max(16, n_el * per_element_v))
    U, V = np.meshgrid(uu, vv, indexing="ij")
    d = np.asarray(derivatives(surface, U, V, order=1))  # (n_u, n_v, 2, 2, 3)
    return _SurfaceSamples(uu, vv, d[..., 0, 0, :], d[..., 1, 0, :], d[..., 0, 1, :])


def _surface_quality(samples: _SurfaceSamples, centerline) -> dict:
    """Regularity of the lofted surface: min |S_u x S_v| relative to its median, and whether
    the normals point consistently outward (away from the centerline)."""
    import numpy as np

    S = samples.S
    cross = np.cross(samples.Su, samples.Sv)
    jac = np.linalg.norm(cross, axis=-1)
    med = float(np.median(jac))
    # Outward: the normal points away from the closest centerline point.
    c = centerline.points(centerline.closest(S.reshape(-1, 3))[0]).reshape(S.shape)
    outward = np.einsum("...k,...k->...", cross, S - c)
    frac_out = float(np.mean(outward > 0))
    rel = float(jac.min() / med) if med > 0 else 0.0
    return {
        "min_jacobian_relative": rel,
        "median_jacobian_mm2": med,
        "normals_outward_fraction": frac_out,
        # A fold or a collapsed patch shows as a tiny |S_u x S_v| or as normals that flip.
        "regular": bool(rel > 1e-3 and (frac_out > 0.999 or frac_out < 0.001)),
        "normals_orientation": "outward" if frac_out >= 0.5 else "inward",
        "samples": int(jac.size),
    }


def reconstruct(
    dicom_dir,
    out_dir,
    *,
    seed_lps=None,
    seed_voxel=None,
    first_slice: int | None = None,
    last_slice: int | None = None,
    n_sections: int | None = None,
    points_per_section: int = 20,
    degree: int = 3,
    series: str | None = None,
    convex_hull: bool = False,
    start_angle_deg: float = 0.0,
    figures: bool = True,
    progress: _Callable[[str], None] | None = None,
    truth=None,
    keep_descriptions: bool = False,
    allow_dicom_output: bool = False,
    resample_uneven: bool = False,
    partial: bool = False,
    trust_orientation: bool = False,
    refine_image: bool = False,
    volumes: bool = False,
) -> ReconstructionResult:
    """DICOM series (or NIfTI/MetaImage/NRRD volume) -> NURBS lumen surface and solver files.

    Stages: load -> axial reformat -> seed (given or automatic) -> tracking (mask, centroids)
    -> marching-cubes lumen surface -> centerline (least squares) -> perpendicular sections
    (rotation-minimizing frames, ``points_per_section`` points at equal polar angles) ->
    closed cubic section curves -> loft -> Bézier extraction -> files and report.

    Args:
        dicom_dir: folder of DICOM files (or a volume file).
        out_dir: output folder; files are published only when every stage succeeded.
        seed_lps: ``(3,)`` LPS mm point inside the descending aorta; or
        seed_voxel: ``(I, J, K)`` = (column, row, slice) of the series as stored; neither: the
            seed is found automatically (:func:`aortaiga.imaging.seed.find_descending_aorta_seed`).
        first_slice, last_slice: axial slice range (indices of the axial stack, inferior first).
        n_sections: number of perpendicular sections (default: one every ~0.5 vessel radius).
        points_per_section: points per section at equal polar angles (20 = every 18 degrees).
        degree: degree of the surface in both directions.
        series: SeriesInstanceUID when the folder holds several series.
        convex_hull: apply the reference's convex hull to each section (wrong for non-convex
            lumens; off by default).
        start_angle_deg: polar angle of section point 0 in the rotation-minimizing frame (the
            points are at ``start + k * 360 / points_per_section`` degrees).
        figures: write ``report.html`` and its PNG figures.
        progress: callback receiving one-line progress messages.
        truth: optional :class:`aortaiga.imaging.phantom.PhantomTruth`; adds a ``truth``
            section (errors against the analytic phantom) to the report.
        keep_descriptions: copy the series' free-text header fields (SeriesDescription,
            Manufacturer) into the report; by default they are never read (free text in DICOM
            often carries identifiers; PS3.15 Annex E, Basic Profile).
        allow_dicom_output: write into ``out_dir`` even if it is the input folder or holds
            DICOM files (refused by default).
        resample_uneven: interpolate a DICOM series with missing slices or uneven spacing onto
            an even grid (refused by default; :func:`aortaiga.imaging.dicom.load_series`).
        partial: write what was tracked when tracking stopped before an end of the aorta
            (``report.json`` then says ``"partial": true`` and where and why it stopped); by
            default that is a :class:`~aortaiga.errors.TrackingError` naming the place.
        trust_orientation: reconstruct even where the image contradicts the header's
            orientation strongly (:mod:`aortaiga.imaging.orientation_check`; refused by
            default), with a warning, in the header's frame as it is (never reoriented).
        refine_image: fit the lofted surface to the image's lumen edge
            (:func:`aortaiga.fitting.refine_to_image`) before anything is measured or written.
        volumes: also write the lumen as a five-patch solid O-grid (``lumen_volume.json``,
            :func:`aortaiga.iga.solid_lumen`) and the wall as a solid of 2 mm
            (``wall.json``, :func:`aortaiga.iga.solid_wall`), with their Jacobian and volume
            checks in ``report.json``'s ``volumes``.

    Returns:
        :class:`ReconstructionResult`.

    Raises:
        InputError: a parameter out of range (before anything is read or written).
        ResourceLimitError: the job would need more memory than is available (checked before
            loading with the parameters, after loading with the volume's size, and before the
            sections with their number).
        OutputFolderError: ``out_dir`` is not a writable folder, or is the input folder or
            holds DICOM files (checked before loading).
        OrientationError: right after loading, before the seed: the image shows the body's
            long axis along another axis than the header's z, on strong evidence (e.g. coronal
            slices whose header says axial); not with ``trust_orientation``.
        AortaigaError: any other bad input (unreadable series, seed outside the aorta, ...).
            After any error nothing is left in ``out_dir`` (see ``docs/errors.md``).
    """
    from ._budget import check_reconstruct

    _check_reconstruct_options(degree, points_per_section, n_sections, first_slice, last_slice,
                               start_angle_deg)
    check_reconstruct(None, n_sections, points_per_section, degree)
    outputs = _open_output(out_dir, dicom_dir, allow_dicom_output)
    _remove_old_figure_folders()
    try:
        return _reconstruct(
            dicom_dir, outputs, seed_lps=seed_lps, seed_voxel=seed_voxel, first_slice=first_slice,
            last_slice=last_slice, n_sections=n_sections, points_per_section=points_per_section,
            degree=degree, series=series, convex_hull=convex_hull, start_angle_deg=start_angle_deg,
            figures=figures, progress=progress, truth=truth, keep_descriptions=keep_descriptions,
            resample_uneven=resample_uneven, partial=partial, trust_orientation=trust_orientation,
            refine_image=refine_image, volumes=volumes)
    finally:
        outputs.discard()  # a no-op after a successful run: everything was published


def _check_reconstruct_options(degree, points_per_section, n_sections, first_slice, last_slice,
                               start_angle_deg) -> None:
    """The checks of :func:`reconstruct`'s numbers that need no input file (see docs/errors.md)."""
    import math

    from .errors import InputError

    if degree < 1 or degree > 5:
        raise InputError(f"--degree must be between 1 and 5, got {degree}")
    if points_per_section < max(8, degree + 2):
        raise InputError(f"--points-per-section must be at least {max(8, degree + 2)}, got {points_per_section}")
    if n_sections is not None and n_sections < degree + 2:
        raise InputError(f"--sections must be at least {degree + 2}, got {n_sections}")
    if not math.isfinite(start_angle_deg):
        raise InputError(f"--start-angle must be a finite number of degrees, got {start_angle_deg}")
    for name, value in (("--first-slice", first_slice), ("--last-slice", last_slice)):
        if value is not None and value < 0:
            raise InputError(f"{name} {value} is negative; slices are numbered from 0 (inferior first)")
    if first_slice is not None and last_slice is not None and first_slice > last_slice:
        raise InputError(
            f"--first-slice {first_slice} lies above --last-slice {last_slice} (slices are numbered "
            f"from the inferior end); swap them: --first-slice {last_slice} --last-slice {first_slice}"
        )


def _open_output(out_dir, source, allow_dicom_output: bool):
    """Claim the output folder before any work: refuse the input folder ``source`` and folders
    holding DICOM files (unless ``allow_dicom_output``), then create the run's staging folder in it,
    which proves it writable and removes what killed runs left there.

    Returns:
        The opened :class:`aortaiga._atomic.StagedOutputs`.

    Raises:
        OutputFolderError: see :func:`reconstruct`.
    """
    from pathlib import Path

    from ._atomic import StagedOutputs
    from .errors import OutputFolderError

    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise OutputFolderError(f"the output {str(out)!r} exists and is not a folder; give a folder with -o")
    if not allow_dicom_output:
        problem = _dicom_output_problem(out, source)
        if problem:
            raise OutputFolderError(
                f"the output folder {str(out)!r} {problem}; give another folder with -o, or pass "
                "--allow-dicom-output to write among the DICOM files"
            )
    try:
        return StagedOutputs(out).open()
    except OSError as exc:
        raise OutputFolderError(
            f"cannot write the output folder {str(out)!r} ({exc.strerror or exc}); give a writable "
            "folder with -o"
        ) from None


def _remove_old_figure_folders() -> None:
    """Earlier versions drew the report figures in ``aortaiga-figures-*`` folders of the system
    temp folder, which a killed run left behind (with the image data of its job): remove ours
    that are older than an hour (they have no owner file to tell a live run)."""
    import tempfile

    from ._atomic import remove_abandoned

    remove_abandoned(tempfile.gettempdir(), ("aortaiga-figures-",))


def _dicom_output_problem(out, source, max_files: int = 256) -> str:
    """Why writing into ``out`` would mix the run's files with DICOM files, or ``""``: ``out``
    is (or lies inside) the input folder ``source`` (``None``: no input folder), or one of its
    first ``max_files`` files is DICOM."""
    import itertools
    import os
    from pathlib import Path

    from .imaging.dicom import _has_preamble

    out_real = os.path.realpath(out)
    src_real = os.path.realpath(source) if source is not None else ""
    inside = out_real == src_real or out_real.startswith(src_real.rstrip(os.sep) + os.sep)
    if src_real and os.path.isdir(src_real) and inside:
        return "is the input folder" if out_real == src_real else "lies inside the input folder"
    try:
        entries = list(itertools.islice((e for e in os.scandir(out_real) if e.is_file()), max_files))
    except OSError:
        return ""
    dicom = [e.name for e in entries if e.name.lower().endswith(".dcm") or _has_preamble(Path(e.path))]
    return f"holds DICOM files ({dicom[0]}, ...)" if dicom else ""


def _reconstruct(dicom_dir, outputs, *, seed_lps, seed_voxel, first_slice, last_slice, n_sections,
                 points_per_section, degree, series, convex_hull, start_angle_deg, figures, progress,
                 truth, keep_descriptions, resample_uneven, partial, trust_orientation=False,
                 refine_image=False, volumes=False) -> ReconstructionResult:
    """The body of :func:`reconstruct` once its options and output folder are checked: the
    stages, writing into the opened staging folder ``outputs``."""
    import json
    from pathlib import Path

    import numpy as np

    from . import __version__
    from ._atomic import atomic_write_text
    from ._budget import check_reconstruct
    from .errors import InputError, SeedError, TrackingError
    from .fitting import FitOptions, LoftOptions, interpolate_closed, loft
    from .geometry import FLAG_BORDER, FLAG_NOT_STAR, FLAG_OUTSIDE, SectionOptions
    from .geometry import fit_centerline, label_segments, sample_sections
    from .iga.files import write_bezier, write_nurbs
    from .imaging.formats import load_volume, write_nifti
    from .imaging.reformat import to_axial
    from .imaging.surface import lumen_surface, write_mesh
    from .imaging.track import track_aorta
    from .splines.bezier import bezier_extraction

    say = progress or _quiet
    timings: dict[str, float] = {}
    t_start = _time.perf_counter()

    def stage(name):
        timings[name] = _time.perf_counter()
        say(f"{name} ...")

    def done(name):
        timings[name] = _time.perf_counter() - timings[name]

    stage("load")
    volume = load_volume(dicom_dir, series=series, keep_descriptions=keep_descriptions,
                         resample_uneven=resample_uneven)
    check_reconstruct(volume.array.size, n_sections, points_per_section, degree)
    axial = to_axial(volume)
    orientation, orientation_warning = _check_orientation(volume, dicom_dir, trust_orientation, say)
    done("load")
    # The figure process imports matplotlib on the second core while the tracking runs.
    figure_job = _FigureJob(outputs.scratch("figures-")) if figures else None
    say(f"volume {volume.shape} (axial stack {axial.shape}), spacing {np.round(axial.spacing, 3).tolist()} mm, {volume.modality or 'unknown modality'}")

    n_ax = axial.shape[0]
    for name, value in (("--first-slice", first_slice), ("--last-slice", last_slice)):
        if value is not None and not 0 <= value < n_ax:
            raise InputError(
                f"{name} {value} is outside the axial stack's slices 0..{n_ax - 1} (inferior first)"
            )

    stage("seed")
    try:
        seed, seed_how = _seed_from_args(volume, axial, seed_lps, seed_voxel)
    except SeedError as exc:
        if orientation.consistent or seed_lps is not None or seed_voxel is not None:
            raise
        from .imaging.orientation_check import seed_hint

        raise SeedError(f"{exc}; {seed_hint(orientation, volume)}") from None
    done("seed")
    say(f"seed {np.round(seed, 1).tolist()} LPS mm ({seed_how})")

    stage("tracking")
    n_planes = [0]

    def on_plane(step, centre):
        n_planes[0] += 1
        if n_planes[0] % 25 == 0:
            say(f"tracking: plane {n_planes[0]}, centre z = {centre[2]:.1f} mm")

    # Track on the series as given: the tracker reformats to axial itself and returns the mask
    # on the series' own grid, which is what segmentation.nii.gz must overlay.
    try:
        track = track_aorta(volume, seed_lps=seed, first_slice=first_slice, last_slice=last_slice,
                            progress=on_plane, axial=axial)
    except TrackingError:
        seed = _higher_automatic_seed(axial, seed, seed_how)
        if seed is None:
            raise
        seed_how = "automatic (one diameter above the field's lower edge)"
        say(f"no path from the seed; seed {np.round(seed, 1).tolist()} LPS mm ({seed_how})")
        track = track_aorta(volume, seed_lps=seed, first_slice=first_slice, last_slice=last_slice,
                            progress=on_plane, axial=axial)
    mask_ax = track.mask_axial
    done("tracking")
    say(f"tracked {len(track.records)} planes, arch slice {track.arch_slice}")
    early = [st.describe() for st in track.stops if not st.natural]
    if early and not partial:
        raise TrackingError(
            "tracking stopped before the end of the aorta: " + "; ".join(early)
            + "; move the seed, or give --partial to write what was tracked"
        )
    for line in early:
        say(f"partial result: {line}")

    # The lumen mesh is needed only by the quality stage and the STL: triangulate it on the
    # second core while the centerline, sections and loft run (its result is awaited below).
    import concurrent.futures

    mesher = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="aortaiga-mesh")
    t_mesh = _time.perf_counter()
    mesh_job = mesher.submit(lambda: (lumen_surface(axial, mask_ax, level=track.lumen_level),
                                      _time.perf_counter() - t_mesh))
    mesher.shutdown(wait=False)

    stage("centerline")
    radius = float(np.median(track.radius_mm)) if len(track.radius_mm) else None
    centerline = fit_centerline(track.path_lps, radius_mm=radius)
    done("centerline")
    say(f"centerline {centerline.length_mm:.1f} mm")

    stage("sections")
    if n_sections is None:
        spacing = max(2.0, 0.5 * (radius or 10.0))
        n_sections = int(max(degree + 2, np.ceil(centerline.length_mm / spacing) + 1))
        check_reconstruct(volume.array.size, n_sections, points_per_section, degree, chosen=True)
    # The mask ends where tracking stopped, cut by the end planes of the tracker, which need not
    # be perpendicular to the fitted centerline's ends: inset the end stations by the radius
    # times the tilt between the two (plus a voxel) so the end sections are whole.
    ends = centerline.tangents(np.array([0.0, centerline.length_mm]))
    normals = np.array([track.records[0].normal_lps, track.records[-1].normal_lps])
    tilt = np.arccos(np.clip(np.abs(np.sum(ends * normals, axis=1)), 0.0, 1.0))
    margin = np.minimum(0.25 * centerline.length_mm,
                        (radius or 10.0) * np.tan(np.minimum(tilt, np.radians(60.0))) + float(axial.spacing.max()))
    stations = centerline.stations(count=n_sections, margin_mm=margin)
    levels = _local_levels(track, centerline)
    section_options = SectionOptions(stations=stations, n_points=points_per_section,
                                     convex_hull=convex_hull, start_angle_deg=start_angle_deg,
                                     segments=_segment_labels(centerline, track, radius or 10.0))
    sections = sample_sections(centerline, axial, level=levels, mask=mask_ax, options=section_options)
    # Where two neighbouring planes cut each other's section (the curved, wide ascending aorta:
    # a loft through them folds, and leaving one out leaves a gap the loft bridges with a
    # crease), the interior one is tilted towards its neighbours' mean normal and every
    # station sampled again; what still crosses is left out below.
    hard = FLAG_BORDER | FLAG_OUTSIDE | FLAG_NOT_STAR
    frames = None
    for _ in range(3):  # a tilted plane may come close to its other neighbour: again
        frames = _untangled_frames(centerline, stations, sections, hard, frames)
        if frames is None:
            break
        sections = sample_sections(centerline, axial, level=levels, mask=mask_ax, frames=frames,
                                   options=section_options)
    # Interior sections that failed (the contour reached the plane's border or left the
    # volume, or is not star-shaped about its centre) are left out of the loft; the surface
    # bridges them smoothly. The two end sections are kept so the path stays covered. The
    # softer flags (an area or shape change against the neighbours) stay in report.json: on
    # real anatomy they mark the root's sinuses, the arch's curvature and the ascending
    # aorta's width, and the tracker's mask already keeps branches and touching vessels out of
    # the sections, so leaving them out would open gaps the loft bridges wrongly; what bump a
    # branch base still makes is cut back to the neighbouring sections (``without_bumps``).
    # Of two sections that cut each other the interior one goes (a loft would fold).
    flagged = (np.asarray(sections.flags) & hard) != 0
    flagged[[0, -1]] = False
    sections = sections.without_bumps()
    flagged |= _crossing_sections(np.asarray(sections.points), np.asarray(sections.centres),
                                  np.asarray(sections.frames)[:, :, 2], ~flagged)
    dropped = [float(x) for x in np.asarray(sections.stations_mm)[flagged]]
    if np.count_nonzero(~flagged) >= degree + 2 and dropped:
        sections = sections.select(~flagged)
    else:
        dropped = []
    done("sections")
    say(f"{len(sections)} sections of {points_per_section} points"
        + (f" ({len(dropped)} flagged interior sections left out)" if dropped else ""))

    stage("loft")
    # Point k of every section lies at the same polar angle of the rotation-minimizing frame, so
    # uniform closed interpolation makes the section curves compatible as they are (the same
    # periodic knot vector, aligned start points): loft them without resampling.
    # bucket=True: the section count changes with every scan; padded shapes let a new scan
    # reuse the compiled fits from the persistent cache (aortaiga.fitting._bucket).
    fits = interpolate_closed(np.asarray(sections.points), degree=degree, parametrization="uniform",
                              options=FitOptions(bucket=True))
    surface = loft(fits, degree_v=degree, align="none", options=LoftOptions(bucket=True))
    done("loft")
    lofted, refinement = surface, None
    if refine_image:
        stage("refine_to_image")
        surface, refinement = _refine_to_image(surface, volume)
        done("refine_to_image")
        if refinement["applied"]:
            say(f"refined to the image: edge offset {refinement['edge_offset_before_mm']:.3f} -> "
                f"{refinement['edge_offset_after_mm']:.3f} mm, {sum(refinement['steps'])} steps")
    extraction = bezier_extraction(surface)

    stage("marching_cubes")  # the wait for the background triangulation
    (vertices, faces), timings["marching_cubes_concurrent"] = mesh_job.result()
    done("marching_cubes")

    stage("quality")
    samples = _sample_surface(surface)
    # The figures need nothing the quality stage computes: drawn on the second core meanwhile.
    if figure_job is not None:
        figure_job.submit(_figure_data(axial, track, sections, samples))
    frames = np.asarray(sections.frames)
    curves, valid = plane_sections(surface, sections.centres, frames[:, :, 2],
                                   max_distance=np.asarray(sections.d_max_mm) + 2.0 * float(axial.spacing.max()))
    quality = _quality(samples, curves, valid, centerline, sections, vertices, faces, axial, mask_ax)
    done("quality")
    solids = None
    if volumes:
        stage("volumes")
        solids = _solids(surface)
        done("volumes")
        say(solids.summary())

    report = {
        "format": "aortaiga.report",
        "version": 1,
        "units": "mm",
        "frame": "LPS",
        "input": {
            "modality": volume.modality,
            **_descriptions(volume, keep_descriptions),
            "shape": list(volume.shape),
            "axial_shape": list(axial.shape),
            "spacing_mm": [float(v) for v in axial.spacing],
            "orientation_check": orientation.to_dict(),
            "orientation_warning": orientation_warning,
        },
        "parameters": {
            "seed_lps": [float(v) for v in seed],
            "seed_source": seed_how,
            "first_slice": first_slice,
            "last_slice": last_slice,
            "n_sections": int(n_sections),
            "points_per_section": int(points_per_section),
            "degree": int(degree),
            "convex_hull": bool(convex_hull),
            "start_angle_deg": float(start_angle_deg),
            "end_station_margin_mm": [float(v) for v in margin],
            "sections_left_out_s_mm": dropped,
            "lumen_level": float(track.lumen_level),
        },
        "sizes": {
            "control_net": list(surface.shape),
            "unique_functions": int(extraction.control_points.shape[0]),
            "elements": int(extraction.ien.shape[0]),
            "sections_kept": int(len(sections)),
            "tracked_planes": int(len(track.records)),
            "mesh_vertices": int(len(vertices)),
            "mesh_faces": int(len(faces)),
            "centerline_length_mm": float(centerline.length_mm),
        },
        "tracking": {
            "arch_slice": None if track.arch_slice is None else int(track.arch_slice),
            "stop_reasons": [str(r) for r in track.stop_reasons],
            "stops": [{"end": st.end, "reason": st.reason, "s_mm": st.s_mm,
                       "point_lps": [float(v) for v in st.point_lps], "at_field_edge": st.at_field_edge,
                       "natural": st.natural, "description": st.describe()} for st in track.stops],
            "branch_ostia": [o.as_dict() for o in track.branch_ostia],
            # where the path ran in a dissection's brighter (true) lumen (s along the path, mm)
            "dissection": ({"followed": "true lumen", "ranges_mm": [[float(a), float(b)] for a, b in track.dissection]}
                           if track.dissection else None),
        },
        "partial": bool(early),
        "quality": quality,
        "refine_to_image": refinement,
        "volumes": None if solids is None else solids.report,
        "software": _software_versions() | {"aortaiga": __version__},
        "warnings": [str(w) for w in sections.warnings] + ([] if solids is None else solids.warnings()),
    }
    if truth is not None:
        stage("truth_metrics")
        report["truth"] = _truth_metrics(truth, samples, curves, valid, centerline, sections)
        if refinement is not None and refinement["applied"]:
            report["truth"]["lofted"] = _lofted_truth(truth, lofted)
        done("truth_metrics")

    out_dir = outputs.out_dir
    with outputs as out:
        stage("write")
        write_nurbs(out.path("surface.json"), surface, units="mm", frame="LPS",
                    meta={"description": "aortic lumen wall; u around the vessel (periodic), v from the ascending end to the descending end"})
        write_bezier(out.path("bezier.json"), extraction, units="mm", frame="LPS")
        s_tab = np.linspace(0.0, centerline.length_mm, max(50, int(np.ceil(centerline.length_mm)) + 1))
        pts = centerline.points(s_tab)
        tan = centerline.tangents(s_tab)
        _write_csv(out.path("centerline.csv"), ["s_mm", "x_mm", "y_mm", "z_mm", "tx", "ty", "tz"],
                   ([f"{s:.4f}", *(f"{v:.4f}" for v in p), *(f"{v:.6f}" for v in t)] for s, p, t in zip(s_tab, pts, tan)))
        rows = sections.rows()
        cols = ["s_mm", "x_mm", "y_mm", "z_mm", "d_min_mm", "d_max_mm", "area_mm2", "segment", "flags"]
        _write_csv(out.path("sections.csv"), cols,
                   ([f"{r[c]:.4f}" if isinstance(r[c], float) else r[c] for c in cols] for r in rows))
        write_mesh(out.path("lumen.stl"), vertices, faces)
        if solids is not None:
            solids.write(out)
        write_nifti(volume.with_array(track.mask.astype(np.uint8)), out.path("segmentation.nii.gz"))
        if figure_job is not None:
            figs = figure_job.publish(out)
            report["figures"] = {k: Path(v).name for k, v in figs.items()}
            timings["figures_concurrent"] = figure_job.seconds
            report["figures_process_peak_rss_mb"] = figure_job.peak_rss_mb
        done("write")  # the report itself is the last, tiny, file
        timings["total"] = _time.perf_counter() - t_start
        report["timings_s"] = {k: round(float(v), 4) for k, v in timings.items()}
        atomic_write_text(out.path("report.json"), json.dumps(_finite(report), indent=1, allow_nan=False))
        if figures:
            from .report import write_html_report

            write_html_report(out.path("report.html"), report, figs)
        names = list(out.names)
    files = {name: out_dir / name for name in names}
    say(f"wrote {len(files)} files to {out_dir}")
    return ReconstructionResult(out_dir=out_dir, files=files, surface=surface, report=report,
                                tracking=track, centerline=centerline, sections=sections)


class _Solids:
    """The solid lumen and wall of ``reconstruct(volumes=True)``, their report and writer;
    ``lumen`` / ``wall`` are ``None`` where the solid was not valid (the report says why)."""

    def __init__(self, lumen, wall, report: dict):
        self.lumen, self.wall, self.report = lumen, wall, report

    def summary(self) -> str:
        parts = []
        for name in ("lumen", "wall"):
            r = self.report[name]
            if r["written"]:
                parts.append(f"solid {name}: {r['elements']} elements, det J > 0 (min/median "
                             f"{r['jacobian']['min_over_median']:.3f}), {r['volume_mm3']:.0f} mm^3")
            else:
                parts.append(f"no solid {name}: {r['error']}")
        return "; ".join(parts)

    def warnings(self) -> list[str]:
        return [f"--volumes: {self.report[k]['error']}" for k in ("lumen", "wall")
                if not self.report[k]["written"]]

    def write(self, out) -> None:
        from .iga.files import write_nurbs
        from .iga.multipatch_files import write_multipatch

        if self.lumen is not None:
            write_multipatch(out.path("lumen_volume.json"), self.lumen, units="mm", frame="LPS",
                             meta={"description": "aortic lumen as a five-patch O-grid (core + four around); "
                                                  "boundaries wall / inlet (ascending end) / outlet"})
        if self.wall is not None:
            write_nurbs(out.path("wall.json"), self.wall, units="mm", frame="LPS",
                        meta={"description": "aortic wall: u around (periodic), v along, w from the lumen "
                                             "(w = 0) to the outer surface (w = 1)"})


def _folded(what: str, jac) -> str:
    x, y, z = jac.worst_point
    return (f"the {what} folds: det J <= 0 at {jac.negative} of {jac.points} Gauss points, the worst at LPS "
            f"({x:.1f}, {y:.1f}, {z:.1f}) mm, where the lofted surface itself nearly creases (sections "
            "nearly crossing); it is not written")


def _elements(patches) -> int:
    import numpy as np

    return sum(int(np.prod([np.unique(np.asarray(k)).size - 1 for k in p.knots])) for p in patches)


def _solids(surface) -> _Solids:
    """Build the O-grid lumen and the wall from the final surface and check both (Jacobian at
    every Gauss point, volume against the enclosed volume). A solid that folds anywhere
    (det J <= 0) or a wall whose offset would fold is not kept: the report says where."""
    from .errors import GeometryError
    from .iga.jacobian import enclosed_volume, face_surface, jacobian_report
    from .iga.solid import solid_lumen
    from .iga.wall import solid_wall

    lumen = solid_lumen(surface)
    jac = jacobian_report(lumen)
    caps = {k: [face_surface(lumen.patches[i], side) for i, side in lumen.boundaries[k]]
            for k in ("inlet", "outlet")}
    enclosed = enclosed_volume(surface, caps["inlet"], caps["outlet"])
    report = {"lumen": {"written": jac.negative == 0, "file": "lumen_volume.json",
                        "patches": len(lumen.patches), "elements": _elements(lumen.patches),
                        "jacobian": jac.to_dict(), "volume_mm3": jac.volume, "enclosed_volume_mm3": enclosed,
                        "volume_relative_difference": abs(jac.volume - enclosed) / abs(enclosed)}}
    if jac.negative:
        report["lumen"]["error"] = _folded("solid lumen", jac)
        lumen = None
    try:
        built = solid_wall(surface)
    except GeometryError as exc:
        report["wall"] = {"written": False, "error": str(exc)}
        return _Solids(lumen, None, report)
    wjac = jacobian_report(built.volume)
    report["wall"] = {"written": wjac.negative == 0, "file": "wall.json", "thickness_mm": list(built.thickness_mm),
                      "thickness_error": built.thickness_error, "refinements": built.refinements,
                      "inserted_knots": list(built.inserted_knots),
                      "offset_factor": built.offset_factor,
                      "offset_factor_point_lps": list(built.offset_factor_point),
                      "elements": _elements([built.volume]), "jacobian": wjac.to_dict(), "volume_mm3": wjac.volume}
    if wjac.negative:
        report["wall"]["error"] = _folded("wall", wjac)
        return _Solids(lumen, None, report)
    return _Solids(lumen, built.volume, report)


def plane_sections(surface, centres, normals, n_u: int = 180, iterations: int = 8, max_distance=None):
    """Curves where the lofted surface meets the section planes.

    For every plane ``i`` (centre ``centres[i]``, unit normal ``normals[i]``, LPS mm) and each
    of ``n_u`` equally spaced u, solves ``(S(u, v) - c_i) . n_i = 0`` for ``v`` by Newton's
    method started from the closest v of a coarse table. Returns points ``(S, n_u, 3)`` and a
    boolean ``(S, n_u)`` that is False where Newton left the domain, did not converge, or (with
    ``max_distance``, shape ``(S,)`` mm) landed farther than that from the plane's centre, i.e. on
    another limb of the vessel that the same plane also cuts.
    """
    import numpy as np

    from .splines.host import derivatives_host, evaluate_host

    (u0, u1), (v0, v1) = surface.domain
    uu = np.linspace(u0, u1, n_u, endpoint=False)
    vt = np.linspace(v0, v1, 241)
    U, V = np.meshgrid(uu, vt, indexing="ij")
    table = evaluate_host(surface, U, V)  # (n_u, 241, 3)
    c = np.asarray(centres, dtype=np.float64)
    n = np.asarray(normals, dtype=np.float64)
    # Signed plane distance of every table point, per plane, and squared distance to the
    # plane's centre, (S, n_u, 241) each, as two matrix products: the broadcast difference
    # table - centre would be a (S, n_u, 241, 3) temporary, ~1 s of the quality stage.
    flat = table.reshape(-1, 3)
    shape = (len(c), *table.shape[:2])
    f = (n @ flat.T).reshape(shape) - np.einsum("sk,sk->s", c, n)[:, None, None]
    dist2 = ((flat * flat).sum(axis=1)[None, :] - 2.0 * (c @ flat.T)
             + (c * c).sum(axis=1)[:, None]).reshape(shape)
    # pick, per (plane, u), the sign change closest to the plane centre
    # A plane through a boundary ring of the surface has f == 0 there: that counts as a crossing.
    cross = f[..., :-1] * f[..., 1:] <= 0
    score = np.where(cross, dist2[..., :-1], np.inf)
    j = np.argmin(score, axis=-1)
    ok = np.isfinite(np.take_along_axis(score, j[..., None], -1)[..., 0])
    fa = np.take_along_axis(f, j[..., None], -1)[..., 0]
    fb = np.take_along_axis(f, (j + 1)[..., None], -1)[..., 0]
    denom = np.where(fa - fb == 0, 1.0, fa - fb)
    v = vt[j] + (vt[j + 1] - vt[j]) * np.clip(fa / denom, 0, 1)
    Ug = np.broadcast_to(uu[None, :], v.shape)
    for _ in range(iterations):
        d = derivatives_host(surface, Ug, np.clip(v, v0, v1), order=1)
        S, Sv = d[..., 0, 0, :], d[..., 0, 1, :]
        g = np.einsum("suk,sk->su", S - c[:, None, :], n)
        gp = np.einsum("suk,sk->su", Sv, n)
        step = np.where(np.abs(gp) > 1e-12, g / np.where(gp == 0, 1, gp), 0.0)
        v = v - step
    inside = (v >= v0 - 1e-9) & (v <= v1 + 1e-9)
    pts = evaluate_host(surface, Ug, np.clip(v, v0, v1))
    resid = np.abs(np.einsum("suk,sk->su", pts - c[:, None, :], n))
    good = ok & inside & (resid < 1e-6)
    if max_distance is not None:
        far = np.linalg.norm(pts - c[:, None, :], axis=-1) > np.asarray(max_distance, dtype=np.float64)[:, None]
        good &= ~far
    return pts, good


def _section_overlap(curve_pts, valid, centre, e1, e2, reference_fn, pixel_mm, half_mm, band_mm=None):
    """Confusion counts of the region bounded by one section curve against a reference region
    ``reference_fn(points (M, 3)) -> bool (M,)`` on a fine grid in the section plane.

    With ``band_mm``, ``reference_fn`` (an expensive exact test) is evaluated only within
    ``band_mm`` of the curve and on every 7th pixel elsewhere; away from the band the reference
    is taken to agree with the curve, and if any of those checked pixels disagrees the whole
    grid is evaluated (so the shortcut can never hide an error).
    """
    import numpy as np
    from scipy.spatial import cKDTree

    q = curve_pts[valid] - centre
    poly = np.stack([q @ e1, q @ e2], axis=1)
    n = int(np.ceil(2 * half_mm / pixel_mm))
    ax = (np.arange(n) + 0.5) * pixel_mm - half_mm
    X, Y = np.meshgrid(ax, ax, indexing="ij")
    xy = np.stack([X.ravel(), Y.ravel()], axis=1)
    ours = _inside_polygon(poly, xy)
    pts3 = centre + xy[:, :1] * e1 + xy[:, 1:] * e2
    if band_mm is None:
        ref = reference_fn(pts3)
    else:
        dense = np.concatenate([poly, 0.5 * (poly + np.roll(poly, -1, axis=0))])
        near = cKDTree(dense).query(xy, distance_upper_bound=band_mm)[0] < band_mm
        probe = near | (np.arange(len(xy)) % 7 == 0)
        ref = ours.copy()
        ref[probe] = reference_fn(pts3[probe])
        if np.any(ref[probe & ~near] != ours[probe & ~near]):
            ref = reference_fn(pts3)
    tp = int(np.sum(ours & ref))
    fp = int(np.sum(ours & ~ref))
    fn = int(np.sum(~ours & ref))
    tn = int(np.sum(~ours & ~ref))
    return tp, fp, fn, tn


def _inside_polygon(poly, xy):
    """Even-odd point-in-polygon test of the points ``xy (M, 2)`` for the closed polygon
    ``poly (V, 2)``, in plane coordinates centred near the polygon's middle.

    The exact test (matplotlib's) costs O(V) per point; it is run only for points in the
    annulus that can contain the boundary: a point nearer the origin than the boundary's
    nearest edge has the origin's status, and one beyond the farthest vertex is outside.
    On a section's grid (180 vertices, up to 200 x 200 points) that leaves ~1/3 of the points.
    """
    import numpy as np
    from matplotlib.path import Path as _MplPath

    path = _MplPath(poly)
    a, b = poly, np.roll(poly, -1, axis=0)
    ab = b - a
    L2 = np.einsum("ij,ij->i", ab, ab)
    t = np.clip(np.einsum("ij,ij->i", -a, ab) / np.where(L2 > 0, L2, 1.0), 0.0, 1.0)
    r_in = float(np.min(np.linalg.norm(a + t[:, None] * ab, axis=1)))  # origin -> boundary
    r_out = float(np.max(np.linalg.norm(poly, axis=1)))
    r = np.hypot(xy[:, 0], xy[:, 1])
    inner = r < r_in * (1.0 - 1e-9)
    outer = r > r_out * (1.0 + 1e-9)
    out = np.zeros(len(xy), dtype=bool)
    if np.any(inner):
        out[inner] = bool(path.contains_point((0.0, 0.0)))
    band = ~(inner | outer)
    out[band] = path.contains_points(xy[band])
    return out


def _confusion_summary(counts, segments) -> dict:
    import numpy as np

    c = np.asarray(counts, dtype=np.float64).reshape(-1, 4)
    seg = np.asarray(segments)

    def stats(sel):
        # The reference's accuracy counts no true negatives (the region is the union of the two
        # areas), so it equals the Jaccard index: TP / (TP + FP + FN); see aortaiga.metrics.
        tp, fp, fn, tn = c[sel].T
        sens = tp / np.maximum(tp + fn, 1)
        prec = tp / np.maximum(tp + fp, 1)
        acc = tp / np.maximum(tp + fp + fn, 1)
        T = c[sel].sum(axis=0)
        return {
            "sensitivity": float(T[0] / max(T[0] + T[2], 1)),
            "precision": float(T[0] / max(T[0] + T[1], 1)),
            "accuracy": float(T[0] / max(T[0] + T[1] + T[2], 1)),
            "sensitivity_min": float(sens.min()) if sens.size else None,
            "precision_min": float(prec.min()) if prec.size else None,
            "accuracy_min": float(acc.min()) if acc.size else None,
            "sections": int(sel.sum()),
        }

    out = {"all": stats(np.ones(len(c), bool))}
    for name in ("ascending", "arch", "descending"):
        sel = seg == name
        if np.any(sel):
            out[name] = stats(sel)
    return out


def _distance_stats(d) -> dict:
    import numpy as np

    d = np.abs(np.asarray(d, dtype=np.float64))
    if d.size == 0:
        return {"mean": None, "median": None, "p95": None, "max": None, "n": 0}
    return {"mean": float(d.mean()), "median": float(np.median(d)), "p95": float(np.percentile(d, 95)),
            "max": float(d.max()), "n": int(d.size)}


def _quality(samples, curves, valid, centerline, sections, vertices, faces, axial, mask_ax) -> dict:
    """The report's quality figures (see :func:`reconstruct`)."""
    import numpy as np

    from .metrics import points_to_mesh_distance

    q = {}
    q["nurbs_to_marching_cubes_mm"] = _distance_stats(points_to_mesh_distance(samples.points, vertices, faces))
    q["surface"] = _surface_quality(samples, centerline)
    # Sensitivity / precision / accuracy of the NURBS sections against the segmentation mask
    # (the reference's Table: B-spline sections vs voxel contours), on a plane grid of a quarter
    # of the finest voxel spacing.
    frames = np.asarray(sections.frames)
    inv = np.linalg.inv(axial.affine)
    shape = np.asarray(mask_ax.shape)

    def in_mask(p):
        # nearest voxel (floor(x + 1/2), as order-0 interpolation), False outside the volume;
        # a direct lookup, without converting the ~10^7-voxel mask to float
        idx = np.floor(p @ inv[:3, :3].T + inv[:3, 3] + 0.5).astype(np.intp)
        inside = np.all((idx >= 0) & (idx < shape), axis=1)
        out = np.zeros(len(p), dtype=bool)
        out[inside] = mask_ax[tuple(idx[inside].T)]
        return out

    counts = []
    for i in range(len(sections)):
        half = 0.75 * float(sections.d_max_mm[i]) + 2 * float(axial.spacing.max())
        # ~1/4 voxel, but at most 200 x 200 samples per section
        pixel = max(float(axial.spacing.min()) / 4.0, 2 * half / 200.0)
        counts.append(_section_overlap(curves[i], valid[i], sections.centres[i], frames[i, :, 0],
                                       frames[i, :, 1], in_mask, pixel, half))
    q["sections_vs_segmentation"] = _confusion_summary(counts, sections.segments)
    q["plane_section_valid_fraction"] = float(valid.mean())
    # The reference matches the axial centerline with the one of sagittal reformats.
    from .errors import GeometryError
    from .geometry.reformat import sagittal_check

    try:
        q["sagittal_centerline_check_mm"] = sagittal_check(centerline, mask_ax, axial.affine).summary()
    except GeometryError as exc:
        q["sagittal_centerline_check_mm"] = {"error": str(exc)}
    seg = np.asarray(sections.segments)
    diam = {}
    for name in ("ascending", "arch", "descending"):
        sel = seg == name
        if np.any(sel):
            diam[name] = {
                "d_min_mm_mean": float(np.mean(sections.d_min_mm[sel])),
                "d_max_mm_mean": float(np.mean(sections.d_max_mm[sel])),
                "d_max_mm_max": float(np.max(sections.d_max_mm[sel])),
                "area_mm2_mean": float(np.mean(sections.areas_mm2[sel])),
                "sections": int(sel.sum()),
            }
    q["diameters"] = diam
    return q


def _truth_metrics(truth, samples, curves, valid, centerline, sections) -> dict:
    """Errors against an analytic phantom: surface distance (median/p95/max, per segment),
    coverage of the evaluated path, centerline distance, diameter error, and sensitivity /
    precision of the NURBS sections against the true lumen."""
    import numpy as np

    d, s, code = truth.closest(samples.points)
    on_path = truth.in_path(s)
    out = {}
    dd = np.abs(d[on_path])
    out["surface_median_mm"] = float(np.median(dd)) if dd.size else None
    out["surface_p95_mm"] = float(np.percentile(dd, 95)) if dd.size else None
    out["surface_max_mm"] = float(dd.max()) if dd.size else None
    per = {}
    for name, m in _segment_masks(truth, s, code).items():
        sel = on_path & m
        if np.any(sel):
            per[name] = _distance_stats(d[sel])
    out["surface_by_segment_mm"] = per
    # Coverage: fraction of the evaluated path (1 mm bins) that our surface reaches.
    s0, s1 = truth.path_range
    bins = np.arange(s0, s1 + 1.0, 1.0)
    hit = np.histogram(s[on_path & (np.abs(d) < 2.0)], bins=bins)[0] > 0
    out["path_coverage"] = float(hit.mean()) if hit.size else 0.0
    # Centerline: our samples against the true centerline on the path.
    cs = np.linspace(0.0, centerline.length_mm, max(100, int(centerline.length_mm)))
    cp = centerline.points(cs)
    _, s_true, _ = truth.closest(cp)
    sel = truth.in_path(s_true)
    cl_err = np.linalg.norm(cp - truth.aorta.point_at(s_true), axis=1)[sel]
    out["centerline_mean_mm"] = float(cl_err.mean()) if cl_err.size else None
    out["centerline_max_mm"] = float(cl_err.max()) if cl_err.size else None
    # the whole centerline, path or not, must stay in the lumen
    inside = getattr(truth, "inside", None) or (lambda p: truth.signed_distance(p) < 0)
    out["centerline_inside_lumen"] = float(np.mean(inside(cp)))
    # Diameters of the sections against the true diameter at the same place.
    _, s_sec, _ = truth.closest(np.asarray(sections.centres))
    sel = truth.in_path(s_sec)
    D = truth.aorta.diameter_at(s_sec)
    err = 0.5 * (np.abs(sections.d_min_mm - D) + np.abs(sections.d_max_mm - D))
    out["diameter_mean_error_mm"] = float(err[sel].mean()) if np.any(sel) else None
    # NURBS sections vs the true lumen.
    frames = np.asarray(sections.frames)
    counts = []
    for i in np.flatnonzero(sel):
        half = 0.75 * float(sections.d_max_mm[i]) + 3.0
        counts.append(_section_overlap(curves[i], valid[i], sections.centres[i], frames[i, :, 0], frames[i, :, 1],
                                       inside, 0.2, half, band_mm=1.0))
    out["sections_vs_truth"] = _confusion_summary(counts, np.asarray(sections.segments)[sel]) if counts else {}
    if hasattr(truth, "wall_samples"):
        out["wall_within_1_5mm"] = _wall_coverage(truth, samples, 1.5)
    return out


def _refine_to_image(surface, volume):
    """The lofted ``surface`` fitted to the lumen edge of ``volume`` (the series as acquired:
    its own voxels, whose box the edge model assumes): ``(surface, report dict)``."""
    import warnings

    from .errors import FittingError, InputError
    from .fitting.image import refine_to_image
    from .imaging.image_field import lumen_image

    try:
        image = lumen_image(volume, _sample_surface(surface, n_u=48, per_element_v=2).points)
        result = refine_to_image(surface, image)
    except (FittingError, InputError) as exc:  # the lofted surface stands; the report says why
        warnings.warn(f"refine-to-image left out: {exc}", UserWarning, stacklevel=3)
        return surface, {"applied": False, "reason": str(exc)}
    return result.surface, {"applied": True, **result.report.as_dict()}


def _lofted_truth(truth, lofted) -> dict:
    """The lofted surface's distances to the truth (before :func:`_refine_to_image`), overall
    and per segment, on the same sample grid as the refined surface's."""
    import numpy as np

    d, s, code = truth.closest(_sample_surface(lofted).points)
    on = truth.in_path(s)
    dd = np.abs(d[on])
    out = {"surface_median_mm": float(np.median(dd)) if dd.size else None,
           "surface_p95_mm": float(np.percentile(dd, 95)) if dd.size else None, "surface_by_segment_mm": {}}
    for name, m in _segment_masks(truth, s, code).items():
        if np.any(on & m):
            out["surface_by_segment_mm"][name] = _distance_stats(d[on & m])
    return out


def _grid_mesh(S):
    """Triangles of a surface sample grid ``(n_u, n_v, 3)``, periodic in u: ``(V, F)``."""
    import numpy as np

    n_u, n_v = S.shape[:2]
    i, j = np.meshgrid(np.arange(n_u), np.arange(n_v - 1), indexing="ij")
    a = i * n_v + j
    b = ((i + 1) % n_u) * n_v + j
    F = np.concatenate([np.stack([a, b, b + 1], -1).reshape(-1, 3), np.stack([a, b + 1, a + 1], -1).reshape(-1, 3)])
    return S.reshape(-1, 3), F


def _wall_coverage(truth, samples, tolerance_mm: float) -> dict:
    """Area fraction of the true aortic wall on the evaluated path (branches left out) within
    ``tolerance_mm`` of the NURBS surface, overall and per segment."""
    import numpy as np

    from .metrics import points_to_mesh_distance

    pts, w, s, seg = truth.wall_samples()
    V, F = _grid_mesh(np.asarray(samples.S))
    d = points_to_mesh_distance(pts, V, F)
    hit = d <= tolerance_mm
    out = {"all": float(np.sum(w * hit) / np.sum(w))}
    for name, m in _segment_masks(truth, s, seg).items():
        out[name] = float(np.sum(w[m] * hit[m]) / np.sum(w[m])) if np.any(m) else None
    return out


def _segment_masks(truth, s, code) -> dict:
    """``{name: mask}`` of samples per segment; with a truth that knows its aortic root
    (``root_range``: valve plane to the sinotubular junction) the root is its own entry and the
    ascending aorta starts above it."""
    import numpy as np

    from .imaging.phantom import SEGMENTS

    out = {name: np.asarray(code) == k for k, name in enumerate(SEGMENTS)}
    root = getattr(truth, "root_range", None)
    if root is not None:
        in_root = (np.asarray(s) >= root[0]) & (np.asarray(s) < root[1])
        out = {"root": out["ascending"] & in_root, "ascending": out["ascending"] & ~in_root,
               "arch": out["arch"], "descending": out["descending"]}
    return out


_FIGURE_TIMEOUT_S = 300.0  # the child draws in ~2 s; far beyond that it is taken as hung
_FIGURES_IN_CHILD = True


def draw_figures_in_child(enabled: bool) -> None:
    """Where this process's runs draw their report figures: in a child process started at load
    time (``True``, the default: in a fresh process the child's matplotlib import, ~2 s,
    overlaps the tracking on the other core), or in this process after the quality stage
    (``False``: for a long-lived process that runs many studies, such as a cohort's Dask
    worker, where matplotlib is imported once and the other cores are busy with other
    studies). The figures are the same either way."""
    global _FIGURES_IN_CHILD
    _FIGURES_IN_CHILD = bool(enabled)
# A cancelled child exits as soon as it runs (its listening thread); under heavy load starting
# its interpreter may take seconds. Only a child that has not exited by then is killed.
_CANCEL_TIMEOUT_S = 30.0


class _FigureJob:
    """The report's figures, drawn by a child process (:mod:`aortaiga._figure_worker`) on the
    other core while the quality stage runs.

    Started early (``_FigureJob()`` right after loading), so that the child's imports
    (matplotlib, ~2 s) overlap the tracking; :meth:`submit` hands it the plain-array job of
    :func:`_figure_data`; :meth:`publish` waits and copies the PNGs into the staged outputs.
    Where the child cannot be started or does not deliver, the figures are drawn in this
    process instead (same code, :func:`aortaiga._figure_worker.draw`), so a drawing error is
    raised here as before. ``folder`` is the job's private working folder (in a run, one inside
    its staging folder: :meth:`aortaiga._atomic.StagedOutputs.scratch`); it is removed, and a
    still running child cancelled (killed after :data:`_CANCEL_TIMEOUT_S`), when the job is
    published or garbage-collected (a failed run).
    """

    def __init__(self, folder):
        import os
        import subprocess
        import sys
        import weakref
        from pathlib import Path

        self._dir = Path(folder)
        self._job: dict | None = None
        self.seconds = 0.0
        self.peak_rss_mb: float | None = None  # of the child process, when it drew them
        self._proc = None
        env = dict(os.environ)
        # the child must import this very aortaiga, wherever it was imported from
        root = str(Path(__file__).resolve().parent.parent)
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        if sys.executable and _FIGURES_IN_CHILD:  # else publish() draws here
            try:
                with open(self._dir / "stderr.txt", "wb") as err:
                    self._proc = subprocess.Popen(
                        [sys.executable, "-m", "aortaiga._figure_worker", str(self._dir)],
                        stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=err, env=env)
            except OSError:
                self._proc = None
        self._cleanup = weakref.finalize(self, _FigureJob._remove, self._proc, self._dir)

    @staticmethod
    def _remove(proc, folder) -> None:
        import shutil

        if proc is not None:
            if proc.poll() is None:
                try:
                    proc.stdin.close()  # cancels a child still waiting for its job
                except OSError:
                    pass
                try:
                    proc.wait(timeout=_CANCEL_TIMEOUT_S)
                except Exception:
                    proc.kill()
                    proc.wait()
        shutil.rmtree(folder, ignore_errors=True)

    def submit(self, job: dict) -> None:
        import pickle

        self._job = job
        if self._proc is None or self._proc.poll() is not None:
            return
        with open(self._dir / "job.pickle", "wb") as f:
            pickle.dump(job, f, protocol=pickle.HIGHEST_PROTOCOL)
        try:
            self._proc.stdin.write(b"go\n")
            self._proc.stdin.close()
        except OSError:  # the child died: publish() draws here
            pass

    def publish(self, out) -> dict:
        import json
        import shutil
        from pathlib import Path

        from ._figure_worker import draw

        try:
            drawn = None
            if self._proc is not None:
                try:
                    self._proc.wait(timeout=_FIGURE_TIMEOUT_S)
                except Exception:  # a hung child: give up on it and draw here
                    self._proc.kill()
                    self._proc.wait()
                try:
                    result = json.loads((self._dir / "result.json").read_text())
                except (OSError, ValueError):
                    result = {}
                if "figures" in result:
                    drawn = {t: self._dir / name for t, name in result["figures"].items()}
                    self.seconds = float(result.get("seconds", 0.0))
                    self.peak_rss_mb = result.get("peak_rss_mb")
            if drawn is None:
                t0 = _time.perf_counter()
                drawn = draw(self._job, self._dir)
                self.seconds = _time.perf_counter() - t0
            figs = {}
            for title, path in drawn.items():
                dst = out.path(Path(path).name)
                shutil.copyfile(path, dst)
                figs[title] = dst
            return figs
        finally:
            self._cleanup()


def _figure_data(axial, track, sections, samples) -> dict:
    """The job of :func:`aortaiga._figure_worker.draw`: plain arrays for the report's figures
    (signals, sections over their slices, three MIPs with the surface, one slice's enhancement)."""
    import numpy as np

    from . import report as rep

    conv = np.asarray(track.convergence)
    signals = {
        "s_mm": np.asarray(sections.stations_mm), "d_min_mm": np.asarray(sections.d_min_mm),
        "d_max_mm": np.asarray(sections.d_max_mm), "centres_lps": np.asarray(sections.centres),
        "segments": list(sections.segments),
        "convergence": conv if conv.size else None,
        "convergence_index": np.asarray(track.convergence_slices) if conv.size else None,
        "arch_index": track.arch_slice,
    }
    image = np.asarray(axial.array)
    k = int(np.clip(np.median([r.slice_index for r in track.records]), 0, axial.shape[0] - 1))
    return {"figures": [
        ("signals", "Diameters, centres and convergence along the vessel", "signals.png", signals),
        ("overlay", "Sections over their axial slices", "sections.png",
         rep.sections_overlay_panels(image, axial.affine, np.asarray(sections.points))),
        ("views", "Surface over the image (three orthogonal MIPs)", "views.png",
         rep.orthogonal_views(image, axial.affine, samples.S[::2, ::2].reshape(-1, 3))),
        ("enhancement", "Enhancement histograms (one axial slice)", "enhancement.png", np.array(image[k])),
    ]}


def demo(out_dir="demo-out", *, progress: _Callable[[str], None] | None = None, modality: str = "MR",
         orientation: str = "axial", seed: int = 0, volumes: bool = False) -> ReconstructionResult:
    """Write the synthetic thoracic phantom as a DICOM series into ``OUT/phantom-dicom`` and
    reconstruct it into ``OUT`` with no seed given; the report gains a ``truth`` section with
    the errors against the phantom's analytic lumen.

    The series is written into a hidden folder first and renamed to ``phantom-dicom`` only when
    the reconstruction succeeded, so a failed demo leaves nothing behind either. ``volumes``: as
    for :func:`reconstruct` (the solid lumen and wall too).
    """
    import shutil
    from pathlib import Path

    from ._atomic import PHANTOM_PREFIX, OwnedFolder
    from .imaging.phantom import write_phantom_series

    say = progress or _quiet
    out_dir = Path(out_dir)
    claimed = _open_output(out_dir, None, allow_dicom_output=False)  # checked before the phantom
    staging = OwnedFolder(out_dir, PHANTOM_PREFIX)
    try:
        say(f"writing the synthetic phantom ({modality}, {orientation}) as a DICOM series")
        _, truth = write_phantom_series(staging.path, modality=modality, orientation=orientation, seed=seed)
        result = reconstruct(staging.path, out_dir, progress=progress, truth=truth, volumes=volumes)
        final = out_dir / "phantom-dicom"
        if final.exists():
            shutil.rmtree(final)
        staging.keep().rename(final)
        result.files["phantom-dicom/"] = final
        return result
    finally:
        staging.remove()
        claimed.discard()  # out_dir goes too if this call made it and nothing was published


# === export: solver formats (aortaiga.iga.export) ==========================================
def _read_solid(path):
    """The :class:`~aortaiga.iga.MultiPatch` of an ``aortaiga.multipatch`` file, else ``None``
    (the file is read again as ``aortaiga.nurbs``, whose reader names what is wrong)."""
    from .iga.files import _load_json
    from .iga.multipatch_files import MULTIPATCH_FORMAT, multipatch_from_dict

    obj, source = _load_json(path)
    if isinstance(obj, dict) and obj.get("format") == MULTIPATCH_FORMAT:
        return multipatch_from_dict(obj, source)
    return None


def export_file(input, format: str, output, *, tolerance: float | None = None):
    """Read an ``aortaiga.nurbs`` surface (or volume) or an ``aortaiga.multipatch`` solid and
    write it in a solver's format.

    Args:
        input: ``aortaiga.nurbs`` v1 file (a surface in 3-D; a volume such as ``wall.json`` for
            ``mfem``/``vtu``), or ``aortaiga.multipatch`` v1 (``lumen_volume.json``: ``mfem``
            or ``vtu``).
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
    from pathlib import Path

    from ._atomic import check_writable
    from .iga.export import export
    from .iga.files import read_nurbs_document

    check_writable(output)
    fmt = str(format).strip().lower()
    solid = _read_solid(input)
    if solid is not None:
        if fmt not in ("mfem", "vtu"):
            from .errors import ExportError

            raise ExportError(f"{input} is a multi-patch solid: it can be written as mfem or vtu, not {fmt}")
        return Path(export(solid, fmt, output))
    doc = read_nurbs_document(input)
    options = {}
    if fmt in ("iges", "bezier"):
        options["units"] = doc.units
    if fmt == "bezier":  # carry the frame and meta over, as `aortaiga extract` does
        options["frame"] = doc.frame
        options["meta"] = doc.meta
    if tolerance is not None:
        if fmt != "stl":
            from .errors import InputError

            raise InputError(f"--tolerance applies to --to stl only, not to --to {fmt}")
        options["tolerance"] = tolerance
    _check_export_memory(doc.spline, fmt)
    return Path(export(doc.spline, format, output, **options))


def _check_export_memory(spline, fmt: str) -> None:
    """Exports build the Bézier extraction (or an equally large patch set): refuse those that
    cannot fit, before the work (:func:`aortaiga._budget.check_extract`)."""
    from ._budget import check_extract
    from .splines.bezier import element_count

    check_extract(element_count(spline), spline.degrees, f"exporting this spline to {fmt}", verb="export")
