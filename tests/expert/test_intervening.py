"""Learn-from-intervention with an intervening expert (a person): a scripted sequence of their inputs
drives the drive loop, the recorder and the LfI labeller; what they did not give stays unlabelled."""

import math

import numpy as np
import pytest
from helpers import StraightLearner

from crowdpilot.data.store import EpisodeStore
from crowdpilot.drive.loop import DriveConfig, drive_episode
from crowdpilot.errors import ConfigError
from crowdpilot.expert.contract import ExpertInput, ExpertView, InterveningExpert
from crowdpilot.labels import Driver, SubTask
from crowdpilot.learning.aggregate import episode_counts
from crowdpilot.learning.backtrack import WEIGHTS
from crowdpilot.learning.methods import Backtracking, meta_mask
from crowdpilot.learning.rollouts import EpisodeRecorder
from crowdpilot.sim.env import CampusEnv
from crowdpilot.sim.scenarios import ScenarioConfig
from crowdpilot.sim.scene import CameraRig
from crowdpilot.sim.world import WorldConfig

L, K = 5, 3
TAKEOVER = 20  # the step the person takes over at
HELD = {20: (5.0, 0.9), 21: (10.0, 0.8), 22: (15.0, 0.7), 23: (15.0, 0.6), 24: (12.0, 0.6)}  # hands back at 25


class ScriptedPerson:
    """An intervening expert whose inputs are fixed per step; it keeps what it was shown."""

    correction_ticks = K

    def __init__(self, held: dict[int, tuple[float, float]] | None = None,
                 named: dict[int, SubTask] | None = None):
        self.held, self.named = held or {}, named or {}
        self.views: list[ExpertView] = []

    def reset(self) -> None:
        self.views = []

    def poll(self, view: ExpertView) -> ExpertInput:
        self.views.append(view)
        action = self.held.get(view.index)
        return ExpertInput(action is not None, action, self.named.get(view.index), "scripted person")


def _env(region, seconds=4.0):
    return CampusEnv(scenario="path_following", region=region, camera=CameraRig(width=32, height=24),
                     world=WorldConfig(scenario=ScenarioConfig(n_background=0), time_limit_s=seconds))


def _drive(region, person, takeover="return", learner=None, seconds=4.0):
    env = _env(region, seconds)
    rec = EpisodeRecorder(Backtracking(L, WEIGHTS["linear"], correction_ticks=person.correction_ticks))
    final = drive_episode(env, 0, person, learner or StraightLearner(), DriveConfig(takeover=takeover), rec)
    env.close()
    return final, rec


def _store(tmp_path, rec, source="lfi"):
    store = EpisodeStore.create(tmp_path / "s", 32, 24)
    with store.writer(source=source, iteration=1, seed=0, expert="scripted person") as w:
        for f, im, st in zip(rec.frames, rec.images, rec.targets, strict=True):
            w.add(f, im, st)
        episode = w.commit()
    return store, episode


def test_a_scripted_person_satisfies_the_contract():
    assert isinstance(ScriptedPerson(), InterveningExpert)
    with pytest.raises(ValueError, match="exactly while holding"):
        ExpertInput(True, None)
    with pytest.raises(ValueError, match="finite"):
        ExpertInput(True, (math.nan, 1.0))


def test_a_takeover_at_a_known_step_relabels_exactly_the_last_L_frames_and_records_the_correction(straight_region):
    person = ScriptedPerson(HELD)
    final, rec = _drive(straight_region, person)
    frames = rec.frames
    assert len(frames) == 40 and final["interventions"] == 1 and not final["ended_by_takeover"]
    assert final["takeover_reasons"] == ["scripted person"]
    assert [i for i, f in enumerate(frames) if f.intervention] == [TAKEOVER]
    assert [i for i, f in enumerate(frames) if f.driver == int(Driver.EXPERT)] == list(HELD)
    # the learner drove before and after (its action executed), the person while holding (theirs)
    for i, f in enumerate(frames):
        want = HELD.get(i, (0.0, 1.0))
        assert (f.executed_steer_deg, f.executed_speed_mps) == pytest.approx(want)
    labelled = [i for i, f in enumerate(frames) if not np.isnan(f.target_steer_deg)]
    assert labelled == list(range(TAKEOVER - L, TAKEOVER)) + list(HELD)
    # the correction is the person's action on their K-th step of holding, against the learner's at the takeover
    correction = HELD[TAKEOVER + K - 1]
    learner_at = (frames[TAKEOVER].learner_steer_deg, frames[TAKEOVER].learner_speed_mps)
    for k in range(1, L + 1):
        f, w = frames[TAKEOVER - k], 1 - k / L
        assert f.target_steer_deg == pytest.approx(f.learner_steer_deg + w * (correction[0] - learner_at[0]))
        assert f.target_speed_mps == pytest.approx(f.learner_speed_mps + w * (correction[1] - learner_at[1]))
    for i, action in HELD.items():  # the frames the person drove carry their own actions
        assert (frames[i].target_steer_deg, frames[i].target_speed_mps) == pytest.approx(action)
        assert (frames[i].expert_steer_deg, frames[i].expert_speed_mps) == pytest.approx(action)
    # what the person did not give is not made up: no expert action, no mu*, off the labelled frames
    for i, f in enumerate(frames):
        if i not in HELD:
            assert np.isnan(f.expert_steer_deg) and np.isnan(f.expert_speed_mps)
        # labelled frames go to the head the meta-controller chose (the person named none)
        assert f.subtask_expert == (int(SubTask.PATH_FOLLOWING) if i in labelled else -1)


