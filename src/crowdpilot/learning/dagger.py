"""Hierarchical learn-from-intervention DAgger (Algorithm 2), iterated.

Iteration i (1..n): the policy of iteration i-1 drives episodes in the training regions through the
drive loop; the scripted expert's gate takes over before a mistake. Each episode is stored with
source "lfi" and iteration i:

- every frame where the meta-controller disagreed with ``mu*`` joins D_h (``subtask_learner`` and
  ``subtask_expert`` differ on it);
- at an intervention, the queue delta of the learner's last L steps is relabelled by
  :func:`~crowdpilot.learning.backtrack.backtrack` and, with the intervention frame (target a*),
  joins D_g of the frames' sub-task (their ``target_*`` columns);
- all other frames are kept in the store (who drove, what each side did) but teach nothing.

Then the policy is fine-tuned on everything stored so far (the demonstrations and all iterations)
and written as ``policy-00i.pt``; ``policy-000.pt`` is the behaviour-cloning start. Every step is
keyed (episodes by iteration and seed, checkpoints by name), so a killed run resumes where it
stopped without losing or duplicating data. ``iterations.json`` records, per iteration, what the
paper's Fig. 8 shows: frames added to D_h and to each D_g, interventions, expert-labelled frames.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from crowdpilot.config import require
from crowdpilot.data.store import CAMERAS, EpisodeStore, Frame
from crowdpilot.drive.loop import DriveConfig, Tick, drive_episode
from crowdpilot.expert.scripted import ScriptedExpert
from crowdpilot.labels import Driver, Source, SubTask
from crowdpilot.learning.augment import AugmentConfig
from crowdpilot.learning.backtrack import WEIGHTS, LearnerQueue, Queued, backtrack
from crowdpilot.learning.bc import TrainConfig, train_bc
from crowdpilot.learning.dataset import CachedSamples, cache_samples
from crowdpilot.policy.checkpoint import load_checkpoint, read_checkpoint
from crowdpilot.policy.model import HierarchicalPolicy, act
from crowdpilot.sim.env import CampusEnv
from crowdpilot.sim.scenarios import Scenario
from crowdpilot.sim.scene import CameraRig
from crowdpilot.sim.world import WorldConfig

SOURCE = Source.LFI.value


@dataclass(frozen=True)
class DaggerConfig:
    """Algorithm 2's parameters and the per-iteration budget."""

    iterations: int = 5
    episodes_per_iteration: int = 10
    backtrack_length: int = 10  # L, steps (1 s at 10 Hz)
    weight: str = "linear"
    takeover: str = "restart"
    scenarios: tuple[str, ...] = tuple(s.value for s in Scenario)
    regions: tuple[str, ...] = ("train",)
    seed: int = 0
    train: TrainConfig = field(default_factory=lambda: TrainConfig(epochs=2))

    def __post_init__(self) -> None:
        require(self.iterations >= 1, "dagger.iterations", self.iterations, "at least 1")
        require(self.episodes_per_iteration >= 1, "dagger.episodes_per_iteration", self.episodes_per_iteration,
                "at least 1")
        require(self.backtrack_length >= 1, "dagger.backtrack_length", self.backtrack_length, "at least 1")
        require(self.weight in WEIGHTS, "dagger.weight", self.weight, f"one of {', '.join(WEIGHTS)}")


class _Recorder:
    """Collects one episode's ticks and relabels delta at each intervention."""

    def __init__(self, length: int, weight):
        self.queue = LearnerQueue(length)
        self.length, self.weight = length, weight
        self.frames: list[Frame] = []
        self.images: list[dict] = []

    def __call__(self, tick: Tick) -> None:
        t = tick.info["state"].t_s
        learner = tick.learner
        frame = Frame(timestamp_s=t, speed_mps=float(tick.obs["speed"][0]),
                      expert_steer_deg=tick.expert_action[0], expert_speed_mps=tick.expert_action[1],
                      learner_steer_deg=learner.steer_deg, learner_speed_mps=learner.speed_mps,
                      executed_steer_deg=tick.executed[0], executed_speed_mps=tick.executed[1],
                      driver=int(tick.driver), subtask_expert=int(tick.subtask_expert),
                      subtask_learner=int(learner.subtask), intervention=tick.intervention,
                      t_left_s=t, t_center_s=t, t_right_s=t)
        self.frames.append(frame)
        self.images.append({c: tick.obs[c] for c in CAMERAS})
        if tick.intervention:
            for index, steer, speed in backtrack(self.queue.items(), (learner.steer_deg, learner.speed_mps),
                                                 tick.expert_action, self.weight, self.length):
                self.frames[index].target_steer_deg, self.frames[index].target_speed_mps = steer, speed
            frame.target_steer_deg, frame.target_speed_mps = tick.expert_action
            self.queue.clear()
        elif tick.driver is Driver.LEARNER:
            self.queue.push(Queued(tick.index, learner.steer_deg, learner.speed_mps))


def _policy_learner(model: HierarchicalPolicy):
    return lambda frame, subtask: act(model, frame, subtask=subtask)


