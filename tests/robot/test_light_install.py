"""The car's light install: ``crowdpilot drive`` runs with PyTorch, MuJoCo and the rest of the
simulator and training stack unimportable (a meta-path finder refuses them), against a Maestro on a
pseudo-terminal and synthetic cameras; the e-stop (Enter) brings neutral within 200 ms, the episode
is kept, and nothing heavy was ever imported."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest
from robot_fakes import NEUTRAL_Q, PtyLine, tiny_onnx_policy

from crowdpilot.data.store import EpisodeStore

pytest.importorskip("serial")  # the robot extra (in dev)

ROOT = Path(__file__).resolve().parents[2]
HEAVY = ("torch", "torchvision", "mujoco", "pyrvo", "scipy", "matplotlib", "gymnasium", "onnx", "pygame")

PROGRAM = """
import importlib.abc, sys, time
HEAVY = {heavy!r}

class NotInstalled(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name.partition(".")[0] in HEAVY:
            raise ImportError(f"No module named {{name!r}} (a light install)")
        return None

sys.meta_path.insert(0, NotInstalled())
sys.path.insert(0, {fakes!r})
from robot_fakes import SyntheticCapture
import crowdpilot.robot.cameras as cameras

offsets, opened = {{"left": 0.0, "center": 0.004, "right": 0.011}}, []  # the rig starts when its first camera opens

def open_capture(name, source, w, h, fps):
    opened.append(opened[0] if opened else time.monotonic())
    return SyntheticCapture(name, 1, opened[0], offsets[name])

cameras.open_capture = open_capture
sys.argv = ["crowdpilot", "drive", "--car", {car!r}, "--policy", {onnx!r}, "--out", {store!r}, "--seconds", "0"]
from crowdpilot.cli import main
try:
    main()
finally:
    print("heavy modules loaded:", sorted(m for m in sys.modules if m.partition(".")[0] in HEAVY), file=sys.stderr)
"""


def test_the_robot_extra_lists_what_the_drive_path_needs():
    extra = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]["robot"]
    names = {r.split(";")[0].split(">")[0].split("=")[0].strip() for r in extra}
    assert {"onnxruntime", "numpy", "pyserial", "opencv-python-headless", "pyrealsense2", "pyusb"} <= names
    assert not names & {"torch", "mujoco", "scipy", "gymnasium"}
    assert any("pyrealsense2" in r and "platform_machine" in r for r in extra)  # wheels exist only there


def test_drive_runs_without_torch_or_mujoco_and_the_e_stop_brings_neutral(tmp_path):
    line = PtyLine()
    car = tmp_path / "car.toml"
    car.write_text(f'[actuator]\ndriver = "maestro"\nport = "{line.port}"\n[watchdog]\nstall_s = 0.19\n')
    onnx = tiny_onnx_policy(tmp_path / "p.onnx")
    script = PROGRAM.format(heavy=HEAVY, fakes=str(Path(__file__).parent), car=str(car), onnx=str(onnx),
                            store=str(tmp_path / "store"))
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src")}
    proc = subprocess.Popen([sys.executable, "-c", script], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env)
    try:
        # the policy drives straight at 1 m/s: throttle 1666.75 us; five steps of it, then Enter
        line.wait(lambda: proc.poll() is not None
                  or sum(1 for _, ch, q in line.maestro_targets() if ch == 1 and q == 6667) >= 5,
                  "five commands", timeout_s=20)
        assert proc.poll() is None, proc.communicate()[1]  # it stopped before being told to
        pressed = time.monotonic()
        proc.stdin.write("\n")
        proc.stdin.flush()
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        line.close()
    assert proc.returncode == 0, err
    assert "heavy modules loaded: []" in err
    assert "neutral: e-stop: e-stop from the terminal" in err
    targets = line.maestro_targets()
    first_neutral = next(i for i, (t, ch, q) in enumerate(targets) if t > pressed and ch == 1 and q == NEUTRAL_Q)
    assert targets[first_neutral][0] - pressed <= 0.2
    assert all(q == NEUTRAL_Q for _, _, q in targets[first_neutral:])  # and neutral is the last word
    store = EpisodeStore.open(tmp_path / "store")
    (ep,) = store.episode_ids()
    assert "1 episodes written to" in out and ep in out
    frames = store.frames(ep).to_pydict()
    assert len(frames["frame_index"]) >= 5
    robot = store.table(ep, "robot").to_pydict()
    for i in range(len(frames["frame_index"])):  # the skew recorded is the frames' own stamps' spread
        left, center, right = (frames[f"t_{c}_s"][i] for c in ("left", "center", "right"))
        assert robot["skew_s"][i] == pytest.approx(max(left, center, right) - min(left, center, right), abs=1e-9)
        # the stamps are the cameras' own: 4 and 11 ms after the left camera's, give or take whole frames
        for stamp, offset in ((center, 0.004), (right, 0.011)):
            frames_apart = (stamp - left - offset) * 30
            assert abs(frames_apart - round(frames_apart)) < 1e-6, (stamp, left, offset)
    assert store.meta(ep)["ended_by"] == "neutral: e-stop: e-stop from the terminal"


@pytest.mark.parametrize("how", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_sigterm_and_ctrl_c_leave_neutral_last_on_the_line_and_keep_the_episode(tmp_path, how):
    line = PtyLine()
    car = tmp_path / "car.toml"
    car.write_text(f'[actuator]\ndriver = "maestro"\nport = "{line.port}"\n[watchdog]\nstall_s = 0.19\n')
    script = PROGRAM.format(heavy=HEAVY, fakes=str(Path(__file__).parent), car=str(car),
                            onnx=str(tiny_onnx_policy(tmp_path / "p.onnx")), store=str(tmp_path / "store"))
    proc = subprocess.Popen([sys.executable, "-c", script], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(ROOT / "src")})
    try:
        line.wait(lambda: proc.poll() is not None
                  or sum(1 for _, ch, q in line.maestro_targets() if ch == 1 and q == 6667) >= 3,
                  "three commands", timeout_s=20)
        assert proc.poll() is None, proc.communicate()[1]
        sent = time.monotonic()
        proc.send_signal(how)
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        line.close()
    # SIGTERM ends with 128 + 15 once the episode is written; Ctrl-C is the way to end --seconds 0
    assert proc.returncode == (143 if how == signal.SIGTERM else 0), err
    targets = line.maestro_targets()
    after = [q for t, _, q in targets if t > sent]
    assert after and all(q == NEUTRAL_Q for q in after), after  # nothing but neutral once signalled
    assert [(ch, q) for _, ch, q in targets[-2:]] == [(1, NEUTRAL_Q), (0, NEUTRAL_Q)]  # throttle, then steering
    assert line.data()[-8:] == bytes((0x84, 1, 0x70, 0x2E, 0x84, 0, 0x70, 0x2E))  # the last bytes on the wire
    store = EpisodeStore.open(tmp_path / "store")
    (ep,) = store.episode_ids()
    ended = "terminated (SIGTERM)" if how == signal.SIGTERM else "interrupted (Ctrl-C)"
    assert store.meta(ep)["ended_by"] == ended and store.meta(ep)["n_frames"] >= 3
    assert len(store.frames(ep)) == store.meta(ep)["n_frames"] == len(store.table(ep, "robot"))
    assert "heavy modules loaded: []" in err
