"""Pretraining the frozen stem on the campus's part segmentation: the simulator's stand-in for ImageNet.

The paper's ResNet starts from ImageNet weights and retrains only its last layers. Without them
(these machines cannot download them) the frozen stages are random, and with a few dozen
demonstrations the meta-controller did not learn the rare sub-tasks from what a random stem keeps
(docs/experiments.md). Here the stem learns to see instead, before any demonstration: the expert drives
episodes in the *training* regions, and on its frames the stages up to ``freeze_until`` learn,
with a small convolutional head, which part of the scene every pixel shows (the sky, grass, path,
kerb, trees, posts, walls, the car, and a person's shirt, skin, hair, backpack and trousers:
:data:`~crowdpilot.sim.scene.PARTS`). The labels are MuJoCo's segmentation rendering, privileged as
the expert is; no sub-task label or action enters, so what the stem learns is what a perception
pretraining on a labelled street dataset would give it: where the path and the people are, and
which way a person faces. The result is a state dict of those stages under torchvision's names,
which ``[policy] weights`` loads.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TypeVar

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from crowdpilot import library_versions, seeds
from crowdpilot.config import require, require_positive
from crowdpilot.data.files import standard_json, write_atomically
from crowdpilot.drive.parallel import Backend, run_jobs, worker_cache
from crowdpilot.expert.rollout import expert_episode
from crowdpilot.expert.scripted import ScriptedExpert
from crowdpilot.learning.augment import photometric
from crowdpilot.policy.model import HierarchicalPolicy, PolicyConfig, stem_names
from crowdpilot.sim.env import CampusEnv, resolve_regions
from crowdpilot.sim.regions import get_region
from crowdpilot.sim.scenarios import Scenario
from crowdpilot.sim.scene import CAMERAS, PARTS, CameraRig
from crowdpilot.sim.world import WorldConfig

FORMAT = 1  # of the sidecar JSON written beside the weights
T = TypeVar("T")


@dataclass(frozen=True)
class PretrainConfig:
    """Data and optimisation settings of the stem's pretraining."""

    episodes: int = 80  # expert episodes in the training regions, cycling through the four scenarios
    every: int = 3  # keep every n-th frame of an episode (all three cameras of it)
    seed: int = seeds.PRETRAIN  # episode k has seed + k
    regions: tuple[str, ...] = ("train",)
    held_out: int = 4  # the last episodes, kept out of training to measure the parts' IoU
    steps: int = 3_000
    batch_size: int = 64
    lr: float = 2e-3
    weight_decay: float = 1e-4
    warmup_steps: int = 20
    photometric: float = 0.3  # the per-sample lighting change of learning.augment, as in training
    flip: bool = True
    train_seed: int = 0

    def __post_init__(self) -> None:
        require_positive(self, "pretrain", ("episodes", "every", "steps", "batch_size", "lr"))
        require(0 <= self.held_out < self.episodes, "pretrain.held_out", self.held_out, "within 0..episodes - 1")
        require(self.photometric >= 0, "pretrain.photometric", self.photometric, "must not be negative")
        require_train_regions("pretrain.regions", self.regions)


@dataclass(frozen=True)
class RecordingJob:
    """One expert episode whose every ``every``-th frame to record (the stem's and the trunk's pretraining)."""

    scenario: str
    seed: int
    regions: tuple[str, ...]
    every: int
    world: WorldConfig
    camera: CameraRig


def recording_jobs(scenarios: Sequence[str], episodes: int, seed: int, regions: Sequence[str], every: int,
                   world: WorldConfig, camera: CameraRig) -> list[RecordingJob]:
    """Episode k plays ``scenarios[k % len]`` with seed ``seed + k`` in ``regions`` (resolved)."""
    regions = resolve_regions(list(regions))
    return [RecordingJob(scenarios[k % len(scenarios)], seed + k, regions, every, world, camera)
            for k in range(episodes)]


def expert_frames(job: RecordingJob, keep: Callable[[CampusEnv, dict, dict], T]) -> list[T]:
    """Drive ``job``'s episode in this worker; ``keep(env, obs, info)`` of every ``every``-th frame."""
    env = worker_cache(("recording-env", job.regions, job.world, job.camera),
                       lambda: CampusEnv(scenario="path_following", region=list(job.regions), camera=job.camera,
                                         world=job.world))
    expert = ScriptedExpert.of(job.world)
    kept: list[T] = []
    step = [0]

    def record(obs: dict, info: dict, action, executed) -> None:
        step[0] += 1
        if action is not None and (step[0] - 1) % job.every == 0:
            kept.append(keep(env, obs, info))

    expert_episode(env, expert, job.seed, record, options={"scenario": job.scenario})
    return kept


