"""Pretraining the trunk on what the simulator knows of each frame: where the path and the people are.

The campus stem (:mod:`crowdpilot.learning.pretrain`) learns which part of the scene each pixel
shows. What the heads need on top of it are relations: how far ahead the nearest person is, on
which side of the path's centre line (the side an oncoming walker is passed on), how that person
moves, and where the car stands on its path. From a few dozen demonstrations the trunk does not
learn them (docs/experiments.md). Here the trunk (the stages after the frozen stem, up to the
pooling) learns them from the privileged targets (:class:`~crowdpilot.sim.privileged.SceneTargets`)
of a few hundred expert episodes in the training regions, all three cameras and their mirror images,
as a perception pretraining on a labelled street dataset would teach it. No action or sub-task label
enters. The result is a torchvision state dict of the stem and the trunk, which ``[policy] weights``
loads with ``freeze_until`` at the trunk's last stage: the whole backbone frozen, its pooled features
computed once per sample, and the heads trained to convergence on them.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from contextlib import nullcontext
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from crowdpilot import library_versions, seeds
from crowdpilot.config import require, require_positive
from crowdpilot.data.files import standard_json, write_atomically
from crowdpilot.drive.parallel import Backend, run_jobs
from crowdpilot.learning.bc import cosine_rate
from crowdpilot.learning.pretrain import (
    RecordingJob,
    check_pretrainable,
    expert_frames,
    recording_jobs,
    require_train_regions,
)
from crowdpilot.policy.model import STATE_SCALES, HierarchicalPolicy, PolicyConfig, _stages, stem_names
from crowdpilot.policy.runtime import cpu_has_bf16
from crowdpilot.sim.privileged import camera_targets, mirror_targets, scene_targets
from crowdpilot.sim.scenarios import Scenario
from crowdpilot.sim.scene import CAMERAS, CameraRig
from crowdpilot.sim.world import WorldConfig

FORMAT = 1  # of the sidecar JSON written beside the weights
# the distance bands (metres ahead, car frame) the held-out side accuracy is reported in
BANDS_M = ((2.0, 5.0), (5.0, 8.0), (8.0, 12.0))
# a person this close to the centre line (metres) has no side to learn
SIDE_DEADBAND_M = 0.05


@dataclass(frozen=True)
class PerceptionConfig:
    """Data and optimisation settings of the trunk's pretraining."""

    episodes: int = 480  # expert episodes in the training regions; episode k plays scenarios[k % len]
    # half of them an oncoming walker: the side it is passed on is the relation the heads lacked most
    scenarios: tuple[str, ...] = ("confronting", "crossing", "confronting", "pedestrian_following",
                                  "confronting", "path_following")
    every: int = 3  # keep every n-th frame of an episode (its three cameras, and their mirror images)
    seed: int = seeds.PERCEPTION  # episode k has seed + k
    regions: tuple[str, ...] = ("train",)
    held_out: int = 12  # the last episodes, kept out of training to measure what the trunk reads
    steps: int = 3_000
    batch_size: int = 128
    lr: float = 1e-3
    weight_decay: float = 1e-4
    warmup_frac: float = 0.05
    side_weight: float = 2.0  # of the side's cross-entropy, beside the targets' loss
    train_seed: int = 0

    def __post_init__(self) -> None:
        require_positive(self, "perception", ("episodes", "every", "steps", "batch_size", "lr"))
        require(0 <= self.held_out < self.episodes, "perception.held_out", self.held_out,
                "within 0..episodes - 1")
        require(self.weight_decay >= 0, "perception.weight_decay", self.weight_decay, "must not be negative")
        require(0.0 <= self.warmup_frac < 1.0, "perception.warmup_frac", self.warmup_frac, "within 0..1 (1 excluded)")
        require(self.side_weight >= 0, "perception.side_weight", self.side_weight, "must not be negative")
        names = {s.value for s in Scenario}
        require(len(self.scenarios) > 0 and all(s in names for s in self.scenarios), "perception.scenarios",
                self.scenarios, f"one or more of {', '.join(sorted(names))}")
        require_train_regions("perception.regions", self.regions)


