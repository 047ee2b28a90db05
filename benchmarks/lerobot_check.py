"""Load a crowdpilot export with the real ``lerobot`` package and compare what it reads with the store.

LeRobot's releases want another torch than crowdpilot's, so it lives in a virtual environment of its
own (made here on first use: ``python3 -m venv VENV`` and ``pip install lerobot==LEROBOT``). The
store is exported (``crowdpilot data export STORE OUT --format lerobot``) unless ``--dataset`` names
an export already made; then, inside that environment and offline, ``LeRobotDataset(repo_id,
root=OUT)`` is opened and frames are read through its ``__getitem__`` (the three cameras decoded by
its video backend, the data columns, the task string), a few per episode, and compared here with
the store's frames: pixel by pixel, every numeric column, and the task against the sub-task ``mu*``.

    python benchmarks/lerobot_check.py STORE [--venv .venv-lerobot] [--dataset OUT] [--per-episode 3]
        [--video-backend pyav|torchcodec]

Prints the figures and exits 1 when anything differs.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

LEROBOT = "0.4.4"

# run inside the lerobot environment: read the asked frames, save them for the comparison
READER = r"""
import json, sys
import numpy as np
import lerobot
from lerobot.datasets.lerobot_dataset import LeRobotDataset

root, indices, out, backend = sys.argv[1], json.loads(sys.argv[2]), sys.argv[3], sys.argv[4]
ds = LeRobotDataset("crowdpilot/campus", root=root, video_backend=backend)
keys = ["observation.images.left", "observation.images.center", "observation.images.right"]
got = {k: [] for k in keys + ["action", "observation.state", "expert_action", "subtask", "episode_index",
                              "frame_index"]}
tasks = []
for i in indices:
    item = ds[i]
    for k in keys:
        got[k].append((item[k].numpy().transpose(1, 2, 0) * 255.0).round().astype(np.uint8))
    for k in ("action", "observation.state", "expert_action", "subtask", "episode_index", "frame_index"):
        got[k].append(np.asarray(item[k]).reshape(-1))
    tasks.append(item["task"])
np.savez(out, **{k.replace(".", "__"): np.stack(v) for k, v in got.items()})
print(json.dumps({"lerobot": lerobot.__version__, "episodes": ds.meta.total_episodes, "frames": len(ds),
                  "fps": ds.fps, "video_backend": ds.video_backend, "tasks": tasks}))
"""


def ensure_venv(venv: Path) -> Path:
    python = venv / "bin" / "python"
    probe = [str(python), "-c", f"import lerobot, sys; sys.exit(lerobot.__version__ != {LEROBOT!r})"]
    if python.exists() and subprocess.run(probe, capture_output=True).returncode == 0:
        return python
    print(f"making {venv} with lerobot {LEROBOT} (a few GB, some minutes)", flush=True)
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    subprocess.run([str(python), "-m", "pip", "install", "-q", f"lerobot=={LEROBOT}"], check=True)
    return python


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("store", type=Path, help="an episode store")
    parser.add_argument("--venv", type=Path, default=Path(".venv-lerobot"), help="the lerobot environment")
    parser.add_argument("--dataset", type=Path, default=None, help="an export of STORE already made")
    parser.add_argument("--per-episode", type=int, default=3, help="frames read per episode (first, middle, last)")
    parser.add_argument("--video-backend", default="pyav", help="LeRobot's video decoder: pyav, or torchcodec "
                        "(which needs the system's FFmpeg libraries)")
    args = parser.parse_args()

    import numpy as np

    from crowdpilot.data.lerobot import export_lerobot
    from crowdpilot.data.store import EpisodeStore
    from crowdpilot.labels import SubTask

    store = EpisodeStore.open(args.store)
    python = ensure_venv(args.venv)
    with tempfile.TemporaryDirectory() as tmp:
        dataset = args.dataset or export_lerobot(store, Path(tmp) / "dataset").root
        lengths = [store.meta(e)["n_frames"] for e in store.episode_ids()]
        starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
        picks = [(e, int(k)) for e, n in enumerate(lengths)
                 for k in sorted({round(j * (n - 1) / max(args.per_episode - 1, 1)) for j in range(args.per_episode)})]
        indices = [int(starts[e] + k) for e, k in picks]
        out = Path(tmp) / "read.npz"
        env = os.environ | {"HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1", "HF_HOME": str(Path(tmp) / "hf")}
        res = subprocess.run([str(python), "-c", READER, str(dataset), json.dumps(indices), str(out),
                              args.video_backend],
                             capture_output=True, text=True, env=env)
        if res.returncode != 0:
            raise SystemExit(f"lerobot could not read {dataset}:\n{res.stderr[-4000:]}")
        report = json.loads(res.stdout.strip().splitlines()[-1])
        got = dict(np.load(out))
    ids = store.episode_ids()
    worst, numeric_bad, task_bad = 0, 0, 0
    for row, (e, k) in enumerate(picks):
        frames = store.frames(ids[e])
        col = {n: frames.column(n).to_numpy(zero_copy_only=False) for n in frames.column_names}
        for cam in ("left", "center", "right"):
            mine = store.images(ids[e], cam)[k].astype(int)
            worst = max(worst, int(np.abs(got[f"observation__images__{cam}"][row].astype(int) - mine).max()))
        want = {"action": [col["executed_steer_deg"][k], col["executed_speed_mps"][k]],
                "observation__state": [col["speed_mps"][k]],
                "expert_action": [col["expert_steer_deg"][k], col["expert_speed_mps"][k]],
                "subtask": [col["subtask_expert"][k]], "episode_index": [e], "frame_index": [k]}
        numeric_bad += sum(not np.allclose(got[name][row], np.asarray(v, np.float64), atol=1e-6)
                           for name, v in want.items())
        task_bad += report["tasks"][row] != SubTask(int(col["subtask_expert"][k])).slug
    print(f"lerobot {report['lerobot']} (video backend {report['video_backend']}) opened {dataset}: "
          f"{report['episodes']} episodes, {report['frames']} frames at {report['fps']} Hz")
    print(f"{len(picks)} frames read through LeRobotDataset.__getitem__, 3 cameras each: largest pixel difference "
          f"from the store {worst} grey levels; numeric columns differing {numeric_bad}; tasks differing from "
          f"mu* {task_bad}")
    if worst or numeric_bad or task_bad:
        sys.exit(1)


if __name__ == "__main__":
    main()
