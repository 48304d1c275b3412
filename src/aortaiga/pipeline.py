"""The reconstruction as a list of stages: imaging -> geometry -> fitting -> iga -> report.

:func:`reconstruct` runs load, seed, tracking, centerline, sections, loft (and the fit to the
image), quality, volumes and write, each a function with a typed result; :func:`demo` runs it on
the synthetic phantom. With :mod:`aortaiga.cli`, :mod:`aortaiga.report` and
:mod:`aortaiga.batch` the only module that reaches across the layers.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import csv
import dataclasses
import importlib.metadata
import itertools
import json
import math
import os
import platform
import shutil
import tempfile
import time
import warnings
from collections.abc import Callable, Iterator
from typing import NamedTuple
from pathlib import Path

import numpy as np
from scipy.ndimage import median_filter

from . import __version__
from ._atomic import PHANTOM_PREFIX, OwnedFolder, StagedOutputs, atomic_write, atomic_write_text, remove_abandoned
from ._budget import check_reconstruct
from ._figure_job import FigureJob, figure_data
from .errors import (AortaigaError, FittingError, GeometryError, InputError, OrientationError,
                     OutputFolderError, SeedError, TrackingError)
from .file_commands import patch_elements
from .fitting import FitOptions, LoftOptions, interpolate_closed, loft
from .fitting.image import RefineOptions, refine_to_image
from .geometry import (FLAG_BORDER, FLAG_NOT_STAR, FLAG_OUTSIDE, Centerline, SectionOptions, Sections,
                       fit_centerline, label_segments, sagittal_check, sample_sections)
from .iga.files import write_bezier, write_nurbs
from .iga.jacobian import enclosed_volume, face_surface, jacobian_report
from .iga.multipatch_files import write_multipatch
from .iga.solid import solid_lumen
from .iga.wall import solid_wall
from .imaging import TrackingResult, Volume
from .imaging.branches import SUPRA_AORTIC_NAMES
from .imaging.dicom import _has_preamble
from .imaging.formats import load_volume, write_nifti
from .imaging.image_field import lumen_image
from .imaging.orientation_check import (OrientationFinding, check_orientation, refusal_message, seed_hint,
                                        warning_message)
from .imaging.phantom import write_phantom_series
from .imaging.reformat import to_axial
from .imaging.seed import find_descending_aorta_seed
from .imaging.surface import lumen_surface, write_mesh
from .imaging.track import track_aorta
from .metrics import PlaneCurves, lofted_truth, reconstruction_quality, truth_metrics
from .reconstruct_options import ReconstructOptions
from .report import write_html_report
from .splines import NURBS
from .splines.bezier import BezierExtraction, bezier_extraction
from .splines.host import derivatives_host, evaluate_host

__all__ = ["reconstruct", "ReconstructOptions", "ReconstructionResult", "demo", "plane_sections", "Loaded", "Seed",
           "Tracking", "CenterlineStage", "SectionsStage", "Surface", "LumenMesh", "Quality", "Report"]

Progress = Callable[[str], None]


def _quiet(message: str) -> None:
    pass


# === stage results =========================================================================
@dataclasses.dataclass(frozen=True)
class Loaded:
    """The load stage: the series as stored (``volume``), its axial stack (``axial``, inferior
    first) and the check of the header's orientation against the image (``orientation``; the
    report's warning text in ``orientation_warning``, ``None`` where consistent)."""

    volume: Volume
    axial: Volume
    orientation: OrientationFinding
    orientation_warning: str | None


@dataclasses.dataclass(frozen=True)
class Seed:
    """Where tracking starts: ``point_lps`` ``(3,)`` LPS mm, and ``how`` it was found (the
    report's ``seed_source``)."""

    point_lps: np.ndarray
    how: str


@dataclasses.dataclass(frozen=True)
class Tracking:
    """The tracking stage: the tracker's ``result``, the ``seed`` that gave it (an automatic
    seed may have been moved up) and the descriptions of its ``early_stops`` (tracking ended
    before an end of the aorta; only with ``partial``)."""

    result: TrackingResult
    seed: Seed
    early_stops: tuple[str, ...]


@dataclasses.dataclass(frozen=True)
class CenterlineStage:
    """The centerline fitted to the tracked path, and the median tracked radius (mm; ``None``
    where the tracker measured none)."""

    centerline: Centerline
    radius_mm: float | None


@dataclasses.dataclass(frozen=True)
class SectionsStage:
    """The sections lofted: ``sections`` (the failed ones left out), their number before that
    (``n_sections``), the inset of the two end stations (``end_margin_mm`` ``(2,)``) and the
    stations of the sections left out (``left_out_s_mm``)."""

    sections: Sections
    n_sections: int
    end_margin_mm: np.ndarray
    left_out_s_mm: list[float]


@dataclasses.dataclass(frozen=True)
class Surface:
    """The loft stage: the final ``surface`` (fitted to the image where asked), the ``lofted``
    one before that, the fit's report (``refinement``, ``None`` where not asked) and the final
    surface's Bézier ``extraction``."""

    surface: NURBS
    lofted: NURBS
    refinement: dict | None
    extraction: BezierExtraction


class LumenMesh(NamedTuple):
    """The marching-cubes lumen: ``vertices`` ``(V, 3)`` LPS mm and ``faces`` ``(F, 3)``."""

    vertices: np.ndarray
    faces: np.ndarray


@dataclasses.dataclass(frozen=True)
class Quality:
    """The quality stage: the surface's shared sample grid, its plane sections and the report's
    ``quality`` section."""

    samples: SurfaceSamples
    curves: PlaneCurves
    report: dict


@dataclasses.dataclass
class Report:
    """The content of ``report.json`` (format ``aortaiga.report`` v1, mm, LPS), one field per
    top-level key; :meth:`as_dict` gives the JSON object, written once by the write stage.

    Attributes:
        input: the series (modality, shapes, spacing, orientation check and warning).
        parameters: the options used and what was chosen from them (seed, stations, level).
        sizes: sizes of the outputs (control net, elements, sections, planes, mesh, length).
        tracking: where and why tracking stopped, the branch ostia, a dissection followed.
        partial: whether tracking stopped before an end of the aorta.
        quality: the surface against the mask and the mesh (:func:`aortaiga.metrics.reconstruction_quality`).
        refine_to_image: the fit to the image's report, ``None`` where not asked.
        volumes: the solids' checks, ``None`` without ``volumes``.
        software: package versions.
        warnings: the sections' and the solids' warnings.
        truth: errors against the phantom's truth, where given.
        figures: ``{title: file name}`` of the figures, where drawn.
        figures_process_peak_rss_mb: the figure process's peak memory, where drawn.
        timings_s: seconds per stage, filled in last.
    """

    input: dict
    parameters: dict
    sizes: dict
    tracking: dict
    partial: bool
    quality: dict
    refine_to_image: dict | None
    volumes: dict | None
    software: dict
    warnings: list
    truth: dict | None = None
    figures: dict | None = None
    figures_process_peak_rss_mb: float | None = None
    timings_s: dict | None = None

    def as_dict(self) -> dict:
        """The JSON object of ``report.json``, keys in the file's order (the optional ones,
        ``truth`` and the figures', only where present)."""
        out = {"format": "aortaiga.report", "version": 1, "units": "mm", "frame": "LPS"}
        out.update((f.name, getattr(self, f.name)) for f in dataclasses.fields(self)
                   if f.name not in _OPTIONAL_REPORT_KEYS)
        del out["timings_s"]
        if self.truth is not None:
            out["truth"] = self.truth
        if self.figures is not None:
            out["figures"] = self.figures
            out["figures_process_peak_rss_mb"] = self.figures_process_peak_rss_mb
        if self.timings_s is not None:
            out["timings_s"] = self.timings_s
        return out


