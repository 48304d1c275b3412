"""Find the studies of a cohort: a folder tree of DICOM series and volume files, or a manifest.

A *study* here is one image series to reconstruct. Its id is derived without patient
identifiers (never from a folder or file name, which often carry a patient's name): a hash of
its SeriesInstanceUID, of a volume file's bytes, or the id a manifest gives.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import os
import re
import warnings
from pathlib import Path

from ..errors import AortaigaError, InputError
from ..imaging.dicom import _has_preamble, list_series
from ..imaging.formats import VOLUME_SUFFIXES
from ._privacy import Scrubber, names_under

__all__ = ["Study", "discover_studies", "series_study_id", "file_study_id"]

#: what a user-given study id may look like: it names a folder under OUT
_ID_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")
#: bytes hashed at each end of a volume file for its id (a full hash would read it twice)
_HASH_SPAN = 1 << 20
_SEED_LPS = ("seed_x", "seed_y", "seed_z")
_SEED_VOXEL = ("seed_i", "seed_j", "seed_k")


@dataclasses.dataclass(frozen=True)
class Study:
    """One series of a cohort, as :func:`discover_studies` found it.

    Attributes:
        id: the study's id, also its output folder's name under OUT (no patient identifier).
        source: the folder (DICOM, searched recursively) or volume file to reconstruct.
        series: the SeriesInstanceUID to read when ``source`` holds several series, else ``None``.
        seed_lps: ``(x, y, z)`` LPS mm seed inside the descending aorta, or ``None``.
        seed_voxel: ``(i, j, k)`` = (column, row, slice) of the series as stored, or ``None``.
        problem: why the study cannot be run, found while discovering it (``""``: none); such a
            study is reported failed at stage ``"discover"`` without being run.
        size: voxels (DICOM) or bytes (volume files): the largest studies are started first.
        uid: the series' SeriesInstanceUID (DICOM), else ``None``; never written anywhere.
    """

    id: str
    source: Path
    series: str | None = None
    seed_lps: tuple[float, float, float] | None = None
    seed_voxel: tuple[int, int, int] | None = None
    problem: str = ""
    size: int = 0
    uid: str | None = None


def _digest(*parts: bytes) -> str:
    h = hashlib.sha256()
    for part in parts:
        h.update(part)
        h.update(b"\0")
    return h.hexdigest()[:16]


def series_study_id(uid: str) -> str:
    """The study id of a DICOM series: ``"s-"`` and 16 hex digits of the SHA-256 of its
    SeriesInstanceUID (a pseudonym: whoever holds the UID can recompute it, nobody can invert it)."""
    return "s-" + _digest(b"aortaiga.series", uid.encode())


def file_study_id(path) -> str:
    """The study id of a volume file: ``"v-"`` and 16 hex digits of the SHA-256 of its size and
    its first and last MiB, and of its data file's where the header is detached (``.mhd``,
    ``.nhdr``); the name is left out: it often carries the patient's."""
    path = Path(path)
    parts = [b"aortaiga.volume"]
    for file in [path, *_detached_data(path)]:
        size = file.stat().st_size
        with open(file, "rb") as f:
            head = f.read(_HASH_SPAN)
            f.seek(max(size - _HASH_SPAN, 0))
            parts += [str(size).encode(), head, f.read(_HASH_SPAN)]
    return "v-" + _digest(*parts)


def _detached_data(path: Path) -> list[Path]:
    """The data file a MetaImage ``ElementDataFile`` or NRRD ``data file`` line names, if any."""
    if not path.name.lower().endswith((".mhd", ".nhdr")):
        return []
    try:
        text = path.read_bytes()[:65536].decode("latin-1")
    except OSError:
        return []
    found = re.search(r"^(?:ElementDataFile\s*=|data ?file\s*:)\s*(\S.*?)\s*$", text, re.MULTILINE | re.IGNORECASE)
    if not found or found.group(1).upper() == "LOCAL":
        return []
    data = path.parent / found.group(1)
    return [data] if data.is_file() else []


