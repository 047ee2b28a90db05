import numpy as np
import pytest
from helpers import StraightLearner, person_ahead

from crowdpilot.data.store import EpisodeStore
from crowdpilot.drive.loop import DriveConfig, drive_episode
from crowdpilot.drive.parallel import Backend
from crowdpilot.expert import ScriptedExpert
from crowdpilot.labels import Driver, SubTask
from crowdpilot.learning.aggregate import iteration_stats
from crowdpilot.learning.backtrack import WEIGHTS
from crowdpilot.learning.methods import Backtracking
from crowdpilot.learning.rollouts import EpisodeRecorder
from crowdpilot.sim.env import CampusEnv
from crowdpilot.sim.scenarios import ScenarioConfig
from crowdpilot.sim.scene import CameraRig
from crowdpilot.sim.world import WorldConfig


@pytest.mark.parametrize("L", [5, 0])  # 0: the backtrack ablation, the intervention frame alone
def test_gate_fires_at_a_known_step_and_exactly_delta_is_relabelled(L, straight_region, monkeypatch):
    person_ahead(monkeypatch)
    env = CampusEnv(scenario="path_following", region=straight_region, camera=CameraRig(width=32, height=24),
                    world=WorldConfig(scenario=ScenarioConfig(n_background=0)))
    expert = ScriptedExpert()
    rec = EpisodeRecorder(Backtracking(L, WEIGHTS["linear"]))
    final = drive_episode(env, 0, expert, StraightLearner(), DriveConfig(takeover="restart"), rec)
    env.close()
    assert final["ended_by_takeover"] and final["interventions"] == 1
    frames = rec.frames
    t = len(frames) - 1  # the intervention is the last recorded step under "restart"
    assert frames[t].intervention and frames[t].driver == int(Driver.EXPERT)
    assert all(f.driver == int(Driver.LEARNER) and not f.intervention for f in frames[:t])
    # the gate fires once the predicted contact is within 1.5 s, after a 0.3 s reaction delay:
    # at 1 m/s (after the speed lag) that is at about 8 - 0.2 - 0.28 - 1.5 - 0.3 = 5.7 m
    assert 4.5 < frames[t].timestamp_s < 7.5
    assert (frames[t].target_steer_deg, frames[t].target_speed_mps) == pytest.approx(
        (frames[t].expert_steer_deg, frames[t].expert_speed_mps))
    relabelled = [i for i, f in enumerate(frames) if not np.isnan(f.target_steer_deg)]
    assert relabelled == list(range(t - L, t + 1))
    err_speed = frames[t].expert_speed_mps - frames[t].learner_speed_mps
    for k in range(1, L + 1):
        f = frames[t - k]
        assert f.target_speed_mps == pytest.approx(max(0.0, f.learner_speed_mps + (1 - k / L) * err_speed), abs=1e-6)


def test_d_h_grows_only_on_meta_disagreement(straight_region, tmp_path):
    env = CampusEnv(scenario="path_following", region=straight_region, camera=CameraRig(width=32, height=24),
                    world=WorldConfig(scenario=ScenarioConfig(n_background=0), time_limit_s=3.0))
    store = EpisodeStore.create(tmp_path / "s", 32, 24)
    for learner, seed in ((StraightLearner(), 0), (StraightLearner(wrong=SubTask.CROSSING), 1)):
        rec = EpisodeRecorder(Backtracking(5, WEIGHTS["linear"]))
        drive_episode(env, seed, ScriptedExpert(), learner, DriveConfig(), rec)
        with store.writer(source="lfi", iteration=1, seed=seed) as w:
            for f, im in zip(rec.frames, rec.images, strict=True):
                w.add(f, im)
            w.commit()
    env.close()
    stats = iteration_stats(store, 1)
    assert stats["interventions"] == 0 and stats["added_d_g"]["path_following"] == 0
    assert stats["added_d_h"] == 15  # every other step of the second 30-step episode disagreed
    assert stats["expert_labelled_frames"] == 15
    # what D_h is made of: 60 frames under mu* = path following, the meta-controller right on 45
    assert stats["learner_frames"] == {"path_following": 60, "confronting": 0, "pedestrian_following": 0,
                                       "crossing": 0}
    assert stats["meta_agreed"] == {"path_following": 45, "confronting": 0, "pedestrian_following": 0, "crossing": 0}


