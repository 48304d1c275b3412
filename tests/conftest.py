"""Shared test fixtures.

Real imaging data live in ``../shared/data`` beside the repository root (read-only, never
copied into the repository)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from hypothesis import settings

# In CI (CI=true) hypothesis draws the same examples on every run: a submission is judged on a
# reproducible suite, while local runs keep exploring new examples.
settings.register_profile("ci", derandomize=True, deadline=None, print_blob=True)
if os.environ.get("CI", "").lower() in {"1", "true", "yes"}:
    settings.load_profile("ci")

import aortaiga._config  # noqa: F401  (float64 on: `import aortaiga` alone is lazy and leaves JAX alone)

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