def run_parts_job(job: RecordingJob) -> tuple[np.ndarray, np.ndarray]:
    """(images uint8 (N, H, W, 3), parts uint8 (N, H, W)), the three cameras of every ``every``-th frame."""
    frames = expert_frames(job, lambda env, obs, info: (obs, env.parts()))
    images = [obs[c] for obs, _ in frames for c in CAMERAS]
    parts = [labels[c] for _, labels in frames for c in CAMERAS]
    return np.stack(images), np.stack(parts)


def collect_parts(cfg: PretrainConfig, camera: CameraRig, world: WorldConfig = WorldConfig(),
                  backend: Backend = Backend(kind="serial"),
                  on_episode: Callable[[], None] | None = None) -> list[tuple[np.ndarray, np.ndarray]]:
    """The recorded (images, parts) of every episode, in episode order (whichever backend drove them)."""
    scenarios = [s.value for s in Scenario if s is not Scenario.MIXED]
    jobs = recording_jobs(scenarios, cfg.episodes, cfg.seed, cfg.regions, cfg.every, world, camera)
    return run_jobs(run_parts_job, jobs, backend,
                    on_result=(lambda i, r: on_episode()) if on_episode else None)


def require_train_regions(name: str, regions: Sequence[str]) -> None:
    """ConfigError unless every region ``regions`` names is a training one (never the test roads)."""
    for region in resolve_regions(list(regions)):
        require(get_region(region).split == "train", name, region,
                "a train region (the test roads are never used for data)")


def part_weights(parts: np.ndarray) -> np.ndarray:
    """Per-part loss weights, 1 / sqrt(the part's share of the pixels), scaled to a pixel-weighted
    mean of 1 (a face is a few pixels of a frame that is mostly path and sky); 0 for absent parts."""
    share = np.bincount(parts.ravel(), minlength=len(PARTS)) / max(parts.size, 1)
    w = np.where(share > 0, 1.0 / np.sqrt(np.maximum(share, 1e-12)), 0.0)
    return w / max(float((w * share).sum()), 1e-12)


