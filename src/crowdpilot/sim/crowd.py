"""Pedestrians: their bodies, ORCA crowd motion (``pyrvo``) and the background walkers' intent.

All pedestrians and the car are agents of one ORCA simulator. A pedestrian *aware* of others is
moved by ORCA towards its preferred velocity, avoiding the car, the other pedestrians and the
static obstacles. An *unaware* pedestrian (and the car) is kinematic: it keeps its intended velocity
and the aware ones make room for it, which is how people who do not look behave.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyrvo

from crowdpilot.sim.geometry import Route

RGB = tuple[float, float, float]

SHIRTS: tuple[RGB, ...] = (
    (0.80, 0.15, 0.12), (0.12, 0.30, 0.70), (0.90, 0.75, 0.15), (0.15, 0.55, 0.25), (0.92, 0.92, 0.90),
    (0.10, 0.10, 0.12), (0.55, 0.20, 0.55), (0.95, 0.45, 0.10), (0.40, 0.60, 0.80), (0.60, 0.45, 0.30),
)
TROUSERS: tuple[RGB, ...] = ((0.12, 0.14, 0.25), (0.20, 0.20, 0.20), (0.45, 0.40, 0.32), (0.30, 0.35, 0.55),
                             (0.08, 0.08, 0.08))
HAIRS: tuple[RGB, ...] = ((0.05, 0.04, 0.03), (0.18, 0.11, 0.06), (0.10, 0.08, 0.07))
SKINS: tuple[RGB, ...] = ((0.93, 0.78, 0.65), (0.80, 0.60, 0.45), (0.58, 0.40, 0.28), (0.40, 0.27, 0.18))


@dataclass(frozen=True)
class PedestrianSpec:
    """One person: body size (metres), walking speed (m/s), colours, and whether they avoid others."""

    height_m: float
    radius_m: float
    speed_mps: float
    aware: bool
    shirt_rgb: RGB
    trousers_rgb: RGB
    skin_rgb: RGB

    @property
    def hair_rgb(self) -> RGB:
        """Dark hair on the back of the head: with the backpack, what tells a back from a face."""
        return HAIRS[int(self.height_m * 1000) % len(HAIRS)]

    @property
    def backpack_rgb(self) -> RGB:
        """A backpack that stands out from the shirt (dark on a light shirt, light on a dark one)."""
        r, g, b = self.shirt_rgb
        return (0.08, 0.08, 0.10) if 0.3 * r + 0.59 * g + 0.11 * b > 0.35 else (0.78, 0.76, 0.70)


def random_pedestrian(rng: np.random.Generator, speed_range_mps: tuple[float, float] = (0.8, 1.6),
                      aware: bool = True) -> PedestrianSpec:
    """A person of height 1.5-1.9 m with a shoulder radius that grows with height."""
    height = float(rng.uniform(1.5, 1.9))
    return PedestrianSpec(
        height_m=height,
        radius_m=round(0.13 * height, 3),
        speed_mps=float(rng.uniform(*speed_range_mps)),
        aware=aware,
        shirt_rgb=SHIRTS[int(rng.integers(len(SHIRTS)))],
        trousers_rgb=TROUSERS[int(rng.integers(len(TROUSERS)))],
        skin_rgb=SKINS[int(rng.integers(len(SKINS)))],
    )


@dataclass(frozen=True)
class OrcaConfig:
    """ORCA parameters shared by all pedestrians (metres, seconds)."""

    neighbor_dist_m: float = 4.0
    max_neighbors: int = 8
    time_horizon_s: float = 1.5
    time_horizon_obst_s: float = 0.8
    car_margin_m: float = 0.15  # people keep this much more than the car's circumscribed radius
    personal_buffer_m: float = 0.03  # ORCA plans with body radius + this, so bodies never touch


class Crowd:
    """The ORCA simulation of ``specs`` plus the car as a kinematic agent.

    ``positions`` and ``velocities`` are (N, 2) arrays in metres and m/s, updated by :meth:`step`.
    """

    def __init__(self, specs: list[PedestrianSpec], positions: np.ndarray, car_radius_m: float, dt_s: float,
                 obstacles: list[np.ndarray] = (), orca: OrcaConfig = OrcaConfig()):
        self.specs = list(specs)
        self.dt_s = dt_s
        self.positions = np.array(positions, dtype=float).reshape(-1, 2)
        self.velocities = np.zeros_like(self.positions)
        self.radius = np.array([p.radius_m for p in specs], dtype=float)
        self.aware = np.array([p.aware for p in specs], dtype=bool)
        self._aware_idx = [int(i) for i in np.flatnonzero(self.aware)]
        self._kinematic_idx = [int(i) for i in np.flatnonzero(~self.aware)]
        sim = pyrvo.RVOSimulator()
        sim.set_time_step(dt_s)
        for poly in obstacles:
            sim.add_obstacle([(float(x), float(y)) for x, y in poly])
        if obstacles:
            sim.process_obstacles()
        for p, pos in zip(specs, self.positions, strict=True):
            sim.add_agent((float(pos[0]), float(pos[1])), orca.neighbor_dist_m, orca.max_neighbors,
                          orca.time_horizon_s, orca.time_horizon_obst_s, p.radius_m + orca.personal_buffer_m,
                          min(2.0, 1.4 * p.speed_mps))
        self._car = sim.add_agent((0.0, 0.0), orca.neighbor_dist_m, orca.max_neighbors, orca.time_horizon_s,
                                  orca.time_horizon_obst_s, car_radius_m + orca.car_margin_m, 3.0)
        self._sim = sim

    def __len__(self) -> int:
        return len(self.specs)

    def step(self, pref_velocity: np.ndarray, car_xy: tuple[float, float], car_velocity: tuple[float, float],
             placed: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> None:
        """Move everyone by one period: aware people by ORCA, unaware ones along ``pref_velocity``.

        ``car_xy``/``car_velocity`` are the car's state at the start of the period; the car is an
        obstacle the aware people predict with constant velocity. ``placed`` (indices, xy, velocity)
        puts those unaware people exactly where a recording has them at the end of the period.
        """
        sim = self._sim
        sim.set_agent_position(self._car, car_xy)
        sim.set_agent_velocity(self._car, car_velocity)
        sim.set_agent_pref_velocity(self._car, car_velocity)
        pv = pref_velocity.tolist()
        for i in self._aware_idx:
            sim.set_agent_pref_velocity(i, pv[i])
        for i in self._kinematic_idx:
            sim.set_agent_velocity(i, pv[i])
            sim.set_agent_pref_velocity(i, pv[i])
        sim.do_step()
        new = self.positions + self.dt_s * pref_velocity  # the unaware ones' positions; aware overwritten
        if self._aware_idx:
            new[self._aware_idx] = [sim.get_agent_position(i).to_tuple() for i in self._aware_idx]
        if self._kinematic_idx:
            moved = new[self._kinematic_idx].tolist()
            for i, p in zip(self._kinematic_idx, moved, strict=True):
                sim.set_agent_position(i, p)
        velocities = (new - self.positions) / self.dt_s
        if placed is not None:
            idx, xy, v = placed
            new[idx], velocities[idx] = xy, v
            for i, p in zip(idx.tolist(), xy.tolist(), strict=True):
                sim.set_agent_position(i, p)
        self.velocities = velocities
        self.positions = new


def square_obstacle(xy: tuple[float, float], half_size_m: float) -> np.ndarray:
    """A counter-clockwise square around ``xy``, the ORCA stand-in for a trunk or post."""
    x, y = xy
    h = half_size_m
    return np.array([(x - h, y - h), (x + h, y - h), (x + h, y + h), (x - h, y + h)])


class BackgroundWalkers:
    """Intent of background pedestrians: walk along lanes parallel to the route, off the path.

    Each walker keeps a lateral offset ``lane_d`` (metres, beyond the path edge) and a direction
    along the route, turning round near the ends of the drawn path.
    """

    def __init__(self, route: Route, lane_d: np.ndarray, direction: np.ndarray, speed_mps: np.ndarray,
                 start_xy: np.ndarray):
        self.route = route
        self.lane_d = lane_d.astype(float)
        self.direction = direction.astype(float)
        self.speed = speed_mps.astype(float)
        self._hints = route.index(np.array([route.project(p)[0] for p in start_xy]))
        self._s_lo = float(route.s[0]) + 1.0
        self._s_hi = float(route.s[-1]) - 1.0
        self._lookahead = int(round(2.0 / route.ds_m))

    def pref_velocity(self, positions: np.ndarray) -> np.ndarray:
        """(M, 2) preferred velocities, m/s, towards the lane point 2 m ahead of each walker."""
        route = self.route
        s, _, self._hints = route.track_many(positions, self._hints, iterations=1)
        self.direction = np.where(s > self._s_hi, -1.0, np.where(s < self._s_lo, 1.0, self.direction))
        j = np.clip(self._hints + self._lookahead * self.direction.astype(np.int64), 0, len(route.s) - 1)
        delta = route.xy[j] + self.lane_d[:, None] * route.normal[j] - positions
        norm = np.maximum(np.sqrt(np.einsum("ij,ij->i", delta, delta)), 1e-9)
        return delta * (self.speed / norm)[:, None]
