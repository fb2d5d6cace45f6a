"""Every public example in the packages' docstrings runs and prints what it says."""

import doctest
import importlib
import pkgutil

import pytest

import datamodules
import estimators
import recipes
import tracking


def _has_examples(name: str) -> bool:
    module = importlib.import_module(name)
    tests = doctest.DocTestFinder().find(module)
    return any(not example.options.get(doctest.SKIP) for test in tests for example in test.examples)


PACKAGES = (estimators, datamodules, recipes, tracking)
MODULES = sorted(
    name
    for package in PACKAGES
    for name in (package.__name__, *(f"{package.__name__}.{info.name}" for info in pkgutil.iter_modules(package.__path__)))
    if _has_examples(name)
)


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0
    assert result.failed == 0, f"{result.failed} of {result.attempted} examples failed in {name}"
