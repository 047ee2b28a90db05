import shutil

import numpy as np
import pytest
from helpers import StraightLearner, person_ahead

from crowdpilot.data.store import EpisodeStore
from crowdpilot.drive.loop import DriveConfig, drive_episode
from crowdpilot.drive.parallel import Backend
from crowdpilot.errors import ConfigError
from crowdpilot.expert import ScriptedExpert
from crowdpilot.labels import Driver, Source, SubTask
from crowdpilot.learning.aggregate import episode_counts
from crowdpilot.learning.bc import TrainConfig
from crowdpilot.learning.dagger_config import DaggerConfig
from crowdpilot.learning.methods import METHODS, DownWeighting, MethodSettings, get_method, meta_mask
from crowdpilot.learning.rollouts import EpisodeRecorder
from crowdpilot.sim.env import CampusEnv
from crowdpilot.sim.scenarios import ScenarioConfig
from crowdpilot.sim.scene import CameraRig
from crowdpilot.sim.world import WorldConfig

# module-scoped fixtures: this module's tests share one worker (pyproject: --dist loadgroup)
pytestmark = pytest.mark.xdist_group("learning.test_methods")

RIG = CameraRig(width=32, height=24)
# the runs below from the warm start train a batch an iteration, and their learner drives on PyTorch: an
# ONNX export is seconds a policy, and none of them asserts anything of the runtime (the learner on ONNX
# Runtime, serially and in worker processes: the two collection tests that drive the warm start's own
# export; a whole DAgger run on it: the demo in test_experiment.py)
ONE_BATCH = TrainConfig(epochs=1, samples_per_epoch=128)


def _env(region, time_limit_s=None):
    return CampusEnv(scenario="path_following", region=region, camera=RIG,
                     world=WorldConfig(scenario=ScenarioConfig(n_background=0), time_limit_s=time_limit_s))


def test_meta_rules_per_source():
    expert = np.array([0, 1, 1, 2])
    learner = np.array([0, 0, 1, 3])
    driver = np.array([1, 0, 0, 1])
    assert meta_mask(Source.LFI, expert, learner, driver).tolist() == [False, True, False, True]
    assert meta_mask(Source.SIRIUS, expert, learner, driver).tolist() == [False, True, False, True]
    assert meta_mask(Source.HG_DAGGER, expert, learner, driver).tolist() == [False, True, True, False]
    assert meta_mask(Source.DAGGER, expert, learner, driver).all()
    assert meta_mask(Source.EXPERT, expert, learner, driver).all()


def test_sirius_keeps_the_learners_labels_down_weighted_before_the_intervention(straight_region, monkeypatch):
    person_ahead(monkeypatch)
    env = _env(straight_region)
    rec = EpisodeRecorder(DownWeighting(15, 0.2))
    final = drive_episode(env, 0, ScriptedExpert(), StraightLearner(), DriveConfig(takeover="restart"), rec)
    env.close()
    assert final["interventions"] == 1
    frames = rec.frames
    t = len(frames) - 1
    assert frames[t].intervention and t > 15
    assert (frames[t].target_steer_deg, frames[t].target_speed_mps) == pytest.approx(
        (frames[t].expert_steer_deg, frames[t].expert_speed_mps))
    assert frames[t].weight == 1.0
    for f in frames[t - 15:t]:  # the learner's own action, not relabelled, at weight 0.2
        assert (f.target_steer_deg, f.target_speed_mps, f.weight) == pytest.approx(
            (f.learner_steer_deg, f.learner_speed_mps, 0.2))
    assert all(np.isnan(f.target_steer_deg) and f.weight == 1.0 for f in frames[:t - 15])


def test_hg_dagger_hands_back_and_keeps_only_the_corrective_segments(straight_region, monkeypatch):
    person_ahead(monkeypatch)
    env = _env(straight_region, time_limit_s=14.0)
    method = get_method("hg_dagger")
    settings = MethodSettings(correction_s=1.0)
    rec = EpisodeRecorder(method.labeller(settings))
    final = drive_episode(env, 0, ScriptedExpert(), StraightLearner(), method.arbiter(settings, 1), rec)
    env.close()
    driver = np.array([f.driver for f in rec.frames])
    labelled = np.array([not np.isnan(f.target_steer_deg) for f in rec.frames])
    assert final["interventions"] >= 1 and not final["ended_by_takeover"]
    assert (labelled == (driver == int(Driver.EXPERT))).all()
    first = int(np.argmax(driver == int(Driver.EXPERT)))
    segment = int(np.argmax(driver[first:] == int(Driver.LEARNER)))
    assert segment == 10  # 1 s of correction at 10 Hz, then the learner drives again
    for f in rec.frames:
        if f.driver == int(Driver.EXPERT):
            assert (f.target_steer_deg, f.target_speed_mps) == pytest.approx((f.expert_steer_deg, f.expert_speed_mps))


