"""Every ``Examples:`` block in the package's docstrings runs and shows what it says."""
import doctest
import importlib
import pkgutil

import pytest

import torchrl_ctfde

MODULES = sorted(
    m.name for m in pkgutil.walk_packages(torchrl_ctfde.__path__, prefix="torchrl_ctfde.") if not m.ispkg
)


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE, verbose=False)
    assert result.failed == 0, f"{result.failed} doctest example(s) failed in {name}"
