"""The drive loop shared by the simulator and (later) the robot.

Each step: the world gives an observation; the learner (if any) proposes a sub-task and an action;
the expert answers (see :mod:`crowdpilot.expert.contract`); the arbiter decides who drives and the
executed action goes to the world; every step is handed to ``on_tick`` (a recorder) as a :class:`Tick`.

The expert is one of two kinds:

- **privileged** (the scripted expert): it gives ``mu*`` and its own action on every step and,
  while the learner drives, its takeover gate is asked;
- **intervening** (a person): it is polled after the learner, shown the frame and the learner's
  decision (:class:`~crowdpilot.expert.contract.ExpertView`), and drives exactly while its
  :class:`~crowdpilot.expert.contract.ExpertInput` says it holds control. The first step it holds
  is the intervention. ``mu*`` is known only on steps where it names a sub-task (``None`` in the
  tick otherwise), and its action only while it holds control. While collecting
  (``assist_subtask``) the learner acts with the head of the sub-task named at the step before (a
  person answers after seeing the step's decision). ``takeover="restart"`` ends the episode when it
  hands back (the step it lets go is not recorded); ``"return"`` lets the learner drive on from
  there. A person's override is never switched off (``gate`` does not apply), and ``beta`` needs
  the expert's action on every step, so it is refused.

Choices, as Algorithm 2 leaves them open:

- when the meta-controller disagrees with ``mu*``, the tick is marked for D_h and, while
  collecting (``assist_subtask``), the step's action comes from the head of ``mu*`` (the
  expert's sub-task is used); in evaluation (``assist_subtask=False``) the policy acts with the
  sub-task its own meta-controller chose, as on the road, and the gate judges the result;
- ``takeover="restart"`` (the paper's "go to line 3"): after the expert's corrective action the
  episode ends; ``"return"``: the expert keeps control for ``correction_s`` and hands back.

The baselines are settings of the same loop: ``gate=False`` lets nobody take over (DAgger, where
the expert only labels), ``beta`` executes the expert's action instead of the learner's on each
step with that probability (DAgger's mixture policy, Ross et al. 2011; drawn from the episode seed,
and such steps are recorded as driven by the expert, not as interventions).
"""

from __future__ import annotations

from collections.abc import Callable, Generator, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol, Union

import numpy as np

from crowdpilot import seeds
from crowdpilot.config import require
from crowdpilot.expert.contract import ExpertView, InterveningExpert, is_intervening
from crowdpilot.labels import Driver, SubTask
from crowdpilot.policy.decision import PolicyOutput

if TYPE_CHECKING:  # the simulator's expert: the car's light install has no simulator
    from crowdpilot.expert.scripted import ScriptedExpert


@dataclass(frozen=True)
class DriveConfig:
    takeover: str = "restart"
    correction_s: float = 1.0
    gate: bool = True  # the expert may take over
    beta: float = 0.0  # per-step probability that the expert's action is executed (DAgger's mixture)
    assist_subtask: bool = True  # act with mu*'s head where mu disagrees (collection); False: mu's own

    def __post_init__(self) -> None:
        require(self.takeover in ("restart", "return"), "drive.takeover", self.takeover, "restart or return")
        require(self.correction_s > 0, "drive.correction_s", self.correction_s, "must be positive")
        require(0.0 <= self.beta <= 1.0, "drive.beta", self.beta, "within 0..1")


@dataclass(frozen=True)
class Tick:
    """One step as a recorder sees it (actions are (steering_deg, speed_mps)). With an intervening
    expert ``subtask_expert`` is the sub-task it named (``None``: it named none) and
    ``expert_action`` its action while it holds control (``None`` otherwise)."""

    index: int
    obs: dict[str, Any]
    info: dict[str, Any]
    subtask_expert: SubTask | None
    expert_action: tuple[float, float] | None
    learner: PolicyOutput | None  # mu's choice, and the action of the head that acted
    executed: tuple[float, float]
    driver: Driver
    intervention: bool  # the expert took over at this step
    meta_disagrees: bool


# learner(centre frame, mu* or None) -> PolicyOutput; one with a reset() has it called before each episode
Learner = Callable[[Any, SubTask | None], PolicyOutput]


# what the loop asks the learner each step: the centre frame, and mu* when collecting (assisted) else None
Query = tuple[Any, SubTask | None]


Expert = Union["ScriptedExpert", InterveningExpert]


