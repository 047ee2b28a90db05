"""Fuzzing the store's readers (issue 28): random byte flips, truncations and deletions over the files of
a small store, and no reader may return data that differs from what was written without saying so.

Each trial copies a pristine store (two episodes with frames, privileged rows and three videos), warms
its hash cache in half the trials (so a cached hash is there to be trusted wrongly), damages one to
three of its files (``meta.json``, ``frames.parquet``, ``state.parquet``, the MP4s, ``store.json``,
the hash cache) and runs every reader: ``data info`` with and without ``--skip-corrupt``, ``verify``,
``meta``, ``frames``, ``images``, ``scene_targets``, training's loader (``cache_samples``) and the
LeRobot exporter. A reader either returns exactly what the pristine store returns, or raises a
StoreError naming a damaged episode (or ``store.json`` when that is what was damaged); an undamaged
episode is never named, and a file whose bytes changed never passes ``verify``. Seeded: the same
trials every run.
"""

import json
import os
import shutil
import time

import numpy as np
import pytest
import torch

from crowdpilot.data import store as store_mod
from crowdpilot.data.lerobot import export_lerobot
from crowdpilot.data.store import CAMERAS, HASH_CACHE, EpisodeStore, Frame, summarize
from crowdpilot.errors import StoreError
from crowdpilot.labels import SubTask
from crowdpilot.learning.augment import AugmentConfig
from crowdpilot.learning.dataset import cache_samples
from crowdpilot.policy.model import HierarchicalPolicy, PolicyConfig
from crowdpilot.sim.privileged import SceneTargets

# module-scoped fixtures: this module's tests share one worker (pyproject: --dist loadgroup)
pytestmark = pytest.mark.xdist_group("data.test_store_fuzz")

SEED = 2028
TRIALS = 160
W, H, N = 32, 24, 5
EPISODE_FILES = ("meta.json", "frames.parquet", "state.parquet", "left.mp4", "center.mp4", "right.mp4")


def _write(root):
    store = EpisodeStore.create(root, W, H)
    v, u = np.mgrid[0:H, 0:W]
    for ep in range(2):
        with store.writer(source="expert", scenario="crossing", seed=ep, iteration=0) as w:
            for k in range(N):
                images = {c: np.stack([(u * 5 + k + 40 * i) % 256, (v * 7 + ep) % 256, np.full_like(u, 60 * i)],
                                      -1).astype(np.uint8) for i, c in enumerate(CAMERAS)}
                frame = Frame(timestamp_s=0.1 * k, speed_mps=1.0, expert_steer_deg=float(k - 2), expert_speed_mps=1.0,
                              subtask_expert=int(SubTask.CROSSING if k % 2 else SubTask.PATH_FOLLOWING))
                ahead = k % 2 == 0  # someone ahead on every other frame, NaN on the rest
                w.add(frame, images, SceneTargets(0.1 * k, float(k), *((2.0, 0.5, -0.3, 0.1) if ahead else ())))
            w.commit(outcome="success", metrics={"min_surface_distance_m": float("inf"), "time_s": 0.5})
    return store


def _model():
    torch.manual_seed(0)
    return HierarchicalPolicy(PolicyConfig(image_height=H, image_width=W, crop_top=4, hidden=16, weights=None))


def _train_read(store, model):
    """What training's loader reads: the samples' uint8 inputs (the stem runs on them later) and labels."""
    s = cache_samples(store, store.episode_ids(), model, AugmentConfig(), seed=0, lazy=True, bf16=False)
    return [t.numpy() for t in (s.features.inputs, s.subtask, s.steer_deg, s.speed_mps, s.weight, s.meta_weight,
                                s.targets)]


def _export_read(store, out):
    export_lerobot(store, out)
    return {str(p.relative_to(out)): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}


def _same(a, b) -> bool:
    """Equal values, NaN equal to NaN (tables, arrays, lists of arrays, dicts of bytes)."""
    if isinstance(a, list) and a and isinstance(a[0], np.ndarray):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.shape == b.shape and a.dtype == b.dtype and np.array_equal(
            a, b, equal_nan=a.dtype.kind == "f")
    if hasattr(a, "to_pydict"):  # a pyarrow table
        return a.schema.equals(b.schema) and json.dumps(a.to_pydict()) == json.dumps(b.to_pydict())
    return a == b


def _readers(root, model, out):
    """Every reader of the store, by name: a function of nothing that opens the store afresh and reads."""
    opened = lambda: EpisodeStore.open(root)  # noqa: E731 - each reader starts from the files, not a warm object
    readers = {"open": lambda: opened().info,
               "data info": lambda: summarize(opened()),
               "export": lambda: _export_read(opened(), out),
               "training": lambda: _train_read(opened(), model)}
    for ep in ("ep-000000", "ep-000001"):
        readers |= {f"verify {ep}": lambda ep=ep: opened().verify(ep),
                    f"meta {ep}": lambda ep=ep: opened().meta(ep),
                    f"frames {ep}": lambda ep=ep: opened().frames(ep),
                    f"scene_targets {ep}": lambda ep=ep: opened().scene_targets(ep)}
        readers |= {f"images {ep} {c}": lambda ep=ep, c=c: opened().images(ep, c) for c in CAMERAS}
    return readers


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    base = tmp_path_factory.mktemp("fuzz")
    store = _write(base / "store")
    model = _model()
    truth = {name: read() for name, read in _readers(store.root, model, base / "export").items()}
    assert _same(_export_read(EpisodeStore.open(store.root), base / "again"), truth["export"])  # deterministic
    assert _same(_train_read(EpisodeStore.open(store.root), model), truth["training"])
    files = {str(p.relative_to(store.root)): p.read_bytes() for p in store.root.rglob("*") if p.is_file()}
    return store.root, model, truth, files


