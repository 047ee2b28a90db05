import json
import os
import re
import signal
import subprocess
import sys
import textwrap
import time
from dataclasses import asdict

import av
import numpy as np
import pytest

from crowdpilot.data.store import FORMAT_VERSION, FRAME_FIELDS, EpisodeStore, Frame, _sealed, summarize
from crowdpilot.errors import StoreError
from crowdpilot.labels import Driver, SubTask

W, H = 64, 48


def synthetic_images(k: int) -> dict[str, np.ndarray]:
    """Smooth pictures (gradients and a moving block) like rendered frames, different per camera."""
    v, u = np.mgrid[0:H, 0:W]
    out = {}
    for c, name in enumerate(("left", "center", "right")):
        img = np.stack([(u * 3 + 40 * c) % 256, (v * 4 + k) % 256, np.full_like(u, 90 + 50 * c)], -1).astype(np.uint8)
        img[10:20, (k * 2) % (W - 8):(k * 2) % (W - 8) + 8] = (250, 30, 30)
        out[name] = img
    return out


def episode_frames(n: int, driver=Driver.EXPERT) -> list[Frame]:
    return [Frame(timestamp_s=0.1 * k, speed_mps=0.01 * k, expert_steer_deg=float(k), expert_speed_mps=1.0,
                  driver=int(driver), subtask_expert=int(SubTask.CROSSING if k % 2 else SubTask.PATH_FOLLOWING),
                  intervention=(k == n - 1)) for k in range(n)]


def write_episode(store: EpisodeStore, n: int, seed: int, driver=Driver.EXPERT) -> str:
    with store.writer(source="expert", scenario="crossing", seed=seed, iteration=0) as w:
        for k, frame in enumerate(episode_frames(n, driver)):
            w.add(frame, synthetic_images(k))
        return w.commit(outcome="success")


def _rgb_to_yuv444(img: np.ndarray) -> np.ndarray:
    """The conversion the encoder applies to an RGB frame (libswscale's, as PyAV calls it)."""
    return av.VideoFrame.from_ndarray(img, format="rgb24").reformat(format="yuv444p").to_ndarray()


def _yuv444_to_rgb(yuv: np.ndarray) -> np.ndarray:
    return av.VideoFrame.from_ndarray(yuv, format="yuv444p").reformat(format="rgb24").to_ndarray()


def test_round_trip_of_frames_images_and_meta(tmp_path):
    """What reads back exactly: the frame table (at the schema's precision), the YUV 4:4:4 frames
    the encoder was given (x264 at crf 0 is lossless), and so the RGB images up to the RGB to YUV
    rounding alone, the same on every decode. What does not: the RGB images, by that rounding."""
    store = EpisodeStore.create(tmp_path / "s", W, H)
    ep = write_episode(store, 12, seed=4)
    assert ep == "ep-000000" and store.episode_ids() == [ep]
    meta = store.verify(ep)
    assert meta["n_frames"] == 12 and meta["seed"] == 4 and meta["format_version"] == FORMAT_VERSION
    table = store.frames(ep)
    assert table.column_names == list(FRAME_FIELDS)
    rows = [{"frame_index": k, **asdict(f)} for k, f in enumerate(episode_frames(12))]
    for name, dtype in FRAME_FIELDS.items():
        written = np.array([r[name] for r in rows], dtype=dtype.to_pandas_dtype())
        np.testing.assert_array_equal(table.column(name).to_numpy(zero_copy_only=False), written, err_msg=name)
    assert np.isnan(table.column("learner_steer_deg").to_numpy()).all()
    for cam in ("left", "center", "right"):
        imgs = store.images(ep, cam)
        assert imgs.shape == (12, H, W, 3) and imgs.dtype == np.uint8
        want = np.stack([synthetic_images(k)[cam] for k in range(12)])
        with av.open(str(store.episodes_dir / ep / f"{cam}.mp4")) as video:
            decoded_yuv = np.stack([f.to_ndarray(format="yuv444p") for f in video.decode(video=0)])
        assert np.array_equal(decoded_yuv, np.stack([_rgb_to_yuv444(img) for img in want]))
        assert np.array_equal(imgs, np.stack([_yuv444_to_rgb(_rgb_to_yuv444(img)) for img in want]))
        error = np.abs(imgs.astype(np.int16) - want).reshape(-1, 3).max(0)
        assert (error <= (1, 1, 2)).all() and error.any(), error  # not exact, by at most 1, 1 and 2 levels
        assert np.array_equal(store.images(ep, cam), imgs)  # a second decode gives the same bytes
    info = summarize(store)
    assert info["frames"] == 12 and info["per_subtask"]["crossing"]["frames"] == 6
    assert info["per_source"] == {"expert": 12, "learner": 0, "intervention": 1}
    assert info["per_source_iteration"] == [{"source": "expert", "iteration": 0, "episodes": 1, "frames": 12}]


