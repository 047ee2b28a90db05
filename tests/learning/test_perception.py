import math

import numpy as np
import pytest
import torch

from crowdpilot.errors import ConfigError
from crowdpilot.learning.perception import (
    PerceptionConfig,
    SceneEpisode,
    collect_scenes,
    path_side,
    perception_samples,
    pretrain_trunk,
    trunk_stage_names,
)
from crowdpilot.policy.model import HierarchicalPolicy, PolicyConfig
from crowdpilot.sim.privileged import mirror_targets
from crowdpilot.sim.scene import CameraRig

POLICY = PolicyConfig(freeze_until="layer3", image_height=48, image_width=64, crop_top=8)


def _episodes(n: int, frames: int = 32, seed: int = 0) -> list[SceneEpisode]:
    """Frames with a white block left or right of the middle and a person 4 m ahead on that side of
    the centre line: the side is learnable from the pixels alone."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        side = rng.choice([-1.0, 1.0], frames)
        images = np.full((frames, 3, 48, 64, 3), 90, np.uint8)
        for i, s in enumerate(side):
            col = 8 if s > 0 else 48  # left of the image is left of the car (y positive)
            images[i, :, 24:34, col:col + 8] = 255
        targets = np.stack([np.zeros(frames), np.zeros(frames), np.full(frames, 4.0), side,
                            np.zeros(frames), np.zeros(frames)], 1)
        out.append(SceneEpisode(images, targets))
    return out


def test_path_side_is_the_persons_offset_from_the_centre_line():
    nan = math.nan
    rows = torch.tensor([[0.0, 0.0, 5.0, 0.5, 0, 0],  # left of the line
                         [0.0, 0.0, 5.0, -0.5, 0, 0],  # right
                         [1.0, 0.0, 5.0, -0.5, 0, 0],  # the car 1 m left: the person 0.5 m left of the line
                         [0.0, 10.0, 5.0, -0.5, 0, 0],  # car turned 10 degrees left: 5 sin 10 - 0.49 = 0.38 m left
                         [0.0, 0.0, 5.0, 0.01, 0, 0],  # on the line: no side
                         [0.0, 0.0, nan, nan, nan, nan]])  # nobody ahead
    side, known = path_side(rows)
    assert side[:4].tolist() == [1.0, 0.0, 1.0, 1.0]
    assert known.tolist() == [True, True, True, True, False, False]


def test_samples_are_every_camera_and_its_mirror_image():
    episodes = _episodes(2, frames=5)
    model = HierarchicalPolicy(POLICY).eval()
    s = perception_samples(model, episodes)
    assert len(s) == 2 * 3 * 2 * 5 and s.features.dtype == torch.float16
    assert s.episode.tolist() == [0] * 30 + [1] * 30
    # centre camera (the second of CAMERAS) of episode 0: its rows, then their mirror image
    centre = s.targets[10:20].double().numpy()
    assert np.allclose(centre[:5], episodes[0].targets) and np.allclose(centre[5:], mirror_targets(episodes[0].targets))
    with torch.no_grad():
        mirrored = model.stem_features(torch.from_numpy(np.ascontiguousarray(episodes[0].images[:, 1, :, ::-1])))
    assert torch.equal(s.features[15:20], mirrored.half())
    assert bool(s.known.all())
    assert torch.equal(s.side[10:15], 1.0 - s.side[15:20])  # a mirror image swaps the side


def test_the_side_is_the_worlds_whatever_the_camera():
    """A person 0.05-0.2 m off the centre line is on that side for every camera of the frame (a side
    camera's row seen as the centre camera's moves the line by the mount's forward offset times the
    sine of its yaw: 0.1 m on the default rig)."""
    rows = np.array([[0.0, 0.0, 5.0, y, 0.0, 0.0] for y in (0.08, -0.08, 0.15, -0.2, 0.01)])
    images = np.zeros((len(rows), 3, 48, 64, 3), np.uint8)
    s = perception_samples(HierarchicalPolicy(POLICY).eval(), [SceneEpisode(images, rows)])
    n = len(rows)
    for c in range(3):  # each camera's unmirrored rows, then its mirrored ones
        assert s.side[2 * c * n:(2 * c + 1) * n].tolist() == [1.0, 0.0, 1.0, 0.0, 1.0]
        assert s.known[2 * c * n:(2 * c + 1) * n].tolist() == [True, True, True, True, False]
        assert s.side[(2 * c + 1) * n:(2 * c + 2) * n].tolist()[:4] == [0.0, 1.0, 0.0, 1.0]


def test_pretraining_learns_the_side_and_writes_a_backbone_the_policy_loads_frozen(tmp_path):
    cfg = PerceptionConfig(episodes=4, held_out=1, steps=30, batch_size=16, lr=3e-3)
    record = pretrain_trunk(POLICY, _episodes(4, frames=16), cfg, tmp_path / "trunk.pth")
    assert record["loss_last"] < 0.6 * record["loss_first"]
    assert record["train_samples"] == 3 * 6 * 16 and record["held_out_samples"] == 6 * 16
    assert record["trunk"] == ["layer4"] and record["stages"] == "layer4"
    assert record["held_out"]["side_right"]["2-5"]["right"] > 0.9
    assert record["held_out"]["person_ahead_right"] > 0.9
    state = torch.load(tmp_path / "trunk.pth", weights_only=True)
    assert state["conv1.weight"].dtype == torch.float16 and state["bn1.num_batches_tracked"].dtype == torch.int64
    tracked = state["layer4.0.bn1.num_batches_tracked"]
    assert tracked.dtype == torch.int64 and int(tracked) == 30  # one a step
    assert "conv1.weight" in state and "layer3.1.bn2.running_var" in state and "layer4.1.conv2.weight" in state
    frozen = PolicyConfig(**{**POLICY.__dict__, "weights": str(tmp_path / "trunk.pth"), "freeze_until": "layer4"})
    model = HierarchicalPolicy(frozen)
    assert not any(p.requires_grad for p in model.stem.parameters()) and not list(model.trunk.parameters())
    ours = model.state_dict()
    assert torch.equal(ours["stem.4.1.conv2.weight"], state["layer4.1.conv2.weight"].float())
    assert torch.equal(ours["stem.0.0.weight"], state["conv1.weight"].float())
    # the stem below the trunk is the one it was given (seeded by the config's train_seed), unchanged
    torch.manual_seed(cfg.train_seed)
    given = HierarchicalPolicy(POLICY).state_dict()
    assert torch.equal(ours["stem.0.0.weight"], given["stem.0.0.weight"].half().float())


def test_pretraining_is_deterministic(tmp_path):
    cfg = PerceptionConfig(episodes=2, held_out=0, steps=3, batch_size=8)
    data = _episodes(2, frames=6)
    a = pretrain_trunk(POLICY, data, cfg, tmp_path / "a.pth")
    b = pretrain_trunk(POLICY, data, cfg, tmp_path / "b.pth")
    assert a["loss_last"] == b["loss_last"] and a["held_out"] == {}
    sa, sb = torch.load(tmp_path / "a.pth", weights_only=True), torch.load(tmp_path / "b.pth", weights_only=True)
    assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


def test_the_config_refuses_test_roads_unknown_scenarios_and_a_stem_with_no_trunk_above():
    with pytest.raises(ConfigError, match="perception.regions.*test-1.*a train region"):
        PerceptionConfig(regions=("test-1",))
    with pytest.raises(ConfigError, match="perception.scenarios.*'walking'"):
        PerceptionConfig(scenarios=("confronting", "walking"))
    with pytest.raises(ConfigError, match="perception.held_out"):
        PerceptionConfig(episodes=2, held_out=2)
    last = PolicyConfig(**{**POLICY.__dict__, "freeze_until": "layer4"})
    assert trunk_stage_names(last) == [] and trunk_stage_names(POLICY) == ["layer4"]
    with pytest.raises(ConfigError, match="policy.freeze_until='layer4'"):
        pretrain_trunk(last, _episodes(2, frames=2), PerceptionConfig(episodes=2, held_out=0), "never.pth")


def test_collect_scenes_records_three_cameras_and_the_person_ahead():
    cfg = PerceptionConfig(episodes=2, every=20, held_out=1, regions=("train-1",), scenarios=("confronting",))
    data = collect_scenes(cfg, CameraRig(width=32, height=24))
    assert len(data) == 2
    for ep in data:
        assert ep.images.shape[1:] == (3, 24, 32, 3) and ep.images.dtype == np.uint8
        assert ep.targets.shape == (len(ep.images), 6)
        assert np.isfinite(ep.targets[:, :2]).all()
        ahead = ep.targets[~np.isnan(ep.targets[:, 2])]
        assert len(ahead) > 0 and (ahead[:, 2] > 0).all() and (ahead[:, 2] < 12.0).all()  # the oncoming walker
    again = collect_scenes(cfg, CameraRig(width=32, height=24))
    assert all(np.array_equal(a.targets, b.targets, equal_nan=True) and np.array_equal(a.images, b.images)
               for a, b in zip(data, again, strict=True))
