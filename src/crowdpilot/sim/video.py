"""Pictures of an episode for people: the three camera views side by side over a top-down map,
with the sub-task and outcome written on it (encode them with :class:`crowdpilot.data.video.Mp4Writer`).
"""

from __future__ import annotations

import math

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from crowdpilot.labels import SubTask
from crowdpilot.sim.scene import CAMERAS
from crowdpilot.sim.world import World

ROLE_RGB = {SubTask.CONFRONTING: (230, 60, 40), SubTask.PEDESTRIAN_FOLLOWING: (40, 120, 230),
            SubTask.CROSSING: (250, 190, 20)}


def _font(size: int):
    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow without FreeType
        return ImageFont.load_default()


def _rgb255(rgb) -> tuple[int, int, int]:
    return tuple(int(255 * c) for c in rgb)


class FrameComposer:
    """Draws one video frame of ``world``: camera row (if given) over a car-centred map."""

    def __init__(self, width_px: int = 768, map_height_px: int = 288, px_per_m: float = 14.0):
        self.width = width_px
        self.map_height = map_height_px
        self.scale = px_per_m
        self._font = _font(14)
        self._trail: list[tuple[float, float]] = []

    def reset(self) -> None:
        self._trail = []

    def compose(self, world: World, views: dict[str, np.ndarray] | None = None,
                caption: str = "") -> np.ndarray:
        """An RGB uint8 frame (height, width, 3); both sides are even, as H.264 needs."""
        parts = []
        if views:
            row = np.concatenate([views[n] for n in CAMERAS if n in views], axis=1)
            k = max(1, self.width // row.shape[1])
            row = np.repeat(np.repeat(row, k, axis=0), k, axis=1)
            pad = self.width - row.shape[1]
            if pad > 0:
                row = np.pad(row, ((0, 0), (pad // 2, pad - pad // 2), (0, 0)))
            parts.append(row[:, : self.width])
        parts.append(self._map(world, caption))
        frame = np.concatenate(parts, axis=0)
        h = frame.shape[0] - frame.shape[0] % 2
        return np.ascontiguousarray(frame[:h])

    def _map(self, world: World, caption: str) -> np.ndarray:
        app = world.region.appearance
        img = Image.new("RGB", (self.width, self.map_height), _rgb255(app.grass_rgb))
        draw = ImageDraw.Draw(img)
        car = world.car
        ox, oy = car.x, car.y
        cy, sy = math.cos(car.yaw), math.sin(car.yaw)
        w0, h2, k = self.width * 0.3, self.map_height / 2 + 10, self.scale

        def px(xy) -> list[tuple[float, float]]:
            """World points to pixels of a car-up map: the car's heading points right."""
            a = np.atleast_2d(np.asarray(xy, dtype=float)) - (ox, oy)
            fwd, lat = a[:, 0] * cy + a[:, 1] * sy, -a[:, 0] * sy + a[:, 1] * cy
            return list(zip((w0 + k * fwd).tolist(), (h2 - k * lat).tolist(), strict=True))

        route = world.route
        hw = route.half_width_m
        left, right = route.xy + hw * route.normal, route.xy - hw * route.normal
        path_rgb = _rgb255(app.path_rgb)
        for sp in world.campus.side_paths:
            h = float(route.heading_at(sp.s_m))
            base = route.to_world(sp.s_m, sp.side * hw)
            out = np.array([-math.sin(h), math.cos(h)]) * sp.side
            along = np.array([math.cos(h), math.sin(h)]) * sp.width_m / 2
            end = base + out * sp.length_m
            draw.polygon(px([base - along, base + along, end + along, end - along]), fill=path_rgb)
        draw.polygon(px(np.concatenate([left[::3], right[::-3]])), fill=path_rgb)
        end = route.to_world(np.array([route.length_m] * 2), np.array([-hw, hw]))
        draw.line(px(end), fill=(255, 255, 255), width=3)
        for wall in world.campus.walls:
            c, s = math.cos(wall.yaw), math.sin(wall.yaw)
            corners = [(wall.xy[0] + c * a * wall.half_length_m - s * b * wall.half_depth_m,
                        wall.xy[1] + s * a * wall.half_length_m + c * b * wall.half_depth_m)
                       for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
            draw.polygon(px(corners), fill=_rgb255(app.wall_rgb), outline=(60, 60, 60))
        for o in world.campus.obstacles:
            (x, y), = px(o.xy)
            r = max(2.0, k * (o.radius_m if o.kind == "post" else 0.28 * o.height_m * 0.5))
            colour = _rgb255(app.crown_rgb if o.kind == "tree" else app.post_rgb)
            draw.ellipse((x - r, y - r, x + r, y + r), fill=colour)
        self._trail.append((car.x, car.y))
        if len(self._trail) > 1:
            draw.line(px(self._trail), fill=(30, 30, 200), width=2)
        roles = {e.ped: e.kind for e in world.encounters}
        for i, (p, v) in enumerate(zip(world.crowd.positions, world.crowd.velocities, strict=True)):
            (x, y), = px(p)
            r = k * world.crowd.radius[i]
            ring = ROLE_RGB.get(roles.get(i))
            draw.ellipse((x - r, y - r, x + r, y + r), fill=_rgb255(world.specs[i].shirt_rgb),
                         outline=ring or (20, 20, 20), width=3 if ring else 1)
            (vx, vy), = px(p + v)
            draw.line([(x, y), (vx, vy)], fill=(20, 20, 20), width=1)
        c, s = math.cos(car.yaw), math.sin(car.yaw)
        hl, hwc = world.cfg.car.half_length_m, world.cfg.car.half_width_m
        body = [(car.x + c * a * hl - s * b * hwc, car.y + s * a * hl + c * b * hwc)
                for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
        draw.polygon(px(body), fill=(30, 60, 220), outline=(255, 255, 255))
        status = world.outcome.value.upper() if world.outcome else "running"
        text = (f"{world.scenario.value} | {world.region.name} | t={world.t_s:5.1f} s | "
                f"sub-task: {world.subtask.slug} | v={car.speed_mps:4.2f} m/s "
                f"steer={car.steer_deg:+5.1f} deg | {status}")
        draw.rectangle((0, 0, self.width, 20), fill=(0, 0, 0))
        draw.text((6, 2), text, fill=(255, 255, 255), font=self._font)
        if caption or world.outcome:
            draw.text((6, self.map_height - 20), caption or world.outcome_detail, fill=(255, 255, 255), font=self._font)
        return np.asarray(img)
