import os
import sys
from pathlib import Path

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
if os.environ.get("PYTEST_XDIST_WORKER"):  # pytest -n N: one torch thread per worker, no oversubscription
    import torch

    torch.set_num_threads(1)
    # and one in the processes a test starts (the demo, DAgger killed mid-run...), which inherit it: with
    # every core busy, a second torch thread spins, and a process took twice the time and CPU
    os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).parent))  # tests/helpers.py

from helpers import straight_region  # noqa: E402,F401  (a fixture for every test)
