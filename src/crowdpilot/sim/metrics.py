"""Episode metrics of social navigation, accumulated step by step.

Distances are surface distances (centre distance minus the person's radius, to the car's footprint
rectangle), in metres. Proxemic bands follow HuNavSim: intimate below 0.45 m, personal below 1.2 m;
each fraction is the share of steps whose closest person is inside the band. Jerk is the second
finite difference of the car's speed divided by dt squared (m/s^3), so it does not depend on the
control rate; lateral deviation is the mean absolute offset from the path centre.
"""

from __future__ import annotations

import math

import numpy as np

INTIMATE_M = 0.45
PERSONAL_M = 1.2


class EpisodeMetrics:
    def __init__(self, dt_s: float):
        self.dt_s = dt_s
        self.steps = 0
        self.path_length_m = 0.0
        self.min_surface_m = math.inf
        self._intimate = 0
        self._personal = 0
        self._abs_d = 0.0
        self._speeds = [0.0]

    def update(self, moved_m: float, speed_mps: float, lateral_m: float, closest_surface_m: float) -> None:
        self.steps += 1
        self.path_length_m += moved_m
        self.min_surface_m = min(self.min_surface_m, closest_surface_m)
        self._intimate += closest_surface_m < INTIMATE_M
        self._personal += closest_surface_m < PERSONAL_M
        self._abs_d += abs(lateral_m)
        self._speeds.append(speed_mps)

    def summary(self) -> dict[str, float]:
        n = max(self.steps, 1)
        v = np.asarray(self._speeds)
        jerk = np.diff(v, n=2) / self.dt_s**2 if len(v) >= 3 else np.zeros(1)
        return {
            "time_s": round(self.steps * self.dt_s, 6),
            "path_length_m": self.path_length_m,
            "mean_speed_mps": self.path_length_m / (n * self.dt_s),
            "min_surface_distance_m": self.min_surface_m,
            "intimate_fraction": self._intimate / n,
            "personal_fraction": self._personal / n,
            "mean_lateral_deviation_m": self._abs_d / n,
            "mean_abs_jerk_mps3": float(np.mean(np.abs(jerk))),
            "max_abs_jerk_mps3": float(np.max(np.abs(jerk))),
        }