def test_rgb_to_yuv444_and_back_moves_any_colour_by_at_most_1_1_and_2_levels():
    """The store's only loss, over all 2**24 colours: red and green within 1 grey level, blue within 2."""
    c = np.arange(1 << 24, dtype=np.uint32)
    every = np.stack([c >> 16, (c >> 8) & 255, c & 255], -1).astype(np.uint8).reshape(4096, 4096, 3)
    back = _yuv444_to_rgb(_rgb_to_yuv444(every))
    error = np.abs(back.astype(np.int16) - every).reshape(-1, 3).max(0)
    assert error.tolist() == [1, 1, 2]


def test_the_same_images_read_back_the_same_however_many_episodes_came_before(tmp_path):
    # x264 at a lossy crf gave different pixels for the same input depending on the process's history;
    # the store's default, crf 0 (lossless on the YUV frames), must not
    store = EpisodeStore.create(tmp_path / "s", W, H)
    ids = [write_episode(store, 20, seed=k) for k in range(5)]
    first = store.images(ids[0], "center")
    for ep in ids[1:]:
        assert np.array_equal(store.images(ep, "center"), first)


def test_episode_indices_follow_and_fingerprint_changes(tmp_path):
    store = EpisodeStore.create(tmp_path / "s", W, H)
    write_episode(store, 3, 0)
    f1 = store.fingerprint()
    write_episode(store, 3, 1, Driver.LEARNER)
    assert store.episode_ids() == ["ep-000000", "ep-000001"]
    assert store.fingerprint() != f1
    assert summarize(store)["per_source"]["learner"] == 3


def test_failed_episode_leaves_nothing(tmp_path):
    store = EpisodeStore.create(tmp_path / "s", W, H)
    with pytest.raises(RuntimeError), store.writer(source="expert") as w:
        w.add(Frame(timestamp_s=0.0, speed_mps=0.0), synthetic_images(0))
        raise RuntimeError("simulated failure")
    assert store.episode_ids() == [] and store.unfinished() == []


def test_wrong_image_size_is_refused(tmp_path):
    store = EpisodeStore.create(tmp_path / "s", W, H)
    with store.writer() as w, pytest.raises(StoreError, match=r"camera 'left' image \(10, 10, 3\)"):
        w.add(Frame(0.0, 0.0), {"left": np.zeros((10, 10, 3), np.uint8), "center": None, "right": None})


