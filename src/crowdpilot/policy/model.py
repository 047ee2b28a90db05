"""The hierarchical policy network: one torchvision backbone, a meta-controller head and four
sub-task heads, each predicting a steering and a speed distribution over the action bins.

The backbone is any torchvision classification model by name (ResNet-18 by default) whose stages
can be split, so the lower ones can be frozen (the paper retrains only the last layers). The frozen
part is the *stem* of the split: its outputs can be cached once per image, and training then runs
only the *trunk* (the remaining stages, pooling) and the heads.

Inputs are raw camera frames, uint8 (B, H, W, 3); the model crops ``crop_top`` rows (sky),
normalises with ImageNet statistics and runs in NCHW, so the exported ONNX model takes the frames
exactly as a camera gives them.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import nn

from crowdpilot.config import require
from crowdpilot.errors import ConfigError
from crowdpilot.labels import SubTask
from crowdpilot.policy.actions import ActionBins
from crowdpilot.policy.decision import PolicyOutput, decide  # noqa: F401  (re-exported: their home before)

log = logging.getLogger(__name__)
# stems pretrained on the campus's part segmentation (learning.pretrain), shipped with the package
CAMPUS_WEIGHTS = Path(__file__).parent / "weights"
_WARNED: set = set()  # the scale warnings given in this process (once each)
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
N_TASKS = len(SubTask)
# the typical size of each privileged target (sim.privileged.TARGET_FIELDS: path offset m, heading
# degrees, the person's x and y m, vx and vy m/s): the state head predicts them divided by these
STATE_SCALES = (0.5, 20.0, 10.0, 2.0, 1.5, 1.5)


@dataclass(frozen=True)
class PolicyConfig:
    """Network and input settings; stored in every checkpoint."""

    backbone: str = "resnet18"
    # None (from scratch), "imagenet" (torchvision's default weights), "campus" (the stem pretrained on
    # the simulated campus that ships with crowdpilot, see campus_weights) or a .pth path
    weights: str | None = None
    freeze_until: str = "layer3"  # last frozen stage, or "none"
    image_height: int = 96
    image_width: int = 128
    crop_top: int = 16
    hidden: int = 128
    dropout: float = 0.1
    # control steps (0.1 s each at 10 Hz) between the current image and an earlier one the policy
    # sees beside it, so it can tell how people move (an oncoming walker grows, a crosser moves
    # sideways); 0: the current image alone. Both pass the frozen stem, a 1x1 convolution joins them
    motion_gap: int = 0
    # a head that predicts the simulator's privileged targets (sim.privileged: the car's place on
    # its path, the nearest person ahead and how that person moves) from the trunk's features,
    # trained beside the others (TrainConfig.state_weight) and unused when driving
    state_head: bool = False
    bins: ActionBins = field(default_factory=ActionBins)

    def __post_init__(self) -> None:
        require(self.image_height > 0 and self.image_width > 0, "policy.image_size",
                (self.image_height, self.image_width), "must be positive")
        require(0 <= self.crop_top < self.image_height // 2, "policy.crop_top", self.crop_top,
                "at least 0 and under half the image height")
        require(self.hidden > 0, "policy.hidden", self.hidden, "must be positive")
        require(0.0 <= self.dropout < 1.0, "policy.dropout", self.dropout, "within 0..1")
        require(self.motion_gap >= 0, "policy.motion_gap", self.motion_gap, "at least 0 (0: the current image alone)")

    @property
    def n_images(self) -> int:
        """Images per input: the current one, and the one ``motion_gap`` steps earlier when set."""
        return 2 if self.motion_gap else 1

    @property
    def input_channels(self) -> int:
        """Channels of the policy's uint8 (B, H, W, C) input: RGB per image, the current one first."""
        return 3 * self.n_images


def _stages(model: nn.Module) -> list[tuple[str, nn.Module]]:
    """The backbone as an ordered list of named stages, ending before pooling and classifier."""
    names = dict(model.named_children())
    if all(k in names for k in ("conv1", "layer1", "layer4")):  # the ResNet family
        stem = nn.Sequential(*(names[k] for k in ("conv1", "bn1", "relu", "maxpool")))
        return [("stem", stem)] + [(f"layer{i}", names[f"layer{i}"]) for i in range(1, 5)]
    if "features" in names and isinstance(names["features"], nn.Sequential):  # MobileNet, EfficientNet, ...
        return [(f"features.{i}", m) for i, m in enumerate(names["features"])]
    raise ConfigError(f"policy.backbone: cannot split {type(model).__name__} into stages "
                      "(use a ResNet, MobileNet, EfficientNet or similar torchvision model)")