_OPTIONAL_REPORT_KEYS = {"truth", "figures", "figures_process_peak_rss_mb"}


@dataclasses.dataclass
class ReconstructionResult:
    """What :func:`reconstruct` produced.

    Attributes:
        out_dir: the output folder.
        files: ``{name: path}`` of every file written.
        surface: the lumen surface (:class:`aortaiga.splines.NURBS`, LPS mm; u periodic
            around the vessel, v from the ascending end to the descending end).
        report: the ``report.json`` content.
        tracking, centerline, sections: the intermediate results (see their modules).
    """

    out_dir: Path
    files: dict[str, Path]
    surface: NURBS
    report: dict
    tracking: TrackingResult | None = None
    centerline: Centerline | None = None
    sections: Sections | None = None

    def summary(self) -> str:
        """The command line's summary of the run: sizes, quality, warnings, the files."""
        lines = [f"aortaiga: reconstruction written to {self.out_dir}", *self._quality_lines(),
                 *self._warning_lines(), f"  total {self.report['timings_s']['total']:.1f} s"]
        lines.extend(f"  {name}" for name in sorted(self.files))
        return "\n".join(lines)

    def _quality_lines(self) -> list[str]:
        q = self.report.get("quality", {})
        dist = q.get("nurbs_to_marching_cubes_mm", {})
        lines = [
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
            split = f", on the net split {ref['subdivide']}x" if ref.get("subdivide", 1) > 1 else ""
            lines.append(f"  refined to the image: edge offset {ref['edge_offset_before_mm']:.3f} -> "
                         f"{ref['edge_offset_after_mm']:.3f} mm (median){split}, {ref['seconds']:.1f} s")
        return lines

    def _warning_lines(self) -> list[str]:
        lines = []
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
        return lines


# === reconstruct ===========================================================================
def reconstruct(dicom_dir, out_dir, options: ReconstructOptions | None = None, *, progress: Progress | None = None,
                truth=None, **changes) -> ReconstructionResult:
    """DICOM series (or NIfTI/MetaImage/NRRD volume) -> NURBS lumen surface and solver files.

    Stages: load -> axial reformat -> seed (given or automatic) -> tracking (mask, centroids)
    -> marching-cubes lumen surface -> centerline (least squares) -> perpendicular sections
    (rotation-minimizing frames, ``points_per_section`` points at equal polar angles) ->
    closed section curves -> loft -> Bézier extraction -> quality -> files and report.

    Args:
        dicom_dir: folder of DICOM files (or a volume file).
        out_dir: output folder; files are published only when every stage succeeded.
        options: :class:`ReconstructOptions` (default: all defaults).
        progress: callback receiving one-line progress messages.
        truth: optional :class:`aortaiga.imaging.phantom.PhantomTruth`; adds a ``truth``
            section (errors against the analytic phantom) to the report.
        **changes: options given by name, applied to ``options`` (``reconstruct(d, o,
            figures=False)``).

    Returns:
        :class:`ReconstructionResult`.

    Raises:
        InputError: an option out of range or unknown (before anything is read or written).
        ResourceLimitError: the job would need more memory than is available (checked before
            loading with the options, after loading with the volume's size, and before the
            sections with their number).
        OutputFolderError: ``out_dir`` is not a writable folder, or is the input folder or
            holds DICOM files (checked before loading).
        OrientationError: right after loading, before the seed: the image shows the body's
            long axis along another axis than the header's z, on strong evidence (e.g. coronal
            slices whose header says axial); not with ``trust_orientation``.
        AortaigaError: any other bad input (unreadable series, seed outside the aorta, ...).
            After any error nothing is left in ``out_dir`` (see ``docs/errors.md``).
    """
    if options is None:
        options = ReconstructOptions()
    elif not isinstance(options, ReconstructOptions):
        raise InputError(f"options must be a ReconstructOptions, got {type(options).__name__}; give the "
                         "options by name or as aortaiga.ReconstructOptions(...)")
    options = options.replace(**changes)
    check_reconstruct(None, options.n_sections, options.points_per_section, options.degree)
    outputs = _open_output(out_dir, dicom_dir, options.allow_dicom_output)
    _remove_old_figure_folders()
    try:
        return _reconstruct(dicom_dir, outputs, options, progress or _quiet, truth)
    finally:
        outputs.discard()  # a no-op after a successful run: everything was published


class _StageClock:
    """Times the stages (``timings_s`` of the report) and announces each one."""

    def __init__(self, say: Progress):
        self.say = say
        self.timings: dict[str, float] = {}
        self.t_start = time.perf_counter()

    @contextlib.contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        self.timings[name] = time.perf_counter()
        self.say(f"{name} ...")
        try:
            yield
        except AortaigaError as exc:
            if exc.stage is None:  # the innermost stage names it
                exc.stage = name
            raise
        self.timings[name] = time.perf_counter() - self.timings[name]

    def rounded(self) -> dict[str, float]:
        """The timings with the total, rounded for the report."""
        self.timings["total"] = time.perf_counter() - self.t_start
        return {k: round(float(v), 4) for k, v in self.timings.items()}


@dataclasses.dataclass(frozen=True)
class _Stages:
    """Every stage's result of one run, as the report and the write stage read them."""

    loaded: Loaded
    tracking: Tracking
    centerline: CenterlineStage
    sections: SectionsStage
    surface: Surface
    mesh: LumenMesh
    quality: Quality
    solids: _Solids | None


def _reconstruct(dicom_dir, outputs: StagedOutputs, options: ReconstructOptions, say: Progress,
                 truth) -> ReconstructionResult:
    """The stages of :func:`reconstruct` once its options and output folder are checked,
    writing into the opened staging folder ``outputs``."""
    clock = _StageClock(say)
    with clock("load"):
        loaded = _load(dicom_dir, options, say)
    # The figure process imports matplotlib on the second core while the tracking runs.
    figure_job = FigureJob(outputs.scratch("figures-")) if options.figures else None
    _announce_volume(loaded, say)
    _check_slice_range(loaded.axial, options)
    with clock("seed"):
        seed = _find_seed(loaded, options)
    say(f"seed {np.round(seed.point_lps, 1).tolist()} LPS mm ({seed.how})")
    with clock("tracking"):
        tracking = _track(loaded, seed, options, say)
    tracking = _check_stops(tracking, options.partial, say)
    mesh_job = _start_lumen_mesh(loaded.axial, tracking.result)
    with clock("centerline"):
        centerline = _centerline(tracking.result)
    say(f"centerline {centerline.centerline.length_mm:.1f} mm")
    with clock("sections"):
        sections = _sections(loaded, tracking.result, centerline, options)
    _announce_sections(sections, options, say)
    surface = _surface(loaded.volume, sections.sections, options, clock)
    with clock("marching_cubes"):  # the wait for the background triangulation
        mesh, clock.timings["marching_cubes_concurrent"] = mesh_job.result()
    with clock("quality"):
        quality = _quality(loaded.axial, tracking.result, centerline, sections, surface.surface, mesh, figure_job)
    solids = None
    if options.volumes:
        with clock("volumes"):
            solids = _solids(surface.surface)
        say(solids.summary())
    stages = _Stages(loaded, tracking, centerline, sections, surface, mesh, quality, solids)
    report = _report(stages, options)
    if truth is not None:
        with clock("truth_metrics"):
            report.truth = _truth(truth, stages)
    files = _write(outputs, stages, report, figure_job, clock)
    say(f"wrote {len(files)} files to {outputs.out_dir}")
    return ReconstructionResult(out_dir=outputs.out_dir, files=files, surface=surface.surface,
                                report=report.as_dict(), tracking=tracking.result,
                                centerline=centerline.centerline, sections=sections.sections)


# --- load and seed -------------------------------------------------------------------------
def _load(dicom_dir, options: ReconstructOptions, say: Progress) -> Loaded:
    """Read the series, check its size against the memory, reformat it to axial and check the
    header's orientation against the image (before the seed and the tracking, which take the
    header's z as superior)."""
    volume = load_volume(dicom_dir, series=options.series, keep_descriptions=options.keep_descriptions,
                         resample_uneven=options.resample_uneven)
    check_reconstruct(volume.array.size, options.n_sections, options.points_per_section, options.degree)
    axial = to_axial(volume)
    orientation, warning = _check_orientation(volume, dicom_dir, options.trust_orientation, say)
    return Loaded(volume, axial, orientation, warning)


def _announce_volume(loaded: Loaded, say: Progress) -> None:
    volume, axial = loaded.volume, loaded.axial
    say(f"volume {volume.shape} (axial stack {axial.shape}), spacing {np.round(axial.spacing, 3).tolist()} mm, "
        f"{volume.modality or 'unknown modality'}")


def _check_slice_range(axial: Volume, options: ReconstructOptions) -> None:
    """``first_slice`` and ``last_slice`` against the axial stack (known only after loading)."""
    n_ax = axial.shape[0]
    for name, value in (("--first-slice", options.first_slice), ("--last-slice", options.last_slice)):
        if value is not None and not 0 <= value < n_ax:
            raise InputError(
                f"{name} {value} is outside the axial stack's slices 0..{n_ax - 1} (inferior first)"
            )


class _OrientationCheck(NamedTuple):
    """The orientation check's ``finding`` and the report's warning text (``None``: none)."""

    finding: OrientationFinding
    report_warning: str | None


def _check_orientation(volume, source, trust: bool, say: Progress) -> _OrientationCheck:
    """The header's orientation against the image, right after loading; the warning shown
    names the input, the report's copy does not.

    Raises:
        OrientationError: strong evidence against the header, unless ``trust``.
    """
    finding = check_orientation(volume)
    if finding.consistent:
        say(f"orientation: {finding.explanation}")
        return _OrientationCheck(finding, None)
    if finding.strong and not trust:
        raise OrientationError(refusal_message(finding, volume, source))
    warnings.warn(warning_message(finding, volume, source, trusted=trust), UserWarning, stacklevel=4)
    return _OrientationCheck(finding, warning_message(finding, volume, None, trusted=trust))


def _find_seed(loaded: Loaded, options: ReconstructOptions) -> Seed:
    """The seed given (LPS or voxel) or found automatically; where the automatic search fails
    on a series whose orientation looks wrong, the error says what the image suggests."""
    given = options.seed_lps is not None or options.seed_voxel is not None
    try:
        return _seed_from_args(loaded.volume, loaded.axial, options.seed_lps, options.seed_voxel)
    except SeedError as exc:
        if loaded.orientation.consistent or given:
            raise
        raise SeedError(f"{exc}; {seed_hint(loaded.orientation, loaded.volume)}") from None


def _seed_from_args(volume, axial, seed_lps, seed_voxel) -> Seed:
    """The seed in LPS mm from ``--seed`` (LPS) or ``--seed-voxel I J K`` (column, row, slice
    of the series as stored), or found automatically on the axial stack."""
    if seed_lps is not None:
        seed = np.asarray(seed_lps, dtype=np.float64)
        if seed.shape != (3,) or not np.all(np.isfinite(seed)):
            raise SeedError("--seed needs three finite numbers X Y Z (LPS mm)")
        return Seed(seed, "given (LPS)")
    if seed_voxel is not None:
        i, j, k = (int(v) for v in seed_voxel)
        index = np.array([k, j, i], dtype=np.float64)  # array axis order (slice, row, column)
        if not volume.contains_index(index):
            raise SeedError(
                f"--seed-voxel {i} {j} {k} (column, row, slice) lies outside the series of "
                f"{volume.shape[2]} columns x {volume.shape[1]} rows x {volume.shape[0]} slices"
            )
        return Seed(volume.index_to_lps(index), "given (voxel)")
    return Seed(find_descending_aorta_seed(axial), "automatic")


def _higher_automatic_seed(axial, seed: Seed) -> Seed | None:
    """Where an automatic seed gave no path, the same tube one diameter above the field's lower
    edge (:func:`aortaiga.imaging.seed.find_descending_aorta_seed`, ``above_edge``), or ``None``
    (a given seed, or no other point)."""
    if seed.how != "automatic":
        return None
    higher = find_descending_aorta_seed(axial, above_edge=True)
    if np.allclose(higher, seed.point_lps):
        return None
    return Seed(higher, "automatic (one diameter above the field's lower edge)")


# --- tracking ------------------------------------------------------------------------------
def _track(loaded: Loaded, seed: Seed, options: ReconstructOptions, say: Progress) -> Tracking:
    """Track the aorta from ``seed``; an automatic seed that gives no path is moved up once.

    The tracker runs on the series as given: it reformats to axial itself and returns the mask
    on the series' own grid, which is what segmentation.nii.gz must overlay.
    """
    on_plane = _plane_counter(say)
    try:
        result = _track_from(loaded, seed, options, on_plane)
    except TrackingError:
        higher = _higher_automatic_seed(loaded.axial, seed)
        if higher is None:
            raise
        seed = higher
        say(f"no path from the seed; seed {np.round(seed.point_lps, 1).tolist()} LPS mm ({seed.how})")
        result = _track_from(loaded, seed, options, on_plane)
    return Tracking(result, seed, ())


def _track_from(loaded: Loaded, seed: Seed, options: ReconstructOptions, on_plane) -> TrackingResult:
    return track_aorta(loaded.volume, seed_lps=seed.point_lps, first_slice=options.first_slice,
                       last_slice=options.last_slice, progress=on_plane, axial=loaded.axial)


def _plane_counter(say: Progress):
    """The tracker's progress callback: a message every 25 planes."""
    n_planes = [0]

    def on_plane(step, centre):
        n_planes[0] += 1
        if n_planes[0] % 25 == 0:
            say(f"tracking: plane {n_planes[0]}, centre z = {centre[2]:.1f} mm")

    return on_plane


def _check_stops(tracking: Tracking, partial: bool, say: Progress) -> Tracking:
    """``tracking`` with its early stops; an early stop is an error unless ``partial``.

    Raises:
        TrackingError: tracking stopped before an end of the aorta, without ``partial``.
    """
    track = tracking.result
    say(f"tracked {len(track.records)} planes, arch slice {track.arch_slice}")
    early = tuple(st.describe() for st in track.stops if not st.natural)
    if early and not partial:
        raise TrackingError(
            "tracking stopped before the end of the aorta: " + "; ".join(early)
            + "; move the seed, or give --partial to write what was tracked"
        )
    for line in early:
        say(f"partial result: {line}")
    return dataclasses.replace(tracking, early_stops=early)


def _start_lumen_mesh(axial, track: TrackingResult) -> concurrent.futures.Future:
    """Triangulate the lumen on the second core while the centerline, sections and loft run:
    only the quality stage and the STL need it. The future gives ``(LumenMesh, seconds)``."""
    mesher = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="aortaiga-mesh")
    t_mesh = time.perf_counter()

    def mesh():
        vertices, faces = lumen_surface(axial, track.mask_axial, level=track.lumen_level)
        return LumenMesh(vertices, faces), time.perf_counter() - t_mesh

    job = mesher.submit(mesh)
    mesher.shutdown(wait=False)
    return job


