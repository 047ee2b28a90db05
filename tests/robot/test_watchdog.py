"""The loop's watchdog against real drivers on pseudo-terminals: each fault (a stalled loop, a lost
camera, a silent or broken serial link, a NaN from the policy, the e-stop) puts the neutral
command's bytes on the line within 200 ms, after which nothing but neutral is written, and the
reason is one line."""

from __future__ import annotations

import math
import os
import threading
import time

import pytest
from robot_fakes import NEUTRAL_Q, FakeBoard, PtyLine

from crowdpilot.robot.bridge import Bridge, command_line
from crowdpilot.robot.calibration import CarCalibration, ChannelCalibration
from crowdpilot.robot.maestro import Maestro
from crowdpilot.robot.watchdog import Cause, StdinEStop, Watchdog

serial = pytest.importorskip("serial")  # the robot extra (in dev)

CAL = CarCalibration(steering=ChannelCalibration(channel=0, min_us=1100, neutral_us=1500, max_us=1900),
                     throttle=ChannelCalibration(channel=1, min_us=1000, neutral_us=1500, max_us=2000),
                     max_steer_deg=50.0, max_speed_mps=1.5, cap_us=1750.0)
BOUND_S = 0.2  # the watchdog's promise: neutral on the wire within this long of the fault
DRIVE = (20.0, 1.0)  # 20 degrees left, 1 m/s: steering 1660 us, throttle 1667 us


@pytest.fixture
def line():
    pty = PtyLine()
    yield pty
    pty.close()


@pytest.fixture
def maestro(line):
    m = Maestro.open(line.port, CAL)
    yield m
    m.link.close()


def neutral_at(line: PtyLine, after_s: float) -> float:
    """When the neutral pair (throttle first, then steering) arrived after ``after_s``; everything
    after it is neutral too."""
    def found() -> bool:  # the throttle's neutral and a command after it (the steering's) have arrived
        later = [(ch, q) for t, ch, q in line.maestro_targets() if t > after_s]
        return any(x == (1, NEUTRAL_Q) for x in later[:-1])
    line.wait(found, "the neutral command")
    targets = [x for x in line.maestro_targets() if x[0] > after_s]
    first = next(i for i, (_, ch, q) in enumerate(targets) if ch == 1 and q == NEUTRAL_Q)
    assert targets[first + 1][1:] == (0, NEUTRAL_Q)  # then steering
    assert all(q == NEUTRAL_Q for _, _, q in targets[first:]), targets[first:]
    return targets[first][0]


def drive(dog: Watchdog, steps: int, period_s: float = 0.1) -> float:
    """The loop's side: ``steps`` commands at 10 Hz; returns the time of the last one."""
    last = time.monotonic()
    for _ in range(steps):
        dog.command(*DRIVE)
        last = time.monotonic()
        time.sleep(period_s)
    return last


def test_a_stalled_loop_gets_neutral_within_200_ms_and_nothing_after_it(line, maestro):
    said: list[str] = []
    with Watchdog([maestro], say=said.append) as dog:
        last = drive(dog, 3, period_s=0.05)  # then the loop stalls (a policy call that never returns)
        line.wait(lambda: dog.tripped is not None, "the trip", timeout_s=1.0)
        assert dog.command(*DRIVE) is False  # the loop wakes up: it cannot drive on
    t = neutral_at(line, last)
    assert dog.stall_s - 0.03 <= t - last <= BOUND_S, t - last
    assert [q for _, ch, q in line.maestro_targets()[:2]] == [6640, 6667]  # it drove before (1660, 1666.75 us)
    assert dog.tripped.cause is Cause.STALL
    assert said == [dog.tripped.line] and "\n" not in said[0] and "stalled" in said[0]


