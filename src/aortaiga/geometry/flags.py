"""Quality flags of a perpendicular lumen section.

:class:`SectionFlag` is a bit set; the integer values are those written to ``report.json`` and
stored outputs, and the ``FLAG_*`` names are the same members under their original names.
"""

from __future__ import annotations

import enum

__all__ = [
    "SectionFlag",
    "FLAG_BORDER",
    "FLAG_CURVATURE",
    "FLAG_NEIGHBOUR",
    "FLAG_INTERSECTS",
    "FLAG_NOT_STAR",
    "FLAG_OUTSIDE",
    "FLAG_NAMES",
    "flag_names",
]


class SectionFlag(enum.IntFlag):
    """What is wrong with a section (0: nothing).

    Members:
        BORDER: the contour reached the edge of the sampling plane at its largest allowed size.
        CURVATURE: the contour reaches the blanked half-plane beyond the local centre of
            curvature.
        NEIGHBOUR: the area or shape jumps against the neighbouring sections (a neighbouring
            vessel merged in, a bump, or a bad cut).
        INTERSECTS: the section crosses the plane of an adjacent section (a loft through them
            would fold).
        NOT_STAR: the contour is not star-shaped about its centroid (a polar ray meets it more
            than once).
        OUTSIDE: the contour touches the part of the plane outside the image volume.
    """

    BORDER = 1
    CURVATURE = 2
    NEIGHBOUR = 4
    INTERSECTS = 8
    NOT_STAR = 16
    OUTSIDE = 32


FLAG_BORDER = SectionFlag.BORDER
FLAG_CURVATURE = SectionFlag.CURVATURE
FLAG_NEIGHBOUR = SectionFlag.NEIGHBOUR
FLAG_INTERSECTS = SectionFlag.INTERSECTS
FLAG_NOT_STAR = SectionFlag.NOT_STAR
FLAG_OUTSIDE = SectionFlag.OUTSIDE

#: The name of each flag in ``sections.csv``, warnings and ``report.json``, in bit order.
FLAG_NAMES = {
    SectionFlag.BORDER: "border",
    SectionFlag.CURVATURE: "curvature",
    SectionFlag.NEIGHBOUR: "neighbour",
    SectionFlag.INTERSECTS: "intersects",
    SectionFlag.NOT_STAR: "not_star_shaped",
    SectionFlag.OUTSIDE: "outside_volume",
}


def flag_names(flags: int) -> list[str]:
    """The names (:data:`FLAG_NAMES`) of the flags set in the bit set ``flags``, in bit order."""
    return [name for bit, name in FLAG_NAMES.items() if int(flags) & bit]