# --- centerline ----------------------------------------------------------------------------
def _centerline(track: TrackingResult) -> CenterlineStage:
    """The centerline fitted to the tracked path, smoothed for the median tracked radius."""
    radius = float(np.median(track.radius_mm)) if len(track.radius_mm) else None
    return CenterlineStage(fit_centerline(track.path_lps, radius_mm=radius), radius)


# --- sections ------------------------------------------------------------------------------
#: The flags of a failed section (the contour reached the plane's border or left the volume,
#: or is not star-shaped about its centre): left out of the loft.
_HARD_FLAGS = FLAG_BORDER | FLAG_OUTSIDE | FLAG_NOT_STAR


def _local_levels(track, centerline):
    """The lumen iso-level along the centerline: the tracked sections' own levels (midway
    between their lumen and what borders it), a running median over seven of them, linearly
    interpolated in arclength: ``level(s_mm) -> levels``. (One level for the whole aorta is
    wrong where an MR coil's sensitivity or the tissue around the aorta changes.)"""
    s_rec = centerline.closest(np.asarray(track.path_lps))[0]
    lv = np.array([r.level for r in track.records], dtype=np.float64)
    order = np.argsort(s_rec)
    s_rec, lv = s_rec[order], median_filter(lv[order], size=min(7, len(lv)), mode="nearest")
    return lambda s: np.interp(s, s_rec, lv)