def test_handing_back_sooner_than_the_correction_steps_uses_the_last_held_action(straight_region):
    held = {TAKEOVER: (8.0, 0.5), TAKEOVER + 1: (20.0, 0.4)}  # two steps, fewer than K
    _, rec = _drive(straight_region, ScriptedPerson(held))
    f = rec.frames[TAKEOVER - 1]  # k = 1: w = 1 - 1/L
    assert f.target_steer_deg == pytest.approx((1 - 1 / L) * 20.0)
    assert f.target_speed_mps == pytest.approx(1.0 + (1 - 1 / L) * (0.4 - 1.0))


def test_under_restart_the_episode_ends_when_the_person_hands_back(straight_region):
    final, rec = _drive(straight_region, ScriptedPerson(HELD), takeover="restart")
    assert final["ended_by_takeover"] and final["interventions"] == 1
    assert len(rec.frames) == max(HELD) + 1  # the step they let go of is not driven
    assert rec.frames[-1].driver == int(Driver.EXPERT)


def test_a_named_sub_task_lands_in_d_h_with_the_frames_it_covers(straight_region, tmp_path):
    from crowdpilot.learning.augment import AugmentConfig
    from crowdpilot.learning.bc import new_policy
    from crowdpilot.learning.dataset import cache_samples
    from crowdpilot.policy.model import PolicyConfig

    named = {i: SubTask.CROSSING for i in range(8, 13)} | {30: SubTask.PATH_FOLLOWING}  # wrong 8..12, right at 30
    asked = []

    def learner(frame, subtask, inner=StraightLearner()):
        asked.append(subtask)
        return inner(frame, subtask)

    person = ScriptedPerson(named=named)
    final, rec = _drive(straight_region, person, learner=learner)
    assert final["interventions"] == 0
    # the person saw each step's frame and the meta-controller's choice before answering
    assert [v.index for v in person.views] == list(range(40))
    assert all(v.learner.subtask is SubTask.PATH_FOLLOWING and v.obs["center"].shape == (24, 32, 3)
               for v in person.views)
    # while collecting, the learner acts with the head of the sub-task named the step before
    assert [i for i, g in enumerate(asked) if g is SubTask.CROSSING] == list(range(9, 14))
    store, ep = _store(tmp_path, rec)
    table = store.frames(ep)
    task = table.column("subtask_expert").to_numpy()
    assert [i for i, g in enumerate(task) if g >= 0] == [*range(8, 13), 30]
    assert all(task[i] == int(SubTask.CROSSING) for i in range(8, 13)) and task[30] == int(SubTask.PATH_FOLLOWING)
    mask = meta_mask("lfi", task, table.column("subtask_learner").to_numpy(), table.column("driver").to_numpy())
    assert list(np.flatnonzero(mask)) == list(range(8, 13))
    counts = episode_counts(store, ep)
    assert counts["d_h"] == 5 and sum(counts["d_g"].values()) == 0 and counts["expert_labelled_frames"] == 5
    # training reads them as it reads the scripted expert's: five meta-controller samples, no action target
    model = new_policy(PolicyConfig(image_height=24, image_width=32, crop_top=4, hidden=16, freeze_until="layer1"), 0)
    samples = cache_samples(store, [ep], model, AugmentConfig(side_cameras=False, flip=False))
    assert len(samples) == 5 and set(samples.subtask.tolist()) == {int(SubTask.CROSSING)}
    assert bool(np.isnan(samples.steer_deg.numpy()).all()) and samples.meta_weight.tolist() == [1.0] * 5


