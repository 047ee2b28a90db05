import numpy as np
import pytest

from crowdpilot.labels import Outcome, SubTask
from crowdpilot.sim.regions import Layout, RegionConfig, get_region
from crowdpilot.sim.scenarios import Scenario, ScenarioConfig
from crowdpilot.sim.world import World, WorldConfig

EMPTY = WorldConfig(scenario=ScenarioConfig(n_background=0))
# a region is data: a straight, wide, bare street made on the spot
STRAIGHT = RegionConfig("straight", "train", layout=Layout(path_width_m=(3.0, 3.0), max_curvature_per_m=0.0,
                                                            tree_spacing_m=0.0, wall_fraction=0.0))


def _drive_straight(world: World, speed: float, steps: int = 400):
    for _ in range(steps):
        terminated, truncated = world.step(0.0, speed)
        if terminated or truncated:
            break
    return world


def test_driving_into_a_standing_pedestrian_collides():
    w = _drive_straight(World(Scenario.PATH_FOLLOWING, STRAIGHT, 0, EMPTY, standing=((6.0, 0.0),)), 1.0)
    assert w.outcome is Outcome.COLLISION
    assert "pedestrian 0" in w.outcome_detail
    # contact happens when the footprint front reaches the person's surface, not earlier
    r = w.crowd.radius[0]
    assert w.car_s == pytest.approx(6.0 - r - w.cfg.car.half_length_m, abs=0.15)


def test_passing_a_standing_pedestrian_at_one_metre_does_not_collide():
    w = World(Scenario.PATH_FOLLOWING, STRAIGHT, 0, EMPTY, standing=((6.0, 1.0),))
    closest = np.inf
    for _ in range(200):
        terminated, truncated = w.step(0.0, 1.0)
        closest = min(closest, float(w._surface[0]))
        if terminated or truncated or w.car_s > 8.0:
            break
    assert w.outcome is None or w.outcome is not Outcome.COLLISION
    centre_gap = 1.0 - w.crowd.radius[0] - w.cfg.car.half_width_m
    assert closest == pytest.approx(centre_gap, abs=0.05)


def test_fast_crossing_pedestrian_is_caught_by_the_swept_test():
    # a person moving 3 m in one step through the car's footprint: both end points are clear
    w = World(Scenario.PATH_FOLLOWING, STRAIGHT, 0, EMPTY, standing=((0.3, 1.45),))
    original = w.crowd.step

    def push(pref, car_xy, car_v, placed=None):
        pref = pref.copy()
        pref[0] = np.array([0.0, -30.0])  # 3 m across the path in 0.1 s
        original(pref, car_xy, car_v, placed)

    w.crowd.step = push
    w.step(0.0, 0.0)
    assert w.outcome is Outcome.COLLISION
    assert w.outcome_detail.endswith("(background), the car standing")  # it walked into the stopped car


def test_same_seed_same_episode_and_metrics():
    def run(seed):
        w = World(Scenario.MIXED, get_region("test-2"), seed)
        trace = []
        for k in range(300):
            term, trunc = w.step(8.0 * np.sin(k / 9.0), 0.8)
            trace.append((w.car.x, w.car.y, w.crowd.positions.copy()))
            if term or trunc:
                break
        return trace, w.summary()

    (t1, m1), (t2, m2), (t3, _) = run(7), run(7), run(8)
    assert m1 == m2
    assert all(a[0] == b[0] and a[1] == b[1] and np.array_equal(a[2], b[2]) for a, b in zip(t1, t2, strict=True))
    assert not np.array_equal(t1[0][2], t3[0][2])


def test_off_path_terminates():
    w = World(Scenario.PATH_FOLLOWING, get_region("train-1"), 1, EMPTY)
    for _ in range(200):
        term, _ = w.step(10.0, 1.0)
        if term:
            break
    assert w.outcome is Outcome.OFF_PATH


def test_time_limit_truncates():
    w = World(Scenario.PATH_FOLLOWING, get_region("train-1"), 1, WorldConfig(time_limit_s=2.0))
    results = [w.step(0.0, 0.0) for _ in range(20)]
    assert results[19] == (False, True)
    assert w.outcome is Outcome.TIMEOUT
    assert w.t_s == pytest.approx(2.0)


