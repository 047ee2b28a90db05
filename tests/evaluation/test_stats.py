import math

import pytest

from crowdpilot.evaluation.stats import paired_change, wilson_interval


def wilson_by_hand(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return centre - half, centre + half


@pytest.mark.parametrize("k,n", [(4, 20), (8, 16), (1, 80), (33, 80)])
def test_wilson_interval_is_the_score_interval(k, n):
    assert wilson_interval(k, n) == pytest.approx(wilson_by_hand(k, n), abs=1e-12)
    lo, hi = wilson_interval(k, n)
    assert 0 <= lo < k / n < hi <= 1


def test_wilson_interval_at_the_edges_and_narrowing_with_attempts():
    assert wilson_interval(0, 10)[0] == 0.0 and wilson_interval(0, 10)[1] == pytest.approx(0.2775, abs=1e-4)
    assert wilson_interval(20, 20)[1] == 1.0 and wilson_interval(20, 20)[0] == pytest.approx(0.8389, abs=1e-4)
    assert wilson_interval(0, 0) == (0.0, 1.0)
    # 20 attempts know a 40% rate to about +-20 points; 80 to about +-11
    assert wilson_interval(8, 20)[1] - wilson_interval(8, 20)[0] == pytest.approx(0.395, abs=0.005)
    assert wilson_interval(32, 80)[1] - wilson_interval(32, 80)[0] == pytest.approx(0.210, abs=0.005)
    with pytest.raises(ValueError, match="successes 5 not within"):
        wilson_interval(5, 4)


def test_paired_change_is_the_exact_mcnemar_test_on_shared_attempts():
    ref = {("r", "s", k): k < 10 for k in range(20)}  # the first 10 succeed
    better = {("r", "s", k): k < 18 for k in range(20)}  # 8 more, none lost
    c = paired_change(better, ref)
    assert (c.paired, c.gained, c.lost, c.net) == (20, 8, 0, 8)
    assert c.p_value == pytest.approx(2 * 0.5 ** 8)  # two-sided binomial of 8 of 8 at 1/2
    swapped = {("r", "s", k): 5 <= k < 15 for k in range(20)}  # as many won as lost: no evidence
    c = paired_change(swapped, ref)
    assert (c.gained, c.lost, c.p_value) == (5, 5, 1.0)
    assert paired_change(ref, ref).p_value == 1.0
    # only attempts both made are paired
    c = paired_change({**better, ("r", "s", 99): True}, ref)
    assert (c.paired, c.gained) == (20, 8)
