"""The tracker's named state: the planes it keeps, the running state of one pass, its state
inside a dissection, where the passes start, and what each pass returns
(see :mod:`aortaiga.imaging.track`)."""

from __future__ import annotations

import dataclasses
from typing import NamedTuple, Optional

import numpy as np

from .._plane_sampling import PlaneSample
from .tube_section import TubeSection


@dataclasses.dataclass
class TrackedPlane:
    """One plane of the tracked path.

    Attributes:
        centre: ``(3,)`` the section's centroid, LPS mm.
        normal: ``(3,)`` unit plane normal (the direction the pass went).
        sec: its :class:`~aortaiga.imaging.tube_section.TubeSection` (``u``, ``w`` set).
        dissected: the section is the brighter (true) lumen of a dissection.
    """

    centre: np.ndarray
    normal: np.ndarray
    sec: TubeSection
    dissected: bool = False


class PlaneCut(NamedTuple):
    """A plane sampled and segmented: the candidate for the next tracked plane.

    Attributes:
        section: the segmented :class:`~aortaiga.imaging.tube_section.TubeSection`.
        sample: the :class:`~aortaiga._plane_sampling.PlaneSample` it was segmented in (its
            ``centre`` is the point the plane was cut through).
    """

    section: TubeSection
    sample: PlaneSample

    @property
    def point(self) -> np.ndarray:
        """``(3,)`` LPS mm: the point the plane was cut through."""
        return self.sample.centre

    def centroid_lps(self) -> np.ndarray:
        """``(3,)`` LPS mm: the section's centroid."""
        return self.sample.to_lps(self.section.centroid)


@dataclasses.dataclass
class DissectionState:
    """A pass inside a dissection, following its brighter (true) lumen: what it needs to see the
    whole aorta again where the flap ends.

    Attributes:
        whole_radius: the whole aorta's radius (mm) where the pass entered the dissection.
        tissue: ``(background, band background)`` outside the aorta at the entry.
        offset: ``(3,)`` LPS mm from the true lumen's centroid to the whole aorta's centre.
        false_level: the false lumen's intensity (the true lumen's background on its flap side).
        centres: the whole aorta's centres seen so far (LPS mm): the course's direction is the
            aorta's, not the true lumen's (which spirals about it, and narrows where the flap ends).
    """

    whole_radius: float
    tissue: tuple
    offset: np.ndarray
    false_level: float
    centres: list = dataclasses.field(default_factory=list)

    def copy(self) -> "DissectionState":
        """An independent copy (each pass changes its own)."""
        return dataclasses.replace(self, offset=self.offset.copy(), centres=list(self.centres))


@dataclasses.dataclass
class Course:
    """The state of one tracking pass.

    Attributes:
        centre: ``(3,)`` LPS mm, the last accepted centroid (the start point before any).
        t: ``(3,)`` unit direction of the next step.
        u_hint: ``(3,)`` the in-plane axis of the last plane (keeps the planes' frames aligned).
        prior: the expected polar radius profile of the next section (mm; a scalar at the start).
        radius: the last section's equivalent radius, mm.
        lumen, background, band_background: running local intensity levels (image units).
        areas, elong, profiles: the accepted sections' areas, elongations and profiles since the
            last :meth:`restart`.
        anchor: the direction is predicted from the planes since this one (a lumen switch).
        dissection: the :class:`DissectionState` while inside a dissection, else None.
    """

    centre: np.ndarray
    t: np.ndarray
    u_hint: np.ndarray
    prior: "np.ndarray | float"
    radius: float
    lumen: float
    background: float
    band_background: float
    areas: list = dataclasses.field(default_factory=list)
    elong: list = dataclasses.field(default_factory=list)
    profiles: list = dataclasses.field(default_factory=list)
    anchor: int = 0
    dissection: Optional[DissectionState] = None

    def restart(self, n_planes: int) -> None:
        """Forget the references (areas, shapes, profiles, direction) before plane ``n_planes``:
        the tube followed changed (into or out of a dissection's true lumen)."""
        self.areas, self.elong, self.profiles = [], [], []
        self.anchor = n_planes

    def reference(self) -> tuple[float, float]:
        """Area and elongation the next section is compared with: the median area of the last
        three sections (0.6 radii of path: a junction changes the section within a few planes,
        a tube that tapers or widens -- the ascending aorta into the arch -- only slowly) and
        the median elongation of the last fifteen (so that it cannot creep)."""
        a = float(np.median(self.areas[-3:])) if self.areas else np.pi * self.radius**2
        e = float(np.median(self.elong[-15:])) if self.elong else 1.0
        return a, e

    @property
    def h(self) -> float:
        """The step between planes: a fifth of the radius (of the whole aorta in a dissection)."""
        return 0.2 * (self.dissection.whole_radius if self.dissection is not None else self.radius)


@dataclasses.dataclass(frozen=True, eq=False)
class TrackStart:
    """Where both passes start and what they start with.

    Attributes:
        centre: ``(3,)`` LPS mm, the lumen's centre at the seed.
        axis: ``(3,)`` unit vessel axis at the seed.
        radius: equivalent lumen radius at the seed, mm.
        lumen: lumen intensity level (image units).
        tissue: ``(background, band background)`` intensity levels around the lumen.
        dissection: the :class:`DissectionState` when the seed lies in a dissection's true
            lumen, else None.
    """

    centre: np.ndarray
    axis: np.ndarray
    radius: float
    lumen: float
    tissue: tuple
    dissection: Optional[DissectionState] = None

    def course(self, direction: np.ndarray) -> Course:
        """A fresh :class:`Course` from the start along ``direction``."""
        t = direction / np.linalg.norm(direction)
        u0 = np.array([0.0, 1.0, 0.0]) if abs(t[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
        r, bg = self.radius, self.tissue
        course = Course(np.asarray(self.centre, float), t, u0, float(r), float(r), float(self.lumen),
                        float(bg[0]), float(bg[1]))
        if self.dissection is not None:
            course.dissection = self.dissection.copy()
        return course


@dataclasses.dataclass
class TrackPass:
    """One tracking pass: its sections, and why and where (the rejected plane's centre, LPS mm)
    it stopped."""

    planes: list
    reason: str
    stop_point: Optional[np.ndarray]


class AxialPass(NamedTuple):
    """The reference's axial pass upwards from the seed (its signals).

    Attributes:
        convergence: ``(S,)`` in-plane distance (mm) between consecutive slices' centroids.
        slices: ``(S,)`` their axial slice indices.
        arch_slice: the first arch slice ``K``, or None.
    """

    convergence: np.ndarray
    slices: np.ndarray
    arch_slice: Optional[int]
