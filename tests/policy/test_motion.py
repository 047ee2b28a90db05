"""A policy that also sees an earlier image (``PolicyConfig.motion_gap``): the model, the runtime's
frame history, the cached training samples and the deployment export agree on what it sees."""

import dataclasses

import numpy as np
import pytest
import torch

from crowdpilot.errors import ConfigError
from crowdpilot.policy.checkpoint import save_checkpoint
from crowdpilot.policy.model import HierarchicalPolicy, PolicyConfig, act
from crowdpilot.policy.runtime import FrameHistory, load_driver

MOTION = PolicyConfig(image_height=48, image_width=64, crop_top=8, hidden=32, freeze_until="layer2", motion_gap=3)


def _frames(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (n, 48, 64, 3), dtype=np.uint8)


def test_the_earlier_image_passes_the_stem_on_its_own_and_changes_the_decision():
    torch.manual_seed(0)
    m = HierarchicalPolicy(MOTION).eval()
    assert MOTION.input_channels == 6 and PolicyConfig().input_channels == 3
    now, before = (torch.from_numpy(f) for f in _frames(2))
    pair = torch.cat([now, before], -1)[None]
    with torch.no_grad():
        feats = m.stem_features(pair)
        single = m.stem(m.preprocess(now[None]))
        assert feats.shape == (1, 2 * single.shape[1], *single.shape[2:])  # (1, 256, 5, 8): both images
        # the current image first (a batch of two images, so equal up to the convolutions' rounding)
        torch.testing.assert_close(feats[:, :single.shape[1]], single, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(feats[:, single.shape[1]:], m.stem(m.preprocess(before[None])), rtol=1e-5,
                                   atol=1e-5)
        same = torch.cat([now, now], -1)[None]
        assert not torch.allclose(m(pair)[0], m(same)[0])  # what the earlier image shows reaches mu
    with pytest.raises(ConfigError, match="policy.motion_gap"):
        PolicyConfig(motion_gap=-1)


def test_frame_history_pairs_each_frame_with_the_one_gap_calls_before():
    frames = _frames(6)
    h = FrameHistory(2)
    out = [h(f) for f in frames]
    assert all(o.shape == (48, 64, 6) for o in out)
    earlier = [0, 0, 0, 1, 2, 3]  # until there is one, the episode's first
    for t, o in enumerate(out):
        assert np.array_equal(o[..., :3], frames[t]) and np.array_equal(o[..., 3:], frames[earlier[t]])
    h.reset()
    assert np.array_equal(h(frames[5])[..., 3:], frames[5])  # a new episode starts from its own first frame
    first = frames[0]
    assert FrameHistory(0)(first) is first  # no gap: the frame as it is


def test_every_runtime_keeps_the_history_and_the_onnx_export_agrees(tmp_path):
    torch.manual_seed(1)
    m = HierarchicalPolicy(MOTION).eval()
    save_checkpoint(tmp_path / "m.pt", m)
    frames = _frames(5, seed=2)
    ref, h = [], FrameHistory(3)
    for f in frames:
        ref.append(act(m, h(f)))
    for runtime in ("torch", "onnx"):
        learner, cfg = load_driver(tmp_path / "m.pt", runtime)
        assert cfg.motion_gap == 3
        for _ in range(2):  # reset() between episodes: the second sees what the first did
            learner.reset()
            for f, r in zip(frames, ref, strict=True):
                out = learner(f, None)
                np.testing.assert_allclose(out.meta_probs, r.meta_probs, atol=2e-3)
                assert out.subtask == r.subtask


def test_cached_samples_pair_frame_t_with_frame_t_minus_gap(tmp_path):
    from crowdpilot.data.collect import collect_expert
    from crowdpilot.data.store import EpisodeStore
    from crowdpilot.learning.augment import AugmentConfig
    from crowdpilot.learning.dataset import cache_samples
    from crowdpilot.sim.scenarios import Scenario, ScenarioConfig
    from crowdpilot.sim.world import WorldConfig

    store = EpisodeStore.create(tmp_path / "s", 64, 48)
    world = WorldConfig(scenario=ScenarioConfig(n_background=0))
    collect_expert(store, [Scenario.PATH_FOLLOWING], ["train-1"], 1, world=world)
    ep = store.episode_ids()[0]
    torch.manual_seed(2)
    m = HierarchicalPolicy(MOTION).eval()
    plain = AugmentConfig(side_cameras=False, flip=False)
    samples = cache_samples(store, [ep], m, plain, bf16=False)
    images = store.images(ep, "center")
    assert len(samples) == len(images)  # demonstrations: every frame
    for t in (0, 2, 3, len(images) - 1):
        pair = np.concatenate([images[t], images[max(t - 3, 0)]], -1)
        with torch.no_grad():
            want = m.stem_features(torch.from_numpy(pair)[None])[0].to(torch.float16)
        assert torch.equal(samples.features[t], want), t
    # lighting: a pair is lit as one, so an image beside itself stays one image twice
    lit = cache_samples(store, [ep], m, dataclasses.replace(plain, photometric=0.3), bf16=False)
    c = lit.features.shape[1] // 2
    assert torch.equal(lit.features[0, :c], lit.features[0, c:])  # frame 0's earlier image is frame 0
    assert not torch.equal(lit.features[0], samples.features[0])


def test_the_drive_loop_resets_the_learner_before_every_episode(straight_region):
    from helpers import StraightLearner

    from crowdpilot.drive.loop import DriveConfig, drive_episode
    from crowdpilot.expert import ScriptedExpert
    from crowdpilot.sim.env import CampusEnv
    from crowdpilot.sim.scenarios import ScenarioConfig
    from crowdpilot.sim.scene import CameraRig
    from crowdpilot.sim.world import WorldConfig

    class Learner(StraightLearner):
        def __init__(self):
            super().__init__()
            self.resets = []

        def reset(self):
            self.resets.append(self.calls)

    env = CampusEnv(scenario="path_following", region=straight_region, camera=CameraRig(width=64, height=48),
                    world=WorldConfig(scenario=ScenarioConfig(n_background=0), time_limit_s=1.0))
    learner = Learner()
    for seed in (0, 1):
        drive_episode(env, seed, ScriptedExpert(), learner, DriveConfig(gate=False))
    env.close()
    assert learner.resets == [0, learner.calls // 2] and learner.calls == 20  # 1 s at 10 Hz, twice
