"""Hierarchical learn-from-intervention DAgger (Algorithm 2), iterated, and the baselines run the
same way.

Iteration i (1..n): the policy of iteration i-1 drives episodes in the training regions through the
drive loop; the scripted expert's gate takes over before a mistake. Each episode is stored with
its method's source ("lfi" for Algorithm 2) and iteration i:

- every frame where the meta-controller disagreed with ``mu*`` joins D_h (``subtask_learner`` and
  ``subtask_expert`` differ on it);
- at an intervention, the queue delta of the learner's last L steps is relabelled by
  :func:`~crowdpilot.learning.backtrack.backtrack` and, with the intervention frame (target a*),
  joins D_g of the frames' sub-task (their ``target_*`` columns);
- all other frames are kept in the store (who drove, what each side did) but teach nothing.

Then the last policy (or, with ``fine_tune_from="warm_start"``, the behaviour-cloning one; with
``"scratch"``, fresh trainable layers on the warm start's frozen stem) is trained on everything its
method has gathered so far (the demonstrations and its own iterations) and written as
``policy-00i.pt``; ``policy-000.pt`` is the behaviour-cloning start.
An iteration drives ``episodes_per_iteration`` episodes, or ``seconds_per_iteration`` of
driving. The baselines (:mod:`crowdpilot.learning.methods`) change only who drives and what is
labelled; behaviour cloning adds demonstrations up to ``label_budget`` frames per iteration (cut at
the budget, so its expert-labelled frames equal the budget exactly). Every step is keyed (episodes
by source, iteration and seed, checkpoints by name), so a killed run resumes where it stopped
without losing or duplicating data. ``iterations.json`` records, per iteration, what the paper's
Fig. 8 shows (frames added to D_h and to each D_g, interventions, expert-labelled frames) and the
wall time of collection and training. Training gives the method's own samples at least
``interactive_share`` of the loss weight (see :func:`_balanced`) or of the draws
(``share_by="draw"``, :func:`_draws`), and its action targets at least
``action_share`` of each head's action loss (:func:`_action_weighted`).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from crowdpilot.config import require
from crowdpilot.data.files import standard_json
from crowdpilot.data.store import CAMERAS, EpisodeStore, Frame
from crowdpilot.drive.loop import drive_episode
from crowdpilot.drive.parallel import Backend, run_jobs, worker_cache
from crowdpilot.drive.recorder import EpisodeRecorder
from crowdpilot.errors import CheckpointError, ConfigError, TrainingError
from crowdpilot.expert.contract import InterveningExpert
from crowdpilot.expert.scripted import ScriptedExpert
from crowdpilot.labels import Driver, Source, SubTask
from crowdpilot.learning.augment import AugmentConfig
from crowdpilot.learning.backtrack import WEIGHTS
from crowdpilot.learning.bc import TrainConfig, new_policy, train_bc
from crowdpilot.learning.dataset import CachedSamples, cache_samples
from crowdpilot.learning.methods import METHODS, MethodSettings, get_method, meta_mask
from crowdpilot.policy.checkpoint import copy_checkpoint, load_checkpoint, policy_config, read_checkpoint
from crowdpilot.policy.export import onnx_for
from crowdpilot.policy.model import HierarchicalPolicy
from crowdpilot.policy.runtime import INFERENCE, load_driver, prepacked_stem
from crowdpilot.sim.env import CampusEnv
from crowdpilot.sim.scenarios import Scenario
from crowdpilot.sim.scene import CameraRig
from crowdpilot.sim.world import WorldConfig

FINE_TUNE_FROM = ("previous", "warm_start", "scratch")
SHARE_BY = ("weight", "draw")


@dataclass(frozen=True)
class DaggerConfig:
    """Algorithm 2's parameters, the method run through them and the per-iteration budget."""

    method: str = "lfi"
    iterations: int = 5
    episodes_per_iteration: int = 10
    # > 0: each iteration drives this long (s, frames at the car's dt) instead of a number of
    # episodes: episodes in seed order until the stored frames reach it, the last cut there, so a
    # policy that drives longer before a takeover is not given more frames to make mistakes on;
    # episodes_per_iteration is then unused (episodes are drawn until the budget is met)
    seconds_per_iteration: float = 0.0
    # every iteration drives iteration 1's episodes (seeds: the same roads, people and scenarios), as
    # the robot re-drove its training roads; then data added per iteration compares policies on the
    # same situations (with fresh seeds it mostly measured the situations drawn, see docs/experiments.md)
    same_situations: bool = False
    # what each iteration fine-tunes: "previous" (the last policy), "warm_start" (the behaviour-
    # cloning policy, on everything gathered so far, as DAgger trains each policy on the aggregate)
    # or "scratch" (the trainable layers drawn afresh from train.seed, the frozen stem kept: each
    # policy trained the way behaviour cloning was, on the aggregate, when train is bc's)
    fine_tune_from: str = "previous"
    backtrack_length: int = 10  # L, steps (1 s at 10 Hz)
    weight: str = "linear"
    takeover: str = "restart"
    correction_s: float = 1.0  # seconds the expert keeps control under takeover "return"
    dagger_beta0: float = 0.5
    dagger_beta_decay: float = 0.5
    sirius_steps: int = 15
    sirius_weight: float = 0.2
    label_budget: tuple[int, ...] = ()  # bc: expert-labelled frames to add in iteration 1, 2, ...
    inference: str = "onnx"  # the learner's runtime while collecting (crowdpilot.policy.runtime)
    interactive_share: float = 0.0  # least share of the training weight for the method's own data (0: plain merge)
    # how the own data get that share: "weight" (their loss weights raised, every sample drawn
    # equally) or "draw" (drawn that often, with replacement, their weights unchanged; see _draws)
    share_by: str = "weight"
    # weight with which the frames where the learner's meta-controller named mu* (the expert let it
    # drive on) teach it too, beside the disagreements (D_h); 0: D_h alone, Algorithm 2's rule. Taught
    # only its mistakes, at half the loss, the meta-controller got worse on the situations it was
    # corrected on (docs/experiments.md); the frames it got right keep it where it was right
    meta_agreements: float = 0.0
    # least share of each sub-task head's action loss carried by the method's own action targets (the
    # D_g its iterations relabelled; the meta-controller's loss unchanged); 0: plain merge
    action_share: float = 0.0
    # False: the D_h ablation, the iterations' frames teach the meta-controller nothing (it keeps what
    # the demonstrations taught; iterations.json's added_d_h still counts the disagreements D_h would hold)
    teach_meta: bool = True
    scenarios: tuple[str, ...] = tuple(s.value for s in Scenario)
    regions: tuple[str, ...] = ("train",)
    seed: int = 0
    train: TrainConfig = field(default_factory=lambda: TrainConfig(epochs=2))

    def __post_init__(self) -> None:
        require(self.method in METHODS, "dagger.method", self.method, f"one of {', '.join(METHODS)}")
        require(self.iterations >= 1, "dagger.iterations", self.iterations, "at least 1")
        require(self.episodes_per_iteration >= 1, "dagger.episodes_per_iteration", self.episodes_per_iteration,
                "at least 1")
        require(self.seconds_per_iteration >= 0, "dagger.seconds_per_iteration", self.seconds_per_iteration,
                "at least 0 (0: episodes_per_iteration episodes)")
        require(self.fine_tune_from in FINE_TUNE_FROM, "dagger.fine_tune_from", self.fine_tune_from,
                f"one of {', '.join(FINE_TUNE_FROM)}")
        require(self.backtrack_length >= 1, "dagger.backtrack_length", self.backtrack_length, "at least 1")
        require(len(self.scenarios) >= 1, "dagger.scenarios", self.scenarios, "name at least one scenario")
        require(self.weight in WEIGHTS, "dagger.weight", self.weight, f"one of {', '.join(WEIGHTS)}")
        require(0.0 <= self.interactive_share < 1.0, "dagger.interactive_share", self.interactive_share,
                "within 0..1 (1 excluded)")
        require(0.0 <= self.meta_agreements <= 1.0, "dagger.meta_agreements", self.meta_agreements, "within 0..1")
        require(self.share_by in SHARE_BY, "dagger.share_by", self.share_by, f"one of {', '.join(SHARE_BY)}")
        require(0.0 <= self.action_share < 1.0, "dagger.action_share", self.action_share, "within 0..1 (1 excluded)")
        require(self.inference in INFERENCE, "dagger.inference", self.inference, f"one of {', '.join(INFERENCE)}")
        require(self.sirius_steps >= 1, "dagger.sirius_steps", self.sirius_steps, "at least 1")
        require(0.0 <= self.sirius_weight <= 1.0, "dagger.sirius_weight", self.sirius_weight, "within 0..1")
        require(0.0 <= self.dagger_beta0 <= 1.0, "dagger.dagger_beta0", self.dagger_beta0, "within 0..1")
        require(0.0 <= self.dagger_beta_decay <= 1.0, "dagger.dagger_beta_decay", self.dagger_beta_decay,
                "within 0..1")
        require(self.method != "bc" or len(self.label_budget) >= self.iterations, "dagger.label_budget",
                self.label_budget, f"one frame budget per iteration ({self.iterations}) for method bc")

    @property
    def source(self) -> str:
        return get_method(self.method).source.value

    def settings(self) -> MethodSettings:
        return MethodSettings(backtrack_length=self.backtrack_length, weight=WEIGHTS[self.weight],
                              takeover=self.takeover, correction_s=self.correction_s,
                              dagger_beta0=self.dagger_beta0, dagger_beta_decay=self.dagger_beta_decay,
                              sirius_steps=self.sirius_steps, sirius_weight=self.sirius_weight)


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
    settings = job.cfg.settings()
    if expert is None:
        expert = ScriptedExpert(car=job.world.car, scenario=job.world.scenario)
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

    Episode k has seed ``cfg.seed + 1_000_000 * iteration + k`` (iteration 1's for every iteration
    with ``same_situations``) and scenario ``scenarios[k % n]``.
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
    budget = frame_budget(cfg, iteration, world)
    export = method.learner_drives and cfg.inference == "onnx"  # once, before the first job, not in every worker
    new_ids: list[str] = []
    labelled = 0
    jobs: list[CollectJob] = []  # drawn so far, by run_jobs index

    def episodes():
        """This iteration's episodes not yet stored, in seed order (as many as the budget takes)."""
        nonlocal labelled, export
        k = 0
        while budget is not None or k < cfg.episodes_per_iteration:
            seed = cfg.seed + 1_000_000 * (1 if cfg.same_situations else iteration) + k
            scenario = scenarios[k % len(scenarios)].value
            k += 1
            if (source, iteration, seed) in stored:  # a resumed iteration: stored in order, so a prefix
                labelled += stored[(source, iteration, seed)]["n_frames"]
                continue
            if budget is not None and labelled >= budget:
                return
            if export:  # only when an episode is driven: the car's stored episodes need no export
                onnx_for(checkpoint)
                export = False
            jobs.append(CollectJob(str(checkpoint), cfg, iteration, seed, scenario, world, store.info["width"],
                                   store.info["height"]))
            yield jobs[-1]

    pending: dict[int, tuple] = {}
    written = 0

    def write_in_order(index: int, result: tuple) -> None:
        nonlocal written, labelled
        pending[index] = result
        while written in pending:
            frames, images, final = pending.pop(written)
            job = jobs[written]
            written += 1
            n = len(frames) if budget is None else min(len(frames), budget - labelled)
            if n <= 0:
                continue
            labelled += n
            cut = n < len(frames)
            who = {"expert": expert_name or type(expert).__name__} if expert is not None else {}
            with store.writer(source=source, iteration=iteration, scenario=job.scenario, seed=job.seed, **who) as w:
                for i in range(n):
                    w.add(frames[i], {c: images[c][i] for c in CAMERAS}, final["targets"][i])
                new_ids.append(w.commit(region=final["region"], outcome=final["outcome"],
                                        interventions=sum(f.intervention for f in frames[:n]),
                                        ended_by_takeover=final["ended_by_takeover"] and not cut,
                                        method=method.name, truncated_at_budget=cut))
            if on_episode:
                on_episode()

    # with a budget, episodes are driven until the ones written in order meet it (the last cut there)
    if expert is not None:  # a person drives one episode at a time, in this process
        fn, backend = functools.partial(run_collect_job, expert=expert), Backend(kind="serial")
    else:
        fn = run_collect_job
    run_jobs(fn, episodes(), backend, on_result=write_in_order,
             until=None if budget is None else (lambda: labelled >= budget))
    return new_ids


