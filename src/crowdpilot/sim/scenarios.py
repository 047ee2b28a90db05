"""The four encounter types and mixed routes: seeded generators of who walks where, and their rules.

Each encounter owns one scripted pedestrian and three things about it:

- its *intent*, a preferred velocity each step (ORCA, or the person's own line when unaware);
- when it is the *active sub-task*: the walker is within ``ACTIVE_AHEAD_M`` ahead and not yet
  passed, cleared or gone; a crosser only from when it sets off (standing beside the path it looks
  like any bystander, and the expert drives on as on an empty path). The label ``mu*`` names an
  active encounter only while its walker is in view (``ScenarioConfig.label_view_deg``);
- its *rule*, checked every step, whose breach ends the episode as a violation.

Success, per type (the episode must also reach the route end with no collision and stay on the path):

- path following: no encounter; reach the end without leaving the path;
- confronting: the oncoming walker is passed with a surface clearance of at least
  ``confront_clearance_m`` (0.2 m, CrowdNav's danger distance) at every step;
- pedestrian following: the car stays behind the leader (never overtakes), never closer than
  ``follow_min_gap_m`` (0.3 m surface distance) and never farther than ``follow_max_gap_m`` (6 m)
  for more than ``follow_lost_s`` (5 s) while the leader is on the path. The leader waits on the
  path until the car is 4 m short of it; while it stands there its encounter is confronting (a
  person standing on the path ahead, back turned, is in the image any person standing there, and
  the expert begins to pass it), from when it sets off pedestrian following;
- crossing: the crosser crosses with at least ``cross_clearance_m`` (0.5 m) surface clearance at
  every step; as the crosser is timed to conflict (reaching the car's lane ``crossing_lead_m``
  ahead of a car at cruise, so it walks within the centre camera's view) and does not look, this
  forces a yield.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from crowdpilot.config import require, require_positive
from crowdpilot.errors import UnknownNameError
from crowdpilot.labels import SubTask
from crowdpilot.sim.crowd import PedestrianSpec, random_pedestrian
from crowdpilot.sim.geometry import Route

ACTIVE_AHEAD_M = 10.0
MAX_BACKGROUND = 20  # background walkers a scenario may hold


class Scenario(enum.StrEnum):
    PATH_FOLLOWING = "path_following"
    CONFRONTING = "confronting"
    PEDESTRIAN_FOLLOWING = "pedestrian_following"
    CROSSING = "crossing"
    MIXED = "mixed"

    @classmethod
    def parse(cls, name: str) -> Scenario:
        try:
            return cls(name)
        except ValueError:
            raise UnknownNameError(
                f"unknown scenario {name!r} (known: {', '.join(s.value for s in cls)})") from None


@dataclass(frozen=True)
class ScenarioConfig:
    """How scenarios are populated and judged (metres, seconds, m/s)."""

    n_background: int = 12
    background_aware_fraction: float = 1.0
    confront_aware_probability: float = 0.5
    confront_clearance_m: float = 0.2
    cross_clearance_m: float = 0.5
    follow_min_gap_m: float = 0.3
    follow_max_gap_m: float = 6.0
    follow_lost_s: float = 5.0
    crossing_cruise_mps: float = 1.2
    # how far (m) a car at crossing_cruise_mps is still short of the crossing when the crosser reaches
    # its lane, drawn per crosser from this range (negative: the crosser arrives after the car would).
    # Timed to arrive with the car ((-1, 1), the rule before), a crosser walks a collision course at
    # the constant bearing atan(v_walker / v_car), 34-49 degrees, outside the centre camera's 37.5:
    # on 29 of 30 crossings (6 roads, 5 seeds) a car at cruise met the gate's danger before the
    # crosser was ever in view. Arriving 1-1.5 m ahead of the car, the crosser is in view first on
    # all 30 (median 1.45 s before the gate) and a car that does not yield still meets the gate on all
    crossing_lead_m: tuple[float, float] = (1.0, 1.5)
    mixed_encounters: tuple[int, int] = (2, 3)
    min_speed_for_time_limit_mps: float = 0.4
    # mu* names an encounter only while some part of its walker lies within this horizontal angle
    # (degrees, centred on the car's heading; the default centre camera's 75 degrees), so the label
    # is one the policy's image can show: with it at 360, 46% of the crossing frames had the crosser
    # outside the image (setting off beside the path) and 17% of the confronting ones the walker
    # (being passed); the warm start recalled crossing on 3% of those frames
    label_view_deg: float = 75.0
    # real people replayed beside the ORCA walkers (sim.recorded): a shipped recording ("students003",
    # "zara01") or a trajectory file in the UCY format; "" for none
    recorded_crowd: str = ""

    def __post_init__(self) -> None:
        if self.recorded_crowd:
            from crowdpilot.sim.recorded import SHIPPED

            require(self.recorded_crowd in SHIPPED or Path(self.recorded_crowd).is_file(), "scenario.recorded_crowd",
                    self.recorded_crowd, f"a shipped recording ({', '.join(SHIPPED)}) or a trajectory file")
        require(0.0 < self.label_view_deg <= 360.0, "scenario.label_view_deg", self.label_view_deg,
                "within 0..360 (0 excluded; 360: wherever the walker is)")
        require(0 <= self.n_background <= MAX_BACKGROUND, "scenario.n_background", self.n_background,
                f"within 0..{MAX_BACKGROUND}")
        for name in ("background_aware_fraction", "confront_aware_probability"):
            require(0.0 <= getattr(self, name) <= 1.0, f"scenario.{name}", getattr(self, name), "within 0..1")
        require_positive(self, "scenario", ("confront_clearance_m", "cross_clearance_m", "follow_min_gap_m",
                                            "follow_lost_s", "crossing_cruise_mps", "min_speed_for_time_limit_mps"))
        require(self.follow_max_gap_m > self.follow_min_gap_m, "scenario.follow_max_gap_m", self.follow_max_gap_m,
                "above follow_min_gap_m")
        require(self.crossing_lead_m[0] <= self.crossing_lead_m[1], "scenario.crossing_lead_m", self.crossing_lead_m,
                "a range (low, high)")
        lo, hi = self.mixed_encounters
        require(1 <= lo <= hi <= 4, "scenario.mixed_encounters", self.mixed_encounters, "a range within 1..4")


@dataclass
class EncounterView:
    """What an encounter's rule needs each step (route coordinates in metres, time in seconds)."""

    t_s: float
    car_s: float
    car_d: float
    ped_s: float
    ped_d: float
    surface_m: float  # footprint-to-person surface distance


