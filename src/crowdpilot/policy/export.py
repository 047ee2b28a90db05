"""Deployment export: the policy as an ONNX model for ONNX Runtime (the robot's Jetson or a CPU).

The exported graph takes raw centre-camera frames, uint8 (B, H, W, 3) (with ``motion_gap``,
(B, H, W, 6): the current image and the earlier one, as ``runtime.FrameHistory`` joins them), and
returns the three probability tensors: meta (B, 4), steer (B, 4, n_steer), speed (B, 4, n_speed);
decoding (choose g, then the action) stays in Python, as in :func:`crowdpilot.policy.model.act`.
The batch size B is free (exports before 2026-12-18 fixed it at 1; they still run, a frame at a
time): the robot runs B = 1, the evaluation's side-by-side attempts B > 1, and ONNX Runtime gives
each frame of a batch the same bytes as alone (tested), so batching changes no result.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch
from torch import nn

from crowdpilot.policy.model import HierarchicalPolicy
from crowdpilot.policy.onnx import onnx_session, write_policy_metadata  # noqa: F401  (onnx_session re-exported)


class _Probabilities(nn.Module):
    def __init__(self, model: HierarchicalPolicy):
        super().__init__()
        self.model = model

    def forward(self, frames: torch.Tensor):
        meta, steer, speed = self.model(frames)
        return meta.softmax(-1), steer.softmax(-1), speed.softmax(-1)


def export_onnx(model: HierarchicalPolicy, path: str | Path) -> Path:
    """Write ``model`` as ONNX (``torch.onnx.export(dynamo=True)``) to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    model.eval()
    cfg = model.cfg
    example = torch.zeros(2, cfg.image_height, cfg.image_width, cfg.input_channels, dtype=torch.uint8)
    program = torch.onnx.export(_Probabilities(model).eval(), (example,), dynamo=True, input_names=["frames"],
                                output_names=["meta", "steer", "speed"], verbose=False,
                                dynamic_shapes={"frames": {0: torch.export.Dim("batch", min=1, max=1024)}})
    program.save(str(path))
    write_policy_metadata(path, cfg)
    return path


def onnx_probabilities(session, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    meta, steer, speed = session.run(None, {"frames": frame[None]})
    return meta, steer, speed


def onnx_for(checkpoint: str | Path) -> Path:
    """The ONNX export of a checkpoint file, ``<checkpoint>.onnx``, (re)written when missing or older."""
    from crowdpilot.policy.checkpoint import load_checkpoint

    checkpoint = Path(checkpoint)
    path = checkpoint.with_suffix(checkpoint.suffix + ".onnx")
    if not path.exists() or path.stat().st_mtime_ns < checkpoint.stat().st_mtime_ns:
        tmp = path.with_suffix(f".{os.getpid()}.onnx.tmp")  # parallel exporters never share a file
        export_onnx(load_checkpoint(checkpoint)[0], tmp)
        tmp.replace(path)
    return path
