"""One entry point for every solver format: :func:`export`.

=========  ==========================================  =======================================
format     file                                        read by
=========  ==========================================  =======================================
mfem       MFEM NURBS mesh v1.0 (``patches``)          MFEM / PyMFEM ``mfem.ser.Mesh``
iga        Bézier extraction text (Scott et al. 2011)  T-spline/IGA codes (GeoPDEs, own codes)
bezier     ``aortaiga.bezier`` JSON v1                 any code: global points + C^e per element
gismo      G+Smo XML (``TensorNurbs2``, MultiPatch)    G+Smo / pygismo ``gsFileData``
kratos     Kratos IgaApplication CAD json + physics    KratosMultiphysics IgaApplication
vtu        VTK rational Bézier quads / hexahedra       ParaView / vtk >= 9
iges       IGES 5.3 entity 128                          CAD tools
stl        binary STL triangulation                    anything
=========  ==========================================  =======================================

See ``docs/exports.md`` for the details of each format and of the seam handling.
"""

from __future__ import annotations

import os
from pathlib import Path

from ..errors import ExportError

__all__ = ["FORMATS", "EXPORT_FORMATS", "export", "default_suffix", "check_options", "writer"]

#: format name -> (module, writer function, default file suffix)
FORMATS: dict[str, tuple[str, str, str]] = {
    "mfem": ("export_mfem", "write_mfem", ".mesh"),
    "iga": ("export_iga", "write_iga", ".iga"),
    "bezier": ("export_iga", "write_bezier_json", ".bezier.json"),
    "gismo": ("export_gismo", "write_gismo", ".xml"),
    "kratos": ("export_kratos", "write_kratos", ".cad.json"),
    "vtu": ("export_vtu", "write_vtu", ".vtu"),
    "iges": ("export_iges", "write_iges", ".igs"),
    "stl": ("export_stl", "write_stl", ".stl"),
}
EXPORT_FORMATS = FORMATS  # the name aortaiga.iga gives it


def default_suffix(format: str) -> str:
    """The usual file suffix of a format (``".mesh"`` for ``"mfem"``...)."""
    return FORMATS[_check_format(format)][2]


def _check_format(format: str) -> str:
    name = str(format).strip().lower()
    if name not in FORMATS:
        raise ExportError(
            f"unknown export format {format!r}; choose one of: {', '.join(FORMATS)}"
        )
    return name


def writer(format: str):
    """The writer function of a format (its module imported on first use); its declared
    keyword options are ``writer(format).export_options``."""
    import importlib

    module, func, _ = FORMATS[_check_format(format)]
    return getattr(importlib.import_module(f"{__package__}.{module}"), func)


def check_options(format: str, options) -> None:
    """Raise :class:`~aortaiga.errors.ExportError` naming every option ``format``'s writer
    does not declare (:func:`~aortaiga.iga.export_common.export_options`) and listing those
    it does."""
    name = _check_format(format)
    declared = writer(name).export_options
    unknown = [k for k in options if k not in declared]
    if unknown:
        valid = f"its options are: {', '.join(declared)}" if declared else "it takes no options"
        raise ExportError(f"format {name!r} does not take option(s) {', '.join(map(repr, unknown))}; "
                          f"{valid}")


def export(spline, format: str, path: str | os.PathLike, **options) -> Path:
    """Write a NURBS surface in a solver's format.

    Args:
        spline: :class:`aortaiga.splines.NURBS` surface in 3-D (mm, LPS for anatomy).
        format: one of :data:`FORMATS` (case-insensitive).
        path: output file (written atomically; for ``kratos`` the physics template is written
            next to it, see :func:`aortaiga.iga.export_kratos.write_kratos`).
        **options: the keyword options the format's writer declares (e.g. ``min_segments``
            for ``mfem``/``gismo``, ``tolerance`` for ``stl``), checked before anything is
            written.

    Returns:
        The path written.

    Raises:
        ExportError: unknown format, an option the format does not take (the message lists
            those it does), unsupported spline (not a 3-D surface...), bad option value.
    """
    check_options(format, options)
    return Path(writer(format)(spline, path, **options))
