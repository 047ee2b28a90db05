"""collect -> train -> eval -> export from the command line, at a tiny size."""

import os
import subprocess
import sys

import numpy as np
from helpers import run_main

from crowdpilot import seeds
from crowdpilot.data.store import EpisodeStore
from crowdpilot.evaluation.closed_loop import evaluate
from crowdpilot.policy.checkpoint import load_checkpoint
from crowdpilot.policy.export import onnx_session
from crowdpilot.sim.env import resolve_regions
from crowdpilot.sim.scenarios import Scenario, ScenarioConfig
from crowdpilot.sim.world import WorldConfig


def _table_rows(stdout: str) -> list[tuple[str, ...]]:
    """The body rows of the table a command printed, cell by cell."""
    return [tuple(cell.strip() for cell in line.strip().strip("│").split("│"))
            for line in stdout.splitlines() if line.lstrip().startswith("│")]


def test_behaviour_cloning_pipeline(tmp_path, capsys, monkeypatch):
    # the commands run in this process, one collection worker (the pools: tests/data/test_collect.py and
    # tests/drive/test_parallel.py; the entry point as a process: tests/test_cli.py); torchrun below starts
    # real processes
    def cli(*args):
        return run_main(capsys, monkeypatch, *args)

    store, ckpt, onnx = tmp_path / "demos", tmp_path / "bc.pt", tmp_path / "bc.onnx"
    res = cli("collect", "--out", str(store), "--episodes", "2", "--scenarios", "path_following,crossing",
              "--width", "64", "--height", "48", "--pedestrians", "0", "--workers", "1")
    assert res.returncode == 0, res.stderr
    # an epoch of 256 samples (two batches) of the thousands cached: the command's whole path (verify,
    # cache, train, write) at a fraction of the cost; nothing below depends on how well it drives
    res = cli("train", str(store), "--out", str(ckpt), "--epochs", "1", "--samples-per-epoch", "256", "--weights",
              "none", "--freeze-until", "layer3")
    assert res.returncode == 0, res.stderr
    assert "checkpoint written to" in res.stdout and "trains from scratch" in res.stderr
    model, payload = load_checkpoint(ckpt)
    assert (model.cfg.image_width, model.cfg.image_height, model.cfg.crop_top) == (64, 48, 8)  # a sixth cropped
    assert payload["training"]["complete"] and payload["dataset_fingerprint"]
    # every frame's three cameras, each mirrored too, cached; an epoch drew 256 of them
    demos = EpisodeStore.open(store)
    frames = sum(demos.meta(e)["n_frames"] for e in demos.episode_ids())
    assert payload["training"]["samples"] == 6 * frames and payload["training"]["config"]["samples_per_epoch"] == 256
    assert f"{6 * frames} samples from 2 episodes" in res.stdout
    # (in this process, so with as many torch threads as evaluate() below: a 1-epoch policy's path depends on them)
    res = cli("rollout", str(ckpt), "--episodes", "1", "--scenarios", "crossing", "--splits", "test-1")
    assert res.returncode == 0, res.stderr
    # one row, for the one crossing episode in test-1, and it is what evaluate() gives for that episode
    [(split, scenario, success, outcomes, agreement)] = _table_rows(res.stdout)
    assert (split, scenario) == ("test-1", "crossing")
    outcome, count = outcomes.split()
    assert count == "1" and success == f"{int(outcome == 'success')}/1" and 0.0 <= float(agreement) <= 1.0
    [expected] = evaluate(model, [Scenario.CROSSING], resolve_regions("test-1"), 1,
                          world=WorldConfig(scenario=ScenarioConfig(n_background=12))).values()
    assert expected["outcomes"] == {outcome: 1} and agreement == f"{expected['meta_agreement']:.2f}"
    res = cli("export", str(ckpt), "--out", str(onnx))
    assert res.returncode == 0, res.stderr
    diff = float(res.stdout.split("largest difference from PyTorch")[1].split()[0])
    assert diff < 1e-4
    meta, steer, speed = onnx_session(onnx).run(None, {"frames": np.zeros((1, 48, 64, 3), np.uint8)})
    assert meta.shape == (1, 4) and steer.shape[:2] == (1, 4)
    # a policy that also sees the image 0.2 s earlier, trained by two processes under torchrun (each
    # taking half of every batch)
    motion = tmp_path / "motion.pt"
    torchrun = os.path.join(os.path.dirname(sys.executable), "torchrun")
    res = subprocess.run([torchrun, "--nproc-per-node", "2", "--master-port", "29518", "-m", "crowdpilot.cli",
                          "train", str(store), "--out", str(motion), "--epochs", "1", "--weights", "none",
                          "--samples-per-epoch", "128", "--freeze-until", "layer3", "--motion-gap", "2",
                          "--no-side-cameras", "--no-flip"],
                         capture_output=True, text=True,
                         timeout=900, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert res.returncode == 0, res.stderr[-3000:]
    assert res.stdout.count("checkpoint written to") == 1 and "2 processes" in res.stdout  # the first process only
    model, payload = load_checkpoint(motion)
    assert model.cfg.motion_gap == 2 and payload["training"]["processes"] == 2
    # (a motion policy driven and exported: tests/policy/test_motion.py, without the CLI's start-ups)


def test_training_refuses_an_empty_store_and_a_foreign_checkpoint(tmp_path, capsys, monkeypatch):
    EpisodeStore.create(tmp_path / "empty", 64, 48)
    res = run_main(capsys, monkeypatch, "train", str(tmp_path / "empty"), "--out", str(tmp_path / "x.pt"))
    assert res.returncode == 2 and "holds no episodes" in res.stderr
    (tmp_path / "junk.pt").write_bytes(b"junk")
    res = run_main(capsys, monkeypatch, "rollout", str(tmp_path / "junk.pt"))
    assert res.returncode == 2 and res.stderr.startswith("error: ") and "not a crowdpilot checkpoint" in res.stderr


def test_pretrain_writes_a_stem_that_train_loads(tmp_path, capsys, monkeypatch):
    import json

    def cli(*args):
        return run_main(capsys, monkeypatch, *args)

    out = tmp_path / "stem.pth"
    res = cli("pretrain", str(out), "--episodes", "2", "--every", "40", "--steps", "3", "--width", "32",
              "--height", "24", "--crop-top", "4", "--freeze-until", "layer1", "--pedestrians", "2", "--workers", "1")
    assert res.returncode == 0, res.stderr
    assert f"weights written to {out}" in res.stdout and "none held out" in res.stdout
    record = json.loads((tmp_path / "stem.pth.json").read_text())
    assert record["stages"] == "layer1" and record["image"] == [24, 32] and record["config"]["steps"] == 3
    # the trunk above that stem, on the episodes' privileged targets: what a policy frozen to layer4 loads
    trunk = tmp_path / "trunk.pth"
    res = cli("pretrain", str(trunk), "--trunk", "--stem", str(out), "--episodes", "2", "--every", "40", "--steps",
              "2", "--width", "32", "--height", "24", "--crop-top", "4", "--freeze-until", "layer1", "--pedestrians",
              "2", "--workers", "1")
    assert res.returncode == 0, res.stderr
    assert 'freeze_until = "layer4"' in res.stdout and "none held out" in res.stdout
    record = json.loads((tmp_path / "trunk.pth.json").read_text())
    assert record["trunk"] == ["layer2", "layer3", "layer4"] and record["stem_weights"] == str(out)
    assert record["config"]["seed"] == seeds.PERCEPTION and record["image"] == [24, 32]
    (tmp_path / "junk.pth").write_bytes(b"junk")
    for args, culprit in (((("--trunk", "--freeze-until", "layer4")), "--trunk needs stages above the stem"),
                          (("--stem", str(out)), f"--stem {out}: only with --trunk"),
                          (("--trunk", "--stem", str(tmp_path / "none.pth")), "no such file"),
                          (("--trunk", "--stem", str(tmp_path / "junk.pth")), "not a state dict torch can load"),
                          (("--trunk", "--stem", str(out)), "lacks 30 of the stem's tensors up to layer2"),
                          (("--trunk", "--backbone", "resnet34"),
                           "--stem campus: policy.weights='campus': none shipped")):
        res = cli("pretrain", str(tmp_path / "bad.pth"), *args)  # a layer1 stem below layer2: the culprit named
        assert res.returncode == 2 and culprit in res.stderr and "Traceback" not in res.stderr, (args, res.stderr)
        assert len(res.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "bad.pth").exists()
    res = cli("pretrain", str(out), "--episodes", "0")
    assert res.returncode != 0 and "pretrain.episodes" in res.stderr and "Traceback" not in res.stderr
    for flag, value, culprit in (("--freeze-until", "none", "policy.freeze_until"),
                                 ("--freeze-until", "layer9", "policy.freeze_until='layer9'"),
                                 ("--backbone", "resnet9000", "policy.backbone='resnet9000'")):
        res = cli("pretrain", str(tmp_path / "bad.pth"), flag, value)
        assert res.returncode == 2 and culprit in res.stderr and "Traceback" not in res.stderr, res.stderr
        assert len(res.stderr.strip().splitlines()) == 1


def test_training_verifies_the_store_and_refuses_a_corrupt_episode(tmp_path, capsys, monkeypatch):
    from helpers import flip_byte, small_store

    def cli(*args):
        return run_main(capsys, monkeypatch, *args)

    store = small_store(tmp_path / "s")
    ckpt = tmp_path / "p.pt"
    res = cli("train", str(store.root), "--out", str(ckpt), "--epochs", "1", "--samples-per-epoch", "0")
    assert res.returncode == 0, res.stderr
    # the checkpoint names the data it was trained on, which was verified
    assert load_checkpoint(ckpt)[1]["dataset_fingerprint"] == EpisodeStore.open(store.root).fingerprint()
    for name in ("frames.parquet", "left.mp4"):  # a flipped byte in a table, then in a video
        damaged = small_store(tmp_path / name)
        flip_byte(damaged.episodes_dir / "ep-000001" / name)
        res = cli("train", str(damaged.root), "--out", str(tmp_path / f"{name}.pt"), "--epochs", "1")
        assert res.returncode == 2 and "Traceback" not in res.stderr, res.stderr
        line = res.stderr.strip().splitlines()[-1]
        assert line.startswith("error: ") and f"ep-000001/{name}: contents changed" in line
        assert "episode ep-000001 is corrupt" in line
        assert not (tmp_path / f"{name}.pt").exists()
