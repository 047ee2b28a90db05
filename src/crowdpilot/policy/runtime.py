"""How a checkpoint runs for inference: one centre frame in, one :class:`PolicyOutput` out.

Four runtimes, named in configs as ``inference``:

- ``"onnx"``: the exported graph under ONNX Runtime (:mod:`crowdpilot.policy.export`), the
  deployment path and the rollouts' default;
- ``"torch"``: eager PyTorch in float32, the reference every other runtime is checked against;
- ``"torch-bf16"``: eager PyTorch for a CPU with bfloat16 units (AVX512-BF16, AMX): batch norm
  folded into the convolutions, which run as oneDNN modules with prepacked bfloat16 weights
  (under plain bf16 autocast, preparing the weights on every call took most of a batch-1 call);
  the input normalisation, pooling and heads stay float32; probabilities stay within ~1e-2 of
  ``"torch"``. Refused with a clear message on a CPU without bfloat16 support;
- ``"torch-compile"``: the float32 model through ``torch.compile`` (TorchInductor, weights frozen)
  under bfloat16 autocast where the CPU has bfloat16 units (else float32); the first call
  compiles (about half a minute here), so it suits a long-running process (the robot), not short
  rollout workers.
"""

from __future__ import annotations

import copy
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from crowdpilot.errors import ConfigError
from crowdpilot.policy.export import onnx_for
from crowdpilot.policy.model import HierarchicalPolicy, decide
from crowdpilot.policy.onnx import FrameHistory, OnnxPolicy  # noqa: F401  (re-exported: their home before)

INFERENCE = ("onnx", "torch", "torch-bf16", "torch-compile")


def _prepacked(body: nn.Sequential) -> nn.Module:
    """A copy of ``body`` (a sequence of fx-traceable stages) with batch norm folded into the
    convolutions and their weights prepacked for oneDNN in bfloat16; takes and gives MKL-DNN tensors."""
    from torch.fx.experimental.optimization import fuse
    from torch.utils import mkldnn

    with warnings.catch_warnings():  # torch.utils.mkldnn's modules are TorchScript (deprecated in 2.14)
        warnings.simplefilter("ignore", FutureWarning)
        return mkldnn.to_mkldnn(nn.Sequential(*(fuse(copy.deepcopy(m).eval(), inplace=True) for m in body)),
                                torch.bfloat16)


class PrepackedStem(nn.Module):
    """The frozen stem alone, prepacked as in ``torch-bf16``: uint8 (B, H, W, C) frames to float32
    features as ``model.stem_features`` gives them, what caching runs over every training sample
    (1.7x the stem under bf16 autocast here). Build it with :func:`prepacked_stem`; it reads the
    stem's weights once, when built."""

    def __init__(self, model: HierarchicalPolicy):
        super().__init__()
        self.preprocess, self.join_images = model.preprocess, model.join_images
        self.stem = _prepacked(nn.Sequential(model.stem))

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        return self.join_images(self.stem(self.preprocess(frames).to_mkldnn(torch.bfloat16)).to_dense().float())


def cpu_has_bf16() -> bool:
    """Whether this CPU computes bfloat16 in hardware (AVX512-BF16 or AMX). Elsewhere bfloat16 is
    emulated and slower than float32 (BENCHMARKS.md), so training and caching fall back to float32;
    oneDNN's own check says yes on AVX512 CPUs without BF16, hence the CPU's capabilities first."""
    caps = torch.cpu.get_capabilities() if hasattr(torch.cpu, "get_capabilities") else None
    if caps is not None and not (caps.get("avx512_bf16") or caps.get("amx_bf16")):
        return False
    return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())


def prepacked_stem(model: HierarchicalPolicy) -> PrepackedStem | None:
    """:class:`PrepackedStem` of ``model``, or None on a CPU without bfloat16 units or for a stem
    these modules cannot run (the caller then uses bf16 autocast, or float32 without bfloat16 units)."""
    if not cpu_has_bf16():
        return None
    try:
        stem = PrepackedStem(model)
        with torch.no_grad():
            stem(torch.zeros(1, model.cfg.image_height, model.cfg.image_width, model.cfg.input_channels,
                             dtype=torch.uint8))
    except (RuntimeError, torch.fx.proxy.TraceError):
        return None
    return stem


