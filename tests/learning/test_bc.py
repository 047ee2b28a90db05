import numpy as np
import pytest
import torch

from crowdpilot.data.store import EpisodeStore, Frame
from crowdpilot.errors import CheckpointError
from crowdpilot.labels import SubTask
from crowdpilot.learning.augment import AugmentConfig
from crowdpilot.learning.bc import TrainConfig, new_policy, train_bc
from crowdpilot.learning.dataset import cache_samples
from crowdpilot.policy.checkpoint import load_checkpoint
from crowdpilot.policy.model import PolicyConfig

# module-scoped fixtures: this module's tests share one worker (pyproject: --dist loadgroup)
pytestmark = pytest.mark.xdist_group("learning.test_bc")

# 32x24 (the trunk at a quarter of the demo's 64x48 cost): the toy is learnable at this size
W, H, BLOCK = 32, 24, 5
CFG = PolicyConfig(image_height=H, image_width=W, crop_top=4, hidden=32, freeze_until="layer1", dropout=0.0)
COLOURS = {SubTask.PATH_FOLLOWING: (230, 40, 40), SubTask.CONFRONTING: (40, 230, 40),
           SubTask.PEDESTRIAN_FOLLOWING: (40, 40, 230), SubTask.CROSSING: (230, 230, 40)}


def _toy_episodes(s, rng, episodes):
    for ep in range(episodes):
        with s.writer(source="expert", seed=ep) as w:
            for _ in range(40):
                task = SubTask(int(rng.integers(4)))
                col, row = int(rng.integers(0, W - BLOCK)), int(rng.integers(6, H - BLOCK))
                img = np.full((H, W, 3), 90, np.uint8)
                img[row:row + BLOCK, col:col + BLOCK] = COLOURS[task]
                steer = (col + BLOCK / 2 - W / 2) / (W / 2) * 40.0
                speed = (row - 6) / (H - 6 - BLOCK) * 1.5
                w.add(Frame(timestamp_s=0.0, speed_mps=0.0, expert_steer_deg=steer, expert_speed_mps=speed,
                            subtask_expert=int(task)), {"left": img, "center": img, "right": img})
            w.commit()
    return s


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """A learnable toy: the block's colour is the sub-task, its column the steering, its row the speed."""
    return _toy_episodes(EpisodeStore.create(tmp_path_factory.mktemp("toy"), W, H), np.random.default_rng(0), 4)


def _samples(store, model):
    return cache_samples(store, store.episode_ids(), model, AugmentConfig(side_cameras=False, flip=True))


def test_training_lowers_the_loss_and_fits_the_toy(store, tmp_path):
    model = new_policy(CFG, seed=0)
    samples = _samples(store, model)
    assert len(samples) == 4 * 40 * 2  # centre images and their mirror images
    rows = train_bc(model, samples, tmp_path / "p.pt", TrainConfig(epochs=6, lr=3e-3, bf16=False))
    assert rows[-1]["meta_ce"] < 0.2 * rows[0]["meta_ce"]
    assert rows[-1]["action_ce"] < 0.8 * rows[0]["action_ce"]
    assert rows[-1]["meta_acc"] > 0.95
    assert (tmp_path / "p.pt.csv").read_text().splitlines()[0].startswith("epoch,meta_ce,action_ce")
    # the regression floor: on frames it never saw, the seeded training names the sub-task and
    # steers within a bin of the label (5 degrees) on most of them
    held = _toy_episodes(EpisodeStore.create(tmp_path / "held", W, H), np.random.default_rng(99), 1)
    test = cache_samples(held, held.episode_ids(), model, AugmentConfig(side_cameras=False, flip=False))
    model.eval()
    with torch.no_grad():
        meta, steer, _ = model.heads(test.features.float())
    from crowdpilot.policy.actions import decode_peak

    named = (meta.argmax(-1) == test.subtask).float().mean()
    pred = decode_peak(steer[torch.arange(len(test)), test.subtask].softmax(-1).numpy(), CFG.bins.steer_centres_deg)
    close = np.mean(np.abs(pred - test.steer_deg.numpy()) < 5.0)
    assert named >= 0.95 and close >= 0.5, (float(named), float(close))


