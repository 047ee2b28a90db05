"""The Maestro's USB settings that make a dead host mean neutral: checked, and written over USB.

A Maestro keeps driving its last targets when the host stops talking, unless two device settings
say otherwise, and both are off from the factory (``../shared/FIELD.md``): the **serial timeout**
(no valid command for that long is an error) and each channel's **home** ("off": no pulses; a
position: that pulse, on startup and on an error). Neither is a serial command; both are USB
vendor control requests (Pololu's ``Usc`` protocol, as Maestro Control Center and ``UscCmd`` send
them):

- GET_PARAMETER ``0x81``: bmRequestType ``0xC0``, wValue 0, wIndex the parameter, wLength its size;
  the value comes back little-endian;
- SET_PARAMETER ``0x82``: bmRequestType ``0x40``, wValue the value, wIndex ``parameter + (size << 8)``;
- REINITIALIZE ``0x90``: bmRequestType ``0x40``; the new settings apply after it.

The parameters: the serial mode (3, one byte; 0 is "USB Dual Port", the mode the driver speaks),
the serial timeout (6, two bytes, in 10 ms), and channel c's home (30 + 9 c, two bytes, in quarter
microseconds; 0 is "off", 1 "ignore"). :func:`wanted` gives them for a car config; :class:`MaestroUsb`
reads and writes them through pyusb (the ``robot`` extra); :func:`instructions` says exactly what to
set in Maestro Control Center where USB cannot be reached.
"""

from __future__ import annotations

from dataclasses import dataclass

from crowdpilot.errors import CrowdpilotError
from crowdpilot.robot.calibration import CarCalibration
from crowdpilot.robot.maestro import SERIAL_TIMEOUT_PARAMETER, home_parameter

VENDOR_ID = 0x1FFB  # Pololu
PRODUCTS = {0x0089: "Micro Maestro 6", 0x008A: "Mini Maestro 12", 0x008B: "Mini Maestro 18",
            0x008C: "Mini Maestro 24"}
GET_PARAMETER, SET_PARAMETER, REINITIALIZE = 0x81, 0x82, 0x90
SERIAL_MODE_PARAMETER = 3
SERIAL_MODES = {0: "USB Dual Port", 1: "USB Chained", 2: "UART, detect baud rate", 3: "UART, fixed baud rate"}
SERIAL_TIMEOUT_S = 0.25  # a host silent this long is an error: the channels go home (neutral)


class MaestroUsbError(CrowdpilotError):
    """The Maestro cannot be reached over USB (pyusb missing, no device, no permission)."""


@dataclass(frozen=True)
class Setting:
    """One device setting: its USB parameter, size in bytes and the value the car needs."""

    name: str
    parameter: int
    size: int
    value: int

    def say(self, value: int) -> str:
        if self.parameter == SERIAL_MODE_PARAMETER:
            return SERIAL_MODES.get(value, f"mode {value}")
        if self.parameter == SERIAL_TIMEOUT_PARAMETER:
            return "off" if value == 0 else f"{value / 100:.2f} s"
        return {0: "off (no pulses)", 1: "ignore"}.get(value, f"go to {value / 4:.2f} us")


def wanted(cal: CarCalibration, timeout_s: float = SERIAL_TIMEOUT_S) -> list[Setting]:
    """The settings a car with ``cal`` needs: USB Dual Port, a serial timeout, each channel's home at neutral."""
    if not 0.01 <= timeout_s <= 655.35:
        raise CrowdpilotError(f"--timeout-s {timeout_s}: within 0.01..655.35 s (the Maestro counts in 10 ms)")
    return [Setting("serial mode", SERIAL_MODE_PARAMETER, 1, 0),
            Setting("serial timeout", SERIAL_TIMEOUT_PARAMETER, 2, round(timeout_s * 100)),
            Setting(f"channel {cal.steering.channel} (steering) home", home_parameter(cal.steering.channel), 2,
                    round(cal.steering.neutral_us * 4)),
            Setting(f"channel {cal.throttle.channel} (throttle) home", home_parameter(cal.throttle.channel), 2,
                    round(cal.throttle.neutral_us * 4))]


