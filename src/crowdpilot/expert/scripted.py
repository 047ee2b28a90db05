"""The privileged scripted expert: the simulated human who labels, drives and takes over.

It reads the simulator's true state (:class:`~crowdpilot.sim.world.PrivilegedState`) and gives
what the paper's human gives:

- ``subtask(state)``: ``mu*(s)``, the current sub-task;
- ``act(state)``: ``pi*(s)``, a (steering_deg, speed_mps) action from a planner: pure-pursuit
  tracking of a lateral target (the centre, or a bypass line beside an oncoming walker) and speed
  control (cruise, follow at a gap, yield to a crosser, and a safety governor that slows for anyone
  predicted to come within ``safety_margin_m``);
- ``takeover(state, learner_action)``: whether a human would intervene now, because the learner's
  action held for ``gate_horizon_s`` is predicted to collide, break an encounter's clearance or leave
  the path, or because it differs from the expert's by a large margin for ``gate_error_duration_s``.
  A danger must persist for ``reaction_delay_s`` before the gate fires (the human's reaction time).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from crowdpilot.expert.config import ExpertConfig
from crowdpilot.labels import SubTask
from crowdpilot.sim.car import CarConfig, CarState, step_car
from crowdpilot.sim.geometry import box_distance, to_car_frame
from crowdpilot.sim.scenarios import ScenarioConfig
from crowdpilot.sim.world import EncounterInfo, PrivilegedState, WorldConfig


@dataclass(frozen=True)
class Takeover:
    """The gate's verdict: ``fire`` once a danger has lasted the reaction delay; ``reason`` says why."""

    fire: bool
    danger: bool
    reason: str = ""


@dataclass
class _Memory:
    danger_since: float | None = None
    error_since: float | None = None
    bypass_side: dict[int, float] = field(default_factory=dict)


