"""The LeRobotDataset v3.0 export, checked against v3's rules without lerobot (benchmarks/lerobot_check.py
loads an export with the real package)."""

from __future__ import annotations

import json

import av
import numpy as np
import pyarrow.parquet as pq
import pytest
from helpers import flip_byte

from crowdpilot.data.lerobot import CODEBASE_VERSION, export_lerobot
from crowdpilot.data.store import EpisodeStore, Frame
from crowdpilot.errors import StoreError
from crowdpilot.labels import Driver, SubTask

# module-scoped fixtures: this module's tests share one worker (pyproject: --dist loadgroup)
pytestmark = pytest.mark.xdist_group("data.test_lerobot")

W, H = 32, 24


def _store(root, lengths=(7, 5, 9)) -> EpisodeStore:
    """Two demonstrations and one LfI episode (a learner driving, the expert taking over at its end)."""
    store = EpisodeStore.create(root, W, H)
    v, u = np.mgrid[0:H, 0:W]
    for e, n in enumerate(lengths):
        lfi = e == 2
        with store.writer(source="lfi" if lfi else "expert", scenario="confronting", seed=e,
                          iteration=1 if lfi else 0, region="train-1") as w:
            for k in range(n):
                images = {cam: np.stack([(u * 5 + k + 40 * c) % 256, (v * 7 + e) % 256, np.full_like(u, 30 * c)],
                                        -1).astype(np.uint8) for c, cam in enumerate(("left", "center", "right"))}
                learner = lfi and k < n - 1
                w.add(Frame(timestamp_s=0.1 * k, speed_mps=0.1 * k, expert_steer_deg=float(k), expert_speed_mps=1.0,
                            learner_steer_deg=-float(k) if learner else float("nan"),
                            learner_speed_mps=0.5 if learner else float("nan"),
                            executed_steer_deg=-float(k) if learner else float(k),
                            executed_speed_mps=0.5 if learner else 1.0,
                            driver=int(Driver.LEARNER if learner else Driver.EXPERT),
                            subtask_expert=int(SubTask.CONFRONTING if k >= 3 else SubTask.PATH_FOLLOWING),
                            subtask_learner=int(SubTask.PATH_FOLLOWING) if learner else -1,
                            intervention=lfi and k == n - 1), images)
            w.commit(outcome="success")
    return store


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    root = tmp_path_factory.mktemp("lerobot")
    store = _store(root / "store")
    summary = export_lerobot(store, root / "out")
    return store, summary.root, summary


def test_the_layout_and_info_are_v3(exported):
    _, out, summary = exported
    files = sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file())
    assert files == ["data/chunk-000/file-000.parquet", "meta/episodes/chunk-000/file-000.parquet", "meta/info.json",
                     "meta/stats.json", "meta/tasks.parquet",
                     *(f"videos/observation.images.{c}/chunk-000/file-000.mp4" for c in ("center", "left", "right"))]
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["codebase_version"] == CODEBASE_VERSION == "v3.0"
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"], info["fps"]) == (3, 21, 4, 10)
    assert info["splits"] == {"train": "0:3"} and summary.frames == 21 and summary.video_files == 3
    assert info["data_path"].format(chunk_index=0, file_index=0) == "data/chunk-000/file-000.parquet"
    assert info["video_path"].format(video_key="observation.images.left", chunk_index=0, file_index=0) == \
        "videos/observation.images.left/chunk-000/file-000.mp4"
    features = info["features"]
    for key in ("timestamp", "frame_index", "episode_index", "index", "task_index"):  # LeRobot's defaults
        assert features[key]["shape"] == [1]
    assert features["observation.images.center"]["dtype"] == "video"
    assert features["observation.images.center"]["shape"] == [H, W, 3]
    assert features["action"] == {"dtype": "float32", "shape": [2], "names": ["steer_deg", "speed_mps"]}
    assert all({"dtype", "shape", "names"} <= set(f) for f in features.values())


def test_every_data_column_is_a_feature_of_its_dtype_and_shape(exported):
    _, out, _ = exported
    info = json.loads((out / "meta" / "info.json").read_text())
    table = pq.read_table(out / "data" / "chunk-000" / "file-000.parquet")
    non_video = {k: f for k, f in info["features"].items() if f["dtype"] != "video"}
    assert table.column_names == list(non_video)
    for name, ft in non_video.items():
        typ = table.schema.field(name).type
        if ft["shape"] == [1]:
            assert str(typ) == {"float32": "float", "int64": "int64", "bool": "bool"}[ft["dtype"]], name
        else:
            assert typ.list_size == ft["shape"][0], name
    col = {k: table.column(k).to_pylist() for k in table.column_names}
    assert col["index"] == list(range(21))
    assert col["episode_index"] == [0] * 7 + [1] * 5 + [2] * 9
    assert col["frame_index"] == [*range(7), *range(5), *range(9)]
    np.testing.assert_allclose(col["timestamp"], np.array(col["frame_index"]) / 10, atol=1e-6)
    assert col["task_index"] == col["subtask"]
    # the LfI episode: the learner's actions executed, the expert's beside them, the takeover flagged
    lfi = slice(12, 21)
    assert col["action"][lfi][:2] == [[0.0, 0.5], [-1.0, 0.5]] and col["expert_action"][lfi][1] == [1.0, 1.0]
    assert col["driver"][lfi] == [1] * 8 + [0] and col["intervention"][lfi] == [False] * 8 + [True]
    assert col["subtask_learner"][:3] == [-1, -1, -1] and col["subtask_learner"][12] == 0
    assert np.isnan(col["learner_action"][0]).all() and col["learner_action"][12] == [0.0, 0.5]


