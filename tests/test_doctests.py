"""The ``>>>`` examples in the package's docstrings run and give what they show."""

import doctest
import importlib
import pkgutil

import pytest

import bumarl

MODULES = sorted(m.name for m in pkgutil.walk_packages(bumarl.__path__, "bumarl.") if not m.ispkg)


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert result.failed == 0