def test_dagger_mixture_executes_the_expert_with_probability_beta_and_labels_every_state(straight_region):
    env = _env(straight_region, time_limit_s=12.0)
    method = get_method("dagger")
    settings = MethodSettings(dagger_beta0=0.5, dagger_beta_decay=0.5)
    assert method.arbiter(settings, 1).beta == 0.5 and method.arbiter(settings, 3).beta == 0.125
    runs = []
    for _ in range(2):
        rec = EpisodeRecorder(method.labeller(settings))
        final = drive_episode(env, 4, ScriptedExpert(), StraightLearner(), method.arbiter(settings, 1), rec)
        runs.append([f.driver for f in rec.frames])
    env.close()
    assert runs[0] == runs[1]  # the mixture is drawn from the episode seed
    driver = np.array(runs[0])
    assert len(driver) >= 100 and final["interventions"] == 0
    assert 0.35 < (driver == int(Driver.EXPERT)).mean() < 0.65
    for f in rec.frames:
        assert (f.target_steer_deg, f.target_speed_mps) == pytest.approx((f.expert_steer_deg, f.expert_speed_mps))
        expected = (f.expert_steer_deg, f.expert_speed_mps) if f.driver == int(Driver.EXPERT) else (
            f.learner_steer_deg, f.learner_speed_mps)
        assert (f.executed_steer_deg, f.executed_speed_mps) == pytest.approx(expected)


def test_unknown_method_and_bc_without_a_budget_are_refused():
    from crowdpilot.errors import ConfigError

    with pytest.raises(ConfigError, match="dagger.method"):
        DaggerConfig(method="gail")
    with pytest.raises(ConfigError, match="label_budget"):
        DaggerConfig(method="bc", iterations=2, label_budget=(10,))
    with pytest.raises(ConfigError, match="dagger.seconds_per_iteration"):
        DaggerConfig(seconds_per_iteration=-1.0)
    with pytest.raises(ConfigError, match=r"dagger.action_share=1.0: within 0..1"):
        DaggerConfig(action_share=1.0)


@pytest.fixture(scope="module")
def warm_start(tmp_path_factory):
    """Two expert demonstrations at 32x24, episodes cut at 12 s, and a behaviour-cloning checkpoint
    trained on them."""
    from crowdpilot.data.collect import collect_expert
    from crowdpilot.learning.augment import AugmentConfig
    from crowdpilot.learning.bc import TrainConfig, new_policy, train_bc
    from crowdpilot.learning.dataset import cache_samples
    from crowdpilot.policy.model import PolicyConfig
    from crowdpilot.sim.scenarios import Scenario

    root = tmp_path_factory.mktemp("warm")
    world = WorldConfig(scenario=ScenarioConfig(n_background=0), time_limit_s=12.0)
    store = EpisodeStore.create(root / "s", 32, 24)
    collect_expert(store, [Scenario.PATH_FOLLOWING, Scenario.CROSSING], ["train-1"], 2, world=world)
    model = new_policy(PolicyConfig(image_height=24, image_width=32, crop_top=4, hidden=32))
    augment = AugmentConfig(side_cameras=False, flip=False)
    train_bc(model, cache_samples(store, store.episode_ids(), model, augment), root / "bc.pt", TrainConfig(epochs=1))
    return root, world, augment


