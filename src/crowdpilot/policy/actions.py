"""Discrete actions and the paper's single-peak soft labels.

Steering and speed are discretised separately into bins with given centres (degrees, m/s); each
bin spans half-way to its neighbours, the outer ones extend to infinity. The soft label of a
continuous expert value ``a`` is the Gaussian N(a, sigma^2) integrated over each bin — a
discretised Gaussian that sums to 1 and peaks at the bin holding ``a`` (the paper's single-peak
assumption). ``sigma = 0`` gives a one-hot label, for comparison.

Decoding a predicted distribution ``p`` over centres ``c``: ``argmax`` returns the centre of the most
likely bin; ``expected`` returns sum(p * c), smooth but mode-averaging (passing left and passing
right average into driving straight at someone); ``peak`` (the default) is the expectation over the
most likely bin and its two neighbours: finer than a bin, yet it never mixes two separate modes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from crowdpilot.config import require
from crowdpilot.sim.car import CarConfig

_CAR = CarConfig()


def _even(lo: float, hi: float, n: int) -> tuple[float, ...]:
    return tuple(float(x) for x in np.linspace(lo, hi, n))


@dataclass(frozen=True)
class ActionBins:
    """Bin centres for steering (degrees) and speed (m/s), and the soft-label widths."""

    # over the car's range (CarConfig's defaults: +-50 deg, 0..1.5 m/s)
    steer_centres_deg: tuple[float, ...] = _even(-_CAR.max_steer_deg, _CAR.max_steer_deg, 21)
    speed_centres_mps: tuple[float, ...] = _even(0.0, _CAR.max_speed_mps, 7)
    steer_sigma_deg: float = 4.0
    speed_sigma_mps: float = 0.12

    def __post_init__(self) -> None:
        for name in ("steer_centres_deg", "speed_centres_mps"):
            c = getattr(self, name)
            require(len(c) >= 2 and all(b > a for a, b in zip(c, c[1:], strict=False)), f"bins.{name}", c,
                    "at least two increasing centres")
        require(self.steer_sigma_deg >= 0 and self.speed_sigma_mps >= 0, "bins.*_sigma",
                (self.steer_sigma_deg, self.speed_sigma_mps), "must not be negative (0 means one-hot)")

    @property
    def n_steer(self) -> int:
        return len(self.steer_centres_deg)

    @property
    def n_speed(self) -> int:
        return len(self.speed_centres_mps)

    def steer_labels(self, steer_deg: np.ndarray) -> np.ndarray:
        """(N, n_steer) soft labels for steering values in degrees."""
        return soft_labels(np.asarray(steer_deg, float), self.steer_centres_deg, self.steer_sigma_deg)

    def speed_labels(self, speed_mps: np.ndarray) -> np.ndarray:
        """(N, n_speed) soft labels for speeds in m/s."""
        return soft_labels(np.asarray(speed_mps, float), self.speed_centres_mps, self.speed_sigma_mps)


def _edges(centres: tuple[float, ...]) -> np.ndarray:
    c = np.asarray(centres, float)
    return np.concatenate([[-np.inf], (c[1:] + c[:-1]) / 2, [np.inf]])


def soft_labels(values: np.ndarray, centres: tuple[float, ...], sigma: float) -> np.ndarray:
    """Discretised Gaussian N(value, sigma^2) over the bins of ``centres``: rows sum to 1."""
    values = np.atleast_1d(values).astype(float)
    edges = _edges(centres)
    if sigma == 0:
        idx = np.searchsorted(edges, values, side="right") - 1
        out = np.zeros((len(values), len(centres)))
        out[np.arange(len(values)), np.clip(idx, 0, len(centres) - 1)] = 1.0
        return out
    from scipy.special import erf  # only training makes labels: the car's light install has no SciPy to spare

    z = (edges[None, :] - values[:, None]) / (sigma * math.sqrt(2.0))
    cdf = 0.5 * (1.0 + erf(z))
    return np.diff(cdf, axis=1)


def decode_argmax(probs: np.ndarray, centres: tuple[float, ...]) -> np.ndarray:
    """The centre of the most likely bin, per row."""
    return np.asarray(centres, float)[np.argmax(probs, axis=-1)]


def decode_expected(probs: np.ndarray, centres: tuple[float, ...]) -> np.ndarray:
    """The mean of the predicted distribution, per row."""
    p = probs / probs.sum(axis=-1, keepdims=True)
    return p @ np.asarray(centres, float)


def decode_peak(probs: np.ndarray, centres: tuple[float, ...]) -> np.ndarray:
    """The mean over the most likely bin and its neighbours, per row."""
    probs = np.atleast_2d(probs)
    c = np.asarray(centres, float)
    k = np.argmax(probs, axis=-1)
    lo, hi = np.maximum(k - 1, 0), np.minimum(k + 1, len(c) - 1)
    mask = (np.arange(len(c))[None, :] >= lo[:, None]) & (np.arange(len(c))[None, :] <= hi[:, None])
    p = np.where(mask, probs, 0.0)
    return (p @ c) / p.sum(axis=-1)


DECODERS = {"argmax": decode_argmax, "expected": decode_expected, "peak": decode_peak}
