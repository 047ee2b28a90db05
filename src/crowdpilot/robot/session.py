"""``crowdpilot drive``: a policy drives the car (or the simulator through the car's actuators), a
person at the transmitter takes over, and each episode is recorded for ``crowdpilot dagger``.

Everything is the project's one drive loop (:func:`crowdpilot.drive.loop.drive_episode`) with the
car as its world (:class:`crowdpilot.robot.world.CarWorld`), the transmitter as its intervening
expert (:class:`crowdpilot.expert.transmitter.TransmitterExpert`), LfI's labeller (the backtrack
relabels the learner's last L frames towards the person's correction) and the shared recorder.

Episodes are written with source ``lfi``, iteration ``iteration`` and, as their key, seed
``seed + 1_000_000 * iteration + k`` for the k-th episode of that iteration in the store: the key
``crowdpilot dagger`` gives episode k of an iteration, so ``crowdpilot dagger STORE --init P0 --out
RUN --iterations I --episodes K`` finds iteration I's K episodes stored and trains on them without
driving any in the simulator (docs/robot.md, "Retraining on the car's episodes").

The terminal is a control too (:class:`TerminalControls`): ``1``-``4`` and Enter name a sub-task
(path following, confronting, pedestrian following, crossing: the meta-controller is wrong); any
other line (Enter alone) is the e-stop. Every way out commands neutral first.
"""

from __future__ import annotations

import contextlib
import math
import os
import select
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from crowdpilot import seeds
from crowdpilot.errors import CheckpointError, CrowdpilotError
from crowdpilot.labels import SubTask
from crowdpilot.robot.config import RobotConfig
from crowdpilot.robot.watchdog import Cause, Watchdog


@dataclass(frozen=True)
class DriveOptions:
    """What ``crowdpilot drive`` was asked (seconds, steps at 10 Hz)."""

    world: str = "car"  # "car": its cameras; "sim": the simulator's cameras, the car's actuators
    episodes: int = 1
    seconds: float = 60.0  # per episode; 0: until Ctrl-C, the e-stop or a watchdog trip
    iteration: int = 1
    seed: int = 0
    takeover: str = "return"  # "return": the policy drives on after the person hands back; "restart"
    backtrack_length: int = 10
    scenario: str = "mixed"  # --world sim
    region: str = "train"
    pedestrians: int = 12
    threads: int = 1  # ONNX Runtime's intra-op threads

    def __post_init__(self) -> None:
        checks = ((self.world in ("car", "sim"), "--world", self.world, "car or sim"),
                  (self.episodes >= 1, "--episodes", self.episodes, "at least 1"),
                  (math.isfinite(self.seconds) and self.seconds >= 0, "--seconds", self.seconds, "at least 0"),
                  (self.iteration >= 1, "--iteration", self.iteration, "at least 1 (0 is the demonstrations')"),
                  (self.seed >= 0, "--seed", self.seed, "a non-negative integer"),
                  (self.takeover in ("return", "restart"), "--takeover", self.takeover, "return or restart"),
                  (self.backtrack_length >= 1, "--backtrack-length", self.backtrack_length, "at least 1"),
                  (self.threads >= 1, "--threads", self.threads, "at least 1"))
        for ok, option, value, want in checks:
            if not ok:
                raise CrowdpilotError(f"{option} {value}: {want}")


def load_policy(path: str | Path, threads: int = 1):
    """(learner, (width, height)) of an ONNX export (torch-free) or a checkpoint (needs PyTorch)."""
    path = Path(path)
    if path.suffix == ".onnx":
        from crowdpilot.policy.onnx import load_onnx_policy

        policy, info = load_onnx_policy(path, threads)
        return policy, (info.image_width, info.image_height)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such policy checkpoint or ONNX file")
    try:
        import torch  # noqa: F401
    except ImportError:
        raise CheckpointError(f"{path}: a checkpoint needs PyTorch, which this install lacks; export it on a "
                              "machine with PyTorch (`crowdpilot export CKPT --out policy.onnx`) and drive "
                              "with the .onnx") from None
    from crowdpilot.policy.runtime import load_driver

    learner, cfg = load_driver(path, "onnx")
    return learner, (cfg.image_width, cfg.image_height)