@pytest.mark.parametrize("name", list(METHODS))
def test_every_method_runs_one_short_iteration_end_to_end(name, warm_start, tmp_path):
    from crowdpilot.learning.aggregate import training_episodes
    from crowdpilot.learning.dagger import run_dagger

    root, world, augment = warm_start
    shutil.copytree(root / "s", tmp_path / "s")
    store = EpisodeStore.open(tmp_path / "s")
    demos = set(store.episode_ids())
    cfg = DaggerConfig(method=name, iterations=1, episodes_per_iteration=1, scenarios=("crossing",),
                       regions=("train-1",), label_budget=(37,), train=ONE_BATCH, inference="torch")
    stats = run_dagger(store, root / "bc.pt", tmp_path / "run", cfg, world, augment, log=lambda _: None,
                       backend=Backend(kind="serial"))
    assert (tmp_path / "run" / "policy-001.pt").exists()
    new = [e for e in store.episode_ids() if e not in demos]
    assert new and all(store.meta(e)["source"] == METHODS[name].source for e in new)
    assert set(training_episodes(store, cfg.source, 1)) == demos | set(new)
    (s,) = stats
    assert s["collect_s"] > 0 and s["train_s"] > 0
    counts = [episode_counts(store, e) for e in new]
    assert s["expert_labelled_frames"] == sum(c["expert_labelled_frames"] for c in counts) > 0
    frames = store.frames(new[0])
    driver = frames.column("driver").to_numpy()
    if name == "bc":
        assert s["expert_labelled_frames"] == s["frames_driven"] == 37  # cut exactly at the budget
        assert (driver == int(Driver.EXPERT)).all()
    elif name == "dagger":
        assert s["expert_labelled_frames"] == s["frames_driven"] and s["interventions"] == 0
    else:
        assert (driver == int(Driver.LEARNER)).any()
    assert sum(s["added_d_g"][g.slug] for g in SubTask) == sum(
        int((~np.isnan(store.frames(e).column("target_steer_deg").to_numpy(zero_copy_only=False))).sum())
        if name != "bc" else store.frames(e).num_rows for e in new)


def test_collection_over_worker_processes_stores_what_a_serial_run_stores(warm_start, tmp_path):
    from crowdpilot.learning.rollouts import collect_iteration

    root, world, _ = warm_start
    cfg = DaggerConfig(iterations=1, episodes_per_iteration=3, scenarios=("crossing", "path_following"),
                       regions=("train-1", "train-2"))
    stores = {}
    for kind in ("serial", "local"):
        shutil.copytree(root / "s", tmp_path / kind)
        store = EpisodeStore.open(tmp_path / kind)
        new = collect_iteration(store, root / "bc.pt", 1, cfg, world, Backend(kind=kind, workers=2))
        stores[kind] = (store, new)
    (a, new_a), (b, new_b) = stores["serial"], stores["local"]
    assert new_a == new_b and len(new_a) == 3  # the same episode ids, in seed order
    for ep in new_a:
        assert a.meta(ep)["seed"] == b.meta(ep)["seed"]
        for c in a.frames(ep).column_names:  # (Table.equals calls NaN unequal to itself)
            x, y = (s.frames(ep).column(c).to_numpy(zero_copy_only=False) for s in (a, b))
            assert np.array_equal(x, y, equal_nan=x.dtype.kind == "f"), c
        assert (a.images(ep, "center") == b.images(ep, "center")).all()


def test_own_samples_are_raised_to_their_share_and_never_lowered():
    import torch

    from crowdpilot.learning.dataset import CachedSamples
    from crowdpilot.learning.weighting import balanced

    n = 10
    samples = CachedSamples(torch.zeros(n, 1, 1, 1), torch.zeros(n, dtype=torch.int64), torch.zeros(n),
                            torch.zeros(n), torch.ones(n), torch.ones(n))
    own = [False] * 8 + [True] * 2
    out = balanced(samples, own, 0.5)
    assert out.weight[8:].sum() == pytest.approx(out.weight[:8].sum()) and (out.weight[:8] == 1).all()
    assert (balanced(samples, own, 0.1).weight == 1).all()  # 2 of 10 is above 0.1 already
    assert (balanced(samples, own, 0.0).weight == 1).all()


def test_a_driving_time_budget_keeps_the_same_frames_whatever_the_workers(warm_start, tmp_path):
    from crowdpilot.learning.rollouts import collect_iteration, frame_budget

    root, world, _ = warm_start
    runs = {}
    for kind in ("serial", "local"):  # episodes drawn one by one, or by two workers (those beyond the budget stopped)
        cfg = DaggerConfig(iterations=1, seconds_per_iteration=12.0,
                           scenarios=("crossing", "path_following"), regions=("train-1",))
        assert frame_budget(cfg, 1, world) == 120  # 12 s at the car's 0.1 s step
        shutil.copytree(root / "s", tmp_path / kind)
        store = EpisodeStore.open(tmp_path / kind)
        new = collect_iteration(store, root / "bc.pt", 1, cfg, world, Backend(kind=kind, workers=2))
        metas = [store.meta(e) for e in new]
        assert sum(m["n_frames"] for m in metas) == 120  # exactly the budget
        assert [m["seed"] for m in metas] == list(range(1_000_000, 1_000_000 + len(new)))  # in seed order
        assert [m["truncated_at_budget"] for m in metas] == [False] * (len(new) - 1) + [True]
        for e, m in zip(new, metas, strict=True):  # a cut episode counts only the takeovers it kept
            assert m["interventions"] == int(store.frames(e).column("intervention").to_numpy().sum())
        assert not metas[-1]["ended_by_takeover"]
        runs[kind] = [(m["seed"], m["n_frames"]) for m in metas]
        # run again, the stored frames meet the budget: nothing is driven or stored
        assert collect_iteration(store, root / "bc.pt", 1, cfg, world, Backend(kind=kind, workers=2)) == []
        assert [store.meta(e) for e in store.episode_ids()][-len(new):] == metas
    assert runs["serial"] == runs["local"] and len(runs["serial"]) >= 2