def _place_id(kind: str, root: Path, path: Path, salt: str) -> str:
    """An id for something that has no UID or content to hash (an empty folder): a hash of its
    place under the cohort's root and the cohort's secret ``salt`` (a folder's name may be a
    patient's, and an unsalted hash of a name can be found by trying names)."""
    try:
        place = str(path.relative_to(root))
    except ValueError:
        place = str(path)
    return kind + "-" + _digest(b"aortaiga.place", salt.encode(), place.encode())


def _is_volume_file(path: Path) -> bool:
    return path.is_file() and path.name.lower().endswith(VOLUME_SUFFIXES)


def _volume_study(path: Path) -> Study:
    return Study(id=file_study_id(path), source=path, size=path.stat().st_size)


def _series_of(entry: Path, root: Path, salt: str) -> list[Study]:
    """The studies in one top-level entry of the tree: its DICOM series (by UID) and volume
    files; one failed study when it holds neither or cannot be scanned."""
    studies: list[Study] = []
    try:
        volumes = sorted(p for p in entry.rglob("*") if _is_volume_file(p))
        studies = [_volume_study(p) for p in volumes]
        with warnings.catch_warnings():  # the scan warns with file names: not for a cohort's logs
            warnings.simplefilter("ignore")
            infos = list_series(entry)
    except (AortaigaError, OSError) as exc:  # NoDicomFilesError is both
        ours = isinstance(exc, AortaigaError)
        if ours and studies:  # volume files, and no DICOM beside them
            return studies
        reason = _scrubber(root, entry)(str(exc) if ours else f"cannot read it: {exc.strerror or exc}")
        return [Study(id=_place_id("e", root, entry, salt), source=entry, problem=reason)]
    several = len(infos) > 1
    for k, info in enumerate(infos):
        uid = info.uid
        sid = series_study_id(uid) if uid else _place_id("s", root, entry, salt) + f"-{k}"
        studies.append(Study(id=sid, source=entry, series=(uid or f"[{k + 1}]") if several else None,
                             size=info.n_voxels, uid=uid or None))
    return studies


def _scrubber(root: Path, entry: Path):
    return Scrubber([root, entry], names_under(entry) | {p.name for p in entry.parents})


def _tree(root: Path, salt: str) -> list[Study]:
    entries = sorted(root.iterdir())
    studies: list[Study] = []
    for entry in entries:
        if entry.name.startswith("."):
            continue
        if entry.is_dir():
            studies.extend(_series_of(entry, root, salt))
        elif _is_volume_file(entry):
            studies.append(_volume_study(entry))
    if any(e.is_file() and _looks_dicom(e) for e in entries):
        # DICOM files lying directly in the root: the root is a study folder of its own
        top = [s for s in _series_of(root, root.parent, salt) if not s.problem]
        known = {s.id for s in studies}
        studies.extend(s for s in top if s.id not in known)
    return studies


def _looks_dicom(path: Path) -> bool:
    """A ``.dcm`` name or the DICOM preamble (the reader's own test)."""
    return path.name.lower().endswith(".dcm") or _has_preamble(path)


def _number(row: dict, name: str, line: int, kind=float):
    text = (row.get(name) or "").strip()
    try:
        return kind(text)
    except ValueError:
        raise InputError(f"line {line}: {name} {text!r} is not a number") from None