def drive_steps(env, seed: int, expert: Expert, learner_drives: bool = True,
                cfg: DriveConfig = DriveConfig(), on_tick: Callable[[Tick], None] | None = None,
                options: dict | None = None) -> Generator[Query, PolicyOutput, dict]:
    """One episode as a generator: it yields each :data:`Query` the learner must answer and is sent
    the learner's :class:`PolicyOutput`; its return value is :func:`drive_episode`'s. Without
    ``learner_drives`` (the expert alone) it asks nothing. Several episodes run this way side by
    side (:func:`drive_side_by_side`) let one batched forward pass answer them all."""
    intervening = is_intervening(expert)
    if intervening and not learner_drives:
        raise ValueError("an intervening expert takes over from a learner: drive with one (learner_drives)")
    if intervening and cfg.beta > 0:
        raise ValueError(f"drive.beta={cfg.beta}: the mixture needs the expert's action on every step, "
                         "which an intervening expert does not give")
    expert.reset()
    obs, info = env.reset(seed=seed, options=options)
    driver = Driver.LEARNER if learner_drives else Driver.EXPERT
    expert_until = -1.0
    reasons: list[str] = []
    index = 0
    mixture = seeds.mixture(seed)
    named: SubTask | None = None  # what the intervening expert named at the step before
    last_action: tuple[float, float] | None = None
    while True:
        if intervening:
            mu_star, expert_action = named, None  # this step's are known once it has answered
        else:
            state = info["state"]
            mu_star = info["subtask"]
            expert_action = expert.act(state)
        out, disagrees, intervention = None, False, False
        if learner_drives:
            # one forward pass: mu's choice, and the action of mu*'s head (mu's own when they agree)
            # or, unassisted, of the head mu chose
            # the centre frame (None from a world that renders nothing, for a learner that reads its state)
            out = yield obs.get("center"), (mu_star if cfg.assist_subtask else None)
        if intervening:
            said = expert.poll(ExpertView(index, obs, out, driver, last_action))
            mu_star, expert_action, named = said.subtask, said.action, said.subtask
            if driver is Driver.EXPERT and not said.holding:  # handed back
                if cfg.takeover == "restart":  # the step it lets go of is not driven
                    return dict(info, interventions=len(reasons), ended_by_takeover=True, takeover_reasons=reasons)
                driver = Driver.LEARNER
            if driver is Driver.LEARNER and said.holding:
                driver, intervention = Driver.EXPERT, True
                reasons.append(said.reason or "the expert took over")
        elif driver is Driver.LEARNER and cfg.gate:
            verdict = expert.takeover(state, (out.steer_deg, out.speed_mps), expert_action)
            if verdict.fire:
                driver, intervention, expert_until = Driver.EXPERT, True, state.t_s + cfg.correction_s
                reasons.append(verdict.reason)
        if out is not None:
            disagrees = mu_star is not None and out.subtask != mu_star
        step_driver = driver
        if driver is Driver.LEARNER and cfg.beta > 0 and mixture.random() < cfg.beta:
            step_driver = Driver.EXPERT
        executed = expert_action if step_driver is Driver.EXPERT else (out.steer_deg, out.speed_mps)
        if on_tick:
            on_tick(Tick(index, obs, info, mu_star, expert_action, out, executed, step_driver, intervention,
                         disagrees))
        obs, _, terminated, truncated, info = env.step(executed)
        index += 1
        last_action = executed
        # an intervening expert's episode under "restart" ends when it hands back (above)
        restart = intervention and cfg.takeover == "restart" and not intervening
        if restart or terminated or truncated:
            return dict(info, interventions=len(reasons), ended_by_takeover=restart, takeover_reasons=reasons)
        if not intervening and driver is Driver.EXPERT and learner_drives and info["state"].t_s >= expert_until:
            driver = Driver.LEARNER
            expert.reset()


def drive_episode(env, seed: int, expert: Expert, learner: Learner | None = None,
                  cfg: DriveConfig = DriveConfig(), on_tick: Callable[[Tick], None] | None = None,
                  options: dict | None = None) -> dict:
    """Run one episode; returns the final info, with ``interventions``, ``ended_by_takeover`` and
    ``takeover_reasons`` (the gate's, or the intervening expert's, reason for each intervention, in order)."""
    return answer_steps(drive_steps(env, seed, expert, learner is not None, cfg, on_tick, options), learner)


def answer_steps(steps: Generator[Query, PolicyOutput, dict], learner: Learner | None) -> dict:
    """Run an episode generator (:func:`drive_steps`, or one that yields from it) to its end with
    ``learner`` answering each query; returns its value. A learner with ``reset()`` is reset first
    (one that keeps earlier frames, ``policy.runtime.FrameHistory``, starts afresh)."""
    if hasattr(learner, "reset"):
        learner.reset()
    try:
        query = next(steps)
        while True:
            query = steps.send(learner(*query))
    except StopIteration as end:
        return end.value


class BatchLearner(Protocol):
    """A learner that answers several episodes' queries in one forward pass (``policy.runtime``'s
    and ``policy.export``'s policies): ``decide_batch(inputs, subtasks)`` with the inputs stacked
    (B, H, W, C) uint8, each frame already joined with its earlier one by that episode's
    ``FrameHistory(motion_gap)``."""

    motion_gap: int

    def decide_batch(self, inputs: np.ndarray, subtasks: Sequence[SubTask | None]) -> list[PolicyOutput]: ...


def drive_side_by_side(episodes: Sequence[Generator[Query, PolicyOutput, dict]], learner: BatchLearner) -> list[dict]:
    """Run :func:`drive_steps` episodes in lockstep, each step's queries of those still running
    answered by one ``learner.decide_batch``; returns their final infos in order. Each episode has
    its own env and frame history, so it ends as it would alone, and with a learner whose batched
    answers equal its single ones (ONNX Runtime's, tested) so does every step."""
    from crowdpilot.policy.onnx import FrameHistory

    finals: dict[int, dict] = {}
    histories = [FrameHistory(learner.motion_gap) for _ in episodes]
    queries: dict[int, Query] = {}
    for i, steps in enumerate(episodes):
        try:
            queries[i] = next(steps)
        except StopIteration as end:
            finals[i] = end.value
    while queries:
        running = sorted(queries)
        inputs = np.stack([histories[i](queries[i][0]) for i in running])
        answers = learner.decide_batch(inputs, [queries[i][1] for i in running])
        for i, answer in zip(running, answers, strict=True):
            try:
                queries[i] = episodes[i].send(answer)
            except StopIteration as end:
                finals[i] = end.value
                del queries[i]
    return [finals[i] for i in range(len(episodes))]