def collect_iteration(store: EpisodeStore, model: HierarchicalPolicy, iteration: int, cfg: DaggerConfig,
                      world: WorldConfig = WorldConfig(), on_episode: Callable[[], None] | None = None) -> list[str]:
    """Drive ``cfg.episodes_per_iteration`` learner episodes with expert takeovers; returns new ids."""
    from crowdpilot.sim.env import resolve_regions

    done = {(m.get("source"), m.get("iteration"), m.get("seed")) for m in map(store.meta, store.episode_ids())}
    rig = CameraRig(width=store.info["width"], height=store.info["height"])
    scenarios = [Scenario.parse(s) for s in cfg.scenarios]
    env = CampusEnv(scenario=scenarios[0].value, region=list(resolve_regions(list(cfg.regions))), camera=rig,
                    world=world)
    expert = ScriptedExpert(car=world.car, scenario=world.scenario)
    drive = DriveConfig(takeover=cfg.takeover)
    new_ids = []
    try:
        for k in range(cfg.episodes_per_iteration):
            seed = cfg.seed + 1_000_000 * iteration + k
            if (SOURCE, iteration, seed) in done:
                continue
            scenario = scenarios[k % len(scenarios)]
            rec = _Recorder(cfg.backtrack_length, WEIGHTS[cfg.weight])
            final = drive_episode(env, seed, expert, _policy_learner(model), drive, rec,
                                  options={"scenario": scenario.value})
            with store.writer(source=SOURCE, iteration=iteration, scenario=scenario.value, seed=seed) as w:
                for frame, images in zip(rec.frames, rec.images, strict=True):
                    w.add(frame, images)
                new_ids.append(w.commit(region=final["region"], outcome=final["outcome"],
                                        interventions=final["interventions"],
                                        ended_by_takeover=final["ended_by_takeover"]))
            if on_episode:
                on_episode()
    finally:
        env.close()
    return new_ids


def iteration_stats(store: EpisodeStore, iteration: int) -> dict:
    """What Fig. 8 shows for one iteration, from the stored episodes."""
    d_h, d_g, interventions, labelled, frames = 0, {t.slug: 0 for t in SubTask}, 0, 0, 0
    episodes = [e for e in store.episode_ids()
                if store.meta(e).get("source") == SOURCE and store.meta(e).get("iteration") == iteration]
    for ep in episodes:
        t = store.frames(ep)
        task = t.column("subtask_expert").to_numpy()
        disagree = task != t.column("subtask_learner").to_numpy()
        relabelled = ~np.isnan(t.column("target_steer_deg").to_numpy(zero_copy_only=False))
        inter = t.column("intervention").to_numpy(zero_copy_only=False)
        frames += t.num_rows
        d_h += int(disagree.sum())
        for g in SubTask:
            d_g[g.slug] += int((relabelled & (task == int(g))).sum())
        interventions += int(inter.sum())
        labelled += int((disagree | inter).sum())  # mu* labels and the expert's corrective actions
    return {"iteration": iteration, "episodes": len(episodes), "frames_driven": frames, "added_d_h": d_h,
            "added_d_g": d_g, "interventions": interventions, "expert_labelled_frames": labelled}


def run_dagger(store: EpisodeStore, init_checkpoint: str | Path, out: str | Path, cfg: DaggerConfig = DaggerConfig(),
               world: WorldConfig = WorldConfig(), augment: AugmentConfig = AugmentConfig(),
               log: Callable[[str], None] = print) -> list[dict]:
    """Iterations 1..n from the behaviour-cloning checkpoint; returns the per-iteration stats."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    first = out / "policy-000.pt"
    if not first.exists():
        read_checkpoint(init_checkpoint)  # a clear error if it is not a checkpoint
        shutil.copyfile(init_checkpoint, first)
    model, _ = load_checkpoint(first)
    cache: dict[str, CachedSamples] = {}
    stats = []
    for i in range(1, cfg.iterations + 1):
        ckpt = out / f"policy-{i:03d}.pt"
        if ckpt.exists() and read_checkpoint(ckpt)["training"].get("complete"):
            model, _ = load_checkpoint(ckpt)
            stats.append(iteration_stats(store, i))
            continue
        new = collect_iteration(store, model, i, cfg, world)
        log(f"iteration {i}: {len(new)} new episodes")
        episodes = [e for e in store.episode_ids()
                    if store.meta(e).get("source") != SOURCE or store.meta(e).get("iteration", 0) <= i]
        for ep in episodes:
            if ep not in cache:
                cache[ep] = cache_samples(store, [ep], model, augment, seed=cfg.seed + int(ep[3:]))
        samples = CachedSamples.concat([cache[e] for e in episodes])
        rows = train_bc(model, samples, ckpt, cfg.train, store.fingerprint(episodes))
        log(f"iteration {i}: trained on {len(samples)} samples, last epoch {rows[-1]}")
        stats.append(iteration_stats(store, i))
        (out / "iterations.json").write_text(json.dumps({"config": asdict(cfg), "iterations": stats}, indent=1))
    return stats
