"""Shared test fixtures.

Real imaging data live in ``../shared/data`` beside the repository root (read-only, never
copied into the repository)."""

from __future__ import annotations

from pathlib import Path

import pytest

import aortaiga  # noqa: F401  (float64 on)

# Share compiled XLA code between the test processes (pytest-xdist workers) and runs: most of
# the suite's time is JAX compilation of the same functions at the same shapes.
aortaiga.enable_compilation_cache()

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO_ROOT.parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """Path of ``../shared/data``; tests that need it are skipped where it is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"shared test data not found at {SHARED_DATA}")
    return SHARED_DATA
