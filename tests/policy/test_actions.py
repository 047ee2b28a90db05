import numpy as np
import pytest

from crowdpilot.errors import ConfigError
from crowdpilot.policy.actions import (
    ActionBins,
    decode_argmax,
    decode_expected,
    decode_peak,
    soft_labels,
)


def test_soft_labels_sum_to_one_and_peak_at_the_right_bin():
    bins = ActionBins()
    steer = np.array([-50.0, -33.0, 0.0, 4.9, 27.0, 50.0])
    q = bins.steer_labels(steer)
    assert q.shape == (6, 21)
    assert q.sum(axis=1) == pytest.approx(np.ones(6))
    assert np.argmax(q, axis=1).tolist() == [0, 3, 10, 11, 15, 20]
    speed = bins.speed_labels(np.array([0.0, 0.6, 1.5]))
    assert np.argmax(speed, axis=1).tolist() == [0, 2, 6] and speed.sum(1) == pytest.approx(np.ones(3))


def test_soft_label_is_the_integrated_gaussian():
    from math import erf, sqrt

    q = soft_labels(np.array([3.0]), (-10.0, 0.0, 10.0), sigma=4.0)[0]

    def cdf(x):
        return 0.5 * (1 + erf((x - 3.0) / (4.0 * sqrt(2))))

    assert q == pytest.approx([cdf(-5.0), cdf(5.0) - cdf(-5.0), 1 - cdf(5.0)])


def test_one_hot_when_sigma_is_zero():
    q = soft_labels(np.array([-7.0, 12.0]), (-10.0, 0.0, 10.0), sigma=0.0)
    assert q.tolist() == [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]


def test_training_loss_equals_the_hand_computed_cross_entropy():
    """batch_loss: meta CE against mu*, plus the soft-target CEs of the sample's own sub-task head."""
    import torch

    from crowdpilot.learning.bc import batch_loss

    bins = ActionBins(steer_centres_deg=(-10.0, 0.0, 10.0), speed_centres_mps=(0.0, 1.0), steer_sigma_deg=4.0,
                      speed_sigma_mps=0.3)
    meta = torch.tensor([[2.0, 0.0, 0.0, -1.0]])
    steer = torch.zeros(1, 4, 3)
    steer[0, 2] = torch.tensor([0.5, 1.0, -0.5])  # only head 2 (the sample's sub-task) matters
    speed = torch.zeros(1, 4, 2)
    speed[0, 2] = torch.tensor([0.0, 1.0])

    class Fixed:
        state = None

        def trunk(self, feats):
            return feats

        def head_logits(self, z):
            return meta, steer, speed

    q_steer, q_speed = bins.steer_labels(np.array([3.0])), bins.speed_labels(np.array([0.8]))
    loss, stats = batch_loss(Fixed(), None, torch.tensor([2]), torch.tensor(q_steer, dtype=torch.float32),
                             torch.tensor(q_speed, dtype=torch.float32), torch.tensor([True]), torch.ones(1))

    def log_softmax(x):
        x = np.asarray(x, float)
        return x - np.log(np.exp(x).sum())

    expected = (-log_softmax([2.0, 0.0, 0.0, -1.0])[2] - (q_steer[0] * log_softmax([0.5, 1.0, -0.5])).sum()
                - (q_speed[0] * log_softmax([0.0, 1.0])).sum())
    assert float(loss) == pytest.approx(expected, rel=1e-5)
    assert stats["meta_correct"] == 0 and stats["steer_correct"] == 1


def test_decoding_argmax_and_expected_value():
    centres = (-10.0, 0.0, 10.0)
    p = np.array([[0.45, 0.1, 0.45 + 1e-9], [0.2, 0.6, 0.2]])
    assert decode_argmax(p, centres).tolist() == [10.0, 0.0]
    assert decode_expected(p, centres) == pytest.approx([0.0, 0.0], abs=1e-6)  # two modes average out
    wide = (-20.0, -10.0, 0.0, 10.0, 20.0)
    bimodal = np.array([[0.45, 0.05, 0.0, 0.05, 0.45 + 1e-3], [0.0, 0.0, 0.2, 0.6, 0.2]])
    assert decode_peak(bimodal, wide) == pytest.approx([(0.05 * 10 + (0.45 + 1e-3) * 20) / (0.5 + 1e-3), 10.0])


def test_bad_bins_are_refused():
    with pytest.raises(ConfigError, match="bins.steer_centres_deg"):
        ActionBins(steer_centres_deg=(1.0, 0.0))
    with pytest.raises(ConfigError, match="must not be negative"):
        ActionBins(steer_sigma_deg=-1.0)
