"""The exported policy under ONNX Runtime, torch-free: what the car runs from its light install.

An export (:func:`crowdpilot.policy.export.export_onnx`) carries the policy's config in the ONNX
file's metadata (key ``crowdpilot.policy``, JSON: the checkpoint's ``PolicyConfig``), so the car
needs the ``.onnx`` file alone: :func:`load_onnx_policy` reads the bins, the image size and
``motion_gap`` from it, without PyTorch.
"""

from __future__ import annotations

import collections
import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np

from crowdpilot.config import from_mapping
from crowdpilot.errors import CheckpointError, ConfigError
from crowdpilot.policy.actions import ActionBins
from crowdpilot.policy.decision import decide

METADATA_KEY = "crowdpilot.policy"


def onnx_session(path: str | Path, threads: int = 2):
    """An ONNX Runtime CPU session with ``threads`` intra-op threads."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])


def write_policy_metadata(path: str | Path, cfg: Any) -> None:
    """Put ``cfg`` (a PolicyConfig) into the ONNX file's metadata (needs the ``onnx`` package: export time)."""
    import onnx

    model = onnx.load(str(path), load_external_data=False)
    del model.metadata_props[:]
    entry = model.metadata_props.add()
    entry.key, entry.value = METADATA_KEY, json.dumps(dataclasses.asdict(cfg))
    onnx.save(model, str(path))


@dataclasses.dataclass(frozen=True)
class OnnxPolicyInfo:
    """What the car needs of an export's PolicyConfig (its full config is ``config``)."""

    bins: ActionBins
    image_height: int
    image_width: int
    motion_gap: int
    config: dict[str, Any]


def policy_metadata(session, path: str | Path) -> OnnxPolicyInfo:
    """The policy config an export carries; CheckpointError naming the file when it has none."""
    raw = session.get_modelmeta().custom_metadata_map.get(METADATA_KEY)
    if raw is None:
        raise CheckpointError(f"{path}: no crowdpilot policy config in the ONNX file's metadata (exported by an "
                              "older crowdpilot?): export it again with `crowdpilot export CHECKPOINT --out FILE`")
    try:
        cfg = json.loads(raw)
        bins = from_mapping(ActionBins, cfg["bins"], source=f"{path} metadata")
        return OnnxPolicyInfo(bins, int(cfg["image_height"]), int(cfg["image_width"]), int(cfg.get("motion_gap", 0)),
                              cfg)
    except (ValueError, KeyError, TypeError, ConfigError) as exc:
        raise CheckpointError(f"{path}: the policy config in its metadata is damaged ({exc})") from None


class FrameHistory:
    """The input of a policy that also sees an earlier image (``PolicyConfig.motion_gap``): each
    camera frame (H, W, 3) pushed in comes out beside the one pushed ``gap`` calls before, as
    (H, W, 6); until there is one, beside the episode's first. ``gap`` 0 passes frames through.
    :meth:`reset` at the start of every episode (the drive loop calls the learner's ``reset``)."""

    def __init__(self, gap: int):
        self.gap = gap
        self.frames: collections.deque = collections.deque(maxlen=gap + 1)

    def reset(self) -> None:
        self.frames.clear()

    def __call__(self, frame: np.ndarray) -> np.ndarray:
        if not self.gap:
            return frame
        self.frames.append(frame)
        return np.concatenate([frame, self.frames[0]], axis=-1)


class OnnxPolicy:
    """The exported policy under ONNX Runtime, called like the drive loop's learner:
    ``policy(frame, subtask) -> PolicyOutput`` with one camera frame (H, W, 3) (the deployment path;
    ~2-3x faster than eager PyTorch); a ``motion_gap`` policy keeps the earlier frames it needs
    (:meth:`reset` between episodes)."""

    def __init__(self, path: str | Path, bins, threads: int = 1, decode: str = "peak", motion_gap: int = 0,
                 session=None):
        self.session = session if session is not None else onnx_session(path, threads)
        self.bins, self.decode, self.motion_gap = bins, decode, motion_gap
        self.history = FrameHistory(motion_gap)
        self._one_at_a_time = self.session.get_inputs()[0].shape[0] == 1  # an export with the batch fixed at 1

    def reset(self) -> None:
        self.history.reset()

    def __call__(self, frame: np.ndarray, subtask=None):
        return self.decide_batch(self.history(frame)[None], [subtask])[0]

    def decide_batch(self, inputs: np.ndarray, subtasks) -> list:
        """Decisions for a stack of inputs (B, H, W, C) uint8 (frames joined with their earlier ones
        already), ``subtasks[i]`` acting for frame i as ``subtask`` does in ``__call__``."""
        inputs = np.ascontiguousarray(inputs)
        if self._one_at_a_time:
            parts = [self.session.run(None, {"frames": inputs[i:i + 1]}) for i in range(len(inputs))]
            meta, steer, speed = (np.concatenate([p[k] for p in parts]) for k in range(3))
        else:
            meta, steer, speed = self.session.run(None, {"frames": inputs})
        return [decide(meta[i], steer[i], speed[i], self.bins, self.decode, g) for i, g in enumerate(subtasks)]


def load_onnx_policy(path: str | Path, threads: int = 1, decode: str = "peak") -> tuple[OnnxPolicy, OnnxPolicyInfo]:
    """An export as the drive loop's learner, configured from its own metadata (no PyTorch needed)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such ONNX file")
    try:
        session = onnx_session(path, threads)
    except Exception as exc:  # onnxruntime raises its own types for a file that is not ONNX
        raise CheckpointError(f"{path}: ONNX Runtime cannot load it ({str(exc).splitlines()[0]})") from None
    info = policy_metadata(session, path)
    return OnnxPolicy(path, info.bins, threads, decode, info.motion_gap, session=session), info