@dataclass
class SceneEpisode:
    """One recorded episode: ``images`` uint8 (N, 3, H, W, 3), the three cameras (CAMERAS order) of
    every kept frame, and ``targets`` float (N, 6), the centre camera's privileged row of each
    (``sim.privileged.TARGET_FIELDS``; NaN where no person is ahead)."""

    images: np.ndarray
    targets: np.ndarray


def run_scene_job(job: RecordingJob) -> SceneEpisode:
    """Drive one episode in this worker and keep every ``every``-th frame with its targets."""
    frames = expert_frames(job, lambda env, obs, info: (np.stack([obs[c] for c in CAMERAS]),
                                                        dataclasses.astuple(scene_targets(info["state"]))))
    return SceneEpisode(np.stack([f[0] for f in frames]), np.asarray([f[1] for f in frames], dtype=np.float64))


def collect_scenes(cfg: PerceptionConfig, camera: CameraRig, world: WorldConfig = WorldConfig(),
                   backend: Backend = Backend(kind="serial"),
                   on_episode: Callable[[], None] | None = None) -> list[SceneEpisode]:
    """The recorded episodes, in episode order (whichever backend drove them)."""
    jobs = recording_jobs(cfg.scenarios, cfg.episodes, cfg.seed, cfg.regions, cfg.every, world, camera)
    return run_jobs(run_scene_job, jobs, backend, on_result=(lambda i, r: on_episode()) if on_episode else None)