def campus_weights(cfg: PolicyConfig) -> Path:
    """The shipped stem for ``cfg``'s backbone and frozen stages (``crowdpilot pretrain`` wrote it)."""
    path = CAMPUS_WEIGHTS / f"campus-{cfg.backbone}-{cfg.freeze_until}.pth"
    if not path.is_file():
        shipped = sorted(p.stem.removeprefix("campus-") for p in CAMPUS_WEIGHTS.glob("campus-*.pth"))
        raise ConfigError(f"policy.weights='campus': none shipped for {cfg.backbone} up to {cfg.freeze_until} "
                          f"(shipped: {', '.join(shipped) or 'none'}); write them with `crowdpilot pretrain` "
                          "and give the file")
    record = path.with_suffix(".pth.json")
    if record.is_file():
        image = json.loads(record.read_text()).get("image")
        if image != [cfg.image_height, cfg.image_width] and (tuple(image or ()), cfg.image_height) not in _WARNED:
            _WARNED.add((tuple(image or ()), cfg.image_height))
            log.warning("the shipped stem was pretrained on %s images, this policy sees %dx%d: people and paths "
                        "appear at another scale (`crowdpilot pretrain --width W --height H` makes a matching one)",
                        "x".join(map(str, reversed(image or []))), cfg.image_width, cfg.image_height)
    return path


def check_policy_config(cfg: PolicyConfig) -> None:
    """ConfigError unless ``cfg``'s backbone is a torchvision classification model and its weights
    can be found, without building the network: what a run checks before it writes anything."""
    import torchvision

    if cfg.backbone not in torchvision.models.list_models(module=torchvision.models):
        raise ConfigError(f"policy.backbone={cfg.backbone!r}: not a torchvision classification model")
    if cfg.weights == "campus":
        campus_weights(cfg)
    elif cfg.weights not in (None, "imagenet") and not Path(cfg.weights).is_file():
        raise ConfigError(f"policy.weights={cfg.weights!r}: no such file")


def build_backbone(cfg: PolicyConfig) -> tuple[nn.Sequential, nn.Sequential]:
    """(stem, trunk): the frozen stages and the trainable ones (with global average pooling)."""
    import torchvision

    check_policy_config(cfg)
    weights = None
    if cfg.weights == "imagenet":
        weights = torchvision.models.get_model_weights(cfg.backbone).DEFAULT
    try:
        model = torchvision.models.get_model(cfg.backbone, weights=weights)
    except OSError as exc:  # urllib's URLError without a network, a full disk under TORCH_HOME...
        raise ConfigError(f"policy.weights='imagenet': {weights.url} could not be fetched "
                          f"({getattr(exc, 'reason', None) or exc.strerror or exc}); fetch it once with a network "
                          "(torch keeps it under $TORCH_HOME), or give a .pth file") from None
    if cfg.weights not in (None, "imagenet"):
        path = campus_weights(cfg) if cfg.weights == "campus" else Path(cfg.weights)
        state = torch.load(path, map_location="cpu", weights_only=True)
        missing, unexpected = model.load_state_dict(state, strict=False)
        log.info("loaded %s (%d missing, %d unexpected keys)", path, len(missing), len(unexpected))
    elif cfg.weights is None:
        log.info("no pretrained weights: %s trains from scratch", cfg.backbone)
    stages = _stages(model)
    names = [n for n, _ in stages]
    if cfg.freeze_until != "none" and cfg.freeze_until not in names:
        raise ConfigError(f"policy.freeze_until={cfg.freeze_until!r}: one of none, {', '.join(names)}")
    cut = 0 if cfg.freeze_until == "none" else names.index(cfg.freeze_until) + 1
    stem = nn.Sequential(*(m for _, m in stages[:cut]))
    trunk = nn.Sequential(*(m for _, m in stages[cut:]), nn.AdaptiveAvgPool2d(1), nn.Flatten())
    for p in stem.parameters():
        p.requires_grad_(False)
    return stem, trunk


def stem_names(cfg: PolicyConfig) -> dict[str, str]:
    """The state-dict keys of the policy's stem (``stem.0.0.weight``) mapped to the torchvision
    model's own (``conv1.weight``), so pretrained stem weights load where ``cfg.weights`` points."""
    import torchvision

    model = torchvision.models.get_model(cfg.backbone, weights=None)
    names = [n for n, _ in _stages(model)]
    cut = 0 if cfg.freeze_until == "none" else names.index(cfg.freeze_until) + 1
    stem = nn.Sequential(*(m for _, m in _stages(model)[:cut]))
    owner = {id(m): name for name, m in model.named_modules()}
    out = {}
    for path, module in stem.named_modules():
        for key in (*dict(module.named_parameters(recurse=False)), *dict(module.named_buffers(recurse=False))):
            out[f"stem.{path}.{key}" if path else f"stem.{key}"] = f"{owner[id(module)]}.{key}"
    return out