def frame_budget(cfg: DaggerConfig, iteration: int, world: WorldConfig) -> int | None:
    """Frames iteration ``iteration`` stores: bc's ``label_budget``, ``seconds_per_iteration`` of
    driving at the car's time step, or ``None`` (``episodes_per_iteration`` whole episodes)."""
    if cfg.method == "bc":
        return cfg.label_budget[iteration - 1]
    if cfg.seconds_per_iteration > 0:
        return max(1, round(cfg.seconds_per_iteration / world.car.dt_s))
    return None


def method_episodes(store: EpisodeStore, source: str, iteration: int | None = None) -> list[str]:
    """Episodes of ``source`` from its iterations (all >= 1, or exactly ``iteration``)."""
    out = []
    for ep in store.episode_ids():
        m = store.meta(ep)
        it = m.get("iteration", 0)
        if m.get("source") == source and it >= 1 and (iteration is None or it == iteration):
            out.append(ep)
    return out


def is_demonstration(meta: dict) -> bool:
    """Whether an episode (its meta.json) is a demonstration: the expert's before any iteration, or
    a Donkeycar tub imported into the store (a person drove it)."""
    return meta.get("source") in (Source.EXPERT, Source.DONKEYCAR) and meta.get("iteration", 0) == 0


def training_episodes(store: EpisodeStore, source: str, iteration: int) -> list[str]:
    """What a method trains on after ``iteration``: the demonstrations and its own iterations so far."""
    return [ep for ep in store.episode_ids()
            if is_demonstration(store.meta(ep))
            or (store.meta(ep).get("source") == source and 1 <= store.meta(ep).get("iteration", 0) <= iteration)]


