import numpy as np
import pytest
import torch
from helpers import run_main

from crowdpilot.data.store import EpisodeStore, Frame
from crowdpilot.errors import CheckpointError
from crowdpilot.evaluation.offline import confusion_rows, meta_confusion, meta_mistakes
from crowdpilot.labels import Driver, SubTask
from crowdpilot.learning.bc import new_policy
from crowdpilot.policy.checkpoint import save_checkpoint
from crowdpilot.policy.model import PolicyConfig

W, H = 64, 48


def _images(k: int) -> dict[str, np.ndarray]:
    img = np.full((H, W, 3), 60 + 3 * k, np.uint8)
    return {c: img for c in ("left", "center", "right")}


def _store(tmp_path) -> EpisodeStore:
    store = EpisodeStore.create(tmp_path / "data", W, H)
    # demonstrations: mu* cycles path following, crossing, crossing, unlabelled (-1)
    with store.writer(source="expert", scenario="crossing", seed=0, iteration=0) as w:
        for k in range(12):
            mu = (int(SubTask.PATH_FOLLOWING), int(SubTask.CROSSING), int(SubTask.CROSSING), -1)[k % 4]
            w.add(Frame(timestamp_s=0.1 * k, speed_mps=1.0, expert_steer_deg=0.0, expert_speed_mps=1.0,
                        subtask_expert=mu), _images(k))
        w.commit(outcome="success")
    # an iteration: the learner drives 7 frames of confronting, the expert the last 3
    with store.writer(source="lfi", scenario="confronting", seed=1, iteration=2) as w:
        for k in range(10):
            driver = Driver.LEARNER if k < 7 else Driver.EXPERT
            w.add(Frame(timestamp_s=0.1 * k, speed_mps=1.0, driver=int(driver),
                        subtask_expert=int(SubTask.CONFRONTING), subtask_learner=int(SubTask.CROSSING)), _images(k))
        w.commit(outcome="intervention")
    return store


def _always_naming(g: SubTask, seed: int = 0):
    """A policy whose meta-controller names ``g`` on every image."""
    model = new_policy(PolicyConfig(image_height=H, image_width=W, crop_top=8, freeze_until="layer2"), seed=seed)
    with torch.no_grad():
        last = model.meta[-1]
        last.weight.zero_()
        last.bias.copy_(torch.tensor([5.0 if k == g else 0.0 for k in range(4)]))
    return model.eval()


def test_counts_rows_mu_star_columns_named_per_source_iteration_and_driver(tmp_path):
    store = _store(tmp_path)
    conf = meta_confusion(_always_naming(SubTask.CROSSING), store)
    assert list(conf) == [("expert", 0, "expert"), ("lfi", 2, "expert"), ("lfi", 2, "learner")]
    demo = conf[("expert", 0, "expert")]
    assert demo[SubTask.PATH_FOLLOWING, SubTask.CROSSING] == 3 and demo[SubTask.CROSSING, SubTask.CROSSING] == 6
    assert demo.sum() == 9  # the three unlabelled frames are left out
    assert conf[("lfi", 2, "learner")][SubTask.CONFRONTING, SubTask.CROSSING] == 7
    assert conf[("lfi", 2, "expert")].sum() == 3
    rows = {(r["source"], r["driver"]): r for r in confusion_rows(conf)}
    assert rows[("expert", "expert")]["crossing"] == {"frames": 6, "recalled": 6, "recall": 1.0, "named": 9}
    assert rows[("expert", "expert")]["path_following"]["recall"] == 0.0
    assert rows[("expert", "expert")]["confronting"]["recall"] is None
    assert rows[("lfi", "learner")]["confronting"] == {"frames": 7, "recalled": 0, "recall": 0.0, "named": 0}


