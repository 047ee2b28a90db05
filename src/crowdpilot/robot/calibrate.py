"""``crowdpilot car calibrate``: find each channel's pulses with the user and write the car config.

For steering and throttle in turn the user is asked to hold the transmitter's stick at neutral,
then at each end. With the Arduino bridge attached (``--bridge PORT``) the pulses are the
receiver's as the board measures them (the median of its reports over ``SAMPLE_S``); without it the
user types them (from the ESC's and servo's manuals, or Maestro Control Center's sliders). Then the
throttle cap (the paper's 1750 us: about 1.2-1.5 m/s) and, for a Maestro, the channels. Every
answer is checked as it is given (a pulse within 500..2500 us, the three in order, the cap between
neutral and the forward end) and asked again with a one-line reason; the file is validated by
loading it before it replaces anything. The board's own limits are compiled in: the walk-through
ends by printing the ``kCarLimits`` line for ``firmware/crowdpilot_bridge/bridge_config.h``.
"""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

from crowdpilot.data.files import write_atomically
from crowdpilot.errors import ConfigError, CrowdpilotError
from crowdpilot.robot.config import RobotConfig, load_robot_config

SAMPLE_S = 0.3  # how long the receiver's pulses are read for one answer


class CalibrationStopped(CrowdpilotError):
    """The user's input ended before the walk-through did."""


@dataclass
class Channel:
    channel: int
    min_us: float
    neutral_us: float
    max_us: float
    reversed: bool

    def toml(self, name: str) -> str:
        return (f"[{name}]\nchannel = {self.channel}\nmin_us = {self.min_us:g}\nneutral_us = {self.neutral_us:g}\n"
                f"max_us = {self.max_us:g}\nreversed = {'true' if self.reversed else 'false'}\n")


class Walkthrough:
    """The questions and answers on ``stdin``/``stdout``; ``bridge`` (open, limits unchecked) reads
    the receiver's pulses where it is given."""

    def __init__(self, stdin: TextIO, stdout: TextIO, bridge=None, sample_s: float = SAMPLE_S):
        self.stdin, self.stdout, self.bridge, self.sample_s = stdin, stdout, bridge, sample_s

    def say(self, text: str) -> None:
        self.stdout.write(text + "\n")
        self.stdout.flush()

    def line(self, prompt: str) -> str:
        self.stdout.write(prompt)
        self.stdout.flush()
        text = self.stdin.readline()
        if not text:
            raise CalibrationStopped("calibration stopped: the input ended before the walk-through (nothing written)")
        return text.strip()

    def number(self, prompt: str, default: float | None, check: Callable[[float], str | None]) -> float:
        """A number typed by the user (Enter: ``default``), asked again until ``check`` passes."""
        while True:
            text = self.line(f"{prompt}{f' [{default:g}]' if default is not None else ''}: ")
            if not text and default is not None:
                value = float(default)
            else:
                try:
                    value = float(text)
                except ValueError:
                    self.say(f"  {text!r} is not a number; try again")
                    continue
            problem = check(value) if math.isfinite(value) else f"{value} is not a finite number"
            if problem is None:
                return value
            self.say(f"  {problem}; try again")

    def pulse(self, what: str, field: int, default: float | None) -> float:
        """A pulse (us): read off the receiver through the bridge after Enter, or typed."""
        if self.bridge is None:
            return self.number(f"  {what}: pulse in us", default, _pulse_problem)
        while True:
            self.line(f"  {what}, then press Enter ")
            value = self.receiver(field)
            problem = "the receiver sends no pulses: is the transmitter on?" if value is None else _pulse_problem(value)
            if problem is None:
                self.say(f"  read {value:g} us")
                return value
            self.say(f"  {problem}; try again")

    def receiver(self, field: int) -> float | None:
        """The median of the bridge's reports of receiver channel ``field`` (0 steering, 1 throttle)
        over ``sample_s``; None if the receiver is silent."""
        end = time.monotonic() + self.sample_s
        seen: dict[float, int] = {}
        while time.monotonic() < end:
            report = self.bridge.latest
            if report is not None:
                seen[report.received_s] = (report.rc_steer_us, report.rc_throttle_us)[field]
            time.sleep(0.01)
        values = [v for v in seen.values() if v > 0]
        return float(round(statistics.median(values))) if values else None

    def channel(self, name: str, ends: tuple[str, str], default: Channel, number: int | None) -> Channel:
        self.say(f"{name}:")
        neutral = self.pulse(f"hold the {name} stick at neutral", name == "throttle", default.neutral_us)
        first = self.pulse(ends[0], name == "throttle", default.max_us if not default.reversed else default.min_us)
        second = self.pulse(ends[1], name == "throttle", default.min_us if not default.reversed else default.max_us)
        lo, hi = sorted((first, second))
        if not lo < neutral < hi:
            raise ConfigError(f"{name}: neutral {neutral:g} us is not between the ends ({lo:g}, {hi:g} us): "
                              "run the walk-through again, holding the stick as asked")
        if number is None:
            number = int(self.number(f"  the Maestro channel of {name}", default.channel,
                                     lambda v: None if v.is_integer() and 0 <= v <= 23 else "a channel 0..23"))
        # the first end is the positive one: steering left, throttle forward; below neutral means reversed
        return Channel(number, lo, neutral, hi, first < neutral)


