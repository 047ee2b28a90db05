"""Recording the expert's demonstrations into the store: the data collection of Algorithm 1.

Each frame keeps the three images, what the simulator knew of it (``state.parquet``,
:mod:`crowdpilot.sim.privileged`), the expert's action (also the executed one: the expert drives,
unless steering noise is injected or the bypass is driven late, :mod:`crowdpilot.expert.noise`),
``mu*`` as ``subtask_expert`` and the sim clock. Episodes are keyed by (source, scenario, seed, noise,
late bypass):
re-running a collection skips the episodes already stored, so an interrupted one resumes. Episodes
are independent rollouts, driven in parallel like DAgger's (:mod:`crowdpilot.drive.parallel`).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from crowdpilot.config import first_difference, read_as_now, require
from crowdpilot.data.files import standard_json
from crowdpilot.data.store import CAMERAS, EpisodeStore, Frame
from crowdpilot.drive.parallel import Backend, run_jobs, worker_cache
from crowdpilot.errors import ConfigError
from crowdpilot.expert.noise import LateBypass, SteeringNoise
from crowdpilot.expert.rollout import expert_episode
from crowdpilot.expert.scripted import ScriptedExpert
from crowdpilot.labels import Driver, Source
from crowdpilot.sim.env import CampusEnv
from crowdpilot.sim.privileged import SceneTargets, scene_targets
from crowdpilot.sim.scenarios import Scenario
from crowdpilot.sim.scene import CameraRig
from crowdpilot.sim.world import WorldConfig

SOURCE = Source.EXPERT.value
# the most episodes one collection may ask for: its job list is built up front (a million
# demonstrations is some 250 million frames, beyond any store this writes)
MAX_EPISODES = 1_000_000


@dataclass(frozen=True)
class DemoJob:
    """One demonstration episode, as a job for a rollout worker."""

    scenario: str
    seed: int
    regions: tuple[str, ...]
    world: WorldConfig
    camera: CameraRig
    noise: SteeringNoise = SteeringNoise()
    late: LateBypass = LateBypass()


def run_demo_job(job: DemoJob) -> tuple[list[Frame], dict[str, np.ndarray], dict]:
    """Drive one demonstration in this worker (its env cached); returns (frames, images per camera, final info)."""
    env = worker_cache(("demo-env", job.regions, job.world, job.camera),
                       lambda: CampusEnv(scenario="path_following", region=list(job.regions), camera=job.camera,
                                         world=job.world))
    expert = ScriptedExpert.of(job.world)
    frames: list[Frame] = []
    targets: list[SceneTargets] = []
    images: dict[str, list[np.ndarray]] = {c: [] for c in CAMERAS}

    def record(obs: dict, info: dict, action, executed) -> None:
        if action is None:
            return  # the last observation has no action to pair with
        t = info["state"].t_s
        frames.append(Frame(timestamp_s=t, speed_mps=float(obs["speed"][0]),
                            expert_steer_deg=action[0], expert_speed_mps=action[1],
                            executed_steer_deg=executed[0], executed_speed_mps=executed[1],
                            driver=int(Driver.EXPERT), subtask_expert=int(info["subtask"]),
                            t_left_s=t, t_center_s=t, t_right_s=t))
        targets.append(scene_targets(info["state"]))
        for c in CAMERAS:
            images[c].append(obs[c])

    final = expert_episode(env, expert, job.seed, record, options={"scenario": job.scenario}, noise=job.noise,
                           late=job.late)
    return frames, {c: np.stack(v) for c, v in images.items()}, {
        **{k: final[k] for k in ("region", "outcome", "metrics")}, "targets": targets}


def collect_expert(store: EpisodeStore, scenarios: Sequence[Scenario], regions: Sequence[str], episodes: int,
                   seed: int = 0, world: WorldConfig = WorldConfig(), camera: CameraRig | None = None,
                   on_frame: Callable[[], None] | None = None, backend: Backend = Backend(kind="serial"),
                   noise: SteeringNoise = SteeringNoise(), late: LateBypass = LateBypass()) -> list[str]:
    """Record ``episodes`` expert episodes, cycling through ``scenarios``; returns the new episode ids.

    Episode ``k`` uses scenario ``scenarios[k % len]`` and seed ``seed + k`` (which also draws its
    region from ``regions``, and with ``noise`` active its steering impulses: the labels stay the
    expert's, the executed steering is perturbed; with ``late`` active, whether and how late the
    executed bypass starts; the episode's metadata keeps ``noise`` and ``late_bypass``). The
    episodes are driven on ``backend`` and stored in episode order as they finish (the same store
    whichever backend drove them); ``on_frame`` is called once per stored frame.
    """
    if not scenarios:
        raise ConfigError("no scenario given: name at least one of " + ", ".join(s.value for s in Scenario))
    require(seed >= 0, "seed", seed, "a seed is a non-negative integer")
    require(1 <= episodes <= MAX_EPISODES, "episodes", episodes, f"within 1..{MAX_EPISODES:,}")
    camera = camera or CameraRig(width=store.info["width"], height=store.info["height"])
    with store.collection(f"collecting {episodes} expert episodes from seed {seed}"):
        return _collect(store, scenarios, regions, episodes, seed, world, camera, on_frame, backend, noise, late)


def _collect(store: EpisodeStore, scenarios: Sequence[Scenario], regions: Sequence[str], episodes: int, seed: int,
             world: WorldConfig, camera: CameraRig, on_frame: Callable[[], None] | None, backend: Backend,
             noise: SteeringNoise, late: LateBypass) -> list[str]:
    """``collect_expert``'s work, while the collection holds the store (so what is there stays what it found)."""
    # an episode is the same one only with the same perturbations (a clean episode is no noisy one's resume)
    tags = {name: dataclasses.asdict(p) if p.active else None for name, p in (("noise", noise), ("late_bypass", late))}
    # ... and in the same world: a resume with other regions or another crowd is refused, not skipped
    setting = {"regions": list(regions), "world": json.loads(standard_json(dataclasses.asdict(world)))}
    done: dict[tuple, tuple[str, dict]] = {}
    for ep in store.episode_ids():
        m = store.meta(ep)
        done[(m.get("source"), m.get("scenario"), m.get("seed"),
              *(json.dumps(m.get(name), sort_keys=True) for name in tags))] = (ep, m)
    key = tuple(json.dumps(t, sort_keys=True) for t in tags.values())  # tuples and stored lists dump alike
    jobs = []
    for k in range(episodes):
        scenario = scenarios[k % len(scenarios)].value
        there = done.get((SOURCE, scenario, seed + k, *key))
        if there is None:
            jobs.append(DemoJob(scenario, seed + k, tuple(regions), world, camera, noise, late))
            continue
        ep, meta = there
        for field, want in setting.items():
            have = meta.get(field, want)  # episodes of older stores do not say: not checked
            if field == "world":  # the settings added since at their defaults: what it was collected with
                have = read_as_now(WorldConfig, have, f"episode {ep}")
            if have != want:
                raise ConfigError(f"{store.root}: episode {ep} ({scenario}, seed {seed + k}) was collected in "
                                  f"another setting ({first_difference(have, want, field)}); a resume must "
                                  "ask for the same (or collect into another store)")
    new_ids: list[str] = []
    extra = {name: t for name, t in tags.items() if t}

    def write(job: DemoJob, result: tuple) -> None:
        frames, images, final = result
        with store.writer(source=SOURCE, iteration=0, scenario=job.scenario, seed=job.seed, **setting,
                          **extra) as writer:
            for i, frame in enumerate(frames):
                writer.add(frame, {c: images[c][i] for c in CAMERAS}, final["targets"][i])
                if on_frame:
                    on_frame()
            new_ids.append(writer.commit(region=final["region"], outcome=final["outcome"], metrics=final["metrics"]))

    run_jobs(run_demo_job, jobs, backend, in_order=write)  # stored in episode order as they finish
    return new_ids
