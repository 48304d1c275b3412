"""Imaging front end: volumes in LPS mm, enhancement, segmentation, tracking, surfaces.

Stands alone (imports nothing of aortaiga's but ``errors`` and ``_atomic``)."""

from .volume import Volume
