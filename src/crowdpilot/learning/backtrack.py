"""The paper's backtrack function: relabelling the learner's last L actions before an intervention.

At an intervention at step t the expert's action a* is executed, and the error
``e = a* - a_t`` between it and the learner's action at t is propagated back through the queue
``delta`` of the learner's last L (state, action) pairs. The pair k steps before the intervention
(k = 1..L) gets the target

    target_{t-k} = clip(a_{t-k} + w(k, L) * e)

per component (steering in degrees, speed in m/s), and the intervention frame itself gets a*
(k = 0, w = 1). The weight w(k, L) is 1 at k = 0 and falls towards 0 at k = L:

- linear:       w = 1 - k / L                      (the paper found it best)
- exponential:  w = 0.01 ** (k / L)                 (w(L) = 0.01)
- logarithmic:  w = 1 - ln(1 + k) / ln(1 + L)

Any callable ``w(k, L) -> float`` can be passed instead. The targets become soft labels through
the policy's single-peak encoding like any other action target.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

from crowdpilot.sim.car import CarConfig

WeightFn = Callable[[int, int], float]


def linear(k: int, length: int) -> float:
    return max(0.0, 1.0 - k / length)


def exponential(k: int, length: int) -> float:
    return 0.01 ** (k / length)


def logarithmic(k: int, length: int) -> float:
    return max(0.0, 1.0 - math.log1p(k) / math.log1p(length))


WEIGHTS: dict[str, WeightFn] = {"linear": linear, "exponential": exponential, "logarithmic": logarithmic}


@dataclass(frozen=True)
class Queued:
    """One learner step in delta: its frame index and the action the learner executed."""

    frame: int
    steer_deg: float
    speed_mps: float


class LearnerQueue:
    """delta: the learner's last ``length`` steps; older ones fall out unused (``length`` 0: none is
    kept, so an intervention relabels only its own frame)."""

    def __init__(self, length: int):
        if length < 0:
            raise ValueError(f"backtrack length L={length}: must be at least 0")
        self.length = length
        self._q: deque[Queued] = deque(maxlen=length)

    def push(self, item: Queued) -> None:
        self._q.append(item)

    def clear(self) -> None:
        self._q.clear()

    def __len__(self) -> int:
        return len(self._q)

    def items(self) -> list[Queued]:
        return list(self._q)


def backtrack(queue: list[Queued], learner_now: tuple[float, float], expert_now: tuple[float, float],
              weight: WeightFn, length: int, car: CarConfig = CarConfig()) -> list[tuple[int, float, float]]:
    """Relabelled targets (frame, steer_deg, speed_mps) for the queued steps, oldest first, clipped to
    the ``car``'s limits (steering within +-max_steer_deg, speed within 0..max_speed_mps)."""
    e_steer = expert_now[0] - learner_now[0]
    e_speed = expert_now[1] - learner_now[1]
    out = []
    n = len(queue)
    for i, q in enumerate(queue):
        k = n - i  # steps before the intervention
        w = weight(k, length)
        out.append((q.frame, min(max(q.steer_deg + w * e_steer, -car.max_steer_deg), car.max_steer_deg),
                    min(max(q.speed_mps + w * e_speed, 0.0), car.max_speed_mps)))
    return out
