import numpy as np
import pytest
import torch
import torchvision

from crowdpilot.errors import ConfigError
from crowdpilot.labels import SubTask
from crowdpilot.policy.model import HierarchicalPolicy, PolicyConfig, act

SMALL = PolicyConfig(image_height=48, image_width=64, crop_top=8, hidden=32)


def test_outputs_and_frozen_stem():
    """Logits of the stated shapes; an optimiser step on every parameter moves the trunk and the
    heads but leaves the frozen stem (weights and batch-norm statistics) as it was; ``act`` decides
    from the eval-mode distributions, each summing to 1."""
    torch.manual_seed(0)
    m = HierarchicalPolicy(SMALL)
    frames = torch.randint(0, 256, (3, 48, 64, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(1))
    bins = SMALL.bins
    assert m.stem_features(frames).shape == (3, 256, 3, 4)  # resnet18 cut after layer3: 40x64 / 16, rounded up
    assert all(not p.requires_grad for p in m.stem.parameters())
    assert all(p.requires_grad for p in (*m.trunk.parameters(), *m.meta.parameters(), *m.tasks.parameters()))
    stem_before = {k: v.clone() for k, v in m.stem.state_dict().items()}
    trunk_before = {k: v.clone() for k, v in m.trunk.named_parameters()}
    m.train()
    meta, steer, speed = m(frames)
    assert meta.shape == (3, 4) and steer.shape == (3, 4, bins.n_steer) and speed.shape == (3, 4, bins.n_speed)
    loss = (torch.nn.functional.cross_entropy(meta, torch.tensor([0, 1, 3]))
            + torch.nn.functional.cross_entropy(steer.flatten(0, 1), torch.arange(12) % bins.n_steer)
            + torch.nn.functional.cross_entropy(speed.flatten(0, 1), torch.arange(12) % bins.n_speed))
    optimiser = torch.optim.SGD(m.parameters(), lr=0.1)  # all of them: the stem must stay put by itself
    loss.backward()
    assert all(p.grad is None for p in m.stem.parameters())
    optimiser.step()
    assert all(torch.equal(v, stem_before[k]) for k, v in m.stem.state_dict().items())
    assert all(not torch.equal(p, trunk_before[k]) for k, p in m.trunk.named_parameters())
    out = act(m, frames[0].numpy())
    with torch.no_grad():
        meta, steer, speed = (t[0].softmax(-1) for t in m.eval()(frames[:1]))
    assert out.subtask == SubTask(int(meta.argmax()))
    np.testing.assert_allclose(out.meta_probs, meta.numpy(), rtol=1e-6)
    np.testing.assert_allclose(out.steer_probs, steer[int(out.subtask)].numpy(), rtol=1e-6)
    np.testing.assert_allclose(out.speed_probs, speed[int(out.subtask)].numpy(), rtol=1e-6)
    for probs, n in ((out.meta_probs, 4), (out.steer_probs, bins.n_steer), (out.speed_probs, bins.n_speed)):
        assert len(probs) == n and sum(probs) == pytest.approx(1.0, abs=1e-5)


def test_backbone_by_name_and_freeze_choices():
    m = HierarchicalPolicy(PolicyConfig(backbone="mobilenet_v3_small", freeze_until="features.3", image_height=48,
                                        image_width=64, crop_top=8, hidden=16))
    assert m.feature_dim == 576
    with pytest.raises(ConfigError, match="policy.backbone='resnet9000'"):
        HierarchicalPolicy(PolicyConfig(backbone="resnet9000"))
    with pytest.raises(ConfigError, match="policy.freeze_until='layer7': one of none, stem, layer1"):
        HierarchicalPolicy(PolicyConfig(freeze_until="layer7"))
    with pytest.raises(ConfigError, match="policy.weights='/nonexistent.pth': no such file"):
        HierarchicalPolicy(PolicyConfig(weights="/nonexistent.pth"))


def test_local_weights_file_is_loaded(tmp_path):
    torch.manual_seed(3)
    reference = torchvision.models.resnet18()
    torch.save(reference.state_dict(), tmp_path / "resnet18.pth")
    torch.manual_seed(4)  # a different initialisation, overwritten by the file
    m = HierarchicalPolicy(PolicyConfig(weights=str(tmp_path / "resnet18.pth"), image_height=48, image_width=64,
                                        crop_top=8))
    assert torch.equal(m.stem[0][0].weight, reference.conv1.weight)
    assert torch.equal(m.trunk[-3][0].conv1.weight, reference.layer4[0].conv1.weight)
    # batch norm's running statistics are the file's too: building the policy runs a blank image
    # through it, which in training mode moved them 10% of the way to the blank's
    reference.layer1[0].bn1.running_var.fill_(4.0)
    torch.save(reference.state_dict(), tmp_path / "resnet18.pth")
    m = HierarchicalPolicy(PolicyConfig(weights=str(tmp_path / "resnet18.pth"), image_height=48, image_width=64,
                                        crop_top=8))
    assert torch.equal(m.stem[1][0].bn1.running_var, torch.full((64,), 4.0))
    assert torch.equal(m.stem[0][1].running_mean, reference.bn1.running_mean)


def test_campus_weights_are_the_shipped_stem_or_a_clear_error():
    import json

    from crowdpilot.policy.model import CAMPUS_WEIGHTS, stem_names

    cfg = PolicyConfig(weights="campus", freeze_until="layer2", image_height=48, image_width=64, crop_top=8)
    path = CAMPUS_WEIGHTS / "campus-resnet18-layer2.pth"
    state = torch.load(path, weights_only=True)
    m = HierarchicalPolicy(cfg)
    ours = m.state_dict()
    for key, tv in stem_names(cfg).items():  # every stem tensor comes from the file
        assert torch.equal(ours[key], state[tv].to(ours[key].dtype))
    record = json.loads(path.with_suffix(".pth.json").read_text())
    assert record["backbone"] == "resnet18" and record["stages"] == "layer2" and record["image"] == [48, 64]
    assert record["config"]["regions"] == ["train"]  # never the test roads
    # the whole backbone the experiment freezes: that stem, and the trunk pretrained above it
    cfg4 = PolicyConfig(weights="campus", freeze_until="layer4", image_height=48, image_width=64, crop_top=8)
    path4 = CAMPUS_WEIGHTS / "campus-resnet18-layer4.pth"
    state4 = torch.load(path4, weights_only=True)
    ours4 = HierarchicalPolicy(cfg4).state_dict()
    for key, tv in stem_names(cfg4).items():
        assert torch.equal(ours4[key], state4[tv].to(ours4[key].dtype))
    assert torch.equal(state4["conv1.weight"].float(), state["conv1.weight"].half().float())  # the stem it sat on
    assert all(v.dtype == torch.int64 for k, v in state4.items() if k.endswith("num_batches_tracked"))
    record4 = json.loads(path4.with_suffix(".pth.json").read_text())
    assert record4["stem"] == "layer2" and record4["trunk"] == ["layer3", "layer4"] and record4["image"] == [48, 64]
    assert record4["stem_weights"] == "campus" and record4["config"]["regions"] == ["train"]
    with pytest.raises(ConfigError, match="policy.weights='campus': none shipped for mobilenet_v3_small up to "
                                          "features.3 \\(shipped: resnet18-layer2, resnet18-layer4\\)"):
        HierarchicalPolicy(PolicyConfig(backbone="mobilenet_v3_small", freeze_until="features.3", weights="campus"))


def test_crop_removes_the_top_rows():
    m = HierarchicalPolicy(SMALL)
    frames = torch.zeros(1, 48, 64, 3, dtype=torch.uint8)
    assert m.preprocess(frames).shape == (1, 3, 40, 64)
    sky = frames.clone()
    sky[:, :8] = 255  # only the cropped rows differ
    assert torch.equal(m.preprocess(frames), m.preprocess(sky))
    np.testing.assert_allclose(m.preprocess(frames)[0, :, 0, 0].numpy(), [-2.1179, -2.0357, -1.8044], atol=1e-3)