def _seed_of(row: dict, line: int) -> tuple[tuple | None, tuple | None]:
    """``(seed_lps, seed_voxel)`` of a manifest or seeds row (both ``None``: no seed)."""
    lps = [bool((row.get(c) or "").strip()) for c in _SEED_LPS]
    vox = [bool((row.get(c) or "").strip()) for c in _SEED_VOXEL]
    if any(lps) and any(vox):
        raise InputError(f"line {line}: give the seed either as seed_x,seed_y,seed_z (LPS mm) or as "
                         "seed_i,seed_j,seed_k (voxel), not both")
    if any(lps) and not all(lps) or any(vox) and not all(vox):
        raise InputError(f"line {line}: a seed needs all three of seed_x,seed_y,seed_z or seed_i,seed_j,seed_k")
    if all(lps):
        return tuple(_number(row, c, line) for c in _SEED_LPS), None
    if all(vox):
        return None, tuple(_number(row, c, line, int) for c in _SEED_VOXEL)
    return None, None


def _read_rows(path: Path, what: str) -> list[tuple[int, dict]]:
    try:
        with open(path, newline="", encoding="utf-8-sig") as f:
            reader = csv.DictReader(f)
            fields = [c.strip() for c in (reader.fieldnames or [])]
            reader.fieldnames = fields
            rows = [(i + 2, {k: v for k, v in row.items() if k}) for i, row in enumerate(reader)]
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise InputError(f"cannot read the {what} {path.name!r} as CSV ({exc})") from None
    return rows


def _check_id(text: str, line: int) -> str:
    if not _ID_PATTERN.match(text):
        raise InputError(f"line {line}: the study id {text!r} must be 1-64 letters, digits, '.', '_' or '-' "
                         "(starting with a letter or digit): it names the study's output folder")
    return text


def _manifest(path: Path, salt: str) -> list[Study]:
    """Studies listed by a CSV manifest: a column ``input`` (a folder or volume file, relative
    to the manifest's folder or absolute) and optional ``id``, ``series`` and seed columns."""
    rows = _read_rows(path, "manifest")
    if rows and "input" not in rows[0][1]:
        raise InputError(f"the manifest {path.name!r} has no column 'input' (its columns: "
                         f"{', '.join(rows[0][1])}); list one folder or volume file per row under 'input'")
    studies: list[Study] = []
    user_ids: set[str] = set()
    for line, row in rows:
        text = (row.get("input") or "").strip()
        if not text:
            raise InputError(f"line {line} of the manifest has an empty 'input'")
        source = Path(text) if Path(text).is_absolute() else path.parent / text
        seed_lps, seed_voxel = _seed_of(row, line)
        user_id = (row.get("id") or "").strip()
        series = (row.get("series") or "").strip() or None
        found = _manifest_entry(source, path.parent, series, salt)
        if user_id:
            _check_id(user_id, line)
            if user_id in user_ids:
                raise InputError(f"line {line}: the study id {user_id!r} is given twice; give each row its own id")
            user_ids.add(user_id)
            if len(found) > 1:
                found = [Study(id=user_id, source=source, problem=(
                    f"the folder holds {len(found)} series; name one in the manifest's 'series' column"))]
            found = [dataclasses.replace(s, id=user_id) for s in found]
        studies.extend(dataclasses.replace(s, seed_lps=seed_lps, seed_voxel=seed_voxel) for s in found)
    return studies


def _manifest_entry(source: Path, root: Path, series: str | None, salt: str) -> list[Study]:
    source = source.absolute()
    if _is_volume_file(source):
        return [_volume_study(source)]
    if not source.exists():
        return [Study(id=_place_id("e", root, source, salt), source=source,
                      problem="the manifest's input does not exist")]
    found = _series_of(source, source.parent, salt)
    if series is not None:
        picked = [s for s in found if not s.problem and (s.uid == series or s.series == series)]
        found = [dataclasses.replace(s, series=series) for s in picked[:1]] or [
            Study(id=series_study_id(series), source=source, series=series,
                  problem="the manifest's series is not in its folder")]
    return found