def test_policies_meet_the_same_frames_and_a_shared_stem_runs_once(tmp_path, monkeypatch):
    store = _store(tmp_path)
    models = {"crossing": _always_naming(SubTask.CROSSING), "confronting": _always_naming(SubTask.CONFRONTING),
              "other stem": _always_naming(SubTask.CONFRONTING, seed=1)}
    calls = {name: 0 for name in models}
    for name, model in models.items():
        real = model.stem_features
        monkeypatch.setattr(model, "stem_features", lambda x, real=real, name=name: calls.__setitem__(
            name, calls[name] + 1) or real(x))
    out = meta_mistakes(models, store, store.episode_ids())
    # the demonstrations' 9 labelled frames (3 path following, 6 crossing), the iteration's 10 of confronting
    assert out == {"every": 1, "frames": {"0": 9, "2": 10},
                   "mistakes": {"crossing": {"0": 3, "2": 10}, "confronting": {"0": 9, "2": 0},
                                "other stem": {"0": 9, "2": 0}}}
    assert calls == {"crossing": 2, "confronting": 0, "other stem": 2}  # one pass per episode and stem
    # every second frame: demonstration frames 0, 2, .., 10 (path following, crossing in turn), 0, 2, .., 8
    half = meta_mistakes(models, store, store.episode_ids(), every=2)
    assert half["frames"] == {"0": 6, "2": 5} and half["mistakes"]["crossing"] == {"0": 3, "2": 5}


class _ByFrameIndex(torch.nn.Module):
    """Names path following on the even frames of an episode and crossing on the odd ones (it reads
    the index back from the image's brightness, 60 + 3k)."""

    cfg = PolicyConfig(image_height=H, image_width=W)

    def forward(self, frames):
        k = torch.round((frames.float().mean(dim=(1, 2, 3)) - 60) / 3).long()
        return torch.nn.functional.one_hot(torch.where(k % 2 == 1, 3, 0), 4).float(), None, None


def test_each_frame_is_judged_on_its_own_image_across_batches(tmp_path):
    store = _store(tmp_path)
    conf = meta_confusion(_ByFrameIndex(), store, batch=5)
    demo = conf[("expert", 0, "expert")]
    # mu* of frame k: path following where k % 4 == 0 (even: named path following), crossing where
    # k % 4 is 1 or 2 (named crossing on 1, 5, 9; path following on 2, 6, 10)
    assert demo[SubTask.PATH_FOLLOWING].tolist() == [3, 0, 0, 0]
    assert demo[SubTask.CROSSING].tolist() == [3, 0, 0, 3]
    # the learner drove frames 0-6 (named crossing on 1, 3, 5), the expert 7-9 (on 7, 9)
    assert conf[("lfi", 2, "learner")][SubTask.CONFRONTING].tolist() == [4, 0, 0, 3]
    assert conf[("lfi", 2, "expert")][SubTask.CONFRONTING].tolist() == [1, 0, 0, 2]


def test_a_policy_for_other_images_is_refused(tmp_path):
    store = EpisodeStore.create(tmp_path / "small", 32, 24)
    model = _always_naming(SubTask.CROSSING)
    with pytest.raises(CheckpointError, match="trained on 64x48 images, given 32x24"):
        meta_confusion(model, store)


def test_cli_prints_the_table(tmp_path, capsys, monkeypatch):
    store = _store(tmp_path)
    ckpt = tmp_path / "p.pt"
    save_checkpoint(ckpt, _always_naming(SubTask.CONFRONTING))
    threads = torch.get_num_threads()
    try:  # the command in this process, which it sets to --threads torch threads
        res = run_main(capsys, monkeypatch, "confusion", str(ckpt), str(store.root), "--threads", "1")
        assert res.returncode == 0, res.stderr
        assert torch.get_num_threads() == 1
        learner = next(line for line in res.stdout.splitlines() if "learner" in line)
        assert "7/7 (7)" in learner  # confronting named on all 7 of the learner's confronting frames
        bad = run_main(capsys, monkeypatch, "confusion", str(ckpt), str(tmp_path / "nowhere"))
        assert bad.returncode == 2 and bad.stderr.startswith("error: ") and len(bad.stderr.strip().splitlines()) == 1
    finally:
        torch.set_num_threads(threads)
