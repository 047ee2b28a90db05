"""The expert contract: the two kinds of expert the drive loop serves.

- **Privileged** (:class:`~crowdpilot.expert.scripted.ScriptedExpert`): it reads the simulator's
  true state and gives ``mu*`` and ``pi*`` on every step, and a takeover gate the loop asks while
  the learner drives. Only a simulator can have one.
- **Intervening** (:class:`InterveningExpert`: a person at a keyboard or gamepad,
  :class:`~crowdpilot.expert.keyboard.KeyboardExpert`, or with an RC transmitter): it is polled once
  a step and answers with an :class:`ExpertInput`. It gives an action only while it holds control
  (a held button, a switch, a key) and names a sub-task only where it says the meta-controller is
  wrong. Every other step it says nothing, and nothing is made up for it: the frame keeps NaN
  action labels and sub-task -1 in the store.

The loop (:func:`~crowdpilot.drive.loop.drive_steps`) takes either kind; which one it has is
told by :func:`is_intervening`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

from crowdpilot.labels import Driver, SubTask

if TYPE_CHECKING:
    from crowdpilot.policy.model import PolicyOutput


@dataclass(frozen=True)
class ExpertInput:
    """What an intervening expert gives at one step.

    ``holding``: it holds control at this step; ``action``: its (steering_deg, speed_mps) then,
    ``None`` otherwise (steering left positive, speed forward). ``subtask``: the sub-task it names
    at this step (it says the meta-controller is wrong and this is the right one), or ``None``.
    ``reason``: why it took over, kept with the episode's takeover reasons.
    """

    holding: bool = False
    action: tuple[float, float] | None = None
    subtask: SubTask | None = None
    reason: str = ""

    def __post_init__(self) -> None:
        if self.holding != (self.action is not None):
            raise ValueError(f"ExpertInput: holding={self.holding} with action={self.action}: an action "
                             "is given exactly while holding control")
        if self.action is not None and (len(self.action) != 2 or not all(math.isfinite(a) for a in self.action)):
            raise ValueError(f"ExpertInput: action={self.action}: (steering_deg, speed_mps), two finite numbers")
        if self.subtask is not None and not isinstance(self.subtask, SubTask):
            raise ValueError(f"ExpertInput: subtask={self.subtask!r}: a SubTask or None")


@dataclass(frozen=True)
class ExpertView:
    """What the loop shows an intervening expert at a step (before it answers).

    ``obs``: the world's observation (camera images ``left``, ``center``, ``right`` where the world
    renders them, ``speed`` in m/s); ``learner``: the learner's decision for it (the
    meta-controller's sub-task and the action of the head that acts); ``driver``: who drove the
    previous step; ``last_action``: the (steering_deg, speed_mps) executed at the previous step
    (``None`` at the first), so a device can take over from where the car is.
    """

    index: int
    obs: dict[str, Any]
    learner: PolicyOutput | None
    driver: Driver
    last_action: tuple[float, float] | None


@runtime_checkable
class InterveningExpert(Protocol):
    """An expert that is polled: it holds control when it chooses and names sub-tasks when it disagrees.

    ``correction_ticks``: how many steps of holding make up its correction, the action the backtrack
    function relabels the learner's last L steps towards (see
    :class:`~crowdpilot.learning.methods.Backtracking`): the action on the ``correction_ticks``-th
    step of a takeover, or on its last held step if it hands back sooner. A device whose inputs ramp
    (a keyboard) needs a few; one whose first input is already the correction (a stick), one.
    """

    correction_ticks: int

    def reset(self) -> None:
        """Before each episode."""

    def poll(self, view: ExpertView) -> ExpertInput:
        """This step's input, given what the expert sees now."""


def is_intervening(expert: object) -> bool:
    """Whether ``expert`` is an intervening expert (polled) rather than a privileged one."""
    return isinstance(expert, InterveningExpert)