def _apply_seeds(studies: list[Study], seeds: Path) -> list[Study]:
    """Seeds from a CSV with a column ``id`` (a study id) or ``input`` (as in a manifest) and
    the seed columns; a study without a row keeps its seed (or none: automatic)."""
    by_id: dict[str, tuple] = {}
    by_source: dict[Path, tuple] = {}
    lines: dict = {}
    for line, row in _read_rows(seeds, "seeds file"):
        seed = _seed_of(row, line)
        if seed == (None, None):
            raise InputError(f"line {line} of the seeds file gives no seed (seed_x,seed_y,seed_z or seed_i,seed_j,seed_k)")
        if (row.get("id") or "").strip():
            by_id[row["id"].strip()] = seed
            lines[row["id"].strip()] = line
        elif (row.get("input") or "").strip():
            text = row["input"].strip()
            key = (Path(text) if Path(text).is_absolute() else seeds.parent / text).resolve()
            by_source[key] = seed
            lines[key] = line
        else:
            raise InputError(f"line {line} of the seeds file names no study: give a column 'id' or 'input'")
    out, used = [], set()
    for s in studies:  # an 'input' row seeds every series of that folder
        key = s.id if s.id in by_id else s.source.resolve()
        seed = by_id.get(s.id) or by_source.get(s.source.resolve())
        if seed:
            used.add(key)
        out.append(dataclasses.replace(s, seed_lps=seed[0], seed_voxel=seed[1]) if seed else s)
    unused = sorted(lines[k] for k in lines if k not in used)
    if unused:
        raise InputError(f"line(s) {', '.join(map(str, unused))} of the seeds file match no study of the "
                         "cohort (by id or input); `aortaiga batch INPUT --list` shows the ids")
    return out


def discover_studies(inputs, seeds=None, *, salt: str = "") -> list[Study]:
    """The studies of a cohort, in a stable order, their sources as absolute paths.

    Args:
        inputs: a folder tree (each top-level entry is searched recursively: every DICOM series,
            found once by its SeriesInstanceUID, and every NIfTI/MetaImage/NRRD file is a study;
            an entry with neither is a failed study), a CSV manifest (see :func:`_manifest`),
            or a list of folders and volume files.
        seeds: optional CSV of seeds (columns ``id`` or ``input``, and ``seed_x,seed_y,seed_z``
            in LPS mm or ``seed_i,seed_j,seed_k`` as voxel column, row, slice); a row that
            matches no study is an error.
        salt: the cohort's secret, mixed into the ids of studies that have neither a UID nor a
            file to hash (an empty folder); :func:`aortaiga.batch.run_cohort` keeps one per
            output folder.

    Raises:
        InputError: the input does not exist, a manifest or seeds file is malformed or gives
            one id twice, or nothing was found.
    """
    if isinstance(inputs, (str, Path)):
        root = Path(inputs).absolute()
        if not root.exists():
            raise InputError(f"the cohort input {str(inputs)!r} does not exist; give a folder of studies or a CSV manifest")
        if root.is_file() and root.suffix.lower() == ".csv":
            studies = _manifest(root, salt)
        elif root.is_dir():
            studies = _tree(root, salt)
        elif _is_volume_file(root):
            studies = [_volume_study(root)]
        else:
            raise InputError(f"the cohort input {str(inputs)!r} is neither a folder, a volume file nor a CSV manifest")
    else:
        studies = []
        for item in inputs:
            item = Path(item).absolute()
            studies.extend(_manifest_entry(item, item.parent, None, salt))
    if seeds is not None:
        studies = _apply_seeds(studies, Path(seeds))
    unique: dict[str, Study] = {}
    for s in studies:  # a series or file found twice (listed twice, or split over two folders): once
        first = unique.setdefault(s.id, s)
        if first is not s and s.uid and first.source != s.source:  # read it from a folder holding both
            common = Path(os.path.commonpath([first.source, s.source]))
            unique[s.id] = dataclasses.replace(first, source=common, series=s.uid, size=first.size + s.size)
    if not unique:
        raise InputError("found no study (DICOM series or NIfTI/MetaImage/NRRD file) in the cohort input")
    return list(unique.values())
