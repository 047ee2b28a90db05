import numpy as np
import pytest

from crowdpilot.learning.backtrack import WEIGHTS, LearnerQueue, Queued, backtrack


@pytest.mark.parametrize("name", sorted(WEIGHTS))
def test_weights_start_at_one_decrease_and_vanish_at_L(name):
    w = WEIGHTS[name]
    for length in (1, 5, 20):
        values = [w(k, length) for k in range(length + 1)]
        assert values[0] == 1.0
        assert all(b < a for a, b in zip(values, values[1:], strict=False))
        assert values[-1] <= 0.01


def test_shapes_differ_as_documented():
    L = 10
    lin, exp, log = (WEIGHTS[n](5, L) for n in ("linear", "exponential", "logarithmic"))
    assert lin == 0.5 and exp == pytest.approx(0.1) and log == pytest.approx(1 - np.log(6) / np.log(11))


def test_queue_never_exceeds_L_and_clears():
    q = LearnerQueue(3)
    for i in range(10):
        q.push(Queued(i, 0.0, 1.0))
        assert len(q) <= 3
    assert [x.frame for x in q.items()] == [7, 8, 9]
    q.clear()
    assert len(q) == 0
    with pytest.raises(ValueError, match="L=-1"):
        LearnerQueue(-1)
    none = LearnerQueue(0)  # the backtrack ablation: nothing queued, only the intervention frame relabelled
    none.push(Queued(0, 0.0, 1.0))
    assert none.items() == []


def test_relabelling_on_a_hand_made_queue():
    queue = [Queued(10, 0.0, 1.0), Queued(11, 5.0, 1.0), Queued(12, 10.0, 1.2)]
    # at the intervention the learner steered 10 deg at 1.2 m/s; the expert wants -20 deg at 0.4 m/s
    out = backtrack(queue, (10.0, 1.2), (-20.0, 0.4), WEIGHTS["linear"], length=4)
    # error (-30, -0.8); k = 3, 2, 1 steps back: weights 0.25, 0.5, 0.75
    assert out == [(10, pytest.approx(-7.5), pytest.approx(0.8)),
                   (11, pytest.approx(-10.0), pytest.approx(0.6)),
                   (12, pytest.approx(-12.5), pytest.approx(0.6))]
    clipped = backtrack([Queued(0, -45.0, 0.1)], (0.0, 1.0), (-50.0, 0.0), lambda k, L: 1.0, length=1)
    assert clipped == [(0, -50.0, 0.0)]


def test_relabelled_targets_are_clipped_to_the_cars_limits():
    from crowdpilot.learning.methods import MethodSettings, get_method
    from crowdpilot.sim.car import CarConfig

    car = CarConfig(max_steer_deg=30.0, max_speed_mps=0.8)
    out = backtrack([Queued(0, -25.0, 0.7), Queued(1, 25.0, 0.7)], (0.0, 0.5), (-40.0, 1.0), lambda k, L: 1.0,
                    length=2, car=car)
    assert out == [(0, -30.0, 0.8), (1, -15.0, 0.8)]  # the car's +-30 deg and 0.8 m/s, not the defaults
    assert get_method("lfi").labeller(MethodSettings(car=car)).car == car  # what LfI's labeller clips to
