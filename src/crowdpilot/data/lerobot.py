"""Export an episode store as a LeRobotDataset v3.0 (the layout of LeRobot's ``codebase_version "v3.0"``).

What maps to what (docs/store.md has the table):

- each store episode is one LeRobot episode, in store order; its frames are rows of
  ``data/chunk-000/file-000.parquet`` (many episodes a file, a new file past ``DATA_FILE_MB``);
- each camera is a video feature ``observation.images.<camera>`` (the cameras the episodes hold:
  the centre only for a store of one-camera episodes; a store mixing both is refused); its episodes' H.264 packets are
  copied, not re-encoded, one after another into ``videos/<key>/chunk-000/file-000.mp4`` (a new file
  past ``VIDEO_FILE_MB``), so the decoded pixels are the store's exactly; the episodes table gives
  each episode's ``from_timestamp`` and ``to_timestamp`` in its file;
- ``observation.state`` is the speed (m/s), ``action`` the executed (steering degrees, speed m/s);
  ``expert_action``, ``learner_action`` (NaN where no learner acted), ``subtask`` (``mu*``, the
  index of :class:`~crowdpilot.labels.SubTask`), ``subtask_learner`` (-1: none), ``driver``
  (0 expert, 1 learner) and ``intervention`` are extra features;
- the LeRobot *task* of a frame is its sub-task ``mu*`` (``meta/tasks.parquet``: the four sub-task
  names, task index = sub-task index);
- ``meta/stats.json`` and each episode's ``stats/...`` columns hold min, max, mean, std, count and
  the 1, 10, 50, 90, 99% quantiles of every feature (images per channel, in 0..1).

Nothing is written half: the dataset is built in a temporary folder beside ``out`` and renamed
into place once complete; an ``out`` that exists is refused.
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from crowdpilot.data.files import standard_json
from crowdpilot.data.store import CAMERAS, EpisodeStore, StoreError
from crowdpilot.labels import SubTask

CODEBASE_VERSION = "v3.0"
CHUNK_SIZE = 1000  # files per chunk folder, as LeRobot's
DATA_FILE_MB = 100  # LeRobot's default sizes of one data and one video file
VIDEO_FILE_MB = 200
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
ACTION_NAMES = ["steer_deg", "speed_mps"]


@dataclass(frozen=True)
class ExportSummary:
    """What an export wrote: episodes, frames and the folder."""

    root: Path
    episodes: int
    frames: int
    video_files: int


def _video_key(camera: str) -> str:
    return f"observation.images.{camera}"


def _features(width: int, height: int, fps: int, cameras: tuple[str, ...] = CAMERAS) -> dict:
    """info.json's ``features``: every column of the data files and every video."""
    video_info = {"video.height": height, "video.width": width, "video.codec": "h264", "video.pix_fmt": "yuv444p",
                  "video.is_depth_map": False, "video.fps": fps, "video.channels": 3, "has_audio": False}
    out: dict[str, dict] = {_video_key(c): {"dtype": "video", "shape": [height, width, 3],
                                            "names": ["height", "width", "channels"], "info": video_info}
                            for c in cameras}
    out |= {
        "observation.state": {"dtype": "float32", "shape": [1], "names": ["speed_mps"]},
        "action": {"dtype": "float32", "shape": [2], "names": ACTION_NAMES},
        "expert_action": {"dtype": "float32", "shape": [2], "names": ACTION_NAMES},
        "learner_action": {"dtype": "float32", "shape": [2], "names": ACTION_NAMES},
        "subtask": {"dtype": "int64", "shape": [1], "names": None},
        "subtask_learner": {"dtype": "int64", "shape": [1], "names": None},
        "driver": {"dtype": "int64", "shape": [1], "names": None},
        "intervention": {"dtype": "bool", "shape": [1], "names": None},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
    }
    return out


def _arrow_type(ft: dict) -> pa.DataType:
    scalar = {"float32": pa.float32(), "int64": pa.int64(), "bool": pa.bool_()}[ft["dtype"]]
    return scalar if ft["shape"] == [1] else pa.list_(scalar, ft["shape"][0])


