import sys
from pathlib import Path

# Let the suite run from a checkout even before `pip install -e .`.
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
