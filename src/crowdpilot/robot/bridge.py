"""The Arduino bridge's host driver: the human's transmitter in, the host's commands out.

The board (``firmware/crowdpilot_bridge``) sits between the RC receiver and the car's servo and ESC.
It passes the transmitter through while its mode switch says manual, drives the host's commands
while it says auto, and goes neutral by itself when the host's commands stop for 200 ms or the
receiver's signal is lost. This driver speaks its line protocol (docs/robot.md, "The Arduino
bridge"): ASCII lines ``<body>*<HH>\\n`` where HH is the CRC-8 (polynomial 0x07) of the body.

Host to board: ``C,<steer_us>,<throttle_us>,<seq>`` (a command), ``H,<seq>`` (a heartbeat: the link
is alive; it never keeps a command alive), ``Q`` (ask for the status line). Board to host:
``R,...`` (a report, every 20 ms: :class:`BridgeReport`), ``S,...`` (its limits, timeouts and
counters: :class:`BridgeStatus`), ``E,<reason>,<total>`` (it rejected lines of ours).

Every pulse this driver sends passes the car's calibration first (:class:`CarCalibration`), and
the board checks it again against its own compiled limits, which :meth:`Bridge.open` compares with
the calibration. ``close()`` (and leaving the ``with`` block, however it is left, and interpreter
exit) commands neutral as the last bytes on the line; :func:`crowdpilot.robot.failsafe.neutral_on_exit`
adds SIGTERM and SIGINT. Bad lines from the board are counted (:class:`LineCounts`), never raised.
"""

from __future__ import annotations

import atexit
import dataclasses
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum, IntFlag

from crowdpilot.errors import CrowdpilotError
from crowdpilot.robot.calibration import CarCalibration
from crowdpilot.robot.maestro import SerialLink

BAUD = 115200
PROTOCOL_VERSION = 1
HEARTBEAT_PERIOD_S = 0.05  # a heartbeat when nothing else was written this long (the board waits 200 ms)
MAX_LINE = 128  # longest board line kept, in bytes; longer ones are counted as too long
SEQ_MAX = 65535  # sequence numbers run 1..SEQ_MAX and wrap to 1 (0: "none yet")


class BridgeError(CrowdpilotError):
    """The bridge cannot be opened, does not answer, disagrees with the car config, or its link failed."""


class BridgeMode(Enum):
    """Who drives the car, as the board reports it."""

    MANUAL = "M"  # the mode switch says manual: the transmitter passes through
    AUTO = "A"  # the host's commands drive (neutral while they are stale)
    TAKEOVER = "T"  # switch in auto, a stick deflected: the transmitter passes through
    FAILSAFE = "F"  # the receiver's signal is lost: neutral


class BridgeFlag(IntFlag):
    """The report's flags (two hex digits on the line)."""

    RC_LOST = 0x01  # a receiver channel sent no valid pulse within the board's receiver timeout
    HOST_LOST = 0x02  # the board heard no valid line from us within its host timeout
    COMMAND_STALE = 0x04  # no new command within the board's command timeout: neutral in auto
    CLAMPED = 0x08  # the pulse asked for (ours or the transmitter's) was limited by the board
    NOT_ARMED = 0x10  # switch in auto but not seen in manual since boot or the last failsafe


@dataclass(frozen=True)
class BridgeReport:
    """One ``R`` line: the mode, the receiver's pulses and the board's outputs (microseconds)."""

    mode: BridgeMode
    rc_steer_us: int  # the transmitter's pulses as the board measured them; 0: none within the timeout
    rc_throttle_us: int
    rc_mode_us: int
    steer_out_us: int  # what the board is sending to the servo and the ESC
    throttle_out_us: int
    flags: BridgeFlag
    seq: int  # the last command the board accepted (0: none yet)
    received_s: float  # the host's clock (the driver's ``clock``, time.monotonic) when the line arrived
    human_steer_deg: float | None  # the transmitter through the calibration (None while the receiver is lost)
    human_speed_mps: float | None  # 0 at or behind neutral, max_speed_mps at or past the cap

    @property
    def human_driving(self) -> bool:
        """True while the transmitter, not the host, drives (manual or a takeover)."""
        return self.mode in (BridgeMode.MANUAL, BridgeMode.TAKEOVER)