def episode_counts(store: EpisodeStore, episode_id: str) -> dict:
    """What one episode gives: D_h frames, D_g frames per sub-task, interventions, expert-labelled frames.

    Expert-labelled frames are those that carry a label from the expert: the ``mu*`` labels its
    method teaches, and every frame the expert drove (its own action); for demonstrations and DAgger
    that is every frame.
    """
    source = store.meta(episode_id).get("source", Source.EXPERT)
    t = store.frames(episode_id)
    col = {k: t.column(k).to_numpy(zero_copy_only=False) for k in
           ("subtask_expert", "subtask_learner", "driver", "target_steer_deg", "intervention")}
    meta = meta_mask(source, col["subtask_expert"], col["subtask_learner"], col["driver"])
    has_target = np.ones(t.num_rows, bool) if source == Source.EXPERT else ~np.isnan(col["target_steer_deg"])
    labelled = meta | (col["driver"] == int(Driver.EXPERT))
    decided = col["subtask_learner"] >= 0  # frames the learner's meta-controller chose a sub-task on
    right = col["subtask_learner"] == col["subtask_expert"]
    per = {g.slug: decided & (col["subtask_expert"] == int(g)) for g in SubTask}
    return {"frames": t.num_rows, "d_h": int(meta.sum()),
            "d_g": {g.slug: int((has_target & (col["subtask_expert"] == int(g))).sum()) for g in SubTask},
            "interventions": int(col["intervention"].sum()), "expert_labelled_frames": int(labelled.sum()),
            "learner_frames": {g: int(m.sum()) for g, m in per.items()},
            "meta_agreed": {g: int((m & right).sum()) for g, m in per.items()}}


