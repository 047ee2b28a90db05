"""An iteration's rollouts: the learner drives, the expert watches (or a person intervenes), each
episode recorded, labelled by its method and stored in seed order.

Episode k of iteration i has seed ``cfg.seed + 1_000_000 * i + k`` and scenario ``scenarios[k % n]``;
episodes are keyed by (source, iteration, seed), so a resumed iteration drives only those it lacks.
The episodes run as jobs on a :class:`~crowdpilot.drive.parallel.Backend` and are written in job
order (``run_jobs``'s ordered mode), so the store is the same whichever backend drove them.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from crowdpilot import seeds
from crowdpilot.data.store import CAMERAS, EpisodeStore, Frame
from crowdpilot.drive.loop import drive_episode
from crowdpilot.drive.parallel import Backend, run_jobs, worker_cache
from crowdpilot.drive.recorder import EpisodeRecorder
from crowdpilot.errors import ConfigError
from crowdpilot.expert.contract import InterveningExpert
from crowdpilot.expert.scripted import ScriptedExpert
from crowdpilot.learning.dagger_config import DaggerConfig
from crowdpilot.learning.methods import get_method
from crowdpilot.policy.export import onnx_for
from crowdpilot.policy.runtime import load_driver
from crowdpilot.sim.env import CampusEnv
from crowdpilot.sim.scenarios import Scenario
from crowdpilot.sim.scene import CameraRig
from crowdpilot.sim.world import WorldConfig


@dataclass(frozen=True)
class CollectJob:
    """One episode of an iteration, as a job for a rollout worker."""

    checkpoint: str  # the policy that drives (the previous iteration's)
    cfg: DaggerConfig
    iteration: int
    seed: int
    scenario: str
    world: WorldConfig
    width: int
    height: int


def _collect_env(world: WorldConfig, width: int, height: int, regions: tuple[str, ...]) -> CampusEnv:
    from crowdpilot.sim.env import resolve_regions

    return CampusEnv(scenario="path_following", region=list(resolve_regions(list(regions))),
                     camera=CameraRig(width=width, height=height), world=world)


def run_collect_job(job: CollectJob, expert: InterveningExpert | None = None
                    ) -> tuple[list[Frame], dict[str, np.ndarray], dict]:
    """Drive one episode the way ``job.cfg.method`` does; returns (frames, images per camera, final
    info with the frames' privileged ``targets``). The scripted expert watches, or ``expert`` (an
    intervening one, a person: this process, one episode at a time), whose correction is its
    ``correction_ticks``-th step of holding control (:class:`~crowdpilot.learning.methods.Backtracking`)."""
    method = get_method(job.cfg.method)
    env = worker_cache(("collect-env", job.world, job.width, job.height, job.cfg.regions),
                       lambda: _collect_env(job.world, job.width, job.height, job.cfg.regions))
    learner = None
    if method.learner_drives:
        key = ("policy", job.checkpoint, Path(job.checkpoint).stat().st_mtime_ns, job.cfg.inference)
        learner = worker_cache(key, lambda: load_driver(job.checkpoint, job.cfg.inference))[0]
    settings = job.cfg.settings(job.world.car)
    if expert is None:
        expert = ScriptedExpert.of(job.world)
    else:
        settings = dataclasses.replace(settings, correction_ticks=expert.correction_ticks)
    rec = EpisodeRecorder(method.labeller(settings))
    final = drive_episode(env, job.seed, expert, learner, method.arbiter(settings, job.iteration), rec,
                          options={"scenario": job.scenario})
    images = {c: np.stack([im[c] for im in rec.images]) for c in CAMERAS}
    keep = ("region", "outcome", "ended_by_takeover")
    return rec.frames, images, {**{k: final[k] for k in keep}, "targets": rec.targets}


def collect_iteration(store: EpisodeStore, checkpoint: str | Path, iteration: int, cfg: DaggerConfig,
                      world: WorldConfig = WorldConfig(), backend: Backend = Backend(),
                      on_episode: Callable[[], None] | None = None,
                      expert: InterveningExpert | None = None, expert_name: str = "") -> list[str]:
    """Drive this iteration's episodes of ``cfg.method`` with the policy in ``checkpoint`` and store
    them in episode order (whatever order the workers finish in); returns the new episode ids.

    With an intervening ``expert`` (a person at ``expert_name``'s device, kept as ``expert`` in each
    episode's meta.json) the episodes run here one after another, whatever ``backend`` says, and the
    scripted expert takes no part; a method that needs the expert's action on every step is refused.

    Episode k has seed ``cfg.seed + 1_000_000 * iteration + k`` and scenario ``scenarios[k % n]``.
    With a frame budget (bc's ``label_budget``, or ``seconds_per_iteration`` of driving) episodes are
    driven until those written in order meet the budget and the last is cut at it (the workers'
    episodes beyond it are stopped); which episodes and frames are kept depends on the seeds alone,
    not on the workers. The collection holds the store (``EpisodeStore.collection``): another
    process's collection into it is refused, never recorded twice.
    """
    with store.collection(f"{cfg.method} iteration {iteration}"):
        return _collect_iteration(store, checkpoint, iteration, cfg, world, backend, on_episode, expert, expert_name)


def _collect_iteration(store: EpisodeStore, checkpoint: str | Path, iteration: int, cfg: DaggerConfig,
                       world: WorldConfig, backend: Backend, on_episode: Callable[[], None] | None,
                       expert: InterveningExpert | None, expert_name: str) -> list[str]:
    method = get_method(cfg.method)
    if expert is not None and method.privileged:
        raise ConfigError(f"dagger.method={cfg.method!r}: labels every step with the expert's action, which an "
                          "intervening expert (a person) does not give; use lfi, hg_dagger or sirius")
    source = method.source.value
    stored = {(m.get("source"), m.get("iteration"), m.get("seed")): m for m in map(store.meta, store.episode_ids())}
    scenarios = [Scenario.parse(s) for s in cfg.scenarios]
    first_seed = seeds.iteration_episode(cfg.seed, iteration, 0)
    # a resumed iteration's stored episodes (a prefix in seed order: written in order) count first
    budget = FrameBudget.of(frame_budget(cfg, iteration, world), sum(
        m["n_frames"] for (src, it, seed), m in stored.items()
        if (src, it) == (source, iteration) and seed >= first_seed))
    export = method.learner_drives and cfg.inference == "onnx"  # once, not in every worker

    def episodes():
        """This iteration's episodes not yet stored, in seed order (endless with a budget: drawn until it is met)."""
        nonlocal export
        count = itertools.count() if budget.left is not None else range(cfg.episodes_per_iteration)
        for k in count:
            if (source, iteration, first_seed + k) not in stored:
                if export:  # only when an episode is driven: a store of the car's episodes needs none
                    onnx_for(checkpoint)
                    export = False
                yield CollectJob(str(checkpoint), cfg, iteration, first_seed + k, scenarios[k % len(scenarios)].value,
                                 world, store.info["width"], store.info["height"])

    new_ids: list[str] = []
    who = {"expert": expert_name or type(expert).__name__} if expert is not None else {}

    def write(job: CollectJob, result: tuple) -> None:
        frames, images, final = result
        n = budget.take(len(frames))
        if n == 0:
            return  # nothing driven: no episode
        cut = n < len(frames)
        with store.writer(source=source, iteration=iteration, scenario=job.scenario, seed=job.seed, **who) as w:
            for i in range(n):
                w.add(frames[i], {c: images[c][i] for c in CAMERAS}, final["targets"][i])
            new_ids.append(w.commit(region=final["region"], outcome=final["outcome"],
                                    interventions=sum(f.intervention for f in frames[:n]),
                                    ended_by_takeover=final["ended_by_takeover"] and not cut,
                                    method=method.name, truncated_at_budget=cut))
        if on_episode:
            on_episode()

    if expert is not None:  # a person drives one episode at a time, in this process
        fn, backend = functools.partial(run_collect_job, expert=expert), Backend(kind="serial")
    else:
        fn = run_collect_job
    # written in seed order as they finish; with a budget, driven until the written ones meet it (the last cut there)
    run_jobs(fn, episodes(), backend, in_order=write, until=budget.met)
    return new_ids


@dataclass
class FrameBudget:
    """The frames an iteration may still store: ``None``, no budget (whole episodes)."""

    left: int | None

    @classmethod
    def of(cls, frames: int | None, stored: int) -> FrameBudget:
        """A budget of ``frames`` (or none) of which ``stored`` are already stored."""
        return cls(None if frames is None else frames - stored)

    def take(self, n: int) -> int:
        """How many of an episode's ``n`` frames to keep (all, or what is left), counted off."""
        if self.left is None:
            return n
        n = max(0, min(n, self.left))
        self.left -= n
        return n

    def met(self) -> bool:
        return self.left is not None and self.left <= 0


def frame_budget(cfg: DaggerConfig, iteration: int, world: WorldConfig) -> int | None:
    """Frames iteration ``iteration`` stores: bc's ``label_budget``, ``seconds_per_iteration`` of
    driving at the car's time step, or ``None`` (``episodes_per_iteration`` whole episodes)."""
    if cfg.method == "bc":
        return cfg.label_budget[iteration - 1]
    if cfg.seconds_per_iteration > 0:
        return max(1, round(cfg.seconds_per_iteration / world.car.dt_s))
    return None