def test_writer_killed_mid_episode_leaves_earlier_episodes_intact(tmp_path):
    root = tmp_path / "s"
    code = textwrap.dedent(f"""
        import sys, time
        sys.path.insert(0, {os.path.dirname(__file__)!r})
        from test_store import EpisodeStore, Frame, synthetic_images, write_episode
        store = EpisodeStore.create({str(root)!r}, {W}, {H})
        write_episode(store, 8, 0)
        write_episode(store, 9, 1)
        w = store.writer(source="expert", seed=2)
        for k in range(10**6):
            w.add(Frame(0.1 * k, 0.0), synthetic_images(k))
            if k == 20:
                print("mid-episode", flush=True)
        """)
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "mid-episode"
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == -signal.SIGKILL
    store = EpisodeStore.open(root)
    assert store.episode_ids() == ["ep-000000", "ep-000001"]
    assert len(store.unfinished()) == 1
    for ep, n in (("ep-000000", 8), ("ep-000001", 9)):
        store.verify(ep)
        assert store.frames(ep).num_rows == n
        assert store.images(ep, "center").shape == (n, H, W, 3)
    assert summarize(store)["unfinished"]
    # the next writer carries on after the dead one
    assert write_episode(store, 2, 3) == "ep-000002"
    assert store.remove_unfinished() == 1 and store.unfinished() == []


def test_clean_leaves_a_live_writers_folder_and_removes_a_dead_ones(tmp_path):
    store = EpisodeStore.create(tmp_path / "s", W, H)
    writer = store.writer(source="expert", seed=0)
    writer.add(Frame(0.0, 0.0), synthetic_images(0))
    cleaner = EpisodeStore.open(tmp_path / "s")  # another open, as `crowdpilot data clean` makes
    assert cleaner.remove_unfinished() == 0 and cleaner.unfinished() == []
    assert writer.tmp.is_dir()
    writer.add(Frame(0.1, 0.0), synthetic_images(1))
    assert writer.commit() == "ep-000000"
    store.verify("ep-000000")
    assert sorted(os.listdir(store.episodes_dir / "ep-000000")) == [
        "center.mp4", "frames.parquet", "left.mp4", "meta.json", "right.mp4"]  # no lock file committed
    dead = store.writer(source="expert", seed=1)
    dead.add(Frame(0.0, 0.0), synthetic_images(0))
    dead._unlock()  # closes its lock file, as the kernel does when the writer's process dies
    assert cleaner.unfinished() == [dead.tmp]
    assert cleaner.remove_unfinished() == 1 and not dead.tmp.exists()
    assert store.episode_ids() == ["ep-000000"]


