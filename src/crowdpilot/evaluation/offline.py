"""The meta-controller offline: which sub-task it names on recorded frames, against ``mu*``.

A policy's meta-controller is run over the centre images of an episode store, and its choice is
counted against each frame's ``mu*`` (``subtask_expert``), per group of frames: the episode's
source and iteration and who was driving. Rows are ``mu*``, columns the sub-task named, so a row's
diagonal share is that sub-task's recall on the group. Run on the demonstrations a policy was
trained on, it tells whether a sub-task was learnt at all; on the learner's frames of the next
iteration, whether it carries to the states the learner visits (``growth.json``'s ``meta_agreed``
is this diagonal for the frames the learner drove). Frames without a ``mu*`` label (-1) are left out.

:func:`meta_mistakes` runs several policies over the same frames (a run's learner frames), so
their meta-controllers are compared on one set of states: D_h as collected counts each policy's
disagreements on the states it drove into, which differ from iteration to iteration.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import torch

from crowdpilot.data.store import EpisodeStore
from crowdpilot.labels import Driver, Source, SubTask
from crowdpilot.learning.dataset import frame_inputs
from crowdpilot.policy.checkpoint import check_compatible
from crowdpilot.policy.model import N_TASKS, HierarchicalPolicy

Group = tuple[str, int, str]  # (source, iteration, driver name)


@torch.no_grad()
def meta_confusion(model: HierarchicalPolicy, store: EpisodeStore, episode_ids: Sequence[str] | None = None,
                   batch: int = 256, on_episode: Callable[[], None] | None = None) -> dict[Group, np.ndarray]:
    """Per (source, iteration, driver): a (4, 4) count matrix, rows ``mu*``, columns the sub-task
    the meta-controller names on the frame's centre image."""
    check_compatible(model.cfg, store.info["height"], store.info["width"], source="policy for this store")
    model.eval()
    out: dict[Group, np.ndarray] = {}
    for ep in store.episode_ids() if episode_ids is None else episode_ids:
        meta = store.meta(ep)
        table = store.frames(ep)
        mu_star = table.column("subtask_expert").to_numpy().astype(np.int64)
        driver = table.column("driver").to_numpy()
        images = store.images(ep, "center")
        x = frame_inputs(images, model.cfg.motion_gap, np.arange(len(images)))
        named = np.concatenate([model(torch.from_numpy(x[i:i + batch]))[0].argmax(-1).numpy()
                                for i in range(0, len(x), batch)]) if len(x) else np.zeros(0, np.int64)
        labelled = mu_star >= 0
        for d in np.unique(driver[labelled]):
            rows = labelled & (driver == d)
            key = (str(meta.get("source", Source.EXPERT)), int(meta.get("iteration", 0)), Driver(int(d)).name.lower())
            counts = out.setdefault(key, np.zeros((N_TASKS, N_TASKS), np.int64))
            np.add.at(counts, (mu_star[rows], named[rows]), 1)
        if on_episode:
            on_episode()
    return dict(sorted(out.items()))


@torch.no_grad()
def meta_mistakes(models: dict[str, HierarchicalPolicy], store: EpisodeStore, episode_ids: Sequence[str],
                  every: int = 1, batch: int = 256, on_episode: Callable[[], None] | None = None) -> dict:
    """Each model's meta-controller over the same frames: per episode iteration, the frames with a
    ``mu*`` label and, per model, those on which it names another sub-task (the frames it would
    have added to D_h there). ``every``: every n-th frame of each episode (from its first; at 10 Hz
    neighbouring frames barely differ). Models with equal frozen stems and inputs share one stem pass.

    Returns ``{"every": every, "frames": {iteration: n}, "mistakes": {name: {iteration: k}}}``
    (iterations as strings, as JSON keeps them).
    """
    for name, model in models.items():
        check_compatible(model.cfg, store.info["height"], store.info["width"], source=f"{name} for this store")
        model.eval()
    # models whose stems (weights and input) are equal share its features
    groups: list[tuple[HierarchicalPolicy, list[str]]] = []
    for name, model in models.items():
        for first, names in groups:
            if first.cfg.motion_gap == model.cfg.motion_gap and first.cfg.crop_top == model.cfg.crop_top and all(
                    torch.equal(a, b) for a, b in zip(first.stem.state_dict().values(),
                                                      model.stem.state_dict().values(), strict=True)):
                names.append(name)
                break
        else:
            groups.append((model, [name]))
    frames: dict[str, int] = {}
    mistakes: dict[str, dict[str, int]] = {name: {} for name in models}
    for ep in episode_ids:
        key = str(int(store.meta(ep).get("iteration", 0)))
        mu_star = store.frames(ep).column("subtask_expert").to_numpy().astype(np.int64)[::every]
        labelled = mu_star >= 0
        frames[key] = frames.get(key, 0) + int(labelled.sum())
        images = store.images(ep, "center")
        for first, names in groups:
            x = frame_inputs(images, first.cfg.motion_gap, np.arange(0, len(images), every))
            feats = [first.stem_features(torch.from_numpy(x[i:i + batch])) for i in range(0, len(x), batch)]
            for name in names:
                named = np.concatenate([models[name].heads(f)[0].argmax(-1).numpy() for f in feats]) \
                    if feats else np.zeros(0, np.int64)
                mistakes[name][key] = mistakes[name].get(key, 0) + int((labelled & (named != mu_star)).sum())
        if on_episode:
            on_episode()
    return {"every": every, "frames": frames, "mistakes": mistakes}


def confusion_rows(confusion: dict[Group, np.ndarray]) -> list[dict]:
    """One row per group: frames, and per sub-task its frames, the frames it was named on and its
    recall (None where the group has no frame of it), and how often it was named."""
    rows = []
    for (source, iteration, driver), m in confusion.items():
        row = {"source": source, "iteration": iteration, "driver": driver, "frames": int(m.sum())}
        for g in SubTask:
            n = int(m[g].sum())
            row[g.slug] = {"frames": n, "recalled": int(m[g, g]), "recall": m[g, g] / n if n else None,
                           "named": int(m[:, g].sum())}
        rows.append(row)
    return rows