def _sum_counts(store: EpisodeStore, episodes: list[str]) -> dict:
    per_subtask = ("d_g", "learner_frames", "meta_agreed")
    total = {"episodes": len(episodes), "frames": 0, "d_h": 0, "interventions": 0, "expert_labelled_frames": 0,
             **{k: {g.slug: 0 for g in SubTask} for k in per_subtask}}
    for ep in episodes:
        c = episode_counts(store, ep)
        for k in ("frames", "d_h", "interventions", "expert_labelled_frames"):
            total[k] += c[k]
        for k in per_subtask:
            for g, n in c[k].items():
                total[k][g] += n
    return total


def iteration_stats(store: EpisodeStore, iteration: int, source: str = Source.LFI) -> dict:
    """What Fig. 8 shows for one iteration of ``source``, from the stored episodes, and what explains
    D_h: per sub-task ``mu*``, the frames the learner's meta-controller decided and those it named
    ``mu*`` on (``learner_frames``, ``meta_agreed``)."""
    c = _sum_counts(store, method_episodes(store, source, iteration))
    return {"iteration": iteration, "episodes": c["episodes"], "frames_driven": c["frames"], "added_d_h": c["d_h"],
            "added_d_g": c["d_g"], "interventions": c["interventions"],
            "expert_labelled_frames": c["expert_labelled_frames"], "learner_frames": c["learner_frames"],
            "meta_agreed": c["meta_agreed"]}