def test_collection_hands_the_learner_mu_star_and_unassisted_driving_does_not(straight_region):
    env = CampusEnv(scenario="path_following", region=straight_region, camera=CameraRig(width=32, height=24),
                    world=WorldConfig(scenario=ScenarioConfig(n_background=0), time_limit_s=2.0))
    given = {}
    for assist in (True, False):
        learner = StraightLearner(wrong=SubTask.CROSSING)
        calls = given.setdefault(assist, [])
        ticks = []
        drive_episode(env, 0, ScriptedExpert(), lambda frame, g, c=calls, lr=learner: c.append(g) or lr(frame, g),
                      DriveConfig(assist_subtask=assist), ticks.append)
        # D_h marking is the same either way: mu's own choice against mu*
        assert sum(t.meta_disagrees for t in ticks) == len(ticks) // 2
    env.close()
    assert set(given[True]) == {SubTask.PATH_FOLLOWING} and set(given[False]) == {None}
    assert len(given[True]) == len(given[False]) == 20


def test_dagger_iterations_write_checkpoints_stats_and_resume(tmp_path):
    import json

    from crowdpilot.data.collect import collect_expert
    from crowdpilot.learning.augment import AugmentConfig
    from crowdpilot.learning.bc import TrainConfig, new_policy, train_bc
    from crowdpilot.learning.dagger import run_dagger
    from crowdpilot.learning.dagger_config import DaggerConfig
    from crowdpilot.learning.dataset import cache_samples
    from crowdpilot.policy.model import PolicyConfig
    from crowdpilot.sim.scenarios import Scenario

    world = WorldConfig(scenario=ScenarioConfig(n_background=0), time_limit_s=12.0)  # short episodes
    store = EpisodeStore.create(tmp_path / "s", 32, 24)
    collect_expert(store, [Scenario.PATH_FOLLOWING, Scenario.CROSSING], ["train-1"], 2, world=world)
    model = new_policy(PolicyConfig(image_height=24, image_width=32, crop_top=4, hidden=32))
    augment = AugmentConfig(side_cameras=False, flip=False)
    train_bc(model, cache_samples(store, store.episode_ids(), model, augment), tmp_path / "bc.pt",
             TrainConfig(epochs=1, samples_per_epoch=128))
    # a batch an epoch, and the learner on PyTorch (an ONNX export is seconds a policy; the learner on
    # ONNX Runtime: test_methods.py and the demo in test_experiment.py)
    cfg = DaggerConfig(iterations=2, episodes_per_iteration=2, scenarios=("path_following", "crossing"),
                       regions=("train-1",), train=TrainConfig(epochs=1, samples_per_epoch=128), inference="torch")
    stats = run_dagger(store, tmp_path / "bc.pt", tmp_path / "run", cfg, world, augment, log=lambda _: None,
                       backend=Backend(kind="serial"))
    assert [s["iteration"] for s in stats] == [1, 2]
    assert all((tmp_path / "run" / f"policy-00{i}.pt").exists() for i in range(3))
    recorded = json.loads((tmp_path / "run" / "iterations.json").read_text())["iterations"]
    assert recorded == stats
    n_episodes = len(store.episode_ids())
    assert n_episodes == 2 + 4
    # a second run finds every step done: no new episode, the same statistics
    again = run_dagger(store, tmp_path / "bc.pt", tmp_path / "run", cfg, world, augment, log=lambda _: None,
                       backend=Backend(kind="serial"))
    assert again == stats and len(store.episode_ids()) == n_episodes