def test_training_writes_tensorboard_figures_beside_the_csv(store, tmp_path):
    accumulator = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator")
    model = new_policy(CFG, seed=0)
    cfg = TrainConfig(epochs=2, lr=3e-3, bf16=False, batch_size=32)
    rows = train_bc(model, _samples(store, model), tmp_path / "p.pt", cfg)
    events = accumulator.EventAccumulator(str(tmp_path / "p.pt.tb"))
    events.Reload()
    tags = set(events.Tags()["scalars"])
    assert {"train/loss", "train/learning_rate", "loss/meta_ce", "accuracy/meta_acc", "accuracy/steer_acc",
            "speed/samples_per_s", "accuracy_path_following/steer", "accuracy_crossing/speed"} <= tags
    steps = 320 // 32  # batches an epoch
    meta = events.Scalars("accuracy/meta_acc")
    assert [e.step for e in meta] == [steps, 2 * steps]
    assert [e.value for e in meta] == pytest.approx([r["meta_acc"] for r in rows], rel=1e-6)
    assert [e.step for e in events.Scalars("train/loss")] == [0, 0 + steps]  # every 10th batch
    assert all(0 <= e.value <= 1 for e in events.Scalars("accuracy_path_following/steer"))


def test_two_seeded_runs_give_identical_weights(store, tmp_path):
    weights = []
    for run in ("a", "b"):
        model = new_policy(CFG, seed=7)
        train_bc(model, _samples(store, model), tmp_path / f"{run}.pt", TrainConfig(epochs=2, seed=7))
        weights.append(load_checkpoint(tmp_path / f"{run}.pt")[0].state_dict())
    assert all(torch.equal(weights[0][k], weights[1][k]) for k in weights[0])


def test_interrupted_training_resumes_to_the_same_weights(store, tmp_path):
    full = new_policy(CFG, seed=1)
    train_bc(full, _samples(store, full), tmp_path / "full.pt", TrainConfig(epochs=3, seed=1), "data-v1")
    part = new_policy(CFG, seed=1)
    samples = _samples(store, part)

    def interrupt(epoch, batch):
        if epoch == 1 and batch == 1:
            raise KeyboardInterrupt  # Ctrl-C in the second epoch

    with pytest.raises(KeyboardInterrupt):
        train_bc(part, samples, tmp_path / "part.pt", TrainConfig(epochs=3, seed=1), "data-v1", on_batch=interrupt)
    assert load_checkpoint(tmp_path / "part.pt")[1]["training"]["epoch"] == 1
    with pytest.raises(CheckpointError, match=r"part.pt: trained with another training config \(train.lr: 0.001 there, "
                                              r"0.01 now\)"):  # not resumed under other settings
        train_bc(new_policy(CFG, seed=1), samples, tmp_path / "part.pt", TrainConfig(epochs=3, seed=1, lr=0.01),
                 "data-v1")
    resumed = new_policy(CFG, seed=99)  # weights come from the checkpoint
    rows = train_bc(resumed, samples, tmp_path / "part.pt", TrainConfig(epochs=3, seed=1), "data-v1")
    assert [r["epoch"] for r in rows] == [1, 2, 3]
    a, b = load_checkpoint(tmp_path / "full.pt")[0].state_dict(), load_checkpoint(tmp_path / "part.pt")[0].state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    with pytest.raises(CheckpointError, match="exists for other data"):
        train_bc(new_policy(CFG), samples, tmp_path / "part.pt", TrainConfig(epochs=3), "data-v2")
    # a finished checkpoint asked for more epochs is refused, not returned as it was
    with pytest.raises(CheckpointError, match=r"train.epochs: 3 there, 4 now"):
        train_bc(new_policy(CFG, seed=1), samples, tmp_path / "part.pt", TrainConfig(epochs=4, seed=1), "data-v1")