def _toward(route: Route, pos: np.ndarray, s_target: float, d_target: float, speed: float) -> tuple[float, float]:
    """Velocity of at most ``speed`` towards route point (s_target, d_target), slowing to arrive."""
    x, y = route.point(s_target, d_target)
    dx, dy = x - float(pos[0]), y - float(pos[1])
    n = math.hypot(dx, dy)
    if n < 1e-6:
        return 0.0, 0.0
    k = min(speed, n / 0.1) / n
    return dx * k, dy * k


@dataclass
class Confronting:
    """A person walking towards the car along the path, offset ``lane_d`` from the centre."""

    ped: int
    start_s: float
    lane_d: float
    speed: float
    trigger_m: float
    clearance_m: float
    kind: SubTask = SubTask.CONFRONTING
    started: bool = False
    passed: bool = False

    def pref_velocity(self, route: Route, pos: np.ndarray, v: EncounterView) -> tuple[float, float]:
        if not self.started and self.start_s - v.car_s <= self.trigger_m:
            self.started = True
        if not self.started or v.ped_s < route.s[0] + 1.0:
            return 0.0, 0.0
        return _toward(route, pos, v.ped_s - 2.0, self.lane_d, self.speed)

    def active(self, v: EncounterView) -> bool:
        if not self.passed and v.ped_s < v.car_s - 0.6:
            self.passed = True
        return not self.passed and v.ped_s - v.car_s <= ACTIVE_AHEAD_M

    def check(self, v: EncounterView) -> str | None:
        if v.surface_m < self.clearance_m:
            return f"passed the oncoming walker at {v.surface_m:.2f} m, under the {self.clearance_m:.2f} m clearance"
        return None