def test_dagger_killed_mid_run_resumes_without_losing_or_duplicating_frames(tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import textwrap
    import time

    from crowdpilot.data.collect import collect_expert
    from crowdpilot.learning.augment import AugmentConfig
    from crowdpilot.learning.bc import TrainConfig, new_policy, train_bc
    from crowdpilot.learning.dataset import cache_samples
    from crowdpilot.policy.model import PolicyConfig
    from crowdpilot.sim.scenarios import Scenario

    # the warm start here; only the DAgger run, the one killed, in a process of its own
    world = WorldConfig(scenario=ScenarioConfig(n_background=0), time_limit_s=12.0)
    augment = AugmentConfig(side_cameras=False, flip=False)
    store = EpisodeStore.create(tmp_path / "s", 32, 24)
    collect_expert(store, [Scenario.PATH_FOLLOWING], ["train-1"], 1, world=world)
    model = new_policy(PolicyConfig(image_height=24, image_width=32, crop_top=4, hidden=32))
    train_bc(model, cache_samples(store, store.episode_ids(), model, augment), tmp_path / "bc.pt",
             TrainConfig(epochs=1, samples_per_epoch=128))
    # a batch an epoch, the learner on PyTorch (no ONNX export, seconds a policy, in either run)
    script = textwrap.dedent(f"""
        from crowdpilot.data.store import EpisodeStore
        from crowdpilot.drive.parallel import Backend
        from crowdpilot.learning.augment import AugmentConfig
        from crowdpilot.learning.bc import TrainConfig
        from crowdpilot.learning.dagger import run_dagger
        from crowdpilot.learning.dagger_config import DaggerConfig
        from crowdpilot.sim.scenarios import ScenarioConfig
        from crowdpilot.sim.world import WorldConfig

        root = {str(tmp_path)!r}
        world = WorldConfig(scenario=ScenarioConfig(n_background=0), time_limit_s=12.0)
        augment = AugmentConfig(side_cameras=False, flip=False)
        cfg = DaggerConfig(iterations=2, episodes_per_iteration=2, scenarios=("path_following", "crossing"),
                           regions=("train-1",), train=TrainConfig(epochs=1, samples_per_epoch=128),
                           inference="torch")
        run_dagger(EpisodeStore.open(root + "/s"), root + "/bc.pt", root + "/run", cfg, world, augment,
                   log=lambda _: None, backend=Backend(kind="serial"))
        """)
    run = [sys.executable, "-c", script]
    proc = subprocess.Popen(run, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    episodes_dir = tmp_path / "s" / "episodes"
    deadline = time.monotonic() + 240
    try:
        # kill it inside iteration 2, once its first learner episode is stored
        while sum(1 for p in episodes_dir.iterdir() if p.name.startswith("ep-")) < 1 + 2 + 1:
            assert proc.poll() is None and time.monotonic() < deadline
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == -signal.SIGKILL
    assert not (tmp_path / "run" / "policy-002.pt").exists()
    assert subprocess.run(run, capture_output=True, timeout=300).returncode == 0
    store = EpisodeStore.open(tmp_path / "s")
    metas = [store.verify(e) for e in store.episode_ids()]
    keys = [(m["source"], m.get("iteration"), m["seed"]) for m in metas]
    assert len(keys) == len(set(keys)) == 1 + 2 * 2  # nothing duplicated
    for i in (1, 2):
        assert sum(1 for m in metas if m["source"] == "lfi" and m["iteration"] == i) == 2  # nothing lost
    for m, ep in zip(metas, store.episode_ids(), strict=True):
        assert store.frames(ep).num_rows == m["n_frames"]
    assert (tmp_path / "run" / "policy-002.pt").exists()


def test_caching_episodes_verifies_them_first(tmp_path):
    from helpers import flip_byte, small_store

    from crowdpilot.errors import StoreError
    from crowdpilot.learning.augment import AugmentConfig
    from crowdpilot.learning.bc import new_policy
    from crowdpilot.learning.dataset import cache_episodes
    from crowdpilot.policy.model import PolicyConfig

    store = small_store(tmp_path / "s")
    model = new_policy(PolicyConfig(image_height=24, image_width=32, crop_top=4, hidden=16, freeze_until="layer1"), 0)
    cache = {}
    samples = cache_episodes(store, ["ep-000000"], model, AugmentConfig(side_cameras=False, flip=False), 0, cache)
    assert len(samples) == 6 and list(cache) == ["ep-000000"]
    flip_byte(store.episodes_dir / "ep-000001" / "center.mp4")
    with pytest.raises(StoreError, match="ep-000001/center.mp4: contents changed.*episode ep-000001 is corrupt"):
        cache_episodes(store, store.episode_ids(), model, AugmentConfig(side_cameras=False, flip=False), 0, cache)
    assert list(cache) == ["ep-000000"]


def test_a_warm_start_of_another_image_size_is_refused_before_anything_runs(tmp_path):
    from crowdpilot.errors import CheckpointError
    from crowdpilot.learning.dagger import run_dagger
    from crowdpilot.learning.dagger_config import DaggerConfig
    from crowdpilot.policy.checkpoint import save_checkpoint
    from crowdpilot.policy.model import HierarchicalPolicy, PolicyConfig

    store = EpisodeStore.create(tmp_path / "store", 64, 48)
    save_checkpoint(tmp_path / "small.pt", HierarchicalPolicy(PolicyConfig(image_height=24, image_width=32,
                                                                           crop_top=4, hidden=8)))
    with pytest.raises(CheckpointError, match=r"small.pt: a policy of 32x24 images, and the store .* holds 64x48"):
        run_dagger(store, tmp_path / "small.pt", tmp_path / "run", DaggerConfig(iterations=1), log=lambda _: None)
    assert not (tmp_path / "run" / "policy-000.pt").exists()
