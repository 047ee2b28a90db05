"""Procedural textures for a region's appearance, made once per region as PNG bytes for MuJoCo.

Each is a tile: the path tile spans the path's width (u across, 0..1) and one width of length
(v along), so patterns keep their proportions on any path; the grass tile covers 4 m.
"""

from __future__ import annotations

import io
from functools import lru_cache

import numpy as np
from PIL import Image

from crowdpilot.sim.regions import Appearance

SIZE = 128


def _noise(rng: np.random.Generator, size: int, scales: tuple[int, ...] = (4, 16, 64)) -> np.ndarray:
    """Tileable value noise in 0..1, summed over octaves of ``scales`` cells."""
    out = np.zeros((size, size))
    weight = 0.0
    for k, cells in enumerate(scales):
        grid = rng.random((cells, cells))
        reps = size // cells
        layer = np.kron(grid, np.ones((reps, reps)))
        # smooth by averaging with shifted copies (tileable: roll wraps around)
        for _ in range(2):
            layer = (layer + np.roll(layer, reps // 2, 0) + np.roll(layer, reps // 2, 1)
                     + np.roll(np.roll(layer, reps // 2, 0), reps // 2, 1)) / 4
        w = 0.5 ** k
        out += w * layer
        weight += w
    out /= weight
    return (out - out.min()) / max(out.max() - out.min(), 1e-9)


def _mix(a: tuple[float, float, float], b: tuple[float, float, float], t: np.ndarray) -> np.ndarray:
    return np.asarray(a)[None, None, :] * (1 - t[..., None]) + np.asarray(b)[None, None, :] * t[..., None]


def _png(rgb01: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray((np.clip(rgb01, 0, 1) * 255).astype(np.uint8)).save(buf, format="PNG")
    return buf.getvalue()


def grass(app: Appearance, seed: int) -> bytes:
    rng = np.random.default_rng(seed)
    t = _noise(rng, SIZE, (8, 32, 128))
    return _png(_mix(app.grass_rgb, app.grass_rgb2, t))


def path(app: Appearance, seed: int) -> bytes:
    """The path tile; rows are v (along the path), columns u (across)."""
    rng = np.random.default_rng(seed)
    n = SIZE
    fine = _noise(rng, n, (32, 128))
    v, u = np.mgrid[0:n, 0:n] / n
    pattern = app.path_pattern
    if pattern == "asphalt":
        img = _mix(app.path_rgb, app.path_rgb2, 0.6 * fine + 0.4 * rng.random((n, n)))
    elif pattern == "gravel":
        img = _mix(app.path_rgb, app.path_rgb2, np.clip(fine + 0.6 * (rng.random((n, n)) - 0.5), 0, 1))
    else:
        rows, cols = (4, 3) if pattern == "slabs" else (16, 6)
        joint = 0.035 if pattern == "slabs" else 0.08
        r = v * rows
        offset = 0.5 * (np.floor(r) % 2) if pattern == "bricks" else 0.0
        c = u * cols + offset
        cell = (np.floor(r) * 7 + np.floor(c) * 13) % 5 / 4.0  # per-stone shade
        img = _mix(app.path_rgb, app.path_rgb2, 0.5 * cell + 0.5 * fine)
        grout = (np.abs(r - np.rint(r)) < joint * rows / 4) | (np.abs(c - np.rint(c)) < joint * cols / 4)
        img[grout] = np.asarray(app.path_rgb2) * 0.7
    if app.centre_line_rgb is not None:
        dash = (v % 0.5) < 0.3
        line = (np.abs(u - 0.5) < 0.015) & dash
        img[line] = app.centre_line_rgb
    edge = (u < 0.012) | (u > 0.988)
    img[edge] = img[edge] * 0.8
    return _png(img)


def facade(app: Appearance, seed: int) -> bytes:
    """A wall tile of one storey by two window bays."""
    rng = np.random.default_rng(seed)
    n = SIZE
    v, u = np.mgrid[0:n, 0:n] / n
    img = _mix(app.wall_rgb, tuple(0.85 * c for c in app.wall_rgb), _noise(rng, n, (16, 64)))
    windows = ((u % 0.5) > 0.12) & ((u % 0.5) < 0.38) & (v > 0.25) & (v < 0.75)
    img[windows] = app.window_rgb
    return _png(img)


@lru_cache(maxsize=32)
def region_textures(app: Appearance, seed: int = 0) -> dict[str, bytes]:
    """The PNG assets of one appearance: ``grass.png``, ``path.png`` and ``facade.png``."""
    return {"grass.png": grass(app, seed), "path.png": path(app, seed + 1), "facade.png": facade(app, seed + 2)}