def _damage(root, rng) -> list[str]:
    """Flip, truncate or delete one to three files; returns the damaged files (paths in the store)."""
    targets = ["store.json", *(f"episodes/ep-00000{e}/{f}" for e in (0, 1) for f in EPISODE_FILES)]
    if (root / HASH_CACHE).exists():
        targets.append(HASH_CACHE)
    damaged = []
    for name in rng.choice(targets, size=int(rng.integers(1, 4)), replace=False):
        path = root / name
        data = bytearray(path.read_bytes())
        how = rng.choice(["flip", "flip", "flip keeping mtime", "truncate", "delete"])
        stat = path.stat()
        if how == "delete":
            path.unlink()
        elif how == "truncate":
            path.write_bytes(bytes(data[:int(rng.integers(0, len(data)))]))
        else:
            for at in rng.integers(0, len(data), size=int(rng.integers(1, 4))):
                data[at] ^= int(rng.integers(1, 256))
            path.write_bytes(bytes(data))
            if how == "flip keeping mtime":  # only the ctime tells the hash cache it changed
                os.utime(path, ns=(stat.st_atime_ns, stat.st_mtime_ns))
        damaged.append(str(name))
    return damaged


def _named(message: str, damaged: list[str], reader: str = "") -> bool:
    """Whether a StoreError's message names something that was damaged: an episode (the reader's own,
    for a reader of one episode) or store.json."""
    said = [d.split("/")[1] for d in damaged if d.startswith("episodes/")]
    own = [w for w in reader.split() if w.startswith("ep-")]
    said = [ep for ep in said if not own or ep in own] + ["store.json"] * ("store.json" in damaged)
    return any(s in message for s in said)


def _changed_listed(changed: set[str], ep: str) -> bool:
    """Whether a file of ``ep`` that its meta.json lists (every one but meta.json) lost bytes or changed."""
    return any(d.startswith(f"episodes/{ep}/") and not d.endswith("meta.json") for d in changed)


def test_no_reader_returns_damaged_data_without_saying_so(pristine, tmp_path, monkeypatch):
    root0, model, truth, files = pristine
    rng = np.random.default_rng(SEED)
    refused = passed = 0
    for trial in range(TRIALS):
        root = tmp_path / f"t{trial}" / "store"
        shutil.copytree(root0, root)
        if trial % 2:  # a warm cache of good hashes, trusted while size, mtime and ctime hold
            monkeypatch.setattr(store_mod, "RACY_NS", 0)
            EpisodeStore.open(root).verify_episodes(["ep-000000", "ep-000001"])
            monkeypatch.setattr(store_mod, "RACY_NS", 2_000_000_000)
            assert (root / HASH_CACHE).exists()
            time.sleep(0.02)  # past the file system's timestamp tick, so a change shows in mtime or ctime
        damaged = _damage(root, rng)
        changed = {d for d in damaged if not (root / d).exists() or (root / d).read_bytes() != files.get(d)}
        where = f"trial {trial}: damaged {damaged}"
        out = tmp_path / f"t{trial}" / "export"
        for name, read in _readers(root, model, out).items():
            try:
                got = read()
            except StoreError as exc:
                assert _named(str(exc), damaged, name), f"{where}: {name} named none of them: {exc}"
                assert not out.exists(), f"{where}: {name} left a half export"
                refused += 1
                continue
            assert _same(got, truth[name]), f"{where}: {name} returned changed data without a word"
            passed += 1
            if name.startswith("verify "):  # verify passes only where no file the table lists changed
                assert not _changed_listed(changed, name.split()[1]), f"{where}: {name} passed a changed file"
            shutil.rmtree(out, ignore_errors=True)
        # --skip-corrupt names only damaged episodes, and counts the others whole
        try:
            info = summarize(EpisodeStore.open(root), skip_corrupt=True)
        except StoreError as exc:
            assert _named(str(exc), damaged), f"{where}: data info --skip-corrupt: {exc}"
            continue
        assert all(_named(line, damaged) for line in info["corrupt"]), f"{where}: {info['corrupt']}"
        for ep in ("ep-000000", "ep-000001"):
            if _changed_listed(changed, ep):
                assert any(ep in line for line in info["corrupt"]), f"{where}: {ep} counted whole"
        assert info["episodes"] == 2 - len(info["corrupt"]) and info["frames"] == N * info["episodes"], where
    assert refused > TRIALS and passed > TRIALS  # both outcomes were exercised, many times
