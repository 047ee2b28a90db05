import dataclasses

import pytest
import torch

from crowdpilot.errors import CheckpointError
from crowdpilot.policy.actions import ActionBins
from crowdpilot.policy.checkpoint import check_compatible, load_checkpoint, save_checkpoint
from crowdpilot.policy.export import export_onnx, onnx_probabilities, onnx_session
from crowdpilot.policy.model import HierarchicalPolicy, PolicyConfig

SMALL = PolicyConfig(image_height=48, image_width=64, crop_top=8, hidden=32)


def test_round_trip_keeps_weights_config_and_dataset(tmp_path):
    torch.manual_seed(0)
    m = HierarchicalPolicy(SMALL).eval()
    save_checkpoint(tmp_path / "p.pt", m, dataset_fingerprint="abc123", training={"epoch": 3})
    loaded, payload = load_checkpoint(tmp_path / "p.pt")
    assert loaded.cfg == SMALL and payload["dataset_fingerprint"] == "abc123" and payload["training"]["epoch"] == 3
    frames = torch.randint(0, 256, (2, 48, 64, 3), dtype=torch.uint8)
    with torch.no_grad():
        for a, b in zip(m(frames), loaded(frames), strict=True):
            assert torch.equal(a, b)


def test_mismatched_settings_and_foreign_files_are_refused(tmp_path):
    m = HierarchicalPolicy(SMALL)
    save_checkpoint(tmp_path / "p.pt", m)
    cfg = load_checkpoint(tmp_path / "p.pt")[0].cfg
    with pytest.raises(CheckpointError, match="trained on 64x48 images, given 128x96"):
        check_compatible(cfg, 96, 128)
    other = dataclasses.replace(SMALL.bins, speed_centres_mps=(0.0, 0.5, 1.0, 1.5))
    with pytest.raises(CheckpointError, match="bins.speed_centres_mps="):
        check_compatible(cfg, 48, 64, other)
    check_compatible(cfg, 48, 64, ActionBins())
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="junk.pt: not a crowdpilot checkpoint"):
        load_checkpoint(tmp_path / "junk.pt")
    torch.save({"checkpoint_version": 99}, tmp_path / "future.pt")
    with pytest.raises(CheckpointError, match="checkpoint_version=99, this crowdpilot reads 1"):
        load_checkpoint(tmp_path / "future.pt")
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "missing.pt")


def test_onnx_runtime_agrees_with_pytorch(tmp_path):
    torch.manual_seed(1)
    m = HierarchicalPolicy(SMALL).eval()
    m.meta_offset.copy_(torch.tensor([-1.0, 2.0, 0.5, 3.0]))  # the prior correction travels with the export
    path = export_onnx(m, tmp_path / "p.onnx")
    session = onnx_session(path)
    frame = torch.randint(0, 256, (48, 64, 3), dtype=torch.uint8)
    with torch.no_grad():
        ref = [t.softmax(-1).numpy() for t in m(frame[None])]
    got = onnx_probabilities(session, frame.numpy())
    for a, b in zip(ref, got, strict=True):
        assert a.shape == b.shape
        assert abs(a - b).max() < 1e-5
    m.meta_offset.zero_()
    with torch.no_grad():
        raw = m(frame[None])[0].softmax(-1).numpy()
    assert abs(raw - got[0]).max() > 0.05  # ONNX Runtime's meta probabilities are the corrected ones


@pytest.mark.parametrize("motion_gap", [0, 2])
def test_a_batch_under_onnx_runtime_gives_each_frame_the_bytes_it_gets_alone(tmp_path, motion_gap):
    import numpy as np

    from crowdpilot.labels import SubTask
    from crowdpilot.policy.export import _Probabilities
    from crowdpilot.policy.runtime import OnnxPolicy

    torch.manual_seed(2)
    cfg = dataclasses.replace(SMALL, motion_gap=motion_gap)
    m = HierarchicalPolicy(cfg).eval()
    policy = OnnxPolicy(export_onnx(m, tmp_path / "p.onnx"), cfg.bins, motion_gap=motion_gap)
    assert policy.session.get_inputs()[0].shape[0] != 1  # the batch size is free
    inputs = np.random.default_rng(0).integers(0, 256, (5, 48, 64, cfg.input_channels), dtype=np.uint8)
    subtasks = [None, SubTask.CROSSING, None, SubTask.CONFRONTING, None]
    batched = policy.decide_batch(inputs, subtasks)
    alone = [policy.decide_batch(inputs[i:i + 1], [g])[0] for i, g in enumerate(subtasks)]
    assert batched == alone  # every probability, bit for bit
    assert batched[1].subtask == SubTask(int(np.argmax(batched[1].meta_probs)))  # mu's own choice is kept
    assert len({b.meta_probs for b in batched}) == 5
    # an export from before the batch was free (fixed at 1) still runs, a frame at a time, alike
    example = torch.zeros(1, 48, 64, cfg.input_channels, dtype=torch.uint8)
    torch.onnx.export(_Probabilities(m).eval(), (example,), dynamo=True, input_names=["frames"],
                      output_names=["meta", "steer", "speed"], verbose=False).save(str(tmp_path / "old.onnx"))
    old = OnnxPolicy(tmp_path / "old.onnx", cfg.bins, motion_gap=motion_gap)
    assert old.session.get_inputs()[0].shape[0] == 1
    assert old.decide_batch(inputs, subtasks) == batched
    # the export carries its config: the car loads it without the checkpoint (and without PyTorch)
    from crowdpilot.errors import CheckpointError
    from crowdpilot.policy.onnx import load_onnx_policy

    car, info = load_onnx_policy(tmp_path / "p.onnx")
    assert (info.bins, info.image_width, info.image_height, info.motion_gap) == (cfg.bins, 64, 48, motion_gap)
    assert car.decide_batch(inputs, subtasks) == batched
    with pytest.raises(CheckpointError, match="old.onnx: no crowdpilot policy config in the ONNX file's metadata"):
        load_onnx_policy(tmp_path / "old.onnx")


def test_checkpoints_are_replaced_atomically_from_a_file_beside_them(tmp_path, monkeypatch):
    import os

    from crowdpilot.policy.checkpoint import copy_checkpoint

    m = HierarchicalPolicy(SMALL)
    path = save_checkpoint(tmp_path / "p.pt", m, dataset_fingerprint="old")
    replaced, real_replace = [], os.replace
    monkeypatch.setattr(os, "replace", lambda src, dst: replaced.append((src, dst)) or real_replace(src, dst))
    save_checkpoint(path, m, dataset_fingerprint="new")
    (src, dst), = replaced
    assert dst == path and src.parent == path.parent and src.name.startswith(".p.pt.tmp-")

    def dies_half_way(payload, f):  # a full disk or a kill mid-write
        f.write_bytes(b"half a checkpoint")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(torch, "save", dies_half_way)
    with pytest.raises(OSError, match="No space left"):
        save_checkpoint(path, m, dataset_fingerprint="lost")
    assert load_checkpoint(path)[1]["dataset_fingerprint"] == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.pt"]  # no temporary file left behind
    copy_checkpoint(path, tmp_path / "copy.pt")  # dagger's policy 0, copied the same way
    assert (tmp_path / "copy.pt").read_bytes() == path.read_bytes()
