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

Then the last policy is fine-tuned on everything its method has gathered so far (the
demonstrations and its own iterations) and written as ``policy-00i.pt``; ``policy-000.pt`` is the
behaviour-cloning start.
An iteration drives ``episodes_per_iteration`` episodes, or ``seconds_per_iteration`` of
driving. The baselines (:mod:`crowdpilot.learning.methods`) change only who drives and what is
labelled; behaviour cloning adds demonstrations up to ``label_budget`` frames per iteration (cut at
the budget, so its expert-labelled frames equal the budget exactly). Every step is keyed (episodes
by source, iteration and seed, checkpoints by name), so a killed run resumes where it stopped
without losing or duplicating data. ``iterations.json`` records, per iteration, what the paper's
Fig. 8 shows (frames added to D_h and to each D_g, interventions, expert-labelled frames) and the
wall time of collection and training. Training gives the method's own samples at least
``interactive_share`` of the loss weight, and its action targets at least ``action_share`` of each
head's action loss (:mod:`crowdpilot.learning.weighting`).

The parts: the configuration (:mod:`~crowdpilot.learning.dagger_config`), an iteration's rollouts
(:mod:`~crowdpilot.learning.rollouts`), the aggregate and its counts
(:mod:`~crowdpilot.learning.aggregate`), the cached samples
(:func:`~crowdpilot.learning.dataset.cache_episodes`), the re-weighting
(:mod:`~crowdpilot.learning.weighting`); this module is the loop.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

from crowdpilot.data.files import standard_json
from crowdpilot.data.store import EpisodeStore
from crowdpilot.drive.parallel import Backend
from crowdpilot.errors import CheckpointError, TrainingError
from crowdpilot.expert.contract import InterveningExpert
from crowdpilot.learning.aggregate import iteration_stats, training_episodes
from crowdpilot.learning.augment import AugmentConfig
from crowdpilot.learning.bc import train_bc
from crowdpilot.learning.dagger_config import DaggerConfig
from crowdpilot.learning.dataset import CachedSamples, cache_episodes
from crowdpilot.learning.rollouts import collect_iteration
from crowdpilot.learning.weighting import action_weighted, balanced, without_meta
from crowdpilot.policy.checkpoint import copy_checkpoint, load_checkpoint, policy_config, read_checkpoint
from crowdpilot.sim.world import WorldConfig


def run_dagger(store: EpisodeStore, init_checkpoint: str | Path, out: str | Path, cfg: DaggerConfig = DaggerConfig(),
               world: WorldConfig = WorldConfig(), augment: AugmentConfig = AugmentConfig(),
               log: Callable[[str], None] = print, cache: dict[str, CachedSamples] | None = None,
               backend: Backend = Backend(), expert: InterveningExpert | None = None,
               expert_name: str = "") -> list[dict]:
    """Iterations 1..n of ``cfg.method`` from the behaviour-cloning checkpoint; returns the per-iteration
    stats (also written to ``out/iterations.json``). ``cache`` shares cached samples between runs on
    one store (the stem is frozen, so an episode's samples do not depend on the iteration). With an
    intervening ``expert`` a person takes the scripted expert's place in every collection (see
    :func:`~crowdpilot.learning.rollouts.collect_iteration`); training is the same."""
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
        samples = cache_episodes(store, episodes, model, augment, cfg.seed, cache, agreements=cfg.meta_agreements)
        own = [store.meta(e).get("iteration", 0) >= 1 for e in episodes]  # demonstrations are iteration 0
        own_samples = [o for o, e in zip(own, episodes, strict=True) for _ in range(len(cache[e]))]
        if not cfg.teach_meta:
            samples = without_meta(samples, own_samples)
        samples = balanced(samples, own_samples, cfg.interactive_share)
        samples = action_weighted(samples, own_samples, cfg.action_share)
        if len(samples) == 0:
            raise TrainingError(f"{cfg.method} iteration {i}: no labelled frame to train on in the {len(episodes)} "
                                f"episodes of {store.root} (no demonstrations, and no takeover or named sub-task in "
                                "the iterations' episodes)")
        rows = train_bc(model, samples, ckpt, cfg.train, store.fingerprint(episodes))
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
