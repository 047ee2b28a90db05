"""Recorded people: real pedestrian trajectories (the UCY recordings) replayed as background walkers.

A recording is a plain-text table, one row per person per annotated frame, ``frame_id person_id
x_m y_m`` (tab- or space-separated; the ETH/UCY benchmark's format), annotated frames 0.4 s apart.
:func:`load_recording` reads one (a name shipped with crowdpilot, see :data:`SHIPPED`, or a path),
resamples every person's track linearly to the control rate, and gives each person a *slot* so that
no two people share one at any time: the world holds one body per slot, which is how a fixed set of
simulated agents shows people who come and go.

:class:`ReplayedCrowd` lays the recording onto a route: its dominant walking direction (the principal
axis of the people's steps) along the path, the scene's middle on the path's centre line, in
metres unscaled, and one copy of the scene per stretch of path as long as the scene, each from its
own moment of the recording. People move exactly as recorded and do not react to the car; one who
would appear within ``APPEAR_CLEAR_M`` of the car stays away until they leave (a person does not
materialise on the car, as no one walks out of thin air). Outside the recording's scene (before
they enter it, after they leave) a person is parked far from the campus, where no one sees them.
"""

from __future__ import annotations

import functools
import gzip
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from crowdpilot.errors import ConfigError
from crowdpilot.sim.geometry import Route

FRAME_PERIOD_S = 0.4  # UCY: every 10th frame of 25 frames/s video is annotated
SHIPPED_DIR = Path(__file__).parent / "pedestrians"
# the recordings that ship with crowdpilot (credit in pedestrians/README.md)
SHIPPED: dict[str, str] = {"students003": "students003.txt.gz", "zara01": "crowds_zara01.txt.gz"}
APPEAR_CLEAR_M = 4.0  # a person who would appear this close to the car (m, centre to centre) stays away
MAX_STEP_M = 0.5  # one step's move beyond this (5 m/s at 10 Hz) is a jump, not a walk
PARK_M = 5_000.0  # where people out of the scene wait (m from the origin; the renderer culls beyond 60 m)


@dataclass(frozen=True)
class Recording:
    """A recording resampled to ``dt_s``: ``xy[j, k]`` is slot k's person at step j (NaN: the slot
    is empty then), in the recording's own ground frame (metres)."""

    name: str
    dt_s: float
    xy: np.ndarray  # (steps, slots, 2) float64, NaN where empty
    people: int  # distinct people in the recording
    axis_rad: float  # the dominant walking direction (radians in the recording's frame, mod pi)

    @property
    def steps(self) -> int:
        return self.xy.shape[0]

    @property
    def slots(self) -> int:
        return self.xy.shape[1]

    @property
    def duration_s(self) -> float:
        return self.steps * self.dt_s


def _read_rows(path: Path) -> np.ndarray:
    """(N, 4) rows of frame, person, x, y; ConfigError naming the file and line of a bad row."""
    opener = gzip.open if path.suffix == ".gz" else open
    try:
        with opener(path, "rt") as f:
            text = f.read()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the recording ({exc.strerror or exc})") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a text file of trajectories") from None
    rows = []
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        parts = line.split()
        try:
            values = [float(v) for v in parts]
        except ValueError:
            values = []
        if len(values) != 4 or not all(math.isfinite(v) for v in values):
            raise ConfigError(f"{path}: line {n}: {line.strip()[:60]!r} is not 'frame_id person_id x_m y_m' "
                              "(four finite numbers)")
        rows.append(values)
    if not rows:
        raise ConfigError(f"{path}: no trajectory rows")
    return np.array(rows)


def _dominant_axis(rows: np.ndarray) -> float:
    """The principal direction of everyone's steps between annotated frames (radians, mod pi)."""
    steps = []
    for pid in np.unique(rows[:, 1]):
        own = rows[rows[:, 1] == pid]
        own = own[np.argsort(own[:, 0])]
        steps.append(np.diff(own[:, 2:], axis=0))
    d = np.concatenate(steps) if steps else np.zeros((0, 2))
    if len(d) == 0:
        return 0.0
    cov = d.T @ d
    w, v = np.linalg.eigh(cov)
    return float(math.atan2(v[1, -1], v[0, -1]))


