"""Training samples from the episode store, with the backbone's frozen part applied once.

Each stored frame gives up to six samples: the centre image and, with three-camera recovery, the
side images with corrected steering; with mirroring, each of those flipped. An episode that holds
the centre view only (``EpisodeStore.cameras``: one imported from a Donkeycar tub) gives no
recovery samples, its centre image and its mirror only. Samples keep the
sub-task label ``mu*`` (for ``D_h``, the meta-controller) and the action target (for ``D_g``, the
head of that sub-task); what a frame teaches depends on its episode's source (see
``_episode_samples``).

The frozen stem runs at most once per sample (in bfloat16: prepacked oneDNN convolutions with
folded batch norm where the CPU has bfloat16 units, else bf16 autocast, else float32); training
then reads its cached outputs (float16), which is what makes training on 2 CPU cores practical.
With ``lazy`` (what training uses) a sample's stem runs the first time training draws it
(:class:`LazyFeatures`): the demo's behaviour cloning draws 24,576 of its ~99,000 samples, and
each iteration 10,240 more, so most never need it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from crowdpilot import seeds
from crowdpilot.data.store import EpisodeStore
from crowdpilot.labels import Source
from crowdpilot.learning.augment import (
    AugmentConfig,
    camera_steer_labels,
    mirror,
    photometric,
    side_camera_correction_deg,
)
from crowdpilot.learning.methods import meta_mask
from crowdpilot.policy.model import HierarchicalPolicy
from crowdpilot.policy.runtime import PrepackedStem, cpu_has_bf16, prepacked_stem
from crowdpilot.sim.car import CarConfig
from crowdpilot.sim.privileged import TARGET_FIELDS, camera_targets, mirror_targets
from crowdpilot.sim.scene import CameraRig


@dataclass
class _Block:
    inputs: torch.Tensor  # (n, H, W, C) uint8, augmented
    feats: torch.Tensor  # (n, C', h, w) float16, valid where done
    done: torch.Tensor  # (n,) bool


class LazyFeatures:
    """Stem features (N, C, h, w) float16 computed on first use: ``features[idx]`` (a 1-D index
    tensor) runs ``stem`` once over the rows of ``idx`` not computed before, keeps them and returns
    all rows of ``idx``. It holds the samples' augmented uint8 inputs (smaller than their float16
    features at 64x48). ``concat`` joins several without copying, sharing what each computed (one
    episode's samples are cached once and serve every iteration); the first part's stem computes
    for all, as the stem is frozen. The stem's output for a row does not depend on the rows beside
    it in a batch of two or more (float32 and oneDNN here, tested; ``cache_samples`` never runs a
    batch of one), so training reads the same features as from an eager cache."""

    def __init__(self, inputs: torch.Tensor, stem: Callable[[torch.Tensor], torch.Tensor], shape: tuple[int, ...]):
        self._stem, self._shape = stem, tuple(shape)
        self._blocks = [_Block(inputs, torch.empty((len(inputs), *shape), dtype=torch.float16),
                               torch.zeros(len(inputs), dtype=torch.bool))]
        self._starts = torch.tensor([0], dtype=torch.int64)

    @classmethod
    def concat(cls, parts: Sequence[LazyFeatures]) -> LazyFeatures:
        joined = cls.__new__(cls)
        joined._stem, joined._shape = parts[0]._stem, parts[0]._shape
        joined._blocks = [b for p in parts for b in p._blocks if len(b.done)] or parts[0]._blocks[:1]
        sizes = torch.tensor([0] + [len(b.done) for b in joined._blocks[:-1]], dtype=torch.int64)
        joined._starts = torch.cumsum(sizes, 0)
        return joined

    def __len__(self) -> int:
        return sum(len(b.done) for b in self._blocks)

    @property
    def shape(self) -> tuple[int, ...]:
        return (len(self), *self._shape)

    @property
    def inputs(self) -> torch.Tensor:
        """The augmented uint8 inputs of every row, in row order: what the stem is given."""
        return torch.cat([b.inputs for b in self._blocks])

    @property
    def computed(self) -> int:
        """How many rows the stem has run over so far."""
        return sum(int(b.done.sum()) for b in self._blocks)

    def __getitem__(self, idx) -> torch.Tensor:
        idx = torch.as_tensor(idx, dtype=torch.int64).reshape(-1)
        which = torch.searchsorted(self._starts, idx, right=True) - 1
        local = idx - self._starts[which]
        blocks = torch.unique(which).tolist()
        todo = []
        for b in blocks:
            rows = torch.unique(local[which == b])
            rows = rows[~self._blocks[b].done[rows]]
            if len(rows):
                todo.append((self._blocks[b], rows))
        if todo:
            with torch.no_grad():
                feats = self._stem(torch.cat([block.inputs[rows] for block, rows in todo]))
            k = 0
            for block, rows in todo:
                block.feats[rows] = feats[k:k + len(rows)]
                block.done[rows] = True
                k += len(rows)
        out = torch.empty((len(idx), *self._shape), dtype=torch.float16)
        for b in blocks:
            mask = which == b
            out[mask] = self._blocks[b].feats[local[mask]]
        return out


@dataclass
class CachedSamples:
    """Stem features (N, C, h, w) float16 (a tensor, or :class:`LazyFeatures`) and per-sample labels."""

    features: torch.Tensor | LazyFeatures
    subtask: torch.Tensor  # (N,) int64, mu*
    steer_deg: torch.Tensor  # (N,) float32, NaN where no action target
    speed_mps: torch.Tensor  # (N,) float32
    weight: torch.Tensor  # (N,) float32
    meta_weight: torch.Tensor  # (N,) float32: 1 where the sample teaches the meta-controller
    # (N, 6) float32: the privileged targets of sim.privileged, seen from the sample's camera (and
    # mirrored with it); NaN where the episode has none, the person's columns NaN with nobody ahead
    targets: torch.Tensor | None = None

    def __post_init__(self) -> None:
        if self.targets is None:
            self.targets = torch.full((len(self.subtask), len(TARGET_FIELDS)), float("nan"))

    def __len__(self) -> int:
        return len(self.subtask)

    @staticmethod
    def concat(parts: list[CachedSamples]) -> CachedSamples:
        lazy = [isinstance(p.features, LazyFeatures) for p in parts]
        if any(lazy) and not all(lazy):
            raise ValueError("cannot join lazily and eagerly cached samples")
        features = LazyFeatures.concat([p.features for p in parts]) if all(lazy) and parts else \
            torch.cat([p.features for p in parts])
        return CachedSamples(features, *(torch.cat([getattr(p, f) for p in parts]) for f in
                                         ("subtask", "steer_deg", "speed_mps", "weight", "meta_weight", "targets")))


def frame_inputs(images: np.ndarray, motion_gap: int, rows: np.ndarray) -> np.ndarray:
    """A policy's uint8 inputs for frames ``rows`` of an episode's (T, H, W, 3) images: the frames,
    or with ``motion_gap`` each beside frame max(t - gap, 0), (N, H, W, 6)."""
    if not motion_gap:
        return images[rows]
    return np.concatenate([images[rows], images[np.maximum(rows - motion_gap, 0)]], axis=-1)


def _episode_samples(store: EpisodeStore, episode_id: str, augment: AugmentConfig, correction_deg: float,
                     max_steer_deg: float, rng: np.random.Generator, motion_gap: int = 0,
                     agreements: float = 0.0, rig: CameraRig = CameraRig()):
    """(images, steer, speed, subtask, weight, meta_weight, targets) per camera (and mirror) of one
    episode; ``targets`` are the episode's privileged rows seen from that camera (NaN without).

    ``agreements`` > 0: in the interactive methods' episodes the frames where the learner's
    meta-controller named ``mu*`` (and the expert let it drive on) teach it too, at that weight.

    With ``motion_gap`` each sample's images are (N, H, W, 6): frame t beside frame max(t - gap, 0)
    of the same camera, as the runtime's ``FrameHistory`` gives them, mirrored and lit alike.

    Demonstrations (source "expert") teach both levels on every frame, with the expert's action as
    the target unless a relabelled one was stored. Episodes of the interactive methods teach pi_g
    only on frames with a stored target (D_g) and mu only on the frames their method's rule names
    (:func:`~crowdpilot.learning.methods.meta_mask`: for LfI the disagreements, D_h); frames that
    teach neither are left out.
    """
    table = store.frames(episode_id)
    cols = {k: table.column(k).to_numpy(zero_copy_only=False) for k in
            ("subtask_expert", "subtask_learner", "driver", "expert_steer_deg", "expert_speed_mps",
             "target_steer_deg", "target_speed_mps", "weight")}
    source = store.meta(episode_id).get("source", Source.EXPERT)
    if source == Source.EXPERT:
        steer = np.where(np.isnan(cols["target_steer_deg"]), cols["expert_steer_deg"], cols["target_steer_deg"])
        speed = np.where(np.isnan(cols["target_speed_mps"]), cols["expert_speed_mps"], cols["target_speed_mps"])
    else:
        steer, speed = cols["target_steer_deg"], cols["target_speed_mps"]
    meta_weight = meta_mask(source, cols["subtask_expert"], cols["subtask_learner"], cols["driver"]).astype(np.float32)
    if agreements > 0 and source != Source.EXPERT:
        agreed = (cols["subtask_learner"] >= 0) & (cols["subtask_learner"] == cols["subtask_expert"])
        meta_weight = np.where(agreed & (meta_weight == 0), np.float32(agreements), meta_weight)
    keep = ~np.isnan(steer) | (meta_weight > 0)
    if not keep.any():
        return
    task, weight = cols["subtask_expert"][keep], cols["weight"][keep]
    state = store.scene_targets(episode_id)
    state = np.full((len(keep), len(TARGET_FIELDS)), np.nan) if state is None else state
    state = state[keep]
    steer, speed, meta_weight = steer[keep], speed[keep], meta_weight[keep]
    # an episode without side views (a one-camera car's) gives centre samples only: no recovery labels
    wanted = ("left", "center", "right") if augment.side_cameras else ("center",)
    cameras = tuple(c for c in wanted if c in store.cameras(episode_id))

    def lit(images: np.ndarray) -> np.ndarray:
        if augment.photometric <= 0:
            return images
        n, h, w, c = images.shape  # a pair side by side, so both images get the same lighting
        return photometric(images.reshape(n, h, w * (c // 3), 3), rng, augment.photometric).reshape(images.shape)

    kept = np.flatnonzero(keep)
    for cam in cameras:
        images = frame_inputs(store.images(episode_id, cam), motion_gap, kept)
        cam_steer = camera_steer_labels(steer, cam, correction_deg, max_steer_deg)
        position, yaw = rig.pose(cam)
        cam_state = camera_targets(state, position[:2], yaw)
        yield lit(images), cam_steer, speed, task, weight, meta_weight, cam_state
        if augment.flip:
            # a flipped left image stands for the right camera of the mirrored world, and its
            # mirrored label, -(centre + left correction), is exactly that camera's label
            flipped, flipped_steer = mirror(images, cam_steer, rng, augment.flip_noise_deg)
            yield (lit(flipped), np.clip(flipped_steer, -max_steer_deg, max_steer_deg), speed, task, weight,
                   meta_weight, mirror_targets(cam_state))


@torch.no_grad()
def cache_samples(store: EpisodeStore, episode_ids: Sequence[str], model: HierarchicalPolicy,
                  augment: AugmentConfig = AugmentConfig(), rig: CameraRig | None = None,
                  car: CarConfig = CarConfig(), seed: int = 0, batch: int = 256, bf16: bool = True,
                  on_episode: Callable[[], None] | None = None, stem: PrepackedStem | None = None,
                  agreements: float = 0.0, lazy: bool = False) -> CachedSamples:
    """Decode, augment and run the frozen stem over every sample of ``episode_ids`` (in bf16 through
    ``stem``, or one built here from ``model``; ``bf16`` only where the CPU has bfloat16 units, else
    float32); with ``lazy`` the stem runs when training first draws a sample instead
    (:class:`LazyFeatures`, the same features). ``agreements``: see :func:`_episode_samples`.

    Every episode is verified against its recorded hashes first (``EpisodeStore.verify_episodes``):
    a corrupt one raises StoreError naming it and its file before anything is decoded."""
    store.verify_episodes(list(episode_ids))
    bf16 = bf16 and cpu_has_bf16()
    rig = rig or CameraRig(width=store.info["width"], height=store.info["height"])
    correction = side_camera_correction_deg(rig, car, augment.recovery_distance_m)
    rng = np.random.default_rng(seed)
    model.eval()
    if stem is None and bf16:
        stem = prepacked_stem(model)

    def features(x: torch.Tensor) -> torch.Tensor:
        if len(x) == 1:  # oneDNN runs a batch of one with another kernel (1e-6 off): beside a copy, as in a batch
            return features(torch.cat([x, x]))[:1]
        if stem is not None:
            return stem(x).to(torch.float16)
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            return model.stem_features(x).to(torch.float16)

    feats, inputs, tasks, steers, speeds, weights, metas, states = [], [], [], [], [], [], [], []
    for ep in episode_ids:
        for images, steer, speed, task, weight, meta_w, state in _episode_samples(store, ep, augment, correction,
                                                                                  car.max_steer_deg, rng,
                                                                                  model.cfg.motion_gap, agreements,
                                                                                  rig):
            if lazy:
                inputs.append(images)
            else:
                feats.extend(features(torch.from_numpy(images[i:i + batch])) for i in range(0, len(images), batch))
            tasks.append(task)
            steers.append(steer)
            speeds.append(speed)
            weights.append(weight)
            metas.append(meta_w)
            states.append(state)
        if on_episode:
            on_episode()
    if feats:  # eager
        features_out: torch.Tensor | LazyFeatures = torch.cat(feats)
    else:  # lazy, or nothing to cache: the features' shape from one blank frame
        blank = torch.zeros(1, store.info["height"], store.info["width"], model.cfg.input_channels, dtype=torch.uint8)
        shape = model.stem_features(blank).shape[1:]
        features_out = (LazyFeatures(torch.from_numpy(np.concatenate(inputs)) if inputs else blank[:0], features, shape)
                        if lazy else torch.zeros(0, *shape, dtype=torch.float16))
    if not tasks:  # nothing here teaches (an episode whose frames all went to neither level)
        return CachedSamples(features_out, torch.zeros(0, dtype=torch.int64), *(torch.zeros(0) for _ in range(4)))
    return CachedSamples(
        features=features_out,
        subtask=torch.from_numpy(np.concatenate(tasks).astype(np.int64)),
        steer_deg=torch.from_numpy(np.concatenate(steers).astype(np.float32)),
        speed_mps=torch.from_numpy(np.concatenate(speeds).astype(np.float32)),
        weight=torch.from_numpy(np.concatenate(weights).astype(np.float32)),
        meta_weight=torch.from_numpy(np.concatenate(metas).astype(np.float32)),
        targets=torch.from_numpy(np.concatenate(states).astype(np.float32)),
    )


def cache_episodes(store: EpisodeStore, episodes: list[str], model: HierarchicalPolicy, augment: AugmentConfig,
                   seed: int, cache: dict[str, CachedSamples], on_episode: Callable[[], None] | None = None,
                   agreements: float = 0.0) -> CachedSamples:
    """The samples of ``episodes``, cached per episode in ``cache`` (episode k's flip noise is drawn
    from ``seed + k``, so every caller caches the same samples; one ``cache`` serves one value of
    ``agreements``, see :func:`cache_samples`). Their stem features
    are lazy (:class:`LazyFeatures`): computed when training first
    draws them, kept in ``cache`` for the next iterations. The episodes not cached yet are verified
    against their recorded hashes first (StoreError names a corrupt one)."""
    store.verify_episodes([ep for ep in episodes if ep not in cache])  # one save of the hash cache, not one each
    stem = prepacked_stem(model) if any(ep not in cache for ep in episodes) else None  # once, not per episode
    for ep in episodes:
        if ep not in cache:
            cache[ep] = cache_samples(store, [ep], model, augment, seed=seeds.episode_samples(seed, ep), stem=stem,
                                      agreements=agreements, lazy=True)
        if on_episode:
            on_episode()
    return CachedSamples.concat([cache[e] for e in episodes])
