"""DAgger's aggregate in the store: which episodes a method trains on after an iteration, and what
each episode adds to it (D_h, each D_g, interventions, expert-labelled frames: the paper's Fig. 8)."""

from __future__ import annotations

import numpy as np

from crowdpilot.data.store import EpisodeStore
from crowdpilot.labels import Driver, Source, SubTask
from crowdpilot.learning.methods import meta_mask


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
