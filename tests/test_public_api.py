"""The public API: docs/api.md lists exactly the names each package exports (``__all__``), and
``aortaiga`` exports exactly the names of its table, each resolving to a real object."""

from __future__ import annotations

import importlib
import re
import runpy
from pathlib import Path

import pytest

DOCS = Path(__file__).resolve().parents[1] / "docs"


def _documented() -> dict[str, list[str]]:
    """``{package: [names in its table]}`` as docs/api.md lists them."""
    out, package = {}, None
    for line in (DOCS / "api.md").read_text().splitlines():
        if m := re.match(r"## `([\w.]+)`", line):
            package = m.group(1)
            out[package] = []
        elif package and (m := re.match(r"\| `(\w+)` \|", line)):
            out[package].append(m.group(1))
    return out


def test_top_level_exports_exactly_the_documented_names():
    import aortaiga

    documented = _documented()["aortaiga"]
    assert documented == list(aortaiga.__all__)
    namespace: dict = {}
    exec(f"from aortaiga import {', '.join(documented)}", namespace)
    assert all(namespace[name] is not None for name in documented)
    with pytest.raises(AttributeError, match="attribute"):
        aortaiga.not_a_public_name  # noqa: B018


def test_every_package_table_matches_its_all():
    for package, names in _documented().items():
        module = importlib.import_module(package)
        assert names == list(module.__all__), package
        for name in names:
            assert hasattr(module, name), f"{package}.{name}"


def test_api_md_is_what_make_api_writes():
    make_api = runpy.run_path(str(DOCS / "make_api.py"))
    assert (DOCS / "api.md").read_text() == make_api["render"](), "run docs/make_api.py"