class TerminalControls:
    """Lines on ``stream`` (stdin): ``1``-``4`` name a sub-task through ``on_name``; any other line
    calls ``on_stop`` (the e-stop); the end of input does nothing. A stream with a file descriptor
    is read with ``os.read`` under ``select``, never through its buffer, so that leaving (``close``)
    or the interpreter's exit never waits on a thread blocked in ``readline``."""

    def __init__(self, stream, on_name: Callable[[SubTask], None], on_stop: Callable[[], None]):
        self.stream, self.on_name, self.on_stop = stream, on_name, on_stop
        self._stop = threading.Event()
        try:
            self._fd: int | None = stream.fileno()
        except (AttributeError, OSError, ValueError):  # a StringIO (a test's), or a closed stdin
            self._fd = None
        threading.Thread(target=self._run, name="crowdpilot-terminal", daemon=True).start()

    def _line(self, text: str) -> None:
        text = text.strip()
        if text in ("1", "2", "3", "4"):
            self.on_name(SubTask(int(text) - 1))
        else:
            self.on_stop()

    def _run(self) -> None:
        if self._fd is None:
            try:
                for line in iter(self.stream.readline, ""):
                    if self._stop.is_set():
                        return
                    self._line(line)
            except (OSError, ValueError):  # a stdin that cannot be read (closed, or a test runner's)
                pass
            return
        pending = b""
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self._fd], [], [], 0.1)
                data = os.read(self._fd, 1024) if ready else None
            except (OSError, ValueError):
                return
            if data == b"":
                return  # the end of input
            pending += data or b""
            while b"\n" in pending:
                line, pending = pending.split(b"\n", 1)
                self._line(line.decode("utf-8", "replace"))

    def close(self) -> None:
        self._stop.set()


def _open_actuator(robot: RobotConfig):
    cal, part = robot.calibration, robot.actuator
    if part.driver == "bridge":
        from crowdpilot.robot.bridge import Bridge

        return Bridge.open(part.port, cal)
    from crowdpilot.robot.maestro import Maestro

    return Maestro.open(part.port, cal, poll_every=1)  # its link checked by a Get Errors with every command


def _sim_env(opts: DriveOptions, size: tuple[int, int]):
    from crowdpilot.sim.env import CampusEnv
    from crowdpilot.sim.scenarios import ScenarioConfig
    from crowdpilot.sim.scene import CameraRig
    from crowdpilot.sim.world import WorldConfig

    world = WorldConfig(scenario=ScenarioConfig(n_background=opts.pedestrians))
    return CampusEnv(scenario=opts.scenario, region=opts.region, camera=CameraRig(width=size[0], height=size[1]),
                     world=world)


class _Current:
    """The episode's watchdog, for the terminal's e-stop (a new one each episode)."""

    def __init__(self):
        self.watchdog: Watchdog | None = None
        self.stopped = False

    def stop(self) -> None:
        self.stopped = True
        if self.watchdog is not None:
            self.watchdog.trip(Cause.ESTOP, "e-stop from the terminal")