def _segment_labels(centerline, track, radius):
    """``stations -> labels``: anatomical when the tracker found the three supra-aortic ostia
    (ascending to the brachiocephalic ostium, arch to 1.5 left-subclavian diameters past its
    ostium), else the axial-slice definition (:func:`aortaiga.geometry.label_segments`)."""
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


def _sections(loaded: Loaded, track: TrackingResult, centerline: CenterlineStage,
              options: ReconstructOptions) -> SectionsStage:
    """Perpendicular sections along the centerline, untangled where neighbours cut each other,
    with the failed and still crossing interior sections left out."""
    n_sections = _section_count(loaded.volume, centerline, options)
    ends = _end_planes(loaded.axial, track, centerline, n_sections)
    stations = centerline.centerline.stations(count=n_sections, margin_mm=ends.margin_mm)
    frames = _end_tilted_frames(centerline.centerline, stations, ends)
    sections = _sample_untangled(loaded.axial, track, centerline, stations, options, frames)
    sections, left_out = _leave_out_failed(sections, options.degree, centerline.radius_mm or 10.0)
    return SectionsStage(sections, n_sections, ends.margin_mm, left_out)


def _section_count(volume, centerline: CenterlineStage, options: ReconstructOptions) -> int:
    """The sections asked for, or one every half radius (at least 2 mm apart), checked against
    the memory."""
    if options.n_sections is not None:
        return options.n_sections
    spacing = max(2.0, 0.5 * (centerline.radius_mm or 10.0))
    n_sections = int(max(options.degree + 2, np.ceil(centerline.centerline.length_mm / spacing) + 1))
    check_reconstruct(volume.array.size, n_sections, options.points_per_section, options.degree, chosen=True)
    return n_sections


class _EndPlanes(NamedTuple):
    """The inset ``margin_mm`` ``(2,)`` of the end stations, the normals ``(2, 3)`` (along the
    centerline) the end sections turn towards, and how far they may turn, ``max_tilt_rad``
    ``(2,)``."""

    margin_mm: np.ndarray
    normals: np.ndarray
    max_tilt_rad: np.ndarray


