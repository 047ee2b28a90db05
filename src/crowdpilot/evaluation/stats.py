"""How far to trust a difference in successful attempts: intervals and paired tests (SciPy).

With 20 attempts per cell a success rate is known to about +-20 percentage points, so the report
gives every rate its interval and tests every policy against behaviour cloning on the *same*
attempts (attempt k on road r has the same seed, so the same people, for every policy):

- :func:`wilson_interval`: the Wilson score interval of a binomial proportion (Wilson 1927; the
  interval recommended over the normal one for small n by Brown, Cai and DasGupta 2001);
- :func:`paired_change`: the exact McNemar test on the attempts where the two policies disagree
  (a two-sided binomial test of the discordant pairs at 1/2), which uses the pairing that an
  unpaired comparison of two rates would throw away.
"""

from __future__ import annotations

from collections.abc import Hashable, Mapping
from dataclasses import dataclass

from scipy.stats import binomtest

CONFIDENCE = 0.95


def wilson_interval(successes: int, attempts: int, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """The Wilson score interval (lo, hi) of the success rate ``successes / attempts``, in 0..1;
    (0, 1) when there are no attempts."""
    if not 0 <= successes <= attempts:
        raise ValueError(f"successes {successes} not within 0..attempts ({attempts})")
    if attempts == 0:
        return 0.0, 1.0
    ci = binomtest(successes, attempts).proportion_ci(confidence_level=confidence, method="wilson")
    return float(ci.low), float(ci.high)


@dataclass(frozen=True)
class PairedChange:
    """A policy against a reference on the attempts both made: ``gained`` (it succeeded, the
    reference did not), ``lost`` (the other way), ``paired`` attempts in all, and the two-sided
    p-value of the exact McNemar test (1.0 when they never disagree)."""

    paired: int
    gained: int
    lost: int
    p_value: float

    @property
    def net(self) -> int:
        return self.gained - self.lost


def paired_change(policy: Mapping[Hashable, bool], reference: Mapping[Hashable, bool]) -> PairedChange:
    """Compare two policies' outcomes keyed by attempt (road, scenario, attempt); only the keys
    both have count."""
    keys = policy.keys() & reference.keys()
    gained = sum(1 for k in keys if policy[k] and not reference[k])
    lost = sum(1 for k in keys if reference[k] and not policy[k])
    p = 1.0 if gained + lost == 0 else float(binomtest(gained, gained + lost, 0.5).pvalue)
    return PairedChange(paired=len(keys), gained=gained, lost=lost, p_value=min(p, 1.0))
