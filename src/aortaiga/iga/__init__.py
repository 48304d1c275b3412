"""aortaiga.iga: analysis-ready output (Bézier extraction files, solver formats).

Builds on :mod:`aortaiga.splines`. Further names are appended below as they land.
"""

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

# solver exports (aortaiga.iga.export and the export_* writers)
from .export import FORMATS as EXPORT_FORMATS
from .export import export
