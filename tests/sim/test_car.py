import math

import pytest

from crowdpilot.sim.car import CarConfig, CarState, step_car


def test_positive_steering_turns_left_and_radius_matches_bicycle():
    cfg = CarConfig(steer_lag_s=0.0, speed_lag_s=0.0, substeps=10)
    s = CarState(speed_mps=1.0)
    for _ in range(5):
        s = step_car(s, 30.0, 1.0, cfg)
    assert s.yaw > 0 and s.y > 0
    beta = math.atan(0.5 * math.tan(math.radians(30.0)))
    yaw_rate = 1.0 / (cfg.wheelbase_m / 2) * math.sin(beta)
    assert s.yaw == pytest.approx(yaw_rate * 0.5, rel=1e-6)


def test_first_order_lag_reaches_63_percent_after_one_time_constant():
    cfg = CarConfig(speed_lag_s=0.3, dt_s=0.1, substeps=3)
    s = CarState()
    for _ in range(3):
        s = step_car(s, 0.0, 1.0, cfg)
    assert s.speed_mps == pytest.approx(1 - math.exp(-1.0), abs=1e-9)


def test_bad_car_config_names_the_field():
    from crowdpilot.errors import ConfigError

    with pytest.raises(ConfigError, match="car.wheelbase_m=-1"):
        CarConfig(wheelbase_m=-1)
