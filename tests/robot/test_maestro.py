"""The Maestro driver against a fake Maestro on a pseudo-terminal, byte by byte, and the calibration
it enforces (fuzzed requests never leave the limits or pass the cap)."""

from __future__ import annotations

import math
import os
import threading
import time
import tty

import numpy as np
import pytest

from crowdpilot.errors import ConfigError
from crowdpilot.robot.calibration import CarCalibration, ChannelCalibration, load_car_config
from crowdpilot.robot.maestro import Maestro, MaestroError, home_parameter, set_target_bytes

pytest.importorskip("serial")  # the robot extra (in dev)


class FakeMaestro:
    """The compact protocol's side of a Maestro on the master end of a pty: it keeps every byte it
    was sent, the targets (quarter-us), answers Get Position and Get Errors."""

    def __init__(self, error_bits: int = 0, home: dict[int, int] | None = None):
        self.master, slave = os.openpty()
        tty.setraw(slave)
        self.port = os.ttyname(slave)
        self._slave = slave
        self.received = bytearray()
        self.targets: dict[int, int] = {}
        self.error_bits, self.home = error_bits, home or {}
        self._stop = False
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _take(self, n: int) -> bytes:
        out = b""
        while len(out) < n and not self._stop:
            try:
                chunk = os.read(self.master, n - len(out))
            except OSError:
                return out
            out += chunk
            self.received += chunk
        return out

    def _serve(self) -> None:
        while not self._stop:
            cmd = self._take(1)
            if not cmd:
                return
            if cmd[0] == 0x84:
                data = self._take(3)
                if len(data) < 3:  # closed mid-command
                    return
                ch, lo, hi = data
                self.targets[ch] = lo | hi << 7
            elif cmd[0] == 0x90:
                data = self._take(1)
                if not data:
                    return
                ch = data[0]
                q = self.targets.get(ch, 0)
                os.write(self.master, bytes((q & 0xFF, q >> 8)))
            elif cmd[0] == 0xA1:
                os.write(self.master, bytes((self.error_bits & 0xFF, self.error_bits >> 8)))
                self.error_bits = 0
            elif cmd[0] == 0xA2:
                self.targets.update(self.home)

    def wait_for(self, n_bytes: int, timeout_s: float = 2.0) -> None:
        end = time.monotonic() + timeout_s
        while len(self.received) < n_bytes and time.monotonic() < end:
            time.sleep(0.005)

    def close(self) -> None:
        self._stop = True
        os.close(self._slave)
        os.close(self.master)


@pytest.fixture
def fake():
    m = FakeMaestro()
    yield m
    m.close()


CAL = CarCalibration(steering=ChannelCalibration(channel=0, min_us=1100, neutral_us=1500, max_us=1900),
                     throttle=ChannelCalibration(channel=1, min_us=1000, neutral_us=1500, max_us=2000),
                     max_steer_deg=50.0, max_speed_mps=1.5, cap_us=1750.0)


def test_set_target_is_the_compact_commands_bytes_in_quarter_microseconds():
    assert set_target_bytes(0, 6000) == bytes((0x84, 0x00, 0x70, 0x2E))  # 1500 us, the guide's example
    assert set_target_bytes(5, 0) == bytes((0x84, 0x05, 0x00, 0x00))  # 0: no pulses


def test_commands_reach_the_maestro_as_bytes_and_positions_read_back(fake):
    with Maestro.open(fake.port, CAL) as m:
        assert m.command(0.0, 0.0) == (1500.0, 1500.0)
        fake.wait_for(8)
        assert bytes(fake.received[:8]) == set_target_bytes(0, 6000) + set_target_bytes(1, 6000)
        # full left (+50 degrees) is max_us, full speed the cap (not max_us)
        assert m.command(50.0, 1.5) == (1900.0, 1750.0)
        assert m.position_us(0) == 1900.0 and m.position_us(1) == 1750.0
        assert m.command(-25.0, 0.75) == (1300.0, 1625.0)  # linear either side of neutral
    fake.wait_for(8 * 3 + 4 + 8)
    # leaving the block commands neutral, throttle first: the last bytes on the line
    assert bytes(fake.received[-8:]) == set_target_bytes(1, 6000) + set_target_bytes(0, 6000)
    assert fake.targets == {0: 6000, 1: 6000}


def test_errors_are_named_and_a_silent_port_is_one_clear_error():
    fake = FakeMaestro(error_bits=(1 << 5) | 1)
    try:
        with Maestro.open(fake.port, CAL) as m:
            assert m.errors() == ["serial signal error", "serial timeout"]
            assert m.errors() == []  # reading clears them
    finally:
        fake.close()
    master, slave = os.openpty()
    tty.setraw(slave)
    try:
        m = Maestro.open(os.ttyname(slave), CAL, timeout_s=0.05)  # nobody answers
        with pytest.raises(MaestroError, match="no answer to Get Position 0 .0 of 2 bytes.: is the Maestro in USB"):
            m.position_us(0)
        m.link.close()
    finally:
        os.close(slave)
        os.close(master)
    with pytest.raises(MaestroError, match="/nowhere/ttyACM9: cannot open the Maestro's serial port"):
        Maestro.open("/nowhere/ttyACM9", CAL)


