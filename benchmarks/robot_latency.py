"""The car's drive loop, timed: capture-to-command latency and tick jitter, p50 and p99, over a pty.

``crowdpilot drive``'s own path (robot.session.drive: the watchdog, the transmitter-less expert, the
recorder) drives a Maestro on a pseudo-terminal from three synthetic 30 fps cameras (frames stamped
when due, as V4L2 stamps them) with an ONNX policy, for ``--seconds``; the latency is from the
centre frame's capture to the command's bytes written, the jitter the tick's distance from the
10 Hz schedule; the policy's own inference time is timed beside them. Goals (issue 26): latency p99
under 30 ms, jitter p99 under 5 ms, with the default policy on 2 cores.

    python benchmarks/robot_latency.py [--policy P.onnx] [--seconds 20] [--threads 1] [--stall-s 0.15]

Without ``--policy`` the policy the project trains and ships is exported to ONNX first, through
the project's own export path (``crowdpilot.policy.export.export_onnx``): the experiment's
configuration (``ExperimentConfig().policy``: ResNet-18, 64x48 frames, 8 rows cropped, the campus
stem; its untrained heads time the same as trained ones). Exporting needs PyTorch; the drive does not.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import threading
import time
import tty
from pathlib import Path

import numpy as np


class Camera:
    """A camera backend (robot.cameras.Capture): frame k due at start + offset + k / 30, stamped then."""

    def __init__(self, name: str, start_s: float, offset_s: float, width: int, height: int):
        self.name, self.start_s, self.offset_s, self.index = name, start_s, offset_s, 0
        self.image = np.random.default_rng(len(name)).integers(0, 256, (height, width, 3), dtype=np.uint8)

    def read(self):
        due = self.start_s + self.offset_s + self.index / 30
        time.sleep(max(0.0, due - time.monotonic()))
        self.index += 1
        return self.image, due

    def close(self) -> None:
        pass


def default_policy(folder: Path) -> Path:
    """The experiment's policy (what ``crowdpilot demo`` trains and ``crowdpilot export`` ships) as ONNX."""
    from crowdpilot.experiment import ExperimentConfig
    from crowdpilot.policy.export import export_onnx
    from crowdpilot.policy.model import HierarchicalPolicy

    print("exporting the experiment's policy to ONNX (PyTorch's exporter: a minute or two)")
    return export_onnx(HierarchicalPolicy(ExperimentConfig().policy).eval(), folder / "experiment.onnx")


def describe(info) -> str:
    """What the policy is, from its ONNX metadata: backbone, input size, crop, stem."""
    cfg = info.config or {}
    what = [f"{info.image_width}x{info.image_height}"]
    for key, say in (("backbone", "{}"), ("crop_top", "crop_top {}"), ("weights", "stem {}")):
        if cfg.get(key) is not None:
            what.append(say.format(cfg[key]))
    return ", ".join(what)


def percentiles(values_ms: list[float]) -> str:
    v = np.asarray(values_ms)
    return f"p50 {np.percentile(v, 50):6.2f} ms  p99 {np.percentile(v, 99):6.2f} ms  max {v.max():6.2f} ms"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", type=Path, help="an ONNX export (default: the experiment's policy, exported)")
    parser.add_argument("--keep", type=Path, help="save the experiment policy's export here, for --policy")
    parser.add_argument("--seconds", type=float, default=20.0, help="how long to drive (s)")
    parser.add_argument("--threads", type=int, default=1, help="ONNX Runtime's intra-op threads")
    parser.add_argument("--stall-s", type=float, default=0.15, help="the watchdog's stall timeout (s, at most 0.19)")
    args = parser.parse_args()

    from crowdpilot.policy.onnx import load_onnx_policy
    from crowdpilot.robot import cameras
    from crowdpilot.robot.calibration import CarCalibration
    from crowdpilot.robot.config import ActuatorConfig, RobotConfig, WatchdogConfig
    from crowdpilot.robot.session import DriveOptions, drive

    with tempfile.TemporaryDirectory() as tmp:
        policy = args.policy or default_policy(Path(tmp))
        if args.keep is not None and args.policy is None:
            import shutil

            shutil.copy(policy, args.keep)
        _, info = load_onnx_policy(policy)
        master, slave = os.openpty()
        tty.setraw(slave)
        received = bytearray()
        def read() -> None:  # the Maestro's side: each Get Errors (0xA1) answered with no errors
            while True:
                data = os.read(master, 4096)
                received.extend(data)
                for _ in range(data.count(0xA1)):
                    os.write(master, b"\x00\x00")

        threading.Thread(target=read, daemon=True).start()
        offsets = {"left": 0.0, "center": 0.004, "right": 0.011}
        opened: list[float] = []  # the rig's start: when the first camera opens

        def open_capture(name, source, w, h, fps):
            opened.append(opened[0] if opened else time.monotonic())
            return Camera(name, opened[0], offsets[name], info.image_width, info.image_height)

        cameras.open_capture = open_capture
        robot = RobotConfig(CarCalibration(), ActuatorConfig("maestro", os.ttyname(slave)),
                            watchdog=WatchdogConfig(stall_s=args.stall_s))
        inference: list[float] = []

        def timed(learner):
            def decide(frame, subtask):
                t0 = time.perf_counter()
                out = learner(frame, subtask)
                inference.append((time.perf_counter() - t0) * 1000)
                return out
            return decide

        read_end, _ = os.pipe()  # no e-stop: a stdin that never speaks
        with os.fdopen(read_end) as quiet:
            opts = DriveOptions(seconds=args.seconds, threads=args.threads)
            (summary,) = drive(robot, policy, Path(tmp) / "store", opts, log=lambda _: None, stdin=quiet,
                               wrap_learner=timed)
        from crowdpilot.data.store import EpisodeStore

        store = EpisodeStore.open(Path(tmp) / "store")
        rows = store.table(summary["episode"], "robot").to_pydict()
    latency = [x * 1000 for x in rows["latency_s"]]
    frame_age = [(x - c) * 1000 for x, c in zip(rows["latency_s"], rows["compute_s"], strict=True)]
    compute = [x * 1000 for x in rows["compute_s"]]
    jitter = [abs(x) * 1000 for x in rows["jitter_s"][1:]]
    skew = [x * 1000 for x in rows["skew_s"]]
    load = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    print(f"policy {policy.name} ({describe(info)}), {len(latency)} steps at 10 Hz, {args.threads} ONNX Runtime "
          f"thread(s), {os.cpu_count()} cores, load average {load}; ended by {summary['ended_by']}")
    print(f"capture -> command  {percentiles(latency)}   (goal: p99 < 30 ms)")
    print(f"tick jitter         {percentiles(jitter)}   (goal: p99 < 5 ms)")
    print(f"  capture -> tick   {percentiles(frame_age)}   (the frame's age when the tick has it)")
    print(f"  tick -> command   {percentiles(compute)}   (policy, expert, recorder, the write)")
    print(f"policy inference    {percentiles(inference[1:])}")
    print(f"camera skew         {percentiles(skew)}")
    print(f"bytes on the Maestro's line: {len(received)} ({received.count(0x84) // 2} commands, "
          f"{received.count(0xA1)} Get Errors)")


if __name__ == "__main__":
    main()