def path_side(targets: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """From privileged rows (N, 6): whether the person ahead walks left of the path's centre line
    (N,) float 0/1, and where that is known (N,) bool: someone ahead, off the line by more than
    ``SIDE_DEADBAND_M``. The person's offset from the line is the car's offset plus the person's
    place in the car frame turned by the car's heading against the path (the path taken as straight)."""
    d, heading = targets[:, 0], torch.deg2rad(targets[:, 1])
    x, y = targets[:, 2], targets[:, 3]
    offset = d + y * torch.cos(heading) + x * torch.sin(heading)
    known = ~torch.isnan(offset) & (offset.abs() > SIDE_DEADBAND_M)
    return (offset > 0).float(), known


def state_loss(pred: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """Per-sample loss (B,) of :class:`PerceptionHead` outputs (B, 7) against privileged rows (B, 6):
    the cross-entropy of "a person ahead", and the smooth L1 of the path terms and (someone ahead)
    the person's, in units of ``STATE_SCALES``."""
    present = ~torch.isnan(targets[:, 2])
    scaled = torch.nan_to_num(targets / torch.tensor(STATE_SCALES)).float()
    err = F.smooth_l1_loss(pred[:, 1:].float(), scaled, reduction="none")
    mask = torch.cat([torch.ones_like(err[:, :2]), present[:, None].expand(-1, 4).float()], 1)
    bce = F.binary_cross_entropy_with_logits(pred[:, 0].float(), present.float(), reduction="none")
    return bce + (err * mask).sum(1)


class PerceptionHead(nn.Module):
    """Pooled trunk features to: a person-ahead logit, the six targets in units of ``STATE_SCALES``,
    and the person's side-of-the-path logit (left positive). Used only while pretraining."""

    def __init__(self, dim: int, hidden: int = 128):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(dim, hidden), nn.ReLU(), nn.Linear(hidden, 1 + len(STATE_SCALES) + 1))

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.net(z)


@dataclass
class PerceptionSamples:
    """Cached stem features and their privileged rows: ``features`` float16 (N, C, h, w), ``targets``
    float32 (N, 6) in the sample's camera frame (NaN where no person is ahead), ``side`` (N,) float
    0/1 and ``known`` (N,) bool, the person's side of the path (:func:`path_side` of the frame's
    centre-camera row, swapped in a mirror image), ``episode`` (N,) the index of the episode each
    came from."""

    features: torch.Tensor
    targets: torch.Tensor
    side: torch.Tensor
    known: torch.Tensor
    episode: np.ndarray

    def __len__(self) -> int:
        return len(self.targets)


@torch.no_grad()
def perception_samples(model: HierarchicalPolicy, episodes: Sequence[SceneEpisode], rig: CameraRig = CameraRig(),
                       on_episode: Callable[[], None] | None = None) -> PerceptionSamples:
    """Every frame of ``episodes``, each camera as if it were the centre one (``camera_targets``, for
    the cameras of ``rig``) and mirrored (``mirror_targets``), through ``model``'s frozen stem. The
    person's side of the path is the world's, the same for every camera: it comes from the centre
    row (a side camera's row seen as the centre camera's shifts the line by the mount's offset)."""
    feats, targets, sides, knowns, index = [], [], [], [], []
    for k, ep in enumerate(episodes):
        side, known = path_side(torch.from_numpy(np.asarray(ep.targets, dtype=np.float64)))
        for c, camera in enumerate(CAMERAS):
            position, yaw = rig.pose(camera)
            t = camera_targets(ep.targets, position[:2], yaw)
            images = ep.images[:, c]
            for x, tt in ((images, t), (images[:, :, ::-1], mirror_targets(t))):
                x = np.ascontiguousarray(x)
                for i in range(0, len(x), 256):
                    feats.append(model.stem_features(torch.from_numpy(x[i:i + 256])).half())
                targets.append(tt)
                index.append(np.full(len(tt), k))
            sides += [side, 1.0 - side]
            knowns += [known, known]
        if on_episode:
            on_episode()
    return PerceptionSamples(torch.cat(feats), torch.from_numpy(np.concatenate(targets)).float(),
                             torch.cat(sides).float(), torch.cat(knowns), np.concatenate(index))


@torch.no_grad()
def measure(trunk: nn.Module, head: PerceptionHead, samples: PerceptionSamples, rows: np.ndarray) -> dict:
    """What the trunk reads on ``rows`` of ``samples``: the side right per distance band (and the
    frames it was known on), whether someone is ahead, and the mean error of the car's offset (m),
    its heading (degrees) and the person's place ahead and across (m)."""
    if len(rows) == 0:
        return {}
    idx = torch.from_numpy(rows)
    out = torch.cat([head(trunk(samples.features[i].float())) for i in idx.split(512)])
    t = samples.targets[idx]
    side, known = samples.side[idx], samples.known[idx]
    right = (out[:, -1] > 0).float() == side
    dist = t[:, 2]
    bands = {}
    for lo, hi in BANDS_M:
        m = known & (dist >= lo) & (dist < hi)
        bands[f"{lo:g}-{hi:g}"] = {"right": float(right[m].float().mean()) if m.any() else None, "frames": int(m.sum())}
    present = ~torch.isnan(t[:, 2])

    def mae(col: int, rows_: torch.Tensor) -> float | None:
        return float((out[rows_, 1 + col] * STATE_SCALES[col] - t[rows_, col]).abs().mean()) if rows_.any() else None

    return {
        "side_right": bands,
        "person_ahead_right": float(((out[:, 0] > 0) == present).float().mean()),
        "path_offset_mae_m": mae(0, torch.ones_like(present)),
        "path_heading_mae_deg": mae(1, torch.ones_like(present)),
        "person_ahead_mae_m": mae(2, present),
        "person_across_mae_m": mae(3, present),
    }


def _half(value: torch.Tensor) -> torch.Tensor:
    return value.detach().half() if value.is_floating_point() else value.detach()


def trunk_stage_names(policy: PolicyConfig) -> list[str]:
    """The torchvision names of the trunk's stages, in order (``layer3``, ``layer4`` after a layer2 stem)."""
    import torchvision

    names = [n for n, _ in _stages(torchvision.models.get_model(policy.backbone, weights=None))]
    return names[names.index(policy.freeze_until) + 1:]


def pretrain_trunk(policy: PolicyConfig, episodes: Sequence[SceneEpisode], cfg: PerceptionConfig,
                   out: str | Path, on_step: Callable[[int, float], None] | None = None,
                   world: WorldConfig | None = None, rig: CameraRig = CameraRig()) -> dict:
    """Train the trunk of ``policy`` (its stages after ``policy.freeze_until``, on ``policy.weights``'
    stem) on the privileged targets of ``episodes``; write the stem's and the trunk's state dict
    (torchvision's names, float16 to halve the file: loading casts it back) to ``out`` and a JSON
    record of what was done (config, the loss of the first and last tenth of the steps, what the
    trunk reads on the held-out episodes) to ``out``.json, and return the record.

    The first ``len(episodes) - cfg.held_out`` episodes train; the rest measure. Deterministic for a
    given config and data (batches drawn from ``cfg.train_seed``; bfloat16 autocast where the CPU has
    bfloat16 units). The policy that loads the file freezes everything up to ``trunk_stage_names``' last.
    """
    check_pretrainable(policy)
    require(len(episodes) > cfg.held_out, "perception.held_out", cfg.held_out,
            f"fewer than the {len(episodes)} episodes given")
    require(len(trunk_stage_names(policy)) > 0, "policy.freeze_until", policy.freeze_until,
            "a stage below the last, so a trunk is left to pretrain")
    out = Path(out)
    torch.manual_seed(cfg.train_seed)
    model = HierarchicalPolicy(dataclasses.replace(policy, motion_gap=0, state_head=False))
    model.eval()
    samples = perception_samples(model, episodes, rig)
    n_train = len(episodes) - cfg.held_out
    train = np.flatnonzero(samples.episode < n_train)
    held = np.flatnonzero(samples.episode >= n_train)
    side, known = samples.side, samples.known
    trunk, head = model.trunk, PerceptionHead(model.feature_dim)
    opt = torch.optim.AdamW([*trunk.parameters(), *head.parameters()], lr=cfg.lr, weight_decay=cfg.weight_decay)
    rng = np.random.default_rng(cfg.train_seed)
    bf16 = cpu_has_bf16()
    trunk.train()
    losses: list[float] = []
    t0 = time.perf_counter()
    for step in range(cfg.steps):
        for group in opt.param_groups:
            group["lr"] = cosine_rate(cfg.lr, cfg.warmup_frac, step, cfg.steps)
        idx = torch.from_numpy(train[rng.integers(len(train), size=cfg.batch_size)])
        with torch.autocast("cpu", dtype=torch.bfloat16) if bf16 else nullcontext():
            o = head(trunk(samples.features[idx].float())).float()
        side_ce = F.binary_cross_entropy_with_logits(o[:, -1], side[idx], reduction="none") * known[idx].float()
        loss = state_loss(o[:, :-1], samples.targets[idx]).mean() + cfg.side_weight * side_ce.mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(loss.item())
        if on_step:
            on_step(step, losses[-1])
    seconds = time.perf_counter() - t0
    trunk.eval()
    held_out = measure(trunk, head, samples, held)
    ours = model.state_dict()
    # float16 halves the file; integer buffers (batch norm's num_batches_tracked) stay as they are
    state = {tv: _half(ours[key]) for key, tv in stem_names(policy).items()}
    stages = trunk_stage_names(policy)
    for key, value in trunk.state_dict().items():
        i, rest = key.split(".", 1)
        if int(i) < len(stages):  # the pooling after the stages has no state
            state[f"{stages[int(i)]}.{rest}"] = _half(value)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_atomically(out, lambda tmp: torch.save(state, tmp))
    tenth = max(1, cfg.steps // 10)
    record = {
        "format": FORMAT, "backbone": policy.backbone, "stem": policy.freeze_until, "stages": stages[-1],
        "trunk": stages, "stem_weights": policy.weights, "image": [policy.image_height, policy.image_width],
        "crop_top": policy.crop_top, "config": asdict(cfg), "episodes": len(episodes),
        "train_samples": int(len(train)), "held_out_samples": int(len(held)),
        "loss_first": float(np.mean(losses[:tenth])), "loss_last": float(np.mean(losses[-tenth:])),
        "held_out": held_out, "seconds": seconds, "samples_per_s": cfg.steps * cfg.batch_size / max(seconds, 1e-9),
        "bf16": bf16, "world": None if world is None else asdict(world), "versions": library_versions(),
    }
    out.with_suffix(out.suffix + ".json").write_text(standard_json(record, indent=1) + "\n")
    return record