def demonstration_stats(store: EpisodeStore) -> dict:
    """Iteration 0 in the same terms: the demonstrations behaviour cloning started from."""
    demos = [ep for ep in store.episode_ids() if is_demonstration(store.meta(ep))]
    c = _sum_counts(store, demos)
    return {"iteration": 0, "episodes": c["episodes"], "frames_driven": c["frames"], "added_d_h": c["d_h"],
            "added_d_g": c["d_g"], "interventions": 0, "expert_labelled_frames": c["expert_labelled_frames"]}


def cache_episodes(store: EpisodeStore, episodes: list[str], model: HierarchicalPolicy, augment: AugmentConfig,
                   seed: int, cache: dict[str, CachedSamples], on_episode: Callable[[], None] | None = None,
                   agreements: float = 0.0) -> CachedSamples:
    """The samples of ``episodes``, cached per episode in ``cache`` (episode k's flip noise is drawn
    from ``seed + k``, so every caller caches the same samples; one ``cache`` serves one value of
    ``agreements``, see :func:`~crowdpilot.learning.dataset.cache_samples`). Their stem features
    are lazy (:class:`~crowdpilot.learning.dataset.LazyFeatures`): computed when training first
    draws them, kept in ``cache`` for the next iterations. The episodes not cached yet are verified
    against their recorded hashes first (StoreError names a corrupt one)."""
    store.verify_episodes([ep for ep in episodes if ep not in cache])  # one save of the hash cache, not one each
    stem = prepacked_stem(model) if any(ep not in cache for ep in episodes) else None  # once, not per episode
    for ep in episodes:
        if ep not in cache:
            cache[ep] = cache_samples(store, [ep], model, augment, seed=seed + int(ep[3:]), stem=stem,
                                      agreements=agreements, lazy=True)
        if on_episode:
            on_episode()
    return CachedSamples.concat([cache[e] for e in episodes])


def _share_factor(w_own: float, w_rest: float, share: float) -> float:
    """What to multiply the own weight ``w_own`` by so it is ``share`` of ``w_own + w_rest``; 1.0
    when it already is at least that (weights are raised, never lowered) or there is none."""
    if share <= 0 or w_own <= 0 or w_own / (w_own + w_rest) >= share:
        return 1.0
    return share / (1 - share) * w_rest / w_own


def _balanced(samples: CachedSamples, own: list[bool], share: float) -> CachedSamples:
    """Raise the weight of the method's own samples to at least ``share`` of the total (never lower it).

    A few hundred relabelled frames beside tens of thousands of demonstrations barely move training
    (the imbalance Intervention Weighted Regression, Mandlekar et al. 2020, corrects); the same rule
    applies to every method, so comparisons stay fair.
    """
    mask = torch.tensor(own, dtype=torch.bool)
    factor = _share_factor(float(samples.weight[mask].sum()), float(samples.weight[~mask].sum()), share)
    if factor == 1.0:
        return samples
    weight = samples.weight.clone()
    weight[mask] *= factor
    return dataclasses.replace(samples, weight=weight)


