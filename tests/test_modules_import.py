"""Every module of both packages imports: the benches and tools that no other test runs included."""
from __future__ import annotations

import importlib
import pkgutil

import pytest

import companion
import sitl_mock

MODULES = sorted(m.name for package in (companion, sitl_mock)
                 for m in pkgutil.walk_packages(package.__path__, package.__name__ + "."))


@pytest.mark.parametrize("name", MODULES)
def test_module_imports(name):
    assert importlib.import_module(name).__name__ == name