@dataclass(frozen=True)
class BridgeStatus:
    """The ``S`` line: the board's protocol, compiled limits (us), timeouts (ms) and counters."""

    protocol: int
    steering_us: tuple[int, int, int]  # min, neutral, max
    throttle_us: tuple[int, int, int]
    cap_us: int
    throttle_reversed: bool
    command_timeout_ms: int
    host_timeout_ms: int
    rc_timeout_ms: int
    bad_checksum: int  # host lines the board rejected, by reason (they wrap at 65536)
    bad_format: int
    too_long: int
    repeated: int  # lines that repeated the previous sequence number
    dropped_output: int  # lines the board dropped because nobody read them


@dataclass(frozen=True)
class BoardRejection:
    """An ``E`` line: the board rejected a line of ours (reason CHECKSUM, FORMAT, LONG or REPEAT);
    ``total`` is all it has rejected since boot."""

    reason: str
    total: int


@dataclass
class LineCounts:
    """The lines the driver read from the board, good and bad (bad ones are counted, never raised)."""

    reports: int = 0
    statuses: int = 0
    rejections: int = 0  # E lines: the board rejected lines of ours
    bad_checksum: int = 0
    malformed: int = 0  # no ``*HH`` tail, not ASCII, an unknown type or wrong fields
    too_long: int = 0

    @property
    def bad(self) -> int:
        return self.bad_checksum + self.malformed + self.too_long


class BadLine(ValueError):
    """A board line that is not the protocol; ``kind`` is the LineCounts field it counts under."""

    def __init__(self, kind: str, message: str):
        super().__init__(message)
        self.kind = kind


# -- the protocol's bytes ----------------------------------------------------------------------
def crc8(data: bytes) -> int:
    """CRC-8 with polynomial 0x07, initial value 0, no reflection, no final XOR (CRC-8/SMBUS:
    ``b"123456789"`` gives 0xF4)."""
    crc = 0
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x07) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc


def frame(body: str) -> bytes:
    """A protocol line: ``body``, ``*``, its CRC-8 as two upper-case hex digits, ``\\n``."""
    raw = body.encode("ascii")
    return raw + b"*%02X\n" % crc8(raw)


def command_line(steer_us: int, throttle_us: int, seq: int) -> bytes:
    """The command line for whole-microsecond pulses and sequence number ``seq`` (1..65535)."""
    return frame(f"C,{steer_us},{throttle_us},{seq}")


def heartbeat_line(seq: int) -> bytes:
    return frame(f"H,{seq}")


QUERY_LINE = frame("Q")


def _number(text: str) -> int:
    if not (1 <= len(text) <= 5 and text.isdigit() and text.isascii()) or int(text) > 65535:
        raise BadLine("malformed", f"{text!r} is not a number 0..65535")
    return int(text)


def parse_line(raw: bytes, calibration: CarCalibration, received_s: float = 0.0
               ) -> BridgeReport | BridgeStatus | BoardRejection:
    """One line from the board (without its ``\\n``), checked and typed; BadLine if it is not the protocol."""
    if raw.endswith(b"\r"):
        raw = raw[:-1]
    if len(raw) < 4 or raw[-3:-2] != b"*":
        raise BadLine("malformed", "no *HH checksum at the end")
    body, check = raw[:-3], raw[-2:]
    if not all(c in b"0123456789abcdefABCDEF" for c in check):
        raise BadLine("malformed", "the checksum is not two hex digits")
    try:
        text, want = body.decode("ascii"), int(check, 16)
    except UnicodeDecodeError:
        raise BadLine("malformed", "not ASCII") from None
    if crc8(body) != want:
        raise BadLine("bad_checksum", f"checksum {want:02X}, the line's is {crc8(body):02X}")
    fields = text.split(",")
    kind = fields[0]
    if kind == "R" and len(fields) == 9:
        try:
            mode = BridgeMode(fields[1])
        except ValueError:
            raise BadLine("malformed", f"unknown mode {fields[1]!r}") from None
        rc_steer, rc_throttle, rc_mode, steer_out, throttle_out = (_number(f) for f in fields[2:7])
        if len(fields[7]) != 2 or not all(c in "0123456789ABCDEFabcdef" for c in fields[7]):
            raise BadLine("malformed", f"flags {fields[7]!r} are not two hex digits")
        flags = BridgeFlag(int(fields[7], 16))
        human: tuple[float | None, float | None] = (None, None)
        if not flags & BridgeFlag.RC_LOST and rc_steer and rc_throttle:
            human = calibration.action_of(rc_steer, rc_throttle)
        return BridgeReport(mode, rc_steer, rc_throttle, rc_mode, steer_out, throttle_out, flags, _number(fields[8]),
                            received_s, *human)
    if kind == "S" and len(fields) == 18:
        n = [_number(f) for f in fields[1:]]
        return BridgeStatus(protocol=n[0], steering_us=(n[1], n[2], n[3]), throttle_us=(n[4], n[5], n[6]),
                            cap_us=n[7], throttle_reversed=bool(n[8]), command_timeout_ms=n[9], host_timeout_ms=n[10],
                            rc_timeout_ms=n[11], bad_checksum=n[12], bad_format=n[13], too_long=n[14], repeated=n[15],
                            dropped_output=n[16])
    if kind == "E" and len(fields) == 3 and fields[1] in ("CHECKSUM", "FORMAT", "LONG", "REPEAT"):
        return BoardRejection(fields[1], _number(fields[2]))
    raise BadLine("malformed", f"not an R, S or E line of the right length: {text[:40]!r}")