def test_reversed_channels_map_the_other_way_and_keep_their_cap():
    cal = CarCalibration(steering=ChannelCalibration(channel=2, reversed=True),
                         throttle=ChannelCalibration(channel=3, reversed=True), cap_us=1250.0)
    assert cal.pulses(50.0, 1.5) == (1000.0, 1250.0)
    assert cal.pulses(-50.0, 0.0) == (2000.0, 1500.0)
    assert cal.throttle_clip(1000.0) == 1250.0 and cal.throttle_clip(1900.0) == 1900.0  # braking side free


def test_fuzzed_requests_never_leave_the_calibration_or_pass_the_cap(fake):
    rng = np.random.default_rng(0)
    odd = [math.nan, math.inf, -math.inf, 1e300, -1e300, 0.0, -0.0, 5e-324]
    requests = [(a, b) for a in odd for b in odd] + [tuple(rng.normal(0, 1e4, 2)) for _ in range(200)]
    with Maestro.open(fake.port, CAL) as m:
        for steer, speed in requests:
            s, t = m.command(steer, speed)
            assert 1100.0 <= s <= 1900.0 and 1500.0 <= t <= 1750.0, (steer, speed, s, t)
            s, t = m.pulses(steer, speed)  # raw pulses are limited the same way
            assert 1100.0 <= s <= 1900.0 and 1000.0 <= t <= 1750.0, (steer, speed, s, t)
        assert m.command(math.nan, math.nan) == (1500.0, 1500.0)  # no number: neutral
        with pytest.raises(MaestroError, match="channel 7: not the car's"):
            m._write_target(7, 1500.0)
    fake.wait_for(len(requests) * 16)
    sent = fake.received
    commands = [sent[i:i + 4] for i in range(0, len(sent) - len(sent) % 4, 4)]
    for c in commands:  # every target on the line, read back from the bytes themselves
        assert c[0] == 0x84
        q = c[2] | c[3] << 7
        lo, hi = ((1100, 1900) if c[1] == 0 else (1000, 1750))
        assert 4 * lo <= q <= 4 * hi, bytes(c)


def test_the_car_config_is_validated_on_load(tmp_path):
    path = tmp_path / "car.toml"
    path.write_text("max_steer_deg = 45.0\ncap_us = 1700.0\n[steering]\nchannel = 0\n[throttle]\nchannel = 1\n"
                    "min_us = 1100.0\n")
    cal = load_car_config(path)
    assert cal.max_steer_deg == 45.0 and cal.throttle.min_us == 1100.0 and cal.pulses(0.0, 1.5)[1] == 1700.0
    for text, says in (("cap_us = 2100.0\n", "cap_us=2100.0: between the throttle's neutral"),
                       ("[steering]\nchannel = 0\nmin_us = 1600.0\n", "pulses="),
                       ("[throttle]\nchannel = 0\n", "throttle.channel=0: another channel"),
                       ("max_steer_deg = nan\n", "max_steer_deg=nan"),
                       ("speed_cap = 3\n", "speed_cap"),
                       ("[steering\n", "not valid TOML")):
        path.write_text(text)
        with pytest.raises(ConfigError, match=says) as err:
            load_car_config(path)
        assert str(path) in str(err.value) and "\n" not in str(err.value)
    with pytest.raises(ConfigError, match="no such car config"):
        load_car_config(tmp_path / "none.toml")
    assert home_parameter(0) == 30 and home_parameter(1) == 39


def test_a_maestro_that_stops_answering_trips_the_watchdog_and_gets_neutral():
    from robot_fakes import NEUTRAL_Q, PtyLine

    from crowdpilot.robot.watchdog import Cause, Watchdog

    line = PtyLine()
    maestro = Maestro.open(line.port, CAL, poll_every=1)  # as crowdpilot drive opens it
    said: list[str] = []
    try:
        with Watchdog([maestro], say=said.append) as dog:
            dog.watch_actuator_links()
            for _ in range(3):  # answered: each command's Get Errors within the reply timeout
                assert dog.command(20.0, 1.0)
                time.sleep(0.05)
            assert dog.tripped is None and maestro.replies >= 2
            line.silent.set()  # the Maestro is gone, its port still takes bytes
            lost = time.monotonic()
            for _ in range(4):
                dog.command(20.0, 1.0)
                time.sleep(0.05)
    finally:
        maestro.link.close()
        line.close()
    trip = dog.tripped
    assert trip is not None and trip.cause is Cause.LINK, trip
    assert trip.reason.startswith(f"the Maestro on {line.port}: no answer to Get Errors for 0.0"), trip.reason
    assert said == [trip.line]
    assert trip.neutral_s - lost <= 0.05 + 0.05 + 0.01  # a command's poll goes out within 50 ms; 50 ms to answer
    targets = line.maestro_targets()
    assert [(ch, q) for _, ch, q in targets[-2:]] == [(1, NEUTRAL_Q), (0, NEUTRAL_Q)]
    # the commands before the trip steer 20 degrees, so the first neutral pair on the wire is the trip's:
    # it arrives after the trip was found (neutral_s is stamped once the write returned, which the far
    # end may beat), and in wire order nothing but neutral follows it
    k = next(i for i in range(len(targets) - 1)
             if [(ch, q) for _, ch, q in targets[i:i + 2]] == [(1, NEUTRAL_Q), (0, NEUTRAL_Q)])
    assert targets[k][0] >= trip.found_s
    assert all(q == NEUTRAL_Q for _, _, q in targets[k:])
    assert line.data().count(0xA1) >= 4  # one Get Errors a command while one is not outstanding
