"""The Maestro's USB settings: the exact control requests (bmRequestType, bRequest, wValue, wIndex,
wLength) against a fake USB device that keeps the parameters as a Maestro does, the check that
says what differs, and the instructions for Maestro Control Center."""

from __future__ import annotations

import pytest

from crowdpilot.robot.calibration import CarCalibration, ChannelCalibration
from crowdpilot.robot.maestro_usb import MaestroUsb, MaestroUsbError, differences, instructions, wanted, write

CAL = CarCalibration(steering=ChannelCalibration(channel=0, min_us=1100, neutral_us=1512, max_us=1900),
                     throttle=ChannelCalibration(channel=3, min_us=1000, neutral_us=1496, max_us=2000))


class FakeUsbMaestro:
    """pyusb's ``ctrl_transfer`` as a factory-fresh Maestro answers it: every request kept, the
    parameters (little-endian bytes by index) read back, written ones applied at reinitialise."""

    def __init__(self, fail_errno: int | None = None):
        self.requests: list[tuple] = []
        self.bytes = {3: b"\x00", 6: b"\x00\x00", 30: b"\x00\x00", 57: b"\x00\x00"}  # dual port, timeout off, home off
        self.pending: dict[int, bytes] = {}
        self.fail_errno = fail_errno

    def ctrl_transfer(self, request_type, request, value=0, index=0, data_or_length=None):
        self.requests.append((request_type, request, value, index, data_or_length))
        if self.fail_errno is not None:
            error = OSError(self.fail_errno, "Access denied (insufficient permissions)")
            raise error
        if (request_type, request) == (0xC0, 0x81):
            return bytearray(self.bytes[index][:data_or_length])
        if (request_type, request) == (0x40, 0x82):
            parameter, size = index & 0xFF, index >> 8
            self.pending[parameter] = value.to_bytes(size, "little")
            return 0
        if (request_type, request) == (0x40, 0x90):
            self.bytes.update(self.pending)
            return 0
        raise AssertionError(f"unexpected request {request_type:#x} {request:#x}")


def test_the_settings_are_written_with_pololus_requests_and_read_back():
    device = FakeUsbMaestro()
    usb = MaestroUsb(device)
    settings = wanted(CAL, 0.25)
    assert [(s.parameter, s.size, s.value) for s in settings] == [(3, 1, 0), (6, 2, 25), (30, 2, 6048), (57, 2, 5984)]
    changed = write(usb, settings)
    assert [s.name for s, _ in changed] == ["serial timeout", "channel 0 (steering) home", "channel 3 (throttle) home"]
    writes = [r for r in device.requests if r[1] != 0x81]
    assert writes == [(0x40, 0x82, 25, 6 | 2 << 8, None),  # 0.25 s in 10 ms units; wIndex: parameter + size << 8
                      (0x40, 0x82, 6048, 30 | 2 << 8, None),  # 1512 us in quarter-us: servo 0's home
                      (0x40, 0x82, 5984, 57 | 2 << 8, None),  # 1496 us: servo 3's home, 30 + 9 * 3
                      (0x40, 0x90, 0, 0, None)]  # reinitialise: they apply
    reads = [r for r in device.requests if r[1] == 0x81]
    assert reads[:4] == [(0xC0, 0x81, 0, 3, 1), (0xC0, 0x81, 0, 6, 2), (0xC0, 0x81, 0, 30, 2), (0xC0, 0x81, 0, 57, 2)]
    assert differences(usb, settings) == []
    assert write(usb, settings) == []  # already set: nothing written, no reinitialise
    assert device.requests[-1][1] == 0x81


def test_the_check_says_what_differs_and_how_to_set_it_by_hand():
    usb = MaestroUsb(FakeUsbMaestro())
    wrong = differences(usb, wanted(CAL))
    assert [f"{s.name}: {s.say(have)} -> {s.say(s.value)}" for s, have in wrong] == [
        "serial timeout: off -> 0.25 s", "channel 0 (steering) home: off (no pulses) -> go to 1512.00 us",
        "channel 3 (throttle) home: off (no pulses) -> go to 1496.00 us"]
    text = instructions(CAL)
    assert "Serial mode: USB Dual Port; Timeout (s): 0.25" in text
    assert "channel 0: 1512.00 us; channel 3: 1496.00 us" in text


def test_no_permission_is_one_line_with_the_fix():
    with pytest.raises(MaestroUsbError) as err:
        differences(MaestroUsb(FakeUsbMaestro(fail_errno=13)), wanted(CAL))
    assert "no permission: add a udev rule for vendor 1ffb" in str(err.value) and "\n" not in str(err.value)