@functools.lru_cache(maxsize=4)
def load_recording(source: str, dt_s: float = 0.1) -> Recording:
    """A shipped recording by name, or a trajectory file by path, resampled to ``dt_s`` (cached)."""
    if source in SHIPPED:
        path = SHIPPED_DIR / SHIPPED[source]
    else:
        path = Path(source)
        if not path.is_file():
            raise ConfigError(f"recorded crowd {source!r}: neither a shipped recording "
                              f"({', '.join(SHIPPED)}) nor a file")
    rows = _read_rows(path)
    frames = np.unique(rows[:, 0])
    step = float(np.min(np.diff(frames))) if len(frames) > 1 else 1.0
    if step <= 0:
        raise ConfigError(f"{path}: frame ids do not increase")
    t = (rows[:, 0] - frames[0]) / step * FRAME_PERIOD_S  # seconds
    n_steps = int(round(float(t.max()) / dt_s)) + 1
    grid = np.arange(n_steps) * dt_s
    people = np.unique(rows[:, 1])
    spans, tracks = [], []
    for pid in people:
        mine = rows[:, 1] == pid
        order = np.argsort(t[mine])
        tp, xy = t[mine][order], rows[mine][order][:, 2:]
        if len(np.unique(tp)) != len(tp):
            raise ConfigError(f"{path}: person {pid:g} has two rows for one frame")
        j0, j1 = int(math.ceil(tp[0] / dt_s - 1e-9)), int(math.floor(tp[-1] / dt_s + 1e-9))
        spans.append((j0, j1))
        g = grid[j0:j1 + 1]
        tracks.append(np.stack([np.interp(g, tp, xy[:, 0]), np.interp(g, tp, xy[:, 1])], axis=1))
    # slots: people in order of appearance, each into the first slot empty for a step before they
    # appear (an interval colouring: about as many slots as people at once at the busiest moment)
    free_at: list[int] = []
    slot_of = [0] * len(people)
    for i in sorted(range(len(people)), key=lambda i: spans[i]):
        j0, j1 = spans[i]
        k = next((k for k, f in enumerate(free_at) if f < j0 - 1), None)  # an empty step between
        if k is None:
            free_at.append(j1)
            k = len(free_at) - 1
        free_at[k] = j1
        slot_of[i] = k
    out = np.full((n_steps, max(len(free_at), 1), 2), np.nan)
    for i, (j0, j1) in enumerate(spans):
        out[j0:j1 + 1, slot_of[i]] = tracks[i]
    name = source if source in SHIPPED else path.name
    return Recording(name, dt_s, out, len(people), _dominant_axis(rows))


class ReplayedCrowd:
    """``recording`` laid along ``route`` (see the module's docstring); deterministic for ``rng``.

    ``at(step, car_xy)`` gives every body's world xy and velocity (M, 2) at a world step, parked
    bodies far away and still.
    """

    def __init__(self, recording: Recording, route: Route, rng: np.random.Generator):
        self.recording = recording
        self.route = route
        c, s = math.cos(-recording.axis_rad), math.sin(-recording.axis_rad)
        finite = recording.xy[np.isfinite(recording.xy[..., 0])]
        rot = finite @ np.array([[c, s], [-s, c]])  # (u, v): u along the dominant direction
        self._rot = np.array([[c, s], [-s, c]])
        self._u0, self._u1 = float(rot[:, 0].min()), float(rot[:, 0].max())
        self._v_mid = float(0.5 * (rot[:, 1].min() + rot[:, 1].max()))
        length = max(self._u1 - self._u0, 1.0)
        self.tiles = max(1, int(math.ceil((float(route.s[-1]) - float(route.s[0])) / length)))
        self._length = length
        # per tile: its start on the route, its moment in the recording, which way it faces
        self._s0 = float(route.s[0]) + length * np.arange(self.tiles)
        self._j0 = rng.integers(0, recording.steps, size=self.tiles)
        self._flip_u = rng.choice([-1.0, 1.0], size=self.tiles)
        self._flip_v = rng.choice([-1.0, 1.0], size=self.tiles)
        self._hidden = np.zeros((self.tiles, recording.slots), bool)
        self._was_present = np.zeros((self.tiles, recording.slots), bool)
        self._last: np.ndarray | None = None
        n = self.tiles * recording.slots
        self.parked = np.stack([np.full(n, PARK_M), PARK_M + 3.0 * np.arange(n)], axis=1)

    def __len__(self) -> int:
        return self.tiles * self.recording.slots

    def _mapped(self, step: int) -> np.ndarray:
        """(tiles, slots, 2) world xy at world step ``step``; NaN where no one is (or off the path's ends)."""
        rec = self.recording
        j = (self._j0 + step) % rec.steps
        local = rec.xy[j] @ self._rot  # (tiles, slots, 2): (u, v)
        u = (local[..., 0] - self._u0) * self._flip_u[:, None]
        u = np.where(self._flip_u[:, None] > 0, u, u + self._length)
        s = self._s0[:, None] + u
        d = (local[..., 1] - self._v_mid) * self._flip_v[:, None]
        inside = np.isfinite(s) & (s >= self.route.s[0]) & (s <= self.route.s[-1])
        xy = self.route.to_world(np.where(inside, s, 0.0), np.where(inside, d, 0.0))
        return np.where(inside[..., None], xy, np.nan)

    def at(self, step: int, car_xy: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
        """(M, 2) world xy and (M, 2) velocities (m/s) of every body at world ``step``, called once
        per step in order: the recorded place, or parked. A body that appears, parks or jumps (the
        recording looping, a slot passing to its next person) has no velocity that step."""
        xy = self._mapped(step)
        present = np.isfinite(xy[..., 0])
        prev = self._last.reshape(xy.shape) if self._last is not None else np.full_like(xy, np.nan)
        with np.errstate(invalid="ignore"):
            moved = np.hypot(xy[..., 0] - prev[..., 0], xy[..., 1] - prev[..., 1])
        continuing = present & self._was_present & (moved <= MAX_STEP_M)
        arriving = present & ~continuing
        if arriving.any():
            near = np.hypot(xy[..., 0] - car_xy[0], xy[..., 1] - car_xy[1]) < APPEAR_CLEAR_M
            self._hidden = np.where(arriving, near, self._hidden)
        self._hidden &= present
        self._was_present = present
        self._last = xy.reshape(-1, 2)
        shown = present & ~self._hidden
        out = self.parked.copy()
        out[shown.reshape(-1)] = xy.reshape(-1, 2)[shown.reshape(-1)]
        velocity = np.zeros_like(out)
        keep = (shown & continuing).reshape(-1)
        velocity[keep] = (xy - prev).reshape(-1, 2)[keep] / self.recording.dt_s
        return out, velocity
