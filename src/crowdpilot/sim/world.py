"""The simulated world without pixels: campus, car, crowd and encounters, advanced at 10 Hz.

:class:`World` is the state-only core of the environment; the renderer and the gymnasium wrapper
sit on top of it. Its :meth:`World.privileged` snapshot is what the scripted expert sees.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from crowdpilot.config import require
from crowdpilot.expert.config import ExpertConfig
from crowdpilot.labels import Outcome, SubTask
from crowdpilot.sim.campus import Campus, generate_campus
from crowdpilot.sim.car import CarConfig, CarState, step_car, velocity_xy
from crowdpilot.sim.crowd import BackgroundWalkers, Crowd, PedestrianSpec, random_pedestrian, square_obstacle
from crowdpilot.sim.geometry import Route, box_distance, box_segment_distance, range_and_bearing, to_car_frame
from crowdpilot.sim.metrics import EpisodeMetrics
from crowdpilot.sim.recorded import ReplayedCrowd, load_recording
from crowdpilot.sim.regions import RegionConfig
from crowdpilot.sim.scenarios import (
    Confronting,
    Crossing,
    Encounter,
    EncounterView,
    Following,
    Scenario,
    ScenarioConfig,
    build_encounters,
    plan_scenario,
)


@dataclass(frozen=True)
class WorldConfig:
    """The car, the scenario rules, the scripted expert who plays the human (demonstrates, takes
    over, and judges the protocol's attempts) and the episode limits."""

    car: CarConfig = field(default_factory=CarConfig)
    scenario: ScenarioConfig = field(default_factory=ScenarioConfig)
    expert: ExpertConfig = field(default_factory=ExpertConfig)
    end_margin_m: float = 0.5
    time_limit_s: float | None = None  # None: route length / min speed + 20 s

    def __post_init__(self) -> None:
        require(self.end_margin_m >= 0, "end_margin_m", self.end_margin_m, "must not be negative")
        require(self.time_limit_s is None or self.time_limit_s > 0, "time_limit_s", self.time_limit_s,
                "must be positive")


@dataclass(frozen=True)
class EncounterInfo:
    """One encounter as the expert sees it (arc lengths and offsets in metres)."""

    kind: SubTask
    ped: int
    ped_s: float
    ped_d: float
    anchor_s: float  # crossing: the crossing's arc length; otherwise the start
    active: bool
    started: bool
    done: bool  # passed, left the path, or crossed clear of the car
    heading_d: float = 0.0  # crossing: +1 walking to the left, -1 to the right


def _frozen(a: np.ndarray) -> np.ndarray:
    view = a.view()
    view.flags.writeable = False
    return view


def _same(a, b) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return bool(np.array_equal(a, b))
    if isinstance(a, Route) and isinstance(b, Route):
        return a is b or (np.array_equal(a.xy, b.xy) and a.half_width_m == b.half_width_m)
    return bool(a == b)


@dataclass(frozen=True, eq=False)
class PrivilegedState:
    """The true state of the world at one step (copies: safe to keep); equal when every field is."""

    t_s: float
    car: CarState
    car_s: float
    car_d: float
    route: Route
    ped_xy: np.ndarray
    ped_velocity: np.ndarray
    ped_radius: np.ndarray
    ped_aware: np.ndarray
    subtask: SubTask
    encounters: tuple[EncounterInfo, ...]
    obstacle_xy: np.ndarray
    obstacle_radius: np.ndarray

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, PrivilegedState):
            return NotImplemented
        return all(_same(getattr(self, f), getattr(other, f)) for f in self.__dataclass_fields__)

    __hash__ = None  # type: ignore[assignment]


