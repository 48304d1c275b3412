"""The public API's annotations resolve: every callable in the ``__all__`` of
:mod:`aortaiga.splines`, :mod:`aortaiga.geometry` and :mod:`aortaiga.imaging` (classes with
their public methods) passes :func:`typing.get_type_hints`, so a jaxtyping shape or a name that
is not imported fails here rather than in a user's type checker or documentation build."""

from __future__ import annotations

import importlib
import inspect
import typing

import pytest

PACKAGES = ("aortaiga.splines", "aortaiga.geometry", "aortaiga.imaging")


def _public_callables():
    for package_name in PACKAGES:
        package = importlib.import_module(package_name)
        for name in package.__all__:
            obj = getattr(package, name)
            if inspect.isclass(obj):
                yield f"{package_name}.{name}", obj
                for attr, member in vars(obj).items():
                    if attr.startswith("_") and attr != "__init__":
                        continue
                    if isinstance(member, (staticmethod, classmethod)):
                        member = member.__func__
                    if inspect.isfunction(member):
                        yield f"{package_name}.{name}.{attr}", member
            elif callable(obj):
                yield f"{package_name}.{name}", obj


PUBLIC_CALLABLES = dict(_public_callables())


@pytest.mark.parametrize("qualified_name", sorted(PUBLIC_CALLABLES))
def test_annotations_resolve(qualified_name):
    obj = PUBLIC_CALLABLES[qualified_name]
    target = obj if inspect.isclass(obj) else inspect.unwrap(obj)
    typing.get_type_hints(target)
