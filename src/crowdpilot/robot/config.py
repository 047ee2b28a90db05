"""The car config: its calibration and, for ``crowdpilot drive``, how its parts are reached.

One TOML file (docs/robot.md, "The car config"): the calibration at the top level and in
``[steering]``/``[throttle]`` (:mod:`crowdpilot.robot.calibration`), and three optional tables:

- ``[actuator]``: ``driver`` ("bridge": the Arduino bridge, which also reads the transmitter;
  "maestro": a Pololu Maestro) and its serial ``port``;
- ``[cameras]``: each camera's source (``left``/``right``: a V4L2 device such as ``/dev/video2``;
  ``center``: ``realsense``, ``realsense:<serial>`` or a V4L2 device), the capture size and rate,
  and how long a camera may give no fresh frame before the watchdog stops the car;
- ``[takeover]``: how far a stick must leave its neutral pulse for the human to take over (the
  bridge's own band is 150 us; a smaller one here takes over sooner, from the host);
- ``[watchdog]``: how long the loop may give no command, and the bridge no report, before the
  watchdog stops the car (:mod:`crowdpilot.robot.watchdog`).

Validated on load; a mistake is one line naming the file, the field and the value.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from crowdpilot.config import from_mapping, require, require_positive
from crowdpilot.errors import ConfigError
from crowdpilot.robot.calibration import CarCalibration

DRIVERS = ("bridge", "maestro")
TABLES = ("actuator", "cameras", "takeover", "watchdog")


@dataclass(frozen=True)
class ActuatorConfig:
    driver: str = "bridge"
    port: str = "/dev/ttyACM0"  # a serial device, or any pyserial URL

    def __post_init__(self) -> None:
        require(self.driver in DRIVERS, "actuator.driver", self.driver, f"one of {', '.join(DRIVERS)}")
        require(bool(self.port), "actuator.port", self.port, "a serial port such as /dev/ttyACM0")


@dataclass(frozen=True)
class CameraConfig:
    left: str = "/dev/video2"
    center: str = "realsense"
    right: str = "/dev/video4"
    capture_width: int = 640  # pixels asked of each camera; frames are resized to the policy's size
    capture_height: int = 480
    fps: int = 30
    timeout_s: float = 0.15  # no fresh frame for this long: the watchdog stops the car

    def __post_init__(self) -> None:
        require_positive(self, "cameras", ("capture_width", "capture_height", "fps", "timeout_s"))
        for name in ("left", "center", "right"):
            require(bool(getattr(self, name)), f"cameras.{name}", getattr(self, name),
                    "a V4L2 device (/dev/video2), realsense or realsense:<serial>")

    @property
    def sources(self) -> dict[str, str]:
        return {"left": self.left, "center": self.center, "right": self.right}


@dataclass(frozen=True)
class TakeoverConfig:
    stick_us: float = 150.0  # a stick this far from its neutral pulse: the human holds control

    def __post_init__(self) -> None:
        require(0.0 < self.stick_us <= 500.0, "takeover.stick_us", self.stick_us, "within 0..500 us (0 excluded)")


@dataclass(frozen=True)
class WatchdogConfig:
    # no command for this long stops the car; at most 0.19 s, so that neutral is out within 200 ms
    # of the last command. A slower computer (inference spikes) needs more, a faster one less
    stall_s: float = 0.15
    link_timeout_s: float = 0.1  # no report from the bridge (every 20 ms) for this long stops the car

    def __post_init__(self) -> None:
        require(0.05 <= self.stall_s <= 0.19, "watchdog.stall_s", self.stall_s,
                "within 0.05..0.19 s (neutral within 200 ms of the last command)")
        require(0.03 <= self.link_timeout_s <= 0.19, "watchdog.link_timeout_s", self.link_timeout_s,
                "within 0.03..0.19 s (the bridge reports every 20 ms)")


@dataclass(frozen=True)
class _Parts:
    actuator: ActuatorConfig = field(default_factory=ActuatorConfig)
    cameras: CameraConfig = field(default_factory=CameraConfig)
    takeover: TakeoverConfig = field(default_factory=TakeoverConfig)
    watchdog: WatchdogConfig = field(default_factory=WatchdogConfig)


@dataclass(frozen=True)
class RobotConfig:
    """A whole car config file."""

    calibration: CarCalibration
    actuator: ActuatorConfig = field(default_factory=ActuatorConfig)
    cameras: CameraConfig = field(default_factory=CameraConfig)
    takeover: TakeoverConfig = field(default_factory=TakeoverConfig)
    watchdog: WatchdogConfig = field(default_factory=WatchdogConfig)
    path: str = ""


def read_toml(path: str | Path) -> dict:
    path = Path(path)
    try:
        return tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such car config") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: a folder, not a car config file") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None


def load_robot_config(path: str | Path) -> RobotConfig:
    """A car config file (TOML) with its parts; ConfigError naming the file, field and value."""
    data = read_toml(path)
    parts = from_mapping(_Parts, {k: data.pop(k) for k in TABLES if k in data}, source=str(path))
    calibration = from_mapping(CarCalibration, data, source=str(path))
    return RobotConfig(calibration, parts.actuator, parts.cameras, parts.takeover, parts.watchdog, str(path))
