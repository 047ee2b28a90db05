"""One decision of the hierarchical policy from its three distributions: torch-free, so the car's
light install (ONNX Runtime, no PyTorch) decides exactly as training and evaluation do."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crowdpilot.labels import SubTask


@dataclass(frozen=True)
class PolicyOutput:
    """One decision: the meta-controller's sub-task and that sub-task's action, with the
    distributions, so a learn-from-intervention loop can compare both levels with the expert."""

    subtask: SubTask
    steer_deg: float
    speed_mps: float
    meta_probs: tuple[float, ...]
    steer_probs: tuple[float, ...]
    speed_probs: tuple[float, ...]


def decide(meta_probs: np.ndarray, steer_probs: np.ndarray, speed_probs: np.ndarray, bins, decode: str = "peak",
           subtask: SubTask | None = None) -> PolicyOutput:
    """One decision from the three distributions of one frame: meta (4,), steer (4, n_steer) and
    speed (4, n_speed); shared by the PyTorch and the ONNX Runtime policies."""
    from crowdpilot.policy.actions import DECODERS

    chosen = int(np.argmax(meta_probs))
    g = chosen if subtask is None else int(subtask)
    ps, pv = steer_probs[g], speed_probs[g]
    decoder = DECODERS[decode]
    return PolicyOutput(SubTask(chosen), float(decoder(ps[None], bins.steer_centres_deg)[0]),
                        float(decoder(pv[None], bins.speed_centres_mps)[0]), tuple(meta_probs.tolist()),
                        tuple(ps.tolist()), tuple(pv.tolist()))
