"""Every export writer declares its keyword options; :func:`aortaiga.iga.export.export`
checks the given options against the declaration before anything is written."""

import inspect

import pytest

import aortaiga  # noqa: F401
from aortaiga.errors import ExportError
from aortaiga.iga.export import FORMATS, check_options, export, writer
from aortaiga.iga.export_kratos import kratos_files
from aortaiga.splines import construct


def _keywords(fn) -> set[str]:
    return {k for k, p in inspect.signature(fn).parameters.items() if p.kind is p.KEYWORD_ONLY}


@pytest.mark.parametrize("fmt", list(FORMATS))
def test_each_writer_declares_exactly_its_keyword_options(fmt):
    fn = writer(fmt)
    # write_kratos passes its options on to kratos_files
    keywords = _keywords(kratos_files) if fmt == "kratos" else _keywords(fn)
    assert set(fn.export_options) == keywords
    assert len(fn.export_options) == len(set(fn.export_options))


def test_an_undeclared_option_is_an_export_error_listing_the_valid_ones(tmp_path):
    s = construct.cylinder(1.0, 2.0)
    with pytest.raises(ExportError, match=r"'stl' does not take option\(s\) 'min_segments'; "
                                          r"its options are: tolerance, max_subdivisions"):
        export(s, "stl", tmp_path / "a.stl", min_segments=4)
    with pytest.raises(ExportError, match="'vtu' does not take option.*it takes no options"):
        export(s, "vtu", tmp_path / "a.vtu", tolerance=1.0)
    with pytest.raises(ExportError, match="unknown export format"):
        check_options("obj", {})
    assert not list(tmp_path.iterdir())  # nothing was written
    check_options("MFEM", {"min_segments": 4})  # case-insensitive, a declared option passes
