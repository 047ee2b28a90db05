import itertools

import numpy as np

from crowdpilot.sim.crowd import Crowd, random_pedestrian
from crowdpilot.sim.regions import get_region
from crowdpilot.sim.scenarios import Scenario, ScenarioConfig
from crowdpilot.sim.world import World, WorldConfig


def _min_overlap(positions, radius, idx):
    worst = np.inf
    for i, j in itertools.combinations(idx, 2):
        worst = min(worst, np.hypot(*(positions[i] - positions[j])) - radius[i] - radius[j])
    return worst


def test_orca_circle_swap_never_overlaps():
    """The classic ORCA test: 16 people on a circle walk to the opposite point at once."""
    rng = np.random.default_rng(0)
    n = 16
    angles = np.linspace(0, 2 * np.pi, n, endpoint=False) + rng.uniform(-0.05, 0.05, n)  # break the symmetry
    start = 6.0 * np.stack([np.cos(angles), np.sin(angles)], 1)
    specs = [random_pedestrian(rng, (1.2, 1.2)) for _ in range(n)]
    crowd = Crowd(specs, start, car_radius_m=0.3, dt_s=0.1)
    worst = np.inf
    for _ in range(300):
        delta = -start - crowd.positions
        dist = np.maximum(np.linalg.norm(delta, axis=1, keepdims=True), 1e-9)
        pref = delta / dist * np.minimum(1.2, dist / 0.1)
        crowd.step(pref, (100.0, 100.0), (0.0, 0.0))
        worst = min(worst, _min_overlap(crowd.positions, crowd.radius, range(n)))
    assert worst > -1e-3
    assert np.linalg.norm(crowd.positions + start, axis=1).max() < 0.5  # they got there


def test_background_crowd_in_an_episode_never_overlaps():
    w = World(Scenario.PATH_FOLLOWING, get_region("train-4"), 2, WorldConfig(scenario=ScenarioConfig(n_background=20)))
    aware = np.flatnonzero(w.crowd.aware)
    worst = np.inf
    for _ in range(250):
        w.step(0.0, 0.0)
        worst = min(worst, _min_overlap(w.crowd.positions, w.crowd.radius, aware))
    assert worst > -1e-3


def _oncoming(aware: bool) -> np.ndarray:
    """Lateral track of a person walking head-on at a car driving +x at 1 m/s."""
    rng = np.random.default_rng(1)
    crowd = Crowd([random_pedestrian(rng, (1.0, 1.0), aware=aware)], np.array([[6.0, 0.05]]), car_radius_m=0.31,
                  dt_s=0.1)
    car = np.array([0.0, 0.0])
    lateral = []
    for _ in range(25):
        crowd.step(np.array([[-1.0, 0.0]]), tuple(car), (1.0, 0.0))
        car += (0.1, 0.0)
        lateral.append(float(crowd.positions[0, 1]))
    return np.array(lateral)


def test_aware_people_make_room_for_the_car_and_unaware_do_not():
    assert np.abs(_oncoming(True)).max() > 0.2  # stepped aside
    assert np.allclose(_oncoming(False), 0.05)  # kept the line
