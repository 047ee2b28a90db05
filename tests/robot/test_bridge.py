"""The Arduino bridge, byte by byte: the firmware's own core (firmware/crowdpilot_bridge/bridge_core.cpp),
compiled for this host with g++ and run behind a pseudo-terminal by firmware/host/bridge_host.cpp
with a simulated receiver and clock, against the host driver (crowdpilot.robot.bridge) and against
raw bytes. Times on the board's clock are exact: the simulated clock only moves when a test says."""

from __future__ import annotations

import math
import os
import random
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import pytest

from crowdpilot.errors import CrowdpilotError
from crowdpilot.robot.bridge import (
    QUERY_LINE,
    BadLine,
    Bridge,
    BridgeError,
    BridgeFlag,
    BridgeMode,
    BridgeReport,
    command_line,
    crc8,
    frame,
    heartbeat_line,
    parse_line,
)
from crowdpilot.robot.calibration import CarCalibration, ChannelCalibration
from crowdpilot.robot.failsafe import neutral_on_exit

# module-scoped fixtures: this module's tests share one worker (pyproject: --dist loadgroup)
pytestmark = pytest.mark.xdist_group("robot.test_bridge")

pytest.importorskip("serial")  # the robot extra (in dev)

ROOT = Path(__file__).resolve().parents[2]
FIRMWARE = ROOT / "firmware"
CAL = CarCalibration(steering=ChannelCalibration(channel=0, min_us=1100, neutral_us=1500, max_us=1900),
                     throttle=ChannelCalibration(channel=1, min_us=1000, neutral_us=1500, max_us=2000),
                     max_steer_deg=50.0, max_speed_mps=1.5, cap_us=1750.0)
LIMITS = ("--steer", "1100,1500,1900", "--throttle", "1000,1500,2000", "--cap", "1750")
MANUAL_US, AUTO_US = 1100, 1900  # the mode switch's two positions


@pytest.fixture(scope="module")
def harness(tmp_path_factory) -> Path:
    """firmware/host/bridge_host, built from the firmware's sources."""
    gxx = shutil.which("g++")
    if gxx is None:
        pytest.skip("g++ is not installed: the bridge firmware's core cannot be built for the host "
                    "(apt-get install g++)")
    exe = tmp_path_factory.mktemp("bridge") / "bridge_host"
    build = subprocess.run([gxx, "-std=c++11", "-O2", "-Wall", "-Wextra", "-Werror",
                            "-I", str(FIRMWARE / "crowdpilot_bridge"), "-o", str(exe),
                            str(FIRMWARE / "host" / "bridge_host.cpp"),
                            str(FIRMWARE / "crowdpilot_bridge" / "bridge_core.cpp")], capture_output=True, text=True)
    assert build.returncode == 0, build.stderr
    return exe


class Out(NamedTuple):
    """An OUT event: the board's outputs, mode or flags changed at t_ms."""

    t_ms: int
    mode: str
    steer_us: int
    throttle_us: int
    flags: int


class Board:
    """The harness as a process: its port, its event log (stdout), its commands (stdin)."""

    def __init__(self, exe: Path, *args: str):
        self.proc = subprocess.Popen([str(exe), *args], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                                     bufsize=1)
        first = self.proc.stdout.readline().split()
        assert first[:1] == ["PORT"], first
        self.port = first[1]
        self.log: list[str] = []
        self._cv = threading.Condition()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            with self._cv:
                self.log.append(line.rstrip("\n"))
                self._cv.notify_all()

    def wait(self, predicate: Callable[[], bool], what: str, timeout_s: float = 5.0) -> None:
        with self._cv:
            assert self._cv.wait_for(predicate, timeout_s), f"timed out waiting for {what}"

    def send(self, command: str) -> None:
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()

    def ask(self, command: str, answer: str) -> list[str]:
        with self._cv:
            start = len(self.log)
        self.send(command)
        found: list[str] = []

        def answered() -> bool:
            for line in self.log[start:]:
                if line.startswith((answer + " ", "ERR ")):
                    found.append(line)
                    return True
            return False

        self.wait(answered, f"{answer} after {command!r}")
        assert not found[0].startswith("ERR"), found[0]
        return found[0].split()

    def advance(self, ms: int) -> int:
        """Run the board ``ms`` milliseconds of simulated time; returns its clock."""
        return int(self.ask(f"advance {ms}", "AT")[1])

    def sync(self, kind: str, n: int) -> None:
        """Wait until the board has received ``n`` lines starting with ``kind`` in all."""
        self.ask(f"sync {kind} {n}", "SYNC")

    def state(self) -> dict[str, int | str]:
        f = self.ask("state", "STATE")
        names = ("t_ms", "mode", "steer_us", "throttle_us", "flags", "bad_checksum", "bad_format", "too_long",
                 "repeated", "dropped_output")
        values = [int(f[1]), f[2], int(f[3]), int(f[4]), int(f[5], 16), *map(int, f[6:])]
        return dict(zip(names, values, strict=True))

    def lines(self, kind: str) -> list[list[str]]:
        with self._cv:
            return [line.split(" ", 2) for line in self.log if line.startswith(kind + " ")]

    def outs(self) -> list[Out]:
        return [Out(int(t), m, int(s), int(th), int(fl, 16))
                for _, t, m, s, th, fl in (line[0:2] + line[2].split() for line in self.lines("OUT"))]

    def rx(self) -> list[tuple[int, bytes]]:
        """Every line the board received, with its time: (t_ms, bytes including the '\\n')."""
        return [(int(t), bytes.fromhex(h)) for _, t, h in self.lines("RX")]

    def tx(self) -> list[str]:
        """Every line the board sent, without its '\\n'."""
        return [text for _, _, text in self.lines("TX")]

    def received(self, kind: bytes) -> int:
        return sum(1 for _, line in self.rx() if line.startswith(kind))

    def close(self) -> None:
        if self.proc.poll() is None:
            self.send("quit")
            try:
                self.proc.wait(timeout=2)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        assert self.proc.returncode == 0, self.proc.returncode