def _say_limits(steering: tuple[int, ...], throttle: tuple[int, ...], cap: int, reversed_: bool) -> str:
    s = "/".join(str(v) if v >= 0 else "fractional" for v in steering)
    t = "/".join(str(v) if v >= 0 else "fractional" for v in throttle)
    return f"steering {s} us, throttle {t} us, cap {cap if cap >= 0 else 'fractional'} us" + (
        ", throttle reversed" if reversed_ else "")


def _whole_us(us: float, lo: float, hi: float) -> int:
    """``us`` (already within lo..hi) as whole microseconds that stay within lo..hi."""
    return min(max(round(us), math.ceil(lo)), math.floor(hi))


class Bridge:
    """The Arduino bridge on ``link`` (a pyserial port, or anything with its ``read``/``write``),
    limited by ``calibration``. Open by device path with :meth:`open`, which also checks that the
    board's compiled limits are the calibration's.

    A background thread reads the board's lines (the newest report is :attr:`latest`) and sends a
    heartbeat whenever nothing was written for ``heartbeat_period_s``. The drive loop calls
    :meth:`command` every step: the board holds a command for 200 ms only.
    """

    def __init__(self, link: SerialLink, calibration: CarCalibration, *, port: str = "",
                 heartbeat_period_s: float = HEARTBEAT_PERIOD_S, clock: Callable[[], float] = time.monotonic):
        self.link = link
        self.cal = calibration
        self.port = port or getattr(link, "port", None) or "the bridge"
        self.heartbeat_period_s = heartbeat_period_s
        self.clock = clock
        self.last_us: tuple[int, int] | None = None  # the last (steering, throttle) sent
        self._write_lock = threading.RLock()  # re-entrant: a signal handler may command neutral mid-command
        self._state = threading.Condition(threading.RLock())  # re-entrant too, for the same reason
        self._counts = LineCounts()
        self._latest: BridgeReport | None = None
        self._status: BridgeStatus | None = None
        self._rejection: BoardRejection | None = None
        self._seq = 0
        self._beat_seq = 0
        self._last_write_s = clock()
        self._failure: str | None = None
        self._closed = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"crowdpilot-bridge {self.port}", daemon=True)
        atexit.register(self.close)
        self._thread.start()

    @classmethod
    def open(cls, port: str, calibration: CarCalibration, *, connect_timeout_s: float = 3.0,
             check_limits: bool = True, heartbeat_period_s: float = HEARTBEAT_PERIOD_S) -> Bridge:
        """The bridge on serial ``port`` (``/dev/ttyACM0``, or any pyserial URL), once it has answered
        with its status line (opening the port resets an Uno: up to a few seconds) and its limits
        are the calibration's (unless ``check_limits`` is False)."""
        import serial

        try:
            link = serial.serial_for_url(port, baudrate=BAUD, timeout=0.02, write_timeout=0.5)
        except (serial.SerialException, ValueError) as exc:
            raise BridgeError(f"{port}: cannot open the bridge's serial port ({exc})") from None
        link.reset_input_buffer()  # what the board said before we listened is stale
        bridge = cls(link, calibration, port=port, heartbeat_period_s=heartbeat_period_s)
        try:
            status = bridge.query_status(connect_timeout_s)
            if status.protocol != PROTOCOL_VERSION:
                raise BridgeError(f"{port}: the bridge speaks protocol {status.protocol}, this crowdpilot "
                                  f"{PROTOCOL_VERSION}: upload firmware/crowdpilot_bridge from this version")
            if check_limits:
                bridge.check_limits(status)
        except BaseException:
            bridge.close()
            raise
        return bridge

    # -- what the board says -------------------------------------------------------------------
    @property
    def latest(self) -> BridgeReport | None:
        """The newest report (None before the first)."""
        with self._state:
            return self._latest

    @property
    def status(self) -> BridgeStatus | None:
        """The newest status line (None before the first)."""
        with self._state:
            return self._status

    @property
    def rejection(self) -> BoardRejection | None:
        """The board's newest rejection of a line of ours (None if it has rejected none)."""
        with self._state:
            return self._rejection

    @property
    def failure(self) -> str | None:
        """Why the serial link failed (a read or write error), or None while it works."""
        return self._failure

    @property
    def seq(self) -> int:
        """The sequence number of the last command sent (0: none yet); it is also how many were sent
        until it wraps at 65535."""
        return self._seq

    @property
    def counts(self) -> LineCounts:
        """A copy of the line counts so far."""
        with self._state:
            return dataclasses.replace(self._counts)

    def next_report(self, timeout_s: float = 1.0) -> BridgeReport:
        """The next report to arrive; BridgeError if none comes within ``timeout_s``."""
        with self._state:
            seen = self._counts.reports
            if not self._state.wait_for(lambda: self._counts.reports > seen or self._failure, timeout_s):
                raise BridgeError(f"{self.port}: no report from the bridge within {timeout_s:g} s")
            self._raise_if_failed()
            assert self._latest is not None
            return self._latest

    def query_status(self, timeout_s: float = 3.0) -> BridgeStatus:
        """Ask for the status line (again every 0.25 s) and return it; BridgeError after ``timeout_s``."""
        end = self.clock() + timeout_s
        with self._state:
            seen = self._counts.statuses
        while True:
            self._write(QUERY_LINE)
            with self._state:
                self._state.wait_for(lambda: self._counts.statuses > seen or self._failure,
                                     max(0.0, min(0.25, end - self.clock())))
                self._raise_if_failed()
                if self._counts.statuses > seen:
                    assert self._status is not None
                    return self._status
            if self.clock() >= end:
                raise BridgeError(f"{self.port}: no status line from the bridge within {timeout_s:g} s: is "
                                  f"firmware/crowdpilot_bridge uploaded, at {BAUD} baud, and the port no other "
                                  f"program's?")

    def check_limits(self, status: BridgeStatus) -> None:
        """BridgeError unless the board's compiled limits are the calibration's (both named)."""
        cal = self.cal

        def whole(*values: float) -> tuple[int, ...]:
            return tuple(int(v) if float(v).is_integer() else -1 for v in values)

        want = (whole(cal.steering.min_us, cal.steering.neutral_us, cal.steering.max_us),
                whole(cal.throttle.min_us, cal.throttle.neutral_us, cal.throttle.max_us),
                whole(cal.cap_us)[0], cal.throttle.reversed)
        have = (status.steering_us, status.throttle_us, status.cap_us, status.throttle_reversed)
        if have != want:
            raise BridgeError(f"{self.port}: the bridge enforces {_say_limits(*have)} but the car config says "
                              f"{_say_limits(*want)}: set kCarLimits in firmware/crowdpilot_bridge/bridge_config.h "
                              f"to the car config's (whole microseconds) and upload the sketch")

    # -- what the host says ----------------------------------------------------------------------
    def command(self, steer_deg: float, speed_mps: float) -> tuple[int, int]:
        """Drive: the action mapped by the calibration and sent; returns the pulses sent (us)."""
        steer_us, throttle_us = self.cal.pulses(steer_deg, speed_mps)
        return self.pulses(steer_us, throttle_us)

    def pulses(self, steer_us: float, throttle_us: float) -> tuple[int, int]:
        """Send raw pulses (us), each limited by the calibration and the cap first; returns what was
        sent, in whole microseconds."""
        cal = self.cal
        steer = _whole_us(cal.steering.clip(steer_us), cal.steering.min_us, cal.steering.max_us)
        t = cal.throttle
        lo, hi = (cal.cap_us, t.max_us) if t.reversed else (t.min_us, cal.cap_us)
        throttle = _whole_us(cal.throttle_clip(throttle_us), lo, hi)
        self._send_command(steer, throttle)
        return steer, throttle

    def neutral(self) -> None:
        """Command neutral now (a no-op once closed: closing sent it). The line starts with an empty
        line, so that it is understood even right after a half-written one (a signal handler's)."""
        if self._closed:
            return
        self._send_command(round(self.cal.steering.neutral_us), round(self.cal.throttle.neutral_us), fresh_line=True)

    def _send_command(self, steer_us: int, throttle_us: int, fresh_line: bool = False) -> None:
        with self._write_lock:
            self._seq = self._seq % SEQ_MAX + 1
            self._write((b"\n" if fresh_line else b"") + command_line(steer_us, throttle_us, self._seq))
            self.last_us = (steer_us, throttle_us)

    def _write(self, data: bytes) -> None:
        self._raise_if_failed()
        with self._write_lock:
            try:
                self.link.write(data)
                self.link.flush()
            except Exception as exc:  # pyserial raises SerialException, OSError or SerialTimeoutException
                self._fail(f"writing: {exc}")
                raise BridgeError(f"{self.port}: the bridge's serial link failed (writing: {exc})") from None
            self._last_write_s = self.clock()

    def _fail(self, why: str) -> None:
        with self._state:
            if self._failure is None:
                self._failure = why
            self._state.notify_all()

    def _raise_if_failed(self) -> None:
        if self._failure is not None:
            raise BridgeError(f"{self.port}: the bridge's serial link failed ({self._failure})")

    # -- the background thread -----------------------------------------------------------------
    def _run(self) -> None:
        line = bytearray()
        overlong = False
        while not self._stop.is_set():
            try:
                data = self.link.read(max(1, getattr(self.link, "in_waiting", 0) or 0))
            except Exception as exc:  # the port went away (a USB cable pulled): the board's timeout takes over
                if not self._stop.is_set():
                    self._fail(f"reading: {exc}")
                return
            now = self.clock()
            for byte in data:
                if byte == 0x0A:
                    self._take(bytes(line), overlong, now)
                    line.clear()
                    overlong = False
                elif len(line) < MAX_LINE:
                    line.append(byte)
                else:
                    overlong = True
            if now - self._last_write_s >= self.heartbeat_period_s and not self._stop.is_set():
                try:
                    with self._write_lock:
                        self._beat_seq = self._beat_seq % SEQ_MAX + 1
                        self._write(heartbeat_line(self._beat_seq))
                except BridgeError:
                    return

    def _take(self, raw: bytes, overlong: bool, now: float) -> None:
        with self._state:
            if overlong:
                self._counts.too_long += 1
                return
            if not raw.strip(b"\r"):
                return  # an empty line is no line
            try:
                item = parse_line(raw, self.cal, now)
            except BadLine as bad:
                setattr(self._counts, bad.kind, getattr(self._counts, bad.kind) + 1)
                return
            if isinstance(item, BridgeReport):
                self._latest = item
                self._counts.reports += 1
            elif isinstance(item, BridgeStatus):
                self._status = item
                self._counts.statuses += 1
            else:
                self._rejection = item
                self._counts.rejections += 1
            self._state.notify_all()

    # -- the end ---------------------------------------------------------------------------------
    def close(self) -> None:
        """Neutral as the last bytes on the line, then the port closed (idempotent)."""
        with self._write_lock:
            if self._closed:
                return
            self._closed = True
        atexit.unregister(self.close)
        self._stop.set()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout=1.0)
        try:
            if self._failure is None:
                self._send_command(round(self.cal.steering.neutral_us), round(self.cal.throttle.neutral_us),
                                   fresh_line=True)
        finally:
            self.link.close()

    def __enter__(self) -> Bridge:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
