"""Shared pieces of the tests: a scripted learner, a road with a known obstacle, a small store."""

import numpy as np
import pytest

from crowdpilot.labels import SubTask
from crowdpilot.policy.model import PolicyOutput


class StraightLearner:
    """Drives straight at 1 m/s; claims ``wrong`` as its sub-task on odd steps."""

    def __init__(self, wrong: SubTask | None = None):
        self.calls = 0
        self.wrong = wrong

    def __call__(self, frame, subtask):
        self.calls += 1
        g = self.wrong if self.wrong is not None and self.calls % 2 else SubTask.PATH_FOLLOWING
        return PolicyOutput(g, 0.0, 1.0, (0.25,) * 4, (), ())


def straight_region_fixture(tmp_path, monkeypatch):
    (tmp_path / "straight.toml").write_text('split = "train"\n[layout]\nmax_curvature_per_m = 0.0\n'
                                            'tree_spacing_m = 0.0\nwall_fraction = 0.0\n')
    monkeypatch.setenv("CROWDPILOT_REGIONS", str(tmp_path))
    return "straight"


def person_ahead(monkeypatch, s_m: float = 8.0) -> None:
    """Every world gets a person standing ``s_m`` metres ahead on the centre line."""
    from crowdpilot.sim import world as world_mod

    original = world_mod.World.__init__

    def with_person(self, *args, **kwargs):
        kwargs["standing"] = ((s_m, 0.0),)
        original(self, *args, **kwargs)

    monkeypatch.setattr(world_mod.World, "__init__", with_person)


straight_region = pytest.fixture(straight_region_fixture)


def small_store(root, episodes: int = 2, frames: int = 6, width: int = 32, height: int = 24):
    """A store of ``episodes`` expert demonstrations of ``frames`` frames each (smooth synthetic
    images, sub-tasks alternating), written in a fraction of a second."""
    from crowdpilot.data.store import EpisodeStore, Frame

    store = EpisodeStore.create(root, width, height)
    v, u = np.mgrid[0:height, 0:width]
    for ep in range(episodes):
        with store.writer(source="expert", scenario="crossing", seed=ep, iteration=0) as w:
            for k in range(frames):
                img = np.stack([(u * 5 + k) % 256, (v * 7 + ep) % 256, np.full_like(u, 120)], -1).astype(np.uint8)
                w.add(Frame(timestamp_s=0.1 * k, speed_mps=1.0, expert_steer_deg=float(k - frames // 2),
                            expert_speed_mps=1.0, subtask_expert=int(SubTask.CROSSING if k % 2 else
                                                                     SubTask.PATH_FOLLOWING)),
                      {"left": img, "center": img, "right": img})
            w.commit(outcome="success")
    return store


def flip_byte(path, at: float = 0.5) -> None:
    """Flip one byte ``at`` that fraction of the file's length (the size stays the same)."""
    data = bytearray(path.read_bytes())
    data[int(len(data) * at)] ^= 0xFF
    path.write_bytes(bytes(data))


def as_written_before_seals(root) -> None:
    """Make a store look written by a crowdpilot before seals: no content_sha256 or sealed_meta, and a
    meta.json holding the ``Infinity`` Python's json wrote then."""
    import json

    for path in [root / "store.json", *sorted(root.glob("episodes/ep-*/meta.json"))]:
        data = {k: v for k, v in json.loads(path.read_text()).items() if k not in ("content_sha256", "sealed_meta")}
        if path.name == "meta.json":
            data["metrics"] = {"min_surface_distance_m": float("inf")}
        path.write_text(json.dumps(data, indent=1, sort_keys=True))


class CliResult:
    """What :func:`run_main` gives: a command's exit code and what it printed, as ``subprocess.run`` does."""

    def __init__(self, returncode, stdout, stderr):
        self.returncode, self.stdout, self.stderr = returncode, stdout, stderr


def run_main(capsys, monkeypatch, *args) -> CliResult:
    """``crowdpilot ARGS`` through the CLI's ``main`` in this process: the same code path as the
    console script (its exit code and one-line errors) without a process's start-up (torch's import,
    seconds). For what a command prints and writes; a test of the process itself (the entry point,
    signals, the light install) starts one."""
    import sys

    from crowdpilot.cli import main

    capsys.readouterr()  # only this command's output
    monkeypatch.setattr(sys, "argv", ["crowdpilot", *args])
    with pytest.raises(SystemExit) as exit_info:
        main()
    out = capsys.readouterr()
    return CliResult(exit_info.value.code, out.out, out.err)
