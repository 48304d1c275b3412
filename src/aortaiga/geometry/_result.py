"""The result of a section sampler: perpendicular lumen sections along a centerline."""

from __future__ import annotations

import dataclasses

import numpy as np
from jaxtyping import ArrayLike, Bool, Float, Int, Shaped

from .flags import FLAG_NEIGHBOUR
from .flags import flag_names as _names_of_flags

__all__ = ["Sections"]


@dataclasses.dataclass(frozen=True, eq=False)
class Sections:
    """Perpendicular lumen sections along a centerline (all LPS mm).

    Attributes:
        stations_mm: arclength stations, shape ``(S,)``, increasing (root -> distal).
        centres: centerline points (plane origins), shape ``(S, 3)``.
        frames: rotation-minimizing frames, shape ``(S, 3, 3)``, columns ``(e1, e2, t)``.
        angles_rad: polar angles of the resampled points in the frame, shape ``(N,)``.
        points: resampled contour points, shape ``(S, N, 3)``: ``points[i, k]`` lies on the
            wall of section ``i`` on the ray from ``centroids[i]`` at polar angle
            ``angles_rad[k]``; counter-clockwise about ``t`` (right-hand rule).
        centroids: area centroids of the sections, shape ``(S, 3)``.
        d_min_mm: minimum caliper (Feret) width, shape ``(S,)``.
        d_max_mm: maximum caliper (Feret) diameter, shape ``(S,)``.
        areas_mm2: enclosed areas, shape ``(S,)``.
        flags: bit set of :class:`SectionFlag` per section, int64, shape ``(S,)`` (0 = clean).
        segments: anatomical label per section (``"ascending"``, ``"arch"``,
            ``"descending"`` or ``""``), shape ``(S,)``.
        contours: the raw wall contours before regression, one ``(M_i, 3)`` array each.
        warnings: human-readable notes on dropped or flagged stations.
    """

    stations_mm: Float[np.ndarray, " S"]
    centres: Float[np.ndarray, "S 3"]
    frames: Float[np.ndarray, "S 3 3"]
    angles_rad: Float[np.ndarray, " N"]
    points: Float[np.ndarray, "S N 3"]
    centroids: Float[np.ndarray, "S 3"]
    d_min_mm: Float[np.ndarray, " S"]
    d_max_mm: Float[np.ndarray, " S"]
    areas_mm2: Float[np.ndarray, " S"]
    flags: Int[np.ndarray, " S"]
    segments: Shaped[np.ndarray, " S"]
    contours: tuple = ()
    warnings: tuple = ()

    def __len__(self) -> int:
        return int(self.stations_mm.shape[0])

    @property
    def n_points(self) -> int:
        """Points per section ``N``."""
        return int(self.points.shape[1])

    @property
    def ok(self) -> Bool[np.ndarray, " S"]:
        """Boolean mask of unflagged sections, shape ``(S,)``."""
        return self.flags == 0

    def flag_names(self, i: int) -> list[str]:
        """Names of the flags set on section ``i``."""
        return _names_of_flags(self.flags[i])

    def select(self, keep: Bool[ArrayLike, " S"] | Int[ArrayLike, " K"]) -> Sections:
        """The sections where boolean/index array ``keep`` selects, in order."""
        idx = np.arange(len(self))[np.asarray(keep)]
        pick = lambda a: np.asarray(a)[idx]  # noqa: E731
        return dataclasses.replace(
            self,
            stations_mm=pick(self.stations_mm), centres=pick(self.centres),
            frames=pick(self.frames), points=pick(self.points), centroids=pick(self.centroids),
            d_min_mm=pick(self.d_min_mm), d_max_mm=pick(self.d_max_mm),
            areas_mm2=pick(self.areas_mm2), flags=pick(self.flags), segments=pick(self.segments),
            contours=tuple(self.contours[i] for i in idx) if self.contours else (),
        )

    def without_bumps(self, tolerance: float = 0.35 / 3.0, window: int = 2) -> Sections:

        """The sections with outward bumps taken back: a point of a ``FLAG_NEIGHBOUR`` section
        whose polar radius (from its centroid) exceeds the median radius at the same angle of
        the ``window`` sections on each side by more than ``tolerance`` times its section's
        median radius is moved, along its ray, to that median radius plus the tolerance. A
        branch base or a touching vessel the mask let in on a few sections is cut back to the
        tube instead of leaving the loft a gap to bridge. Areas are not recomputed (they are
        the sections' measurements)."""
        pts = np.array(self.points, dtype=np.float64)
        cen = np.asarray(self.centroids, dtype=np.float64)
        ray = pts - cen[:, None, :]
        rad = np.linalg.norm(ray, axis=-1)
        unit = ray / np.maximum(rad, 1e-12)[..., None]
        S = len(self)
        out = pts.copy()
        for j in np.flatnonzero(np.asarray(self.flags) & FLAG_NEIGHBOUR):
            nb = [k for k in range(max(0, j - window), min(S, j + window + 1)) if k != j]
            if len(nb) < 2:
                continue
            ref = np.median(rad[nb], axis=0)
            cap = ref + tolerance * float(np.median(rad[j]))
            over = rad[j] > cap
            out[j, over] = cen[j] + unit[j, over] * cap[over, None]
        return dataclasses.replace(self, points=out)

    def rows(self) -> list[dict]:
        """One dict per section with the ``sections.csv`` columns
        ``s_mm, x_mm, y_mm, z_mm, d_min_mm, d_max_mm, area_mm2, segment`` (x, y, z = the
        centerline point) plus ``flags``."""
        out = []
        for i in range(len(self)):
            out.append({
                "s_mm": float(self.stations_mm[i]),
                "x_mm": float(self.centres[i, 0]),
                "y_mm": float(self.centres[i, 1]),
                "z_mm": float(self.centres[i, 2]),
                "d_min_mm": float(self.d_min_mm[i]),
                "d_max_mm": float(self.d_max_mm[i]),
                "area_mm2": float(self.areas_mm2[i]),
                "segment": str(self.segments[i]),
                "flags": "|".join(self.flag_names(i)),
            })
        return out
