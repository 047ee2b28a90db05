"""The scripted expert's settings: its planner and its takeover gate. Apart from the expert itself
so a world (:class:`~crowdpilot.sim.world.WorldConfig`) can carry them without importing the
simulator-reading planner: the same expert demonstrates, takes over and judges the protocol's attempts."""

from __future__ import annotations

from dataclasses import dataclass

from crowdpilot.config import require, require_positive


@dataclass(frozen=True)
class ExpertConfig:
    """Planner and takeover-gate parameters (metres, seconds, m/s, degrees)."""

    cruise_mps: float = 1.2
    pass_speed_mps: float = 0.9
    lookahead_m: float = 0.8
    lookahead_per_mps: float = 0.5
    max_lateral_accel_mps2: float = 1.5
    bypass_margin_m: float = 0.22
    bypass_start_m: float = 9.0
    follow_gap_m: float = 1.3
    follow_gain_per_s: float = 0.9
    yield_margin_m: float = 0.45
    yield_gain_per_s: float = 0.9
    crosser_clear_margin_m: float = 0.4
    safety_horizon_s: float = 2.0
    safety_margin_m: float = 0.3
    gate_horizon_s: float = 1.5
    gate_margin_m: float = 0.05
    gate_path_margin_m: float = 0.05
    gate_steer_error_deg: float = 20.0
    gate_speed_error_mps: float = 0.6
    gate_error_duration_s: float = 1.0
    reaction_delay_s: float = 0.3

    def __post_init__(self) -> None:
        require_positive(self, "expert", ("cruise_mps", "pass_speed_mps", "lookahead_m", "follow_gap_m",
                                          "gate_horizon_s", "safety_horizon_s", "gate_error_duration_s"))
        require(self.reaction_delay_s >= 0, "expert.reaction_delay_s", self.reaction_delay_s, "must not be negative")