class HierarchicalPolicy(nn.Module):
    """mu(s) and pi_g(s) for all g from one backbone. ``forward`` takes uint8 (B, H, W,
    ``cfg.input_channels``) frames and returns three logit tensors: meta (B, 4), steer (B, 4,
    n_steer) and speed (B, 4, n_speed). With ``cfg.motion_gap`` each image passes the stem on its
    own and the trunk opens with a 1x1 convolution over both images' features."""

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        self.cfg = cfg
        self.stem, self.trunk = build_backbone(cfg)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1) * 255.0, persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1) * 255.0, persistent=False)
        # the feature size from one blank image, in eval mode: in training mode batch norm would
        # move its running statistics (pretrained ones included) 10% of the way to the blank's
        self.stem.eval()
        self.trunk.eval()
        with torch.no_grad():
            blank = torch.zeros(1, 3, cfg.image_height - cfg.crop_top, cfg.image_width)
            channels = self.stem(blank).shape[1]
            if cfg.motion_gap:
                # trunk.0: the current and the earlier image's features to as many channels as one has
                self.trunk = nn.Sequential(nn.Conv2d(cfg.n_images * channels, channels, 1), *self.trunk)
            dim = self.trunk(self.stem(blank).repeat(1, cfg.n_images, 1, 1)).shape[1]
        self.trunk.train()
        self.feature_dim = int(dim)
        bins = cfg.bins
        self.meta = nn.Sequential(nn.Dropout(cfg.dropout), nn.Linear(dim, cfg.hidden), nn.ReLU(),
                                  nn.Linear(cfg.hidden, N_TASKS))
        # added to the meta-controller's logits in eval mode only: -tau log(prior), the post-hoc logit
        # adjustment of Menon et al. 2021 that training sets (TrainConfig.meta_prior_correction), so
        # a rare sub-task is named whenever the image favours it over its share of the frames
        self.register_buffer("meta_offset", torch.zeros(N_TASKS))
        self.tasks = nn.Sequential(nn.Dropout(cfg.dropout), nn.Linear(dim, N_TASKS * cfg.hidden), nn.ReLU())
        # one block-diagonal layer: task g's hidden units feed only task g's outputs
        self.task_out = nn.Conv1d(N_TASKS * cfg.hidden, N_TASKS * (bins.n_steer + bins.n_speed), 1, groups=N_TASKS)
        # a person-ahead logit, then the targets' six values in units of STATE_SCALES
        self.state = (nn.Sequential(nn.Linear(dim, cfg.hidden), nn.ReLU(), nn.Linear(cfg.hidden, 1 + len(STATE_SCALES)))
                      if cfg.state_head else None)

    def preprocess(self, frames: torch.Tensor) -> torch.Tensor:
        """uint8 (B, H, W, 3k) frames to normalised float (B k, 3, H - crop_top, W): the k images of
        each frame in turn."""
        x = frames[:, self.cfg.crop_top:]
        b, h, w, c = x.shape
        x = x.reshape(b, h, w, c // 3, 3).permute(0, 3, 4, 1, 2).reshape(b * (c // 3), 3, h, w).float()
        return (x - self.mean) / self.std

    def join_images(self, features: torch.Tensor) -> torch.Tensor:
        """Stem features of (B n_images) images, as :meth:`preprocess` orders them, to (B, n_images C, h, w)."""
        n = self.cfg.n_images
        return features.reshape(features.shape[0] // n, n * features.shape[1], *features.shape[2:])

    def stem_features(self, frames: torch.Tensor) -> torch.Tensor:
        """The frozen part's output: what training caches per sample, (B, n_images C, h, w)."""
        return self.join_images(self.stem(self.preprocess(frames)))

    def heads(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Logits from stem features (B, C, h, w)."""
        return self.head_logits(self.trunk(features))

    def head_logits(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Logits from the pooled trunk output (B, feature_dim)."""
        b, bins = z.shape[0], self.cfg.bins
        out = self.task_out(self.tasks(z).unsqueeze(-1)).view(b, N_TASKS, bins.n_steer + bins.n_speed)
        meta = self.meta(z) if self.training else self.meta(z) + self.meta_offset
        return meta, out[..., : bins.n_steer], out[..., bins.n_steer:]

    def forward(self, frames: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return self.heads(self.stem_features(frames))

    def train(self, mode: bool = True) -> HierarchicalPolicy:
        super().train(mode)
        self.stem.eval()  # frozen: batch-norm statistics stay as loaded
        return self


@torch.no_grad()
def act(model: HierarchicalPolicy, frame, decode: str = "peak", subtask: SubTask | None = None) -> PolicyOutput:
    """Run the policy on one centre-camera frame (H, W, ``cfg.input_channels``) uint8 (with
    ``motion_gap``, the current image and the earlier one; see ``runtime.FrameHistory``): mu picks
    g, pi_g gives the action (decoded by ``decode``: "peak", "argmax" or "expected", see
    :mod:`crowdpilot.policy.actions`). With ``subtask``, that sub-task's head acts whatever mu says
    (``subtask`` in the output stays mu's)."""
    model.eval()
    meta, steer, speed = model(torch.as_tensor(frame).unsqueeze(0))
    return decide(meta[0].softmax(-1).numpy(), steer[0].softmax(-1).numpy(), speed[0].softmax(-1).numpy(),
                  model.cfg.bins, decode, subtask)
