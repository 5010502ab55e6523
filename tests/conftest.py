import fcntl
import os
import sys
import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

# Let the suite run from a checkout even before `pip install -e .`.
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

# The fuzz tests (tests/test_fuzz.py): derandomized, so every run tries the same inputs and a failure
# reproduces; modest example counts keep the suite fast. HYPOTHESIS_PROFILE=deep tries many more, at random.
settings.register_profile("ci", derandomize=True, max_examples=60, deadline=None, database=None,
                          suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("deep", max_examples=2000, deadline=None, database=None,
                          suppress_health_check=[HealthCheck.too_slow])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


@pytest.fixture
def arducopter_sitl():
    """(the binary $ARDUPILOT_SITL names, its copter.parm), or a skip saying why. Held for the test: a SITL listens
    on TCP 5760-5763, so the tests that start one take turns, also across pytest-xdist's worker processes."""
    from tests.ardupilot_binary import sitl_or_skip

    with open(Path(tempfile.gettempdir()) / "arducopter-sitl-tests.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        yield sitl_or_skip()
