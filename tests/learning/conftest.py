import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

from helpers import straight_region  # noqa: E402,F401  (a fixture for every test here)
