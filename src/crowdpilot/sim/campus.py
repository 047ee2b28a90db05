"""A concrete campus layout drawn from a region's ranges by a seed.

The layout is the static world: the route (a path of constant-curvature pieces), the roadside objects
a camera sees (trees, posts, building walls), visual side paths, and the corridors where crossers
walk, which are kept free of objects. It is shared by the physics (collisions, ORCA obstacles),
the renderer and the top-down map, so all three see the same world.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crowdpilot.sim.geometry import Route, build_route
from crowdpilot.sim.regions import RegionConfig

RUN_ON_M = 15.0  # path drawn beyond the route end, metres
RUN_IN_M = 4.0  # path drawn behind the start, metres


@dataclass(frozen=True)
class RoundObstacle:
    """A tree trunk or a post: a vertical cylinder at ``xy`` (metres)."""

    xy: tuple[float, float]
    radius_m: float
    height_m: float
    kind: str  # "tree" or "post"


@dataclass(frozen=True)
class Wall:
    """A building face: a box centred at ``xy`` with yaw in radians and half extents in metres."""

    xy: tuple[float, float]
    yaw: float
    half_length_m: float
    half_depth_m: float
    height_m: float


@dataclass(frozen=True)
class SidePath:
    """A visual path branching off the route at arc length ``s_m``, towards ``side`` (+1 left, -1 right)."""

    s_m: float
    side: int
    width_m: float
    length_m: float


@dataclass(frozen=True)
class Campus:
    region: RegionConfig
    route: Route
    obstacles: tuple[RoundObstacle, ...]
    walls: tuple[Wall, ...]
    side_paths: tuple[SidePath, ...]

    @property
    def obstacle_xy(self) -> np.ndarray:
        return np.array([o.xy for o in self.obstacles], dtype=float).reshape(-1, 2)

    @property
    def obstacle_radius(self) -> np.ndarray:
        return np.array([o.radius_m for o in self.obstacles], dtype=float)


def _segments(region: RegionConfig, rng: np.random.Generator, total_m: float) -> list[tuple[float, float]]:
    lay = region.layout
    segs: list[tuple[float, float]] = [(2.0, 0.0)]  # start on a straight piece
    length = 2.0
    while length < total_m:
        seg_len = float(rng.uniform(*lay.segment_length_m))
        straight = rng.random() < lay.straight_fraction
        k = 0.0 if straight else float(rng.uniform(0.3, 1.0) * lay.max_curvature_per_m * rng.choice([-1, 1]))
        segs.append((seg_len, k))
        length += seg_len
    return segs


def generate_campus(
    region: RegionConfig,
    rng: np.random.Generator,
    route_length_m: float | None = None,
    keep_clear_s: tuple[float, ...] = (),
) -> Campus:
    """Draw a layout; ``keep_clear_s`` are arc lengths (crossing corridors) left free of objects."""
    lay = region.layout
    length = float(route_length_m or lay.route_length_m)
    width = float(rng.uniform(*lay.path_width_m))
    route = build_route(_segments(region, rng, length + RUN_ON_M), width / 2, length, s0_m=-RUN_IN_M)
    hw = route.half_width_m
    clear = np.asarray(keep_clear_s, dtype=float)

    def free(s: float, margin: float) -> bool:
        return bool(np.all(np.abs(clear - s) > margin)) if clear.size else True

    side_paths: list[SidePath] = []
    if lay.side_path_spacing_m:
        # the first from 4 m on (at the spacing when that is shorter)
        s = float(rng.uniform(min(4.0, lay.side_path_spacing_m), lay.side_path_spacing_m))
        while s < length + 8:
            if free(s, 3.0):
                side, branch_w = int(rng.choice([-1, 1])), float(rng.uniform(1.4, 2.0))
                # drawn only where crossings are asked for, so other regions keep their layouts
                both = lay.crossing_fraction > 0 and rng.random() < lay.crossing_fraction
                side_paths.extend(SidePath(s, d, branch_w, 12.0) for d in ((-1, 1) if both else (side,)))
            s += float(rng.uniform(0.7, 1.3) * lay.side_path_spacing_m)
    # crossing corridors are drawn as side paths through both sides
    for sc in clear:
        for side in (-1, 1):
            side_paths.append(SidePath(float(sc), side, 1.6, 12.0))
    side_s = np.array([p.s_m for p in side_paths])

    def clear_of_side_paths(s: float, margin: float) -> bool:
        return bool(np.all(np.abs(side_s - s) > margin)) if side_s.size else True

    obstacles: list[RoundObstacle] = []
    for kind, spacing, d_range, radius, height in (
        ("tree", lay.tree_spacing_m, (1.0, 2.6), (0.10, 0.18), (3.0, 6.0)),
        ("post", lay.post_spacing_m, (0.45, 0.7), (0.04, 0.06), (0.9, 3.5)),
    ):
        if not spacing:
            continue
        for side in (-1, 1):
            s = float(rng.uniform(0.0, spacing))
            while s < length + RUN_ON_M - 1:
                d = side * (hw + float(rng.uniform(*d_range)))
                if s > -RUN_IN_M + 1 and free(s, 2.5) and clear_of_side_paths(s, 1.5):
                    xy = route.to_world(s, d)
                    obstacles.append(RoundObstacle((float(xy[0]), float(xy[1])), float(rng.uniform(*radius)),
                                                   float(rng.uniform(*height)), kind))
                s += float(rng.uniform(0.6, 1.4) * spacing)

    walls: list[Wall] = []
    for side in (-1, 1):
        s = float(rng.uniform(-2.0, 6.0))
        while s < length + RUN_ON_M:
            half_len = float(rng.uniform(3.0, 7.0))
            if rng.random() < lay.wall_fraction:
                d = side * (hw + float(rng.uniform(8.0, 11.0)))
                sc = s + half_len
                xy = route.to_world(sc, d)
                yaw = float(route.heading_at(sc))
                wall = Wall((float(xy[0]), float(xy[1])), yaw, half_len, float(rng.uniform(1.5, 3.0)),
                            float(rng.uniform(3.0, 7.0)))
                if _wall_clear_of_route(wall, route, hw + 6.0):
                    walls.append(wall)
            s += 2 * half_len + float(rng.uniform(1.0, 6.0))
    return Campus(region, route, tuple(obstacles), tuple(walls), tuple(side_paths))


def _wall_clear_of_route(wall: Wall, route: Route, min_dist_m: float) -> bool:
    """True when every corner of the wall's footprint is at least ``min_dist_m`` from the centreline."""
    c, s = np.cos(wall.yaw), np.sin(wall.yaw)
    corners = []
    for a in (-1, 1):
        for b in (-1, 1):
            lx, ly = a * wall.half_length_m, b * wall.half_depth_m
            corners.append((wall.xy[0] + c * lx - s * ly, wall.xy[1] + s * lx + c * ly))
    pts = np.array(corners)
    d2 = ((route.xy[None, :, :] - pts[:, None, :]) ** 2).sum(-1)
    return bool(np.sqrt(d2.min()) >= min_dist_m)