def test_without_a_takeover_or_a_naming_nothing_is_labelled(straight_region, tmp_path):
    from crowdpilot.learning.augment import AugmentConfig
    from crowdpilot.learning.bc import new_policy
    from crowdpilot.learning.dataset import cache_samples
    from crowdpilot.policy.model import PolicyConfig

    final, rec = _drive(straight_region, ScriptedPerson())
    assert final["interventions"] == 0 and final["outcome"] == "timeout"
    store, ep = _store(tmp_path, rec)
    table = store.frames(ep)
    for column in ("expert_steer_deg", "expert_speed_mps", "target_steer_deg", "target_speed_mps"):
        assert np.isnan(table.column(column).to_numpy()).all()
    assert (table.column("subtask_expert").to_numpy() == -1).all()
    assert (table.column("driver").to_numpy() == int(Driver.LEARNER)).all()
    counts = episode_counts(store, ep)
    assert counts["d_h"] == 0 and sum(counts["d_g"].values()) == 0 and counts["expert_labelled_frames"] == 0
    model = new_policy(PolicyConfig(image_height=24, image_width=32, crop_top=4, hidden=16, freeze_until="layer1"), 0)
    assert len(cache_samples(store, [ep], model, AugmentConfig(side_cameras=False, flip=False))) == 0


def test_a_person_cannot_stand_in_for_every_step_labels(straight_region, tmp_path):
    from crowdpilot.learning.dagger_config import DaggerConfig
    from crowdpilot.learning.rollouts import collect_iteration

    env = _env(straight_region)
    with pytest.raises(ValueError, match="beta"):
        drive_episode(env, 0, ScriptedPerson(), StraightLearner(), DriveConfig(gate=False, beta=0.5))
    with pytest.raises(ValueError, match="learner"):
        drive_episode(env, 0, ScriptedPerson(), None)
    env.close()
    store = EpisodeStore.create(tmp_path / "s", 32, 24)
    with pytest.raises(ConfigError, match="dagger.method='dagger'.*intervening expert"):
        collect_iteration(store, tmp_path / "none.pt", 1, DaggerConfig(method="dagger"), expert=ScriptedPerson())
    assert store.episode_ids() == []


def test_an_iteration_driven_by_a_person_is_stored_and_trained_on_like_the_scripted_experts(tmp_path):
    """collect_iteration with a person: their episodes are keyed as the scripted expert's (resumable),
    say who the expert was, and are what the next training reads."""
    from crowdpilot.learning.aggregate import training_episodes
    from crowdpilot.learning.augment import AugmentConfig
    from crowdpilot.learning.bc import new_policy
    from crowdpilot.learning.dagger_config import DaggerConfig
    from crowdpilot.learning.dataset import cache_samples
    from crowdpilot.learning.rollouts import collect_iteration
    from crowdpilot.policy.checkpoint import save_checkpoint
    from crowdpilot.policy.model import PolicyConfig

    policy = PolicyConfig(image_height=24, image_width=32, crop_top=4, hidden=16, freeze_until="layer1")
    save_checkpoint(tmp_path / "p.pt", new_policy(policy, 0))
    world = WorldConfig(scenario=ScenarioConfig(n_background=0), time_limit_s=3.0)
    store = EpisodeStore.create(tmp_path / "s", 32, 24)
    cfg = DaggerConfig(iterations=1, episodes_per_iteration=2, backtrack_length=L, inference="torch",
                       scenarios=("path_following",), regions=("train-1",))
    person = ScriptedPerson(held={10: (5.0, 0.5), 11: (10.0, 0.5), 12: (10.0, 0.5)},
                            named={5: SubTask.CONFRONTING})
    ids = collect_iteration(store, tmp_path / "p.pt", 1, cfg, world, expert=person, expert_name="keyboard")
    assert len(ids) == 2
    for ep in ids:
        meta = store.meta(ep)
        assert meta["expert"] == "keyboard" and meta["source"] == "lfi" and meta["iteration"] == 1
        assert meta["ended_by_takeover"] and meta["interventions"] == 1 and meta["n_frames"] == 13
        counts = episode_counts(store, ep)
        assert sum(counts["d_g"].values()) == L + 3  # the relabelled L and the person's three
    assert collect_iteration(store, tmp_path / "p.pt", 1, cfg, world, expert=person, expert_name="keyboard") == []
    assert training_episodes(store, "lfi", 1) == ids
    model = new_policy(policy, 0)
    samples = cache_samples(store, ids, model, AugmentConfig(side_cameras=False, flip=False))
    frames = [store.frames(ep) for ep in ids]
    # per episode: the L + 3 action targets, and the naming at step 5 where it is not among them (mu disagreed)
    want = sum(int((~np.isnan(t.column("target_steer_deg").to_numpy())
                    | (t.column("subtask_expert").to_numpy() != t.column("subtask_learner").to_numpy())
                    & (t.column("subtask_expert").to_numpy() >= 0)).sum()) for t in frames)
    assert len(samples) == want and want >= 2 * (L + 3)
