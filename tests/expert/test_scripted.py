import collections

import numpy as np
import pytest

from crowdpilot.expert import ScriptedExpert
from crowdpilot.expert.rollout import expert_episode
from crowdpilot.labels import Outcome, SubTask
from crowdpilot.sim.car import step_car
from crowdpilot.sim.env import CampusEnv
from crowdpilot.sim.regions import get_region
from crowdpilot.sim.scenarios import Scenario, ScenarioConfig
from crowdpilot.sim.world import World, WorldConfig


@pytest.mark.parametrize("split", ["train", "test"])
@pytest.mark.parametrize("scenario", [s.value for s in Scenario])
def test_expert_solves_at_least_98_percent_of_50_seeded_episodes(scenario, split):
    env = CampusEnv(scenario=scenario, region=split, render_cameras=False)
    expert = ScriptedExpert()
    outcomes = collections.Counter(expert_episode(env, expert, seed)["outcome"] for seed in range(50))
    assert outcomes["success"] >= 49, outcomes


def _world_with_gate_state(standing_s: float):
    cfg = WorldConfig(scenario=ScenarioConfig(n_background=0))
    w = World(Scenario.PATH_FOLLOWING, get_region("train-3"), 0, cfg, standing=((standing_s, 0.0),))
    return w


def test_gate_fires_after_the_reaction_delay_when_the_learner_drives_at_a_person():
    ex = ScriptedExpert()
    w = _world_with_gate_state(8.0)
    fired_at, danger_at = None, None
    while w.outcome is None and fired_at is None:
        verdict = ex.takeover(w.privileged(), (0.0, 1.2))
        if verdict.danger and danger_at is None:
            danger_at = w.t_s
            assert "pedestrian 0" in verdict.reason
        if verdict.fire:
            fired_at = w.t_s
        w.step(0.0, 1.2)
    assert danger_at is not None and fired_at is not None
    assert fired_at - danger_at == pytest.approx(ex.cfg.reaction_delay_s)
    assert w.outcome is None  # the human is in time: contact has not happened yet


def test_gate_stays_quiet_while_the_expert_drives():
    ex = ScriptedExpert()
    gate = ScriptedExpert()
    env = CampusEnv(scenario="mixed", region="train-4", render_cameras=False)
    fires = 0
    steps = 0
    for seed in range(5):
        ex.reset()
        gate.reset()
        _, info = env.reset(seed=seed)
        while True:
            action = ex.act(info["state"])
            fires += gate.takeover(info["state"], action, action).fire
            _, _, term, trunc, info = env.step(action)
            steps += 1
            if term or trunc:
                break
    assert fires / steps < 0.01


def test_gate_fires_on_a_sustained_action_error():
    ex = ScriptedExpert()
    w = World(Scenario.PATH_FOLLOWING, get_region("train-3"), 1, WorldConfig(scenario=ScenarioConfig(n_background=0)))
    verdicts = []
    for _ in range(15):
        state = w.privileged()
        expert_action = ex.act(state)
        verdicts.append(ex.takeover(state, (expert_action[0], 0.0), expert_action))  # stands still
        w.step(*expert_action)
    first = next(i for i, v in enumerate(verdicts) if v.fire)
    assert "differs from the expert" in verdicts[first].reason
    assert first * 0.1 >= ex.cfg.gate_error_duration_s - 1e-9


def test_expert_labels_and_actions_per_sub_task():
    ex = ScriptedExpert()
    w = World(Scenario.CROSSING, get_region("test-1"), 3)
    speeds = collections.defaultdict(list)
    while w.outcome is None:
        s = w.privileged()
        assert ex.subtask(s) is s.subtask
        steer, speed = ex.act(s)
        assert -50 <= steer <= 50 and 0 <= speed <= 1.5
        speeds[s.subtask].append(speed)
        w.step(steer, speed)
    assert w.outcome is Outcome.SUCCESS
    assert min(speeds[SubTask.CROSSING]) < 0.3 < np.mean(speeds[SubTask.PATH_FOLLOWING])  # it yielded


def test_gate_names_the_first_step_of_the_horizon_that_leaves_the_path():
    ex = ScriptedExpert()
    w = _world_with_gate_state(20.0)
    for _ in range(20):  # up to speed, 2 s along the centre line, then 0.8 s turning left
        w.step(0.0, 1.2)
    for _ in range(8):
        w.step(15.0, 1.2)
    state = w.privileged()
    firsts = []
    for steer in (-15.0, 0.0, 5.0, 20.0):
        # the reference: the held action stepped one period at a time, each pose projected alone
        car, first = state.car, None
        for k in range(int(round(ex.cfg.gate_horizon_s / ex.car.dt_s))):
            car = step_car(car, steer, 1.2, ex.car)
            _, d, _ = state.route.project(np.array([car.x, car.y]))
            if abs(d) > state.route.half_width_m - ex.cfg.gate_path_margin_m:
                first = k
                break
        firsts.append(first)
        verdict = ex.takeover(state, (steer, 1.2))
        if first is None:
            assert not verdict.danger, (steer, verdict.reason)
        else:
            assert verdict.reason == f"about to leave the path in {(first + 1) * ex.car.dt_s:.1f} s"
    assert firsts[0] is None and firsts[1] is None and None not in firsts[2:], firsts


def test_the_bypass_side_is_decided_once_bypass_start_m_before_the_walker_and_kept():
    ex = ScriptedExpert()
    w = World(Scenario.CONFRONTING, get_region("train-1"), 4, WorldConfig(scenario=ScenarioConfig(n_background=0)))
    seen = []  # (metres ahead, decided side, walker's offset m) per step, until the walker is passed
    while w.outcome is None:
        s = w.privileged()
        enc = next(e for e in s.encounters if e.kind is SubTask.CONFRONTING)
        if enc.done or enc.ped_s < s.car_s:
            break
        w.step(*ex.act(s))
        seen.append((enc.ped_s - s.car_s, ex.decided_side(enc.ped), enc.ped_d))
    before = [side for ahead, side, _ in seen if ahead > ex.cfg.bypass_start_m]
    after = [(side, d) for ahead, side, d in seen if ahead <= ex.cfg.bypass_start_m]
    assert before and all(side is None for side in before)
    assert after and len({side for side, _ in after}) == 1  # decided once, kept
    assert after[0][0] == (-1.0 if after[0][1] > 0 else 1.0)  # away from the walker's side of the centre line