def test_a_checkpoint_recorded_with_retired_toggles_at_the_values_kept_is_no_other_config(store, tmp_path):
    from crowdpilot.policy.checkpoint import read_checkpoint

    model = new_policy(CFG, seed=1)
    samples = _samples(store, model)
    rows = train_bc(model, samples, tmp_path / "now.pt", TrainConfig(epochs=1, seed=1), "data-v1")
    for name, retired in (("kept", {"meta_classes": "none", "schedule": "cosine"}),
                          ("other", {"schedule": "constant"})):
        payload = read_checkpoint(tmp_path / "now.pt")
        payload["training"]["config"] |= retired  # as a checkpoint written before they were retired records it
        torch.save(payload, tmp_path / f"{name}.pt")
    assert train_bc(new_policy(CFG), samples, tmp_path / "kept.pt", TrainConfig(epochs=1, seed=1), "data-v1") == rows
    with pytest.raises(CheckpointError, match=r"train.schedule: 'constant' there, None now"):
        train_bc(new_policy(CFG), samples, tmp_path / "other.pt", TrainConfig(epochs=1, seed=1), "data-v1")


def test_epoch_order_balances_subtasks_when_asked():
    from crowdpilot.errors import ConfigError
    from crowdpilot.learning.bc import epoch_order

    subtask = np.array([0] * 900 + [1] * 30 + [3] * 70)  # no pedestrian following at all
    plain = epoch_order(subtask, TrainConfig(), 0).numpy()
    assert sorted(plain) == list(range(1000))  # a permutation: every sample once
    cfg = TrainConfig(balance="subtask", samples_per_epoch=6000)
    order = epoch_order(subtask, cfg, 0).numpy()
    counts = np.bincount(subtask[order], minlength=4)
    assert len(order) == 6000 and counts[2] == 0
    assert np.all(np.abs(counts[[0, 1, 3]] - 2000) < 150), counts  # a third each, not 90% path following
    assert np.array_equal(order, epoch_order(subtask, cfg, 0).numpy())  # seeded
    assert not np.array_equal(order, epoch_order(subtask, cfg, 1).numpy())  # a fresh draw per epoch
    with pytest.raises(ConfigError, match="train.balance"):
        TrainConfig(balance="inverse")


def test_photometric_augmentation_reaches_the_cached_features_and_keeps_the_labels(store):
    model = new_policy(CFG, seed=0)
    plain = _samples(store, model)
    lit = cache_samples(store, store.episode_ids(), model, AugmentConfig(side_cameras=False, photometric=0.3))
    assert len(lit) == len(plain)
    assert torch.equal(lit.subtask, plain.subtask) and torch.equal(lit.speed_mps, plain.speed_mps)
    assert float((lit.steer_deg - plain.steer_deg).abs().max()) < 6.0  # only the flip noise is drawn anew
    change = (lit.features.float() - plain.features.float()).abs().mean((1, 2, 3))
    assert float(change.min()) > 0  # every sample's image was relit


def test_the_learning_rate_warms_up_then_decays_to_zero_along_a_cosine():
    from crowdpilot.errors import ConfigError
    from crowdpilot.learning.bc import learning_rate

    cfg = TrainConfig(lr=1e-3, warmup_frac=0.1)
    lrs = [learning_rate(cfg, s, 100) for s in range(100)]
    assert lrs[:10] == pytest.approx([1e-3 * (s + 1) / 11 for s in range(10)])  # linear rise over 10 steps
    assert lrs[10] == pytest.approx(1e-3)
    assert lrs[55] == pytest.approx(0.5e-3)  # half way through the decay: half the rate
    assert all(a > b for a, b in zip(lrs[10:-1], lrs[11:], strict=True))  # falls on every step after the warmup
    assert 0 < lrs[-1] < 1e-6
    assert learning_rate(TrainConfig(), 0, 10) == pytest.approx(1e-3)  # no warmup by default
    with pytest.raises(ConfigError, match="train.warmup_frac"):
        TrainConfig(warmup_frac=1.0)


def _rare_confronting(full, kept: int = 8):
    """``full`` with all but ``kept`` of its confronting samples left out, and the indices (in
    ``full``) of every confronting sample."""
    rare = torch.nonzero(full.subtask == int(SubTask.CONFRONTING)).flatten()
    keep = torch.cat([torch.nonzero(full.subtask != int(SubTask.CONFRONTING)).flatten(), rare[:kept]])
    samples = type(full)(*(getattr(full, f)[keep] for f in
                           ("features", "subtask", "steer_deg", "speed_mps", "weight", "meta_weight")))
    return samples, rare


