"""Plane geometry of the campus: the route centreline and distances to the car's footprint.

Conventions: world frame x, y in metres, z up; headings in radians, counter-clockwise from +x.
A route point is addressed by arc length ``s`` (metres from the route start) and lateral offset
``d`` (metres, positive to the left of the direction of travel).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Route:
    """A path centreline sampled every ``ds_m``; ``s`` may start below 0 (path behind the start).

    ``length_m`` is the drivable route (s from 0 to length_m); samples continue beyond it so
    the path is seen running on.
    """

    xy: np.ndarray  # (N, 2) metres
    heading: np.ndarray  # (N,) radians
    s: np.ndarray  # (N,) metres, evenly spaced by ds_m
    curvature: np.ndarray  # (N,) 1/metre, positive turning left
    half_width_m: float
    length_m: float
    ds_m: float

    normal: np.ndarray = None  # (N, 2) unit normals pointing left; derived in __post_init__

    def __post_init__(self) -> None:
        object.__setattr__(self, "normal", np.stack([-np.sin(self.heading), np.cos(self.heading)], axis=1))
        object.__setattr__(self, "_cos", np.cos(self.heading))
        object.__setattr__(self, "_sin", np.sin(self.heading))

    @property
    def s0_m(self) -> float:
        return float(self.s[0])

    def index(self, s: float | np.ndarray) -> np.ndarray:
        """Nearest sample index for arc length ``s`` (clipped to the samples)."""
        i = np.rint((np.asarray(s) - self.s[0]) / self.ds_m).astype(np.int64)
        return np.clip(i, 0, len(self.s) - 1)

    def point(self, s: float, d: float) -> tuple[float, float]:
        """World (x, y) of one route coordinate (s, d); the scalar fast path of :meth:`to_world`."""
        u = min(max((s - self.s[0]) / self.ds_m, 0.0), len(self.s) - 1.000001)
        i = int(u)
        f = u - i
        p0, p1, n0, n1 = self.xy[i], self.xy[i + 1], self.normal[i], self.normal[i + 1]
        return (p0[0] + (p1[0] - p0[0]) * f + d * (n0[0] + (n1[0] - n0[0]) * f),
                p0[1] + (p1[1] - p0[1]) * f + d * (n0[1] + (n1[1] - n0[1]) * f))

    def to_world(self, s: float | np.ndarray, d: float | np.ndarray) -> np.ndarray:
        """World xy of route coordinates (s, d), linear between samples; shape (..., 2)."""
        u = np.clip((np.asarray(s, dtype=float) - self.s[0]) / self.ds_m, 0.0, len(self.s) - 1.000001)
        i = u.astype(np.int64)
        f = (u - i)[..., None]
        p = self.xy[i] * (1 - f) + self.xy[i + 1] * f
        n = self.normal[i] * (1 - f) + self.normal[i + 1] * f
        return p + np.asarray(d, dtype=float)[..., None] * n

    def heading_at(self, s: float | np.ndarray) -> np.ndarray:
        return self.heading[self.index(s)]

    def project(self, xy: np.ndarray, hint: int | None = None, window: int = 40) -> tuple[float, float, int]:
        """Route coordinates (s, d) of one point and the nearest sample index.

        With ``hint`` (the index found last step) only ``window`` samples either side are searched,
        which keeps the per-step cost constant.
        """
        if hint is None:
            lo, hi = 0, len(self.s)
        else:
            lo, hi = max(0, hint - window), min(len(self.s), hint + window + 1)
        diff = self.xy[lo:hi] - xy
        j = int(np.argmin(np.einsum("ij,ij->i", diff, diff))) + lo
        h = self.heading[j]
        dx, dy = xy[0] - self.xy[j, 0], xy[1] - self.xy[j, 1]
        c, sn = np.cos(h), np.sin(h)
        return float(self.s[j] + c * dx + sn * dy), float(-sn * dx + c * dy), j

    def project_many(self, xy: np.ndarray, hint: int, window: int = 40) -> tuple[np.ndarray, np.ndarray]:
        """Route coordinates (s, d) of a chain of (K, 2) points that starts near sample ``hint``
        (a predicted trajectory): the nearest sample of each within one window, from ``window``
        samples behind ``hint`` to ``window`` beyond the chain's length. That is what :meth:`project`
        gives point by point with its hint carried along, unless the route comes back within the
        window's reach of itself."""
        step = np.diff(xy, axis=0)
        length = float(np.sqrt(np.einsum("ij,ij->i", step, step)).sum())
        reach = window + int(math.ceil(length / self.ds_m))
        lo, hi = max(0, hint - window), min(len(self.s), hint + reach + 1)
        diff = self.xy[lo:hi][None, :, :] - xy[:, None, :]
        j = np.argmin(np.einsum("kij,kij->ki", diff, diff), axis=1) + lo
        dx, dy = xy[:, 0] - self.xy[j, 0], xy[:, 1] - self.xy[j, 1]
        c, sn = self._cos[j], self._sin[j]
        return self.s[j] + c * dx + sn * dy, -sn * dx + c * dy

    def track(self, x: float, y: float, hint: int) -> tuple[float, float, int]:
        """:meth:`project` for a point near its previous sample ``hint``: two Newton steps along
        the tangent instead of a search (exact on straights, valid closer than the turn radius)."""
        xy, cos_h, sin_h, last = self._lists()
        i = hint
        for _ in range(2):
            px, py = xy[i]
            i = min(max(i + round(((x - px) * cos_h[i] + (y - py) * sin_h[i]) / self.ds_m), 0), last)
        px, py = xy[i]
        dx, dy = x - px, y - py
        return (self.s0_m + i * self.ds_m + cos_h[i] * dx + sin_h[i] * dy, -sin_h[i] * dx + cos_h[i] * dy, i)

    def track_many(self, xy: np.ndarray, hints: np.ndarray,
                   iterations: int = 2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Vectorised :meth:`track` for (M, 2) points and their previous sample indices."""
        i = hints
        last = len(self.s) - 1
        for _ in range(iterations):
            rel = xy - self.xy[i]
            along = rel[:, 0] * self._cos[i] + rel[:, 1] * self._sin[i]
            i = np.minimum(np.maximum(i + np.rint(along / self.ds_m).astype(np.int64), 0), last)
        rel = xy - self.xy[i]
        c, sn = self._cos[i], self._sin[i]
        return self.s[i] + c * rel[:, 0] + sn * rel[:, 1], -sn * rel[:, 0] + c * rel[:, 1], i

    def _lists(self):
        """Python-list copies for the scalar fast paths (indexing numpy from Python is slow)."""
        cache = self.__dict__.get("_list_cache")
        if cache is None:
            cache = (list(map(tuple, self.xy.tolist())), self._cos.tolist(), self._sin.tolist(), len(self.s) - 1)
            object.__setattr__(self, "_list_cache", cache)
        return cache


def build_route(
    segments: list[tuple[float, float]], half_width_m: float, length_m: float, ds_m: float = 0.1, s0_m: float = -4.0
) -> Route:
    """Integrate constant-curvature segments ``(length_m, curvature_per_m)`` into a centreline.

    The route starts at the origin heading +x at s=0; the part with s<0 runs straight behind it.
    """
    n_back = int(round(-s0_m / ds_m))
    ks = [np.zeros(n_back)]
    for seg_len, k in segments:
        ks.append(np.full(int(round(seg_len / ds_m)), k))
    curvature = np.concatenate(ks)
    s = s0_m + ds_m * np.arange(len(curvature))
    heading = np.zeros_like(s)
    heading[n_back + 1 :] = np.cumsum(curvature[n_back:-1]) * ds_m
    xy = np.zeros((len(s), 2))
    # midpoint-heading integration of the arc; exact enough at ds = 0.1 m
    mid = heading[n_back:-1] + 0.5 * curvature[n_back:-1] * ds_m
    steps = ds_m * np.stack([np.cos(mid), np.sin(mid)], axis=1)
    xy[n_back + 1 :] = np.cumsum(steps, axis=0)
    xy[:n_back] = np.stack([s[:n_back], np.zeros(n_back)], axis=1)
    return Route(xy=xy, heading=heading, s=s, curvature=curvature, half_width_m=half_width_m,
                 length_m=length_m, ds_m=ds_m)


def range_and_bearing(points: np.ndarray, x: float, y: float, heading: float) -> tuple[np.ndarray, np.ndarray]:
    """Distances (metres) of (M, 2) world points from (x, y) and their absolute bearings off
    ``heading`` (radians, 0..pi)."""
    dx, dy = points[..., 0] - x, points[..., 1] - y
    bearing = np.arctan2(dy, dx) - heading
    return np.hypot(dx, dy), np.abs((bearing + np.pi) % (2 * np.pi) - np.pi)


def to_car_frame(points: np.ndarray, x: float | np.ndarray, y: float | np.ndarray,
                 yaw: float | np.ndarray) -> np.ndarray:
    """(..., 2) world points expressed in the car frame (x forward, y left), metres. The pose is
    one (x, y, yaw), or arrays of poses that broadcast to ``points[..., 0]``'s shape."""
    c, s = (np.cos(yaw), np.sin(yaw)) if np.ndim(yaw) else (math.cos(yaw), math.sin(yaw))
    dx = points[..., 0] - x
    dy = points[..., 1] - y
    out = np.empty(points.shape)
    out[..., 0] = c * dx + s * dy
    out[..., 1] = c * dy - s * dx
    return out


def box_distance(local: np.ndarray, half_length_m: float, half_width_m: float) -> np.ndarray:
    """Distance from car-frame points (..., 2) to the footprint rectangle; 0 inside."""
    qx = np.maximum(np.abs(local[..., 0]) - half_length_m, 0.0)
    qy = np.maximum(np.abs(local[..., 1]) - half_width_m, 0.0)
    return np.hypot(qx, qy)


def box_segment_distance(p0: np.ndarray, p1: np.ndarray, half_length_m: float, half_width_m: float) -> np.ndarray:
    """Distance from car-frame segments p0->p1 (M, 2 each) to the footprint rectangle; 0 if they touch.

    The distance to a convex box is convex along a segment and smooth inside each Voronoi region of
    the box, so its minimum lies at an endpoint, where the segment crosses a face line (x = +-hl,
    y = +-hw; this also catches entering the box) or at the closest approach to a corner.
    """
    v = p1 - p0
    vv = np.einsum("mj,mj->m", v, v) + 1e-12
    ts = [np.zeros(len(p0)), np.ones(len(p0))]
    for cx in (half_length_m, -half_length_m):
        for cy in (half_width_m, -half_width_m):
            ts.append(np.clip(((cx - p0[:, 0]) * v[:, 0] + (cy - p0[:, 1]) * v[:, 1]) / vv, 0.0, 1.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        for axis, h in ((0, half_length_m), (1, half_width_m)):
            moving = np.abs(v[:, axis]) > 1e-12
            for line in (h, -h):
                ts.append(np.where(moving, np.clip((line - p0[:, axis]) / v[:, axis], 0.0, 1.0), 0.0))
    t = np.stack(ts, axis=1)  # (M, 10)
    pts = p0[:, None, :] + t[..., None] * v[:, None, :]
    return box_distance(pts, half_length_m, half_width_m).min(axis=1)
