"""The lumen/background iso-level of an image from a lumen mask: the one definition of the
"interior versus surrounding shell" midpoint, shared by :mod:`aortaiga.imaging` and
:mod:`aortaiga.geometry` (a leaf module: numpy and scipy only)."""

from __future__ import annotations

import numpy as np
from scipy import ndimage

__all__ = ["interior", "shell", "midpoint_level"]


def interior(mask: np.ndarray) -> np.ndarray:
    """The boolean mask eroded by one voxel (face neighbours), same shape."""
    return ndimage.binary_erosion(mask)


def shell(mask: np.ndarray, inner_steps: int, outer_steps: int) -> np.ndarray:
    """The voxels more than ``inner_steps`` and at most ``outer_steps`` dilation steps (face
    neighbours) outside the boolean ``mask``, same shape."""
    return (ndimage.binary_dilation(mask, iterations=outer_steps)
            & ~ndimage.binary_dilation(mask, iterations=inner_steps))


def midpoint_level(image: np.ndarray, inside: np.ndarray, outside: np.ndarray) -> float:
    """Half-way between the median of ``image`` over the boolean ``inside`` and over
    ``outside`` (both of the image's shape and non-empty), in float64."""
    return 0.5 * (float(np.median(image[inside])) + float(np.median(image[outside])))