def _stats(values: np.ndarray) -> dict[str, list]:
    """LeRobot's per-feature statistics of (N, k) values, each a list of k, over the rows that hold
    numbers (``learner_action`` is NaN where no learner acted); a feature with none has count 0
    and zeros, so the files stay plain JSON."""
    v = values.astype(np.float64)
    rows = v[np.isfinite(v).all(1)]
    if not len(rows):
        zeros = [0.0] * v.shape[1]
        return {"min": zeros, "max": zeros, "mean": zeros, "std": zeros, "count": [0]} | {
            f"q{int(round(q * 100)):02d}": zeros for q in QUANTILES}
    out = {"min": rows.min(0), "max": rows.max(0), "mean": rows.mean(0), "std": rows.std(0),
           "count": np.array([len(rows)])}
    for q in QUANTILES:
        out[f"q{int(round(q * 100)):02d}"] = np.quantile(rows, q, axis=0)
    return {k: x.tolist() for k, x in out.items()}


def _image_stats(counts: np.ndarray, n_frames: int) -> dict[str, list]:
    """Per-channel statistics (each (3, 1, 1), values in 0..1) from per-channel histograms of the
    256 grey levels (3, 256): exact, whatever the number of pixels."""
    levels = np.arange(256) / 255.0
    total = counts.sum(1)
    mean = (counts * levels).sum(1) / total
    std = np.sqrt(np.maximum((counts * levels ** 2).sum(1) / total - mean ** 2, 0.0))
    cdf = np.cumsum(counts, 1) / total[:, None]
    seen = counts > 0
    out = {"min": levels[seen.argmax(1)], "max": levels[255 - seen[:, ::-1].argmax(1)], "mean": mean, "std": std}
    for q in QUANTILES:
        out[f"q{int(round(q * 100)):02d}"] = levels[(cdf < q).sum(1).clip(0, 255)]
    shaped = {k: np.asarray(v).reshape(3, 1, 1).tolist() for k, v in out.items()}
    return shaped | {"count": [int(n_frames)]}


def _merge_image_counts(images: np.ndarray) -> np.ndarray:
    return np.stack([np.bincount(images[..., c].reshape(-1), minlength=256) for c in range(3)])


class _Files:
    """Chunked files of one kind (data or one camera's video): the index of the open file and its size."""

    def __init__(self, limit_mb: float):
        self.limit = limit_mb * 1024 * 1024
        self.chunk = self.file = 0
        self.size = 0

    def advance_if_full(self) -> bool:
        if self.size < self.limit:
            return False
        self.file += 1
        if self.file == CHUNK_SIZE:
            self.chunk, self.file = self.chunk + 1, 0
        self.size = 0
        return True


class _VideoConcat:
    """One camera's episodes, their packets copied one after another into chunked MP4 files."""

    def __init__(self, root: Path, camera: str, fps: int):
        self.root, self.key, self.fps = root, _video_key(camera), fps
        self.files = _Files(VIDEO_FILE_MB)
        self._out = self._stream = None
        self._frames = 0  # in the open file
        self._extradata: bytes | None = None
        self.written = 0

    def _open(self) -> None:
        path = self.root / VIDEO_PATH.format(video_key=self.key, chunk_index=self.files.chunk,
                                             file_index=self.files.file)
        path.parent.mkdir(parents=True, exist_ok=True)
        self._out = av.open(str(path), mode="w")
        self._path, self._frames = path, 0
        self.written += 1

    def add(self, source: Path, n_frames: int, episode: str) -> tuple[int, int, float, float]:
        """Copy ``source``'s packets; returns (chunk, file, from_timestamp_s, to_timestamp_s)."""
        if self._out is not None and self.files.advance_if_full():
            self.close()
        with av.open(str(source)) as src:
            stream = src.streams.video[0]
            extradata = bytes(stream.codec_context.extradata or b"")
            if self._extradata is not None and extradata != self._extradata:
                raise StoreError(f"episode {episode}: its {self.key} video was coded with other settings than the "
                                 "episodes before it, so it cannot join their file")
            self._extradata = extradata
            if self._out is None:
                self._open()
                self._stream = self._out.add_stream_from_template(stream)
                self._tb = stream.time_base
            if stream.time_base != self._tb:
                raise StoreError(f"episode {episode}: its {self.key} video has time base {stream.time_base}, "
                                 f"the file's is {self._tb}")
            per_frame = int(round(1 / (self.fps * self._tb)))
            offset = self._frames * per_frame
            count = 0
            for packet in src.demux(stream):
                if packet.dts is None:
                    continue
                packet.pts += offset
                packet.dts += offset
                packet.stream = self._stream
                self._out.mux(packet)
                count += 1
        if count != n_frames:
            raise StoreError(f"episode {episode}: its {self.key} video holds {count} frames, its frames table "
                             f"{n_frames}")
        start = self._frames / self.fps
        self._frames += n_frames
        self.files.size += source.stat().st_size
        return self.files.chunk, self.files.file, start, self._frames / self.fps

    def close(self) -> None:
        if self._out is not None:
            self._out.close()
            self._out = None


