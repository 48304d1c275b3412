"""Composition of the stages as plain function calls: imaging -> geometry -> fitting -> iga.

The only module (with :mod:`aortaiga.cli`) that reaches across layers.
"""

from __future__ import annotations