def _draws(own: list[bool], share: float) -> torch.Tensor | None:
    """Per-sample draw rates (N,) that give the method's own samples at least ``share`` of an
    epoch's draws (never fewer than their number would), or None when they already have it.

    The same expected loss as :func:`_balanced`'s, with far less variance at the demo's size: an
    iteration's ~2,200 samples beside ~99,000 demonstration samples, raised to half the weight,
    make each own sample weigh ~45 demonstration samples, and a fine-tuning of 10,240 draws sees
    one in ten of them once; drawn at half the rate instead, each is seen about twice at its own
    weight (the stratified sampling of Intervention Weighted Regression's balance).
    """
    mask = torch.tensor(own, dtype=torch.bool)
    n_own = int(mask.sum())
    if share <= 0 or n_own == 0 or n_own == len(own) or n_own / len(own) >= share:
        return None
    rate = torch.full((len(own),), (1 - share) / (len(own) - n_own), dtype=torch.float64)
    rate[mask] = share / n_own
    return rate


def _without_meta(samples: CachedSamples, own: list[bool]) -> CachedSamples:
    """The method's own samples with no meta-controller term (``teach_meta`` off: D_h left empty);
    those that carried nothing else get no weight, so they leave the loss's normaliser too."""
    mask = torch.tensor(own, dtype=torch.bool)
    meta_weight, weight = samples.meta_weight.clone(), samples.weight.clone()
    meta_weight[mask] = 0.0
    weight[mask & torch.isnan(samples.steer_deg)] = 0.0
    return dataclasses.replace(samples, meta_weight=meta_weight, weight=weight)


def _action_weighted(samples: CachedSamples, own: list[bool], share: float) -> CachedSamples:
    """Raise the action loss of the method's own action targets (its D_g) to at least ``share`` of
    each sub-task head's action loss (never lower it); the meta-controller's loss stays as it was.

    A head's loss is the weighted sum over the samples of its sub-task that carry a target, so for
    each sub-task g the own targets' weight is scaled by :func:`_share_factor` (``share / (1 - share)
    * W_rest / W_own``);
    their ``meta_weight`` is divided by the same factor, which leaves their meta-controller term
    (``weight * meta_weight * CE``) unchanged (the training log's meta accuracy, which counts
    samples by ``meta_weight``, then counts these at 1 / factor). This is Intervention Weighted
    Regression's balance (Mandlekar et al. 2020) applied per head: at the demo's size an iteration
    relabels ~40 frames of confronting beside the demonstrations' ~900, and merged plainly they
    barely move the head.
    """
    mask = torch.tensor(own, dtype=torch.bool) & ~torch.isnan(samples.steer_deg)
    if share <= 0 or not mask.any():
        return samples
    weight, meta_weight = samples.weight.clone(), samples.meta_weight.clone()
    for g in torch.unique(samples.subtask[mask]):
        head = (samples.subtask == g) & ~torch.isnan(samples.steer_deg)
        mine, rest = head & mask, head & ~mask
        factor = _share_factor(float(weight[mine].sum()), float(weight[rest].sum()), share)
        weight[mine] *= factor
        meta_weight[mine] /= factor
    return dataclasses.replace(samples, weight=weight, meta_weight=meta_weight)


def fresh_layers(checkpoint: str | Path, seed: int) -> HierarchicalPolicy:
    """The policy of ``checkpoint`` with everything above its frozen stem drawn afresh from ``seed``
    (the stem kept, so the cached features still hold)."""
    warm, _ = load_checkpoint(checkpoint)
    fresh = new_policy(warm.cfg, seed)
    fresh.stem.load_state_dict(warm.stem.state_dict())
    return fresh