def test_mixed_route_changes_sub_task_within_an_episode():
    from crowdpilot.expert import ScriptedExpert

    ex = ScriptedExpert()
    seen = []
    w = World(Scenario.MIXED, get_region("train-2"), 4)
    while w.outcome is None:
        w.step(*ex.act(w.privileged()))
        if not seen or seen[-1] != w.subtask:
            seen.append(w.subtask)
    kinds = {e.kind for e in w.encounters}
    assert len(w.encounters) >= 2
    assert kinds <= set(seen)
    assert seen[0] is SubTask.PATH_FOLLOWING and seen.count(SubTask.PATH_FOLLOWING) >= 2


def test_a_crosser_is_the_sub_task_only_from_when_it_sets_off():
    from crowdpilot.expert import ScriptedExpert
    from crowdpilot.sim.scenarios import Crossing

    ex = ScriptedExpert()
    # the label wherever the crosser is (the view rule is the next test's)
    anywhere = WorldConfig(scenario=ScenarioConfig(n_background=0, label_view_deg=360.0))
    w = World(Scenario.CROSSING, get_region("train-1"), 2, anywhere)
    enc = next(e for e in w.encounters if isinstance(e, Crossing))
    rows = []  # (label, crosser walking, metres to the crossing, expert speed m/s)
    while w.outcome is None:
        action = ex.act(w.privileged())
        rows.append((w.subtask, enc.started, enc.cross_s - w.car_s, action[1]))
        w.step(*action)
    labelled = [r for r in rows if r[0] is SubTask.CROSSING]
    assert w.outcome is Outcome.SUCCESS and len(labelled) >= 10 and all(r[1] for r in labelled)
    # standing beside the path within 10 m ahead, the crosser was a bystander, and the expert drove on
    waiting = [r for r in rows if not r[1] and r[2] <= 10.0]
    assert len(waiting) >= 30 and all(r[0] is SubTask.PATH_FOLLOWING and r[3] > 1.1 for r in waiting)
    first = rows.index(labelled[0])
    assert not rows[first - 1][1] and labelled[0][2] > 0  # from the step it set off, before the crossing
    assert min(r[3] for r in labelled) < 0.3  # and under the label, the expert yielded (cruise 1.2 m/s)


def _crossing_at_cruise(lead_m: tuple[float, float], region: str, seed: int) -> tuple[float | None, float | None]:
    """A car that keeps 1.2 m/s (the expert's steering) towards a crosser: (seconds from the crosser
    setting off until it is first within the centre camera's 75 degrees, until the gate first sees
    danger); None where it never happens."""
    from crowdpilot.expert import ScriptedExpert
    from crowdpilot.sim.scenarios import Crossing

    w = World(Scenario.CROSSING, get_region(region), seed,
              WorldConfig(scenario=ScenarioConfig(n_background=0, crossing_lead_m=lead_m)), layout_seed=7)
    ex = ScriptedExpert(scenario=w.cfg.scenario)
    enc = next(e for e in w.encounters if isinstance(e, Crossing))
    set_off = seen = None
    while w.outcome is None:
        state = w.privileged()
        steer, _ = ex.act(state)
        if enc.started:
            set_off = w.t_s if set_off is None else set_off
            if seen is None and _walker_in_view(w, enc.ped, 75.0):
                seen = w.t_s - set_off
            if ex.takeover(state, (steer, 1.2)).danger:
                return seen, w.t_s - set_off
        w.step(steer, 1.2)
    return seen, None


def test_a_crosser_is_in_view_before_a_car_that_does_not_yield_is_in_danger():
    cases = [(region, seed) for region in ("test-1", "train-2") for seed in range(3)]
    now = [_crossing_at_cruise(ScenarioConfig().crossing_lead_m, r, s) for r, s in cases]
    # every crossing is a conflict (a car at cruise meets the gate), and the crosser is seen first:
    # each at least the gate's reaction delay (0.3 s) before its danger, half of them over a second
    assert all(gate is not None and seen is not None and gate - seen >= 0.3 for seen, gate in now), now
    assert np.median([gate - seen for seen, gate in now]) >= 1.0, now
    # timed to arrive with the car, the crosser walked a collision course outside the image
    before = [_crossing_at_cruise((-1.0, 1.0), r, s) for r, s in cases]
    assert sum(seen is None or seen >= gate for seen, gate in before) >= 5, before


