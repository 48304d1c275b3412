"""The :class:`Volume`: a 3D image with its voxel-to-patient affine.

Convention (used by every imaging, geometry and pipeline function):

* ``array`` has shape ``(n0, n1, n2)``. For an axial stack (see :func:`to_axial`) axis 0 is the
  slice (inferior -> superior, +z), axis 1 the image row (anterior -> posterior, +y) and axis 2
  the image column (right -> left, +x). For a DICOM series read as acquired, axis 0 is the slice
  in order along the slice normal, axis 1 the row and axis 2 the column.
* ``affine`` is 4 x 4 and maps an **array index in array axis order** ``(a0, a1, a2, 1)`` to
  DICOM patient coordinates ``(x, y, z, 1)`` in **LPS millimetres** (x to the patient's left,
  y posterior, z superior). Voxel centres sit at integer indices.
* ``spacing`` is the length in mm of a unit step along each array axis.

Only non-identifying header facts are kept (modality, manufacturer, series description and
UIDs are *not* patient identifiers; names, IDs and birth dates are never read into a Volume).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import numpy.typing as npt
from jaxtyping import Float, Shaped

from .._plane_sampling import apply_affine  # one definition, shared with the plane sampler
from ..errors import InputError

__all__ = ["Volume", "apply_affine"]


@dataclasses.dataclass(frozen=True, eq=False)
class Volume:
    """A 3D image on a regular grid in LPS mm (see module docstring).

    Attributes:
        array: voxel values, shape ``(n0, n1, n2)`` (float32/float64 after rescale).
        affine: ``(4, 4)`` float64, array index (axis order) -> LPS mm.
        modality: e.g. ``"MR"``, ``"CT"`` (``""`` if unknown).
        manufacturer: scanner manufacturer (``""`` if unknown).
        series_description: ``SeriesDescription`` (``""`` if unknown).
        series_uid: ``SeriesInstanceUID`` (``""`` if not DICOM).
        meta: further non-identifying facts (transfer syntax, source format, ...).
    """

    array: Shaped[np.ndarray, "n0 n1 n2"]
    affine: Float[np.ndarray, "4 4"]
    modality: str = ""
    manufacturer: str = ""
    series_description: str = ""
    series_uid: str = ""
    meta: dict[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        arr = np.asarray(self.array)
        if arr.ndim != 3:
            raise InputError(f"a Volume needs a 3D array, got shape {arr.shape}")
        aff = np.asarray(self.affine, dtype=np.float64)
        if aff.shape != (4, 4) or not np.all(np.isfinite(aff)):
            raise InputError("a Volume's affine must be a finite 4 x 4 matrix")
        if abs(np.linalg.det(aff[:3, :3])) < 1e-12:
            raise InputError("a Volume's affine is singular (zero spacing or parallel axes)")
        object.__setattr__(self, "array", arr)
        object.__setattr__(self, "affine", aff)

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(int(s) for s in self.array.shape)

    @property
    def spacing(self) -> Float[np.ndarray, " 3"]:
        """Step length in mm along each array axis, shape ``(3,)``."""
        return np.linalg.norm(self.affine[:3, :3], axis=0)

    @property
    def directions(self) -> Float[np.ndarray, "3 3"]:
        """Unit LPS direction of each array axis, as the columns of a ``(3, 3)`` matrix."""
        return self.affine[:3, :3] / self.spacing

    def index_to_lps(
        self,
        index: Float[npt.ArrayLike, "*points 3"],
    ) -> Float[np.ndarray, "*points 3"]:
        """Array indices ``(..., 3)`` (axis order, fractional allowed) -> LPS mm ``(..., 3)``."""
        idx = np.asarray(index, dtype=np.float64)
        return idx @ self.affine[:3, :3].T + self.affine[:3, 3]

    def lps_to_index(
        self,
        points: Float[npt.ArrayLike, "*points 3"],
    ) -> Float[np.ndarray, "*points 3"]:
        """LPS mm ``(..., 3)`` -> fractional array indices ``(..., 3)`` in axis order."""
        pts = np.asarray(points, dtype=np.float64)
        inv = np.linalg.inv(self.affine)
        return pts @ inv[:3, :3].T + inv[:3, 3]

    def contains_index(self, index: Float[npt.ArrayLike, " 3"]) -> bool:
        """Whether a (fractional) index lies inside the grid (voxel centres 0..n-1)."""
        idx = np.asarray(index, dtype=np.float64)
        return bool(np.all(idx >= -0.5) and np.all(idx <= np.asarray(self.shape) - 0.5))

    def with_array(self, array: Shaped[npt.ArrayLike, "n0 n1 n2"], **meta) -> Volume:

        """The same grid with other voxel values (e.g. a mask or an enhanced image)."""
        return dataclasses.replace(self, array=np.asarray(array), meta={**self.meta, **meta})
