"""Every random stream crowdpilot draws, named once: where each seed comes from and how a
stream's seed is made from a run's seed. The default first seeds keep the streams apart (an
evaluation never drives a demonstration's situation); every value here is part of what makes a
run reproducible, so changing one changes results.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import numpy as np

# first seeds of the streams that drive episodes (episode k adds k)
DEMONSTRATIONS = 0  # the expert's demonstrations (ExperimentConfig.seed, `crowdpilot collect --seed`)
CLOSED_LOOP = 10_000  # `crowdpilot rollout`'s quick closed-loop check
EVALUATION = 50_000  # the paper's protocol on the test roads (ProtocolConfig.seed)
VALIDATION = 60_000  # the protocol on the validation roads
PRETRAIN = 70_000  # the stem pretraining's recorded episodes (PretrainConfig.seed)
PERCEPTION = 80_000  # the trunk pretraining's recorded episodes (PerceptionConfig.seed)
VALIDATION_LAYOUT = 424_242  # the validation roads' layout, one no recorded episode has

ITERATION_STRIDE = 1_000_000  # DAgger iteration i's episodes start at seed + i * this
ROAD_STRIDE = 1000  # an evaluation's road r's attempts start at seed + r * this
EPOCH_STRIDE = 1000  # training epoch e draws its order from train seed * this + e
_MIXTURE_KEY = 0xBE7A  # DAgger's mixture draws, beside the episode seed


def iteration_episode(seed: int, iteration: int, k: int) -> int:
    """Episode ``k`` of DAgger iteration ``iteration`` (from 1) of a run with ``seed``."""
    return seed + ITERATION_STRIDE * iteration + k


def attempt(seed: int, road: int, k: int) -> int:
    """Attempt ``k`` on the evaluation's ``road``-th road (the same people for every policy)."""
    return seed + ROAD_STRIDE * road + k


def epoch(seed: int, epoch: int) -> int:
    """The seed of training epoch ``epoch``'s sample order and dropout (from the training seed)."""
    return seed * EPOCH_STRIDE + epoch


def episode_samples(seed: int, episode_id: str) -> int:
    """The seed of one stored episode's sample augmentation (flip noise): ``seed`` plus its number
    (``ep-000012``: 12), so every caller caches the same samples for it."""
    return seed + int(episode_id[3:])


def mixture(seed: int) -> np.random.Generator:
    """DAgger's per-step mixture draws (whether the expert's action runs) for the episode of ``seed``."""
    import numpy as np  # here: the command line reads this module's constants without numpy

    return np.random.default_rng([seed, _MIXTURE_KEY])
