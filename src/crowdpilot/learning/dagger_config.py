"""DAgger's configuration: Algorithm 2's parameters, the method run through them
(:mod:`crowdpilot.learning.methods`) and the per-iteration budget; used by the collection
(:mod:`crowdpilot.learning.rollouts`) and the loop (:mod:`crowdpilot.learning.dagger`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

from crowdpilot.config import require
from crowdpilot.learning.backtrack import WEIGHTS
from crowdpilot.learning.bc import TrainConfig
from crowdpilot.learning.methods import METHODS, MethodSettings, get_method
from crowdpilot.policy.runtime import INFERENCE
from crowdpilot.sim.car import CarConfig
from crowdpilot.sim.scenarios import Scenario


@dataclass(frozen=True)
class DaggerConfig:
    """Algorithm 2's parameters, the method run through them and the per-iteration budget. Each
    iteration fine-tunes the last policy (Algorithm 2's pi_i from pi_{i-1}) on everything its method
    has gathered, on fresh situations (iteration i's own seeds)."""

    # toggles tried and retired (docs/experiments.md, "Toggles retired from the configuration"), each
    # with the value that always runs now: a run recorded with it at that value reads as made now
    RETIRED: ClassVar[dict[str, Any]] = {"same_situations": False, "fine_tune_from": "previous",
                                         "share_by": "weight"}

    method: str = "lfi"
    iterations: int = 5
    episodes_per_iteration: int = 10
    # > 0: each iteration drives this long (s, frames at the car's dt) instead of a number of
    # episodes: episodes in seed order until the stored frames reach it, the last cut there, so a
    # policy that drives longer before a takeover is not given more frames to make mistakes on;
    # episodes_per_iteration is then unused (episodes are drawn until the budget is met)
    seconds_per_iteration: float = 0.0
    backtrack_length: int = 10  # L, steps (1 s at 10 Hz); 0: only the intervention frame gets a target
    weight: str = "linear"
    takeover: str = "restart"
    correction_s: float = 1.0  # seconds the expert keeps control under takeover "return"
    dagger_beta0: float = 0.5
    dagger_beta_decay: float = 0.5
    sirius_steps: int = 15
    sirius_weight: float = 0.2
    label_budget: tuple[int, ...] = ()  # bc: expert-labelled frames to add in iteration 1, 2, ...
    inference: str = "onnx"  # the learner's runtime while collecting (crowdpilot.policy.runtime)
    # least share of the training weight for the method's own data, their loss weights raised (every
    # sample drawn equally); 0: plain merge
    interactive_share: float = 0.0
    # weight with which the frames where the learner's meta-controller named mu* (the expert let it
    # drive on) teach it too, beside the disagreements (D_h); 0: D_h alone, Algorithm 2's rule. Taught
    # only its mistakes, at half the loss, the meta-controller got worse on the situations it was
    # corrected on (docs/experiments.md); the frames it got right keep it where it was right
    meta_agreements: float = 0.0
    # least share of each sub-task head's action loss carried by the method's own action targets (the
    # D_g its iterations relabelled; the meta-controller's loss unchanged); 0: plain merge
    action_share: float = 0.0
    # False: the D_h ablation, the iterations' frames teach the meta-controller nothing (it keeps what
    # the demonstrations taught; iterations.json's added_d_h still counts the disagreements D_h would hold)
    teach_meta: bool = True
    scenarios: tuple[str, ...] = tuple(s.value for s in Scenario)
    regions: tuple[str, ...] = ("train",)
    seed: int = 0
    train: TrainConfig = field(default_factory=lambda: TrainConfig(epochs=2))

    def __post_init__(self) -> None:
        require(self.method in METHODS, "dagger.method", self.method, f"one of {', '.join(METHODS)}")
        require(self.iterations >= 1, "dagger.iterations", self.iterations, "at least 1")
        require(self.episodes_per_iteration >= 1, "dagger.episodes_per_iteration", self.episodes_per_iteration,
                "at least 1")
        require(self.seconds_per_iteration >= 0, "dagger.seconds_per_iteration", self.seconds_per_iteration,
                "at least 0 (0: episodes_per_iteration episodes)")
        require(self.backtrack_length >= 0, "dagger.backtrack_length", self.backtrack_length,
                "at least 0 (0: only the intervention frame)")
        require(len(self.scenarios) >= 1, "dagger.scenarios", self.scenarios, "name at least one scenario")
        require(self.weight in WEIGHTS, "dagger.weight", self.weight, f"one of {', '.join(WEIGHTS)}")
        require(0.0 <= self.interactive_share < 1.0, "dagger.interactive_share", self.interactive_share,
                "within 0..1 (1 excluded)")
        require(0.0 <= self.meta_agreements <= 1.0, "dagger.meta_agreements", self.meta_agreements, "within 0..1")
        require(0.0 <= self.action_share < 1.0, "dagger.action_share", self.action_share, "within 0..1 (1 excluded)")
        require(self.inference in INFERENCE, "dagger.inference", self.inference, f"one of {', '.join(INFERENCE)}")
        require(self.sirius_steps >= 1, "dagger.sirius_steps", self.sirius_steps, "at least 1")
        require(0.0 <= self.sirius_weight <= 1.0, "dagger.sirius_weight", self.sirius_weight, "within 0..1")
        require(0.0 <= self.dagger_beta0 <= 1.0, "dagger.dagger_beta0", self.dagger_beta0, "within 0..1")
        require(0.0 <= self.dagger_beta_decay <= 1.0, "dagger.dagger_beta_decay", self.dagger_beta_decay,
                "within 0..1")
        require(self.method != "bc" or len(self.label_budget) >= self.iterations, "dagger.label_budget",
                self.label_budget, f"one frame budget per iteration ({self.iterations}) for method bc")

    @property
    def source(self) -> str:
        return get_method(self.method).source.value

    def settings(self, car: CarConfig = CarConfig()) -> MethodSettings:
        """The methods' settings for driving ``car`` (its limits clip the backtracked targets)."""
        return MethodSettings(backtrack_length=self.backtrack_length, weight=WEIGHTS[self.weight],
                              takeover=self.takeover, correction_s=self.correction_s,
                              dagger_beta0=self.dagger_beta0, dagger_beta_decay=self.dagger_beta_decay,
                              sirius_steps=self.sirius_steps, sirius_weight=self.sirius_weight, car=car)