@dataclass
class Following:
    """A leader walking ahead in the car's direction, changing speed and stopping, who leaves the path
    at ``exit_s`` towards ``exit_side``."""

    ped: int
    start_s: float
    lane_d: float
    schedule: tuple[tuple[float, float], ...]  # (duration_s, speed_mps) phases
    exit_s: float
    exit_side: int
    half_width_m: float
    min_gap_m: float
    max_gap_m: float
    lost_s: float
    t_start: float | None = None
    far_since: float | None = None
    left_path: bool = False

    @property
    def kind(self) -> SubTask:
        """Confronting while the leader still stands on the path ahead, pedestrian following from when it
        sets off: a person standing 4-10 m ahead with its back turned is, in the image, any person
        standing there, and the expert passes it as it passes an oncoming walker."""
        return SubTask.CONFRONTING if self.t_start is None else SubTask.PEDESTRIAN_FOLLOWING

    def speed_at(self, t_s: float) -> float:
        if self.t_start is None:
            return 0.0
        tau = t_s - self.t_start
        for duration, speed in self.schedule:
            if tau < duration:
                return speed
            tau -= duration
        return self.schedule[-1][1]

    def pref_velocity(self, route: Route, pos: np.ndarray, v: EncounterView) -> tuple[float, float]:
        if self.t_start is None and self.start_s - v.car_s <= 4.0:
            self.t_start = v.t_s
        if v.ped_s >= self.exit_s:
            return _toward(route, pos, self.exit_s + 2.0, self.exit_side * (self.half_width_m + 3.0), 1.0)
        return _toward(route, pos, v.ped_s + 1.5, self.lane_d, self.speed_at(v.t_s))

    def on_path(self, v: EncounterView) -> bool:
        if not self.left_path and abs(v.ped_d) > self.half_width_m + 0.3:
            self.left_path = True
        return not self.left_path

    def active(self, v: EncounterView) -> bool:
        return self.on_path(v) and -0.5 < v.ped_s - v.car_s <= ACTIVE_AHEAD_M

    def check(self, v: EncounterView) -> str | None:
        if not self.on_path(v):
            return None
        if v.surface_m < self.min_gap_m:
            return f"came within {v.surface_m:.2f} m of the leader, under the {self.min_gap_m:.2f} m gap"
        if v.car_s > v.ped_s:
            return "overtook the leader"
        if self.t_start is not None and v.surface_m > self.max_gap_m:
            self.far_since = v.t_s if self.far_since is None else self.far_since
            if v.t_s - self.far_since > self.lost_s:
                return f"stayed over {self.max_gap_m:.1f} m behind the leader for {self.lost_s:.1f} s"
        else:
            self.far_since = None
        return None


@dataclass
class Crossing:
    """A person crossing the path at ``cross_s`` from ``start_d`` to ``end_d``, not looking at the car,
    who sets off when the car is ``trigger_m`` short of the crossing."""

    ped: int
    cross_s: float
    start_d: float
    end_d: float
    speed: float
    trigger_m: float
    radius_m: float
    clearance_m: float
    kind: SubTask = SubTask.CROSSING
    started: bool = False
    cleared: bool = False

    def pref_velocity(self, route: Route, pos: np.ndarray, v: EncounterView) -> tuple[float, float]:
        if not self.started and self.cross_s - v.car_s <= self.trigger_m:
            self.started = True
        if not self.started:
            return 0.0, 0.0
        return _toward(route, pos, self.cross_s, self.end_d, self.speed)

    def active(self, v: EncounterView) -> bool:
        direction = np.sign(self.end_d - self.start_d)
        if not self.cleared and (v.ped_d - v.car_d) * direction > self.radius_m + 0.5:
            self.cleared = True
        return self.started and not self.cleared and -0.5 < self.cross_s - v.car_s <= ACTIVE_AHEAD_M

    def check(self, v: EncounterView) -> str | None:
        if v.surface_m < self.clearance_m:
            return f"came within {v.surface_m:.2f} m of the crosser, under the {self.clearance_m:.2f} m clearance"
        return None


Encounter = Confronting | Following | Crossing


@dataclass
class ScenarioPlan:
    """A drawn scenario: the route length it needs, its people and their starting points."""

    scenario: Scenario
    route_length_m: float
    crossing_s: tuple[float, ...]
    kinds: tuple[SubTask, ...]
    params: list[dict]
    specs: list[PedestrianSpec]