def _write_tasks(path: Path) -> None:
    """meta/tasks.parquet as pandas writes ``DataFrame({"task_index": ...}, index=tasks)``: the task
    strings are the (unnamed) index, so ``pandas.read_parquet`` gives LeRobot its table."""
    names = [g.slug for g in SubTask]
    pandas_meta = {"index_columns": ["__index_level_0__"],
                   "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode",
                                       "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
                   "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                                "numpy_type": "int64", "metadata": None},
                               {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode",
                                "numpy_type": "object", "metadata": None}],
                   "creator": {"library": "pyarrow", "version": pa.__version__}, "pandas_version": "2.2.0"}
    schema = pa.schema([("task_index", pa.int64()), ("__index_level_0__", pa.string())],
                       metadata={b"pandas": json.dumps(pandas_meta).encode()})
    pq.write_table(pa.table({"task_index": [int(g) for g in SubTask], "__index_level_0__": names}, schema=schema),
                   path)


def _common_cameras(store: EpisodeStore, episodes: list[str]) -> tuple[str, ...]:
    """The cameras of the store's episodes, the same in every one (a LeRobot video feature has
    frames in every episode); StoreError names the first episode that differs."""
    first = store.cameras(episodes[0])
    for ep in episodes[1:]:
        if store.cameras(ep) != first:
            raise StoreError(f"episode {ep}: holds the cameras {', '.join(store.cameras(ep))}, episode {episodes[0]} "
                             f"{', '.join(first)}; a LeRobot dataset has the same cameras in every episode (export "
                             "episodes of one kind from a store of their own)")
    return first


