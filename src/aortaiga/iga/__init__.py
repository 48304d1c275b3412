"""aortaiga.iga: analysis-ready output (Bézier extraction files, solver formats, solids).

Builds on :mod:`aortaiga.splines`: the ``aortaiga.nurbs`` / ``aortaiga.bezier`` files
(:mod:`~aortaiga.iga.files`), one :func:`export` for every solver format
(:mod:`~aortaiga.iga.export` and its ``export_*`` writers), and the solids - the lumen as a
five-patch O-grid, the wall with its thickness - as multi-patch volumes. The writers'
helpers stay importable from their modules.

The format names are plain constants; every other name is imported on first access
(``from aortaiga.iga import export`` works as usual), so that the checks of a file's schema
(:mod:`~aortaiga.iga._document_json`) run without JAX.
"""

from __future__ import annotations

import lazy_loader as _lazy

# The file formats' names need no spline: importing them leaves JAX out.
from ._document_json import BEZIER_FORMAT, FORMAT_VERSION, NURBS_FORMAT

# every other public name is imported from its module on first access (scikit-image's
# lazy_loader, PEP 562): these build on aortaiga.splines, i.e. JAX
__getattr__, _, _ = _lazy.attach(__name__, submod_attrs={
    "files": [
        "BezierDocument", "NurbsDocument", "bezier_from_dict", "bezier_to_dict", "nurbs_from_dict",
        "nurbs_to_dict", "read_bezier", "read_bezier_document", "read_json_file", "read_nurbs",
        "read_nurbs_document", "write_bezier", "write_nurbs"],
    "export": ["export", "EXPORT_FORMATS"],
    "jacobian": ["JacobianReport", "enclosed_volume", "face_surface", "jacobian_report", "solid_volume"],
    "multipatch": ["MultiPatch", "global_numbering", "multipatch_bezier", "patch_topology", "split_periodic"],
    "multipatch_files": ["MULTIPATCH_FORMAT", "read_multipatch", "write_multipatch"],
    "solid": ["SolidOptions", "solid_lumen"],
    "wall": ["WallOptions", "WallResult", "solid_wall", "thickness_along_normal"],
})

__all__ = [
    # files
    "BEZIER_FORMAT",
    "FORMAT_VERSION",
    "NURBS_FORMAT",
    "MULTIPATCH_FORMAT",
    "BezierDocument",
    "NurbsDocument",
    "bezier_from_dict",
    "bezier_to_dict",
    "nurbs_from_dict",
    "nurbs_to_dict",
    "read_bezier",
    "read_bezier_document",
    "read_json_file",
    "read_nurbs",
    "read_nurbs_document",
    "read_multipatch",
    "write_bezier",
    "write_nurbs",
    "write_multipatch",
    # solver formats
    "EXPORT_FORMATS",
    "export",
    # solids
    "MultiPatch",
    "SolidOptions",
    "WallOptions",
    "WallResult",
    "JacobianReport",
    "solid_lumen",
    "solid_wall",
    "thickness_along_normal",
    "split_periodic",
    "global_numbering",
    "multipatch_bezier",
    "patch_topology",
    "jacobian_report",
    "enclosed_volume",
    "face_surface",
    "solid_volume",
]


def __dir__() -> list[str]:
    return list(__all__)
