"""The car as the drive loop's world: each tick locked to the centre camera's next fresh frame (not
a stale one up to a frame interval old), and a centre camera that stops giving frames tripping the
watchdog at the tick's deadline as a camera fault, with neutral on a pseudo-terminal."""

from __future__ import annotations

import threading

import pytest
from robot_fakes import NEUTRAL_Q, PtyLine, SyntheticCapture
from test_watchdog import CAL

from crowdpilot.robot.cameras import CarCameras, GrabbedCamera
from crowdpilot.robot.maestro import Maestro
from crowdpilot.robot.watchdog import Watchdog
from crowdpilot.robot.world import CameraSource, CarWorld

pytest.importorskip("serial")  # the robot extra (in dev)

OFFSETS = {"left": 0.0, "center": 0.004, "right": 0.011}


class FreezingCapture(SyntheticCapture):
    """A synthetic camera that, after ``frames`` frames, hangs (no frame, no error) until closed."""

    def __init__(self, *args, frozen_after: int | None = None, **kwargs):
        super().__init__(*args, **kwargs)
        self.frozen_after, self.released = frozen_after, threading.Event()

    def read(self):
        if self.frozen_after is not None and self.index >= self.frozen_after:
            self.released.wait()
            raise OSError("closed")
        return super().read()

    def close(self) -> None:
        self.released.set()
        super().close()


def run(steps: int, fps: float | None, center_frames: int | None = None, said=None):
    import time

    line = PtyLine()
    start = time.monotonic()
    rig = CarCameras({c: GrabbedCamera(FreezingCapture(c, 1, start, OFFSETS[c],
                                                       frozen_after=center_frames if c == "center" else None),
                                       32, 24) for c in OFFSETS})
    maestro = Maestro.open(line.port, CAL)
    dog = Watchdog([maestro], stall_s=0.19, say=(said if said is not None else []).append)
    world = CarWorld(CameraSource(rig, 0.15, fps), dog, max_steps=steps)
    infos = []
    try:
        _, info = world.reset()
        infos.append(info)
        for _ in range(steps):
            _, _, terminated, truncated, info = world.step((0.0, 1.0))
            infos.append(info)
            if terminated or truncated:
                break
        world.close()
    finally:
        rig.close()
        maestro.link.close()
        line.close()
    return world, infos, line


def test_each_tick_takes_the_centre_cameras_next_fresh_frame_every_third_at_30_fps():
    world, infos, _ = run(8, fps=30)
    centre = [i["stamps"]["center"] for i in infos]
    # one frame in three, 100 ms apart to the microsecond: the schedule follows the camera's clock
    assert all(abs(b - a - 0.1) < 1e-6 for a, b in zip(centre, centre[1:], strict=False)), centre
    # the frame is in hand as it is captured, not up to 33 ms later: the command follows it at once
    ages = [s["latency_s"] for s in world.steps[1:]]
    assert all(0 <= a < 0.012 for a in ages), ages
    assert all(abs(s["jitter_s"]) < 0.012 for s in world.steps[1:]), [s["jitter_s"] for s in world.steps]


def test_a_centre_camera_that_hangs_trips_the_watchdog_as_a_camera_at_the_ticks_deadline():
    said: list[str] = []
    world, infos, line = run(8, fps=30, center_frames=10, said=said)
    # the wait ends before the stall timeout would (0.19 s after the last command), so it is named
    assert world.ended_by.startswith("neutral: camera: camera center: no fresh frame within "), world.ended_by
    assert world.ended_by.endswith(" ms of the tick") and said == [world.ended_by]
    trip, last_command = world.watchdog.tripped, world._t0 + world.steps[-1]["t_s"] + world.steps[-1]["compute_s"]
    assert trip.neutral_s - last_command < 0.19 + 0.01, (trip, last_command)
    assert len(world.steps) == 4  # frames 0, 3, 6, 9 of the centre camera; frame 12 never comes
    targets = line.maestro_targets()
    assert [q for _, _, q in targets[-2:]] == [NEUTRAL_Q, NEUTRAL_Q] and any(q == 6667 for _, _, q in targets)