@pytest.fixture
def board(harness):
    b = Board(harness, *LIMITS)
    yield b
    b.close()


@pytest.fixture
def raw(board):
    """The board's port opened as a plain file: bytes written go to the board as they are."""
    fd = os.open(board.port, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    yield fd
    os.close(fd)


def arm(board: Board, steer_us: int = 1500, throttle_us: int = 1500) -> None:
    """The receiver on with the switch in manual, then flipped to auto: the host may drive."""
    board.send(f"rc {steer_us} {throttle_us} {MANUAL_US}")
    board.advance(30)
    board.send(f"rc {steer_us} {throttle_us} {AUTO_US}")
    board.advance(30)
    assert board.state()["mode"] == "A"


def open_bridge(board: Board, cal: CarCalibration = CAL, **kwargs) -> Bridge:
    """Bridge.open on the board's port; the board's clock moves once the driver has asked for the status."""
    box: dict[str, object] = {}

    def go() -> None:
        try:
            box["bridge"] = Bridge.open(board.port, cal, **kwargs)
        except BaseException as exc:
            box["error"] = exc

    thread = threading.Thread(target=go, daemon=True)
    thread.start()
    board.sync("Q", board.received(b"Q") + 1)
    board.advance(1)
    thread.join(5)
    if "error" in box:
        raise box["error"]  # type: ignore[misc]
    return box["bridge"]  # type: ignore[return-value]


def send_command(board: Board, bridge: Bridge, steer_deg: float, speed_mps: float) -> tuple[int, int]:
    """A command through the driver, received by the board and acted on in its next loop iteration."""
    sent = bridge.command(steer_deg, speed_mps)
    board.sync("C", bridge.seq)
    board.advance(1)
    return sent


def wait_report(bridge: Bridge, ok: Callable[[BridgeReport], bool], what: str) -> BridgeReport:
    end = time.monotonic() + 5.0
    while time.monotonic() < end:
        report = bridge.latest
        if report is not None and ok(report):
            return report
        time.sleep(0.002)
    raise AssertionError(f"no report with {what}; the latest: {bridge.latest}")


def neutral_after(board: Board, mark: int) -> Out:
    """The first OUT event after the first ``mark`` ones that has both outputs neutral."""
    return next(o for o in board.outs()[mark:] if (o.steer_us, o.throttle_us) == (1500, 1500))


def with_checksum(line: bytes, checksum: int) -> bytes:
    """``line`` (a framed line) with another checksum."""
    return line[:-3] + b"%02X\n" % checksum


# -- the protocol's bytes ------------------------------------------------------------------------
def test_the_lines_are_the_protocols_bytes_and_the_board_checks_them_the_same_way(board):
    assert crc8(b"123456789") == 0xF4  # CRC-8/SMBUS's check value: polynomial 0x07, init 0
    assert QUERY_LINE == b"Q*B0\n"
    assert command_line(1700, 1625, 1) == b"C,1700,1625,1*F4\n"
    assert heartbeat_line(1) == b"H,1*12\n"
    # the board's boot banner, in its own bytes, checks out on the host
    board.wait(lambda: board.tx() != [], "the boot banner")
    (banner,) = board.tx()
    body = "S,1,1100,1500,1900,1000,1500,2000,1750,0,200,200,100,0,0,0,0,0"
    assert banner == f"{body}*{crc8(body.encode()):02X}"
    status = parse_line(banner.encode(), CAL)
    assert (status.steering_us, status.throttle_us, status.cap_us) == ((1100, 1500, 1900), (1000, 1500, 2000), 1750)
    assert status.command_timeout_ms <= 230  # + one 20 ms servo frame: neutral on the wire within 250 ms


def test_the_driver_writes_what_the_protocol_says_and_reads_the_boards_reports(board):
    arm(board)
    with open_bridge(board) as bridge:
        assert board.rx()[0][1] == QUERY_LINE
        # +25 degrees is halfway to the steering's max, 0.75 m/s halfway to the cap
        assert send_command(board, bridge, 25.0, 0.75) == (1700, 1625)
        assert board.rx()[-1][1] == b"C,1700,1625,1*F4\n"
        assert board.outs()[-1][1:] == ("A", 1700, 1625, 0)
        board.advance(20)
        report = wait_report(bridge, lambda r: r.seq == 1, "seq 1")
        assert (report.mode, report.steer_out_us, report.throttle_out_us) == (BridgeMode.AUTO, 1700, 1625)
        assert (report.rc_steer_us, report.rc_throttle_us, report.rc_mode_us) == (1500, 1500, AUTO_US)
        assert report.flags == BridgeFlag(0) and not report.human_driving
        assert report.human_steer_deg == 0.0 and report.human_speed_mps == 0.0
        # with nothing else to say, heartbeats (real time: every 50 ms), each with its own number
        board.sync("H", 2)
        beats = [line for _, line in board.rx() if line.startswith(b"H")]
        assert beats[:2] == [heartbeat_line(1), heartbeat_line(2)]
        assert bridge.counts.bad == 0 and bridge.counts.reports >= 1
    # leaving the block: neutral, on a fresh line, as the last bytes on the line
    board.sync("C", 2)
    assert [line for _, line in board.rx()][-2:] == [b"\n", b"C,1500,1500,2*67\n"]
    board.advance(1)
    assert board.outs()[-1][1:4] == ("A", 1500, 1500)


def test_checksum_errors_are_rejected_by_the_board_and_counted_by_the_host(board, raw):
    arm(board)
    good = frame("C,1600,1600,5")
    os.write(raw, with_checksum(good, crc8(good[:-4]) ^ 0x01))
    board.sync("C", 1)
    board.advance(25)
    assert board.outs()[-1].throttle_us == 1500  # nothing moved
    state = board.state()
    assert (state["bad_checksum"], state["bad_format"]) == (1, 0)
    assert "E,CHECKSUM,1*" + f"{crc8(b'E,CHECKSUM,1'):02X}" in board.tx()
    # a good line with lower-case hex is taken
    os.write(raw, good.lower().replace(b"c,", b"C,"))
    board.sync("C", 2)
    board.advance(1)
    assert board.outs()[-1][1:4] == ("A", 1600, 1600)
    # the host counts the board's lines that fail their checksum, and keeps reading
    with open_bridge(board) as bridge:
        report = frame("R,A,1500,1500,1900,1600,1600,00,77")  # a seq of its own: no report of the board's
        board.send("noise " + with_checksum(report, crc8(report[:-4]) ^ 0x80).hex() + report.hex())
        wait_report(bridge, lambda r: r.seq == 77, "the good report after the bad one")
        assert bridge.counts.bad_checksum == 1 and bridge.counts.malformed == 0


# -- the limits --------------------------------------------------------------------------------
FUZZ = [math.nan, math.inf, -math.inf, 1e300, -1e300, 0.0, -0.0, 5e-324, -1.0, 1e9, -1e9]


def test_fuzzed_requests_never_leave_the_calibration_or_pass_the_cap_on_the_boards_outputs(board, raw):
    rng = random.Random(0)
    requests = [(a, b) for a in FUZZ for b in FUZZ] + [(rng.gauss(0, 1e4), rng.gauss(0, 1e4)) for _ in range(100)]
    arm(board)
    with open_bridge(board) as bridge:
        for steer, speed in requests:
            s, t = send_command(board, bridge, steer, speed)
            assert 1100 <= s <= 1900 and 1500 <= t <= 1750, (steer, speed, s, t)
            s, t = bridge.pulses(steer, speed)  # raw pulses: limited the same way, braking allowed
            assert 1100 <= s <= 1900 and 1000 <= t <= 1750, (steer, speed, s, t)
        assert bridge.command(math.nan, math.nan) == (1500, 1500)
    # every command line on the wire, and every pulse the board put out
    board.sync("C", 2 * len(requests) + 2)
    commands = [line for _, line in board.rx() if line.startswith(b"C")]
    assert len(commands) == 2 * len(requests) + 2
    for line in commands:
        _, s, t, _ = line[:-4].split(b",")
        assert 1100 <= int(s) <= 1900 and 1000 <= int(t) <= 1750, line
    # the board limits by itself whatever arrives: any 16-bit number, sent raw
    for seq in range(1, 151):
        steer, throttle = rng.randrange(65536), rng.choice([0, 999, 1000, 1750, 1751, 2001, rng.randrange(65536)])
        os.write(raw, frame(f"C,{steer},{throttle},{seq}"))
        board.sync("C", len(commands) + seq)
        board.advance(1)
        state = board.state()
        want = (min(max(steer, 1100), 1900), min(max(throttle, 1000), 1750))
        assert (state["steer_us"], state["throttle_us"]) == want
        assert bool(state["flags"] & BridgeFlag.CLAMPED) == (not 1100 <= steer <= 1900 or not 1000 <= throttle <= 1750)
    # and the transmitter's pulses in pass-through, any width
    board.send(f"rc 1500 1500 {MANUAL_US}")
    board.advance(30)
    for _ in range(150):
        board.send(f"rc {rng.randrange(0, 4000)} {rng.randrange(0, 4000)} {MANUAL_US}")
        board.advance(rng.choice([1, 20, 120]))
    outs = board.outs()
    assert {o.mode for o in outs} == {"A", "M", "F"}
    passed = {(o.steer_us, o.throttle_us) for o in outs if o.mode == "M" and o.flags & BridgeFlag.CLAMPED}
    assert {s for s, _ in passed} >= {1100, 1900} and 1750 in {t for _, t in passed}  # limited, not dropped
    for o in outs:
        assert 1100 <= o.steer_us <= 1900 and 1000 <= o.throttle_us <= 1750, o


def test_a_reversed_throttle_is_capped_below_neutral(harness):
    board = Board(harness, "--throttle", "1000,1500,2000", "--cap", "1250", "--throttle-reversed")
    try:
        fd = os.open(board.port, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        arm(board)
        outputs = []
        for seq, (s, t) in enumerate([(1500, 1000), (1500, 1249), (1500, 1251), (1500, 2000), (0, 0)], start=1):
            os.write(fd, frame(f"C,{s},{t},{seq}"))
            board.sync("C", seq)
            board.advance(1)
            state = board.state()
            outputs.append((state["steer_us"], state["throttle_us"]))
        assert outputs == [(1500, 1250), (1500, 1250), (1500, 1251), (1500, 2000), (1000, 1250)]
        os.close(fd)
        with pytest.raises(BridgeError, match="cap 1250 us, throttle reversed but the car config says .*cap 1750 us"):
            open_bridge(board)
    finally:
        board.close()


# -- the board's watchdogs -----------------------------------------------------------------------
def test_the_host_falling_silent_brings_neutral_within_250_ms_and_heartbeats_keep_no_command_alive(board, raw):
    arm(board)
    os.write(raw, frame("C,1800,1700,1"))
    board.sync("C", 1)
    received_ms = board.advance(1) - 1  # read before the clock moved on
    assert board.outs()[-1][1:4] == ("A", 1800, 1700)
    mark = len(board.outs())
    for seq in range(1, 8):  # heartbeats every 40 ms: the link stays up, the command does not
        board.advance(40)
        os.write(raw, heartbeat_line(seq))
        board.sync("H", seq)
    out = neutral_after(board, mark)
    assert out.t_ms - received_ms == 200 <= 250
    assert out.flags == BridgeFlag.COMMAND_STALE  # the heartbeats kept the link, not the command
    # a repeated sequence number is no new command: it is rejected and refreshes nothing
    os.write(raw, frame("C,1800,1700,2"))
    board.sync("C", 2)
    received_ms = board.advance(1) - 1
    mark = len(board.outs())
    for _ in range(3):
        board.advance(60)
        os.write(raw, frame("C,1800,1700,2"))
    board.advance(100)
    assert neutral_after(board, mark).t_ms - received_ms == 200
    assert board.state()["repeated"] == 3
    # heartbeats stopping: the link counts as lost after 200 ms
    board.advance(200)
    assert board.outs()[-1].flags & BridgeFlag.HOST_LOST


def test_the_timeouts_hold_across_the_clocks_32_bit_wrap(harness):
    board = Board(harness, *LIMITS, "--start-ms", str(2**32 - 100))
    try:
        fd = os.open(board.port, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        arm(board)
        os.write(fd, frame("C,1800,1700,1"))
        board.sync("C", 1)
        received_ms = board.advance(1) - 1
        assert received_ms == 2**32 - 100 + 60
        mark = len(board.outs())
        board.advance(300)  # through the wrap
        assert neutral_after(board, mark).t_ms == (received_ms + 200) % 2**32 == 160
        os.close(fd)
    finally:
        board.close()


def test_the_real_clock_goes_neutral_within_250_ms_of_the_last_command(harness):
    board = Board(harness, *LIMITS, "--clock", "real")
    try:
        board.send(f"rc 1500 1500 {MANUAL_US}")
        time.sleep(0.05)
        board.send(f"rc 1500 1500 {AUTO_US}")
        bridge = Bridge.open(board.port, CAL)
        for _ in range(5):  # 10 Hz, as the drive loop
            bridge.command(10.0, 1.0)
            time.sleep(0.1)
        board.sync("C", 5)
        last_command_ms = [t for t, line in board.rx() if line.startswith(b"C")][-1]
        board.wait(lambda: any(o.t_ms > last_command_ms and o.throttle_us == 1500 for o in board.outs()), "neutral")
        out = next(o for o in board.outs() if o.t_ms > last_command_ms and o.throttle_us == 1500)
        assert 195 <= out.t_ms - last_command_ms <= 250, (last_command_ms, out)
        assert (out.mode, out.flags) == ("A", BridgeFlag.COMMAND_STALE)  # the heartbeats went on: the link is up
        bridge.close()
    finally:
        board.close()


def test_receiver_signal_lost_or_out_of_range_brings_neutral_and_auto_needs_the_switch_again(board, raw):
    arm(board)
    seq = 0

    def drive() -> int:
        nonlocal seq
        seq += 1
        os.write(raw, frame(f"C,1800,1700,{seq}"))
        board.sync("C", seq)
        return board.advance(1)

    drive()
    board.send("rc off")  # the last frame was at t0 - 1..20
    t0 = board.advance(1)
    drive()
    board.advance(150)
    lost = next(o for o in board.outs() if o.t_ms > t0 and o.mode == "F")
    assert (lost.steer_us, lost.throttle_us, lost.flags & BridgeFlag.RC_LOST) == (1500, 1500, BridgeFlag.RC_LOST)
    assert lost.t_ms - t0 <= 100
    # back with the switch still in auto: manual, not armed, until the switch is flipped
    board.send(f"rc 1500 1500 {AUTO_US}")
    board.advance(30)
    drive()
    assert board.outs()[-1][1:] == ("M", 1500, 1500, BridgeFlag.NOT_ARMED)
    board.send(f"rc 1500 1500 {MANUAL_US}")
    board.advance(30)
    board.send(f"rc 1500 1500 {AUTO_US}")
    board.advance(30)
    drive()
    assert board.outs()[-1][1:4] == ("A", 1800, 1700)
    # one glitched pulse is ignored; pulses that stay out of range are a lost signal
    board.send("pulse 2 3000")
    drive()
    assert board.outs()[-1].mode == "A"
    board.send("rc 1500 1500 2600")
    t1 = board.advance(1)
    drive()
    board.advance(120)
    assert next(o for o in board.outs() if o.t_ms > t1 and o.mode == "F").t_ms - t1 <= 100


def test_manual_mode_passes_the_transmitter_through_capped_and_reports_it(board):
    board.send(f"rc 1700 1600 {MANUAL_US}")
    board.advance(30)
    assert board.outs()[-1][1:4] == ("M", 1700, 1600)
    with open_bridge(board) as bridge:
        send_command(board, bridge, -50.0, 1.5)  # the host is not driving: ignored
        assert board.outs()[-1][1:4] == ("M", 1700, 1600)
        board.advance(20)
        r = wait_report(bridge, lambda r: r.seq == 1, "seq 1")
        assert (r.mode, r.rc_steer_us, r.rc_throttle_us, r.rc_mode_us) == (BridgeMode.MANUAL, 1700, 1600, MANUAL_US)
        assert r.human_driving and r.human_steer_deg == pytest.approx(25.0) and r.human_speed_mps == pytest.approx(0.6)
        board.send(f"rc 1300 1900 {MANUAL_US}")  # full throttle on the transmitter: the cap holds
        board.advance(40)
        assert board.outs()[-1][1:4] == ("M", 1300, 1750) and board.outs()[-1].flags & BridgeFlag.CLAMPED
        r = wait_report(bridge, lambda r: r.rc_throttle_us == 1900, "the transmitter at 1900 us")
        assert r.throttle_out_us == 1750 and r.human_steer_deg == pytest.approx(-25.0) and r.human_speed_mps == 1.5
        board.send("rc off")
        board.advance(120)
        r = wait_report(bridge, lambda r: r.mode is BridgeMode.FAILSAFE, "failsafe")
        assert r.rc_steer_us == 0 and r.human_steer_deg is None and r.human_speed_mps is None


def test_a_stick_deflected_in_auto_takes_over_and_hands_back_after_500_ms_centred(board, raw):
    arm(board)
    os.write(raw, frame("C,1300,1600,1"))
    board.sync("C", 1)
    board.advance(1)
    assert board.outs()[-1][1:4] == ("A", 1300, 1600)
    board.send(f"rc 1800 1500 {AUTO_US}")  # the human steers
    board.advance(21)
    assert board.outs()[-1][1:4] == ("T", 1800, 1500)
    board.send(f"rc 1550 1500 {AUTO_US}")  # and lets go (inside the 150 us band)
    centred_by_ms = board.advance(21)
    mark = len(board.outs())
    for seq in range(2, 9):  # the host goes on commanding
        os.write(raw, frame(f"C,1300,1600,{seq}"))
        board.sync("C", seq)
        board.advance(100)
    outs = board.outs()[mark:]
    back = next(i for i, o in enumerate(outs) if o.mode == "A")
    assert {o.mode for o in outs[:back]} <= {"T"} and outs[back][2:4] == (1300, 1600)
    assert 500 - 21 <= outs[back].t_ms - centred_by_ms <= 500


# -- every way the host program ends ---------------------------------------------------------------
PROGRAM = """
import sys, time
from crowdpilot.robot.bridge import Bridge
from crowdpilot.errors import CrowdpilotError
from crowdpilot.robot.calibration import CarCalibration, ChannelCalibration
from crowdpilot.robot.failsafe import neutral_on_exit
from crowdpilot.robot.failsafe import neutral_on_exit

cal = CarCalibration(steering=ChannelCalibration(channel=0, min_us=1100, neutral_us=1500, max_us=1900),
                     throttle=ChannelCalibration(channel=1, min_us=1000, neutral_us=1500, max_us=2000), cap_us=1750.0)
with Bridge.open(sys.argv[1], cal) as bridge, neutral_on_exit(bridge):
    bridge.command(20.0, 1.0)
    print("driving", flush=True)
    while True:
        bridge.command(20.0, 1.0)
        time.sleep(0.01)
"""


@pytest.mark.parametrize("how", [signal.SIGTERM, signal.SIGINT, signal.SIGKILL], ids=lambda s: s.name)
def test_a_killed_host_program_leaves_neutral_or_the_boards_timeout_brings_it(board, how):
    arm(board)
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src") + os.pathsep + os.environ.get("PYTHONPATH", "")}
    program = subprocess.Popen([sys.executable, "-c", PROGRAM, board.port], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True, env=env)
    try:
        board.sync("Q", 1)
        board.advance(1)
        assert program.stdout.readline() == "driving\n", program.stderr.read()
        board.sync("C", 5)
        t = board.advance(1)
        assert board.outs()[-1][1:4] == ("A", 1660, 1667)  # 20 degrees, 1 m/s
        program.send_signal(how)
        program.wait(timeout=10)
    finally:
        if program.poll() is None:
            program.kill()
            program.wait()
    neutral = b"C,1500,1500,"  # then the seq
    if how == signal.SIGKILL:
        time.sleep(0.05)  # what it wrote before it died reaches the board
        mark = len(board.outs())
        board.advance(300)
        last = [line for _, line in board.rx()][-1]
        assert last.startswith(b"C,1660,1667,")  # nothing was said: the board's timeout must do it
        assert neutral_after(board, mark).t_ms - t in (199, 200)  # from the last command, at t - 1 or t
        return
    assert program.returncode == (143 if how == signal.SIGTERM else -signal.SIGINT), program.stderr.read()

    def ends_neutral() -> bool:
        lines = [line for _, line in board.rx()]
        return bool(lines) and lines[-1].startswith(neutral) and lines[-2] == b"\n"

    board.wait(ends_neutral, "neutral as the last line")
    last = [line for _, line in board.rx()][-1]
    seq = int(last[len(neutral):-4])
    assert last == command_line(1500, 1500, seq)
    board.advance(1)  # at once, not after the timeout
    assert board.outs()[-1][1:4] == ("A", 1500, 1500)


# -- garbage on the line ---------------------------------------------------------------------------
def test_garbage_never_crashes_either_side_and_is_counted(board, raw):
    rng = random.Random(1)
    arm(board)
    # host -> board: random bytes, NULs, long lines, broken frames, in chunks
    junk = bytes(rng.choice([0, 0x0A, 0x2A, 0x2C, 0xFF, rng.randrange(256)]) for _ in range(4000))
    pieces = [junk, b"x" * 300 + b"\n", b"*\n", b"C,1500*\n", b"C,,,1*" + b"%02X\n" % crc8(b"C,,,1"),
              frame("C,99999,1500,1"), frame("C,1500,1500,0"), frame("Z,1"), frame("C,1600,1600,9,9"), b"\n",
              with_checksum(frame("C,1600,1600,2"), 0x00)]
    for piece in pieces:
        os.write(raw, piece)
        time.sleep(0.002)
    board.sync("*", 1)
    time.sleep(0.05)
    board.advance(25)
    state = board.state()
    assert state["too_long"] >= 1 and state["bad_format"] >= 7 and state["bad_checksum"] >= 1
    assert board.outs()[-1][1:4] == ("A", 1500, 1500)  # nothing of it moved the car
    reasons = {line.split(",")[1] for line in board.tx() if line.startswith("E,")}
    assert reasons <= {"CHECKSUM", "FORMAT", "LONG"} and reasons
    # the board still takes a good command
    os.write(raw, frame("C,1600,1600,3"))
    board.wait(lambda: any(line == frame("C,1600,1600,3") for _, line in board.rx()), "the good command")
    board.advance(1)
    assert board.outs()[-1][1:4] == ("A", 1600, 1600)
    # board -> host: broken lines between the board's own reports, counted by kind, never raised
    with open_bridge(board) as bridge:
        before = bridge.counts
        good = frame("R,A,1500,1500,1900,1600,1600,00,3")
        noise = [good[:12] + b"\n",  # truncated
                 b"\xff\xfe\x00\x01*00\n",  # binary
                 good[:-3] + b"0G\n",  # a checksum that is no hex
                 b"R" * 500 + b"\n",  # too long
                 frame("R,Q,1500,1500,1900,1600,1600,00,3"),  # no such mode
                 frame("R,A,1500,1500,1900,1600,1600,00"),  # a field short
                 with_checksum(good, crc8(good[:-4]) ^ 0xFF)]  # checksum off
        for line in noise:
            board.send("noise " + line.hex())
        board.send("noise " + (rng.randbytes(3000) + b"\n").hex())
        board.advance(40)
        board.wait(lambda: bridge.counts.reports >= before.reports + 2, "the reports after the noise")
        after = bridge.counts
        assert (after.too_long - before.too_long, after.malformed - before.malformed) >= (1, 5)
        assert after.bad_checksum - before.bad_checksum >= 1 and after.bad >= 7
        assert bridge.latest.mode is BridgeMode.AUTO
    assert board.proc.poll() is None
    with pytest.raises(BadLine) as bad:
        parse_line(b"R,A,1,2*00", CAL)
    assert bad.value.kind == "bad_checksum"


# -- opening -------------------------------------------------------------------------------------
def test_opening_names_the_port_and_the_limits_that_disagree(board, tmp_path):
    with pytest.raises(BridgeError, match=r"^/nowhere/ttyACM9: cannot open the bridge's serial port \(") as err:
        Bridge.open("/nowhere/ttyACM9", CAL)
    assert "\n" not in str(err.value)
    other = CarCalibration(steering=ChannelCalibration(channel=0), throttle=ChannelCalibration(channel=1),
                           cap_us=1700.0)
    with pytest.raises(BridgeError, match=r"enforces steering 1100/1500/1900 us, throttle 1000/1500/2000 us, cap "
                                          r"1750 us but the car config says steering 1000/1500/2000 us.*cap 1700 us: "
                                          r"set kCarLimits in firmware/crowdpilot_bridge/bridge_config.h"):
        open_bridge(board, other)
    master, slave = os.openpty()
    try:
        with pytest.raises(BridgeError, match="no status line from the bridge within 0.3 s: is firmware/crowdp"):
            Bridge.open(os.ttyname(slave), CAL, connect_timeout_s=0.3)
    finally:
        os.close(slave)
        os.close(master)


# -- the host's side of the failsafe ------------------------------------------------------------
def test_the_transmitters_pulses_map_back_through_the_calibration():
    reversed_cal = CarCalibration(steering=ChannelCalibration(channel=0, reversed=True),
                                  throttle=ChannelCalibration(channel=1, reversed=True), cap_us=1250.0)
    for cal in (CAL, reversed_cal):
        for steer_deg, speed_mps in [(0.0, 0.0), (25.0, 0.75), (-50.0, 1.5), (10.0, 0.1)]:
            assert cal.action_of(*cal.pulses(steer_deg, speed_mps)) == pytest.approx((steer_deg, speed_mps))
    assert CAL.action_of(1000, 1000) == (-50.0, 0.0)  # past the limit: its end; braking: 0 m/s
    assert CAL.action_of(2000, 1900) == (50.0, 1.5)  # past the cap: the top speed
    assert CAL.action_of(math.nan, math.inf) == (0.0, 0.0)
    assert reversed_cal.action_of(1000, 1100) == (50.0, 1.5)


class Actuator:
    def __init__(self, fails: bool = False):
        self.neutrals, self.fails = 0, fails

    def neutral(self) -> None:
        if self.fails:
            raise OSError("port gone")
        self.neutrals += 1


def test_neutral_on_exit_on_an_exception_and_a_signal_and_gives_the_handlers_back(capsys):
    before = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
    dead, alive = Actuator(fails=True), Actuator()
    with pytest.raises(RuntimeError, match="policy"), neutral_on_exit(dead, alive):
        raise RuntimeError("policy crashed")
    assert alive.neutrals == 1  # the dead port did not keep the other from its neutral
    assert "could not command neutral on Actuator: port gone" in capsys.readouterr().err
    with pytest.raises(SystemExit) as stop, neutral_on_exit(alive):
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(1.0)  # the handler interrupts this
    assert stop.value.code == 143 and alive.neutrals == 3  # in the handler, then leaving the block
    assert {s: signal.getsignal(s) for s in before} == before
    failed: list[BaseException] = []

    def elsewhere() -> None:
        try:
            with neutral_on_exit(alive):
                pass
        except CrowdpilotError as exc:
            failed.append(exc)

    thread = threading.Thread(target=elsewhere)
    thread.start()
    thread.join()
    assert "only be installed from the main thread" in str(failed[0])


# -- the sketch itself ---------------------------------------------------------------------------
ARDUINO_AVR = Path("/usr/share/arduino/hardware/arduino/avr")  # Debian's arduino-core-avr
CORE_SOURCES = ("main.cpp", "wiring.c", "wiring_digital.c", "hooks.c", "HardwareSerial.cpp", "HardwareSerial0.cpp",
                "Print.cpp", "abi.cpp", "new.cpp")


def test_the_sketch_builds_for_an_uno_and_fits(tmp_path):
    """The .ino and the core, compiled and linked for an ATmega328P as the Arduino IDE does (with the
    Arduino core's own sources), within the Uno's 32256 bytes of flash and with room for the stack."""
    gcc, gxx, size = (shutil.which(t) for t in ("avr-gcc", "avr-g++", "avr-size"))
    if not (gcc and gxx and size and (ARDUINO_AVR / "cores" / "arduino" / "Arduino.h").exists()):
        pytest.skip("the AVR compiler or the Arduino core is not installed "
                    "(apt-get install gcc-avr avr-libc arduino-core-avr)")
    sketch = FIRMWARE / "crowdpilot_bridge"
    flags = ["-mmcu=atmega328p", "-DF_CPU=16000000L", "-DARDUINO=10807", "-DARDUINO_AVR_UNO", "-DARDUINO_ARCH_AVR",
             f"-I{ARDUINO_AVR / 'cores' / 'arduino'}", f"-I{ARDUINO_AVR / 'variants' / 'standard'}", f"-I{sketch}",
             "-Os", "-ffunction-sections", "-fdata-sections", "-flto"]
    cxx = ["-std=gnu++11", "-fno-exceptions", "-fno-threadsafe-statics"]
    # what the Arduino builder makes of an .ino: Arduino.h first, line numbers kept
    (tmp_path / "sketch.cpp").write_text('#include <Arduino.h>\n#line 1 "crowdpilot_bridge.ino"\n'
                                         + (sketch / "crowdpilot_bridge.ino").read_text())
    jobs = [[gxx, *cxx, "-Wall", "-Wextra", "-Werror", str(tmp_path / "sketch.cpp")],
            [gxx, *cxx, "-Wall", "-Wextra", "-Werror", str(sketch / "bridge_core.cpp")]]
    for name in CORE_SOURCES:
        source = ARDUINO_AVR / "cores" / "arduino" / name
        c_source = name.endswith(".c")
        jobs.append([gcc, "-std=gnu11", str(source)] if c_source else [gxx, *cxx, "-fpermissive", str(source)])
    objects = []
    for i, job in enumerate(jobs):
        objects.append(str(tmp_path / f"{i}.o"))
        done = subprocess.run([*job[:1], "-c", *flags, *job[1:], "-o", objects[-1]], capture_output=True, text=True)
        assert done.returncode == 0, done.stderr
    elf = tmp_path / "crowdpilot_bridge.elf"
    done = subprocess.run([gcc, *flags, "-Wl,--gc-sections", "-fuse-linker-plugin", *objects, "-o", str(elf)],
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    text, data, bss = map(int, subprocess.run([size, str(elf)], capture_output=True, text=True,
                                              check=True).stdout.splitlines()[1].split()[:3])
    assert text + data <= 32256  # the Uno's flash less its bootloader
    assert data + bss <= 2048 - 512, data + bss  # half a kilobyte of the 2 KB left for the stack