def run_dagger(store: EpisodeStore, init_checkpoint: str | Path, out: str | Path, cfg: DaggerConfig = DaggerConfig(),
               world: WorldConfig = WorldConfig(), augment: AugmentConfig = AugmentConfig(),
               log: Callable[[str], None] = print, cache: dict[str, CachedSamples] | None = None,
               backend: Backend = Backend(), expert: InterveningExpert | None = None,
               expert_name: str = "") -> list[dict]:
    """Iterations 1..n of ``cfg.method`` from the behaviour-cloning checkpoint; returns the per-iteration
    stats (also written to ``out/iterations.json``). ``cache`` shares cached samples between runs on
    one store (the stem is frozen, so an episode's samples do not depend on the iteration). With an
    intervening ``expert`` a person takes the scripted expert's place in every collection (see
    :func:`collect_iteration`); training is the same."""
    out = Path(out)
    first = out / "policy-000.pt"
    if not first.exists():
        cfg_init = policy_config(read_checkpoint(init_checkpoint), init_checkpoint)  # a clear error if not one
        size, held = (cfg_init.image_width, cfg_init.image_height), (store.info["width"], store.info["height"])
        if size != held:
            raise CheckpointError(f"{init_checkpoint}: a policy of {size[0]}x{size[1]} images, and the store "
                                  f"{store.root} holds {held[0]}x{held[1]}; train the warm start on this store")
        out.mkdir(parents=True, exist_ok=True)  # only once the warm start is known good: a refusal leaves nothing
        copy_checkpoint(init_checkpoint, first)
    model, _ = load_checkpoint(first)
    cache = {} if cache is None else cache
    log_path = out / "iterations.json"
    timings = {}
    if log_path.exists():
        timings = {s["iteration"]: s for s in json.loads(log_path.read_text()).get("iterations", [])}
    stats = []
    for i in range(1, cfg.iterations + 1):
        ckpt = out / f"policy-{i:03d}.pt"
        if ckpt.exists() and read_checkpoint(ckpt)["training"].get("complete"):
            model, _ = load_checkpoint(ckpt)
            earlier = timings.get(i, {})
            stats.append(iteration_stats(store, i, cfg.source)
                         | {k: earlier[k] for k in ("collect_s", "train_s") if k in earlier})
            continue
        t0 = time.perf_counter()
        new = collect_iteration(store, out / f"policy-{i - 1:03d}.pt", i, cfg, world, backend, expert=expert,
                                expert_name=expert_name)
        t1 = time.perf_counter()
        log(f"{cfg.method} iteration {i}: {len(new)} new episodes ({t1 - t0:.0f} s)")
        episodes = training_episodes(store, cfg.source, i)
        if cfg.fine_tune_from == "warm_start":
            model, _ = load_checkpoint(first)
        elif cfg.fine_tune_from == "scratch":
            model = fresh_layers(first, cfg.train.seed)
        samples = cache_episodes(store, episodes, model, augment, cfg.seed, cache, agreements=cfg.meta_agreements)
        own = [store.meta(e).get("iteration", 0) >= 1 for e in episodes]  # demonstrations are iteration 0
        own_samples = [o for o, e in zip(own, episodes, strict=True) for _ in range(len(cache[e]))]
        if not cfg.teach_meta:
            samples = _without_meta(samples, own_samples)
        by_weight = cfg.share_by == "weight"
        draw = None if by_weight else _draws(own_samples, cfg.interactive_share)
        if by_weight:
            samples = _balanced(samples, own_samples, cfg.interactive_share)
        samples = _action_weighted(samples, own_samples, cfg.action_share)
        if len(samples) == 0:
            raise TrainingError(f"{cfg.method} iteration {i}: no labelled frame to train on in the {len(episodes)} "
                           f"episodes of {store.root} (no demonstrations, and no takeover or named sub-task in "
                           "the iterations' episodes)")
        rows = train_bc(model, samples, ckpt, cfg.train, store.fingerprint(episodes), draw=draw)
        t2 = time.perf_counter()
        last = rows[-1]
        log(f"{cfg.method} iteration {i}: trained on {len(samples)} samples ({t2 - t1:.0f} s): meta accuracy "
            f"{last['meta_acc']:.2f}, steering {last['steer_acc']:.2f}, speed {last['speed_acc']:.2f}")
        # the concatenation copies the labels (the lazy features are shared with the cache): dropped
        # before the next iteration builds its own
        del samples
        stats.append(iteration_stats(store, i, cfg.source) | {"collect_s": round(t1 - t0, 2),
                                                              "train_s": round(t2 - t1, 2)})
        log_path.write_text(standard_json({"config": asdict(cfg), "iterations": stats}, indent=1))
    log_path.write_text(standard_json({"config": asdict(cfg), "iterations": stats}, indent=1))
    return stats