def test_the_episodes_table_places_each_episode_in_the_data_and_the_videos(exported):
    store, out, _ = exported
    eps = pq.read_table(out / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    assert [e["episode_index"] for e in eps] == [0, 1, 2] and [e["length"] for e in eps] == [7, 5, 9]
    assert [(e["dataset_from_index"], e["dataset_to_index"]) for e in eps] == [(0, 7), (7, 12), (12, 21)]
    assert eps[0]["tasks"] == ["path_following", "confronting"]
    assert [e["crowdpilot/episode_id"] for e in eps] == store.episode_ids()
    assert eps[2]["crowdpilot/source"] == "lfi" and eps[2]["crowdpilot/iteration"] == 1
    key = "videos/observation.images.right"
    assert [(e[f"{key}/from_timestamp"], e[f"{key}/to_timestamp"]) for e in eps] == [(0.0, 0.7), (0.7, 1.2), (1.2, 2.1)]
    assert eps[1]["stats/action/count"] == [5] and eps[1]["stats/observation.state/max"] == pytest.approx([0.4])
    tasks = pq.read_table(out / "meta" / "tasks.parquet")
    assert tasks.column("task_index").to_pylist() == [0, 1, 2, 3]
    assert tasks.column("__index_level_0__").to_pylist() == [g.slug for g in SubTask]
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["__index_level_0__"]


def test_the_videos_decode_to_the_stores_pixels_at_the_episodes_timestamps(exported):
    store, out, _ = exported
    eps = pq.read_table(out / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    for cam in ("left", "center", "right"):
        with av.open(str(out / "videos" / f"observation.images.{cam}" / "chunk-000" / "file-000.mp4")) as c:
            s = c.streams.video[0]
            frames = {round(float(f.pts * s.time_base), 6): f.to_ndarray(format="rgb24") for f in c.decode(s)}
        assert len(frames) == 21
        for e, ep in zip(eps, store.episode_ids(), strict=True):
            start = e[f"videos/observation.images.{cam}/from_timestamp"]
            got = np.stack([frames[round(start + k / 10, 6)] for k in range(e["length"])])
            np.testing.assert_array_equal(got, store.images(ep, cam))  # the packets copied: the same pixels


def test_stats_cover_every_feature_in_plain_json(exported):
    store, out, _ = exported
    text = (out / "meta" / "stats.json").read_text()
    assert "NaN" not in text
    stats = json.loads(text)
    info = json.loads((out / "meta" / "info.json").read_text())
    assert set(stats) == set(info["features"])
    assert set(stats["action"]) == {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"}
    assert stats["action"]["count"] == [21] and stats["learner_action"]["count"] == [8]  # NaN rows left out
    assert stats["expert_action"]["max"] == [8.0, 1.0] and stats["expert_action"]["min"] == [0.0, 1.0]
    image = stats["observation.images.center"]
    assert np.array(image["mean"]).shape == (3, 1, 1) and image["count"] == [21]
    pixels = np.concatenate([store.images(ep, "center") for ep in store.episode_ids()]) / 255.0
    np.testing.assert_allclose(np.array(image["mean"]).reshape(3), pixels.reshape(-1, 3).mean(0), atol=1e-9)
    np.testing.assert_allclose(np.array(image["max"]).reshape(3), pixels.reshape(-1, 3).max(0))


def test_a_target_that_exists_a_resample_or_a_corrupt_episode_is_refused_and_nothing_is_left(tmp_path):
    store = _store(tmp_path / "store", lengths=(4, 4))
    (tmp_path / "taken").mkdir()
    with pytest.raises(StoreError, match="taken: exists"):
        export_lerobot(store, tmp_path / "taken")
    with pytest.raises(StoreError, match="recorded at 10 Hz"):
        export_lerobot(store, tmp_path / "out", fps=30)
    with pytest.raises(StoreError, match="no such folder"):
        export_lerobot(store, tmp_path / "nowhere" / "out")
    flip_byte(store.episodes_dir / store.episode_ids()[1] / "center.mp4")
    with pytest.raises(StoreError, match=store.episode_ids()[1]):
        export_lerobot(store, tmp_path / "out")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["store", "taken"]  # no temporary folder, no out


def test_the_cli_exports_and_names_a_bad_format(tmp_path, capsys, monkeypatch):
    from crowdpilot.cli import main

    store = _store(tmp_path / "store", lengths=(3,))

    def cli(*args):
        monkeypatch.setattr("sys.argv", ["crowdpilot", "data", "export", *args])
        with pytest.raises(SystemExit) as done:
            main()
        return done.value.code

    assert cli(str(store.root), str(tmp_path / "out"), "--format", "rlds") == 2
    assert "error: --format 'rlds'" in capsys.readouterr().err
    assert cli(str(store.root), str(tmp_path / "out")) in (0, None)
    assert json.loads((tmp_path / "out" / "meta" / "info.json").read_text())["total_frames"] == 3
    assert cli(str(store.root), str(tmp_path / "out")) == 2  # exists now
    assert "exists" in capsys.readouterr().err
