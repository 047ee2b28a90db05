"""The car's actuator calibration: pulse widths per channel, and the mapping of actions onto them.

A car config (TOML, ``[steering]`` and ``[throttle]`` tables, validated on load) gives each servo
channel its pulse limits in microseconds: ``min_us``, ``neutral_us``, ``max_us`` and ``reversed``.
Steering maps linearly from -``max_steer_deg``..+``max_steer_deg`` (degrees, left positive) onto the
pulses either side of neutral; throttle maps forward speed from 0 (neutral) to ``max_speed_mps``
onto neutral..``cap_us``, the paper's cap (pulses below 1750 us, about 1.2-1.5 m/s on its car).

:meth:`CarCalibration.pulses` is the one way an action becomes pulses, and it cannot leave the
calibration: a NaN or infinite request is neutral, anything else is clipped to the channel's limits
and the throttle to the cap (no reverse). The Maestro driver applies the same limits again to every
target it writes (:mod:`crowdpilot.robot.maestro`), so no caller can command more.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from crowdpilot.config import require


@dataclass(frozen=True)
class ChannelCalibration:
    """One servo channel: its Maestro channel number and pulse limits (microseconds)."""

    channel: int
    min_us: float = 1000.0
    neutral_us: float = 1500.0
    max_us: float = 2000.0
    reversed: bool = False  # True: a positive request moves the pulse down from neutral

    def __post_init__(self) -> None:
        require(0 <= self.channel <= 23, "channel", self.channel, "a Maestro channel, 0..23")
        require(500.0 <= self.min_us < self.neutral_us < self.max_us <= 2500.0, "pulses",
                (self.min_us, self.neutral_us, self.max_us), "500 <= min_us < neutral_us < max_us <= 2500")

    def clip(self, us: float) -> float:
        """``us`` within the channel's limits; neutral when it is not a finite number."""
        if not math.isfinite(us):
            return self.neutral_us
        return min(max(us, self.min_us), self.max_us)

    def at(self, fraction: float) -> float:
        """The pulse at ``fraction`` of the way from neutral to the limit (-1..1, clipped; the sign
        flipped when ``reversed``), in microseconds."""
        if not math.isfinite(fraction):
            return self.neutral_us
        f = min(max(fraction, -1.0), 1.0) * (-1.0 if self.reversed else 1.0)
        return self.neutral_us + f * ((self.max_us - self.neutral_us) if f >= 0 else (self.neutral_us - self.min_us))

    def fraction_of(self, us: float) -> float:
        """The inverse of :meth:`at`: where pulse ``us`` (microseconds) lies from neutral towards the
        limits, -1..1 (clipped; 0 when it is not a finite number)."""
        if not math.isfinite(us):
            return 0.0
        us = self.clip(us)
        f = (us - self.neutral_us) / ((self.max_us - self.neutral_us) if us >= self.neutral_us
                                      else (self.neutral_us - self.min_us))
        return -f if self.reversed else f


@dataclass(frozen=True)
class CarCalibration:
    """The car's two channels and the action ranges they map (degrees, m/s, microseconds)."""

    steering: ChannelCalibration = field(default_factory=lambda: ChannelCalibration(channel=0))
    throttle: ChannelCalibration = field(default_factory=lambda: ChannelCalibration(channel=1))
    max_steer_deg: float = 50.0
    max_speed_mps: float = 1.5
    # the forward cap: the throttle pulse never goes past it (towards max_us, or min_us when reversed)
    cap_us: float = 1750.0

    def __post_init__(self) -> None:
        require(self.steering.channel != self.throttle.channel, "throttle.channel", self.throttle.channel,
                "another channel than steering's")
        require(0.0 < self.max_steer_deg <= 90.0, "max_steer_deg", self.max_steer_deg, "within 0..90")
        require(0.0 < self.max_speed_mps <= 10.0, "max_speed_mps", self.max_speed_mps, "within 0..10")
        t = self.throttle
        forward_limit = t.min_us if t.reversed else t.max_us
        lo, hi = sorted((t.neutral_us, forward_limit))
        require(lo < self.cap_us <= hi, "cap_us", self.cap_us,
                f"between the throttle's neutral and its forward limit ({t.neutral_us:g}..{forward_limit:g} us)")

    def throttle_clip(self, us: float) -> float:
        """A throttle pulse within the channel's limits and no further forward than the cap."""
        t = self.throttle
        us = t.clip(us)
        return max(us, self.cap_us) if t.reversed else min(us, self.cap_us)

    def pulses(self, steer_deg: float, speed_mps: float) -> tuple[float, float]:
        """(steering us, throttle us) for an action: steering linear in degrees, throttle linear in
        forward speed from neutral to the cap; NaN or infinite requests give neutral."""
        steer = self.steering.clip(self.steering.at(steer_deg / self.max_steer_deg))
        if not math.isfinite(speed_mps):
            return steer, self.throttle.neutral_us
        t = self.throttle
        fraction = min(max(speed_mps / self.max_speed_mps, 0.0), 1.0)  # forward only
        return steer, self.throttle_clip(t.neutral_us + fraction * (self.cap_us - t.neutral_us))

    def action_of(self, steer_us: float, throttle_us: float) -> tuple[float, float]:
        """The inverse of :meth:`pulses`: (steering degrees, forward speed m/s) for a pair of pulses,
        such as a transmitter's; the speed is 0 at or behind neutral and ``max_speed_mps`` at or
        past the cap."""
        steer_deg = self.steering.fraction_of(steer_us) * self.max_steer_deg
        if not math.isfinite(throttle_us):
            return steer_deg, 0.0
        t = self.throttle
        fraction = (throttle_us - t.neutral_us) / (self.cap_us - t.neutral_us)  # the cap's sign follows reversed
        return steer_deg, min(max(fraction, 0.0), 1.0) * self.max_speed_mps

    @property
    def neutral(self) -> tuple[float, float]:
        return self.steering.neutral_us, self.throttle.neutral_us


def load_car_config(path: str | Path) -> CarCalibration:
    """A car config file's calibration (TOML; its ``[actuator]``, ``[cameras]`` and ``[takeover]``
    tables are :func:`crowdpilot.robot.config.load_robot_config`'s); ConfigError naming the file
    and the field on any mistake."""
    from crowdpilot.robot.config import load_robot_config

    return load_robot_config(path).calibration
