"""``crowdpilot drive``: the one drive loop with the car as its world. Hardware in the loop (the
simulator's cameras, the bridge firmware's own core behind a pseudo-terminal in real time, a stick
deflected at a known tick), a NaN policy stopping the car, and the car's config errors."""

from __future__ import annotations

import time

import numpy as np
import pytest
from robot_fakes import NEUTRAL_Q, PtyLine, SyntheticCapture, tiny_onnx_policy
from test_bridge import LIMITS, Board, harness  # noqa: F401  (harness: the firmware core built for the host)

from crowdpilot.data.store import EpisodeStore
from crowdpilot.errors import CheckpointError, ConfigError, CrowdpilotError
from crowdpilot.labels import Driver
from crowdpilot.robot import cameras as cameras_mod
from crowdpilot.robot.config import load_robot_config
from crowdpilot.robot.session import DriveOptions, drive

pytestmark = pytest.mark.xdist_group("robot.test_bridge")  # shares the built harness's worker

CAR = """max_steer_deg = 50.0
max_speed_mps = 1.5
cap_us = 1750.0
[steering]
channel = 0
min_us = 1100.0
neutral_us = 1500.0
max_us = 1900.0
[throttle]
channel = 1
min_us = 1000.0
neutral_us = 1500.0
max_us = 2000.0
[actuator]
driver = "{driver}"
port = "{port}"
[watchdog]
stall_s = 0.19  # the longest allowed: a test machine's other work must not stop the car
"""


def car_file(tmp_path, driver: str, port: str):
    path = tmp_path / "car.toml"  # (outside the folder of regions, which is tmp_path)
    path.write_text(CAR.format(driver=driver, port=port))
    return load_robot_config(path)


def test_hardware_in_the_loop_a_stick_at_a_known_tick_is_the_takeover_and_the_last_L_frames_are_relabelled(
        harness, tmp_path, straight_region):  # noqa: F811
    board = Board(harness, *LIMITS, "--clock", "real")
    try:
        board.send("rc 1500 1500 1100")  # the switch in manual, then auto: armed
        time.sleep(0.05)
        board.send("rc 1500 1500 1900")
        (tmp_path / "car").mkdir()
        robot = car_file(tmp_path / "car", "bridge", board.port)
        calls = {"n": 0}

        def hook(learner):
            def decide(frame, subtask):
                k = calls["n"]
                calls["n"] += 1
                if k in (3, 4):  # the stick at tick 3, centred at tick 4 (the board hands back 500 ms later)
                    steer = 1800 if k == 3 else 1500
                    mark = len(board.tx())
                    board.send(f"rc {steer} 1500 1900")
                    board.wait(lambda: any(t.startswith(f"R,T,{steer},") for t in board.tx()[mark:]), "the report")
                    time.sleep(0.005)  # and the host has read it
                return learner(frame, subtask)
            return decide

        summaries = drive(robot, tiny_onnx_policy(tmp_path / "p.onnx"), tmp_path / "store",
                          DriveOptions(world="sim", seconds=1.2, backtrack_length=2, pedestrians=0,
                                       scenario="path_following", region=straight_region),
                          log=lambda _: None, wrap_learner=hook, say=lambda _: None)
    finally:
        board.close()
    (s,) = summaries
    store = EpisodeStore.open(tmp_path / "store")
    (ep,) = store.episode_ids()
    meta = store.meta(ep)
    assert (meta["source"], meta["iteration"], meta["seed"], meta["world"]) == ("lfi", 1, 1_000_000, "sim")
    assert meta["n_frames"] == s["frames"] == 12 and meta["interventions"] == 1, s["ended_by"]
    f = store.frames(ep).to_pydict()
    assert f["intervention"].index(True) == 3 and sum(f["intervention"]) == 1
    held = [i for i, d in enumerate(f["driver"]) if d == int(Driver.EXPERT)]
    assert held[0] == 3 and held == list(range(3, held[-1] + 1)) and held[-1] < 11  # handed back, drove on
    # the person's correction: 1800 us is 3/4 of the way to 1900 (37.5 degrees), throttle at neutral
    assert (f["expert_steer_deg"][3], f["expert_speed_mps"][3]) == (37.5, 0.0)
    assert np.isnan(f["target_steer_deg"][0])  # L = 2: frames 1 and 2 relabelled
    assert all(np.isfinite(f["target_steer_deg"][i]) for i in (1, 2, 3))
    assert f["target_steer_deg"][1] < f["target_steer_deg"][2] <= f["target_steer_deg"][3] == 37.5
    robot_rows = store.table(ep, "robot").to_pydict()
    assert robot_rows["rc_steer_us"][3] == 1800 and robot_rows["bridge_mode"][3] == "T"
    assert robot_rows["bridge_mode"][1] == "A" and robot_rows["steer_us"][1] == 1500  # the policy: straight
    assert robot_rows["throttle_us"][1] == 1667  # 1 m/s: two thirds of neutral..cap
    assert all(0 < x < 0.05 for i, x in enumerate(robot_rows["latency_s"]) if i not in (3, 4)), robot_rows["latency_s"]
    assert meta["timing"]["steps"] == 12 and meta["timing"]["latency_p50_ms"] < 50
    # what reached the board: the policy's pulses, the person's while holding, neutral last
    commands = [line for _, line in board.rx() if line.startswith(b"C,")]
    assert any(c.startswith(b"C,1500,1667,") for c in commands) and any(c.startswith(b"C,1800,1500,") for c in commands)
    assert commands[-1].startswith(b"C,1500,1500,")