class ScriptedExpert:
    """Privileged expert for the simulated campus; ``reset()`` between episodes."""

    def __init__(self, cfg: ExpertConfig = ExpertConfig(), car: CarConfig = CarConfig(),
                 scenario: ScenarioConfig = ScenarioConfig()):
        self.cfg = cfg
        self.car = car
        self.rules = scenario
        self._mem = _Memory()

    @classmethod
    def of(cls, world: WorldConfig) -> ScriptedExpert:
        """The expert of ``world``: its settings, car and scenario rules."""
        return cls(world.expert, world.car, world.scenario)

    def reset(self) -> None:
        self._mem = _Memory()

    # -- mu* --------------------------------------------------------------------------------------
    def subtask(self, state: PrivilegedState) -> SubTask:
        return state.subtask

    # -- pi* --------------------------------------------------------------------------------------
    def act(self, state: PrivilegedState) -> tuple[float, float]:
        """The expert's (steering_deg, speed_mps) for this state."""
        lateral = self._lateral_target(state)
        steer = self._pursue(state, lateral)
        speed = self._speed(state, lateral)
        return steer, speed

    def _lateral_target(self, state: PrivilegedState) -> float:
        c, hw = self.car, state.route.half_width_m
        limit = hw - c.half_width_m - 0.08
        target = 0.0
        for enc in state.encounters:
            if enc.kind is not SubTask.CONFRONTING or enc.done:
                continue
            ahead = enc.ped_s - state.car_s
            if ahead > self.cfg.bypass_start_m or ahead < -1.0:
                continue
            need = float(state.ped_radius[enc.ped]) + c.half_width_m + self.rules.confront_clearance_m \
                + self.cfg.bypass_margin_m
            side = self._mem.bypass_side.get(enc.ped)
            if side is None:  # decided once, bypass_start_m before the walker, and kept to
                side = self._mem.bypass_side[enc.ped] = self.bypass_side(enc)
            target = float(np.clip(enc.ped_d + side * need, -limit, limit))
        return target

    def decided_side(self, ped: int) -> float | None:
        """The side (-1 right, +1 left) this expert decided to pass oncoming walker ``ped`` on in the
        current episode, or None before it decided (``bypass_start_m`` before the walker)."""
        return self._mem.bypass_side.get(ped)

    def bypass_side(self, enc: EncounterInfo) -> float:
        """The side (-1 right, +1 left of the path's centre line) to pass an oncoming walker on: the
        one with more room."""
        return -1.0 if enc.ped_d > 0 else 1.0

    def _pursue(self, state: PrivilegedState, lateral: float) -> float:
        c, car = self.car, state.car
        look = self.cfg.lookahead_m + self.cfg.lookahead_per_mps * car.speed_mps
        gx, gy = state.route.point(state.car_s + look, lateral)
        cy, sy = math.cos(car.yaw), math.sin(car.yaw)
        lx, ly = cy * (gx - car.x) + sy * (gy - car.y), -sy * (gx - car.x) + cy * (gy - car.y)
        kappa = 2.0 * ly / max(lx * lx + ly * ly, 1e-6)
        lr = c.wheelbase_m / 2
        beta = math.asin(float(np.clip(kappa * lr, -0.99, 0.99)))
        steer = math.degrees(math.atan(2.0 * math.tan(beta)))
        return float(np.clip(steer, -c.max_steer_deg, c.max_steer_deg))

    def _speed(self, state: PrivilegedState, lateral: float) -> float:
        cfg = self.cfg
        v = cfg.cruise_mps
        ahead = state.route.curvature[state.route.index(state.car_s + np.arange(0.0, 3.0, 0.5))]
        k = float(np.abs(ahead).max())
        if k > 1e-6:
            v = min(v, math.sqrt(cfg.max_lateral_accel_mps2 / k))
        for enc in state.encounters:
            if enc.done:
                continue
            if enc.kind is SubTask.CONFRONTING and -1.0 < enc.ped_s - state.car_s < 6.0:
                v = min(v, cfg.pass_speed_mps)
            elif enc.kind is SubTask.PEDESTRIAN_FOLLOWING and enc.ped_s > state.car_s:
                v = min(v, self._follow_speed(state, enc))
            elif enc.kind is SubTask.CROSSING:
                v = min(v, self._yield_speed(state, enc))
        return self._govern(state, lateral, v)

    def _follow_speed(self, state: PrivilegedState, enc: EncounterInfo) -> float:
        c = self.car
        gap = enc.ped_s - state.car_s - float(state.ped_radius[enc.ped]) - c.half_length_m
        h = float(state.route.heading_at(enc.ped_s))
        v_lead = float(state.ped_velocity[enc.ped] @ np.array([math.cos(h), math.sin(h)]))
        return float(np.clip(v_lead + self.cfg.follow_gain_per_s * (gap - self.cfg.follow_gap_m), 0.0,
                             c.max_speed_mps))

    def _yield_speed(self, state: PrivilegedState, enc: EncounterInfo) -> float:
        c, cfg = self.car, self.cfg
        r = float(state.ped_radius[enc.ped])
        clear = r + c.half_width_m + self.rules.cross_clearance_m + cfg.crosser_clear_margin_m
        if (enc.ped_d - state.car_d) * enc.heading_d > clear:
            return c.max_speed_mps  # the crosser is past the car's lane, walking away
        if state.car_s - enc.anchor_s > r + c.half_length_m:
            return c.max_speed_mps  # already past the crossing line
        stop_s = enc.anchor_s - (r + c.half_length_m + self.rules.cross_clearance_m + cfg.yield_margin_m)
        return max(0.0, cfg.yield_gain_per_s * (stop_s - state.car_s))

    def _govern(self, state: PrivilegedState, lateral: float, v: float) -> float:
        """Largest of v, 0.6v, 0.3v, 0 whose predicted track keeps everyone beyond the safety margin."""
        cfg, c = self.cfg, self.car
        if len(state.ped_xy) == 0 or v <= 0.0:
            return max(v, 0.0)
        t = np.arange(1, int(cfg.safety_horizon_s / c.dt_s) + 1) * c.dt_s  # (T,)
        peds = state.ped_xy[None, :, :] + t[:, None, None] * state.ped_velocity[None, :, :]  # (T, N, 2)
        d_t = lateral + (state.car_d - lateral) * np.exp(-t / 1.0)
        body = math.hypot(c.half_length_m, c.half_width_m) * 0.75
        leader = {e.ped for e in state.encounters if e.kind is SubTask.PEDESTRIAN_FOLLOWING}
        mask = np.array([i not in leader for i in range(len(state.ped_xy))])
        if not mask.any():
            return v
        scales = np.array([1.0, 0.6, 0.3])
        car_xy = state.route.to_world(state.car_s + v * scales[:, None] * t[None, :], d_t[None, :])  # (3, T, 2)
        rel = peds[None, :, mask, :] - car_xy[:, :, None, :]
        gap = np.sqrt(np.einsum("ktnj,ktnj->ktn", rel, rel)) - state.ped_radius[mask] - body
        safe = gap.min(axis=(1, 2)) > cfg.safety_margin_m
        return float(scales[np.argmax(safe)] * v) if safe.any() else 0.0

    # -- the takeover gate ------------------------------------------------------------------------
    def takeover(self, state: PrivilegedState, learner_action: tuple[float, float],
                 expert_action: tuple[float, float] | None = None) -> Takeover:
        """Would the human take over from ``learner_action`` now? Call once per step."""
        cfg = self.cfg
        reason = self._predict_danger(state, learner_action)
        expert_action = expert_action if expert_action is not None else self.act(state)
        large = (abs(learner_action[0] - expert_action[0]) > cfg.gate_steer_error_deg
                 or abs(learner_action[1] - expert_action[1]) > cfg.gate_speed_error_mps)
        mem = self._mem
        if large:
            mem.error_since = state.t_s if mem.error_since is None else mem.error_since
            if reason is None and state.t_s - mem.error_since >= cfg.gate_error_duration_s - 1e-9:
                reason = f"action differs from the expert's for {cfg.gate_error_duration_s:.1f} s"
        else:
            mem.error_since = None
        if reason is None:
            mem.danger_since = None
            return Takeover(False, False)
        mem.danger_since = state.t_s if mem.danger_since is None else mem.danger_since
        fire = state.t_s - mem.danger_since >= cfg.reaction_delay_s - 1e-9
        return Takeover(fire, True, reason)

    def _predict_danger(self, state: PrivilegedState, action: tuple[float, float]) -> str | None:
        """Why holding ``action`` for the gate's horizon is a mistake (leaving the path, or coming
        within a person's threshold: an encounter's clearance, else ``gate_margin_m``), or None."""
        cfg, c = self.cfg, self.car
        steps = int(round(cfg.gate_horizon_s / c.dt_s))
        car: CarState = state.car
        poses = np.empty((steps, 3))
        for k in range(steps):
            car = step_car(car, action[0], action[1], c)
            poses[k] = car.x, car.y, car.yaw
        route = state.route
        _, d = route.project_many(poses[:, :2], int(route.index(state.car_s)))
        off = np.flatnonzero(np.abs(d) > route.half_width_m - cfg.gate_path_margin_m)
        if len(off):
            return f"about to leave the path in {(off[0] + 1) * c.dt_s:.1f} s"
        if len(state.ped_xy) == 0:
            return None
        threshold = np.full(len(state.ped_xy), cfg.gate_margin_m)
        for enc in state.encounters:
            if enc.done:
                continue
            threshold[enc.ped] = {SubTask.CONFRONTING: self.rules.confront_clearance_m,
                                  SubTask.CROSSING: self.rules.cross_clearance_m,
                                  SubTask.PEDESTRIAN_FOLLOWING: self.rules.follow_min_gap_m}[enc.kind]
        # every step of the horizon at once: people (K, N, 2) moved on at their velocity, in the
        # frame of the car's pose at that step
        ahead_s = (np.arange(steps) + 1) * c.dt_s
        peds = state.ped_xy[None] + ahead_s[:, None, None] * state.ped_velocity[None]
        local = to_car_frame(peds, poses[:, 0, None], poses[:, 1, None], poses[:, 2, None])
        gap = box_distance(local, c.half_length_m, c.half_width_m) - state.ped_radius
        near = np.flatnonzero((gap < threshold).any(axis=1))
        if not len(near):
            return None
        k = int(near[0])
        i = int(np.argmin(gap[k] - threshold))
        return (f"predicted to come within {max(gap[k, i], 0.0):.2f} m of pedestrian {i} "
                f"in {(k + 1) * c.dt_s:.1f} s")