class PartsHead(nn.Module):
    """The stem's maps to per-pixel part logits: a 3x3 and a 1x1 convolution, then bilinear upsampling
    to the input's size (the stem alone has to place a part within its cell)."""

    def __init__(self, channels: int, hidden: int = 64):
        super().__init__()
        self.net = nn.Sequential(nn.Conv2d(channels, hidden, 3, padding=1), nn.ReLU(), nn.Conv2d(hidden, len(PARTS), 1))

    def forward(self, maps: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
        return F.interpolate(self.net(maps), size=size, mode="bilinear", align_corners=False)


def part_iou(pred: np.ndarray, truth: np.ndarray) -> dict[str, float | None]:
    """Intersection over union per part (None for a part in neither)."""
    out: dict[str, float | None] = {}
    for k, name in enumerate(PARTS):
        p, t = pred == k, truth == k
        union = int((p | t).sum())
        out[name] = int((p & t).sum()) / union if union else None
    return out


def _learning_rate(cfg: PretrainConfig, step: int) -> float:
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / (cfg.warmup_steps + 1)
    p = (step - cfg.warmup_steps) / max(cfg.steps - cfg.warmup_steps, 1)
    return cfg.lr * 0.5 * (1.0 + math.cos(math.pi * p))


def check_pretrainable(policy: PolicyConfig) -> None:
    """ConfigError (one line) unless ``policy`` names a backbone and a frozen stage to pretrain."""
    require(policy.freeze_until != "none", "policy.freeze_until", policy.freeze_until,
            "a frozen stage to pretrain (the stem is what pretraining is for)")
    HierarchicalPolicy(dataclasses.replace(policy, weights=None))  # an unknown backbone or stage fails here


def pretrain_stem(policy: PolicyConfig, episodes: Sequence[tuple[np.ndarray, np.ndarray]], cfg: PretrainConfig,
                  out: str | Path, on_step: Callable[[int, float], None] | None = None,
                  world: WorldConfig | None = None) -> dict:
    """Train the stages of ``policy``'s backbone up to ``policy.freeze_until`` on the episodes'
    part labels; write their state dict (torchvision's names, float32) to ``out`` and a JSON of
    what was done (config, the mean loss of the first and last tenth of the steps, held-out IoU
    per part) to ``out``.json, and return that record.

    The first ``len(episodes) - cfg.held_out`` episodes train; the rest measure. Deterministic for a
    given config and data (the batches, flips and lighting are drawn from ``cfg.train_seed``).
    ``world``, the simulator the episodes came from, is recorded with the library versions.
    """
    check_pretrainable(policy)
    out = Path(out)
    n_train = len(episodes) - cfg.held_out
    crop = policy.crop_top
    train_x = np.concatenate([x[:, crop:] for x, _ in episodes[:n_train]])
    train_y = np.concatenate([y[:, crop:] for _, y in episodes[:n_train]])
    torch.manual_seed(cfg.train_seed)
    # its stem: the stages to pretrain, as the policy will run them (on each image alone, motion_gap or not)
    model = HierarchicalPolicy(dataclasses.replace(policy, motion_gap=0))
    stem = model.stem
    for p in stem.parameters():
        p.requires_grad_(True)
    with torch.no_grad():
        channels = stem(torch.zeros(1, 3, *train_x.shape[1:3])).shape[1]  # the stem is in eval mode here
    head = PartsHead(channels)
    params = [*stem.parameters(), *head.parameters()]
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    weight = torch.from_numpy(part_weights(train_y).astype(np.float32))
    rng = np.random.default_rng(cfg.train_seed)
    size = train_x.shape[1:3]
    stem.train()
    head.train()
    losses: list[float] = []
    t0 = time.perf_counter()
    for step in range(cfg.steps):
        for group in opt.param_groups:
            group["lr"] = _learning_rate(cfg, step)
        idx = rng.integers(len(train_x), size=cfg.batch_size)
        x, y = train_x[idx], train_y[idx]
        if cfg.flip:
            flip = rng.random(cfg.batch_size) < 0.5
            x = np.where(flip[:, None, None, None], x[:, :, ::-1], x)
            y = np.where(flip[:, None, None], y[:, :, ::-1], y)
        if cfg.photometric > 0:
            x = photometric(np.ascontiguousarray(x), rng, cfg.photometric)
        # the rows are cropped already: normalise as HierarchicalPolicy.preprocess does
        frames = torch.from_numpy(np.ascontiguousarray(x))
        # NCHW: on the stem's larger maps oneDNN ran channels-last 2.5x slower here (float32, AVX2)
        inputs = ((frames.permute(0, 3, 1, 2).float() - model.mean) / model.std).contiguous()
        loss = F.cross_entropy(head(stem(inputs), size), torch.from_numpy(y.astype(np.int64)), weight=weight)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(loss.item())
        if on_step:
            on_step(step, losses[-1])
    seconds = time.perf_counter() - t0
    stem.eval()
    head.eval()
    iou = _held_out_iou(model, head, episodes[n_train:], crop, size)
    tenth = max(1, cfg.steps // 10)
    ours = model.state_dict()
    state = {tv: ours[key].detach().clone() for key, tv in stem_names(policy).items()}
    out.parent.mkdir(parents=True, exist_ok=True)
    write_atomically(out, lambda tmp: torch.save(state, tmp))
    record = {
        "format": FORMAT, "backbone": policy.backbone, "stages": policy.freeze_until,
        "image": [policy.image_height, policy.image_width], "crop_top": crop, "config": asdict(cfg),
        "train_frames": int(len(train_x)), "held_out_frames": int(sum(len(x) for x, _ in episodes[n_train:])),
        "loss_first": float(np.mean(losses[:tenth])), "loss_last": float(np.mean(losses[-tenth:])),
        "held_out_iou": iou, "seconds": seconds, "samples_per_s": cfg.steps * cfg.batch_size / max(seconds, 1e-9),
        "world": None if world is None else asdict(world), "versions": library_versions(),
    }
    out.with_suffix(out.suffix + ".json").write_text(standard_json(record, indent=1) + "\n")
    return record


@torch.no_grad()
def _held_out_iou(model: HierarchicalPolicy, head: PartsHead, episodes, crop: int, size) -> dict[str, float | None]:
    if not episodes:
        return {}
    preds, truths = [], []
    for x, y in episodes:
        for i in range(0, len(x), 256):
            logits = head(model.stem_features(torch.from_numpy(x[i:i + 256])), size)
            preds.append(logits.argmax(1).numpy().astype(np.uint8))
            truths.append(y[i:i + 256, crop:])
    return part_iou(np.concatenate(preds), np.concatenate(truths))