def test_bf16_runs_only_where_the_cpu_has_bfloat16_units(store, tmp_path):
    from crowdpilot.policy.checkpoint import read_checkpoint
    from crowdpilot.policy.runtime import cpu_has_bf16

    model = new_policy(CFG, seed=3)
    asked = _samples(store, model)  # cache_samples asks for bf16 by default
    exact = cache_samples(store, store.episode_ids(), model, AugmentConfig(side_cameras=False, flip=True), bf16=False)
    if not cpu_has_bf16():  # emulated bfloat16 is 18x slower: the float32 stem ran, to the bit
        assert torch.equal(asked.features, exact.features)
    else:
        assert not torch.equal(asked.features, exact.features)
        torch.testing.assert_close(asked.features.float(), exact.features.float(), rtol=5e-2, atol=5e-2)
    train_bc(model, asked, tmp_path / "p.pt", TrainConfig(epochs=1, bf16=True))
    # the checkpoint says which precision trained it
    assert read_checkpoint(tmp_path / "p.pt")["training"]["config"]["bf16"] is cpu_has_bf16()


def test_float32_training_runs_the_convolutions_as_matmuls(store, tmp_path, monkeypatch):
    """In float32 too the trunk's convolutions train as matmuls (learning.conv_grad; its tests hold
    the gradients equal to autograd's), with the same first epoch up to rounding, and the checkpoint,
    written outside the context, holds plain convolutions."""
    from crowdpilot.learning import conv_grad

    calls = []
    apply = conv_grad._Conv2dMatmul.apply
    monkeypatch.setattr(conv_grad._Conv2dMatmul, "apply", lambda *a: calls.append(a[-1]) or apply(*a))
    logs = {}
    for matmul in (False, True):
        calls.clear()
        model = new_policy(CFG, seed=5)
        logs[matmul] = train_bc(model, _samples(store, model), tmp_path / f"{matmul}.pt",
                                TrainConfig(epochs=1, seed=5, bf16=False, matmul_weight_grad=matmul))[0]
        assert (len(calls) > 0) is matmul and set(calls) <= {torch.float32}
        assert all("forward" not in vars(m) for m in load_checkpoint(tmp_path / f"{matmul}.pt")[0].modules())
    for key in ("meta_ce", "action_ce"):
        assert logs[True][key] == pytest.approx(logs[False][key], rel=1e-3)


def test_lazy_features_are_the_eager_ones_computed_only_for_the_rows_drawn(store, tmp_path):
    from crowdpilot.learning.dataset import CachedSamples, LazyFeatures

    model = new_policy(CFG, seed=3)
    augment = AugmentConfig(side_cameras=False, flip=True, photometric=0.3)
    eager = [cache_samples(store, [ep], model, augment, seed=5) for ep in store.episode_ids()]
    lazy = [cache_samples(store, [ep], model, augment, seed=5, lazy=True) for ep in store.episode_ids()]
    assert isinstance(lazy[0].features, LazyFeatures) and lazy[0].features.computed == 0
    joined, reference = CachedSamples.concat(lazy), CachedSamples.concat(eager)
    assert joined.features.shape == reference.features.shape and len(joined) == 4 * 40 * 2
    for field in ("subtask", "steer_deg", "speed_mps", "weight", "meta_weight"):
        assert torch.equal(getattr(joined, field), getattr(reference, field))
    rows = torch.tensor([3, 79, 80, 81, 200, 3, 319])  # across episodes, one row twice
    assert torch.equal(joined.features[rows], reference.features[rows])
    assert joined.features.computed == 6
    assert lazy[0].features.computed == 2 and lazy[1].features.computed == 2  # the parts keep what was computed
    again = CachedSamples.concat(lazy[1:])  # rows computed through one join serve another
    assert again.features.computed == 4 and torch.equal(again.features[torch.arange(160)], reference.features[80:240])
    with pytest.raises(ValueError, match="lazily and eagerly"):
        CachedSamples.concat([lazy[0], eager[1]])
    # an episode that teaches nothing (the learner drove, named mu*, nobody relabelled) joins as nothing
    img = np.full((H, W, 3), 90, np.uint8)
    other = EpisodeStore.create(tmp_path / "idle", W, H)
    with other.writer(source="lfi", iteration=1, seed=99) as w:
        for _ in range(3):
            w.add(Frame(timestamp_s=0.0, speed_mps=0.0, expert_steer_deg=0.0, expert_speed_mps=1.0, subtask_expert=0,
                        subtask_learner=0, driver=1), {"left": img, "center": img, "right": img})
        idle = w.commit()
    empty = cache_samples(other, [idle], model, augment, lazy=True)
    assert len(empty) == 0 and isinstance(empty.features, LazyFeatures)
    both = CachedSamples.concat([empty, lazy[0], empty, lazy[1]])
    assert len(both) == 160 and torch.equal(both.features[torch.tensor([0, 100])], reference.features[[0, 100]])
    assert len(CachedSamples.concat([empty, empty]).features[torch.tensor([], dtype=torch.int64)]) == 0
    # training on a drawn subset reads the same features, so gives the same weights, and computes only what it drew
    weights = []
    for name, samples in (("eager", reference), ("lazy", CachedSamples.concat(
            [cache_samples(store, [ep], model, augment, seed=5, lazy=True) for ep in store.episode_ids()]))):
        m = new_policy(CFG, seed=3)
        train_bc(m, samples, tmp_path / f"{name}.pt", TrainConfig(epochs=2, seed=3, samples_per_epoch=64, bf16=False))
        weights.append(load_checkpoint(tmp_path / f"{name}.pt")[0].state_dict())
    assert all(torch.equal(weights[0][k], weights[1][k]) for k in weights[0])
    assert 64 < samples.features.computed <= 128 < len(samples)


