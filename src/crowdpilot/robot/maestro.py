"""A Pololu Maestro USB servo controller over its compact serial protocol.

Commands (``../shared/FIELD.md``; Pololu's Maestro user's guide): Set Target ``0x84, channel,
low 7 bits, high 7 bits`` of the target in quarter-microseconds; Get Position ``0x90, channel``
(reply: 2 bytes, low first, quarter-microseconds); Get Errors ``0xA1`` (reply: 2 bytes, low first;
reading clears them); Go Home ``0xA2``. Use the Maestro's "USB Dual Port" serial mode.

Every target this driver writes passes the car's calibration again (:class:`CarCalibration`): a
channel's pulse never leaves its limits and the throttle never passes the cap, whatever a caller
asks. ``close()`` (and leaving the ``with`` block, however it is left) commands neutral first.

A Maestro speaks only when asked, so a link whose writes still succeed (a Maestro reset, unpowered
behind a hub, or in the wrong serial mode) would go unnoticed: every ``poll_every`` commands
(:meth:`command`; ``crowdpilot drive`` polls with every one, 0 turns it off) the driver also sends
Get Errors, without waiting, and :meth:`link_problem` (the watchdog's check, every 5 ms) reads the
answer as it comes; none within ``reply_timeout_s`` (50 ms; a Maestro answers in about a
millisecond over USB), or an error flag raised after the first answer, and the watchdog stops the
car (``link``).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Protocol

from crowdpilot.errors import CrowdpilotError
from crowdpilot.robot.calibration import CarCalibration

SET_TARGET, GET_POSITION, GET_ERRORS, GO_HOME = 0x84, 0x90, 0xA1, 0xA2
REPLY_TIMEOUT_S = 0.05  # a Get Errors unanswered this long: the Maestro is lost
SERIAL_TIMEOUT_PARAMETER = 6  # USB SET_PARAMETER (request 0x82): the serial timeout, in 10 ms units
ERROR_BITS = {0: "serial signal error", 1: "serial overrun error", 2: "serial buffer full",
              3: "serial CRC error", 4: "serial protocol error", 5: "serial timeout", 6: "script stack error",
              7: "script call stack error", 8: "script program counter error"}


def home_parameter(channel: int) -> int:
    """The USB parameter holding a channel's home position (servo 0's is 30, then 9 per channel)."""
    return 30 + 9 * channel


class SerialLink(Protocol):
    def write(self, data: bytes) -> int | None: ...
    def read(self, size: int = 1) -> bytes: ...
    def flush(self) -> None: ...
    def close(self) -> None: ...


class MaestroError(CrowdpilotError):
    """The Maestro did not answer as its protocol says."""


def set_target_bytes(channel: int, quarter_us: int) -> bytes:
    """The compact Set Target command for a target in quarter-microseconds."""
    return bytes((SET_TARGET, channel, quarter_us & 0x7F, (quarter_us >> 7) & 0x7F))


class Maestro:
    """Steering and throttle through a Maestro on ``link`` (a pyserial port, or anything with its
    ``read``/``write``), limited by ``calibration``. Open by device path with :meth:`open`."""

    def __init__(self, link: SerialLink, calibration: CarCalibration, poll_every: int = 0,
                 reply_timeout_s: float = REPLY_TIMEOUT_S, clock: Callable[[], float] = time.monotonic):
        self.link = link
        self.port = str(getattr(link, "port", None) or "?")
        self.cal = calibration
        self.last_us: tuple[float, float] | None = None  # the last (steering, throttle) written
        self.poll_every, self.reply_timeout_s, self.clock = poll_every, reply_timeout_s, clock
        self._commands = 0
        self._asked_s: float | None = None  # when the Get Errors now unanswered went out
        self._answer = b""
        self.replies = 0
        self.last_reply_s: float | None = None
        self.reported: list[str] = []  # error flags the Maestro raised after its first answer

    @classmethod
    def open(cls, port: str, calibration: CarCalibration, timeout_s: float = 0.1, poll_every: int = 0) -> Maestro:
        """A Maestro on serial ``port`` (a device such as ``/dev/ttyACM0``, or any pyserial URL)."""
        import serial

        try:
            link = serial.serial_for_url(port, baudrate=115200, timeout=timeout_s, write_timeout=timeout_s)
        except (serial.SerialException, ValueError) as exc:
            raise MaestroError(f"{port}: cannot open the Maestro's serial port ({exc})") from None
        return cls(link, calibration, poll_every=poll_every)

    # -- the one way pulses leave ------------------------------------------------------------
    def _write_target(self, channel: int, us: float) -> int:
        """Write one channel's target (microseconds, limited again here); returns quarter-us written."""
        cal = self.cal
        if channel == cal.steering.channel:
            us = cal.steering.clip(us)
        elif channel == cal.throttle.channel:
            us = cal.throttle_clip(us)
        else:
            raise MaestroError(f"channel {channel}: not the car's steering ({cal.steering.channel}) or throttle "
                               f"({cal.throttle.channel}) channel")
        quarter = int(round(us * 4))
        self.link.write(set_target_bytes(channel, quarter))
        return quarter

    def command(self, steer_deg: float, speed_mps: float) -> tuple[float, float]:
        """Drive: the action mapped by the calibration and written; returns the pulses (us)."""
        steer_us, throttle_us = self.cal.pulses(steer_deg, speed_mps)
        sent = self.pulses(steer_us, throttle_us)
        self._commands += 1
        if self.poll_every and self._commands % self.poll_every == 0 and self._asked_s is None:
            self._asked_s = self.clock()
            self.link.write(bytes((GET_ERRORS,)))  # answered later: link_problem reads it
            self.link.flush()
        return sent

    def pulses(self, steer_us: float, throttle_us: float) -> tuple[float, float]:
        """Write raw pulses (us), each limited by the calibration; returns what was written (us)."""
        s = self._write_target(self.cal.steering.channel, steer_us) / 4
        t = self._write_target(self.cal.throttle.channel, throttle_us) / 4
        self.link.flush()
        self.last_us = (s, t)
        return s, t

    def neutral(self) -> None:
        """Throttle to neutral first, then steering."""
        t = self._write_target(self.cal.throttle.channel, self.cal.throttle.neutral_us) / 4
        s = self._write_target(self.cal.steering.channel, self.cal.steering.neutral_us) / 4
        self.link.flush()
        self.last_us = (s, t)

    # -- the link's health (the watchdog's check) ------------------------------------------
    def link_problem(self, now: float) -> str | None:
        """Read what has come of the outstanding Get Errors (never waiting); a one-line reason
        when it is overdue, or when the Maestro raised an error flag since its first answer."""
        if self._asked_s is None:
            return None
        waiting = getattr(self.link, "in_waiting", 0)
        if waiting:
            self._answer += self.link.read(min(waiting, 2 - len(self._answer)))
        if len(self._answer) == 2:
            bits, self._answer = self._answer[0] | self._answer[1] << 8, b""
            self._asked_s, self.last_reply_s = None, now
            self.replies += 1
            if self.replies > 1 and bits:  # the first answer may hold flags from before this run
                self.reported = [name for bit, name in ERROR_BITS.items() if bits >> bit & 1]
                return f"the Maestro reports {', '.join(self.reported)} (Get Errors {bits:#06x})"
            return None
        if now - self._asked_s > self.reply_timeout_s:
            return (f"no answer to Get Errors for {now - self._asked_s:.3f} s (timeout {self.reply_timeout_s:g} s): "
                    "the Maestro is gone, reset, or not in USB Dual Port mode")
        return None

    # -- queries -----------------------------------------------------------------------------
    def _reply(self, what: str) -> int:
        data = self.link.read(2)
        if len(data) != 2:
            raise MaestroError(f"no answer to {what} ({len(data)} of 2 bytes): is the Maestro in USB Dual Port mode?")
        return data[0] | (data[1] << 8)

    def position_us(self, channel: int) -> float:
        """The pulse the Maestro is sending on ``channel`` (microseconds; 0: no pulses)."""
        self.link.write(bytes((GET_POSITION, channel)))
        self.link.flush()
        return self._reply(f"Get Position {channel}") / 4

    def errors(self) -> list[str]:
        """The Maestro's error flags, named (reading clears them)."""
        self.link.write(bytes((GET_ERRORS,)))
        self.link.flush()
        bits = self._reply("Get Errors")
        return [name for bit, name in ERROR_BITS.items() if bits >> bit & 1]

    def go_home(self) -> None:
        """Every channel to its home setting (off, ignore, or a position: a USB setting)."""
        self.link.write(bytes((GO_HOME,)))
        self.link.flush()

    def close(self) -> None:
        """Neutral, then the port closed."""
        try:
            self.neutral()
        finally:
            self.link.close()

    def __enter__(self) -> Maestro:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
