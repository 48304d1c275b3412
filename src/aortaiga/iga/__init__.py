"""aortaiga.iga: analysis-ready output (Bézier extraction files, solver formats, solids).

Builds on :mod:`aortaiga.splines`: the ``aortaiga.nurbs`` / ``aortaiga.bezier`` files
(:mod:`~aortaiga.iga.files`), one :func:`export` for every solver format
(:mod:`~aortaiga.iga.export` and its ``export_*`` writers), and the solids - the lumen as a
five-patch O-grid, the wall with its thickness - as multi-patch volumes. The writers'
helpers stay importable from their modules.
"""

from .export import FORMATS as EXPORT_FORMATS
from .export import export
from .files import (
    BEZIER_FORMAT,
    FORMAT_VERSION,
    NURBS_FORMAT,
    BezierDocument,
    NurbsDocument,
    bezier_from_dict,
    bezier_to_dict,
    nurbs_from_dict,
    nurbs_to_dict,
    read_bezier,
    read_bezier_document,
    read_json_file,
    read_nurbs,
    read_nurbs_document,
    write_bezier,
    write_nurbs,
)
from .jacobian import JacobianReport, enclosed_volume, face_surface, jacobian_report, solid_volume
from .multipatch import MultiPatch, global_numbering, multipatch_bezier, patch_topology, split_periodic
from .multipatch_files import MULTIPATCH_FORMAT, read_multipatch, write_multipatch
from .solid import SolidOptions, solid_lumen
from .wall import WallOptions, WallResult, solid_wall, thickness_along_normal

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