class World:
    """One episode of ``scenario`` in ``region`` drawn by ``seed``; deterministic for a seed.

    ``standing`` adds people who stand still at route coordinates (s, d) in metres, e.g. to
    block a path on purpose. ``layout_seed``, when given, draws the campus (the road's geometry,
    trees and objects) from it instead of ``seed``, so attempts on one road differ only in their
    people: the evaluation's "same road, 20 attempts".
    """

    def __init__(self, scenario: Scenario, region: RegionConfig, seed: int, cfg: WorldConfig = WorldConfig(),
                 standing: tuple[tuple[float, float], ...] = (), layout_seed: int | None = None):
        self.scenario = scenario
        self.seed = seed
        self.cfg = cfg
        # a fifth stream for the look: the first four (and so every layout and crowd) are as before
        plan_rng, layout_rng, crowd_rng, enc_rng, look_rng, replay_rng = (
            np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(6))  # the first five as before
        region = region.episode_look(look_rng)  # the region's randomisation, if any: this episode's look
        self.region = region
        if layout_seed is not None:
            layout_rng = np.random.default_rng(np.random.SeedSequence(layout_seed).spawn(4)[1])
        plan = plan_scenario(scenario, region.layout.route_length_m, plan_rng, cfg.scenario)
        self.campus: Campus = generate_campus(region, layout_rng, plan.route_length_m, plan.crossing_s)
        route = self.campus.route
        self.route = route
        bg_specs, bg_xy, lanes, dirs = self._place_background(crowd_rng)
        self.n_background = len(bg_specs)
        self.encounters: list[Encounter]
        self.encounters, enc_xy = build_encounters(plan, route, len(bg_specs), enc_rng, cfg.scenario)
        still = [random_pedestrian(crowd_rng, (0.8, 0.8), aware=False) for _ in standing]
        still_xy = np.array([route.to_world(sd[0], sd[1]) for sd in standing]).reshape(-1, 2)
        car = cfg.car
        # recorded people, last: every other index is what it is without them
        self.replay: ReplayedCrowd | None = None
        replay_specs: list[PedestrianSpec] = []
        replay_xy = np.zeros((0, 2))
        if cfg.scenario.recorded_crowd:
            self.replay = ReplayedCrowd(load_recording(cfg.scenario.recorded_crowd, car.dt_s), route, replay_rng)
            replay_specs = [random_pedestrian(replay_rng, aware=False) for _ in range(len(self.replay))]
            replay_xy, _ = self.replay.at(0, (0.0, 0.0))
        self.specs: list[PedestrianSpec] = bg_specs + plan.specs + still + replay_specs
        self._replay_idx = np.arange(len(self.specs) - len(replay_specs), len(self.specs))
        obstacles = [square_obstacle(o.xy, o.radius_m) for o in self.campus.obstacles]
        self.crowd = Crowd(self.specs, np.concatenate([bg_xy, enc_xy, still_xy, replay_xy]),
                           math.hypot(car.half_length_m, car.half_width_m), car.dt_s, obstacles)
        self.walkers = (BackgroundWalkers(route, lanes, dirs, np.array([p.speed_mps for p in bg_specs]), bg_xy)
                        if bg_specs else None)
        self._radius_ro, self._aware_ro = _frozen(self.crowd.radius), _frozen(self.crowd.aware)
        self._obstacle_xy, self._obstacle_r = _frozen(self.campus.obstacle_xy), _frozen(self.campus.obstacle_radius)
        self.car = CarState()
        self.t_s = 0.0
        self.steps = 0
        self.time_limit_s = cfg.time_limit_s or route.length_m / cfg.scenario.min_speed_for_time_limit_mps + 20.0
        self.metrics = EpisodeMetrics(car.dt_s)
        self.outcome: Outcome | None = None
        self.outcome_detail = ""
        self.car_s, self.car_d, self._car_hint = route.project(np.array([0.0, 0.0]))
        self._enc_peds = np.array([e.ped for e in self.encounters], dtype=int)
        self._enc_hints = [route.project(self.crowd.positions[i])[2] for i in self._enc_peds]
        self._surface = self._surface_now()
        self._refresh_views()
        self.subtask = self._label()

    # -- construction -------------------------------------------------------------------------
    def _place_background(self, rng: np.random.Generator):
        cfg = self.cfg.scenario
        route = self.route
        hw = route.half_width_m
        specs: list[PedestrianSpec] = []
        xy: list[np.ndarray] = []
        lanes, dirs = [], []
        taken = [(np.array(o.xy), o.radius_m) for o in self.campus.obstacles]
        s_lo, s_hi = float(route.s[0]) + 2.0, float(route.s[-1]) - 2.0
        for _ in range(cfg.n_background):
            aware = bool(rng.random() < cfg.background_aware_fraction)
            spec = random_pedestrian(rng, aware=aware)
            for _attempt in range(100):
                # unaware walkers keep lanes beyond the tree rows: nobody makes room for them there
                lane = float(rng.choice([-1, 1]) * (hw + (rng.uniform(0.8, 6.5) if aware else rng.uniform(3.0, 6.5))))
                p = route.to_world(float(rng.uniform(s_lo, s_hi)), lane)
                if all(np.hypot(*(p - q)) > r + spec.radius_m + 0.2 for q, r in taken):
                    break
            taken.append((p, spec.radius_m))
            specs.append(spec)
            xy.append(p)
            lanes.append(lane)
            dirs.append(float(rng.choice([-1, 1])))
        return specs, np.array(xy).reshape(-1, 2), np.array(lanes), np.array(dirs)

    # -- per-step geometry --------------------------------------------------------------------
    def _surface_now(self) -> np.ndarray:
        c = self.cfg.car
        local = to_car_frame(self.crowd.positions, self.car.x, self.car.y, self.car.yaw)
        return box_distance(local, c.half_length_m, c.half_width_m) - self.crowd.radius

    def _refresh_views(self) -> None:
        """Route coordinates of the encounter people and what their rules see, once per step."""
        self._views: list[EncounterView] = []
        if not len(self._enc_peds):
            return
        positions = self.crowd.positions
        for k, ped in enumerate(self._enc_peds.tolist()):
            s, d, self._enc_hints[k] = self.route.track(positions[ped, 0], positions[ped, 1], self._enc_hints[k])
            self._views.append(EncounterView(self.t_s, self.car_s, self.car_d, s, d, float(self._surface[ped])))

    def _in_view(self, ped: int) -> bool:
        """Whether some part of walker ``ped`` lies within ``scenario.label_view_deg`` of the heading."""
        half = math.radians(self.cfg.scenario.label_view_deg) / 2
        if half >= math.pi:
            return True
        dist, bearing = (float(v) for v in range_and_bearing(self.crowd.positions[ped], self.car.x, self.car.y,
                                                               self.car.yaw))
        r = float(self.crowd.radius[ped])
        return dist <= r or bearing - math.asin(r / dist) <= half

    def _label(self) -> SubTask:
        """The true sub-task: the nearest active encounter ahead whose walker is in view, else path
        following."""
        best, best_gap = SubTask.PATH_FOLLOWING, math.inf
        for enc, v in zip(self.encounters, self._views, strict=True):
            if enc.active(v) and self._in_view(enc.ped):
                anchor = enc.cross_s if isinstance(enc, Crossing) else v.ped_s
                if anchor - self.car_s < best_gap:
                    best, best_gap = enc.kind, anchor - self.car_s
        return best

    def _hits_static(self) -> bool:
        c = self.cfg.car
        if abs(self.car_d) < self.route.half_width_m - 0.3:
            return False  # the nearest object stands beyond the path edge
        obs = self.campus.obstacle_xy
        if len(obs):
            local = to_car_frame(obs, self.car.x, self.car.y, self.car.yaw)
            if np.any(box_distance(local, c.half_length_m, c.half_width_m) < self.campus.obstacle_radius):
                return True
        for w in self.campus.walls:
            local = to_car_frame(np.array([w.xy]), self.car.x, self.car.y, self.car.yaw)[0]
            if np.hypot(*local) < w.half_length_m + w.half_depth_m + 1.0:
                cw, sw = math.cos(w.yaw - self.car.yaw), math.sin(w.yaw - self.car.yaw)
                corners = np.array([[a * c.half_length_m, b * c.half_width_m] for a in (-1, 1) for b in (-1, 1)])
                rel = corners - local
                u = rel @ np.array([cw, sw])
                v = rel @ np.array([-sw, cw])
                if np.any((np.abs(u) <= w.half_length_m) & (np.abs(v) <= w.half_depth_m)):
                    return True
        return False

    # -- stepping -----------------------------------------------------------------------------
    def step(self, steer_deg: float, speed_mps: float) -> tuple[bool, bool]:
        """Advance one control period under the command; returns (terminated, truncated)."""
        c = self.cfg.car
        car0 = self.car
        vx, vy = velocity_xy(car0)
        old_pos = self.crowd.positions
        pref = np.zeros_like(old_pos)
        if self.walkers is not None:
            # background people re-plan at 5 Hz; ORCA still avoids at every step
            if self.steps % 2 == 0:
                self._walker_pref = self.walkers.pref_velocity(old_pos[: self.n_background])
            pref[: self.n_background] = self._walker_pref
        for k, enc in enumerate(self.encounters):
            pref[enc.ped] = enc.pref_velocity(self.route, old_pos[enc.ped], self._views[k])
        placed = None
        if self.replay is not None:
            xy, v = self.replay.at(self.steps + 1, (car0.x, car0.y))
            pref[self._replay_idx] = v
            placed = (self._replay_idx, xy, v)
        self.crowd.step(pref, (car0.x, car0.y), (vx, vy), placed)
        self.car = step_car(car0, steer_deg, speed_mps, c)
        self.t_s = round(self.t_s + c.dt_s, 9)
        self.steps += 1
        self.car_s, self.car_d, self._car_hint = self.route.track(self.car.x, self.car.y, self._car_hint)

        # swept test: each person's motion relative to the car, in the car frame; only for those
        # whose end distance is within their relative displacement (a lower bound on the swept one)
        p0 = to_car_frame(old_pos, car0.x, car0.y, car0.yaw)
        p1 = to_car_frame(self.crowd.positions, self.car.x, self.car.y, self.car.yaw)
        self._surface = box_distance(p1, c.half_length_m, c.half_width_m) - self.crowd.radius
        near = np.flatnonzero(self._surface < np.hypot(p1[:, 0] - p0[:, 0], p1[:, 1] - p0[:, 1]))
        hit = None
        if near.size:
            swept = box_segment_distance(p0[near], p1[near], c.half_length_m, c.half_width_m) - self.crowd.radius[near]
            if swept.min() < 0.0:
                hit = int(near[np.argmin(swept)])
        self._refresh_views()
        closest = float(self._surface.min()) if len(self._surface) else math.inf
        moved = math.hypot(self.car.x - car0.x, self.car.y - car0.y)
        self.metrics.update(moved, self.car.speed_mps, self.car_d, closest)

        self.subtask = self._label()
        violation = None
        for enc, v in zip(self.encounters, self._views, strict=True):
            violation = violation or enc.check(v)
        if hit is not None:
            # standing through the whole step: the person walked into the car
            standing = ", the car standing" if max(car0.speed_mps, self.car.speed_mps) < 0.05 else ""
            self._end(Outcome.COLLISION, f"hit pedestrian {hit} ({self._role(hit)}){standing}")
        elif self._hits_static():
            self._end(Outcome.COLLISION, "hit a roadside object")
        elif abs(self.car_d) > self.route.half_width_m:
            beyond = abs(self.car_d) - self.route.half_width_m
            self._end(Outcome.OFF_PATH, f"left the path {beyond:.2f} m beyond the edge")
        elif violation:
            self._end(Outcome.VIOLATION, violation)
        elif self.car_s >= self.route.length_m - self.cfg.end_margin_m:
            self._end(Outcome.SUCCESS, "reached the end of the route")
        if self.outcome is not None:
            return True, False
        if self.t_s >= self.time_limit_s - 1e-9:
            self.outcome, self.outcome_detail = Outcome.TIMEOUT, f"time limit {self.time_limit_s:.0f} s"
            return False, True
        return False, False

    def _end(self, outcome: Outcome, detail: str) -> None:
        self.outcome, self.outcome_detail = outcome, detail

    def _role(self, ped: int) -> str:
        for enc in self.encounters:
            if enc.ped == ped:
                return {Confronting: "oncoming walker", Following: "leader", Crossing: "crosser"}[type(enc)]
        return "recorded walker" if self.replay is not None and ped >= self._replay_idx[0] else "background"

    # -- views ----------------------------------------------------------------------------------
    def encounter_infos(self) -> tuple[EncounterInfo, ...]:
        out = []
        for enc, v in zip(self.encounters, self._views, strict=True):
            if isinstance(enc, Confronting):
                info = EncounterInfo(enc.kind, enc.ped, v.ped_s, v.ped_d, enc.start_s, enc.active(v), enc.started,
                                     enc.passed)
            elif isinstance(enc, Following):
                info = EncounterInfo(enc.kind, enc.ped, v.ped_s, v.ped_d, enc.start_s, enc.active(v),
                                     enc.t_start is not None, not enc.on_path(v))
            else:
                info = EncounterInfo(enc.kind, enc.ped, v.ped_s, v.ped_d, enc.cross_s, enc.active(v), enc.started,
                                     enc.cleared, float(np.sign(enc.end_d - enc.start_d)))
            out.append(info)
        return tuple(out)

    def privileged(self) -> PrivilegedState:
        """A snapshot for the expert; its arrays are read-only views (the world replaces, never
        mutates, its position and velocity arrays)."""
        return PrivilegedState(
            t_s=self.t_s, car=self.car.copy(), car_s=self.car_s, car_d=self.car_d, route=self.route,
            ped_xy=_frozen(self.crowd.positions), ped_velocity=_frozen(self.crowd.velocities),
            ped_radius=self._radius_ro, ped_aware=self._aware_ro, subtask=self.subtask,
            encounters=self.encounter_infos(), obstacle_xy=self._obstacle_xy, obstacle_radius=self._obstacle_r,
        )

    def summary(self) -> dict:
        """Episode metrics plus the outcome (None while running)."""
        out: dict = {"outcome": self.outcome.value if self.outcome else None, "detail": self.outcome_detail}
        out.update(self.metrics.summary())
        return out