def test_agreements_teach_the_meta_controller_at_their_weight_beside_the_disagreements(tmp_path):
    from crowdpilot.data.store import Frame
    from crowdpilot.learning.augment import AugmentConfig
    from crowdpilot.learning.dataset import cache_samples
    from crowdpilot.policy.model import HierarchicalPolicy, PolicyConfig

    store = EpisodeStore.create(tmp_path / "s", 64, 48)
    mu = [0, 1, 1, 0, 2, 0]
    learner = [0, 0, 1, 0, 2, 0]  # frame 1 disagrees, the others agree
    with store.writer(source=Source.LFI.value, iteration=1, scenario="crossing", seed=1) as w:
        for i, (e, g) in enumerate(zip(mu, learner, strict=True)):
            target = 5.0 if i == 5 else float("nan")  # frame 5: a relabelled action (D_g)
            w.add(Frame(timestamp_s=0.1 * i, speed_mps=1.0, subtask_expert=e, subtask_learner=g, driver=0,
                        target_steer_deg=target, target_speed_mps=1.0 if i == 5 else float("nan")),
                  {c: np.full((48, 64, 3), 10 * i, np.uint8) for c in ("left", "center", "right")})
        ep = w.commit()
    model = HierarchicalPolicy(PolicyConfig(image_height=48, image_width=64, crop_top=8, hidden=8))
    augment = AugmentConfig(side_cameras=False, flip=False)
    plain = cache_samples(store, [ep], model, augment, bf16=False)
    assert plain.meta_weight.tolist() == [1.0, 0.0]  # D_h (frame 1) and D_g (frame 5): the paper's rule
    more = cache_samples(store, [ep], model, augment, bf16=False, agreements=0.25)
    assert more.meta_weight.tolist() == [0.25, 1.0, 0.25, 0.25, 0.25, 0.25]  # every frame now
    assert more.subtask.tolist() == mu and more.steer_deg.isnan().tolist() == [True] * 5 + [False]
    with pytest.raises(ConfigError, match="dagger.meta_agreements"):
        DaggerConfig(meta_agreements=2.0)


def test_each_iteration_fine_tunes_the_last_policy(warm_start, tmp_path, monkeypatch):
    import torch

    from crowdpilot.learning import dagger
    from crowdpilot.policy.checkpoint import load_checkpoint

    root, world, augment = warm_start
    shutil.copytree(root / "s", tmp_path / "s")
    starts = []
    real = dagger.train_bc

    def recording(model, samples, out, *args, **kwargs):
        starts.append({k: v.clone() for k, v in model.state_dict().items()})
        return real(model, samples, out, *args, **kwargs)

    monkeypatch.setattr(dagger, "train_bc", recording)
    cfg = DaggerConfig(iterations=2, episodes_per_iteration=1, scenarios=("crossing",), regions=("train-1",),
                       train=ONE_BATCH, inference="torch")
    dagger.run_dagger(EpisodeStore.open(tmp_path / "s"), root / "bc.pt", tmp_path / "run", cfg, world, augment,
                      log=lambda _: None, backend=Backend(kind="serial"))
    policies = [load_checkpoint(tmp_path / "run" / f"policy-00{i}.pt")[0].state_dict() for i in range(2)]

    def same(a, b):
        return all(torch.equal(a[k], b[k]) for k in a)

    assert len(starts) == 2 and not same(policies[0], policies[1])
    assert same(starts[0], policies[0])  # iteration 1 starts from the warm start
    assert same(starts[1], policies[1])  # iteration 2 from policy 1 (Algorithm 2's pi_i from pi_{i-1})
    store = EpisodeStore.open(tmp_path / "s")
    metas = [store.meta(e) for e in store.episode_ids() if store.meta(e).get("iteration", 0) >= 1]
    assert [(m["iteration"], m["seed"]) for m in metas] == [(1, 1_000_000), (2, 2_000_000)]  # fresh situations