def test_the_demo_stem_gives_a_row_the_same_features_whatever_rows_beside_it(tmp_path):
    """What lazy caching relies on: at the demo's size (64x48, frozen to layer2) a sample's
    features do not depend on which rows, or how many (two or more), it is computed beside; a
    batch of one may run another kernel, equal only to float32 rounding, so caching computes a
    lone row beside a copy of itself."""
    from crowdpilot.learning.dataset import LazyFeatures

    model = new_policy(PolicyConfig(image_height=48, image_width=64, crop_top=8, freeze_until="layer2"), seed=0)
    frames = torch.from_numpy(np.random.default_rng(1).integers(0, 256, (200, 48, 64, 3), dtype=np.uint8))
    others = torch.from_numpy(np.random.default_rng(2).integers(0, 256, (50, 48, 64, 3), dtype=np.uint8))
    order = torch.randperm(200, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        full = model.stem_features(frames)
        parts = torch.cat([model.stem_features(frames[i:i + n]) for i, n in ((0, 2), (2, 37), (39, 128), (167, 33))])
        assert torch.equal(full, parts)
        assert torch.equal(model.stem_features(frames[order]), full[order])
        assert torch.equal(model.stem_features(torch.cat([others, frames[:50]]))[50:], full[:50])
        # features reach about 11; a lone row was 1.1e-5 off on an AVX512 CPU
        for i in (0, 99, 199):
            torch.testing.assert_close(model.stem_features(frames[i:i + 1]), full[i:i + 1], rtol=0, atol=1e-4)
    s = EpisodeStore.create(tmp_path / "one", 64, 48)
    with s.writer(source="expert", seed=0) as w:
        for k in range(3):
            w.add(Frame(timestamp_s=0.1 * k, speed_mps=0.0, expert_steer_deg=0.0, expert_speed_mps=1.0,
                        subtask_expert=0), {c: frames[k].numpy() for c in ("left", "center", "right")})
        w.commit()
    plain = AugmentConfig(side_cameras=False, flip=False)
    eager = cache_samples(s, s.episode_ids(), model, plain, batch=2)  # chunks of 2 and 1
    lazy = cache_samples(s, s.episode_ids(), model, plain, lazy=True)
    assert isinstance(lazy.features, LazyFeatures)
    from crowdpilot.policy.runtime import cpu_has_bf16, prepacked_stem

    # the stem as cache_samples runs it: prepacked bfloat16 where the CPU has bfloat16 units, else float32
    stem = prepacked_stem(model) if cpu_has_bf16() else model.stem_features
    with torch.no_grad():
        stored = stem(torch.from_numpy(s.images(s.episode_ids()[0], "center"))).half()
    assert torch.equal(eager.features, stored)
    assert torch.equal(lazy.features[torch.tensor([2])], stored[2:])


def test_privileged_targets_follow_each_sample_and_teach_the_state_head(tmp_path):
    """Each sample carries its frame's privileged row as its camera sees it (mirrored with the image),
    and training with ``state_weight`` fits the state head to them."""
    from crowdpilot.sim.privileged import SceneTargets, camera_targets, mirror_targets
    from crowdpilot.sim.scene import CameraRig

    rng = np.random.default_rng(1)
    s = EpisodeStore.create(tmp_path / "s", W, H)
    with s.writer(source="expert", seed=0) as w:
        for k in range(60):
            col = int(rng.integers(0, W - BLOCK))
            img = np.full((H, W, 3), 90, np.uint8)
            if k % 3:  # a person (the block) ahead; its column is the person's offset
                img[10:10 + BLOCK, col:col + BLOCK] = COLOURS[SubTask.CONFRONTING]
            y = (W / 2 - col - BLOCK / 2) / (W / 2) * 2.0
            row = SceneTargets(0.0, 0.0, 5.0, y, -1.0, 0.0) if k % 3 else SceneTargets(0.0, 0.0)
            w.add(Frame(timestamp_s=0.1 * k, speed_mps=1.0, expert_steer_deg=0.0, expert_speed_mps=1.0,
                        subtask_expert=int(SubTask.CONFRONTING)), {"left": img, "center": img, "right": img}, row)
        ep = w.commit()
    cfg = PolicyConfig(**{**CFG.__dict__, "state_head": True})
    model = new_policy(cfg, seed=0)
    samples = cache_samples(s, [ep], model, AugmentConfig(side_cameras=True, flip=True), lazy=True)
    stored = s.scene_targets(ep).astype(np.float64)
    rig, n = CameraRig(width=W, height=H), 60
    (x, y, _), yaw = rig.pose("left")
    left = camera_targets(stored, (x, y), yaw)
    got = samples.targets.numpy().astype(np.float64)
    # in cache order: left, left mirrored, centre, centre mirrored, right, right mirrored
    assert np.allclose(got[:n], left, equal_nan=True, atol=1e-5)
    assert np.allclose(got[n:2 * n], mirror_targets(left), equal_nan=True, atol=1e-5)
    assert np.allclose(got[2 * n:3 * n], stored, equal_nan=True) and np.isnan(got[2 * n:3 * n:3, 2]).all()
    assert np.allclose(got[3 * n:4 * n], mirror_targets(stored), equal_nan=True)
    centre = cache_samples(s, [ep], model, AugmentConfig(side_cameras=False, flip=True))
    rows = train_bc(model, centre, tmp_path / "p.pt", TrainConfig(epochs=15, batch_size=40, lr=3e-3, bf16=False,
                                                                  state_weight=1.0))
    assert rows[-1]["state_loss"] < 0.7 * rows[0]["state_loss"]
    model.eval()
    with torch.no_grad():
        pred = model.state(model.trunk(centre.features.float()))
    present = ~torch.isnan(centre.targets[:, 2])
    assert ((pred[:, 0] > 0) == present).float().mean() > 0.9  # who is there
    y = centre.targets[present, 3]
    assert torch.corrcoef(torch.stack([pred[present, 4], y]))[0, 1] > 0.8  # and where
    # without the weight the state head is not trained: its loss is not even computed
    plain = train_bc(new_policy(cfg, seed=0), centre, tmp_path / "q.pt", TrainConfig(epochs=1, bf16=False))
    assert plain[-1]["state_loss"] == 0.0


def test_an_epoch_trains_on_as_many_batches_as_it_draws():
    from crowdpilot.learning.bc import epoch_batches, epoch_order

    subtask = np.array([0] * 90 + [1] * 10)
    for cfg in (TrainConfig(batch_size=16), TrainConfig(batch_size=16, samples_per_epoch=40),
                TrainConfig(batch_size=16, samples_per_epoch=400),
                TrainConfig(batch_size=16, samples_per_epoch=400, balance="subtask")):
        order = epoch_order(subtask, cfg, 0)
        assert epoch_batches(cfg, 100) == -(-len(order) // 16)
    assert epoch_batches(TrainConfig(batch_size=16, samples_per_epoch=400), 100) == 7  # cut to the 100 there are


def test_the_meta_prior_offset_is_minus_tau_log_each_sub_tasks_share_of_the_meta_loss():
    from crowdpilot.errors import ConfigError
    from crowdpilot.learning.bc import meta_prior_offset

    subtask = torch.tensor([0] * 60 + [1] * 10 + [2] * 30)  # no crossing frame
    meta_w = torch.ones(100)
    meta_w[60:65] = 0  # five confronting frames that do not teach mu: its share is 5 of 95
    off = meta_prior_offset(subtask, meta_w, TrainConfig(meta_prior_correction=1.0))
    assert float(off[3]) == 0.0  # absent from the loss: left alone
    assert float(off[1] - off[0]) == pytest.approx(np.log(60 / 5), rel=1e-5)
    assert float(off[2] - off[0]) == pytest.approx(np.log(60 / 30), rel=1e-5)
    half = meta_prior_offset(subtask, meta_w, TrainConfig(meta_prior_correction=0.5))
    assert float(half[1] - half[0]) == pytest.approx(0.5 * np.log(60 / 5), rel=1e-5)
    # drawn balanced over the sub-tasks, the share is the drawn one: every sub-task drawn equally often
    drawn = meta_prior_offset(subtask, meta_w, TrainConfig(meta_prior_correction=1.0, balance="subtask"))
    assert float(drawn[2] - drawn[0]) == pytest.approx(0.0, abs=1e-5)
    assert torch.equal(meta_prior_offset(subtask, meta_w, TrainConfig()), torch.zeros(4))
    with pytest.raises(ConfigError, match="train.meta_prior_correction"):
        TrainConfig(meta_prior_correction=-1.0)


def test_the_prior_correction_names_a_rare_sub_task_in_eval_mode_only_and_survives_the_checkpoint(store, tmp_path):
    model = new_policy(CFG, seed=3)
    full = _samples(store, model)
    samples, rare = _rare_confronting(full)
    recall = {}
    for tau in (0.0, 1.0):
        m = new_policy(CFG, seed=3)
        train_bc(m, samples, tmp_path / f"{tau}.pt", TrainConfig(epochs=5, lr=3e-3, bf16=False,
                                                                   meta_prior_correction=tau))
        loaded, _ = load_checkpoint(tmp_path / f"{tau}.pt")
        assert torch.equal(loaded.meta_offset, m.meta_offset)
        with torch.no_grad():
            feats = full.features[rare].float()
            loaded.train()  # training sees the raw logits
            z = loaded.trunk(feats)
            assert torch.equal(loaded.head_logits(z)[0], loaded.meta(z))
            loaded.eval()  # driving sees them corrected
            z = loaded.trunk(feats)
            named = loaded.head_logits(z)[0]
            assert torch.allclose(named - loaded.meta(z), loaded.meta_offset.expand_as(named), atol=1e-5)
        recall[tau] = float((named.argmax(-1) == int(SubTask.CONFRONTING)).float().mean())
    assert torch.equal(load_checkpoint(tmp_path / "0.0.pt")[0].meta_offset, torch.zeros(4))
    assert recall[0.0] < 0.1 and recall[1.0] > recall[0.0] + 0.2, recall


def test_a_checkpoint_from_before_the_prior_correction_loads_with_none(tmp_path):
    from crowdpilot.policy.checkpoint import save_checkpoint

    model = new_policy(CFG, seed=0)
    save_checkpoint(tmp_path / "p.pt", model)
    payload = torch.load(tmp_path / "p.pt", weights_only=True)
    del payload["state_dict"]["meta_offset"]
    torch.save(payload, tmp_path / "old.pt")
    loaded, _ = load_checkpoint(tmp_path / "old.pt")
    assert torch.equal(loaded.meta_offset, torch.zeros(4))
    assert torch.equal(loaded.meta[3].weight, model.meta[3].weight)