def _end_planes(axial, track: TrackingResult, centerline: CenterlineStage, n_sections: int) -> _EndPlanes:
    """Where the end sections go so that they are whole, and how they are tilted.

    The mask ends where tracking stopped, cut at each end by the planes of
    ``track.mask_end_cuts`` (the tracker's end planes where it does not say), which need not be
    perpendicular to the fitted centerline's ends. A section whose plane makes the
    angle ``a`` with a cut must sit the radius times ``tan(a)`` inside it. The end section
    turns towards the bisector of its end's cuts (the plane that keeps clear of both soonest)
    as far as keeps its far edge ``_UNTANGLE_MARGIN`` of the station spacing clear of its
    neighbour's plane; the inset covers what is left against the farther cut, plus a voxel.
    """
    cl, radius = centerline.centerline, (centerline.radius_mm or 10.0)
    tangents = cl.tangents(np.array([0.0, cl.length_mm]))
    cuts = _mask_end_cuts(track)
    spacing = cl.length_mm / max(1, n_sections - 1)
    max_tilt = float(np.arctan((1.0 - _UNTANGLE_MARGIN) * spacing / radius))
    normals, margin = np.empty((2, 3)), np.empty(2)
    for end, t in enumerate(tangents):
        n = cuts[end] * (1.0 if end else -1.0)  # along the centerline, like t
        bisector = n.sum(axis=0)
        normals[end] = bisector / np.linalg.norm(bisector)
        m = _rotation_towards(t, normals[end], max_tilt) @ t
        left = np.arccos(np.clip(n @ m, -1.0, 1.0)).max()
        margin[end] = min(0.25 * cl.length_mm,
                          radius * np.tan(min(left, np.radians(60.0))) + float(axial.spacing.max()))
    return _EndPlanes(margin, normals, np.full(2, max_tilt))


def _mask_end_cuts(track: TrackingResult) -> np.ndarray:
    """``(2, K, 3)`` outward normals of the planes that cut the mask at its ends: the tracker's
    (:attr:`TrackingResult.mask_end_cuts`), or its end sections' planes."""
    if track.mask_end_cuts is not None:
        return np.asarray(track.mask_end_cuts, dtype=np.float64)
    first, last = (np.asarray(r.normal_lps, dtype=np.float64) for r in (track.records[0], track.records[-1]))
    path = np.asarray(track.path_lps, dtype=np.float64) if len(track.path_lps) > 1 else None
    out = [first, last]
    if path is not None:  # orient them outwards, by the path's ends
        out[0] = first if (path[0] - path[1]) @ first >= 0 else -first
        out[1] = last if (path[-1] - path[-2]) @ last >= 0 else -last
    return np.stack(out)[:, None, :]


def _rotation_towards(t: np.ndarray, n: np.ndarray, max_angle: float) -> np.ndarray:
    """The rotation ``(3, 3)`` that turns the unit vector ``t`` towards ``n`` by their angle, at
    most ``max_angle``, about ``t x n`` (Rodrigues; the identity where they are parallel)."""
    axis = np.cross(t, n)
    sin = float(np.linalg.norm(axis))
    angle = min(float(np.arctan2(sin, float(t @ n))), float(max_angle))
    if sin < 1e-12 or angle <= 0.0:
        return np.eye(3)
    a = axis / sin
    K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + np.sin(angle) * K + (1.0 - np.cos(angle)) * (K @ K)


def _end_tilted_frames(cl: Centerline, stations, ends: _EndPlanes) -> np.ndarray:
    """The rotation-minimizing frames at ``stations`` with the two end frames turned towards
    ``ends.normals``, by at most ``ends.max_tilt_rad`` (about ``t x n``, so the in-plane axes
    move as little as they can): ``(S, 3, 3)``."""
    frames = cl.frames(stations)
    for i, k in ((0, 0), (1, len(frames) - 1)):
        frames[k] = _rotation_towards(frames[k, :, 2], ends.normals[i], ends.max_tilt_rad[i]) @ frames[k]
    return frames


def _sample_untangled(axial, track: TrackingResult, centerline: CenterlineStage, stations,
                      options: ReconstructOptions, frames=None) -> Sections:
    """The sections at ``stations``, sampled again with tilted frames where two neighbouring
    planes cut each other's section.

    On the curved, wide ascending aorta a loft through such sections folds, and leaving one
    out leaves a gap the loft bridges with a crease: the interior one is tilted towards its
    neighbours' mean normal and every station sampled again (up to three times, as a tilted
    plane may come close to its other neighbour); what still crosses is left out afterwards.
    ``frames`` ``(S, 3, 3)``: the first frames (default the rotation-minimizing ones).
    """
    cl, radius = centerline.centerline, centerline.radius_mm
    levels, mask = _local_levels(track, cl), track.mask_axial
    section_options = SectionOptions(stations=stations, n_points=options.points_per_section,
                                     convex_hull=options.convex_hull,
                                     start_angle_deg=options.start_angle_deg,
                                     segments=_segment_labels(cl, track, radius or 10.0))
    sections = sample_sections(cl, axial, level=levels, mask=mask, frames=frames, options=section_options)
    for _ in range(3):
        frames = _untangled_frames(cl, stations, sections, _HARD_FLAGS, frames)
        if frames is None:
            break
        sections = sample_sections(cl, axial, level=levels, mask=mask, frames=frames,
                                   options=section_options)
    return sections


class _KeptSections(NamedTuple):
    """The sections to loft and the stations (mm) of those left out."""

    sections: Sections
    left_out_s_mm: list[float]


def _leave_out_failed(sections: Sections, degree: int, radius_mm: float) -> _KeptSections:
    """The sections to loft, and the stations (mm) of those left out.

    Failed interior sections (:data:`_HARD_FLAGS`) are left out; the surface bridges them
    smoothly, and the two end sections are kept so the path stays covered. The softer flags
    (an area or shape change against the neighbours) stay in report.json only: on real anatomy
    they mark the root's sinuses, the arch's curvature and the ascending aorta's width, and the
    tracker's mask already keeps branches and touching vessels out of the sections, so leaving
    them out would open gaps the loft bridges wrongly; what bump a branch base still makes is
    cut back to the neighbouring sections (``without_bumps``). Of two sections that cut each
    other the interior one goes (a loft would fold). Nothing is left out where fewer than
    ``degree + 2`` sections would remain, and a gap longer than :data:`_MAX_BRIDGED_RADII`
    ``radius_mm`` (the median tracked radius, mm) is refused (:func:`_check_bridged`).
    """
    flagged = (np.asarray(sections.flags) & _HARD_FLAGS) != 0
    flagged[[0, -1]] = False
    sections = sections.without_bumps()
    flagged |= _crossing_sections(np.asarray(sections.points), np.asarray(sections.centres),
                                  np.asarray(sections.frames)[:, :, 2], ~flagged)
    _check_bridged(flagged, np.asarray(sections.stations_mm), radius_mm)
    dropped = [float(x) for x in np.asarray(sections.stations_mm)[flagged]]
    if np.count_nonzero(~flagged) >= degree + 2 and dropped:
        return _KeptSections(sections.select(~flagged), dropped)
    return _KeptSections(sections, [])


#: The longest gap, in radii of the vessel, the loft may bridge where sections are left out
#: (failed, or crossing their neighbours) between two kept ones: eight sections in a row at the
#: default spacing of half a radius. Past that the surface has nothing to follow (a label-driven
#: CT once lost all 38 sections of its descending aorta, and the loft's net reached a metre off).
_MAX_BRIDGED_RADII = 4.5


