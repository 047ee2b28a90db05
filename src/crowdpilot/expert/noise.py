"""Steering noise injected while the expert demonstrates, so the demonstrations show recoveries.

The expert's own driving never leaves its line, so behaviour cloning never sees how to come back to
it (the three cameras show only small offsets). As conditional imitation learning collected its
data (Codevilla et al. 2018, after DART, Laskey et al. 2017), the executed steering gets short
triangular impulses now and then while the *label* stays the expert's action for the state it is
in: the car drifts off, the expert steers back, and the recording keeps both (``expert_*`` the
label, ``executed_*`` what the car did).

An impulse starts with probability ``rate_per_s * dt`` on each step with none running, lasts a
duration drawn from ``duration_s``, and adds a steering offset that rises linearly from 0 to a peak
drawn from ``peak_deg`` (either side alike) at its midpoint and falls back to 0 at its end. The
draws come from the episode's seed alone, so a collection is repeatable.

:class:`LateBypass` perturbs the decision instead of the steering: in a share of the episodes the
car is driven by an expert whose bypass of an oncoming walker starts late (a distance drawn per
episode), while the label stays the nominal expert's. The nominal expert is on its bypass line
long before the walker, so its demonstrations never show the state a learner that swerves late is
in (the car still on the centre line a few metres before the walker) nor the hard swerve the
expert answers it with; these do.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crowdpilot.config import require


@dataclass(frozen=True)
class SteeringNoise:
    """Triangular steering impulses (per second, seconds, degrees); ``rate_per_s = 0`` turns them off."""

    rate_per_s: float = 0.0
    duration_s: tuple[float, float] = (0.5, 1.5)
    peak_deg: tuple[float, float] = (8.0, 20.0)

    def __post_init__(self) -> None:
        require(self.rate_per_s >= 0, "noise.rate_per_s", self.rate_per_s, "must not be negative (0: off)")
        require(0 < self.duration_s[0] <= self.duration_s[1], "noise.duration_s", self.duration_s,
                "two durations, 0 < low <= high")
        require(0 <= self.peak_deg[0] <= self.peak_deg[1], "noise.peak_deg", self.peak_deg,
                "two angles, 0 <= low <= high")

    @property
    def active(self) -> bool:
        return self.rate_per_s > 0


class NoiseInjector:
    """One episode's impulses: ``injector(t_s, action) -> executed action`` once per step."""

    def __init__(self, cfg: SteeringNoise, seed: int, dt_s: float, max_steer_deg: float):
        self.cfg, self.dt_s, self.max_steer_deg = cfg, dt_s, max_steer_deg
        self._rng = np.random.default_rng([seed, 0xDA27])
        self._start: float | None = None
        self._length = self._peak = 0.0

    def offset_deg(self, t_s: float) -> float:
        """The steering offset at sim time ``t_s`` (degrees); call with increasing times."""
        if self._start is not None and t_s - self._start >= self._length - 1e-9:
            self._start = None
        if self._start is None and self.cfg.active and self._rng.random() < self.cfg.rate_per_s * self.dt_s:
            self._start, self._length = t_s, float(self._rng.uniform(*self.cfg.duration_s))
            self._peak = float(self._rng.choice((-1.0, 1.0)) * self._rng.uniform(*self.cfg.peak_deg))
        if self._start is None:
            return 0.0
        u = (t_s - self._start) / self._length
        return self._peak * (1.0 - abs(2.0 * u - 1.0))

    def __call__(self, t_s: float, action: tuple[float, float]) -> tuple[float, float]:
        offset = self.offset_deg(t_s)
        if offset == 0.0:
            return action
        steer = float(np.clip(action[0] + offset, -self.max_steer_deg, self.max_steer_deg))
        return steer, action[1]


@dataclass(frozen=True)
class LateBypass:
    """Demonstrations that decide late: with probability ``share`` an episode is driven by the
    expert with its bypass of an oncoming walker starting ``start_m`` metres before the walker
    (drawn per episode from the range, uniformly) instead of ``ExpertConfig.bypass_start_m``; the
    labels stay the nominal expert's. ``share = 0`` turns it off."""

    share: float = 0.0
    start_m: tuple[float, float] = (5.0, 9.0)

    def __post_init__(self) -> None:
        require(0.0 <= self.share <= 1.0, "late_bypass.share", self.share, "within 0..1 (0: off)")
        require(0 < self.start_m[0] <= self.start_m[1], "late_bypass.start_m", self.start_m,
                "two distances, 0 < low <= high")

    @property
    def active(self) -> bool:
        return self.share > 0

    def draw(self, seed: int) -> float | None:
        """The executed bypass start (metres) of episode ``seed``, or None where it is driven as labelled."""
        if not self.active:
            return None
        rng = np.random.default_rng([seed, 0x1A7E])
        return float(rng.uniform(*self.start_m)) if rng.random() < self.share else None
