"""DAgger's configuration: Algorithm 2's parameters, the method run through them
(:mod:`crowdpilot.learning.methods`) and the per-iteration budget; used by the collection
(:mod:`crowdpilot.learning.rollouts`) and the loop (:mod:`crowdpilot.learning.dagger`)."""

from __future__ import annotations

from dataclasses import dataclass, field

from crowdpilot.config import require
from crowdpilot.learning.backtrack import WEIGHTS
from crowdpilot.learning.bc import TrainConfig
from crowdpilot.learning.methods import METHODS, MethodSettings, get_method
from crowdpilot.policy.runtime import INFERENCE
from crowdpilot.sim.car import CarConfig
from crowdpilot.sim.scenarios import Scenario

FINE_TUNE_FROM = ("previous", "warm_start", "scratch")
SHARE_BY = ("weight", "draw")


@dataclass(frozen=True)
class DaggerConfig:
    """Algorithm 2's parameters, the method run through them and the per-iteration budget."""

    method: str = "lfi"
    iterations: int = 5
    episodes_per_iteration: int = 10
    # > 0: each iteration drives this long (s, frames at the car's dt) instead of a number of
    # episodes: episodes in seed order until the stored frames reach it, the last cut there, so a
    # policy that drives longer before a takeover is not given more frames to make mistakes on;
    # episodes_per_iteration is then unused (episodes are drawn until the budget is met)
    seconds_per_iteration: float = 0.0
    # every iteration drives iteration 1's episodes (seeds: the same roads, people and scenarios), as
    # the robot re-drove its training roads; then data added per iteration compares policies on the
    # same situations (with fresh seeds it mostly measured the situations drawn, see docs/experiments.md)
    same_situations: bool = False
    # what each iteration fine-tunes: "previous" (the last policy), "warm_start" (the behaviour-
    # cloning policy, on everything gathered so far, as DAgger trains each policy on the aggregate)
    # or "scratch" (the trainable layers drawn afresh from train.seed, the frozen stem kept: each
    # policy trained the way behaviour cloning was, on the aggregate, when train is bc's)
    fine_tune_from: str = "previous"
    backtrack_length: int = 10  # L, steps (1 s at 10 Hz)
    weight: str = "linear"
    takeover: str = "restart"
    correction_s: float = 1.0  # seconds the expert keeps control under takeover "return"
    dagger_beta0: float = 0.5
    dagger_beta_decay: float = 0.5
    sirius_steps: int = 15
    sirius_weight: float = 0.2
    label_budget: tuple[int, ...] = ()  # bc: expert-labelled frames to add in iteration 1, 2, ...
    inference: str = "onnx"  # the learner's runtime while collecting (crowdpilot.policy.runtime)
    interactive_share: float = 0.0  # least share of the training weight for the method's own data (0: plain merge)
    # how the own data get that share: "weight" (their loss weights raised, every sample drawn
    # equally) or "draw" (drawn that often, with replacement, their weights unchanged; see _draws)
    share_by: str = "weight"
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
        require(self.fine_tune_from in FINE_TUNE_FROM, "dagger.fine_tune_from", self.fine_tune_from,
                f"one of {', '.join(FINE_TUNE_FROM)}")
        require(self.backtrack_length >= 1, "dagger.backtrack_length", self.backtrack_length, "at least 1")
        require(len(self.scenarios) >= 1, "dagger.scenarios", self.scenarios, "name at least one scenario")
        require(self.weight in WEIGHTS, "dagger.weight", self.weight, f"one of {', '.join(WEIGHTS)}")
        require(0.0 <= self.interactive_share < 1.0, "dagger.interactive_share", self.interactive_share,
                "within 0..1 (1 excluded)")
        require(0.0 <= self.meta_agreements <= 1.0, "dagger.meta_agreements", self.meta_agreements, "within 0..1")
        require(self.share_by in SHARE_BY, "dagger.share_by", self.share_by, f"one of {', '.join(SHARE_BY)}")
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