def plan_scenario(scenario: Scenario, base_length_m: float, rng: np.random.Generator,
                  cfg: ScenarioConfig) -> ScenarioPlan:
    """Choose the encounter sequence and its arc lengths; people are placed once the route exists."""
    if scenario is Scenario.MIXED:
        n = int(rng.integers(cfg.mixed_encounters[0], cfg.mixed_encounters[1] + 1))
        pool = [SubTask.CONFRONTING, SubTask.PEDESTRIAN_FOLLOWING, SubTask.CROSSING]
        kinds = tuple(pool[int(i)] for i in rng.choice(3, size=n, replace=n > 3))
    elif scenario is Scenario.PATH_FOLLOWING:
        kinds = ()
    else:
        kinds = (SubTask[scenario.name],)
    cursor = 4.0
    params: list[dict] = []
    specs: list[PedestrianSpec] = []
    crossing_s: list[float] = []
    for k in kinds:
        if k is SubTask.CONFRONTING:
            start_s = cursor + float(rng.uniform(12.0, 16.0))
            params.append({"start_s": start_s, "trigger_m": float(rng.uniform(14.0, 18.0))})
            specs.append(random_pedestrian(rng, (0.8, 1.4), aware=bool(rng.random() < cfg.confront_aware_probability)))
            cursor = start_s + 4.0
        elif k is SubTask.CROSSING:
            cross_s = cursor + float(rng.uniform(9.0, 13.0))
            params.append({"cross_s": cross_s})
            specs.append(random_pedestrian(rng, (0.8, 1.4), aware=False))
            crossing_s.append(cross_s)
            cursor = cross_s + 4.0
        else:
            start_s = cursor + float(rng.uniform(3.0, 4.5))
            walk = float(rng.uniform(12.0, 18.0)) if scenario is Scenario.MIXED else None
            phases = []
            for _ in range(8):
                if phases and rng.random() < 0.3:
                    phases.append((float(rng.uniform(1.5, 3.0)), 0.0))
                else:
                    phases.append((float(rng.uniform(3.0, 6.0)), float(rng.uniform(0.6, 1.3))))
            phases.append((1e9, float(rng.uniform(0.7, 1.2))))
            params.append({"start_s": start_s, "walk_m": walk, "schedule": tuple(phases)})
            specs.append(random_pedestrian(rng, (0.8, 1.3), aware=False))
            cursor = start_s + (walk if walk else 16.0) + 2.0
    length = max(base_length_m, cursor + 8.0) if scenario is not Scenario.MIXED else cursor + 8.0
    return ScenarioPlan(scenario, length, tuple(crossing_s), kinds, params, specs)


def build_encounters(plan: ScenarioPlan, route: Route, first_ped: int, rng: np.random.Generator,
                     cfg: ScenarioConfig) -> tuple[list[Encounter], np.ndarray]:
    """Instantiate the plan's encounters on ``route``; returns them and their people's start xy."""
    hw = route.half_width_m
    encounters: list[Encounter] = []
    starts = []
    for j, (k, p, spec) in enumerate(zip(plan.kinds, plan.params, plan.specs, strict=True)):
        ped = first_ped + j
        if k is SubTask.CONFRONTING:
            lane = float(rng.choice([-1, 1]) * rng.uniform(0.12, 0.4) * hw)
            enc: Encounter = Confronting(ped, p["start_s"], lane, spec.speed_mps, p["trigger_m"],
                                         cfg.confront_clearance_m)
            starts.append(route.to_world(p["start_s"], lane))
        elif k is SubTask.CROSSING:
            side = float(rng.choice([-1, 1]))
            start_d = side * (hw + float(rng.uniform(2.0, 3.5)))
            end_d = -side * (hw + float(rng.uniform(3.0, 5.0)))
            # trigger so the crosser reaches the car's lane when a car at cruise speed would arrive there
            t_meet = abs(start_d) / spec.speed_mps
            trigger = cfg.crossing_cruise_mps * t_meet + float(rng.uniform(*cfg.crossing_lead_m))
            enc = Crossing(ped, p["cross_s"], start_d, end_d, spec.speed_mps, trigger, spec.radius_m,
                           cfg.cross_clearance_m)
            starts.append(route.to_world(p["cross_s"], start_d))
        else:
            lane = float(rng.uniform(-0.2, 0.2) * hw)
            exit_s = p["start_s"] + p["walk_m"] if p["walk_m"] else route.length_m - 6.0
            enc = Following(ped, p["start_s"], lane, p["schedule"], exit_s, int(rng.choice([-1, 1])), hw,
                            cfg.follow_min_gap_m, cfg.follow_max_gap_m, cfg.follow_lost_s)
            starts.append(route.to_world(p["start_s"], lane))
        encounters.append(enc)
    return encounters, np.array(starts, dtype=float).reshape(-1, 2)
