import json
from dataclasses import replace

import pytest
from helpers import StraightLearner, person_ahead

from crowdpilot.drive.loop import answer_steps
from crowdpilot.evaluation.protocol import Attempt, ProtocolConfig, attempt_steps, drive_attempt, plan_attempts
from crowdpilot.sim.env import CampusEnv
from crowdpilot.sim.scenarios import ScenarioConfig
from crowdpilot.sim.scene import CameraRig
from crowdpilot.sim.world import WorldConfig

# module-scoped fixtures: this module's tests share one worker (pyproject: --dist loadgroup)
pytestmark = pytest.mark.xdist_group("evaluation.test_protocol")

WORLD = WorldConfig(scenario=ScenarioConfig(n_background=0))


def _attempt(road, scenario="path_following", **kw):
    return Attempt("unused.pt", "policy-000", 0, road, scenario, 0, 3, 7, 1.3, WORLD, **kw)


def _env(road):
    return CampusEnv(scenario="path_following", region=road, camera=CameraRig(width=32, height=24), world=WORLD)


def test_a_takeover_ends_the_attempt_and_its_time_is_the_twi(straight_region, monkeypatch):
    person_ahead(monkeypatch)
    env = _env(straight_region)
    ticks = []
    learner = StraightLearner()
    rec = drive_attempt(env, lambda frame, g: ticks.append(env.world.t_s) or learner(frame, g),
                        _attempt(straight_region))
    env.close()
    assert rec["outcome"] == "intervention" and not rec["success"] and rec["interventions"] == 1
    assert rec["takeover_reason"].startswith("predicted to come within")  # the person straight ahead
    assert not rec["censored"]
    # the takeover came at the last step the learner proposed an action for
    assert rec["twi_s"] == pytest.approx(ticks[-1]) and 4.5 < rec["twi_s"] < 7.5
    assert rec["duration_s"] == pytest.approx(rec["twi_s"] + 0.1)
    assert rec["walk_time_s"] == pytest.approx(rec["route_length_m"] / 1.3)


def test_an_observer_sees_every_tick_of_the_attempt_up_to_the_takeover(straight_region, monkeypatch):
    """The diagnostics' hook (benchmarks/encounter_trace.py): the attempt and its record unchanged."""
    person_ahead(monkeypatch)
    env = _env(straight_region)
    seen = []
    rec = answer_steps(attempt_steps(env, _attempt(straight_region), seen.append), StraightLearner())
    env.close()
    assert [t.index for t in seen] == list(range(len(seen))) and len(seen) > 40
    assert [t.intervention for t in seen].count(True) == 1 and seen[-1].intervention
    assert rec["twi_s"] == pytest.approx(seen[-1].info["state"].t_s)
    env = _env(straight_region)
    assert drive_attempt(env, StraightLearner(), _attempt(straight_region)) == rec
    env.close()


def test_an_attempt_nobody_takes_over_is_censored_at_its_length(straight_region):
    env = _env(straight_region)
    rec = drive_attempt(env, StraightLearner(), _attempt(straight_region))
    env.close()
    assert rec["outcome"] == "success" and rec["success"] and rec["interventions"] == 0
    assert rec["takeover_reason"] is None
    assert rec["censored"] and rec["twi_s"] == rec["duration_s"] == rec["metrics"]["time_s"]
    # 1 m/s (after the speed lag) over the whole route
    assert rec["route_length_m"] - 1.0 < rec["duration_s"] < rec["route_length_m"] + 2.0
    assert rec["metrics"]["collision"] is False


def test_in_an_attempt_the_meta_controller_picks_the_head_that_acts(straight_region, monkeypatch):
    """No mu* from the expert reaches the policy on a test road (it does while collecting)."""
    person_ahead(monkeypatch)
    env = _env(straight_region)
    given = []
    learner = StraightLearner()
    drive_attempt(env, lambda frame, g: given.append(g) or learner(frame, g), _attempt(straight_region))
    env.close()
    assert len(given) > 40 and set(given) == {None}


