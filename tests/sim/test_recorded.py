"""Recorded pedestrians: the UCY loader, the slots, the replay along a route, and the world with them."""

from __future__ import annotations

import gzip

import numpy as np
import pytest

from crowdpilot.errors import ConfigError
from crowdpilot.sim.recorded import PARK_M, SHIPPED, ReplayedCrowd, load_recording

# three people, 0.4 s apart (frames 10 apart); person 2 leaves before person 3 appears
EXCERPT = """\
0\t1\t0.0\t0.0
10\t1\t0.4\t0.0
20\t1\t0.8\t0.0
0\t2\t5.0\t1.0
10\t2\t4.6\t1.0
30\t3\t2.0\t-1.0
40\t3\t2.0\t-0.6
"""


@pytest.fixture
def excerpt(tmp_path):
    path = tmp_path / "excerpt.txt"
    path.write_text(EXCERPT)
    return path


def test_a_recording_is_resampled_to_the_control_rate_and_people_share_slots_only_in_turn(excerpt):
    rec = load_recording(str(excerpt), 0.1)
    assert rec.people == 3 and rec.steps == 17  # 1.6 s at 10 Hz, both ends included
    assert rec.slots == 2  # person 3 comes after person 2 left, with an empty step between
    first = rec.xy[:, int(np.argmin(np.abs(rec.xy[0, :, 0])))]  # person 1's slot: at x = 0 at first
    np.testing.assert_allclose(first[:9, 0], np.arange(9) * 0.1)  # 1 m/s along x, interpolated
    np.testing.assert_allclose(first[:9, 1], 0.0)
    occupied = np.isfinite(rec.xy[..., 0])
    assert occupied.sum() == 9 + 5 + 5  # every resampled row of every person, once
    np.testing.assert_allclose(rec.xy[16][occupied[16]], [[2.0, -0.6]])
    # the dominant direction of everyone's steps is along x (mod pi)
    assert abs(np.sin(rec.axis_rad)) < 0.2


def test_the_shipped_recordings_load_with_their_size():
    rec = load_recording("zara01", 0.1)
    assert rec.people == 148 and rec.slots == 20
    assert rec.duration_s == pytest.approx(360.5)
    assert set(SHIPPED) == {"students003", "zara01"}


@pytest.mark.parametrize("bad, says", [
    ("0\t1\t0.0\n", "line 1"),
    ("0\t1\t0.0\t0.0\nten\t1\t0.4\t0.0\n", "line 2"),
    ("0\t1\t0.0\tnan\n", "line 1"),
    ("# only a comment\n", "no trajectory rows"),
    ("0\t1\t0.0\t0.0\n0\t1\t0.1\t0.0\n10\t1\t0.2\t0.0\n", "two rows for one frame"),
])
def test_junk_in_a_trajectory_file_is_one_line_naming_the_file(tmp_path, bad, says):
    path = tmp_path / "junk.txt"
    path.write_text(bad)
    with pytest.raises(ConfigError, match=says) as err:
        load_recording(str(path), 0.1)
    assert str(path) in str(err.value) and "\n" not in str(err.value)


def test_a_missing_recording_is_named(tmp_path):
    with pytest.raises(ConfigError, match="neither a shipped recording"):
        load_recording(str(tmp_path / "nowhere.txt"), 0.1)


def test_gzipped_files_read_like_plain_ones(tmp_path, excerpt):
    gz = tmp_path / "excerpt.txt.gz"
    gz.write_bytes(gzip.compress(excerpt.read_bytes()))
    np.testing.assert_array_equal(load_recording(str(gz), 0.1).xy, load_recording(str(excerpt), 0.1).xy)


def _straight_route(length=60.0):
    from crowdpilot.sim.geometry import build_route

    return build_route([(length + 5.0, 0.0)], 1.2, length)


def test_the_replay_moves_people_exactly_as_recorded_whatever_the_car_does(excerpt):
    rec = load_recording(str(excerpt), 0.1)
    route = _straight_route()
    a = ReplayedCrowd(rec, route, np.random.default_rng(0))
    b = ReplayedCrowd(rec, route, np.random.default_rng(0))
    assert len(a) == a.tiles * rec.slots and a.tiles >= 2
    for step in range(1, 12):
        xy_a, v_a = a.at(step, (100.0, 100.0))  # a car far away
        xy_b, v_b = b.at(step, (100.0 + step, 100.0))  # another car, elsewhere
        np.testing.assert_array_equal(xy_a, xy_b)
        np.testing.assert_array_equal(v_a, v_b)
    # on the straight route, walking speeds are the recording's (1 m/s) where someone walks
    walking = np.hypot(*v_a.T) > 0
    np.testing.assert_allclose(np.hypot(*v_a[walking].T), 1.0, atol=1e-6)
    shown = xy_a[:, 0] < PARK_M - 1
    assert shown.any() and (np.abs(xy_a[shown, 1]) <= 1.5).all()  # the excerpt's 1 m either side of its middle


def test_nobody_appears_on_the_car(excerpt):
    rec = load_recording(str(excerpt), 0.1)
    route = _straight_route()
    free = ReplayedCrowd(rec, route, np.random.default_rng(1))
    xy, _ = free.at(0, (1e6, 0.0))
    there = xy[xy[:, 0] < PARK_M - 1]
    blocked = ReplayedCrowd(rec, route, np.random.default_rng(1))
    xy2, _ = blocked.at(0, tuple(there[0]))  # the car stands where someone would appear
    assert (xy2[:, 0] < PARK_M - 1).sum() == len(there) - 1


def test_the_world_with_a_recorded_crowd_keeps_its_other_people_and_counts_the_recorded_ones():
    from crowdpilot.expert.scripted import ScriptedExpert
    from crowdpilot.sim.regions import get_region
    from crowdpilot.sim.scenarios import Scenario, ScenarioConfig
    from crowdpilot.sim.world import World, WorldConfig

    region = get_region("train-1")
    plain = World(Scenario.CONFRONTING, region, 5, WorldConfig())
    world = World(Scenario.CONFRONTING, region, 5, WorldConfig(scenario=ScenarioConfig(recorded_crowd="zara01")))
    n = len(plain.specs)
    assert world.specs[:n] == plain.specs  # background, encounter people: as without the recording
    assert len(world.specs) == n + len(world.replay)
    np.testing.assert_array_equal(world.crowd.positions[:n], plain.crowd.positions)
    expert = ScriptedExpert()
    for _ in range(30):
        world.step(*expert.act(world.privileged()))
        if world.outcome is not None:
            break
    replayed = world.crowd.positions[n:]
    shown = replayed[:, 0] < PARK_M - 1
    assert shown.sum() >= 10  # zara01 has 20 slots a stretch; people are about
    # their velocities are the recording's steps (at most a brisk walk), the parked ones still
    speeds = np.hypot(*world.crowd.velocities[n:].T)
    assert speeds.max() < 3.0 and (speeds[~shown] == 0).all()


def test_an_unknown_recorded_crowd_is_refused_on_load():
    from crowdpilot.sim.scenarios import ScenarioConfig

    with pytest.raises(ConfigError, match="scenario.recorded_crowd"):
        ScenarioConfig(recorded_crowd="nowhere")