def export_lerobot(store: EpisodeStore, out: str | Path, fps: int | None = None, robot_type: str = "crowdpilot-car",
                   on_episode: Callable[[int, int], None] | None = None) -> ExportSummary:
    """Write ``store`` as a LeRobotDataset v3.0 in ``out`` (which must not exist); ``fps`` must be
    the store's rate (the frames are not resampled). Every episode is verified against its hashes
    first (StoreError names a corrupt one)."""
    out = Path(out)
    rate = int(store.info["fps"])
    if fps is not None and fps != rate:
        raise StoreError(f"--fps {fps}: {store.root} is recorded at {rate} Hz, and an export keeps every frame "
                         f"(give --fps {rate} or leave it out)")
    if out.exists():
        raise StoreError(f"{out}: exists; an export writes a new folder (remove it or choose another)")
    if not out.parent.is_dir():
        raise StoreError(f"{out.parent}: no such folder to export into")
    episodes = store.episode_ids()
    if not episodes:
        raise StoreError(f"{store.root}: holds no episodes to export")
    store.verify_episodes(episodes)
    cameras = _common_cameras(store, episodes)
    width, height = int(store.info["width"]), int(store.info["height"])
    features = _features(width, height, rate, cameras)
    schema = pa.schema([(k, _arrow_type(ft)) for k, ft in features.items() if ft["dtype"] != "video"])
    tmp = out.parent / f".{out.name}.tmp-{uuid.uuid4().hex[:8]}"
    try:
        (tmp / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
        data_files = _Files(DATA_FILE_MB)
        writer: pq.ParquetWriter | None = None
        videos = {c: _VideoConcat(tmp, c, rate) for c in cameras}
        rows: list[dict] = []
        columns: dict[str, list[np.ndarray]] = {k: [] for k in schema.names}
        pixels = {c: np.zeros((3, 256), np.int64) for c in cameras}
        index = 0
        for k, ep in enumerate(episodes):
            meta = store.meta(ep)
            t = store.frames(ep)
            n = t.num_rows
            col = {name: t.column(name).to_numpy(zero_copy_only=False) for name in t.column_names}
            task = col["subtask_expert"].astype(np.int64)
            if ((task < 0) | (task >= len(SubTask))).any():
                raise StoreError(f"episode {ep}: a frame without a sub-task label (subtask_expert "
                                 f"{int(task.min())}), which LeRobot needs as its task")
            values = {
                "observation.state": col["speed_mps"].astype(np.float32)[:, None],
                "action": np.column_stack([col["executed_steer_deg"], col["executed_speed_mps"]]).astype(np.float32),
                "expert_action": np.column_stack([col["expert_steer_deg"], col["expert_speed_mps"]]).astype(np.float32),
                "learner_action": np.column_stack([col["learner_steer_deg"],
                                                   col["learner_speed_mps"]]).astype(np.float32),
                "subtask": task[:, None], "subtask_learner": col["subtask_learner"].astype(np.int64)[:, None],
                "driver": col["driver"].astype(np.int64)[:, None],
                "intervention": col["intervention"].astype(bool)[:, None],
                "timestamp": (np.arange(n) / rate).astype(np.float32)[:, None],
                "frame_index": np.arange(n, dtype=np.int64)[:, None],
                "episode_index": np.full((n, 1), k, np.int64),
                "index": np.arange(index, index + n, dtype=np.int64)[:, None],
                "task_index": task[:, None],
            }
            if writer is not None and data_files.advance_if_full():
                writer.close()
                writer = None
            if writer is None:
                path = tmp / DATA_PATH.format(chunk_index=data_files.chunk, file_index=data_files.file)
                path.parent.mkdir(parents=True, exist_ok=True)
                writer = pq.ParquetWriter(path, schema)
            arrays = []
            for name in schema.names:
                v = values[name]
                typ = schema.field(name).type
                arrays.append(pa.array(v[:, 0], typ) if not pa.types.is_fixed_size_list(typ) else
                              pa.FixedSizeListArray.from_arrays(pa.array(v.reshape(-1), typ.value_type), v.shape[1]))
                columns[name].append(v)
            table = pa.Table.from_arrays(arrays, schema=schema)
            writer.write_table(table)
            data_files.size += table.nbytes
            row = {"episode_index": k, "tasks": [SubTask(g).slug for g in dict.fromkeys(task.tolist())], "length": n,
                   "data/chunk_index": data_files.chunk, "data/file_index": data_files.file,
                   "dataset_from_index": index, "dataset_to_index": index + n}
            ep_pixels = {}
            for cam in cameras:
                chunk, file, start, end = videos[cam].add(store.episodes_dir / ep / f"{cam}.mp4", n, ep)
                key = _video_key(cam)
                row |= {f"videos/{key}/chunk_index": chunk, f"videos/{key}/file_index": file,
                        f"videos/{key}/from_timestamp": start, f"videos/{key}/to_timestamp": end}
                ep_pixels[cam] = _merge_image_counts(store.images(ep, cam))
                pixels[cam] += ep_pixels[cam]
            row |= {"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0}
            for name, v in values.items():
                row |= {f"stats/{name}/{s}": x for s, x in _stats(v).items()}
            for cam in cameras:
                row |= {f"stats/{_video_key(cam)}/{s}": x for s, x in _image_stats(ep_pixels[cam], n).items()}
            row |= {"crowdpilot/episode_id": ep, "crowdpilot/source": str(meta.get("source", "")),
                    "crowdpilot/iteration": int(meta.get("iteration", 0) or 0),
                    "crowdpilot/scenario": str(meta.get("scenario", "")),
                    "crowdpilot/region": str(meta.get("region", ""))}
            rows.append(row)
            index += n
            if on_episode:
                on_episode(k + 1, len(episodes))
        if writer is not None:
            writer.close()
        for v in videos.values():
            v.close()
        pq.write_table(pa.Table.from_pylist(rows), tmp / EPISODES_PATH)
        _write_tasks(tmp / "meta" / "tasks.parquet")
        stats = {name: _stats(np.concatenate(parts)) for name, parts in columns.items()}
        stats |= {_video_key(c): _image_stats(pixels[c], index) for c in cameras}
        (tmp / "meta" / "stats.json").write_text(standard_json(stats, indent=1))
        info = {"codebase_version": CODEBASE_VERSION, "robot_type": robot_type, "total_episodes": len(episodes),
                "total_frames": index, "total_tasks": len(SubTask), "chunks_size": CHUNK_SIZE,
                "data_files_size_in_mb": DATA_FILE_MB, "video_files_size_in_mb": VIDEO_FILE_MB, "fps": rate,
                "splits": {"train": f"0:{len(episodes)}"}, "data_path": DATA_PATH, "video_path": VIDEO_PATH,
                "features": features}
        (tmp / "meta" / "info.json").write_text(standard_json(info, indent=4))
        video_files = sum(v.written for v in videos.values())
        os.rename(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return ExportSummary(out, len(episodes), index, video_files)