def test_with_the_oracle_sub_task_the_head_of_mu_star_acts_and_the_meta_controller_is_still_counted(
        straight_region):
    """The diagnostic that measures the sub-task policies alone: every query carries mu*."""
    from crowdpilot.labels import SubTask

    env = _env(straight_region)
    given = []
    learner = StraightLearner()
    rec = drive_attempt(env, lambda frame, g: given.append(g) or learner(frame, g),
                        _attempt(straight_region, "confronting", oracle_subtask=True))
    env.close()
    assert len(given) > 40 and None not in given
    assert set(given) == {SubTask.PATH_FOLLOWING, SubTask.CONFRONTING}  # mu* as the walker comes within range
    frames, named = rec["metrics"]["encounter_frames"], rec["metrics"]["encounter_frames_named"]
    assert frames > 0 and named == 0  # the straight learner's meta-controller never names the encounter
    assert rec["oracle_subtask"] is True
    assert "oracle_subtask" not in drive_attempt(_env(straight_region), StraightLearner(), _attempt(straight_region))
    cfg = ProtocolConfig(roads=("train-1",), attempts=1, scenarios=("confronting",), inference="torch")
    assert [j.oracle_subtask for j in plan_attempts([("p", 0, "p.pt")], cfg, oracle_subtask=True)] == [True]


def test_an_evaluation_folder_holds_one_kind_of_attempt(tmp_path):
    from crowdpilot.errors import RunError
    from crowdpilot.evaluation.protocol import evaluate_policies

    cfg = ProtocolConfig(roads=("train-1",), attempts=1, scenarios=("confronting",), inference="torch")
    (tmp_path / "attempts.jsonl").write_text(json.dumps(
        {"policy": "p", "road": "train-1", "scenario": "confronting", "attempt": 0}) + "\n")
    with pytest.raises(RunError, match=r"line 1 is an attempt without mu\*'s head acting"):
        evaluate_policies([("p", 0, "p.pt")], tmp_path, cfg, WORLD, clips=False, oracle_subtask=True)


def test_attempts_are_planned_with_the_same_people_for_every_policy():
    cfg = ProtocolConfig(roads=("test-1", "test-2"), attempts=3, scenarios=("crossing", "path_following"))
    jobs = plan_attempts([("policy-000", 0, "a.pt"), ("policy-001", 1, "b.pt")], cfg)
    assert len(jobs) == 2 * 2 * 2 * 3 and len({j.key for j in jobs}) == len(jobs)
    seeds = {}
    for j in jobs:
        seeds.setdefault(j.policy, []).append((j.road, j.scenario, j.attempt, j.seed))
    assert seeds["policy-000"] == seeds["policy-001"]
    assert len({s for _, _, _, s in seeds["policy-000"]}) == 2 * 3  # per road and attempt
    assert {j.layout_seed for j in jobs} == {7}


def test_a_road_keeps_its_layout_across_attempts():
    from crowdpilot.sim.regions import get_region
    from crowdpilot.sim.scenarios import Scenario
    from crowdpilot.sim.world import World

    region = get_region("test-2")
    a, b = (World(Scenario.PATH_FOLLOWING, region, seed, WORLD, layout_seed=7) for seed in (1, 2))
    c = World(Scenario.PATH_FOLLOWING, region, 1, WORLD)
    assert (a.route.xy == b.route.xy).all()
    assert a.route.xy.shape != c.route.xy.shape or not (a.route.xy == c.route.xy).all()


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    from crowdpilot.learning.bc import new_policy
    from crowdpilot.policy.checkpoint import save_checkpoint
    from crowdpilot.policy.model import PolicyConfig

    path = tmp_path_factory.mktemp("ck") / "policy-000.pt"
    save_checkpoint(path, new_policy(PolicyConfig(image_height=48, image_width=64, crop_top=8, hidden=16), seed=1),
                    None, training={"complete": True})
    return path