class MaestroUsb:
    """A Maestro's USB control interface: ``device`` is a pyusb device (anything with its ``ctrl_transfer``)."""

    def __init__(self, device, name: str = "Maestro"):
        self.device, self.name = device, name

    @classmethod
    def find(cls) -> MaestroUsb:
        """The one Maestro on USB; MaestroUsbError naming what is missing."""
        try:
            import usb.core
        except ImportError:
            raise MaestroUsbError("reaching the Maestro over USB needs pyusb: pip install pyusb (or "
                                  "'crowdpilot[robot]')") from None
        try:
            found = [d for d in usb.core.find(find_all=True, idVendor=VENDOR_ID) if d.idProduct in PRODUCTS]
        except usb.core.NoBackendError:
            raise MaestroUsbError("pyusb has no USB backend: apt-get install libusb-1.0-0") from None
        if not found:
            raise MaestroUsbError("no Maestro on USB (Pololu vendor id 1ffb): is it plugged in?")
        if len(found) > 1:
            raise MaestroUsbError(f"{len(found)} Maestros on USB: leave only the car's plugged in")
        return cls(found[0], PRODUCTS[found[0].idProduct])

    def _transfer(self, *args):
        try:
            return self.device.ctrl_transfer(*args)
        except Exception as exc:  # usb.core.USBError: errno 13 without a udev rule
            hint = (" (no permission: add a udev rule for vendor 1ffb, docs/robot.md)"
                    if getattr(exc, "errno", None) == 13 else "")
            raise MaestroUsbError(f"{self.name}: the USB request failed ({exc}){hint}") from None

    def get(self, setting: Setting) -> int:
        data = self._transfer(0xC0, GET_PARAMETER, 0, setting.parameter, setting.size)
        if len(data) != setting.size:
            raise MaestroUsbError(f"{self.name}: {setting.name}: {len(data)} bytes back, {setting.size} expected")
        return int.from_bytes(bytes(data), "little")

    def set(self, setting: Setting) -> None:
        self._transfer(0x40, SET_PARAMETER, setting.value, setting.parameter + (setting.size << 8))

    def reinitialize(self) -> None:
        self._transfer(0x40, REINITIALIZE, 0, 0)


def differences(usb: MaestroUsb, settings: list[Setting]) -> list[tuple[Setting, int]]:
    """The settings the device does not have yet, each with the value it has."""
    out = []
    for s in settings:
        have = usb.get(s)
        if have != s.value:
            out.append((s, have))
    return out


def write(usb: MaestroUsb, settings: list[Setting]) -> list[tuple[Setting, int]]:
    """Write the settings that differ, reinitialise (they apply then) and check them; returns what was changed."""
    changed = differences(usb, settings)
    for s, _ in changed:
        usb.set(s)
    if changed:
        usb.reinitialize()
    still = differences(usb, settings)
    if still:
        s, have = still[0]
        raise MaestroUsbError(f"{usb.name}: {s.name} reads {s.say(have)} after writing {s.say(s.value)}")
    return changed


def instructions(cal: CarCalibration, timeout_s: float = SERIAL_TIMEOUT_S) -> str:
    """What to set by hand in Pololu's Maestro Control Center for the same result."""
    s, t = cal.steering, cal.throttle
    return "\n".join([
        "In Pololu Maestro Control Center, with the Maestro on USB:",
        "  Serial Settings tab: Serial mode: USB Dual Port; Timeout (s): "
        f"{timeout_s:.2f} (the box beside it ticked)",
        f"  Channel Settings tab: channel {s.channel} (steering) and channel {t.channel} (throttle): Mode Servo; "
        "On startup or error: Go to",
        f"    channel {s.channel}: {s.neutral_us:.2f} us; channel {t.channel}: {t.neutral_us:.2f} us (their neutral)",
        "  then Apply Settings. (UscCmd --configure FILE does the same from a settings file saved there.)"])