def synthetic_cameras(monkeypatch) -> None:
    offsets, opened = {"left": 0.0, "center": 0.004, "right": 0.011}, []  # the rig starts when it opens

    def open_capture(name, source, w, h, fps):
        opened.append(opened[0] if opened else time.monotonic())
        return SyntheticCapture(name, 1, opened[0], offsets[name])

    monkeypatch.setattr(cameras_mod, "open_capture", open_capture)


def test_a_policy_that_gives_nan_stops_the_car_at_its_first_step(tmp_path, monkeypatch):
    line = PtyLine()
    try:
        robot = car_file(tmp_path, "maestro", line.port)
        synthetic_cameras(monkeypatch)
        said: list[str] = []
        (s,) = drive(robot, tiny_onnx_policy(tmp_path / "nan.onnx", nan=True), tmp_path / "store",
                     DriveOptions(seconds=5.0), log=lambda _: None, say=said.append)
    finally:
        line.close()
    assert s["ended_by"].startswith("neutral: policy: the policy gave steering nan") and s["frames"] == 1
    assert said == [s["ended_by"]]
    targets = line.maestro_targets()
    assert targets and all(q == NEUTRAL_Q for _, _, q in targets)  # nothing but neutral ever went out


def test_the_car_configs_mistakes_are_one_line_naming_file_field_and_value(tmp_path):
    with pytest.raises(ConfigError, match=r"car.toml: actuator.driver='vesc': one of bridge, maestro"):
        car_file(tmp_path, "vesc", "/dev/ttyACM0")
    path = tmp_path / "car.toml"
    path.write_text(CAR.format(driver="bridge", port="/dev/x") + "[cameras]\nfps = 0\n")
    with pytest.raises(ConfigError, match=r"car.toml: cameras.fps=0: must be positive"):
        load_robot_config(path)
    path.write_text(CAR.format(driver="bridge", port="/dev/x") + "[takeover]\nstick = 1\n")
    with pytest.raises(ConfigError, match=r"car.toml: takeover: unknown field 'stick'"):
        load_robot_config(path)
    robot = car_file(tmp_path, "maestro", "/dev/x")
    with pytest.raises(CheckpointError, match="none.onnx: no such ONNX file"):
        drive(robot, tmp_path / "none.onnx", None, log=lambda _: None)
    with pytest.raises(CrowdpilotError, match="--seconds -1.0: at least 0"):
        DriveOptions(seconds=-1.0)


def test_a_camera_unplugged_mid_episode_stops_the_car_and_keeps_the_episode(tmp_path, monkeypatch):
    line = PtyLine()
    opened: list[float] = []

    def open_capture(name, source, w, h, fps):  # the right camera gives 10 frames (a third of a second)
        opened.append(opened[0] if opened else time.monotonic())
        return SyntheticCapture(name, 1, opened[0], {"left": 0.0, "center": 0.004, "right": 0.011}[name],
                                frames=10 if name == "right" else None)

    monkeypatch.setattr(cameras_mod, "open_capture", open_capture)
    try:
        robot = car_file(tmp_path, "maestro", line.port)
        (s,) = drive(robot, tiny_onnx_policy(tmp_path / "p.onnx"), tmp_path / "store", DriveOptions(seconds=5.0),
                     log=lambda _: None, say=lambda _: None)
    finally:
        line.close()
    assert s["ended_by"] == "neutral: camera: camera right: unplugged" and 1 <= s["frames"] <= 5
    store = EpisodeStore.open(tmp_path / "store")
    assert store.meta(s["episode"])["n_frames"] == s["frames"]
    targets = line.maestro_targets()
    assert [q for _, _, q in targets[-2:]] == [NEUTRAL_Q, NEUTRAL_Q] and any(q == 6667 for _, _, q in targets)


