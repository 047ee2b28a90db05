"""The host's last failsafe layer: every way the program ends commands neutral first.

A drive loop wraps its work in :func:`neutral_on_exit` inside the actuators' own ``with`` blocks::

    with Bridge.open(port, cal) as bridge, neutral_on_exit(bridge):
        while True:
            bridge.command(steer_deg, speed_mps)

Leaving the block (an exception included) commands neutral; SIGTERM and SIGINT (Ctrl-C) command
neutral at once, from the signal handler, and then end the program the usual way (SystemExit with
status 128 + 15, KeyboardInterrupt), so that the ``with`` blocks around it close their ports, which
commands neutral once more: neutral is the last thing on each line. Interpreter exit is covered by
the drivers themselves (``Bridge`` registers its ``close`` with atexit). What no process can catch
(SIGKILL, a power cut, a USB cable pulled) is the board's own timeout's job (docs/robot.md).
"""

from __future__ import annotations

import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from types import FrameType
from typing import Protocol

from crowdpilot.errors import CrowdpilotError

SIGNALS = (signal.SIGTERM, signal.SIGINT)


class Neutralisable(Protocol):
    def neutral(self) -> None: ...


def command_neutral(actuators: tuple[Neutralisable, ...]) -> None:
    """``neutral()`` on each actuator; one that fails is reported on stderr and the rest still get theirs."""
    for actuator in actuators:
        try:
            actuator.neutral()
        except Exception as exc:  # a dead port must not keep the next actuator from its neutral
            print(f"crowdpilot: could not command neutral on {type(actuator).__name__}: {exc}", file=sys.stderr)


@contextmanager
def neutral_on_exit(*actuators: Neutralisable) -> Iterator[None]:
    """Within the block, SIGTERM and SIGINT command neutral on every actuator before they end the
    program, and leaving the block commands neutral; the previous signal handlers come back after it.
    Only the main thread can install signal handlers: elsewhere this is a CrowdpilotError."""
    if threading.current_thread() is not threading.main_thread():
        raise CrowdpilotError("neutral_on_exit: signal handlers can only be installed from the main thread")

    def on_signal(signum: int, frame: FrameType | None) -> None:
        command_neutral(actuators)
        if signum == signal.SIGINT:
            raise KeyboardInterrupt
        raise SystemExit(128 + signum)

    previous = {s: signal.signal(s, on_signal) for s in SIGNALS}
    try:
        yield
    finally:
        try:
            command_neutral(actuators)
        finally:
            for s, handler in previous.items():
                signal.signal(s, handler)
