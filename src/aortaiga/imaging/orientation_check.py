"""Is the header's orientation plausible? The image's own evidence of its superior-inferior axis.

A volume's header (DICOM ImageOrientationPatient, MetaImage TransformMatrix, NIfTI sform/qform,
NRRD space directions) says which way each voxel axis runs in the patient; every later stage
(the axial stack, the automatic seed on its low slices, the slice-by-slice tracking, the segment
names, the coordinates of the results) takes it at its word. A header can be wrong: e.g. a
coronal acquisition exported with a direction matrix of axial slices, so that the long body
axis is labelled anterior-posterior. Nothing then fails where the error is; the seed search
"cannot find the descending aorta", or a given seed yields a surface in a frame that is not
the patient's.

:func:`check_orientation` looks at the image, not at one file's quirks. A chest or abdomen scan
shows three physical facts whatever the scanner, modality or contrast:

* **The aorta (and the spine, the great veins) run along the superior-inferior axis.** A
  Hessian at 5 mm (the scale of an aorta, 16-40 mm across) on a coarse (~3-4 mm) copy of the
  volume; at bright voxels (above the Otsu threshold) whose two largest curvatures are both
  negative (bright across, i.e. a bright tube) the direction of least curvature is the tube's
  axis. Weighted by the tube strength, the squared components of these directions say how much
  of the bright tubes' length runs along LPS x, y and z. The same measurement on structureless
  noise on the same grid gives the grid's own bias (across a slab thinner than the Hessian's
  reach the smoothing leaves little curvature, so a thin slab's normal looks tube-like by
  itself); the shares are the ratios to it, normalised to sum to 1 (``tube_share``; the raw
  ones and the noise's are kept in the evidence too).
* **The body is long along the superior-inferior axis.** The extent (1st-99th percentile) of
  the foreground (above the Otsu threshold: the body in CT and most MR, the contrast-filled
  vessels in a background-suppressed MRA) along each axis (``extent_mm``), and the field of
  view (``fov_mm``).
* **A torso is cut by the field of view above and below, not in front or behind.** The share
  of the two end faces of each axis that the foreground covers, the smaller of the two
  (``face_cover``): high along superior-inferior (the body goes on above and below the scan),
  near 0 along anterior-posterior (air in front of the chest; a tight field of view inside the
  body gives no information and is recognised as such).

The axis the image shows as superior-inferior is the one with the largest vote ``0.5
tube_share + 0.25 extent share + 0.25 face-cover share`` (a cue without information gives each
axis 1/3); ``confidence`` is that vote (1/3: no information, 1: every cue on one axis).

**Flagged** (``consistent`` False; ``reconstruct`` warns): the bright tubes run mostly along
another axis than z (share at least 0.45, at least 1.5 times z's) and the body does not back
the header's z. The body backs z where the foreground is at least 1.25 times longer along z
than along the tubes' axis, or covers at least 0.3 of both z faces and at least twice as much
as of the tubes' axis' faces (a thin slab whose visible tubes run across it: the pulmonary
arteries in a coronal slab, the arch in an axial one). **Strong** (``strong`` True:
:func:`aortaiga.pipeline.reconstruct` refuses, unless told to trust the header): flagged, the
tubes' share at least 0.5 and twice z's, and one independent cue agrees: the foreground or
the field of view at least 1.5 times longer along the tubes' axis than along z, or the
foreground covering at least 0.3 of both end faces of that axis and at most half as much of
z's.

Why these generalise: every threshold compares the three axes of the same image with each
other (shares and ratios), never absolute intensities or sizes, so they hold for CT
(Hounsfield units, bone bright) and MR (arbitrary units, background suppressed or not), any
spacing, field of view and acquisition plane; and the tube cue, which decides, is measured
against the grid's own bias. A correct header passes with a margin (the project's phantoms,
MR and CT, in axial, coronal, sagittal and oblique planes: z's tube share 0.42-0.79, 1.4-6.8
times any other axis'; 40 mm sagittal and coronal slabs; the label-driven phantoms; a real
40 mm axial CT slab: 0.72), a coronal series labelled axial fails with a margin (the real
abdominal MRA of ``vmtk-aorta-mra``: 0.92 of the tubes along the header's y, 0.03 along z;
the phantoms relabelled: 0.54-0.80 along the wrong axis, 0.09-0.23 along z). Structureless
noise, thin slabs included, gives shares within ~0.1 of 1/3.

A volume too small to judge (a field of view under 80 mm, about three aortic diameters, along
two of its axes; fewer than 4 coarse voxels along an axis; a constant image) gives
``consistent`` True with confidence 0. The check tells the body's long axis, not its
direction: a series upside down (z inferior) passes.

Only the image array and its affine are read: no header free text, no identifiers.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np

from .volume import Volume

__all__ = ["OrientationFinding", "check_orientation", "header_claim", "axis_names", "header_field",
           "source_name", "refusal_message", "warning_message", "seed_hint", "describe_orientation"]

_LPS = "xyz"
_LPS_NAMES = {0: "x (left-right)", 1: "y (anterior-posterior)", 2: "z (superior-inferior)"}
_ROLE = {"i": " (the column index)", "j": " (the row index)", "k": " (the slice index)"}
_PLANE = {0: "sagittal", 1: "coronal", 2: "axial"}
#: where each format keeps its orientation (named in the message's advice)
_HEADER_FIELD = {
    "dicom": "ImageOrientationPatient / ImagePositionPatient",
    "metaimage": "TransformMatrix",
    "nifti": "sform/qform",
    "nrrd": "space directions",
}

#: decision thresholds (see the module docstring)
FLAG_SHARE = 0.45
FLAG_RATIO = 1.5
STRONG_SHARE = 0.5
STRONG_RATIO = 2.0
EXTENT_RATIO = 1.5
EXTENT_BACKS = 1.25
COVER_MIN = 0.3
COVER_RATIO = 2.0
SIGMA_MM = 5.0
COARSE_MM = 3.0
MIN_FOV_MM = 80.0
COARSE_VOXELS = 400_000
MAX_SAMPLES = 60_000
NULL_SAMPLES = 20_000


@dataclasses.dataclass(frozen=True)
class OrientationFinding:
    """What :func:`check_orientation` concluded.

    Attributes:
        si_axis: the LPS axis (``"x"``, ``"y"``, ``"z"``) the image shows as superior-inferior
            (``"z"`` when there is too little image to judge).
        si_volume_axis: the volume's array axis (axis order) that runs closest to it.
        confidence: the winning vote, 1/3 (no information) .. 1 (every cue on ``si_axis``); 0
            when the image could not be judged.
        consistent: False when the header's z is clearly not the body's long axis (flagged).
        strong: the evidence against the header is strong (``reconstruct`` refuses by default).
        header: what the header claims, e.g. ``"axial slices (k along +z)"``.
        explanation: one line: the finding and the evidence behind it.
        evidence: the measured numbers (``tube_share``, ``extent_mm``, ``fov_mm``,
            ``face_cover`` as ``[x, y, z]``; ``votes``; ``seconds``).
    """

    si_axis: str
    si_volume_axis: int
    confidence: float
    consistent: bool
    strong: bool
    header: str
    explanation: str
    evidence: dict

    def to_dict(self) -> dict:
        """JSON-ready (``report.json``'s ``input.orientation_check``)."""
        return {
            "si_axis": self.si_axis,
            "si_volume_axis": int(self.si_volume_axis),
            "confidence": round(float(self.confidence), 3),
            "consistent": bool(self.consistent),
            "strong": bool(self.strong),
            "header": self.header,
            "explanation": self.explanation,
            "evidence": self.evidence,
        }


def axis_names(volume: Volume) -> tuple[str, str, str]:
    """The file's own letters of the array axes: DICOM/MetaImage/NRRD arrays are ``(k, j, i)``
    (slice, row, column), NIfTI arrays ``(i, j, k)``."""
    return ("i", "j", "k") if volume.meta.get("source_format") == "nifti" else ("k", "j", "i")


def _slice_axis(volume: Volume) -> int:
    return axis_names(volume).index("k")


def _signed(direction: np.ndarray) -> tuple[int, str]:
    """The LPS axis closest to a unit direction and its sign as text (``"+z"``)."""
    lps = int(np.argmax(np.abs(direction)))
    return lps, ("+" if direction[lps] >= 0 else "-") + _LPS[lps]


def header_claim(volume: Volume) -> str:
    """What the header says about the slices, e.g. ``"axial slices (k along +z)"``."""
    d = volume.directions[:, _slice_axis(volume)]
    lps, text = _signed(d)
    plane = _PLANE[lps] if abs(d[lps]) >= 1.0 - 1e-4 else "oblique"
    closest = "closest to " if plane == "oblique" else ""
    return f"{plane} slices (k along {closest}{text})"


def _block_mean(array: np.ndarray, factors) -> np.ndarray:
    """Mean over blocks of ``factors`` voxels, as float32, one axis at a time (the axis with
    the largest memory stride first, so that every step reads whole runs of memory; the largest
    temporary is the array reduced along that axis, never a full-size copy)."""
    out = np.asarray(array)
    f = [int(v) for v in factors]
    todo = [a for a in range(3) if f[a] > 1]
    while todo:
        axis = max(todo, key=lambda a: abs(out.strides[a]))
        todo.remove(axis)
        n = out.shape[axis] // f[axis]
        acc = None
        for r in range(f[axis]):
            index = [slice(None)] * 3
            index[axis] = slice(r, n * f[axis], f[axis])
            part = out[tuple(index)]
            acc = part.astype(np.float32) if acc is None else np.add(acc, part, out=acc, casting="unsafe")
        out = acc / np.float32(f[axis])
    return np.ascontiguousarray(out, dtype=np.float32)


def _coarse(volume: Volume) -> tuple[np.ndarray, np.ndarray]:
    """A coarse copy of ``volume`` as an LPS-aligned stack (array axes z, y, x) and its spacing:
    block means on the volume's own axes to voxels of about :data:`COARSE_MM` (larger where
    the field of view is large: at most about :data:`COARSE_VOXELS` voxels), then
    :func:`~aortaiga.imaging.reformat.to_axial` of that small volume (a permutation, or for an
    oblique volume a resampling of the small copy, not of the full one)."""
    from .reformat import to_axial

    sp = np.asarray(volume.spacing, dtype=np.float64)
    shape = np.asarray(volume.shape)
    h = max(COARSE_MM, float(np.prod(shape * sp) / COARSE_VOXELS) ** (1.0 / 3.0))
    f = np.maximum(1, np.round(h / sp)).astype(int)
    f = np.minimum(f, np.maximum(1, shape // 4))
    small = _block_mean(np.asarray(volume.array), f)
    # block b's mean sits at the old index f b + (f - 1) / 2
    step = np.eye(4)
    step[:3, :3] = np.diag(f.astype(np.float64))
    step[:3, 3] = (f - 1) / 2.0
    axial = to_axial(Volume(small, volume.affine @ step))
    return np.asarray(axial.array, dtype=np.float32), np.asarray(axial.spacing, dtype=np.float64)


def _tube_share(g: np.ndarray, sp: np.ndarray, bright: np.ndarray, max_samples: int = MAX_SAMPLES):
    """Share of the bright tubes' direction along the array axes of ``g`` (z, y, x), ``(3,)``,
    and the fraction of the sampled bright voxels (at most ``max_samples``, drawn at random
    with a fixed seed) that are tube-like."""
    grads = np.gradient(g, *sp)
    idx = np.flatnonzero(bright.ravel())
    if idx.size > max_samples:
        idx = np.random.default_rng(0).choice(idx, max_samples, replace=False)
    if idx.size == 0:
        return np.full(3, 1.0 / 3.0), 0.0
    H = np.empty((idx.size, 3, 3))
    for a in range(3):
        for b in range(a, 3):
            hab = np.gradient(grads[a], sp[b], axis=b).ravel()[idx]
            H[:, a, b] = hab
            H[:, b, a] = hab
    del grads
    lam, vec = np.linalg.eigh(H)
    order = np.argsort(np.abs(lam), axis=1)
    lam = np.take_along_axis(lam, order, 1)
    v = np.take_along_axis(vec, order[:, None, :], 2)[:, :, 0]  # least curvature: along the tube
    l1, l2, l3 = np.abs(lam[:, 0]), lam[:, 1], lam[:, 2]
    tube = (l2 < 0) & (l3 < 0)
    w = np.where(tube, np.sqrt(np.abs(l2 * l3)) * np.clip(1.0 - l1 / np.maximum(np.abs(l2), 1e-30), 0.0, 1.0), 0.0)
    total = float(w.sum())
    if not total > 0:
        return np.full(3, 1.0 / 3.0), 0.0
    share = np.einsum("n,nk->k", w, v * v) / total
    return share / share.sum(), float(np.mean(w > 0))


def _unjudged(volume: Volume, why: str, seconds: float) -> OrientationFinding:
    si_vol = int(np.argmax(np.abs(volume.directions[2])))
    return OrientationFinding("z", si_vol, 0.0, True, False, header_claim(volume),
                              f"orientation not checked: {why}", {"seconds": round(seconds, 3)})


class _Cues(NamedTuple):
    """The image's orientation cues, each ``(3,)`` in LPS order (x, y, z): ``share`` the bright
    tubes' direction share relative to noise (``raw`` and ``null`` before that), ``ext`` the
    foreground's extent (mm), ``fov`` the coarse grid's field of view (mm), ``cover`` the
    foreground's cover of the two faces across each axis; ``tube_fraction`` the tube-like
    share of bright voxels, ``spacing`` the coarse grid's (LPS order)."""

    share: np.ndarray
    raw: np.ndarray
    null: np.ndarray
    tube_fraction: float
    ext: np.ndarray
    fov: np.ndarray
    cover: np.ndarray
    spacing: np.ndarray


def _smoothed_coarse(volume: Volume):
    """``(g, sp)`` the smoothed coarse LPS stack and its spacing, or a reason (str) why the
    image cannot be judged."""
    from scipy import ndimage

    fov = np.asarray(volume.shape) * volume.spacing
    if np.count_nonzero(fov >= MIN_FOV_MM) < 2:
        sizes = " x ".join(f"{v:.0f}" for v in fov)
        return (f"the field of view ({sizes} mm) is too small to show the body's long axis "
                f"(at least {MIN_FOV_MM:.0f} mm along two axes)")
    a, sp = _coarse(volume)
    if min(a.shape) < 4:
        sizes = " x ".join(map(str, volume.shape))
        return f"too few voxels ({sizes})"
    g = ndimage.gaussian_filter(a, SIGMA_MM / sp, mode="nearest")
    lo, hi = float(g.min()), float(g.max())
    if not hi > lo:
        return "the image is constant"
    return g, sp


def _cues(g: np.ndarray, sp: np.ndarray) -> _Cues:
    """The cues of the smoothed coarse stack ``g`` (array axes z, y, x; spacing ``sp``)."""
    from scipy import ndimage
    from skimage.filters import threshold_otsu

    fg = g > float(threshold_otsu(g.ravel()))
    raw_zyx, tube_fraction = _tube_share(g, sp, fg)
    # What the same measurement gives on structureless noise on the same grid: a thin axis
    # looks tube-like by itself (the smoothing leaves little curvature across a slab), so the
    # shares are taken relative to this null (a likelihood ratio, normalised to sum to 1).
    noise = ndimage.gaussian_filter(np.random.default_rng(0).standard_normal(g.shape).astype(np.float32),
                                    SIGMA_MM / sp, mode="nearest")
    null_zyx, _ = _tube_share(noise, sp, noise > float(threshold_otsu(noise.ravel())), NULL_SAMPLES)
    share_zyx = raw_zyx / np.maximum(null_zyx, 1e-3)
    share_zyx /= share_zyx.sum()
    fov_zyx = np.asarray(g.shape) * sp
    ext_zyx, cover_zyx = np.zeros(3), np.zeros(3)
    coords = np.nonzero(fg)
    for k in range(3):
        others = tuple(b for b in range(3) if b != k)
        if coords[k].size:
            p_lo, p_hi = np.percentile(coords[k], [1, 99])
            ext_zyx[k] = (p_hi - p_lo + 1.0) * sp[k]
        profile = fg.mean(axis=others)
        cover_zyx[k] = min(float(profile[:2].mean()), float(profile[-2:].mean()))
    return _Cues(share_zyx[::-1], raw_zyx[::-1], null_zyx[::-1], tube_fraction, ext_zyx[::-1], fov_zyx[::-1],
                 cover_zyx[::-1], sp[::-1])


class _Verdict(NamedTuple):
    """``si`` the image's superior-inferior LPS axis, ``top`` the bright tubes' axis, ``votes``
    ``(3,)``, whether the header is ``flagged`` (and ``strong``ly), whether the body backs z."""

    si: int
    top: int
    votes: np.ndarray
    flagged: bool
    strong: bool
    body_backs_z: bool


def _verdict(c: _Cues) -> _Verdict:
    """Weigh the cues: the votes, and whether the header's z is doubtful (see module docstring)."""
    share, ext, fov, cover = c.share, c.ext, c.fov, c.cover
    ext_vote = ext / ext.sum() if ext.sum() > 0 else np.full(3, 1.0 / 3.0)
    cover_vote = cover / cover.sum() if cover.sum() > 0.05 else np.full(3, 1.0 / 3.0)
    votes = 0.5 * share + 0.25 * ext_vote + 0.25 * cover_vote
    si = int(np.argmax(votes))
    top = int(np.argmax(share))  # the bright tubes' axis
    z_share = max(float(share[2]), 1e-6)
    tubes_disagree = top != 2 and share[top] >= FLAG_SHARE and share[top] >= FLAG_RATIO * z_share
    # The body backs the header's z where the foreground is clearly longer along z than along
    # the tubes' axis, or where it is cut by both z faces and not at the ends of the tubes' axis
    # (a thin slab whose visible tubes run across it: the pulmonary arteries in a coronal slab,
    # the arch in an axial one): then the tubes alone do not make the header doubtful.
    body_backs_z = bool(ext[2] >= EXTENT_BACKS * ext[top]
                        or (cover[2] >= COVER_MIN and cover[2] >= COVER_RATIO * cover[top]))
    flagged = bool(tubes_disagree and not body_backs_z)
    corroborated = (
        ext[top] >= EXTENT_RATIO * ext[2]
        or fov[top] >= EXTENT_RATIO * fov[2]
        or (cover[top] >= COVER_MIN and cover[top] >= COVER_RATIO * cover[2])
    )
    strong = bool(flagged and share[top] >= STRONG_SHARE and share[top] >= STRONG_RATIO * z_share
                  and corroborated)
    if flagged:
        si = top
    return _Verdict(si, top, votes, flagged, strong, body_backs_z)


def _evidence(c: _Cues, v: _Verdict, seconds: float) -> dict:
    """:attr:`OrientationFinding.evidence`: the cues and votes, rounded, JSON-ready."""
    return {
        "tube_share": [round(float(x), 3) for x in c.share],
        "tube_share_raw": [round(float(x), 3) for x in c.raw],
        "tube_share_noise": [round(float(x), 3) for x in c.null],
        "tube_like_fraction": round(c.tube_fraction, 3),
        "extent_mm": [round(float(x), 1) for x in c.ext],
        "fov_mm": [round(float(x), 1) for x in c.fov],
        "face_cover": [round(float(x), 3) for x in c.cover],
        "votes": [round(float(x), 3) for x in v.votes],
        "body_backs_z": v.body_backs_z,
        "coarse_spacing_mm": [round(float(x), 2) for x in c.spacing],
        "seconds": round(seconds, 3),
    }


def _pct(v) -> str:
    return f"{100.0 * float(v):.0f} %"


def _explanation(volume: Volume, c: _Cues, v: _Verdict, si_vol: int) -> str:
    """One line: the finding and the evidence behind it."""
    share, ext, fov, votes, si = c.share, c.ext, c.fov, v.votes, v.si
    names = axis_names(volume)
    claim = header_claim(volume)
    if v.flagged:
        header_lps, _ = _signed(volume.directions[:, si_vol])
        slice_axis = _slice_axis(volume)
        if si_vol == slice_axis:
            looks = "these look like axial slices"
        elif claim.startswith("axial"):
            looks = "these look like coronal or sagittal slices"
        else:
            looks = "the header's axes are mislabelled"
        role = "" if names[0] == "i" else _ROLE[names[si_vol]]  # NIfTI's i, j, k are not rows
        return (
            f"the header claims {claim}, but the body's long axis and the aorta run along "
            f"{names[si_vol]}{role}, which the header calls {_LPS_NAMES[header_lps]}: "
            f"{looks} (bright tubes {_pct(share[si])} along {names[si_vol]}, {_pct(share[2])} along z; "
            f"foreground {ext[si]:.0f} mm along {names[si_vol]} vs {ext[2]:.0f} mm along z; "
            f"field of view {fov[si]:.0f} vs {fov[2]:.0f} mm)"
        )
    if si == 2:
        return (
            f"the header claims {claim}; the image agrees that z is the body's long axis "
            f"(confidence {votes[si]:.2f}: bright tubes {_pct(share[2])} along z; foreground "
            f"{ext[2]:.0f} mm along z, field of view {fov[2]:.0f} mm)"
        )
    return (
        f"the header claims {claim}; the image's evidence is mixed (votes x/y/z "
        f"{votes[0]:.2f}/{votes[1]:.2f}/{votes[2]:.2f}; bright tubes {_pct(share[2])} along z), not "
        "enough to doubt the header"
    )


def check_orientation(volume: Volume) -> OrientationFinding:
    """Judge the header's orientation of ``volume`` by the image (see the module docstring).

    Args:
        volume: the volume as read (its array axes name the file's axes in the explanation).

    Returns:
        :class:`OrientationFinding`. The work is bounded whatever the volume's size: the
        coarse grid has at most about :data:`COARSE_VOXELS` voxels.
    """
    import time

    t0 = time.perf_counter()
    coarse = _smoothed_coarse(volume)
    if isinstance(coarse, str):
        return _unjudged(volume, coarse, time.perf_counter() - t0)
    c = _cues(*coarse)
    v = _verdict(c)
    evidence = _evidence(c, v, time.perf_counter() - t0)
    # the volume's own axis that runs closest to the image's superior-inferior axis
    si_vol = int(np.argmax(np.abs(volume.directions[v.si])))
    return OrientationFinding(
        si_axis=_LPS[v.si], si_volume_axis=si_vol, confidence=float(v.votes[v.si]), consistent=not v.flagged,
        strong=v.strong, header=header_claim(volume), explanation=_explanation(volume, c, v, si_vol),
        evidence=evidence,
    )


def header_field(volume: Volume) -> str:
    """Where the volume's format keeps its orientation (for the advice of a message)."""
    return _HEADER_FIELD.get(volume.meta.get("source_format", ""), "orientation")


def source_name(volume: Volume, source) -> str:
    """How a message names the input: the file's name, or a DICOM folder's name and series;
    ``"the volume"`` without ``source``."""
    from pathlib import Path

    name = (Path(source).name or str(source)) if source is not None else "the volume"
    if volume.meta.get("source_format") == "dicom" and volume.series_uid:
        name += f" (series {volume.series_uid})"
    return name


def _prefix(volume: Volume, source) -> str:
    return "" if source is None else f"{source_name(volume, source)}: "


def refusal_message(finding: OrientationFinding, volume: Volume, source=None) -> str:
    """The one line of :class:`aortaiga.errors.OrientationError` for a strong finding."""
    return (
        f"{_prefix(volume, source)}{finding.explanation}; correct the orientation in the "
        f"file's header ({header_field(volume)}) and run again, or pass --trust-orientation "
        "(trust_orientation=True in Python) to reconstruct in the header's frame as it is"
    )


def warning_message(finding: OrientationFinding, volume: Volume, source=None, *, trusted: bool) -> str:
    """The warning of a flagged finding that does not stop the run (trusted, or not strong);
    without ``source`` (the report's copy: a folder's name may carry identifiers) the input is
    not named."""
    why = ("as asked (--trust-orientation)" if trusted and finding.strong
           else "(the evidence is not strong enough to refuse)")
    return (
        f"{_prefix(volume, source)}{finding.explanation}; reconstructing in the header's frame "
        f"{why}: coordinates, 'axial' slices and segment names follow the header, not the "
        f"patient; correct the file's header ({header_field(volume)}) if the image is right"
    )


def seed_hint(finding: OrientationFinding, volume: Volume) -> str:
    """What to add to the automatic seed's failure when the header's orientation is in doubt:
    the seed search assumes axial slices with z superior."""
    names = axis_names(volume)
    return (
        f"note that the automatic seed looks on axial slices, and this image's long axis runs along "
        f"{names[finding.si_volume_axis]}, not along the header's z: correct the file's header "
        f"({header_field(volume)}) first"
    )


def describe_orientation(volume: Volume, source=None) -> list[str]:
    """``aortaiga info``'s lines on the check (image geometry and the finding; no identifiers)."""
    finding = check_orientation(volume)
    if finding.consistent:
        verdict = "consistent"
    elif finding.strong:
        verdict = "CONTRADICTED (reconstruct refuses it unless --trust-orientation)"
    else:
        verdict = "doubtful (reconstruct warns)"
    ev = finding.evidence
    lines = [f"orientation check of {source_name(volume, source)}: {verdict}", f"  {finding.explanation}"]
    if "tube_share" in ev:
        lines.append(
            f"  looks superior-inferior: LPS {finding.si_axis} (array axis {finding.si_volume_axis}, "
            f"{axis_names(volume)[finding.si_volume_axis]}), confidence {finding.confidence:.2f}; "
            f"x/y/z: bright tubes {'/'.join(f'{v:.2f}' for v in ev['tube_share'])}, foreground "
            f"{'/'.join(f'{v:.0f}' for v in ev['extent_mm'])} mm, field of view "
            f"{'/'.join(f'{v:.0f}' for v in ev['fov_mm'])} mm, faces covered "
            f"{'/'.join(f'{v:.2f}' for v in ev['face_cover'])}"
        )
    return lines
