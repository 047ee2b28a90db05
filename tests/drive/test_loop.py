"""The drive loop as a generator: episodes side by side end as they end alone."""

import numpy as np

from crowdpilot.drive.loop import DriveConfig, drive_episode, drive_side_by_side, drive_steps
from crowdpilot.expert import ScriptedExpert
from crowdpilot.labels import SubTask
from crowdpilot.policy.model import PolicyOutput
from crowdpilot.sim.env import CampusEnv
from crowdpilot.sim.scenarios import ScenarioConfig
from crowdpilot.sim.scene import CameraRig
from crowdpilot.sim.world import WorldConfig

WORLD = WorldConfig(scenario=ScenarioConfig(n_background=3), time_limit_s=20.0)


class PixelLearner:
    """Steers by the frame's brightness (so a frame mixed up between episodes shows), claims
    crossing on bright frames; answers one frame or a batch alike."""

    motion_gap = 0

    def __init__(self):
        self.batches: list[int] = []

    def _one(self, frame, subtask):
        level = float(frame.mean()) / 255.0
        g = SubTask.CROSSING if level > 0.5 else SubTask.PATH_FOLLOWING
        return PolicyOutput(g, 20.0 * (level - 0.45), 0.8, (0.25,) * 4, (), ())

    def __call__(self, frame, subtask):
        return self._one(frame, subtask)

    def decide_batch(self, inputs, subtasks):
        self.batches.append(len(inputs))
        return [self._one(f, g) for f, g in zip(inputs, subtasks, strict=True)]


def _envs(n, world=WORLD):
    return [CampusEnv(scenario="crossing", region="test-1", camera=CameraRig(width=32, height=24), world=world)
            for _ in range(n)]


def test_episodes_side_by_side_end_as_they_end_alone():
    jobs = [(3, "crossing", DriveConfig(takeover="return")), (4, "confronting", DriveConfig()),
            (5, "path_following", DriveConfig(gate=False, beta=0.3))]
    alone, ticks_alone = [], []
    env = _envs(1)[0]
    for seed, scenario, cfg in jobs:
        ticks = []
        alone.append(drive_episode(env, seed, ScriptedExpert(), PixelLearner(), cfg, ticks.append,
                                   options={"scenario": scenario}))
        ticks_alone.append(ticks)
    env.close()
    envs = _envs(3)
    ticks_side = [[] for _ in jobs]
    learner = PixelLearner()
    steps = [drive_steps(e, seed, ScriptedExpert(), True, cfg, ticks_side[i].append, options={"scenario": scenario})
             for i, (e, (seed, scenario, cfg)) in enumerate(zip(envs, jobs, strict=True))]
    side = drive_side_by_side(steps, learner)
    for e in envs:
        e.close()
    lengths = [len(t) for t in ticks_alone]
    assert len(set(lengths)) > 1  # they end at different steps, so the batch shrinks as they do
    # every step batched the episodes still running, in one call
    assert learner.batches == [sum(n > k for n in lengths) for k in range(max(lengths))]
    for a, b, ta, tb in zip(alone, side, ticks_alone, ticks_side, strict=True):
        assert a["outcome"] == b["outcome"] and a["interventions"] == b["interventions"]
        assert a["takeover_reasons"] == b["takeover_reasons"] and a["state"] == b["state"]
        assert [(t.executed, t.driver, t.intervention, t.learner) for t in ta] == \
               [(t.executed, t.driver, t.intervention, t.learner) for t in tb]
        assert all(np.array_equal(x.obs["center"], y.obs["center"]) for x, y in zip(ta, tb, strict=True))
    assert sum(a["interventions"] for a in alone) >= 1  # the gate fired somewhere


def test_the_expert_alone_asks_the_learner_nothing():
    env = _envs(1, WorldConfig(scenario=ScenarioConfig(n_background=3)))[0]
    steps = drive_steps(env, 3, ScriptedExpert(), learner_drives=False, options={"scenario": "crossing"})
    final = drive_side_by_side([steps], PixelLearner())[0]
    env.close()
    assert final["outcome"] == "success" and final["interventions"] == 0


def test_a_learner_that_reads_the_state_drives_a_world_that_renders_nothing():
    """A world without cameras hands the learner no frame (None): a state-reading learner (the expert
    perturbed, benchmarks/tolerance.py) is judged by the same gate; one that drives straight is not."""
    world = WorldConfig(scenario=ScenarioConfig(n_background=3))
    env = CampusEnv(scenario="confronting", region="train", world=world, render_cameras=False)
    frames = []

    def reads_state(frame, subtask):
        frames.append(frame)
        steer, speed = expert_driver.act(env.world.privileged())
        return PolicyOutput(SubTask.PATH_FOLLOWING, steer, speed, (), (), ())

    def straight(frame, subtask):
        return PolicyOutput(SubTask.PATH_FOLLOWING, 0.0, 1.2, (), (), ())

    expert_driver = ScriptedExpert(scenario=world.scenario)
    finals = []
    for learner in (reads_state, straight):
        expert_driver.reset()
        finals.append(drive_episode(env, 7, ScriptedExpert(scenario=world.scenario), learner,
                                    DriveConfig(assist_subtask=False), options={"scenario": "confronting"}))
    env.close()
    assert frames and all(f is None for f in frames)
    assert finals[0]["interventions"] == 0 and finals[0]["outcome"] == "success"
    assert finals[1]["ended_by_takeover"] and "pedestrian" in finals[1]["takeover_reasons"][0]