def test_backends_give_identical_results_and_an_interrupted_evaluation_resumes(tiny_checkpoint, tmp_path):
    from crowdpilot.drive.parallel import Backend
    from crowdpilot.evaluation.protocol import evaluate_policies

    cfg = ProtocolConfig(roads=("test-1", "test-3"), attempts=1, scenarios=("crossing", "path_following"))
    policies = [("policy-000", 0, str(tiny_checkpoint))]
    runs = {}
    # one attempt a job in this process; two side by side (one batch a step) on each of two workers;
    # all four side by side in one job
    for name, kind, n in (("serial", "serial", 1), ("local", "local", 2), ("batch", "serial", 4)):
        runs[name] = evaluate_policies(policies, tmp_path / name, replace(cfg, side_by_side=n), WORLD,
                                       Backend(kind=kind, workers=2))
    assert runs["serial"]["attempts"] == runs["local"]["attempts"] == runs["batch"]["attempts"]
    assert len(runs["serial"]["attempts"]) == 4
    assert len({(a["duration_s"], a["outcome"]) for a in runs["serial"]["attempts"]}) > 1
    clips = json.loads((tmp_path / "serial" / "clips.json").read_text())["clips"]
    assert len(clips) == 1 and (tmp_path / "serial" / clips[0]["file"]).stat().st_size > 1000
    # cut the log inside its last line, as a kill would: that attempt runs again, the others not
    log = tmp_path / "serial" / "attempts.jsonl"
    lines = log.read_text().splitlines()
    log.write_text("\n".join(lines[:2]) + "\n" + lines[2][:40])
    progress = []
    again = evaluate_policies(policies, tmp_path / "serial", replace(cfg, side_by_side=3), WORLD,
                              Backend(kind="serial"), on_attempt=lambda done, total: progress.append((done, total)))
    assert progress[0] == (2, 4) and progress[-1] == (4, 4)
    assert again["attempts"] == runs["serial"]["attempts"]


def test_ray_backend_gives_the_same_attempts(tiny_checkpoint, tmp_path):
    pytest.importorskip("ray")
    from crowdpilot.drive.parallel import Backend
    from crowdpilot.evaluation.protocol import evaluate_policies

    cfg = ProtocolConfig(roads=("test-2",), attempts=2, scenarios=("confronting",), clips_per_policy=0)
    policies = [("policy-000", 0, str(tiny_checkpoint))]
    serial = evaluate_policies(policies, tmp_path / "serial", cfg, WORLD, Backend(kind="serial"), clips=False)
    ray = evaluate_policies(policies, tmp_path / "ray", cfg, WORLD, Backend(kind="ray", ray_address="local", workers=2),
                            clips=False)
    assert serial["attempts"] == ray["attempts"]


def test_attempts_are_grouped_by_policy_in_plan_order():
    from crowdpilot.evaluation.protocol import attempt_groups

    cfg = ProtocolConfig(roads=("test-1",), attempts=3, scenarios=("crossing",))
    jobs = plan_attempts([("policy-000", 0, "a.pt"), ("policy-001", 1, "b.pt")], cfg)
    groups = attempt_groups(jobs, 2)
    assert [[(j.policy, j.attempt) for j in g] for g in groups] == [
        [("policy-000", 0), ("policy-000", 1)], [("policy-000", 2)], [("policy-001", 0), ("policy-001", 1)],
        [("policy-001", 2)]]
    assert [j for g in attempt_groups(jobs, 8) for j in g] == jobs and len(attempt_groups(jobs, 8)) == 2


def test_the_record_counts_the_encounter_frames_the_meta_controller_named(straight_region):
    """An oncoming walker: of the learner's frames while mu* is confronting, those it named so."""
    from crowdpilot.expert import ScriptedExpert
    from crowdpilot.labels import SubTask
    from crowdpilot.policy.model import PolicyOutput

    env = _env(straight_region)
    driver = ScriptedExpert(scenario=WORLD.scenario)
    tally = {"frames": 0, "named": 0, "steps": 0}

    def learner(frame, g):
        state = env.world.privileged()
        tally["steps"] += 1
        named = state.subtask if tally["steps"] % 3 else SubTask.PEDESTRIAN_FOLLOWING
        if state.subtask is not SubTask.PATH_FOLLOWING:
            tally["frames"] += 1
            tally["named"] += named == state.subtask
        steer, speed = driver.act(state)
        return PolicyOutput(named, steer, speed, (0.25,) * 4, (), ())

    rec = drive_attempt(env, learner, _attempt(straight_region, "confronting"))
    env.close()
    m = rec["metrics"]
    assert rec["success"] and m["encounter_frames"] == tally["frames"] > 20
    assert m["encounter_frames_named"] == tally["named"]
    assert 0.55 * tally["frames"] < tally["named"] < 0.8 * tally["frames"]  # two steps in three
