"""The loop's watchdog: whatever goes wrong while the car drives, neutral within 200 ms, and why.

The drive loop sends every command through :meth:`Watchdog.command`, and a thread of the watchdog
checks every ``poll_s`` (5 ms) that

- the loop is alive: a command came within ``stall_s`` (0.15 s: one and a half steps at 10 Hz) of
  the previous one (``stall``);
- every camera it watches gave a fresh frame within its timeout (``camera``; :meth:`watch_fresh`);
- every serial link it watches is up: no read or write error, and the board's reports keep coming
  (``link``; :meth:`watch_link`; a command whose write fails trips it at once);

- a deadline the loop announced (:meth:`expect`: the tick waiting for the centre camera's next
  frame) has not passed unmet (``camera``);

and the loop trips it itself for a policy output that is no finite number (``policy``) or an
e-stop input (``e-stop``; :class:`StdinEStop`: Enter in the terminal). A trip commands neutral on
every actuator at once, from whichever thread found it, keeps every later command neutral (the
loop cannot drive on after it), records a :class:`Trip` (its cause, a one-line reason, when it was
found and when neutral went out) and says the line once (stderr). The drive loop ends its episode
on a trip. The worst case from the fault to neutral on the wire is the timeout plus one poll:
0.15 s + 5 ms for a stall or a camera, 0.1 s + 5 ms for a silent board (``tests/robot/test_watchdog.py``
reads the neutral command's bytes off a pseudo-terminal and checks the bound).

What this layer cannot do: command neutral over a link that is itself dead. Then the board's own
200 ms timeout (the bridge) or the Maestro's serial timeout and home (a USB setting:
``crowdpilot car maestro``) bring neutral; docs/robot.md lists the layers.
"""

from __future__ import annotations

import math
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import StrEnum
from typing import Protocol

from crowdpilot.robot.failsafe import command_neutral

STALL_S = 0.15  # no command for this long: the loop is stalled (1.5 steps at 10 Hz)
CAMERA_TIMEOUT_S = 0.15  # no fresh frame from a camera for this long: it is lost
LINK_TIMEOUT_S = 0.1  # no report from the bridge for this long (it reports every 20 ms): the link is lost
POLL_S = 0.005


class Cause(StrEnum):
    """Why the watchdog commanded neutral."""

    STALL = "stall"
    CAMERA = "camera"
    LINK = "link"
    POLICY = "policy"
    ESTOP = "e-stop"


@dataclass(frozen=True)
class Trip:
    """A trip: its cause, a one-line reason, the clock (s) when it was found and when neutral was sent."""

    cause: Cause
    reason: str
    found_s: float
    neutral_s: float

    @property
    def line(self) -> str:
        return f"neutral: {self.cause.value}: {self.reason}"


class Actuator(Protocol):
    """A driver the watchdog guards (``robot.maestro.Maestro``, ``robot.bridge.Bridge``)."""

    def command(self, steer_deg: float, speed_mps: float) -> tuple: ...
    def neutral(self) -> None: ...


# a check: given the clock now, a (cause, reason) when something is wrong, else None
Check = Callable[[float], "tuple[Cause, str] | None"]


def _say(line: str) -> None:
    print(f"crowdpilot: {line}", file=sys.stderr, flush=True)


