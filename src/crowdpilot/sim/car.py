"""The paper's RC car as a kinematic bicycle with first-order actuator lag.

Steering is in degrees, positive turns left (counter-clockwise, like the heading). Speed is in m/s,
forwards only. The reference point is the centre of the footprint; the bicycle model places it
half-way along the wheelbase.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from crowdpilot.config import require, require_positive


@dataclass(frozen=True)
class CarConfig:
    """Geometry and dynamics of the car (a 1/10 RC car like the paper's Traxxas)."""

    wheelbase_m: float = 0.33
    length_m: float = 0.55
    width_m: float = 0.30
    max_steer_deg: float = 50.0
    max_speed_mps: float = 1.5
    steer_lag_s: float = 0.08
    speed_lag_s: float = 0.25
    dt_s: float = 0.1
    substeps: int = 2

    def __post_init__(self) -> None:
        require_positive(self, "car", ("wheelbase_m", "length_m", "width_m", "max_steer_deg", "max_speed_mps", "dt_s"))
        require(self.wheelbase_m <= self.length_m, "car.wheelbase_m", self.wheelbase_m, "at most car.length_m")
        require(self.max_steer_deg < 80, "car.max_steer_deg", self.max_steer_deg, "below 80")
        require(self.steer_lag_s >= 0 and self.speed_lag_s >= 0, "car.*_lag_s", (self.steer_lag_s, self.speed_lag_s),
                "must not be negative")
        require(self.substeps >= 1, "car.substeps", self.substeps, "at least 1")

    @property
    def half_length_m(self) -> float:
        return self.length_m / 2

    @property
    def half_width_m(self) -> float:
        return self.width_m / 2


@dataclass
class CarState:
    """Pose (metres, radians), actual speed (m/s) and actual steering angle (degrees)."""

    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0
    speed_mps: float = 0.0
    steer_deg: float = 0.0

    def copy(self) -> CarState:
        return CarState(self.x, self.y, self.yaw, self.speed_mps, self.steer_deg)


def step_car(state: CarState, steer_cmd_deg: float, speed_cmd_mps: float, cfg: CarConfig) -> CarState:
    """Advance ``state`` by one control period ``cfg.dt_s`` under a held command; returns a new state."""
    h = cfg.dt_s / cfg.substeps
    a_steer = 1.0 - math.exp(-h / cfg.steer_lag_s) if cfg.steer_lag_s > 0 else 1.0
    a_speed = 1.0 - math.exp(-h / cfg.speed_lag_s) if cfg.speed_lag_s > 0 else 1.0
    lr = cfg.wheelbase_m / 2
    x, y, yaw, v, delta = state.x, state.y, state.yaw, state.speed_mps, state.steer_deg
    for _ in range(cfg.substeps):
        delta += a_steer * (steer_cmd_deg - delta)
        v += a_speed * (speed_cmd_mps - v)
        beta = math.atan(0.5 * math.tan(math.radians(delta)))
        x += v * math.cos(yaw + beta) * h
        y += v * math.sin(yaw + beta) * h
        yaw += v / lr * math.sin(beta) * h
    yaw = (yaw + math.pi) % (2 * math.pi) - math.pi
    return CarState(x, y, yaw, v, delta)


def velocity_xy(state: CarState) -> tuple[float, float]:
    """World-frame velocity of the reference point, m/s (slip angle included)."""
    beta = math.atan(0.5 * math.tan(math.radians(state.steer_deg)))
    return state.speed_mps * math.cos(state.yaw + beta), state.speed_mps * math.sin(state.yaw + beta)
