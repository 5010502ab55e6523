"""The core is pure (DESIGN.md "Functional core, imperative shell"): importing it loads no shell.

numpy and OpenCV bring their own imports (OpenCV loads socket, say); ours must bring none.
"""
from __future__ import annotations

import pkgutil
import subprocess
import sys

import companion.core

CORE_MODULES = sorted(f"companion.core.{m.name}" for m in pkgutil.iter_modules(companion.core.__path__))


def test_importing_every_core_module_loads_neither_asyncio_nor_yaml_nor_any_shell_module():
    probe = (f"import sys; import {', '.join(CORE_MODULES)}; "
             "print(sorted(m for m in sys.modules if m.split('.')[0] in ('asyncio', 'yaml', 'pymavlink') "
             "or (m.startswith('companion.') and not m.startswith('companion.core'))))")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True).stdout
    assert "companion.core.supervisor" in CORE_MODULES and "companion.core.pipeline" in CORE_MODULES
    assert out.strip() == "[]"
