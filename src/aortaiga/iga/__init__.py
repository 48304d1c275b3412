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

import importlib
import sys
import types

# The file formats' names need no spline: importing them leaves JAX out.
from ._document_json import BEZIER_FORMAT, FORMAT_VERSION, NURBS_FORMAT

#: public name -> (module, attribute), imported on first access (PEP 562): these build on
#: :mod:`aortaiga.splines`, i.e. JAX (whose float64 mode :mod:`aortaiga._config` sets on import)
_LAZY = {
    **{name: ("aortaiga.iga.files", name) for name in (
        "BezierDocument", "NurbsDocument", "bezier_from_dict", "bezier_to_dict", "nurbs_from_dict",
        "nurbs_to_dict", "read_bezier", "read_bezier_document", "read_json_file", "read_nurbs",
        "read_nurbs_document", "write_bezier", "write_nurbs")},
    "EXPORT_FORMATS": ("aortaiga.iga.export", "FORMATS"),
    **{name: ("aortaiga.iga.jacobian", name) for name in (
        "JacobianReport", "enclosed_volume", "face_surface", "jacobian_report", "solid_volume")},
    **{name: ("aortaiga.iga.multipatch", name) for name in (
        "MultiPatch", "global_numbering", "multipatch_bezier", "patch_topology", "split_periodic")},
    **{name: ("aortaiga.iga.multipatch_files", name) for name in (
        "MULTIPATCH_FORMAT", "read_multipatch", "write_multipatch")},
    "SolidOptions": ("aortaiga.iga.solid", "SolidOptions"),
    "solid_lumen": ("aortaiga.iga.solid", "solid_lumen"),
    **{name: ("aortaiga.iga.wall", name) for name in (
        "WallOptions", "WallResult", "solid_wall", "thickness_along_normal")},
}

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


def __getattr__(name: str):
    try:
        module_name, attribute = _LAZY[name]
    except KeyError:
        raise AttributeError(f"module 'aortaiga.iga' has no attribute {name!r}") from None
    value = getattr(importlib.import_module(module_name), attribute)
    globals()[name] = value  # later accesses skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))


class _Package(types.ModuleType):
    """This package, whose ``export`` is the function :func:`aortaiga.iga.export.export`, not
    the submodule of that name: importing the submodule would otherwise bind it here (the
    import system sets a package's attribute for each submodule it loads)."""

    @property
    def export(self):
        return importlib.import_module("aortaiga.iga.export").export

    @export.setter
    def export(self, submodule) -> None:
        pass  # the submodule stays reachable as sys.modules["aortaiga.iga.export"]


sys.modules[__name__].__class__ = _Package
