import os
import sys
from pathlib import Path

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