def _pulse_problem(us: float) -> str | None:
    return None if 500 <= us <= 2500 else f"{us:g} us is outside 500..2500 us"


def _defaults(existing: RobotConfig | None) -> tuple[Channel, Channel, float]:
    if existing is None:
        return Channel(0, 1000, 1500, 2000, False), Channel(1, 1000, 1500, 2000, False), 1750.0
    c = existing.calibration
    s, t = c.steering, c.throttle
    return (Channel(s.channel, s.min_us, s.neutral_us, s.max_us, s.reversed),
            Channel(t.channel, t.min_us, t.neutral_us, t.max_us, t.reversed), c.cap_us)


def calibrate(out: str | Path, stdin: TextIO, stdout: TextIO, bridge=None, bridge_port: str = "",
              maestro_port: str = "", sample_s: float = SAMPLE_S) -> RobotConfig:
    """The walk-through (see the module docstring); writes ``out`` and returns it loaded. An
    existing ``out`` gives the defaults (Enter keeps them) and its other tables are kept."""
    out = Path(out)
    existing = load_robot_config(out) if out.exists() else None
    steer_default, throttle_default, cap_default = _defaults(existing)
    w = Walkthrough(stdin, stdout, bridge, sample_s)
    w.say("crowdpilot car calibrate: " + ("the pulses are read off the receiver through the bridge"
                                         if bridge is not None else "type each pulse in microseconds") +
          "; Enter keeps the value in brackets")
    fixed = bridge is not None  # the bridge's pins are fixed: steering on D9, throttle on D10
    steering = w.channel("steering", ("turn the steering stick fully LEFT", "turn the steering stick fully RIGHT"),
                         steer_default, 0 if fixed else None)
    throttle = w.channel("throttle", ("push the throttle to full FORWARD", "pull the throttle to full BRAKE/REVERSE"),
                         throttle_default, 1 if fixed else None)
    if steering.channel == throttle.channel:
        raise ConfigError(f"throttle.channel={throttle.channel}: the same channel as steering's")
    forward = throttle.min_us if throttle.reversed else throttle.max_us
    lo, hi = sorted((throttle.neutral_us, forward))
    default_cap = cap_default if lo < cap_default <= hi else throttle.neutral_us + 0.5 * (forward - throttle.neutral_us)
    cap = w.number("the throttle cap: the pulse the car never passes, in us (the paper: 1750)", default_cap,
                   lambda v: None if lo < v <= hi else f"{v:g} us is not between neutral and full forward "
                                                       f"({throttle.neutral_us:g}..{forward:g} us)")
    text = (f"# written by crowdpilot car calibrate\nmax_steer_deg = "
            f"{existing.calibration.max_steer_deg if existing else 50.0:g}\nmax_speed_mps = "
            f"{existing.calibration.max_speed_mps if existing else 1.5:g}\ncap_us = {cap:g}\n\n"
            + steering.toml("steering") + "\n" + throttle.toml("throttle") + "\n" + _parts(existing, bridge_port,
                                                                                        maestro_port))
    tmp = out.with_name(out.name + ".check.toml")
    tmp.write_text(text)
    try:
        load_robot_config(tmp)  # the file as written must load: a walk-through never leaves a broken config
    finally:
        tmp.unlink()
    write_atomically(out, lambda path: path.write_text(text))
    w.say(f"car config written to {out}")
    if bridge is not None or (existing is not None and existing.actuator.driver == "bridge"):
        w.say("the bridge enforces its own compiled limits: in firmware/crowdpilot_bridge/bridge_config.h set\n"
              f"  kCarLimits = {{{steering.min_us:.0f}, {steering.neutral_us:.0f}, {steering.max_us:.0f}, "
              f"{throttle.min_us:.0f}, {throttle.neutral_us:.0f}, {throttle.max_us:.0f}, {cap:.0f}, "
              f"{'true' if throttle.reversed else 'false'}}}\nand upload the sketch (docs/robot.md)")
    return load_robot_config(out)


def _parts(existing: RobotConfig | None, bridge_port: str, maestro_port: str) -> str:
    if bridge_port or maestro_port:
        driver, port = ("bridge", bridge_port) if bridge_port else ("maestro", maestro_port)
    elif existing is not None:
        driver, port = existing.actuator.driver, existing.actuator.port
    else:
        driver, port = "bridge", "/dev/ttyACM0"
    text = f'[actuator]\ndriver = "{driver}"\nport = "{port}"\n'
    if existing is not None:
        c, t = existing.cameras, existing.takeover
        text += (f'\n[cameras]\nleft = "{c.left}"\ncenter = "{c.center}"\nright = "{c.right}"\n'
                 f"capture_width = {c.capture_width}\ncapture_height = {c.capture_height}\nfps = {c.fps}\n"
                 f"timeout_s = {c.timeout_s:g}\n\n[takeover]\nstick_us = {t.stick_us:g}\n")
    return text
