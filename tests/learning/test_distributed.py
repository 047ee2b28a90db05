"""Training over several processes (DistributedDataParallel, gloo on these CPUs): two processes sharing
every batch train what one process trains on the whole batch (`crowdpilot train` under torchrun is
in tests/test_cli_learning.py)."""

from __future__ import annotations

import dataclasses
import os
import sys

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp

from crowdpilot.data.store import EpisodeStore
from crowdpilot.learning.augment import AugmentConfig
from crowdpilot.learning.bc import TrainConfig, new_policy, train_bc
from crowdpilot.learning.dataset import cache_samples
from crowdpilot.policy.checkpoint import load_checkpoint

sys.path.insert(0, os.path.dirname(__file__))
from test_bc import CFG, H, W, _toy_episodes  # noqa: E402

# module-scoped fixtures: this module's tests share one worker (pyproject: --dist loadgroup)
pytestmark = pytest.mark.xdist_group("learning.test_distributed")

# batch-norm statistics are per process on CPUs (PyTorch's SyncBatchNorm runs on GPUs only), so the
# exact comparison trains a policy whose trainable part has none: the heads on the pooled stem (the toy's
# policy has no dropout, whose masks are drawn per process, and trains in float32)
NO_BN = dataclasses.replace(CFG, freeze_until="layer4")
TRAIN = TrainConfig(epochs=2, lr=3e-3, bf16=False, batch_size=64, seed=3)


def _train(rank: int, size: int, store_root: str, out: str, init: str) -> None:
    torch.set_num_threads(1)
    if size > 1:
        torch.distributed.init_process_group("gloo", init_method=init, rank=rank, world_size=size)
    store = EpisodeStore.open(store_root)
    model = new_policy(NO_BN, seed=3)
    samples = cache_samples(store, store.episode_ids(), model, AugmentConfig(side_cameras=False, flip=True), seed=0)
    train_bc(model, samples, out, TRAIN, "toy")
    torch.save(model.state_dict(), f"{out}.rank{rank}")
    if size > 1:
        torch.distributed.destroy_process_group()


def _two(tmp_path, store_root) -> str:
    out = str(tmp_path / "two.pt")
    mp.spawn(_train, args=(2, store_root, out, f"file://{tmp_path / 'rendezvous'}"), nprocs=2)
    return out


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    root = tmp_path_factory.mktemp("toy")
    _toy_episodes(EpisodeStore.create(root / "store", W, H), np.random.default_rng(0), 2)
    return root


def test_two_processes_train_what_one_trains_on_the_whole_batch(toy, tmp_path):
    one = str(tmp_path / "one.pt")
    _train(0, 1, str(toy / "store"), one, "")
    two = _two(tmp_path, str(toy / "store"))
    a, b = torch.load(f"{one}.rank0"), torch.load(f"{two}.rank0")
    for k in a:  # the same weights, but for the order in which the processes' gradients were summed
        torch.testing.assert_close(b[k], a[k], rtol=1e-4, atol=1e-5, msg=k)
    log_one = load_checkpoint(one)[1]["training"]["log"]
    log_two = load_checkpoint(two)[1]["training"]["log"]
    for r1, r2 in zip(log_one, log_two, strict=True):  # the log counts every sample of both processes
        assert r2["meta_ce"] == pytest.approx(r1["meta_ce"], rel=1e-4)
        assert r2["steer_acc"] == pytest.approx(r1["steer_acc"], abs=1 / 160)
    assert load_checkpoint(two)[1]["training"]["processes"] == 2
    assert "processes" not in load_checkpoint(one)[1]["training"]
