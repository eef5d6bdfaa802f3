"""The ``>>>`` examples in the docstrings and the README's python examples run as shown."""

import doctest
import importlib
import pkgutil
import re
from pathlib import Path

import pytest

import bumarl

MODULES = sorted(m.name for m in pkgutil.walk_packages(bumarl.__path__, "bumarl.") if not m.ispkg)


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert result.failed == 0


README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_python_examples_run():
    """Every ```python block of the README runs as written (each in a fresh namespace)."""
    blocks = re.findall(r"^```python\n(.*?)^```", README.read_text(), flags=re.S | re.M)
    assert blocks, "the README has no python example"
    for code in blocks:
        exec(compile(code, str(README), "exec"), {})
