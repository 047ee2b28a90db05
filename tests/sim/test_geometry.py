import math

import numpy as np
import pytest

from crowdpilot.sim.geometry import box_distance, box_segment_distance, build_route, to_car_frame


def test_straight_route_projection_round_trip():
    route = build_route([(30.0, 0.0)], half_width_m=1.0, length_m=25.0)
    s, d, _ = route.project(np.array([7.3, -0.4]))
    assert s == pytest.approx(7.3, abs=1e-9)
    assert d == pytest.approx(-0.4, abs=1e-9)
    assert route.to_world(7.3, -0.4) == pytest.approx([7.3, -0.4])


def test_arc_route_follows_its_curvature():
    k = 0.05  # a 20 m radius, turning left
    route = build_route([(2.0, 0.0), (math.pi / 2 / k + 1.0, k)], half_width_m=1.0, length_m=30.0)
    # a quarter circle after the 2 m straight ends heading +y at (2 + R, R)
    end = route.to_world(2.0 + math.pi / 2 / k, 0.0)
    assert end == pytest.approx([2.0 + 20.0, 20.0], abs=0.01)
    assert route.heading_at(2.0 + math.pi / 2 / k - 0.05) == pytest.approx(math.pi / 2, abs=0.01)
    # the left normal points to the circle's centre
    pts = route.to_world(np.array([10.0, 20.0]), np.array([1.0, 1.0]))
    centre = np.array([2.0, 20.0])
    assert np.linalg.norm(pts - centre, axis=1) == pytest.approx([19.0, 19.0], abs=0.02)
    for s_true, d_true in ((10.0, 0.5), (25.0, -0.7)):
        s, d, _ = route.project(route.to_world(s_true, d_true))
        assert (s, d) == pytest.approx((s_true, d_true), abs=0.01)


def test_point_matches_vectorised_to_world():
    route = build_route([(5.0, 0.0), (10.0, -0.08), (10.0, 0.04)], half_width_m=1.0, length_m=20.0)
    for s, d in ((0.0, 0.0), (3.33, 0.7), (12.01, -1.2), (19.9, 0.3)):
        assert route.point(s, d) == pytest.approx(tuple(route.to_world(s, d)), abs=1e-9)


def test_car_frame_and_box_distance():
    local = to_car_frame(np.array([[1.0, 1.0]]), 1.0, 0.0, math.pi / 2)
    assert local[0] == pytest.approx([1.0, 0.0])  # ahead of a car heading +y
    assert box_distance(np.array([[1.0, 0.0], [0.1, 0.05], [0.0, 2.0]]), 0.25, 0.15) == pytest.approx([0.75, 0.0, 1.85])


def test_swept_distance_matches_dense_sampling():
    rng = np.random.default_rng(0)
    p0 = rng.uniform(-1.5, 1.5, size=(400, 2))
    p1 = p0 + rng.uniform(-0.8, 0.8, size=(400, 2))
    exact = box_segment_distance(p0, p1, 0.275, 0.15)
    t = np.linspace(0, 1, 4001)[None, :, None]
    dense = box_distance(p0[:, None, :] + t * (p1 - p0)[:, None, :], 0.275, 0.15).min(axis=1)
    assert exact == pytest.approx(dense, abs=1e-3)
    # a segment straight through the box touches it although both ends are outside
    through = box_segment_distance(np.array([[-1.0, 0.0]]), np.array([[1.0, 0.0]]), 0.275, 0.15)
    assert through[0] == 0.0


def test_project_many_matches_project_point_by_point_with_the_hint_carried():
    route = build_route([(4.0, 0.0), (12.0, 0.09), (10.0, -0.12)], half_width_m=1.0, length_m=24.0)
    rng = np.random.default_rng(3)
    for start in (0.5, 6.0, 13.0):
        # a chain of 15 points 0.15 m apart (45 samples of 0.05 m: beyond one search window)
        s_chain = start + 0.15 * np.arange(15) + rng.uniform(-0.02, 0.02, 15)
        xy = route.to_world(s_chain, rng.uniform(-1.2, 1.2, 15))
        hint = int(route.index(s_chain[0] - 0.1))
        expected, h = [], hint
        for p in xy:
            s, d, h = route.project(p, h)
            expected.append((s, d))
        s_many, d_many = route.project_many(xy, hint)
        assert np.column_stack([s_many, d_many]) == pytest.approx(np.array(expected), abs=1e-12)
        assert s_many == pytest.approx(s_chain, abs=0.01)  # nearest-sample projection on a curve


def test_car_frame_of_many_poses_equals_one_pose_at_a_time():
    rng = np.random.default_rng(5)
    points = rng.uniform(-5, 5, (6, 9, 2))  # 9 points seen from each of 6 poses
    poses = rng.uniform(-math.pi, math.pi, (6, 3))
    many = to_car_frame(points, poses[:, 0, None], poses[:, 1, None], poses[:, 2, None])
    for k, (x, y, yaw) in enumerate(poses):
        assert many[k] == pytest.approx(to_car_frame(points[k], x, y, yaw), abs=1e-12)
