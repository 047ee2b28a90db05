import os
import sys
from pathlib import Path

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
if os.environ.get("PYTEST_XDIST_WORKER"):  # pytest -n N: one torch thread per worker, no oversubscription
    import torch

    torch.set_num_threads(1)
sys.path.insert(0, str(Path(__file__).parent))  # tests/helpers.py

from helpers import straight_region  # noqa: E402,F401  (a fixture for every test)