class Terminal:
    """A stdin the test types into: ``type(line)`` hands the line to the reader and returns once the
    reader has dealt with it (it asks for the next line)."""

    def __init__(self):
        import queue
        import threading

        self._lines, self._asked = queue.Queue(), threading.Semaphore(0)

    def readline(self) -> str:
        self._asked.release()
        return self._lines.get()

    def type(self, line: str) -> None:
        assert self._asked.acquire(timeout=2.0), "the terminal is not read"
        self._lines.put(line)
        assert self._asked.acquire(timeout=2.0), "the line was not taken"
        self._asked.release()  # the reader is waiting again


def drive_named(tmp_path, monkeypatch, store, named_at: int | None, seconds: float = 0.6):
    """Drive the Maestro on a pty from synthetic cameras; at tick ``named_at`` the person types 3 and
    Enter (pedestrian following: the tiny policy's meta-controller names path following)."""
    line = PtyLine()
    terminal, calls = Terminal(), {"n": 0}

    def hook(learner):
        def decide(frame, subtask):
            if calls["n"] == named_at:
                terminal.type("3\n")
            calls["n"] += 1
            return learner(frame, subtask)
        return decide

    try:
        robot = car_file(tmp_path, "maestro", line.port)
        synthetic_cameras(monkeypatch)
        (s,) = drive(robot, tiny_onnx_policy(tmp_path / "p.onnx"), store, DriveOptions(seconds=seconds),
                     log=lambda _: None, stdin=terminal, wrap_learner=hook, say=lambda _: None)
    finally:
        line.close()
    return s


def test_a_sub_task_named_in_the_terminal_lands_in_D_h_and_dagger_retrains_on_the_episode_unchanged(
        tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from crowdpilot.cli import app
    from crowdpilot.labels import SubTask
    from crowdpilot.learning.aggregate import episode_counts
    from crowdpilot.policy.checkpoint import read_checkpoint, save_checkpoint
    from crowdpilot.policy.model import HierarchicalPolicy, PolicyConfig

    s = drive_named(tmp_path, monkeypatch, tmp_path / "store", named_at=2, seconds=0.4)
    store = EpisodeStore.open(tmp_path / "store")
    f = store.frames(s["episode"]).to_pydict()
    assert s["frames"] == 4 and f["subtask_learner"] == [int(SubTask.PATH_FOLLOWING)] * 4
    # the person's naming is frame 2's mu* and nothing else's; the meta-controller disagreed there: D_h
    assert f["subtask_expert"] == [-1, -1, int(SubTask.PEDESTRIAN_FOLLOWING), -1]
    counts = episode_counts(store, s["episode"])
    assert counts["d_h"] == 1 and counts["interventions"] == 0 and sum(counts["d_g"].values()) == 0

    # crowdpilot dagger finds iteration 1's episode 0 stored (its key) and fine-tunes on it, driving none
    init = save_checkpoint(tmp_path / "bc.pt", HierarchicalPolicy(PolicyConfig(image_height=24, image_width=32,
                                                                               crop_top=4, hidden=16)))
    runner = CliRunner()
    res = runner.invoke(app, ["dagger", str(tmp_path / "store"), "--init", str(init), "--out", str(tmp_path / "run"),
                              "--iterations", "1", "--episodes", "1", "--epochs", "1", "--workers", "1"])
    assert res.exit_code == 0, res.output
    assert store.episode_ids() == [s["episode"]]  # nothing driven in the simulator
    assert read_checkpoint(tmp_path / "run" / "policy-001.pt")["training"]["complete"]
    rows = (tmp_path / "run" / "policy-001.pt.csv").read_text().splitlines()
    assert len(rows) == 2 and "meta_ce" in rows[0]  # one epoch, on the one D_h sample

    # an episode with nothing labelled (no takeover, nothing named): one line, no traceback
    s2 = drive_named(tmp_path, monkeypatch, tmp_path / "unlabelled", named_at=None, seconds=0.3)
    res = runner.invoke(app, ["dagger", str(tmp_path / "unlabelled"), "--init", str(init), "--out",
                              str(tmp_path / "run2"), "--iterations", "1", "--episodes", "1", "--workers", "1"])
    assert res.exit_code != 0 and isinstance(res.exception, CrowdpilotError), res.output
    assert str(res.exception) == (f"lfi iteration 1: no labelled frame to train on in the 1 episodes of "
                                  f"{tmp_path / 'unlabelled'} (no demonstrations, and no takeover or named "
                                  "sub-task in the iterations' episodes)"), s2
