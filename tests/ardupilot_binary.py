"""The real ArduCopter SITL for the tests that need it: skipped, saying why, when it is not here."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

from sitl_mock.lab.ardupilot_demo import SitlError, copter_parm, ports_free


def sitl_or_skip() -> tuple[Path, Path]:
    """(the arducopter binary named by $ARDUPILOT_SITL, its copter.parm), or pytest.skip with the reason."""
    path = os.environ.get("ARDUPILOT_SITL")
    if not path:
        pytest.skip("ARDUPILOT_SITL is not set (it names an ArduCopter SITL binary; see config/ardupilot/README.md)")
    binary = Path(path)
    if not (binary.is_file() and os.access(binary, os.X_OK)):
        pytest.skip(f"ARDUPILOT_SITL={path} is not an executable file")
    try:
        parm = copter_parm(binary)
    except SitlError as exc:
        pytest.skip(str(exc))
    if not ports_free():
        pytest.skip("TCP ports 5760-5763 are in use (another SITL running?)")
    return binary, parm
