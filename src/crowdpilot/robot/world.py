"""The car as the drive loop's world: frames in, commands out, at 10 Hz, under the watchdog.

:class:`CarWorld` meets the environment API the one drive loop (:func:`crowdpilot.drive.loop.drive_steps`)
drives, so the simulator and the car share the loop, the experts and the recorder. Each ``step``:

1. the action goes to the actuators through the watchdog (:class:`crowdpilot.robot.watchdog.Watchdog`;
   a non-finite action or a failed write stops the car there);
2. the world is handed it (:meth:`FrameSource.apply`; the real world moves by itself);
3. it waits for the next tick of the 10 Hz schedule and reads the frames (the simulator steps
   then, and renders). On the car the tick is locked to the centre camera: it takes the centre's
   first frame captured from half a frame interval before the scheduled tick on, waiting for it
   until a deadline the watchdog is told (:meth:`Watchdog.expect`: the camera's timeout, at most
   the stall timeout; missed, it is a ``camera`` trip), and the next tick is that frame's capture
   plus the period. So the policy never sees a frame up to a frame interval (33 ms at 30 fps) old,
   and the schedule follows the camera's own clock (jitter: the tick against it).

The observation is the simulator's: ``left``, ``center``, ``right`` (RGB uint8 at the policy's size)
and ``speed`` (the car has no speedometer: the speed last commanded). ``info`` has ``t_s`` (the
tick, seconds since the episode's start) and ``stamps`` (each camera's capture time on the same
clock), which the recorder stores per frame (``t_left_s``, ...). :attr:`CarWorld.steps` keeps one
row per step for the episode's ``robot.parquet``: the capture-to-command latency (the centre
frame's capture to the command written), the compute time, the tick's jitter against the schedule,
the cameras' skew, the pulses sent and what the bridge reported of the transmitter.
:func:`timing_summary` gives their p50 and p99 for meta.json. An episode ends (``terminated``)
when the watchdog trips or the simulator's episode ends, and is cut (``truncated``) at ``max_steps``.

Sources: :class:`CameraSource` (the car's three cameras, :mod:`crowdpilot.robot.cameras`) and
:class:`SimSource` (the simulator's cameras as the world, for hardware in the loop: the real
actuator drivers write to their serial ports while the simulator drives).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from typing import Any, Protocol

import numpy as np

from crowdpilot.robot.cameras import CAMERAS, CameraError, no_fresh_frame
from crowdpilot.robot.watchdog import Cause, Watchdog

PERIOD_S = 0.1  # the paper's 10 Hz


class FrameSource(Protocol):
    """Where a car's frames come from. ``reset``/``read`` return (images by camera, capture times on
    ``time.monotonic``, speed m/s or None when unknown); ``read(fresh_after_s, deadline_s)`` gives a
    centre frame captured at or after ``fresh_after_s`` by ``deadline_s`` where ``lead_s`` is not
    None (a camera the tick locks to, ``lead_s`` before it), and ignores them otherwise; ``apply``
    hands it the executed action; ``ended`` names why its episode ended (the simulator's outcome)."""

    ended: str | None
    lead_s: float | None
    timeout_s: float

    def reset(self, seed: int | None, options: dict | None) -> tuple[dict[str, np.ndarray], dict[str, float],
                                                                      float | None]: ...
    def read(self, fresh_after_s: float | None = None,
             deadline_s: float | None = None) -> tuple[dict[str, np.ndarray], dict[str, float], float | None]: ...
    def apply(self, action: tuple[float, float]) -> None: ...


class CameraSource:
    """The car's cameras (:class:`crowdpilot.robot.cameras.CarCameras`), the tick locked to the
    centre one at ``fps`` (None: not locked, the newest frames at each tick)."""

    ended = None

    def __init__(self, cameras, timeout_s: float = 0.15, fps: float | None = 30.0):
        self.cameras, self.timeout_s = cameras, timeout_s
        self.lead_s = None if fps is None else 0.5 / fps  # the centre frame nearest the scheduled tick

    def reset(self, seed, options):
        return self.read()

    def read(self, fresh_after_s: float | None = None, deadline_s: float | None = None):
        frames = self.cameras.read(self.timeout_s, fresh_after_s, deadline_s)
        return frames.images, frames.stamps, None

    def apply(self, action) -> None:
        pass  # the real world moves by itself


class SimSource:
    """The simulator (a :class:`crowdpilot.sim.env.CampusEnv` rendering its cameras) as the car's
    world: the executed action is held until the next tick's read, which steps the simulator and
    renders, so a frame is stamped when it is seen, as a camera's is; its episode's end passed on."""

    lead_s = None  # rendered when read: always fresh
    timeout_s = 0.0

    def __init__(self, env):
        self.env = env
        self.ended: str | None = None
        self.info: dict[str, Any] = {}
        self._obs: dict[str, Any] = {}
        self._pending: tuple[float, float] | None = None
        self._t = 0.0

    def reset(self, seed, options):
        self._obs, self.info = self.env.reset(seed=seed, options=options)
        self._t = time.monotonic()
        self.ended, self._pending = None, None
        return self.read()

    def apply(self, action) -> None:
        self._pending = action

    def read(self, fresh_after_s: float | None = None, deadline_s: float | None = None):
        if self._pending is not None:
            self._obs, _, terminated, truncated, self.info = self.env.step(self._pending)
            self._t, self._pending = time.monotonic(), None
            if terminated or truncated:
                self.ended = str(self.info.get("outcome", "ended"))
        return ({c: self._obs[c] for c in CAMERAS}, dict.fromkeys(CAMERAS, self._t),
                float(self._obs["speed"][0]))


class CarWorld:
    """The drive loop's world on the car (see the module docstring). ``bridge``: the Arduino
    bridge whose reports of the transmitter go into each step's row (None with a Maestro)."""

    def __init__(self, source: FrameSource, watchdog: Watchdog, *, period_s: float = PERIOD_S,
                 max_steps: int | None = None, bridge=None, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep):
        self.source, self.watchdog, self.period_s, self.max_steps = source, watchdog, period_s, max_steps
        self.bridge, self.clock, self.sleep = bridge, clock, sleep
        self.steps: list[dict[str, Any]] = []
        self.ended_by: str | None = None

    # -- the environment API ------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        self.steps = []
        self.ended_by = None
        images, stamps, speed = self.source.reset(seed, options)
        self._t0 = self.clock()
        self._tick_s = self._t0
        self._lead = getattr(self.source, "lead_s", None)
        self._next_tick = (self._t0 if self._lead is None else stamps["center"]) + self.period_s
        self._speed = 0.0
        self._jitter = 0.0
        self.watchdog.start()  # armed once the first frames are in: the stall and camera timers count from here
        return self._observe(images, stamps, speed)

    def step(self, action: Sequence[float]):
        steer, speed = float(action[0]), float(action[1])
        frames_stamps = self._stamps
        self.watchdog.command(steer, speed)
        sent = self.clock()
        row = {"t_s": self._tick_s - self._t0, "latency_s": sent - frames_stamps["center"],
               "compute_s": sent - self._tick_s, "jitter_s": self._jitter, "skew_s": self._skew,
               **self._pulses(), **self._transmitter()}
        self.steps.append(row)
        if self.watchdog.tripped is None and all(map(math.isfinite, (steer, speed))):
            self.source.apply((steer, speed))
            self._speed = speed
        lead = self._lead or 0.0
        wait = self._next_tick - lead - self.clock()
        if wait > 0:
            self.sleep(wait)
        elif wait < -self.period_s:  # more than a step late: keep the rate from here, not a burst
            self._next_tick = self.clock()
        trip = self.watchdog.tripped
        if trip is not None:  # no more frames read: the episode ends on the step it stopped
            self.ended_by = trip.line
            obs, info = self._last
            return obs, 0.0, True, False, info
        try:
            images, stamps, speed_read = self._read()
        except CameraError as exc:  # a camera that failed between the watchdog's polls: the same stop
            self.ended_by = self.watchdog.trip(Cause.CAMERA, str(exc)).line
            obs, info = self._last
            return obs, 0.0, True, False, info
        self._tick_s = self.clock()
        self._jitter = self._tick_s - self._next_tick
        # locked: the schedule follows the camera's capture times, so it never drifts off its frames
        self._next_tick = (self._next_tick if self._lead is None else stamps["center"]) + self.period_s
        obs, info = self._observe(images, stamps, speed_read)
        if self.source.ended:
            self.ended_by = self.source.ended
            return obs, 0.0, True, False, info
        truncated = self.max_steps is not None and len(self.steps) >= self.max_steps
        return obs, 0.0, False, truncated, info

    def close(self) -> None:
        self.watchdog.stop()

    # -- helpers ------------------------------------------------------------------------------------
    def _read(self):
        """This tick's frames: the newest, or (locked) the centre's first from ``lead`` before the tick."""
        if self._lead is None:
            return self.source.read()
        after = self._next_tick - self._lead
        deadline = min(self._next_tick + self.source.timeout_s, self.watchdog.stall_deadline())
        self.watchdog.expect(deadline, Cause.CAMERA, no_fresh_frame("center", deadline - after))
        try:
            return self.source.read(after, deadline)
        finally:
            self.watchdog.met()

    def _observe(self, images: dict[str, np.ndarray], stamps: dict[str, float], speed: float | None):
        self._stamps = stamps
        self._skew = max(stamps.values()) - min(stamps.values())
        obs = {**images, "speed": np.array([self._speed if speed is None else speed], np.float32)}
        info = {"t_s": self._tick_s - self._t0, "stamps": {c: t - self._t0 for c, t in stamps.items()},
                "skew_s": self._skew}
        info.update(getattr(self.source, "info", {}) or {})
        info.pop("state", None)  # the car's frames are recorded as the car's, without privileged state
        self._last = (obs, info)
        return obs, info

    def _pulses(self) -> dict[str, float]:
        sent = [a.last_us for a in self.watchdog.actuators if getattr(a, "last_us", None) is not None]
        steer_us, throttle_us = sent[0] if sent else (math.nan, math.nan)
        return {"steer_us": float(steer_us), "throttle_us": float(throttle_us)}

    def _transmitter(self) -> dict[str, Any]:
        report = None if self.bridge is None else self.bridge.latest
        if report is None:
            return {"bridge_mode": "", "bridge_flags": 0, "rc_steer_us": 0, "rc_throttle_us": 0, "rc_mode_us": 0,
                    "human_steer_deg": math.nan, "human_speed_mps": math.nan}
        return {"bridge_mode": report.mode.value, "bridge_flags": int(report.flags),
                "rc_steer_us": report.rc_steer_us, "rc_throttle_us": report.rc_throttle_us,
                "rc_mode_us": report.rc_mode_us,
                "human_steer_deg": math.nan if report.human_steer_deg is None else report.human_steer_deg,
                "human_speed_mps": math.nan if report.human_speed_mps is None else report.human_speed_mps}


def timing_summary(steps: Sequence[dict[str, Any]]) -> dict[str, float | int]:
    """p50 and p99 (ms) of the steps' capture-to-command latency and tick jitter (its absolute
    value), and the cameras' skew (p50, p99, max), for an episode's meta.json."""
    out: dict[str, float | int] = {"steps": len(steps)}
    if not steps:
        return out
    for key, values in (("latency", [s["latency_s"] for s in steps]),
                        ("jitter", [abs(s["jitter_s"]) for s in steps[1:]] or [0.0]),
                        ("skew", [s["skew_s"] for s in steps])):
        v = np.asarray(values, float) * 1000.0
        out[f"{key}_p50_ms"] = round(float(np.percentile(v, 50)), 3)
        out[f"{key}_p99_ms"] = round(float(np.percentile(v, 99)), 3)
    out["skew_max_ms"] = round(1000.0 * max(s["skew_s"] for s in steps), 3)
    return out