def drive(robot: RobotConfig, policy_path: str | Path, store_path: str | Path | None,
          opts: DriveOptions = DriveOptions(), log: Callable[[str], None] = print, stdin=None,
          say: Callable[[str], None] | None = None, wrap_learner: Callable | None = None) -> list[dict]:
    """Drive ``opts.episodes`` episodes; returns one summary per episode (see the module docstring).
    ``stdin``: the terminal's controls (sys.stdin); ``say``: where the watchdog says a trip (stderr);
    ``wrap_learner``: wraps the loaded policy (a benchmark's timer, a test's hook)."""
    from crowdpilot.drive.loop import drive_episode
    from crowdpilot.drive.recorder import EpisodeRecorder
    from crowdpilot.expert.transmitter import SilentExpert, TransmitterExpert
    from crowdpilot.learning.backtrack import WEIGHTS
    from crowdpilot.learning.methods import MethodSettings, get_method
    from crowdpilot.robot.failsafe import neutral_on_exit
    from crowdpilot.robot.world import CameraSource, CarWorld, SimSource

    learner, size = load_policy(policy_path, opts.threads)
    learner(np.zeros((size[1], size[0], 3), np.uint8), None)  # the first run is slow: not under the watchdog
    if wrap_learner is not None:
        learner = wrap_learner(learner)
    store = None
    if store_path is not None:
        from crowdpilot.data.store import EpisodeStore

        store = EpisodeStore.create(store_path, width=size[0], height=size[1], fps=10)
    summaries: list[dict] = []
    current = _Current()
    with contextlib.ExitStack() as stack:
        actuator = _open_actuator(robot)
        stack.callback(actuator.close)
        stack.enter_context(neutral_on_exit(actuator))
        bridge = actuator if robot.actuator.driver == "bridge" else None
        expert = TransmitterExpert(bridge, robot.takeover.stick_us) if bridge is not None else SilentExpert()
        if opts.world == "sim":
            env = _sim_env(opts, size)
            stack.callback(env.close)
            source, cameras = SimSource(env), None
        else:
            from crowdpilot.robot.cameras import open_cameras

            c = robot.cameras
            cameras = stack.enter_context(open_cameras(c.sources, (c.capture_width, c.capture_height), c.fps, size))
            source = CameraSource(cameras, c.timeout_s, c.fps)
        terminal = TerminalControls(stdin if stdin is not None else sys.stdin, expert.name, current.stop)
        stack.callback(terminal.close)
        method = get_method("lfi")
        settings = MethodSettings(backtrack_length=opts.backtrack_length, weight=WEIGHTS["linear"],
                                  takeover=opts.takeover, correction_ticks=expert.correction_ticks)
        max_steps = round(opts.seconds / 0.1) or None
        done_before = 0
        terminated: SystemExit | None = None
        if store is not None:
            done_before = sum(1 for e in store.episode_ids() if store.meta(e).get("source") == method.source.value
                              and store.meta(e).get("iteration") == opts.iteration)
        for k in range(opts.episodes):
            if current.stopped:
                break
            dog = Watchdog([actuator], stall_s=robot.watchdog.stall_s, **({"say": say} if say else {}))
            dog.watch_actuator_links(robot.watchdog.link_timeout_s)
            if cameras is not None:
                cameras.watch(dog, robot.cameras.timeout_s)
            current.watchdog = dog
            world = CarWorld(source, dog, max_steps=max_steps, bridge=bridge)
            rec = EpisodeRecorder(method.labeller(settings))
            key = seeds.iteration_episode(opts.seed, opts.iteration, done_before + k)  # dagger's episode key
            interrupted = ""
            final: dict[str, Any] = {}
            try:
                final = drive_episode(world, key, expert, learner, method.arbiter(settings, opts.iteration), rec,
                                      options={"scenario": opts.scenario} if opts.world == "sim" else None)
            except KeyboardInterrupt:
                interrupted = "interrupted (Ctrl-C)"  # neutral went out from the signal handler
            except SystemExit as exc:  # SIGTERM (neutral_on_exit): the episode so far is kept, then the exit
                interrupted, terminated = "terminated (SIGTERM)", exc
            finally:
                world.close()
            actuator.neutral()  # between episodes, and after the last
            summary = _summary(k, key, rec, world, final, interrupted)
            if store is not None and rec.frames:
                summary["episode"] = _write(store, rec, world, summary, method.source.value, opts, robot)
            summaries.append(summary)
            log(_line(summary))
            if terminated is not None:
                log(f"{summary.get('episode', 'no episode')} kept; exiting on SIGTERM")
                raise terminated
            if interrupted or dog.tripped is not None:
                break
    return summaries


def _summary(k: int, key: int, rec, world, final: dict, interrupted: str) -> dict:
    from crowdpilot.robot.world import timing_summary

    ended = (interrupted or world.ended_by
             or ("the person handed back" if final.get("ended_by_takeover") else "time limit"))
    return {"index": k, "seed": key, "frames": len(rec.frames),
            "interventions": sum(f.intervention for f in rec.frames), "ended_by": ended,
            "outcome": final.get("outcome"), "timing": timing_summary(world.steps[:len(rec.frames)])}


def _line(s: dict) -> str:
    t = s["timing"]
    timing = (f"latency p50 {t['latency_p50_ms']:.1f} ms p99 {t['latency_p99_ms']:.1f} ms, jitter p99 "
              f"{t['jitter_p99_ms']:.1f} ms, skew p99 {t['skew_p99_ms']:.1f} ms") if t.get("steps") else "no steps"
    return (f"episode {s['index']} (key {s['seed']}): {s['frames']} frames, {s['interventions']} takeovers, "
            f"ended by {s['ended_by']}; {timing}")


def _write(store, rec, world, summary: dict, source: str, opts: DriveOptions, robot: RobotConfig) -> str:
    from crowdpilot.data.store import CAMERAS

    n = len(rec.frames)
    # a frame whose command never went out (Ctrl-C in between) has no timing: the episode ends before it
    rows = [{"frame_index": i, **world.steps[i]} for i in range(min(n, len(world.steps)))]
    scenario = opts.scenario if opts.world == "sim" else "car"
    with store.writer(source=source, iteration=opts.iteration, seed=summary["seed"], scenario=scenario,
                      world=opts.world, car=Path(robot.path).name, expert="transmitter") as w:
        for i in range(len(rows)):
            w.add(rec.frames[i], {c: rec.images[i][c] for c in CAMERAS})
        w.add_table("robot", rows)
        return w.commit(region=opts.region if opts.world == "sim" else "car", outcome=summary["outcome"],
                        interventions=sum(f.intervention for f in rec.frames[:len(rows)]),
                        ended_by=summary["ended_by"], ended_by_takeover=summary["ended_by"] == "the person handed back",
                        method="lfi", timing=summary["timing"])