def _check_bridged(left_out: np.ndarray, stations_mm: np.ndarray, radius_mm: float) -> None:
    """Refuse to loft over a gap longer than :data:`_MAX_BRIDGED_RADII` ``radius_mm``.

    Args:
        left_out: ``(S,)`` bool, the sections left out (the two end sections never are).
        stations_mm: ``(S,)`` their stations along the centerline, mm, increasing.
        radius_mm: the vessel's radius, mm.

    Raises:
        GeometryError: such a gap, named by the stations left out in it.
    """
    out = np.concatenate([[False], np.asarray(left_out, bool), [False]]).astype(np.int8)
    first = np.flatnonzero(np.diff(out) == 1)  # the runs of left-out sections: [first, last]
    last = np.flatnonzero(np.diff(out) == -1) - 1
    st = np.asarray(stations_mm, dtype=np.float64)
    gap = st[np.minimum(last + 1, len(st) - 1)] - st[np.maximum(first - 1, 0)]
    if len(gap) and gap.max() > _MAX_BRIDGED_RADII * radius_mm:
        k = int(np.argmax(gap))
        a, b = int(first[k]), int(last[k])
        raise GeometryError(
            f"the sections from s = {st[a]:.1f} to {st[b]:.1f} mm ({b - a + 1} in a row) failed or cross their "
            f"neighbours, and a surface lofted over the {gap[k]:.0f} mm between their kept neighbours would follow "
            "nothing there: the lumen could not be cut across there; check the series there (a neighbour "
            "touching the aorta, the slice spacing) or give --first-slice/--last-slice to leave that part out"
        )


def _announce_sections(stage: SectionsStage, options: ReconstructOptions, say: Progress) -> None:
    dropped = stage.left_out_s_mm
    say(f"{len(stage.sections)} sections of {options.points_per_section} points"
        + (f" ({len(dropped)} flagged interior sections left out)" if dropped else ""))


# --- loft ----------------------------------------------------------------------------------
def _surface(volume, sections: Sections, options: ReconstructOptions, clock: _StageClock) -> Surface:
    """The lofted surface, fitted to the image where asked, and its Bézier extraction."""
    with clock("loft"):
        lofted = _loft(sections, options.degree)
    surface, refinement = lofted, None
    if options.refine_image:
        with clock("refine_to_image"):
            surface, refinement = _refine_to_image(lofted, volume, RefineOptions(subdivide=options.refine_subdivide))
        if refinement["applied"]:
            split = f", net split {refinement['subdivide']}x" if refinement["subdivide"] > 1 else ""
            clock.say(f"refined to the image: edge offset {refinement['edge_offset_before_mm']:.3f} -> "
                      f"{refinement['edge_offset_after_mm']:.3f} mm, {sum(refinement['steps'])} steps{split}")
    return Surface(surface, lofted, refinement, bezier_extraction(surface))


def _loft(sections: Sections, degree: int) -> NURBS:
    """Closed curves through the sections, lofted.

    Point k of every section lies at the same polar angle of the rotation-minimizing frame, so
    uniform closed interpolation makes the section curves compatible as they are (the same
    periodic knot vector, aligned start points): they are lofted without resampling. The
    section count changes with every scan; ``bucket=True`` pads the shapes so that a new scan
    reuses the compiled fits from the persistent cache (:mod:`aortaiga.fitting._bucket`).
    """
    fits = interpolate_closed(np.asarray(sections.points), degree=degree, parametrization="uniform",
                              options=FitOptions(bucket=True))
    return loft(fits, degree_v=degree, align="none", options=LoftOptions(bucket=True))


class _Refinement(NamedTuple):
    """The surface fitted to the image (or the lofted one, where the fit was left out) and the
    report's ``refine_to_image`` section."""

    surface: NURBS
    report: dict


def _refine_to_image(surface, volume, options: RefineOptions) -> _Refinement:
    """The lofted ``surface`` fitted to the lumen edge of ``volume`` (the series as acquired:
    its own voxels, whose box the edge model assumes). Where the fit cannot be made the lofted
    surface stands and the report says why."""
    try:
        image = lumen_image(volume, sample_surface(surface, n_u=48, per_element_v=2).points)
        result = refine_to_image(surface, image, options)
    except (FittingError, InputError) as exc:
        warnings.warn(f"refine-to-image left out: {exc}", UserWarning, stacklevel=4)
        return _Refinement(surface, {"applied": False, "reason": str(exc)})
    return _Refinement(result.surface, {"applied": True, **result.report.as_dict()})


# --- quality -------------------------------------------------------------------------------
def _quality(axial, track: TrackingResult, centerline: CenterlineStage, sections: SectionsStage, surface: NURBS,
             mesh: LumenMesh, figure_job: FigureJob | None) -> Quality:
    """The report's quality section (:func:`aortaiga.metrics.reconstruction_quality`); the
    figures need nothing it computes, so their job is handed to the figure process first."""
    samples = sample_surface(surface)
    secs = sections.sections
    if figure_job is not None:
        figure_job.submit(figure_data(axial, track, secs, samples))
    frames = np.asarray(secs.frames)
    curves = plane_sections(surface, secs.centres, frames[:, :, 2],
                            max_distance=np.asarray(secs.d_max_mm) + 2.0 * float(axial.spacing.max()))
    cl = centerline.centerline
    try:
        sagittal = sagittal_check(cl, track.mask_axial, axial.affine).summary()
    except GeometryError as exc:
        sagittal = {"error": str(exc)}
    report = reconstruction_quality(samples, curves, cl, secs, mesh, axial, track.mask_axial, sagittal)
    return Quality(samples, curves, report)


def _truth(truth, stages: _Stages) -> dict:
    """The report's ``truth`` section: the final surface against the phantom's truth, and the
    lofted one's distances where the surface was fitted to the image."""
    q = stages.quality
    out = truth_metrics(truth, q.samples, q.curves, stages.centerline.centerline, stages.sections.sections)
    refinement = stages.surface.refinement
    if refinement is not None and refinement["applied"]:
        out["lofted"] = lofted_truth(truth, sample_surface(stages.surface.lofted).points)
    return out


# --- volumes -------------------------------------------------------------------------------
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