class _Bf16Graph(nn.Module):
    """The policy's convolutions as oneDNN (MKL-DNN) modules with folded batch norm and prepacked
    bfloat16 weights (``torch.utils.mkldnn``); pooling and the small heads stay float32."""

    def __init__(self, model: HierarchicalPolicy):
        super().__init__()
        if not cpu_has_bf16():
            raise ConfigError("runtime torch-bf16 needs a CPU with bfloat16 support (AVX512-BF16 or AMX), "
                              "which this one lacks; use torch or onnx")
        model = copy.deepcopy(model).eval()
        self.model = model
        body = nn.Sequential(*(m for m in model.trunk if not isinstance(m, nn.AdaptiveAvgPool2d | nn.Flatten)))
        # with motion_gap the images' features are joined between the stem and the trunk
        self.stem = _prepacked(nn.Sequential(model.stem)) if model.cfg.motion_gap else None
        self.convs = _prepacked(nn.Sequential(body) if model.cfg.motion_gap else nn.Sequential(model.stem, body))
        model.stem, model.trunk = nn.Identity(), nn.Identity()  # kept: preprocess and the heads
        try:
            with torch.no_grad():
                self(torch.zeros(1, model.cfg.image_height, model.cfg.image_width, model.cfg.input_channels,
                                 dtype=torch.uint8))
        except RuntimeError as exc:
            raise ValueError(f"runtime torch-bf16 cannot run backbone {model.cfg.backbone!r} "
                             f"({str(exc).splitlines()[0]}); use torch or onnx") from None

    def forward(self, frames: torch.Tensor):
        x = self.model.preprocess(frames).to_mkldnn(torch.bfloat16)
        if self.stem is not None:
            x = self.model.join_images(self.stem(x).to_dense()).to_mkldnn(torch.bfloat16)
        z = self.convs(x).to_dense().float().mean((2, 3))  # the trunk's global average pool
        return self.model.head_logits(z)


class TorchPolicy:
    """A checkpoint's model under PyTorch, called like the drive loop's learner:
    ``policy(frame, subtask) -> PolicyOutput`` with one camera frame (H, W, 3), keeping the earlier
    ones a ``motion_gap`` policy needs (:meth:`reset` between episodes); ``probabilities(frames)``
    gives the three distributions for a uint8 (B, H, W, ``input_channels``) batch."""

    def __init__(self, model: HierarchicalPolicy, runtime: str = "torch", decode: str = "peak"):
        if runtime not in INFERENCE[1:]:
            raise ValueError(f"unknown PyTorch runtime {runtime!r} (known: {', '.join(INFERENCE[1:])})")
        model = model.eval()
        self.bins, self.decode, self.runtime = model.cfg.bins, decode, runtime
        self.motion_gap = model.cfg.motion_gap
        self.history = FrameHistory(model.cfg.motion_gap)
        self.autocast = runtime == "torch-compile" and cpu_has_bf16()
        if runtime == "torch-bf16":
            self.graph: nn.Module = _Bf16Graph(model)
        elif runtime == "torch-compile":
            import torch._inductor.config as inductor

            # weights as constants of the compiled graph; set process-wide, because passing
            # options={"freezing": True} to torch.compile measured 14 ms here instead of 3.1 ms
            inductor.freezing = True
            self.graph = torch.compile(model)
        else:
            self.graph = model

    @torch.inference_mode()
    def probabilities(self, frames: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.autocast):
            meta, steer, speed = self.graph(frames)
        return meta.float().softmax(-1), steer.float().softmax(-1), speed.float().softmax(-1)

    def reset(self) -> None:
        self.history.reset()

    def __call__(self, frame: np.ndarray, subtask=None):
        return self.decide_batch(self.history(frame)[None], [subtask])[0]

    def decide_batch(self, inputs: np.ndarray, subtasks) -> list:
        """Decisions for a stack of inputs (B, H, W, C) uint8 (frames joined with their earlier ones
        already); a batch may differ from single frames in the last bits (oneDNN picks kernels by
        batch size), unlike ONNX Runtime's."""
        meta, steer, speed = self.probabilities(torch.as_tensor(np.ascontiguousarray(inputs)))
        return [decide(meta[i].numpy(), steer[i].numpy(), speed[i].numpy(), self.bins, self.decode, g)
                for i, g in enumerate(subtasks)]


def load_driver(checkpoint: str | Path, inference: str = "onnx"):
    """(learner, policy config) of a checkpoint for the drive loop, run by ``inference`` (one of
    :data:`INFERENCE`); ONNX Runtime gets one thread and the export is written when missing."""
    from crowdpilot.policy.checkpoint import load_checkpoint, policy_config, read_checkpoint

    if inference == "onnx":
        cfg = policy_config(read_checkpoint(checkpoint), checkpoint)
        return OnnxPolicy(onnx_for(checkpoint), cfg.bins, motion_gap=cfg.motion_gap), cfg
    model = load_checkpoint(checkpoint)[0]
    return TorchPolicy(model, inference), model.cfg