def test_a_lost_camera_gets_neutral_within_200_ms_of_its_last_frame(line, maestro):
    newest = {"s": time.monotonic()}
    stop_camera = threading.Event()

    def camera() -> None:  # 30 frames a second, then none
        while not stop_camera.is_set():
            newest["s"] = time.monotonic()
            time.sleep(1 / 30)

    threading.Thread(target=camera, daemon=True).start()
    with Watchdog([maestro], say=lambda _: None) as dog:
        dog.watch_fresh("camera left", lambda: newest["s"])
        drive(dog, 3, period_s=0.05)
        stop_camera.set()
        time.sleep(0.01)
        last_frame = newest["s"]
        drive(dog, 5, period_s=0.05)  # the loop runs on: only neutral reaches the car
    t = neutral_at(line, last_frame)
    assert t - last_frame <= BOUND_S, t - last_frame
    assert dog.tripped.cause is Cause.CAMERA and dog.tripped.reason.startswith("camera left: no fresh frame")


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_a_policy_output_that_is_no_number_gets_neutral_at_once(line, maestro, bad):
    with Watchdog([maestro], say=lambda _: None) as dog:
        drive(dog, 2, period_s=0.02)
        t0 = time.monotonic()
        assert dog.command(bad, 1.0) is False
    assert neutral_at(line, t0) - t0 <= 0.05
    assert dog.tripped.cause is Cause.POLICY and str(bad) in dog.tripped.reason


def test_the_e_stop_gets_neutral_within_200_ms(line, maestro):
    read_fd, write_fd = os.pipe()
    with Watchdog([maestro], say=lambda _: None) as dog, os.fdopen(read_fd) as stdin:
        StdinEStop(dog, stdin)
        drive(dog, 2, period_s=0.02)
        t0 = time.monotonic()
        os.write(write_fd, b"\n")
        line.wait(lambda: dog.tripped is not None, "the e-stop")
        os.close(write_fd)
    assert neutral_at(line, t0) - t0 <= BOUND_S
    assert dog.tripped.cause is Cause.ESTOP


def test_a_silent_bridge_gets_neutral_within_200_ms_of_its_last_report():
    board = FakeBoard()
    link = serial.serial_for_url(board.port, baudrate=115200, timeout=0.02, write_timeout=0.5)
    bridge = Bridge(link, CAL)
    try:
        board.wait(lambda: bridge.latest is not None, "a report")
        with Watchdog([bridge], say=lambda _: None) as dog:
            dog.watch_actuator_links()
            drive(dog, 3, period_s=0.05)
            last_report = board.mute()
            drive(dog, 4, period_s=0.05)
        assert dog.tripped.cause is Cause.LINK and "no fresh report" in dog.tripped.reason
        neutral = [(t, raw) for t, raw in board.lines if raw.startswith(b"C,1500,1500,")]
        assert neutral, board.lines
        t, raw = neutral[0]
        assert t - last_report <= BOUND_S, t - last_report
        seq = int(raw.split(b",")[3].split(b"*")[0])
        assert raw == command_line(1500, 1500, seq)
        after = [raw for s, raw in board.lines if s > t and raw.startswith(b"C,")]
        assert all(r.startswith(b"C,1500,1500,") for r in after), after
    finally:
        bridge.close()
        board.close()


class PulledCable:
    """A serial port whose cable was pulled: pyserial raises on every write."""

    def write(self, data: bytes) -> int:
        raise serial.SerialException("write failed: [Errno 5] Input/output error")

    def flush(self) -> None: ...

    def close(self) -> None: ...


def test_a_write_that_fails_trips_the_link_and_the_other_actuator_gets_neutral(line, maestro):
    broken = Maestro(PulledCable(), CAL)
    with Watchdog([maestro, broken], say=lambda _: None) as dog:
        t0 = time.monotonic()
        assert dog.command(*DRIVE) is False
    assert dog.tripped.cause is Cause.LINK
    assert dog.tripped.reason == "Maestro: the serial link failed (write failed: [Errno 5] Input/output error)"
    assert neutral_at(line, t0) - t0 <= 0.05