def _solids(surface) -> _Solids:
    """Build the O-grid lumen and the wall from the final surface and check both (Jacobian at
    every Gauss point, volume against the enclosed volume). A solid that folds anywhere
    (det J <= 0) or a wall whose offset would fold is not kept: the report says where."""
    lumen = solid_lumen(surface)
    jac = jacobian_report(lumen)
    caps = {k: [face_surface(lumen.patches[i], side) for i, side in lumen.boundaries[k]]
            for k in ("inlet", "outlet")}
    enclosed = enclosed_volume(surface, caps["inlet"], caps["outlet"])
    report = {"lumen": {"written": jac.negative == 0, "file": "lumen_volume.json",
                        "patches": len(lumen.patches), "elements": patch_elements(lumen.patches),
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
                      "elements": patch_elements([built.volume]), "jacobian": wjac.to_dict(), "volume_mm3": wjac.volume}
    if wjac.negative:
        report["wall"]["error"] = _folded("wall", wjac)
        return _Solids(lumen, None, report)
    return _Solids(lumen, built.volume, report)


# --- report and write ----------------------------------------------------------------------
def _report(stages: _Stages, options: ReconstructOptions) -> Report:
    """The report of a run, but its timings (and truth and figures, added where made)."""
    track, solids = stages.tracking.result, stages.solids
    return Report(
        input=_input_report(stages.loaded, options.keep_descriptions),
        parameters=_parameters_report(stages, options),
        sizes=_sizes_report(stages),
        tracking=_tracking_report(track),
        partial=bool(stages.tracking.early_stops),
        quality=stages.quality.report,
        refine_to_image=stages.surface.refinement,
        volumes=None if solids is None else solids.report,
        software=_software_versions() | {"aortaiga": __version__},
        warnings=[str(w) for w in stages.sections.sections.warnings] + ([] if solids is None else solids.warnings()),
    )


def _input_report(loaded: Loaded, keep_descriptions: bool) -> dict:
    volume, axial = loaded.volume, loaded.axial
    return {
        "modality": volume.modality,
        **_descriptions(volume, keep_descriptions),
        "shape": list(volume.shape),
        "axial_shape": list(axial.shape),
        "spacing_mm": [float(v) for v in axial.spacing],
        "orientation_check": loaded.orientation.to_dict(),
        "orientation_warning": loaded.orientation_warning,
    }


def _descriptions(volume, keep: bool) -> dict:
    """The report's free-text header fields: only when asked for (``--keep-descriptions``)."""
    if not keep:
        return {}
    return {"manufacturer": volume.manufacturer, "series_description": volume.series_description}


def _parameters_report(stages: _Stages, options: ReconstructOptions) -> dict:
    seed, sections = stages.tracking.seed, stages.sections
    return {
        "seed_lps": [float(v) for v in seed.point_lps],
        "seed_source": seed.how,
        "first_slice": options.first_slice,
        "last_slice": options.last_slice,
        "n_sections": int(sections.n_sections),
        "points_per_section": int(options.points_per_section),
        "degree": int(options.degree),
        "convex_hull": bool(options.convex_hull),
        "start_angle_deg": float(options.start_angle_deg),
        "end_station_margin_mm": [float(v) for v in sections.end_margin_mm],
        "sections_left_out_s_mm": sections.left_out_s_mm,
        "lumen_level": float(stages.tracking.result.lumen_level),
    }


def _sizes_report(stages: _Stages) -> dict:
    surface, mesh = stages.surface, stages.mesh
    return {
        "control_net": list(surface.surface.shape),
        "unique_functions": int(surface.extraction.control_points.shape[0]),
        "elements": int(surface.extraction.ien.shape[0]),
        "sections_kept": int(len(stages.sections.sections)),
        "tracked_planes": int(len(stages.tracking.result.records)),
        "mesh_vertices": int(len(mesh.vertices)),
        "mesh_faces": int(len(mesh.faces)),
        "centerline_length_mm": float(stages.centerline.centerline.length_mm),
    }


def _tracking_report(track: TrackingResult) -> dict:
    return {
        "arch_slice": None if track.arch_slice is None else int(track.arch_slice),
        "stop_reasons": [str(r) for r in track.stop_reasons],
        "stops": [{"end": st.end, "reason": st.reason, "s_mm": st.s_mm,
                   "point_lps": [float(v) for v in st.point_lps], "at_field_edge": st.at_field_edge,
                   "natural": st.natural, "description": st.describe()} for st in track.stops],
        "branch_ostia": [o.as_dict() for o in track.branch_ostia],
        # where the path ran in a dissection's brighter (true) lumen (s along the path, mm)
        "dissection": ({"followed": "true lumen", "ranges_mm": [[float(a), float(b)] for a, b in track.dissection]}
                       if track.dissection else None),
    }


def _software_versions() -> dict:
    out = {}
    for name in ["aortaiga", "jax", "jaxlib", "optimistix", "lineax", "equinox", "numpy", "scipy",
                 "pydicom", "scikit-image", "meshio", "nibabel"]:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    out["python"] = platform.python_version()
    return out


_SURFACE_DESCRIPTION = ("aortic lumen wall; u around the vessel (periodic), v from the ascending end to the "
                        "descending end")


def _write(outputs: StagedOutputs, stages: _Stages, report: Report, figure_job: FigureJob | None,
           clock: _StageClock) -> dict[str, Path]:
    """Write every file into the staging folder and publish them together; the report is the
    last, with the timings of every stage: ``{name: path}`` of the published files."""
    out_dir = outputs.out_dir
    with outputs as out:
        with clock("write"):
            _write_geometry(out, stages)
            figs = None
            if figure_job is not None:
                figs = figure_job.publish(out)
                report.figures = {k: Path(v).name for k, v in figs.items()}
                clock.timings["figures_concurrent"] = figure_job.seconds
                report.figures_process_peak_rss_mb = figure_job.peak_rss_mb
        report.timings_s = clock.rounded()
        content = report.as_dict()
        atomic_write_text(out.path("report.json"), json.dumps(_finite(content), indent=1, allow_nan=False))
        if figs is not None:
            write_html_report(out.path("report.html"), content, figs)
        names = list(out.names)
    return {name: out_dir / name for name in names}


def _write_geometry(out, stages: _Stages) -> None:
    """The surface, its extraction, the centerline and sections tables, the lumen mesh, the
    solids and the segmentation."""
    surface, sections = stages.surface, stages.sections.sections
    write_nurbs(out.path("surface.json"), surface.surface, units="mm", frame="LPS",
                meta={"description": _SURFACE_DESCRIPTION})
    write_bezier(out.path("bezier.json"), surface.extraction, units="mm", frame="LPS")
    _write_centerline_csv(out.path("centerline.csv"), stages.centerline.centerline)
    rows = sections.rows()
    cols = ["s_mm", "x_mm", "y_mm", "z_mm", "d_min_mm", "d_max_mm", "area_mm2", "segment", "flags"]
    _write_csv(out.path("sections.csv"), cols,
               ([f"{r[c]:.4f}" if isinstance(r[c], float) else r[c] for c in cols] for r in rows))
    write_mesh(out.path("lumen.stl"), stages.mesh.vertices, stages.mesh.faces)
    if stages.solids is not None:
        stages.solids.write(out)
    volume = stages.loaded.volume
    write_nifti(volume.with_array(stages.tracking.result.mask.astype(np.uint8)), out.path("segmentation.nii.gz"))


def _write_centerline_csv(path, centerline: Centerline) -> None:
    """The centerline every mm (at least 50 rows): arclength, point (mm) and unit tangent."""
    s_tab = np.linspace(0.0, centerline.length_mm, max(50, int(np.ceil(centerline.length_mm)) + 1))
    pts = centerline.points(s_tab)
    tan = centerline.tangents(s_tab)
    _write_csv(path, ["s_mm", "x_mm", "y_mm", "z_mm", "tx", "ty", "tz"],
               ([f"{s:.4f}", *(f"{v:.4f}" for v in p), *(f"{v:.6f}" for v in t)] for s, p, t in zip(s_tab, pts, tan)))


def _finite(obj):
    """JSON has no NaN/inf: write them as null."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


def _write_csv(path, header: list[str], rows) -> None:
    with atomic_write(path, "w") as handle:
        writer = csv.writer(handle, lineterminator="\n")
        writer.writerow(header)
        for row in rows:
            writer.writerow(row)


# --- the output folder ---------------------------------------------------------------------
def _open_output(out_dir, source, allow_dicom_output: bool):
    """Claim the output folder before any work: refuse the input folder ``source`` and folders
    holding DICOM files (unless ``allow_dicom_output``), then create the run's staging folder in it,
    which proves it writable and removes what killed runs left there.

    Returns:
        The opened :class:`aortaiga._atomic.StagedOutputs`.

    Raises:
        OutputFolderError: see :func:`reconstruct`.
    """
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
    """Remove the report figures' ``aortaiga-figures-*`` folders of the system temp folder
    older than an hour: older aortaiga versions drew the figures there, and a killed run left
    them behind with the image data of its job (they have no owner file to tell a live run)."""
    remove_abandoned(tempfile.gettempdir(), ("aortaiga-figures-",))


def _dicom_output_problem(out, source, max_files: int = 256) -> str:
    """Why writing into ``out`` would mix the run's files with DICOM files, or ``""``: ``out``
    is (or lies inside) the input folder ``source`` (``None``: no input folder), or one of its
    first ``max_files`` files is DICOM."""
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


# === surface samples =======================================================================
@dataclasses.dataclass(frozen=True)
class SurfaceSamples:
    """One grid of surface samples shared by every quality figure (one evaluation, one
    compiled shape): points ``S``, first derivatives ``Su``, ``Sv``, all ``(n_u, n_v, 3)``."""

    u: np.ndarray
    v: np.ndarray
    S: np.ndarray
    Su: np.ndarray
    Sv: np.ndarray

    @property
    def points(self):
        return self.S.reshape(-1, 3)


def sample_surface(surface, n_u: int = 96, per_element_v: int = 8) -> SurfaceSamples:
    """The surface and its first derivatives on ``n_u`` equally spaced u (periodic) by
    ``per_element_v`` samples per element in v (at least 16).

    Evaluated on the host: the grid size depends on the run, and a JAX evaluation would
    compile for each new shape on every cold start.
    """
    (u0, u1), (v0, v1) = surface.domain
    n_el = max(1, len(np.unique(np.asarray(surface.knots[1]))) - 1)
    uu = np.linspace(u0, u1, n_u, endpoint=False)
    vv = np.linspace(v0, v1, max(16, n_el * per_element_v))
    U, V = np.meshgrid(uu, vv, indexing="ij")
    d = np.asarray(derivatives_host(surface, U, V, order=1))  # (n_u, n_v, 2, 2, 3)
    return SurfaceSamples(uu, vv, d[..., 0, 0, :], d[..., 1, 0, :], d[..., 0, 1, :])


def plane_sections(surface, centres, normals, n_u: int = 180, iterations: int = 8, max_distance=None) -> PlaneCurves:
    """Curves where the lofted surface meets the section planes.

    For every plane ``i`` (centre ``centres[i]``, unit normal ``normals[i]``, LPS mm) and each
    of ``n_u`` equally spaced u, solves ``(S(u, v) - c_i) . n_i = 0`` for ``v`` by Newton's
    method started from the closest v of a coarse table. Returns :class:`PlaneCurves`: points
    ``(S, n_u, 3)`` and a boolean ``valid`` ``(S, n_u)`` that is False where Newton left the domain, did not converge, or (with
    ``max_distance``, shape ``(S,)`` mm) landed farther than that from the plane's centre, i.e. on
    another limb of the vessel that the same plane also cuts.
    """
    (u0, u1), (v0, v1) = surface.domain
    uu = np.linspace(u0, u1, n_u, endpoint=False)
    vt = np.linspace(v0, v1, 241)
    U, V = np.meshgrid(uu, vt, indexing="ij")
    table = evaluate_host(surface, U, V)  # (n_u, 241, 3)
    c = np.asarray(centres, dtype=np.float64)
    n = np.asarray(normals, dtype=np.float64)
    # Signed plane distance of every table point, per plane, and squared distance to the
    # plane's centre, (S, n_u, 241) each, as two matrix products: the broadcast difference
    # table - centre would be a (S, n_u, 241, 3) temporary, the bulk of the quality stage.
    flat = table.reshape(-1, 3)
    shape = (len(c), *table.shape[:2])
    f = (n @ flat.T).reshape(shape) - np.einsum("sk,sk->s", c, n)[:, None, None]
    dist2 = ((flat * flat).sum(axis=1)[None, :] - 2.0 * (c @ flat.T)
             + (c * c).sum(axis=1)[:, None]).reshape(shape)
    # pick, per (plane, u), the sign change closest to the plane centre
    # A plane through a boundary ring of the surface (the end sections, which the loft
    # interpolates) has f == 0 there up to round-off: that counts as a crossing whatever the
    # sign of the round-off, so |f| below 1e-9 of the coordinates' size is zero.
    f = np.where(np.abs(f) <= 1e-9 * max(1.0, float(np.max(np.abs(flat)))), 0.0, f)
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
    return PlaneCurves(pts, good)


# === demo ==================================================================================
def demo(out_dir="demo-out", *, progress: Progress | None = None, modality: str = "MR",
         orientation: str = "axial", seed: int = 0, volumes: bool = False) -> ReconstructionResult:
    """Write the synthetic thoracic phantom as a DICOM series into ``OUT/phantom-dicom`` and
    reconstruct it into ``OUT`` with no seed given; the report gains a ``truth`` section with
    the errors against the phantom's analytic lumen.

    The series is written into a hidden folder first and renamed to ``phantom-dicom`` only when
    the reconstruction succeeded, so a failed demo leaves nothing behind either. ``volumes``: as
    for :func:`reconstruct` (the solid lumen and wall too).
    """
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
