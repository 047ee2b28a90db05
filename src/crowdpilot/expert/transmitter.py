"""The person with the car's RC transmitter as the intervening expert, through the Arduino bridge.

The bridge reports the transmitter's pulses every 20 ms (:class:`crowdpilot.robot.bridge.BridgeReport`).
The person holds control at a step when

- the board says the transmitter drives: its mode switch in manual (``M``), or a stick deflected in
  auto (``T``, the board's own 150 us band: it passes the transmitter through by itself), or
- a stick is further than ``stick_us`` from its neutral pulse (``[takeover]`` in the car config; a
  band narrower than the board's takes over sooner, from the host's side),

and the action is the transmitter's, through the calibration (steering degrees, forward speed). A
takeover's first step is already the person's correction (a stick, not a ramping key), so
``correction_ticks`` is 1. While the receiver is lost the person holds nothing (the board is in
failsafe, neutral). A sub-task is named from the terminal (:meth:`name`; ``crowdpilot drive``
reads ``1``-``4`` and Enter), and said at the next step only.
"""

from __future__ import annotations

import threading

from crowdpilot.expert.contract import ExpertInput, ExpertView
from crowdpilot.labels import SubTask


class _TerminalNaming:
    """A sub-task named from the terminal's thread (:meth:`name`), said at the next poll only."""

    correction_ticks = 1

    def __init__(self):
        self._named: SubTask | None = None
        self._lock = threading.Lock()

    def reset(self) -> None:
        with self._lock:
            self._named = None

    def name(self, subtask: SubTask) -> None:
        """The person says the meta-controller is wrong and names ``subtask`` (said at the next poll)."""
        with self._lock:
            self._named = SubTask(subtask)

    def _take_named(self) -> SubTask | None:
        with self._lock:
            named, self._named = self._named, None
            return named


class TransmitterExpert(_TerminalNaming):
    """The intervening expert of a person at the transmitter (see the module docstring)."""

    def __init__(self, bridge, stick_us: float = 150.0):
        super().__init__()
        self.bridge = bridge
        self.cal = bridge.cal
        self.stick_us = stick_us

    def poll(self, view: ExpertView) -> ExpertInput:
        named = self._take_named()
        report = self.bridge.latest
        if report is None or report.human_steer_deg is None or report.human_speed_mps is None:
            return ExpertInput(subtask=named)  # no report or no receiver: the board is neutral by itself
        reason = ""
        if report.human_driving:
            reason = ("transmitter: the mode switch says manual" if report.mode.value == "M"
                      else "transmitter: a stick deflected past the bridge's band")
        else:
            steer_off = abs(report.rc_steer_us - self.cal.steering.neutral_us)
            throttle_off = abs(report.rc_throttle_us - self.cal.throttle.neutral_us)
            if max(steer_off, throttle_off) > self.stick_us:
                reason = (f"transmitter: a stick {max(steer_off, throttle_off):.0f} us from neutral "
                          f"(takeover.stick_us {self.stick_us:g})")
        if not reason:
            return ExpertInput(subtask=named)
        return ExpertInput(True, (report.human_steer_deg, report.human_speed_mps), named, reason)


class SilentExpert(_TerminalNaming):
    """An intervening expert that never takes over (a car without the bridge: nobody's transmitter
    is read) but names sub-tasks from the terminal (:meth:`name`, said at the next poll); the
    watchdog and the e-stop still stop the car."""

    def poll(self, view: ExpertView) -> ExpertInput:
        return ExpertInput(subtask=self._take_named())
