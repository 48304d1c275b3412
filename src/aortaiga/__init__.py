"""aortaiga: thoracic-aorta MRA/CTA DICOM series to analysis-ready NURBS for isogeometric analysis.

All geometry is in millimetres in DICOM patient coordinates (LPS) unless a name says otherwise.

Importing :mod:`aortaiga` imports nothing heavy: the public names below (``docs/api.md``) are
loaded on first use (PEP 562), so ``import aortaiga``, :mod:`aortaiga.errors` and the command
line's help start without JAX. The first use of a computing part switches JAX to float64,
process-wide: see :mod:`aortaiga._config`, the one place where that is decided.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

#: public name -> (module, attribute; ``None``: the module itself)
_LAZY = {
    "errors": ("aortaiga.errors", None),
    "reconstruct": ("aortaiga.pipeline", "reconstruct"),
    "ReconstructOptions": ("aortaiga.reconstruct_options", "ReconstructOptions"),
    "NURBS": ("aortaiga.splines", "NURBS"),
    "read_nurbs": ("aortaiga.iga", "read_nurbs"),
    "write_nurbs": ("aortaiga.iga", "write_nurbs"),
    "export": ("aortaiga.iga", "export"),
    "load_series": ("aortaiga.imaging", "load_series"),
    "enable_compilation_cache": ("aortaiga._cache", "enable_compilation_cache"),
    "require_x64": ("aortaiga._config", "require_x64"),
}

__all__ = ["__version__", "errors", "reconstruct", "ReconstructOptions", "NURBS", "read_nurbs",
           "write_nurbs", "export", "load_series", "enable_compilation_cache", "require_x64"]


def __getattr__(name: str):
    try:
        module_name, attribute = _LAZY[name]
    except KeyError:
        raise AttributeError(f"module 'aortaiga' has no attribute {name!r}") from None
    module = importlib.import_module(module_name)
    value = module if attribute is None else getattr(module, attribute)
    globals()[name] = value  # later accesses skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
