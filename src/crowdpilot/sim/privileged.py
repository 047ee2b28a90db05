"""What the simulator knows of a frame that the camera only shows: targets for auxiliary training.

Each recorded simulator frame can carry a :class:`SceneTargets` row (the episode store keeps them in
``state.parquet``, beside the frames): where the car stands on its path and where the nearest
person ahead is and how that person moves, in the car's frame. Training asks the policy's trunk to
predict them from the image (``TrainConfig.state_weight``), so that its features encode people and
their motion, the quantities the expert's actions depend on, instead of only what a few dozen
demonstrated manoeuvres reveal. Nothing here is an input of the policy: it drives from pixels.

A robot episode has no such row; its frames simply teach no auxiliary target.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from crowdpilot.sim.geometry import to_car_frame

# a person counts as "ahead" within this range (metres) and bearing (degrees either side of the
# heading), standing on the path or within this margin (metres) of its edge
AHEAD_RANGE_M = 12.0
AHEAD_BEARING_DEG = 40.0
AHEAD_EDGE_MARGIN_M = 0.5
NAN = float("nan")


@dataclass(frozen=True)
class SceneTargets:
    """One frame's privileged targets, car frame (x forward, y left; metres, m/s, degrees).

    ``ped_*`` describe the nearest person ahead (see the module's constants) and are NaN when there
    is none; ``ped_vx_mps``/``ped_vy_mps`` are that person's own velocity (not relative to the car).
    """

    path_d_m: float  # the car's offset from the path's centre line, left positive
    path_heading_deg: float  # the car's heading against the path's tangent, left positive
    ped_x_m: float = NAN
    ped_y_m: float = NAN
    ped_vx_mps: float = NAN
    ped_vy_mps: float = NAN

    @property
    def ped_present(self) -> bool:
        return not math.isnan(self.ped_x_m)


TARGET_FIELDS = tuple(f.name for f in fields(SceneTargets))


def scene_targets(state) -> SceneTargets:
    """The targets of a :class:`~crowdpilot.sim.world.PrivilegedState`."""
    car, route = state.car, state.route
    heading = float(route.heading_at(state.car_s))
    err = math.degrees((car.yaw - heading + math.pi) % (2 * math.pi) - math.pi)
    out = {"path_d_m": float(state.car_d), "path_heading_deg": err}
    if len(state.ped_xy):
        local = to_car_frame(state.ped_xy, car.x, car.y, car.yaw)
        dist = np.hypot(local[:, 0], local[:, 1])
        bearing = np.degrees(np.abs(np.arctan2(local[:, 1], local[:, 0])))
        # the people's offsets from the path's centre line, at the car's station (a person ahead
        # within range is within a few metres of it along the path)
        c, s = math.cos(heading), math.sin(heading)
        px, py = route.point(state.car_s, 0.0)
        lateral = -(state.ped_xy[:, 0] - px) * s + (state.ped_xy[:, 1] - py) * c
        near_path = np.abs(lateral) < route.half_width_m + AHEAD_EDGE_MARGIN_M
        ok = (local[:, 0] > 0) & (dist < AHEAD_RANGE_M) & (bearing < AHEAD_BEARING_DEG) & near_path
        if ok.any():
            i = int(np.flatnonzero(ok)[np.argmin(dist[ok])])
            cy, sy = math.cos(car.yaw), math.sin(car.yaw)
            vx, vy = (float(v) for v in state.ped_velocity[i])
            out.update(ped_x_m=float(local[i, 0]), ped_y_m=float(local[i, 1]),
                       ped_vx_mps=cy * vx + sy * vy, ped_vy_mps=-sy * vx + cy * vy)
    return SceneTargets(**out)


def camera_targets(targets: np.ndarray, position_m: tuple[float, float], yaw_deg: float) -> np.ndarray:
    """(N, 6) rows in :data:`TARGET_FIELDS` order, seen from a camera at ``position_m`` (car frame,
    x forward and y left) turned ``yaw_deg`` to the left: as if that camera were the car's centre
    camera (the recovery labels' view of a side camera), so the path offset and heading shift by the
    mount and the person's position and velocity are rotated into it."""
    t = np.array(targets, dtype=np.float64, copy=True)
    if yaw_deg == 0.0 and position_m[1] == 0.0:
        return t
    a = math.radians(yaw_deg)
    c, s = math.cos(a), math.sin(a)
    t[:, 0] += position_m[1]
    t[:, 1] += yaw_deg
    x, y = t[:, 2] - position_m[0], t[:, 3] - position_m[1]
    t[:, 2], t[:, 3] = c * x + s * y + position_m[0], -s * x + c * y
    vx, vy = t[:, 4].copy(), t[:, 5].copy()
    t[:, 4], t[:, 5] = c * vx + s * vy, -s * vx + c * vy
    return t


def mirror_targets(targets: np.ndarray) -> np.ndarray:
    """The rows of a left-right mirrored image: every lateral quantity and angle negated."""
    t = np.array(targets, dtype=np.float64, copy=True)
    t[:, [0, 1, 3, 5]] *= -1.0
    return t
