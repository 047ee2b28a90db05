import numpy as np
import pytest
import torch

from crowdpilot.errors import ConfigError
from crowdpilot.learning.pretrain import PretrainConfig, collect_parts, part_iou, part_weights, pretrain_stem
from crowdpilot.policy.model import HierarchicalPolicy, PolicyConfig, stem_names
from crowdpilot.sim.scene import PARTS, CameraRig

POLICY = PolicyConfig(freeze_until="layer1", image_height=48, image_width=64, crop_top=8)


def _episodes(n: int, frames: int = 24, seed: int = 0):
    """Frames of coloured blocks whose part is their colour: learnable from the pixels alone."""
    rng = np.random.default_rng(seed)
    palette = rng.integers(0, 256, (len(PARTS), 3))
    out = []
    for _ in range(n):
        parts = rng.integers(0, 4, (frames, 6, 8)).repeat(8, 1).repeat(8, 2).astype(np.uint8)
        images = palette[parts].astype(np.uint8)
        out.append((images, parts))
    return out


def test_pretraining_fits_the_parts_and_writes_the_stem_the_policy_loads(tmp_path):
    cfg = PretrainConfig(episodes=3, held_out=1, steps=60, batch_size=16, lr=3e-3, photometric=0.0)
    record = pretrain_stem(POLICY, _episodes(3), cfg, tmp_path / "stem.pth")
    assert record["loss_last"] < 0.5 * record["loss_first"]
    assert record["train_frames"] == 48 and record["held_out_frames"] == 24
    assert set(record["held_out_iou"]) == set(PARTS) and record["held_out_iou"]["sky"] > 0.5
    assert (tmp_path / "stem.pth.json").is_file()
    state = torch.load(tmp_path / "stem.pth", weights_only=True)
    assert set(state) == set(stem_names(POLICY).values())  # torchvision's names: conv1.weight, layer1.0...
    loaded = HierarchicalPolicy(PolicyConfig(**{**POLICY.__dict__, "weights": str(tmp_path / "stem.pth")}))
    fresh = HierarchicalPolicy(POLICY)
    ours = loaded.state_dict()
    for key, tv in stem_names(POLICY).items():
        assert torch.equal(ours[key], state[tv])
    assert not torch.equal(ours["stem.0.0.weight"], fresh.state_dict()["stem.0.0.weight"])
    # batch norm learnt the statistics the frozen stem will run with
    assert not torch.equal(state["bn1.running_mean"], torch.zeros_like(state["bn1.running_mean"]))


def test_pretraining_is_deterministic(tmp_path):
    cfg = PretrainConfig(episodes=2, held_out=0, steps=4, batch_size=8)
    data = _episodes(2, frames=8)
    a = pretrain_stem(POLICY, data, cfg, tmp_path / "a.pth")
    b = pretrain_stem(POLICY, data, cfg, tmp_path / "b.pth")
    assert a["loss_last"] == b["loss_last"] and a["held_out_iou"] == {}
    sa, sb = torch.load(tmp_path / "a.pth", weights_only=True), torch.load(tmp_path / "b.pth", weights_only=True)
    assert all(torch.equal(sa[k], sb[k]) for k in sa)


def test_part_weights_and_iou():
    parts = np.array([[0, 0, 0, 2]], dtype=np.uint8)  # shares 3/4 and 1/4
    w = part_weights(parts)
    assert w[1] == 0 and w[2] / w[0] == pytest.approx(np.sqrt(3))
    assert (w * np.bincount(parts.ravel(), minlength=len(PARTS)) / 4).sum() == pytest.approx(1.0)
    iou = part_iou(np.array([0, 0, 2, 2]), np.array([0, 2, 2, 2]))
    assert iou["sky"] == pytest.approx(1 / 2) and iou["path"] == pytest.approx(2 / 3) and iou["grass"] is None


def test_the_test_roads_are_never_pretraining_data():
    with pytest.raises(ConfigError, match="pretrain.regions.*test-1.*a train region"):
        PretrainConfig(regions=("test-1",))
    with pytest.raises(ConfigError, match="pretrain.held_out"):
        PretrainConfig(episodes=2, held_out=2)


def test_collect_parts_records_three_cameras_of_every_nth_frame():
    cfg = PretrainConfig(episodes=2, every=25, held_out=1, regions=("train-1",))
    data = collect_parts(cfg, CameraRig(width=32, height=24))
    assert len(data) == 2
    for images, parts in data:
        assert images.shape[1:] == (24, 32, 3) and parts.shape == images.shape[:3] and len(images) % 3 == 0
        assert parts.dtype == np.uint8 and parts.max() < len(PARTS)
        assert (parts == PARTS.index("path")).mean() > 0.2 and (parts == 0).mean() > 0.1  # path below, sky above
    again = collect_parts(cfg, CameraRig(width=32, height=24))
    assert all(np.array_equal(a[1], b[1]) for a, b in zip(data, again, strict=True))
