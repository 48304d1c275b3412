"""aortaiga: thoracic-aorta MRA/CTA DICOM series to analysis-ready NURBS for isogeometric analysis.

All geometry is in millimetres in DICOM patient coordinates (LPS) unless a name says otherwise.

Importing :mod:`aortaiga` imports nothing heavy: the public names below (``docs/api.md``) are
loaded on first use (PEP 562), so ``import aortaiga``, :mod:`aortaiga.errors` and the command
line's help start without JAX. The first use of a computing part switches JAX to float64,
process-wide: see :mod:`aortaiga._config`, the one place where that is decided.
"""

from __future__ import annotations

import lazy_loader as _lazy

__version__ = "0.1.0"

# public name -> imported from its module on first access (scikit-image's lazy_loader, PEP 562)
__getattr__, _, _ = _lazy.attach(__name__, submodules=["errors"], submod_attrs={
    "pipeline": ["reconstruct"],
    "reconstruct_options": ["ReconstructOptions"],
    "splines": ["NURBS"],
    "iga": ["read_nurbs", "write_nurbs", "export"],
    "imaging": ["load_series"],
    "_cache": ["enable_compilation_cache"],
    "_config": ["require_x64"],
})

__all__ = ["__version__", "errors", "reconstruct", "ReconstructOptions", "NURBS", "read_nurbs",
           "write_nurbs", "export", "load_series", "enable_compilation_cache", "require_x64"]


def __dir__() -> list[str]:
    return list(__all__)