def test_the_iterations_share_is_given_by_their_loss_weight(warm_start, tmp_path, monkeypatch):
    import torch

    from crowdpilot.learning import dagger
    from crowdpilot.learning.aggregate import training_episodes

    root, world, augment = warm_start
    shutil.copytree(root / "s", tmp_path / "s")
    seen = []
    real = dagger.train_bc

    def recording(model, samples, out, *args, **kwargs):
        seen.append(samples.weight.clone())
        return real(model, samples, out, *args, **kwargs)

    monkeypatch.setattr(dagger, "train_bc", recording)
    cfg = DaggerConfig(iterations=1, episodes_per_iteration=1, scenarios=("crossing",), regions=("train-1",),
                       interactive_share=0.5, train=TrainConfig(epochs=1, samples_per_epoch=256), inference="torch")
    store, cache = EpisodeStore.open(tmp_path / "s"), {}
    dagger.run_dagger(store, root / "bc.pt", tmp_path / "run", cfg, world, augment, log=lambda _: None,
                      cache=cache, backend=Backend(kind="serial"))
    (weight,) = seen
    own = torch.tensor([store.meta(e)["iteration"] >= 1 for e in training_episodes(store, cfg.source, 1)
                        for _ in range(len(cache[e]))])
    assert 0 < int(own.sum()) < len(own) / 2  # the iteration's samples are the smaller part
    assert float(weight[own].sum()) == pytest.approx(float(weight[~own].sum()), rel=1e-4)  # half the weight


def test_own_action_targets_get_their_share_of_each_head_and_the_meta_term_is_unchanged():
    import torch

    from crowdpilot.learning.dataset import CachedSamples
    from crowdpilot.learning.weighting import action_weighted

    # sub-task 0: 6 demonstration targets, 2 own; sub-task 1: 3 demonstration targets, 1 own, and an
    # own meta-only sample (no target); sub-task 2: demonstrations only
    subtask = torch.tensor([0] * 8 + [1] * 5 + [2] * 2)
    own = [False] * 6 + [True] * 2 + [False] * 3 + [True, True] + [False] * 2
    steer = torch.zeros(15)
    steer[12] = float("nan")
    samples = CachedSamples(torch.zeros(15, 1, 1, 1), subtask, steer, torch.zeros(15), torch.ones(15),
                            torch.ones(15))
    out = action_weighted(samples, own, 0.5)
    w = out.weight
    assert w[6:8].sum() == pytest.approx(w[:6].sum()) and (w[:6] == 1).all()  # head 0: half its weight
    assert w[11] == pytest.approx(w[8:11].sum())  # head 1: its one own target weighs as its three others
    assert w[12] == 1 and out.meta_weight[12] == 1  # no target: untouched
    assert (w[13:] == 1).all()
    assert torch.allclose(out.weight * out.meta_weight, samples.weight * samples.meta_weight)  # meta term as it was
    assert torch.equal(action_weighted(samples, own, 0.0).weight, samples.weight)
    assert torch.equal(action_weighted(samples, own, 0.2).weight[8:], samples.weight[8:])  # 1 of 4 is above 0.2


def test_with_d_h_off_the_iterations_teach_no_meta_controller_and_drop_what_taught_nothing_else():
    import torch

    from crowdpilot.learning.dagger_config import DaggerConfig
    from crowdpilot.learning.dataset import CachedSamples
    from crowdpilot.learning.weighting import without_meta

    # 3 demonstration samples, then own: two with an action target, one meta-only (no target)
    own = [False] * 3 + [True] * 3
    steer = torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0, float("nan")])
    samples = CachedSamples(torch.zeros(6, 1, 1, 1), torch.zeros(6, dtype=torch.int64), steer, torch.zeros(6),
                            torch.full((6,), 2.0), torch.ones(6))
    out = without_meta(samples, own)
    assert out.meta_weight.tolist() == [1, 1, 1, 0, 0, 0]
    assert out.weight.tolist() == [2, 2, 2, 2, 2, 0]  # the meta-only sample leaves the loss's normaliser
    assert samples.meta_weight.tolist() == [1] * 6  # not changed in place
    assert DaggerConfig().teach_meta and not DaggerConfig(teach_meta=False).teach_meta