def test_corrupt_files_are_named_and_skipped_only_on_request(tmp_path):
    store = EpisodeStore.create(tmp_path / "s", W, H)
    good = write_episode(store, 4, 0)
    bad = write_episode(store, 4, 1)
    video = store.episodes_dir / bad / "center.mp4"
    data = bytearray(video.read_bytes())
    data[len(data) // 2] ^= 0xFF
    video.write_bytes(bytes(data))
    with pytest.raises(StoreError, match=f"{bad}/center.mp4: contents changed.*{bad} is corrupt"):
        summarize(store)
    info = summarize(store, skip_corrupt=True)
    assert info["episodes"] == 1 and len(info["corrupt"]) == 1 and bad in info["corrupt"][0]
    (store.episodes_dir / good / "frames.parquet").unlink()
    with pytest.raises(StoreError, match=f"{good}/frames.parquet: missing"):
        store.verify(good)


def test_store_of_another_format_version_or_size_is_refused(tmp_path):
    root = tmp_path / "s"
    EpisodeStore.create(root, W, H)
    with pytest.raises(StoreError, match="holds 64x48 images at 10 Hz, not 128x96"):
        EpisodeStore.create(root, 128, 96)
    info = json.loads((root / "store.json").read_text())
    info["format_version"] = 99
    (root / "store.json").write_text(json.dumps(info))
    with pytest.raises(StoreError, match="store.json: format_version=99, this crowdpilot reads 1"):
        EpisodeStore.open(root)
    with pytest.raises(StoreError, match="not an episode store"):
        EpisodeStore.open(tmp_path / "elsewhere")


def test_privileged_rows_are_kept_beside_the_frames_and_hashed(tmp_path):
    from crowdpilot.sim.privileged import SceneTargets

    store = EpisodeStore.create(tmp_path / "s", W, H)
    rows = [SceneTargets(0.01 * k, -2.0 * k) if k % 2 else SceneTargets(0.0, 1.0, 5.0 - k, 0.3, -1.1, 0.05)
            for k in range(5)]
    with store.writer(source="expert", scenario="confronting", seed=1, iteration=0) as w:
        for k, row in enumerate(rows):
            w.add(Frame(timestamp_s=0.1 * k, speed_mps=1.0), synthetic_images(k), row)
        ep = w.commit()
    assert "state.parquet" in store.verify(ep)["files"]
    got = store.scene_targets(ep)
    want = np.array([[getattr(r, f) for f in ("path_d_m", "path_heading_deg", "ped_x_m", "ped_y_m", "ped_vx_mps",
                                               "ped_vy_mps")] for r in rows], dtype=np.float32)
    assert got.shape == (5, 6) and np.array_equal(got, want, equal_nan=True)
    assert store.scene_targets(write_episode(store, 3, seed=2)) is None  # an episode without any
    (store.episodes_dir / ep / "state.parquet").write_bytes(b"garbage")
    with pytest.raises(StoreError, match="state.parquet: 7 bytes"):
        store.verify(ep)


def test_an_episode_gives_privileged_rows_for_every_frame_or_for_none(tmp_path):
    from crowdpilot.sim.privileged import SceneTargets

    store = EpisodeStore.create(tmp_path / "s", W, H)
    with pytest.raises(StoreError, match="frame 1 lacks a state row"), store.writer(source="expert") as w:
        w.add(Frame(timestamp_s=0.0, speed_mps=1.0), synthetic_images(0), SceneTargets(0.0, 0.0))
        w.add(Frame(timestamp_s=0.1, speed_mps=1.0), synthetic_images(1))
    with pytest.raises(StoreError, match="frame 1 has a state row"), store.writer(source="expert") as w:
        w.add(Frame(timestamp_s=0.0, speed_mps=1.0), synthetic_images(0))
        w.add(Frame(timestamp_s=0.1, speed_mps=1.0), synthetic_images(1), SceneTargets(0.0, 0.0))
    assert store.episode_ids() == [] and store.unfinished() == []  # nothing half-written is left


@pytest.mark.parametrize("name", ["frames.parquet", "center.mp4"])
def test_every_read_is_verified_and_names_the_episode_and_file(tmp_path, name):
    from helpers import flip_byte

    store = EpisodeStore.create(tmp_path / "s", W, H)
    good, bad = write_episode(store, 4, 0), write_episode(store, 4, 1)
    flip_byte(store.episodes_dir / bad / name)
    read = store.frames if name == "frames.parquet" else lambda ep: store.images(ep, "center")
    read(good)
    with pytest.raises(StoreError, match=f"{bad}/{name}: contents changed since written.*episode {bad} is corrupt"):
        read(bad)
    with pytest.raises(StoreError, match=f"{bad}/{name}"):
        store.verify_episodes([good, bad])
    with pytest.raises(StoreError, match=f"{bad}/{name}"):  # a dataset version names verified data only
        store.fingerprint()
    assert store.fingerprint([good])


@pytest.mark.parametrize(("edit", "words"), [
    (lambda m: [], "holds a list, not an object"),
    (lambda m: {}, "n_frames=None, not a count of frames"),
    (lambda m: {**m, "n_frames": "4"}, "n_frames='4', not a count of frames"),
    (lambda m: {k: v for k, v in m.items() if k != "files"}, "no files table"),
    (lambda m: {**m, "files": {}}, "no entry for frames.parquet in its files table"),
    (lambda m: {**m, "files": {k: v for k, v in m["files"].items() if k != "left.mp4"}},
     "no entry for left.mp4 in its files table"),
    (lambda m: {**m, "files": {**m["files"], "center.mp4": "abc"}},
     "files table entry 'center.mp4' is not its bytes and sha256"),
    (lambda m: {**m, "cameras": ["left", "right"]}, "cameras=['left', 'right'], not a list of distinct cameras"),
    (lambda m: {**m, "cameras": "center"}, "cameras='center', not a list of distinct cameras"),
    (lambda m: {**m, "cameras": ["center", "center"]}, "cameras=['center', 'center'], not a list of distinct"),
], ids=["list", "empty", "n_frames", "no-files", "empty-files", "a-camera-missing", "bad-entry", "no-centre",
        "cameras-not-a-list", "a-camera-twice"])
def test_a_malformed_meta_json_is_a_corrupt_episode_never_an_unchecked_one(tmp_path, edit, words):
    import json

    store = EpisodeStore.create(tmp_path / "s", W, H)
    good, bad = write_episode(store, 4, 0), write_episode(store, 4, 1)
    path = store.episodes_dir / bad / "meta.json"
    path.write_text(json.dumps(edit(json.loads(path.read_text()))))
    for read in (store.meta, store.verify, store.frames, lambda ep: store.images(ep, "left")):
        with pytest.raises(StoreError, match=f"{bad}/meta.json: {re.escape(words)}.*episode {bad} is corrupt"):
            read(bad)
    info = summarize(store, skip_corrupt=True)
    assert info["episodes"] == 1 and len(info["corrupt"]) == 1 and bad in info["corrupt"][0]
    assert store.verify(good)["n_frames"] == 4


def test_an_episode_of_the_centre_view_only_keeps_and_names_its_cameras(tmp_path):
    store = EpisodeStore.create(tmp_path / "s", W, H)
    three = write_episode(store, 3, 0)
    with store.writer(cameras=("center",), source="donkeycar") as w:
        for k, frame in enumerate(episode_frames(3)):
            w.add(frame, {"center": synthetic_images(k)["center"]})
        one = w.commit()
    assert store.cameras(three) == ("left", "center", "right") and store.cameras(one) == ("center",)
    meta = store.verify(one)
    assert meta["cameras"] == ["center"] and set(meta["files"]) == {"frames.parquet", "center.mp4"}
    np.testing.assert_array_equal(store.images(one, "center").shape, (3, H, W, 3))
    with pytest.raises(StoreError, match=f"episode {one}: no left camera \\(it holds center\\)"):
        store.images(one, "left")
    with pytest.raises(StoreError, match="distinct cameras among left, center, right, the centre always"):
        store.writer(cameras=("left", "right"))
    with store.writer(cameras=("center",)) as w, pytest.raises(StoreError, match="frame 0 has no 'center' image"):
        w.add(episode_frames(1)[0], {"left": synthetic_images(0)["left"]})
    # an episode written before meta.json listed cameras holds all three
    path = store.episodes_dir / three / "meta.json"
    path.write_text(json.dumps(_sealed({k: v for k, v in json.loads(path.read_text()).items() if k != "cameras"})))
    assert store.cameras(three) == ("left", "center", "right") and store.images(three, "left").shape[0] == 3


def test_finished_episodes_are_published_together_in_order_or_not_at_all(tmp_path):
    store = EpisodeStore.create(tmp_path / "s", W, H)
    writers = []
    for seed in range(3):
        w = store.writer(source="expert", seed=seed)
        for k, frame in enumerate(episode_frames(2)):
            w.add(frame, synthetic_images(k))
        w.finish()
        writers.append(w)
    assert store.episode_ids() == [] and len(list(store.episodes_dir.glob(".tmp-*"))) == 3
    assert store.publish(writers) == ["ep-000000", "ep-000001", "ep-000002"]
    assert [store.meta(ep)["seed"] for ep in store.episode_ids()] == [0, 1, 2]
    assert not list(store.episodes_dir.glob(".tmp-*"))
    w = store.writer(source="expert", seed=9)
    w.add(episode_frames(1)[0], synthetic_images(0))
    w.finish()
    w.abort()  # a finished episode that is never published leaves nothing
    assert len(store.episode_ids()) == 3 and not list(store.episodes_dir.glob(".tmp-*"))


def test_a_damaged_store_json_or_a_missing_episodes_folder_is_one_line(tmp_path):
    import json
    import shutil

    root = tmp_path / "s"
    EpisodeStore.create(root, W, H)
    info = json.loads((root / "store.json").read_text())
    for body, words in (([], "holds a list, not an object"), ({**info, "width": "64"}, "width='64', not a positive"),
                        ({**info, "fps": 0}, "fps=0, not a positive integer")):
        (root / "store.json").write_text(json.dumps(body))
        with pytest.raises(StoreError, match=re.escape(words)):
            EpisodeStore.open(root)
    (root / "store.json").write_text(json.dumps(info))
    shutil.rmtree(root / "episodes")
    with pytest.raises(StoreError, match="no episodes/ folder beside store.json; the store is damaged"):
        EpisodeStore.open(root)


def _count_hashes(monkeypatch) -> list:
    from crowdpilot.data import store as store_mod

    calls, real = [], store_mod._sha256
    monkeypatch.setattr(store_mod, "_sha256", lambda path: calls.append(path) or real(path))
    return calls


def test_hashes_are_cached_in_the_store_by_size_and_times(tmp_path, monkeypatch):
    from helpers import flip_byte

    from crowdpilot.data import store as store_mod

    monkeypatch.setattr(store_mod, "RACY_NS", 0)  # files written a moment ago count as settled
    store = EpisodeStore.create(tmp_path / "s", W, H)
    eps = [write_episode(store, 4, 0), write_episode(store, 4, 1)]
    n_files = sum(len(store.meta(ep)["files"]) for ep in eps)
    calls = _count_hashes(monkeypatch)
    store.verify_episodes(eps)
    assert len(calls) == n_files
    for ep in eps:  # the reads check the same files again, from the process's memory
        store.frames(ep), store.images(ep, "left"), store.scene_targets(ep), store.verify(ep)
    reopened = EpisodeStore.open(tmp_path / "s")  # another process: the cache file in the store root
    reopened.verify_episodes(eps)
    reopened.fingerprint(eps)
    assert len(calls) == n_files
    cache = json.loads((tmp_path / "s" / store_mod.HASH_CACHE).read_text())["files"]
    assert f"episodes/{eps[0]}/frames.parquet" in cache
    flip_byte(store.episodes_dir / eps[1] / "right.mp4")  # same size, new mtime: hashed again and refused
    with pytest.raises(StoreError, match=f"{eps[1]}/right.mp4: contents changed"):
        EpisodeStore.open(tmp_path / "s").verify_episodes(eps)
    assert len(calls) == n_files + 1


def test_a_damaged_cache_costs_a_hash_never_a_verdict(tmp_path, monkeypatch):
    from crowdpilot.data import store as store_mod

    monkeypatch.setattr(store_mod, "RACY_NS", 0)
    store = EpisodeStore.create(tmp_path / "s", W, H)
    ep = write_episode(store, 4, 0)
    store.verify(ep)
    path = tmp_path / "s" / store_mod.HASH_CACHE
    cache = json.loads(path.read_text())
    for entry in cache["files"].values():
        entry["sha256"] = "0" * 64  # wrong hashes under the right sizes and times: hashed again, still good
    path.write_text(json.dumps(cache))
    assert EpisodeStore.open(tmp_path / "s").verify(ep)["episode_id"] == ep
    path.write_text("{not json")
    calls = _count_hashes(monkeypatch)
    assert EpisodeStore.open(tmp_path / "s").verify(ep)["episode_id"] == ep
    assert len(calls) == len(store.meta(ep)["files"])


def test_a_file_changed_just_before_it_was_hashed_is_not_cached(tmp_path, monkeypatch):
    # a change within the timestamp granularity of the file system could keep size and times
    store = EpisodeStore.create(tmp_path / "s", W, H)
    ep = write_episode(store, 4, 0)
    calls = _count_hashes(monkeypatch)
    store.verify(ep)
    store.verify(ep)
    assert len(calls) == 2 * len(store.meta(ep)["files"])


def _strict_json(path):
    """Parse ``path`` as standard JSON: ``Infinity`` and ``NaN`` are refused, as strict readers do."""
    def refuse(token):
        raise ValueError(f"{path}: non-standard JSON {token}")

    return json.loads(path.read_text(), parse_constant=refuse)


def test_store_and_meta_json_are_standard_json_sealed_by_their_own_hash(tmp_path):
    store = EpisodeStore.create(tmp_path / "s", W, H)
    with store.writer(source="expert", seed=0) as w:
        w.add(episode_frames(1)[0], synthetic_images(0))
        ep = w.commit(outcome="success", metrics={"min_surface_distance_m": float("inf"), "jerk": float("nan"),
                                                  "time_s": 0.1})
    meta = _strict_json(store.episodes_dir / ep / "meta.json")
    assert meta["metrics"] == {"min_surface_distance_m": None, "jerk": None, "time_s": 0.1}  # no value: null
    info = _strict_json(store.root / "store.json")
    assert len(meta["content_sha256"]) == len(info["content_sha256"]) == 64 and info["sealed_meta"] is True
    assert store.meta(ep)["metrics"]["min_surface_distance_m"] is None


@pytest.mark.parametrize("edit, words", [
    (lambda m: {**m, "seed": m["seed"] + 10}, "contents changed since written (content_sha256)"),
    (lambda m: {**m, "source": "dagger"}, "contents changed since written (content_sha256)"),
    (lambda m: {k: v for k, v in m.items() if k != "content_sha256"}, "no content_sha256, which every file"),
    (lambda m: {**m, "metrics": {}}, "contents changed since written (content_sha256)"),
], ids=["seed", "source", "seal-removed", "metrics"])
def test_a_value_changed_in_meta_json_is_a_corrupt_episode(tmp_path, edit, words):
    """meta.json holds the hashes of the other files, and is itself checked: a changed seed or source
    (which training reads) is named, never read."""
    store = EpisodeStore.create(tmp_path / "s", W, H)
    good, bad = write_episode(store, 2, 0), write_episode(store, 2, 1)
    path = store.episodes_dir / bad / "meta.json"
    path.write_text(json.dumps(edit(json.loads(path.read_text())), indent=3))
    with pytest.raises(StoreError, match=re.escape(f"{bad}/meta.json: {words}") + f".*episode {bad} is corrupt"):
        store.meta(bad)
    assert store.meta(good)["seed"] == 0
    info = summarize(store, skip_corrupt=True)
    assert info["episodes"] == 1 and bad in info["corrupt"][0]


def test_meta_json_laid_out_anew_with_the_same_content_is_good(tmp_path):
    store = EpisodeStore.create(tmp_path / "s", W, H)
    ep = write_episode(store, 2, 0)
    path = store.episodes_dir / ep / "meta.json"
    meta = json.loads(path.read_text())
    path.write_text(json.dumps(dict(reversed(meta.items())), indent=None, ensure_ascii=False))
    assert store.verify(ep) == meta


def test_a_value_changed_in_store_json_is_a_damaged_store(tmp_path):
    root = tmp_path / "s"
    write_episode(EpisodeStore.create(root, W, H), 2, 0)
    original = json.loads((root / "store.json").read_text())
    for body, words in (({**original, "fps": 20}, "contents changed since written (content_sha256)"),
                        ({**original, "width": 65}, "contents changed since written (content_sha256)"),
                        ({k: v for k, v in original.items() if k != "content_sha256"}, "no content_sha256"),
                        ({k: v for k, v in original.items() if k != "sealed_meta"}, "contents changed since")):
        (root / "store.json").write_text(json.dumps(body))
        with pytest.raises(StoreError, match=re.escape(f"store.json: {words}") + ".*the store is damaged"):
            EpisodeStore.open(root)
    (root / "store.json").write_text(json.dumps(original, indent=4, sort_keys=False))  # another layout: the same
    assert EpisodeStore.open(root).info == original


def test_an_older_store_without_seals_reads_as_written(tmp_path):
    from helpers import as_written_before_seals

    root = tmp_path / "s"
    store = EpisodeStore.create(root, W, H)
    ep = write_episode(store, 3, 0)
    as_written_before_seals(root)
    assert "Infinity" in (root / "episodes" / ep / "meta.json").read_text()
    old = EpisodeStore.open(root)
    assert old.meta(ep)["metrics"]["min_surface_distance_m"] == float("inf")  # read tolerantly, as written
    assert summarize(old)["episodes"] == 1
    new = write_episode(old, 2, 1)  # an episode added now is sealed, and checked, in an older store too
    path = root / "episodes" / new / "meta.json"
    path.write_text(path.read_text().replace('"seed": 1', '"seed": 7'))
    with pytest.raises(StoreError, match="contents changed since written"):
        old.meta(new)


def test_link_holds_another_stores_episode_sealed(tmp_path):
    from helpers import as_written_before_seals

    run = EpisodeStore.create(tmp_path / "run", W, H)
    ep = write_episode(run, 3, 0)
    as_written_before_seals(run.root)
    run = EpisodeStore.open(run.root)
    other = EpisodeStore.create(tmp_path / "other", W, H)
    other.link(run, ep)
    assert other.episode_ids() == [ep] and other.unfinished() == []
    assert other.verify(ep)["metrics"]["min_surface_distance_m"] is None  # sealed as standard JSON
    assert os.path.samefile(other.episodes_dir / ep / "left.mp4", run.episodes_dir / ep / "left.mp4")
    assert np.array_equal(other.images(ep, "left"), run.images(ep, "left"))


def test_two_processes_creating_and_writing_one_store_at_once_land_every_episode_whole(tmp_path):
    """Two writers started together on a store neither has made: one makes it, the other opens it, and
    every episode of both lands complete under an id of its own."""
    root, go = tmp_path / "s", tmp_path / "go"
    code = textwrap.dedent(f"""
        import sys, time
        sys.path.insert(0, {os.path.dirname(__file__)!r})
        from test_store import EpisodeStore, write_episode
        while not {str(go)!r} or not __import__("os").path.exists({str(go)!r}):
            time.sleep(0.001)
        store = EpisodeStore.create({str(root)!r}, {W}, {H})
        for k in range(6):
            write_episode(store, 2 + k % 3, int(sys.argv[1]) * 100 + k)
        """)
    procs = [subprocess.Popen([sys.executable, "-c", code, str(p)], stderr=subprocess.PIPE, text=True)
             for p in (1, 2)]
    time.sleep(3.0)  # both started and waiting: then at once
    go.touch()
    for proc in procs:
        assert proc.wait(timeout=120) == 0, proc.stderr.read()
    store = EpisodeStore.open(root)
    assert store.episode_ids() == [f"ep-{i:06d}" for i in range(12)] and store.unfinished() == []
    seeds = sorted(store.verify(ep)["seed"] for ep in store.episode_ids())
    assert seeds == sorted(p * 100 + k for p in (1, 2) for k in range(6))  # each once, none lost
    for ep in store.episode_ids():
        n = 2 + store.meta(ep)["seed"] % 100 % 3
        assert store.frames(ep).num_rows == n and store.images(ep, "left").shape == (n, H, W, 3)


def test_a_collection_holds_the_store_and_refuses_another(tmp_path):
    store = EpisodeStore.create(tmp_path / "s", W, H)
    with store.collection("collecting 2 expert episodes"):
        with store.collection("nested, the same process"):  # re-entrant: the demo collects inside a stage
            pass
        code = textwrap.dedent(f"""
            from crowdpilot.data.store import EpisodeStore
            with EpisodeStore.open({str(store.root)!r}).collection("a second"):
                pass
            """)
        res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
        assert res.returncode != 0
        assert (f"{store.root}: another collection is writing to this store (pid {os.getpid()}: collecting 2 "
                "expert episodes); wait for it to finish, or collect into another store") in res.stderr
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr  # released when the holder's block ends
