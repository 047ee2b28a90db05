"""Policy checkpoints: weights with everything needed to use them correctly.

A checkpoint (``torch.save`` of plain tensors, numbers and strings, loaded with
``weights_only=True``: no pickled code) holds ``checkpoint_version``, the full
:class:`~crowdpilot.policy.model.PolicyConfig` (backbone, image size and crop, action bins), the
weights, the fingerprint of the dataset it was trained on, and a free ``training`` record (epochs,
losses). :func:`check_compatible` refuses to use it with another image size, crop or bins.

Checkpoints are written atomically (:func:`crowdpilot.data.files.write_atomically`: a temporary file in the same folder,
flushed, then ``os.replace``), so a crash or a full disk leaves the old file or the new one, never
half of one; :func:`check_output_file` lets a command refuse a bad output path before long work.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from crowdpilot import __version__
from crowdpilot.config import from_mapping
from crowdpilot.data.files import write_atomically
from crowdpilot.errors import CheckpointError, ConfigError, OutputError
from crowdpilot.policy.actions import ActionBins
from crowdpilot.policy.model import HierarchicalPolicy, PolicyConfig

CHECKPOINT_VERSION = 1


def check_output_file(path: str | Path, flag: str = "--out", inputs: Sequence[str | Path] = ()) -> Path:
    """OutputError (one line naming ``path``) unless a file can be written at ``path``: its folder
    exists and takes a new file (tried with an empty one), ``path`` is no folder and none of
    ``inputs``. Run before long work, so a bad path fails at once, not after an epoch."""
    path = Path(path)
    for source in inputs:
        if path.exists() and Path(source).exists() and os.path.samefile(path, source):
            raise OutputError(f"{flag} {path}: is the input {source} itself; write to another file")
    if path.is_dir():
        raise OutputError(f"{flag} {path}: is a folder; give a file name")
    parent = path.parent
    if not parent.exists():
        raise OutputError(f"{flag} {path}: folder {parent} does not exist")
    if not parent.is_dir():
        raise OutputError(f"{flag} {path}: {parent} is not a folder")
    try:
        with tempfile.NamedTemporaryFile(dir=parent, prefix=f".{path.name}.probe-"):
            pass
    except OSError as exc:
        raise OutputError(f"{flag} {path}: cannot write in {parent} ({exc.strerror or exc})") from None
    return path


def save_checkpoint(path: str | Path, model: HierarchicalPolicy, dataset_fingerprint: str | None = None,
                    training: dict[str, Any] | None = None, optimizer: dict | None = None) -> Path:
    """Write atomically (:func:`write_atomically`), so a crash never leaves half a checkpoint."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "checkpoint_version": CHECKPOINT_VERSION,
        "crowdpilot_version": __version__,
        "config": dataclasses.asdict(model.cfg),
        "state_dict": model.state_dict(),
        "dataset_fingerprint": dataset_fingerprint,
        "training": training or {},
        "optimizer": optimizer,
    }
    return write_atomically(path, lambda tmp: torch.save(payload, tmp))


def copy_checkpoint(source: str | Path, path: str | Path) -> Path:
    """Copy a checkpoint file to ``path`` atomically (a resumed run never finds half a copy)."""
    return write_atomically(path, lambda tmp: shutil.copyfile(source, tmp))


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    if path.is_dir():
        raise CheckpointError(f"{path}: is a folder, not a checkpoint file (a run keeps its policies in "
                              "files such as bc.pt and dagger/policy-001.pt)")
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure means "not ours"
        raise CheckpointError(f"{path}: not a crowdpilot checkpoint ({type(exc).__name__})") from None
    if not isinstance(payload, dict) or "checkpoint_version" not in payload:
        raise CheckpointError(f"{path}: not a crowdpilot checkpoint (no checkpoint_version)")
    if payload["checkpoint_version"] != CHECKPOINT_VERSION:
        raise CheckpointError(f"{path}: checkpoint_version={payload['checkpoint_version']!r}, "
                              f"this crowdpilot reads {CHECKPOINT_VERSION}")
    return payload


def load_checkpoint(path: str | Path) -> tuple[HierarchicalPolicy, dict[str, Any]]:
    """The model, ready for inference, and the checkpoint's other contents."""
    payload = read_checkpoint(path)
    cfg = policy_config(payload, path)
    model = HierarchicalPolicy(dataclasses.replace(cfg, weights=None))  # the weights come from the file
    load_weights(model, payload["state_dict"])
    model.eval()
    return model, payload


def load_weights(model: HierarchicalPolicy, state_dict: dict[str, torch.Tensor]) -> None:
    """``model.load_state_dict``; a checkpoint from before the meta-controller's prior correction
    (no ``meta_offset``) loads with none."""
    state = dict(state_dict)
    state.setdefault("meta_offset", torch.zeros_like(model.meta_offset))
    model.load_state_dict(state)


def policy_config(payload: dict[str, Any], path: str | Path = "") -> PolicyConfig:
    try:
        return from_mapping(PolicyConfig, payload["config"], source=f"{path} config")
    except ConfigError as exc:
        raise CheckpointError(str(exc)) from None


def check_compatible(cfg: PolicyConfig, image_height: int, image_width: int, bins: ActionBins | None = None,
                     source: str = "checkpoint") -> None:
    """Refuse a checkpoint for images or bins other than those it was trained with."""
    if (cfg.image_height, cfg.image_width) != (image_height, image_width):
        raise CheckpointError(f"{source}: trained on {cfg.image_width}x{cfg.image_height} images, "
                              f"given {image_width}x{image_height}")
    if bins is not None and bins != cfg.bins:
        for f in dataclasses.fields(ActionBins):
            mine, theirs = getattr(cfg.bins, f.name), getattr(bins, f.name)
            if mine != theirs:
                raise CheckpointError(f"{source}: bins.{f.name}={mine} in the checkpoint, {theirs} asked for")
