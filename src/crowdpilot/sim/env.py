"""The simulated campus as a ``gymnasium.Env``.

Observation: a dict of the three camera images ``left``, ``center``, ``right`` (uint8, H x W x 3)
and ``speed`` (the car's measured speed, m/s, shape (1,)); with ``render_cameras=False`` only
``speed`` (a state-only mode for fast expert runs); ``cameras`` names a subset to render (the
policy drives from ``center`` alone, so evaluation renders only that). Action: physical
``[steering_deg, speed_mps]`` within [-50, 50] x [0, 1.5] by default (``actions="physical"``, what
the class gives), or both scaled to -1..1 (``actions="normalized"``, what ``gym.make`` gives);
discretisation belongs to the policy.

A collision, leaving the path, an encounter rule broken or success *terminate*; the time limit
*truncates*. ``info`` carries ``subtask`` (the true sub-task, a :class:`~crowdpilot.labels.SubTask`),
``scenario``, ``region``, ``outcome`` (None while running), ``detail``, ``state`` (the privileged
:class:`~crowdpilot.sim.world.PrivilegedState` for the expert) and, on the last step, ``metrics``.
The reward is 0: this is an imitation-learning environment. ``reset`` options: ``scenario``,
``region`` (a name or split) and ``layout_seed`` (fix the road's geometry across seeds).

Example::

    import gymnasium as gym
    import crowdpilot  # registers the id (or gym.make("crowdpilot:crowdpilot/Campus-v0", ...))
    env = gym.make("crowdpilot/Campus-v0", scenario="crossing", region="test-1", render_cameras=False)
    obs, info = env.reset(seed=3)
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np

from crowdpilot import ENV_ID  # noqa: F401  (re-exported: crowdpilot.sim.env.ENV_ID)
from crowdpilot.errors import ActionError, ConfigError
from crowdpilot.sim.regions import SPLITS, get_region, region_names
from crowdpilot.sim.scenarios import Scenario
from crowdpilot.sim.scene import CAMERAS, CameraRig, camera_subset
from crowdpilot.sim.world import World, WorldConfig

ACTIONS = ("physical", "normalized")  # [steering_deg, speed_mps], or both scaled to -1..1


def resolve_regions(region: str | Sequence[str]) -> tuple[str, ...]:
    """Region names from one name, a split name ("train", "test") or a list of names (at least one)."""
    names = [region] if isinstance(region, str) else list(region)
    if not names:
        raise ConfigError(f"no region given: name at least one region or a split ({', '.join(SPLITS)})")
    out: list[str] = []
    for name in names:
        out.extend(region_names(name) if name in SPLITS else [get_region(name).name])
    return tuple(out)


def layout_seed_of(seed: int, regions: Sequence[str]) -> int:
    """The layout seed an episode reset with ``seed`` over ``regions`` draws for its world (as
    :meth:`CampusEnv.reset` does), so a held-out road (a region with a fixed ``layout_seed``) can be
    checked against every recorded episode's layout."""
    rng, _ = gym.utils.seeding.np_random(seed)
    rng.integers(len(resolve_regions(list(regions))))
    return int(rng.integers(2**31 - 1))


class CampusEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, scenario: str = "mixed", region: str | Sequence[str] = "train",
                 render_cameras: bool = True, camera: CameraRig = CameraRig(), world: WorldConfig = WorldConfig(),
                 render_mode: str | None = None, cameras: tuple[str, ...] = CAMERAS, actions: str = "physical"):
        if actions not in ACTIONS:
            raise ConfigError(f"actions={actions!r}: one of {', '.join(ACTIONS)}")
        self.actions = actions
        self.scenario = Scenario.parse(scenario)
        self.regions = resolve_regions(region)
        self.render_cameras = render_cameras
        self.camera = camera
        self.cameras = camera_subset(cameras)
        self.world_cfg = world
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode={render_mode!r}: expected None or 'rgb_array'")
        self.render_mode = render_mode
        car = world.car
        spaces: dict[str, gym.Space] = {}
        if render_cameras:
            for name in self.cameras:
                spaces[name] = gym.spaces.Box(0, 255, (camera.height, camera.width, 3), np.uint8)
        spaces["speed"] = gym.spaces.Box(0.0, car.max_speed_mps, (1,), np.float32)
        self.observation_space = gym.spaces.Dict(spaces)
        if actions == "normalized":  # [-1, 1] each: the steering's range, and the speed's from 0 to the top
            self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        else:
            self.action_space = gym.spaces.Box(np.array([-car.max_steer_deg, 0.0], np.float32),
                                               np.array([car.max_steer_deg, car.max_speed_mps], np.float32))
        self.world: World | None = None
        self._renderer = None
        self._views: dict[str, np.ndarray] = {}
        self._composer = None

    # -- gymnasium API ----------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = options or {}
        scenario = Scenario.parse(options["scenario"]) if "scenario" in options else self.scenario
        regions = resolve_regions(options["region"]) if "region" in options else self.regions
        region = regions[int(self.np_random.integers(len(regions)))]
        episode_seed = int(self.np_random.integers(2**31 - 1))
        layout = options.get("layout_seed")
        self.world = World(scenario, get_region(region), episode_seed, self.world_cfg,
                           layout_seed=None if layout is None else int(layout))
        if self.render_cameras:
            if self._renderer is None:
                from crowdpilot.sim.render import CameraRenderer

                self._renderer = CameraRenderer(self.camera, self.world_cfg.car, self.cameras)
            self._renderer.load(self.world.campus, self.world.specs, self.world.crowd.positions)
        if self._composer is not None:
            self._composer.reset()
        return self._observe(), self._info(False)

    def step(self, action):
        if self.world is None:
            raise RuntimeError("call reset() before step()")
        steer, speed = self._check_action(action)
        terminated, truncated = self.world.step(steer, speed)
        return self._observe(), 0.0, terminated, truncated, self._info(terminated or truncated)

    def render(self):
        """With ``render_mode="rgb_array"``: the camera row (when rendered) over a top-down map."""
        if self.render_mode != "rgb_array" or self.world is None:
            return None
        if self._composer is None:
            from crowdpilot.sim.video import FrameComposer

            self._composer = FrameComposer()
        return self._composer.compose(self.world, self._views or None)

    def parts(self) -> dict[str, np.ndarray]:
        """What each pixel of the current views shows: ``{camera: uint8 (H, W)}`` indices into
        :data:`~crowdpilot.sim.scene.PARTS` (privileged, like ``info["state"]``: for pretraining)."""
        if self._renderer is None or self.world is None:
            raise RuntimeError("parts() needs render_cameras=True and a reset()")
        return self._renderer.render_parts(self.world.car, self.world.crowd.positions)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # -- helpers ----------------------------------------------------------------------------------
    def _check_action(self, action) -> tuple[float, float]:
        """(steering_deg, speed_mps) of an action in this env's units, checked."""
        a = np.asarray(action, dtype=float)
        car = self.world_cfg.car
        if self.actions == "normalized":
            if a.shape != (2,) or not np.isfinite(a).all() or (np.abs(a) > 1 + 1e-6).any():
                raise ActionError(f"action {action!r}: expected [steering, speed], each a finite number within -1..1")
            return float(a[0]) * car.max_steer_deg, (float(a[1]) + 1.0) / 2.0 * car.max_speed_mps
        if a.shape != (2,):
            raise ActionError(f"action {action!r}: expected [steering_deg, speed_mps], shape (2,), got {a.shape}")
        steer, speed = float(a[0]), float(a[1])
        for name, v, lo, hi in (("steering_deg", steer, -car.max_steer_deg, car.max_steer_deg),
                                ("speed_mps", speed, 0.0, car.max_speed_mps)):
            if not math.isfinite(v):
                raise ActionError(f"action {name}={v}: not a finite number")
            if not lo - 1e-6 <= v <= hi + 1e-6:
                raise ActionError(f"action {name}={v:g}: outside {lo:g}..{hi:g}")
        return steer, speed

    def _observe(self) -> dict[str, np.ndarray]:
        w = self.world
        obs: dict[str, np.ndarray] = {}
        if self._renderer is not None:
            self._views = self._renderer.render(w.car, w.crowd.positions, w.crowd.velocities, w.cfg.car.dt_s)
            obs.update(self._views)
        obs["speed"] = np.array([min(max(w.car.speed_mps, 0.0), w.cfg.car.max_speed_mps)], np.float32)
        return obs

    def _info(self, final: bool) -> dict[str, Any]:
        w = self.world
        info: dict[str, Any] = {
            "subtask": w.subtask, "scenario": w.scenario.value, "region": w.region.name, "seed": w.seed,
            "outcome": w.outcome.value if w.outcome else None, "detail": w.outcome_detail,
            "state": w.privileged(),
        }
        if final:
            info["metrics"] = w.summary()
        return info
