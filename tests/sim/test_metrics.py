import pytest

from crowdpilot.sim.metrics import EpisodeMetrics


def test_metrics_on_a_hand_made_episode():
    m = EpisodeMetrics(dt_s=0.1)
    # speeds 0 -> 0.1 -> 0.3 -> 0.6: accelerations 1, 2, 3 m/s^2, jerk 10 m/s^3 twice
    for speed, closest, d in ((0.1, 2.0, 0.1), (0.3, 1.0, -0.2), (0.6, 0.4, 0.3)):
        m.update(speed * 0.1, speed, d, closest)
    s = m.summary()
    assert s["time_s"] == pytest.approx(0.3)
    assert s["path_length_m"] == pytest.approx(0.1)
    assert s["min_surface_distance_m"] == 0.4
    assert s["intimate_fraction"] == pytest.approx(1 / 3)
    assert s["personal_fraction"] == pytest.approx(2 / 3)
    assert s["mean_lateral_deviation_m"] == pytest.approx(0.2)
    assert s["mean_abs_jerk_mps3"] == pytest.approx(10.0)
    assert s["max_abs_jerk_mps3"] == pytest.approx(10.0)