def test_a_crossing_lead_that_is_not_a_range_is_refused():
    from crowdpilot.errors import ConfigError

    with pytest.raises(ConfigError, match="crossing_lead_m"):
        ScenarioConfig(crossing_lead_m=(2.0, 1.0))


def _walker_in_view(w: World, ped: int, view_deg: float) -> bool:
    """Some part of the walker's body (a disc) within view_deg of the car's heading."""
    dx, dy = w.crowd.positions[ped] - (w.car.x, w.car.y)
    dist, r = float(np.hypot(dx, dy)), float(w.crowd.radius[ped])
    bearing = np.degrees(abs(np.angle(np.exp(1j * (np.arctan2(dy, dx) - w.car.yaw)))))
    return dist <= r or bearing - np.degrees(np.arcsin(r / dist)) <= view_deg / 2


@pytest.mark.parametrize("scenario, kind", [(Scenario.CONFRONTING, SubTask.CONFRONTING),
                                            (Scenario.CROSSING, SubTask.CROSSING)])
def test_the_label_names_an_encounter_only_while_its_walker_is_in_view(scenario, kind):
    from crowdpilot.expert import ScriptedExpert

    runs = {}
    # the crosser timed to arrive with the car, so it walks outside the image (as before crossing_lead_m)
    lead = (-1.0, 1.0) if scenario is Scenario.CROSSING else ScenarioConfig().crossing_lead_m
    for view in (75.0, 360.0):  # the same episode, the expert driving, labelled both ways
        w = World(scenario, get_region("train-1"), 2, WorldConfig(scenario=ScenarioConfig(
            n_background=0, label_view_deg=view, crossing_lead_m=lead)))
        ex, rows = ScriptedExpert(), []
        ped = w.encounters[0].ped
        while w.outcome is None:
            action = ex.act(w.privileged())
            rows.append((w.subtask, _walker_in_view(w, ped, 75.0), action))
            w.step(*action)
        runs[view] = (w.outcome, rows)
    (out75, in_view), (out360, anywhere) = runs[75.0], runs[360.0]
    assert out75 is out360 is Outcome.SUCCESS
    assert [r[2] for r in in_view] == [r[2] for r in anywhere]  # the label does not steer the expert
    assert all(r[1] for r in in_view if r[0] is kind)
    changed = [(a, b) for a, b in zip(in_view, anywhere, strict=True) if a[0] != b[0]]
    # the labels differ exactly where the walker was out of the image: there, path following
    assert len(changed) >= 5
    assert all(a[0] is SubTask.PATH_FOLLOWING and b[0] is kind and not a[1] for a, b in changed)


def test_a_view_angle_out_of_range_is_refused():
    from crowdpilot.errors import ConfigError

    with pytest.raises(ConfigError, match="label_view_deg"):
        ScenarioConfig(label_view_deg=0.0)


def test_a_waiting_leader_is_confronting_until_it_sets_off_and_the_expert_starts_to_pass_it():
    from crowdpilot.expert import ScriptedExpert
    from crowdpilot.sim.scenarios import Following

    anywhere = WorldConfig(scenario=ScenarioConfig(n_background=0, label_view_deg=360.0))
    w = World(Scenario.PEDESTRIAN_FOLLOWING, get_region("train-1"), 3, anywhere)
    enc = next(e for e in w.encounters if isinstance(e, Following))
    ex = ScriptedExpert()
    rows = []  # (label, leader walking, the car's offset from the leader's line in metres)
    while w.outcome is None:
        rows.append((w.subtask, enc.t_start is not None, abs(w.car_d - enc.lane_d)))
        w.step(*ex.act(w.privileged()))
    assert w.outcome is Outcome.SUCCESS
    waiting = [r for r in rows if not r[1] and r[0] is not SubTask.PATH_FOLLOWING]
    walking = [r for r in rows if r[1]]
    assert len(waiting) >= 10 and all(r[0] is SubTask.CONFRONTING for r in waiting)
    assert sum(r[0] is SubTask.PEDESTRIAN_FOLLOWING for r in walking) >= 100
    assert SubTask.CONFRONTING not in {r[0] for r in walking}
    # by the step it set off the car had moved aside from the leader's line, as from an oncoming walker's
    set_off = rows.index(walking[0])
    assert rows[0][2] < 0.2 and rows[set_off - 1][2] > 0.6
