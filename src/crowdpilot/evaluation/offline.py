"""The meta-controller offline: which sub-task it names on recorded frames, against ``mu*``.

A policy's meta-controller is run over the centre images of an episode store, and its choice is
counted against each frame's ``mu*`` (``subtask_expert``), per group of frames: the episode's
source and iteration and who was driving. Rows are ``mu*``, columns the sub-task named, so a row's
diagonal share is that sub-task's recall on the group. Run on the demonstrations a policy was
trained on, it tells whether a sub-task was learnt at all; on the learner's frames of the next
iteration, whether it carries to the states the learner visits (``growth.json``'s ``meta_agreed``
is this diagonal for the frames the learner drove). Frames without a ``mu*`` label (-1) are left out.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import torch

from crowdpilot.data.store import EpisodeStore
from crowdpilot.labels import Driver, Source, SubTask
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
        named = np.concatenate([model(torch.from_numpy(images[i:i + batch]))[0].argmax(-1).numpy()
                                for i in range(0, len(images), batch)]) if len(images) else np.zeros(0, np.int64)
        labelled = mu_star >= 0
        for d in np.unique(driver[labelled]):
            rows = labelled & (driver == d)
            key = (str(meta.get("source", Source.EXPERT)), int(meta.get("iteration", 0)), Driver(int(d)).name.lower())
            counts = out.setdefault(key, np.zeros((N_TASKS, N_TASKS), np.int64))
            np.add.at(counts, (mu_star[rows], named[rows]), 1)
        if on_episode:
            on_episode()
    return dict(sorted(out.items()))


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
