import math

import numpy as np
import pytest

from crowdpilot.sim.privileged import TARGET_FIELDS, camera_targets, mirror_targets, scene_targets
from crowdpilot.sim.regions import Layout, RegionConfig
from crowdpilot.sim.scenarios import Scenario, ScenarioConfig
from crowdpilot.sim.scene import CameraRig
from crowdpilot.sim.world import World, WorldConfig

EMPTY = WorldConfig(scenario=ScenarioConfig(n_background=0))
STRAIGHT = RegionConfig("straight", "train", layout=Layout(path_width_m=(3.0, 3.0), max_curvature_per_m=0.0,
                                                            tree_spacing_m=0.0, wall_fraction=0.0))


def test_a_person_standing_ahead_is_where_the_targets_say_and_nobody_behind_counts():
    w = World(Scenario.PATH_FOLLOWING, STRAIGHT, 0, EMPTY, standing=((6.0, 0.5),))
    t = scene_targets(w.privileged())
    assert t.ped_present
    assert t.ped_x_m == pytest.approx(6.0, abs=0.05) and t.ped_y_m == pytest.approx(0.5, abs=0.05)
    assert t.ped_vx_mps == pytest.approx(0.0, abs=1e-6) and t.path_d_m == pytest.approx(0.0, abs=0.05)
    for _ in range(100):  # drive past: the person is behind, so nobody is ahead
        w.step(0.0, 1.0)
    later = scene_targets(w.privileged())
    assert not later.ped_present and math.isnan(later.ped_vy_mps)


def test_offset_and_heading_follow_the_car_and_people_off_the_path_do_not_count():
    w = World(Scenario.PATH_FOLLOWING, STRAIGHT, 0, EMPTY, standing=((6.0, 4.0),))  # beyond the edge (1.5 m)
    for _ in range(10):
        w.step(20.0, 1.0)  # turn left
    t = scene_targets(w.privileged())
    assert not t.ped_present
    assert t.path_d_m > 0.05 and t.path_heading_deg > 5.0


def test_a_side_camera_sees_the_targets_of_a_shifted_and_turned_car():
    rig = CameraRig()
    row = np.array([[0.2, 3.0, 5.0, 1.0, -1.0, 0.5]])
    (x, y, _), yaw = rig.pose("center")
    assert np.array_equal(camera_targets(row, (x, y), yaw), row)
    (x, y, _), yaw = rig.pose("left")
    left = camera_targets(row, (x, y), yaw)[0]
    assert left[0] == pytest.approx(0.2 + rig.side_offset_m) and left[1] == pytest.approx(3.0 + rig.side_yaw_deg)
    # the person, in a frame turned 30 degrees left about the camera, is further right
    a = math.radians(rig.side_yaw_deg)
    px, py = 5.0 - x, 1.0 - y
    assert left[2] == pytest.approx(math.cos(a) * px + math.sin(a) * py + x)
    assert left[3] == pytest.approx(-math.sin(a) * px + math.cos(a) * py) and left[3] < 0
    assert np.hypot(left[4], left[5]) == pytest.approx(np.hypot(-1.0, 0.5))


def test_mirroring_negates_every_lateral_quantity_and_twice_is_the_identity():
    row = np.array([[0.2, 3.0, 5.0, 1.0, -1.0, 0.5], [0.1, -2.0] + [np.nan] * 4])
    m = mirror_targets(row)
    assert m[0].tolist() == [-0.2, -3.0, 5.0, -1.0, -1.0, -0.5]
    assert np.array_equal(mirror_targets(m), row, equal_nan=True)
    assert len(TARGET_FIELDS) == row.shape[1]