class Watchdog:
    """Guards ``actuators`` (see the module docstring). Use it as a context manager around the
    episode (``with Watchdog(...) as dog``); ``start()`` arms it (the stall and freshness timers
    count from then), ``stop()`` ends its thread and commands nothing."""

    def __init__(self, actuators: Sequence[Actuator], *, stall_s: float = STALL_S, poll_s: float = POLL_S,
                 clock: Callable[[], float] = time.monotonic, say: Callable[[str], None] = _say):
        self.actuators = tuple(actuators)
        self.stall_s, self.poll_s, self.clock, self.say = stall_s, poll_s, clock, say
        self._checks: list[Check] = []
        self._io = threading.Lock()  # one writer at a time: a command or the watchdog's neutral
        self._trip: Trip | None = None
        self._last_command_s: float | None = None
        self._armed_s = clock()
        self._expected: tuple[float, Cause, str] | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # -- what it watches ---------------------------------------------------------------------------
    def add_check(self, check: Check) -> None:
        self._checks.append(check)

    def watch_fresh(self, name: str, newest_s: Callable[[], float | None], timeout_s: float = CAMERA_TIMEOUT_S,
                    cause: Cause = Cause.CAMERA, thing: str = "frame") -> None:
        """Trip when ``newest_s()`` (the clock time of the newest ``thing``, None before the first)
        is older than ``timeout_s``; before the first, counted from :meth:`start`."""
        def check(now: float) -> tuple[Cause, str] | None:
            newest = newest_s()
            since = newest if newest is not None else self._armed_s
            if now - since > timeout_s:
                what = f"no {thing} since the start" if newest is None else f"no fresh {thing}"
                return cause, f"{name}: {what} for {now - since:.3f} s (timeout {timeout_s:g} s)"
            return None
        self.add_check(check)

    def watch_link(self, name: str, failure: Callable[[], str | None],
                   newest_s: Callable[[], float | None] | None = None, timeout_s: float = LINK_TIMEOUT_S,
                   thing: str = "reply") -> None:
        """Trip when ``failure()`` names a read or write error, or ``newest_s()`` (the newest reply
        from the device) is older than ``timeout_s``."""
        def check(now: float) -> tuple[Cause, str] | None:
            why = failure()
            if why:
                return Cause.LINK, f"{name}: the serial link failed ({why})"
            return None
        self.add_check(check)
        if newest_s is not None:
            self.watch_fresh(name, newest_s, timeout_s, Cause.LINK, thing=thing)

    def watch_actuator_links(self, timeout_s: float = LINK_TIMEOUT_S) -> None:
        """:meth:`watch_link` on every actuator that reports its link (the bridge: its ``failure``
        and its newest report); a Maestro answers only when asked: its answers to the Get Errors its
        commands send (``link_problem``)."""
        for actuator in self.actuators:
            if hasattr(actuator, "link_problem"):
                name = f"the Maestro on {getattr(actuator, 'port', '?')}"
                self.add_check(lambda now, a=actuator, name=name: (
                    None if (why := a.link_problem(now)) is None else (Cause.LINK, f"{name}: {why}")))
                continue
            if hasattr(actuator, "failure") and hasattr(actuator, "latest"):
                def newest(a=actuator) -> float | None:
                    report = a.latest
                    return None if report is None else report.received_s
                self.watch_link(f"the bridge on {getattr(actuator, 'port', '?')}", lambda a=actuator: a.failure,
                                newest, timeout_s, thing="report")

    # -- the loop's side ---------------------------------------------------------------------------
    @property
    def tripped(self) -> Trip | None:
        return self._trip

    def stall_deadline(self) -> float:
        """When the stall check will trip if no command comes (the clock's seconds)."""
        last = self._last_command_s if self._last_command_s is not None else self._armed_s
        return last + self.stall_s

    def expect(self, deadline_s: float, cause: Cause, reason: str) -> float:
        """The loop waits for something until ``deadline_s``, clamped to the stall deadline (returned):
        unmet (:meth:`met` not called) by then, the watchdog trips with ``cause`` and ``reason``, not as a stall."""
        deadline_s = min(deadline_s, self.stall_deadline())
        self._expected = (deadline_s, Cause(cause), reason)
        return deadline_s

    def met(self) -> None:
        """What :meth:`expect` announced came."""
        self._expected = None

    def command(self, steer_deg: float, speed_mps: float) -> bool:
        """Send an action to every actuator and count it as the loop's sign of life; False (and
        neutral) once tripped. A non-finite action trips it (``policy``); a failed write, ``link``."""
        if not (math.isfinite(steer_deg) and math.isfinite(speed_mps)):
            self.trip(Cause.POLICY, f"the policy gave steering {steer_deg} deg, speed {speed_mps} m/s")
            return False
        with self._io:
            if self._trip is not None:
                return False
            for actuator in self.actuators:
                try:
                    actuator.command(steer_deg, speed_mps)
                except Exception as exc:  # a pulled cable, a full buffer: the others go neutral now
                    failed = f"{type(actuator).__name__}: the serial link failed ({exc})"
                    break
            else:
                self._last_command_s = self.clock()
                return True
        self.trip(Cause.LINK, failed)
        return False

    def trip(self, cause: Cause, reason: str) -> Trip:
        """Neutral on every actuator now, and every later command neutral; the first trip is kept
        (and said) and returned, later ones change nothing."""
        found = self.clock()
        got = self._io.acquire(timeout=0.05)  # a command in flight finishes first (it takes < 1 ms)
        try:
            if self._trip is not None:
                return self._trip
            command_neutral(self.actuators)
            self._trip = Trip(Cause(cause), reason, found, self.clock())
        finally:
            if got:
                self._io.release()
        self.say(self._trip.line)
        return self._trip

    # -- the thread --------------------------------------------------------------------------------
    def start(self) -> Watchdog:
        self._armed_s = self.clock()
        self._last_command_s = None
        self._expected = None
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="crowdpilot-watchdog", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.wait(self.poll_s) and self._trip is None:
            now = self._expected_check(self.clock())
            if now is None:
                return
            last = self._last_command_s if self._last_command_s is not None else self._armed_s
            if now - last > self.stall_s:
                what = "no command since the start" if self._last_command_s is None else "no command"
                self.trip(Cause.STALL, f"the loop stalled: {what} for {now - last:.3f} s (timeout {self.stall_s:g} s)")
                return
            for check in self._checks:
                try:
                    problem = check(now)
                except Exception as exc:  # a check that breaks is itself a reason to stop
                    problem = Cause.LINK, f"a watchdog check failed ({type(exc).__name__}: {exc})"
                if problem is not None:
                    self.trip(*problem)
                    return

    def _expected_check(self, now: float) -> float | None:
        expected = self._expected
        if expected is not None and now > expected[0]:
            self.trip(expected[1], expected[2])
            return None
        return now

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=1.0)
        self._thread = None

    def __enter__(self) -> Watchdog:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


class StdinEStop:
    """An e-stop in the terminal: a line on stdin (Enter) trips ``watchdog``; end of input does not.

    A daemon thread reads ``stream`` (stdin); it stays blocked in ``readline`` until a line comes,
    which is harmless (it never writes)."""

    def __init__(self, watchdog: Watchdog, stream=None):
        self.watchdog = watchdog
        self.stream = stream if stream is not None else sys.stdin
        self._thread = threading.Thread(target=self._run, name="crowdpilot-estop", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            line = self.stream.readline()
        except (OSError, ValueError):  # stdin closed or not readable: no e-stop from it
            return
        if line:
            self.watchdog.trip(Cause.ESTOP, "Enter pressed in the terminal")
