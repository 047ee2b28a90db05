import os
import sys
from pathlib import Path

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
sys.path.insert(0, str(Path(__file__).parent))  # tests/helpers.py

from helpers import straight_region  # noqa: E402,F401  (a fixture for every test)
