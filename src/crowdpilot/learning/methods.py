"""The interactive imitation methods as settings of one drive loop: who drives, who may take over,
and which frames the expert's labels reach.

A method is three choices, nothing more:

- the **arbiter** (a :class:`~crowdpilot.drive.loop.DriveConfig`): whether the learner drives,
  whether the expert's gate may take over and how control comes back, DAgger's mixture ``beta``;
- the **labeller**: what each recorded frame's action target and weight become;
- the **teaching rule** for the meta-controller (which frames give it the label ``mu*``).

==========  =========  ==============  =============  ==============================================  =============
method      source     learner drives  gate           action targets                                  mu* taught on
==========  =========  ==============  =============  ==============================================  =============
lfi         lfi        yes             yes (restart)  a* at the intervention, Backtrack over delta    disagreement
bc          expert     no              no             the expert's action, every frame                every frame
dagger      dagger     yes (mixture)   no             the expert's action, every visited state        every frame
hg_dagger   hg_dagger  yes             yes (return)   the expert's action while it drives             expert-driven
sirius      sirius     yes             yes (as lfi)   a*; the 15 steps before keep the learner's      disagreement
                                                      action at weight 0.2
==========  =========  ==============  =============  ==============================================  =============

With an intervening expert (a person, :mod:`crowdpilot.expert.contract`) the same labellers run on
what it gives: its actions while it holds control, and ``mu*`` only where it names a sub-task. A
frame given an action target where it named none goes to the head of the sub-task the
meta-controller chose, which the person let stand; a frame that gets no target and no naming
keeps NaN targets and sub-task -1 and teaches nothing. ``dagger`` and ``bc`` need the expert's
action on every step (``privileged``) and are refused with one.

Behaviour cloning (``bc``) collects more demonstrations; its per-iteration frame budget is matched
to another method's expert-labelled frames (see :func:`crowdpilot.learning.rollouts.frame_budget`). DAgger's beta
falls as ``beta0 * decay ** (i - 1)`` over iterations. HG-DAgger (Kelly et al. 2019) hands control
back after the expert's correction and keeps only those corrective segments. The Sirius-style
ablation (after Liu et al. 2022) changes only the relabelling of LfI: pre-intervention steps keep
their learner labels, down-weighted, instead of being relabelled by Backtrack.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from crowdpilot.data.store import Frame
from crowdpilot.drive.loop import DriveConfig, Tick
from crowdpilot.errors import UnknownNameError
from crowdpilot.labels import Driver, Source
from crowdpilot.learning.backtrack import LearnerQueue, Queued, WeightFn, backtrack
from crowdpilot.sim.car import CarConfig

# which frames teach the meta-controller, per episode source
META_RULES: dict[str, str] = {Source.EXPERT: "all", Source.DAGGER: "all", Source.LFI: "disagreement",
                              Source.SIRIUS: "disagreement", Source.HG_DAGGER: "expert_driven",
                              Source.DONKEYCAR: "all"}


def meta_mask(source: str, subtask_expert: np.ndarray, subtask_learner: np.ndarray,
              driver: np.ndarray) -> np.ndarray:
    """Frames of an episode of ``source`` whose ``mu*`` label teaches the meta-controller."""
    rule = META_RULES.get(source, "all")
    named = subtask_expert >= 0  # an intervening expert names mu* only where it disagrees (-1 elsewhere)
    if rule == "disagreement":
        return (subtask_learner != subtask_expert) & named
    if rule == "expert_driven":
        return (driver == int(Driver.EXPERT)) & named
    return named


class Labeller:
    """Turns a recorded episode's ticks into action targets and weights (one instance per episode).

    ``__call__`` sees the frames so far (the last one is ``tick``'s) and may set ``target_*`` and
    ``weight`` on it or on earlier frames.
    """

    def __call__(self, frames: list[Frame], tick: Tick) -> None:
        raise NotImplementedError


def _routed(frame: Frame) -> None:
    """A frame given an action target with no named sub-task (an intervening expert named none)
    goes to the head the meta-controller chose, the one the expert let stand."""
    if frame.subtask_expert < 0:
        frame.subtask_expert = frame.subtask_learner


def _expert_target(frame: Frame, tick: Tick) -> None:
    frame.target_steer_deg, frame.target_speed_mps = tick.expert_action
    _routed(frame)


def _label_around_interventions(queue: LearnerQueue, frames: list[Frame], tick: Tick,
                                relabel: Callable[[list[Frame], Tick], None]) -> None:
    """What LfI and its Sirius-style ablation share: learner steps queue up; at an intervention
    ``relabel`` treats the queued steps, the intervention frame gets a*, and the queue empties;
    frames the expert drove get its action."""
    if tick.intervention:
        relabel(frames, tick)
        _expert_target(frames[-1], tick)
        queue.clear()
    elif tick.driver is Driver.EXPERT:
        _expert_target(frames[-1], tick)
    else:
        queue.push(Queued(tick.index, tick.learner.steer_deg, tick.learner.speed_mps))


class Backtracking(Labeller):
    """LfI: at an intervention, a* for its frame and Backtrack(delta, a*) for the queued steps;
    the frames the expert drives after it are labelled with its actions.

    The correction a* that the queued steps are relabelled towards is the expert's action on the
    ``correction_ticks``-th step it holds control (the intervention is the first), or on its last
    held step if it hands back or the episode ends sooner; the error is taken against the learner's
    action at the intervention. 1 (the scripted expert's): its action at the intervention. A person's
    inputs ramp from where the car was (a keyboard), so their first step is not yet the correction:
    the queued targets are computed again on each of their first ``correction_ticks`` steps, the
    last computation standing. The intervention frame itself always gets the action executed there.
    """

    def __init__(self, length: int, weight: WeightFn, correction_ticks: int = 1, car: CarConfig = CarConfig()):
        if correction_ticks < 1:
            raise ValueError(f"correction_ticks={correction_ticks}: at least 1")
        self.queue = LearnerQueue(length)
        self.length, self.weight, self.correction_ticks = length, weight, correction_ticks
        self.car = car  # its limits clip the relabelled targets
        self._delta: list[Queued] = []  # the queue as it was at the last intervention
        self._learner_at_intervention = (0.0, 0.0)
        self._held = 0  # steps the expert has held control since the intervention (while correcting)

    def __call__(self, frames: list[Frame], tick: Tick) -> None:
        if not tick.intervention and 0 < self._held < self.correction_ticks and tick.driver is Driver.EXPERT:
            self._held += 1
            self._backtrack(frames, tick)
        elif not tick.intervention:
            self._held = 0
        _label_around_interventions(self.queue, frames, tick, self._relabel)

    def _relabel(self, frames: list[Frame], tick: Tick) -> None:
        self._delta, self._held = self.queue.items(), 1
        self._learner_at_intervention = (tick.learner.steer_deg, tick.learner.speed_mps)
        self._backtrack(frames, tick)

    def _backtrack(self, frames: list[Frame], tick: Tick) -> None:
        for index, steer, speed in backtrack(self._delta, self._learner_at_intervention, tick.expert_action,
                                             self.weight, self.length, self.car):
            frames[index].target_steer_deg, frames[index].target_speed_mps = steer, speed
            _routed(frames[index])


class DownWeighting(Labeller):
    """Sirius-style: the ``steps`` learner steps before an intervention keep the learner's own
    action as their target, with sample weight ``weight``; the expert's frames get its action."""

    def __init__(self, steps: int, weight: float):
        self.queue = LearnerQueue(steps)
        self.weight = weight

    def __call__(self, frames: list[Frame], tick: Tick) -> None:
        _label_around_interventions(self.queue, frames, tick, self._relabel)

    def _relabel(self, frames: list[Frame], tick: Tick) -> None:
        for q in self.queue.items():
            f = frames[q.frame]
            f.target_steer_deg, f.target_speed_mps, f.weight = q.steer_deg, q.speed_mps, self.weight
            _routed(f)


class ExpertSegments(Labeller):
    """HG-DAgger: only frames the expert drove get a target (its action)."""

    def __call__(self, frames: list[Frame], tick: Tick) -> None:
        if tick.driver is Driver.EXPERT:
            _expert_target(frames[-1], tick)


class EveryState(Labeller):
    """DAgger and behaviour cloning: the expert labels every visited state."""

    def __call__(self, frames: list[Frame], tick: Tick) -> None:
        _expert_target(frames[-1], tick)


@dataclass(frozen=True)
class Method:
    """One method: its store source, its arbiter and its labeller (built from the run's settings)."""

    name: str
    label: str
    source: Source
    learner_drives: bool
    arbiter: Callable[[MethodSettings, int], DriveConfig]  # (settings, iteration) -> DriveConfig
    labeller: Callable[[MethodSettings], Labeller]
    privileged: bool = False  # needs the expert's action on every step: no intervening expert


@dataclass(frozen=True)
class MethodSettings:
    """The knobs the methods read (steps at 10 Hz, seconds, sample weights)."""

    backtrack_length: int = 10
    weight: WeightFn | None = None
    takeover: str = "restart"
    correction_s: float = 1.0
    dagger_beta0: float = 0.5
    dagger_beta_decay: float = 0.5
    sirius_steps: int = 15
    sirius_weight: float = 0.2
    correction_ticks: int = 1  # the expert's steps of holding that make its correction (Backtracking)
    car: CarConfig = CarConfig()  # the car driven: its limits clip backtracked targets


def _gated(takeover: str | None = None):
    def arbiter(s: MethodSettings, iteration: int) -> DriveConfig:
        return DriveConfig(takeover=takeover or s.takeover, correction_s=s.correction_s)
    return arbiter


def _mixture(s: MethodSettings, iteration: int) -> DriveConfig:
    return DriveConfig(gate=False, beta=s.dagger_beta0 * s.dagger_beta_decay ** (iteration - 1))


def _expert_only(s: MethodSettings, iteration: int) -> DriveConfig:
    return DriveConfig(gate=False)


METHODS: dict[str, Method] = {m.name: m for m in (
    Method("lfi", "LfI DAgger (ours)", Source.LFI, True, _gated(),
           lambda s: Backtracking(s.backtrack_length, s.weight, s.correction_ticks, s.car)),
    Method("bc", "Behaviour cloning", Source.EXPERT, False, _expert_only, lambda s: EveryState(), privileged=True),
    Method("dagger", "DAgger (beta schedule)", Source.DAGGER, True, _mixture, lambda s: EveryState(),
           privileged=True),
    Method("hg_dagger", "HG-DAgger", Source.HG_DAGGER, True, _gated("return"), lambda s: ExpertSegments()),
    Method("sirius", "Sirius-style down-weighting", Source.SIRIUS, True, _gated(),
           lambda s: DownWeighting(s.sirius_steps, s.sirius_weight)),
)}


def get_method(name: str) -> Method:
    try:
        return METHODS[name]
    except KeyError:
        raise UnknownNameError(f"unknown method {name!r} (known: {', '.join(METHODS)})") from None
