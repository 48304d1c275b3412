"""aortaiga: thoracic-aorta MRA/CTA DICOM series to analysis-ready NURBS for isogeometric analysis.

Importing aortaiga switches JAX to float64 (``jax_enable_x64``); see :mod:`aortaiga._config`.
All geometry is in millimetres in DICOM patient coordinates (LPS) unless a name says otherwise.
"""

from . import _config  # noqa: F401  (enables float64 before anything else touches JAX)
from ._cache import enable_compilation_cache
from ._config import require_x64
from . import errors

__version__ = "0.1.0"

__all__ = ["__version__", "errors", "enable_compilation_cache", "require_x64"]
