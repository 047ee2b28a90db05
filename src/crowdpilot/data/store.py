"""The episode store: every recorded episode of the simulator or the robot, frozen and versioned.

Layout (``format_version`` 1)::

    STORE/
      store.json                  format_version, fps, cameras and image size, codec, the frame schema,
                                  sealed_meta and content_sha256 (see "Verified reads")
      .sha256-cache.json          a cache of the episodes' file hashes (see "Verified reads"); safe to delete
      .lock                       the store lock: flocked for moments (creating, committing, cleaning)
      .collection.lock            flocked by the one collection writing to the store (it names its process)
      episodes/
        ep-000000/
          meta.json               scenario, region, seed, source, iteration, outcome, metrics, the size
                                  and SHA-256 of every file below, and content_sha256
          frames.parquet          one row per frame (columns: FRAME_FIELDS)
          state.parquet           optional, simulator episodes only: one row per frame of what the
                                  simulator knew (sim.privileged.SceneTargets), for auxiliary training
          left.mp4 center.mp4 right.mp4   the camera images, H.264 4:4:4, one frame per row; an
                                  episode whose meta.json lists fewer ``cameras`` (one imported
                                  from a single-camera car) has only theirs, always the centre's
        .tmp-<uuid>/              an episode being written: never read; its ``.writer.lock`` is
                                  flocked by its writer for as long as the writer lives

Crash safety: an episode is written into a ``.tmp-*`` folder, its files are flushed and hashed,
and only then is the folder renamed to its ``ep-NNNNNN`` name (atomic on POSIX; the index is taken
under the store lock, so parallel writers never collide). A writer killed mid-episode leaves a
``.tmp-*`` folder that readers ignore (``EpisodeStore.unfinished`` lists it); every earlier episode
is untouched. A writer holds an flock on its folder's ``.writer.lock`` from creation to commit or
abort (the kernel drops it when the process dies), so ``remove_unfinished`` (``data clean``)
removes only the folders of writers that are gone, never a running collection's. A collection
holds ``.collection.lock`` (``EpisodeStore.collection``): a second one into the store is refused
at its start, since both would find the same episodes missing and record them twice.

Verified reads: ``frames``, ``images`` and ``scene_targets`` check the file they read against its
size and SHA-256 in ``meta.json`` before decoding it, and the training readers ``verify_episodes``
first, so nothing corrupt is trained on and a checkpoint's ``fingerprint`` names only verified data.
``meta.json`` and ``store.json`` are sealed: ``content_sha256`` is the hash of their own content
(``SEAL``), and ``store.json``'s ``sealed_meta`` says every ``meta.json`` of the store has one, so a
changed seed or image size is refused like a changed video. A store written before seals has
neither key, and its ``meta.json`` is read as written. Every JSON file is standard JSON (no
``Infinity``: :func:`crowdpilot.data.files.standard_json`). A file is hashed once: its hash is
kept, in the process and in ``.sha256-cache.json``, under its size, mtime and ctime (in ns), and
used again while all three are unchanged. A file changed within ``RACY_NS`` of its hashing is not
cached, since a change in the same timestamp tick could keep all three. The checks guard against
damage, not against a writer who also rewrites the hashes.

Frame ``t`` pairs the images seen at ``t`` with the actions chosen from them. LeRobotDataset v3
packs many episodes a file; :mod:`crowdpilot.data.lerobot` re-packs a store into it (docs/store.md
says what maps to what).
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import shutil
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from crowdpilot.data.files import finite_or_null, fsync_path, standard_json, write_atomically
from crowdpilot.data.video import Mp4Writer, read_mp4
from crowdpilot.errors import StoreError
from crowdpilot.labels import CAMERAS, Driver
from crowdpilot.sim.privileged import TARGET_FIELDS, SceneTargets

FORMAT_VERSION = 1
NAN = float("nan")
HASH_CACHE = ".sha256-cache.json"
# store.json and every meta.json carry the SHA-256 of their own content under this key; store.json's
# SEALED_META says its episodes' meta.json all do (a store written before these keys has neither)
SEAL = "content_sha256"
SEALED_META = "sealed_meta"
WRITER_LOCK = ".writer.lock"  # in a .tmp-* folder: flocked while its writer lives (never an episode file)
COLLECTION_LOCK = ".collection.lock"  # in the store root: flocked by the one collection writing to it
# what a store holds before its first episode: an empty store another process is creating is no stranger's folder
SKELETON = {"store.json", "episodes", ".lock", COLLECTION_LOCK}
_collections: dict[str, list[int]] = {}  # this process's collection locks: real store path -> [fd, depth]
# A hash is cached only for a file last changed this long (ns) before: a later change within the
# file system's timestamp granularity (2 s on FAT, ms on ext4) could leave its size and times as they were.
RACY_NS = 2_000_000_000


@dataclass
class Frame:
    """One row of ``frames.parquet``. Units: seconds, m/s, degrees; NaN where a value does not exist
    (no learner was driving, no relabelled target); ``subtask_learner`` -1 without a learner."""

    timestamp_s: float
    speed_mps: float
    expert_steer_deg: float = NAN
    expert_speed_mps: float = NAN
    learner_steer_deg: float = NAN
    learner_speed_mps: float = NAN
    executed_steer_deg: float = NAN
    executed_speed_mps: float = NAN
    driver: int = int(Driver.EXPERT)
    subtask_expert: int = -1
    subtask_learner: int = -1
    intervention: bool = False
    target_steer_deg: float = NAN
    target_speed_mps: float = NAN
    weight: float = 1.0
    t_left_s: float = NAN
    t_center_s: float = NAN
    t_right_s: float = NAN


# The frozen frame schema of format_version 1 (times are float64 so clocks keep microseconds).
FRAME_FIELDS: dict[str, pa.DataType] = {
    "frame_index": pa.int32(), "timestamp_s": pa.float64(), "speed_mps": pa.float32(),
    "expert_steer_deg": pa.float32(), "expert_speed_mps": pa.float32(),
    "learner_steer_deg": pa.float32(), "learner_speed_mps": pa.float32(),
    "executed_steer_deg": pa.float32(), "executed_speed_mps": pa.float32(),
    "driver": pa.int8(), "subtask_expert": pa.int8(), "subtask_learner": pa.int8(), "intervention": pa.bool_(),
    "target_steer_deg": pa.float32(), "target_speed_mps": pa.float32(), "weight": pa.float32(),
    "t_left_s": pa.float64(), "t_center_s": pa.float64(), "t_right_s": pa.float64(),
}
assert set(FRAME_FIELDS) == {"frame_index"} | {f.name for f in fields(Frame)}
FRAME_SCHEMA = pa.schema(list(FRAME_FIELDS.items()))
STATE_SCHEMA = pa.schema([(name, pa.float32()) for name in TARGET_FIELDS])


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _write_json(path: Path, data: dict) -> None:
    path.write_text(standard_json(data, indent=1, sort_keys=True) + "\n")


def _content_digest(data: dict) -> str:
    """The SHA-256 of a JSON object's content without its ``SEAL`` key: keys sorted, compact, ASCII, so
    the same content hashes the same however the file is laid out."""
    body = {k: v for k, v in data.items() if k != SEAL}
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def _sealed(data: dict) -> dict:
    """``data`` as standard JSON values, with its ``SEAL``: the hash of its own content."""
    data = finite_or_null({k: v for k, v in data.items() if k != SEAL})
    return {**data, SEAL: _content_digest(data)}


def _seal_problem(data: dict) -> str | None:
    """What is wrong with a sealed object's seal (missing, or not its content's hash), or None."""
    if not isinstance(data.get(SEAL), str):
        return f"no {SEAL}, which every file of this store carries"
    if data[SEAL] != _content_digest(data):
        return f"contents changed since written ({SEAL})"
    return None


def _locked_fd(path: Path) -> int:
    """A new file at ``path``, opened and exclusively flocked; the lock lasts while the descriptor is open."""
    fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o644)
    fcntl.flock(fd, fcntl.LOCK_EX)
    return fd


@contextlib.contextmanager
def _writer_gone(folder: Path) -> Iterator[bool]:
    """Whether the writer of a ``.tmp-*`` folder is gone: its lock free (the lock is then held until
    the block ends), or no lock file (a writer of an older crowdpilot)."""
    try:
        fd = os.open(folder / WRITER_LOCK, os.O_RDWR)
    except (FileNotFoundError, NotADirectoryError):
        yield True
        return
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:  # a live writer holds it
            gone = False
        else:
            gone = True
        yield gone
    finally:
        os.close(fd)


def _in_skeleton(name: str) -> bool:
    """Whether a name in a store's root belongs to a store before its first episode (SKELETON, or
    the temporary file its store.json is written through)."""
    return name in SKELETON or name.startswith(".store.json.tmp-")


def _read_hash_cache(path: Path) -> dict[str, dict[str, Any]]:
    """The entries of a hash cache file, {path in the store: {"stat": [bytes, mtime_ns, ctime_ns],
    "sha256": hex}}; a missing or damaged cache, or a damaged entry, is simply not there."""
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    files = data.get("files") if isinstance(data, dict) else None
    if not isinstance(files, dict):
        return {}
    return {k: v for k, v in files.items()
            if isinstance(v, dict) and isinstance(v.get("sha256"), str) and isinstance(v.get("stat"), list)
            and len(v["stat"]) == 3 and all(type(x) is int for x in v["stat"])}


def _meta_problem(meta: Any) -> str | None:
    """What is wrong with an episode's meta.json (parsed), or None."""
    if not isinstance(meta, dict):
        return f"holds a {type(meta).__name__}, not an object"
    n = meta.get("n_frames")
    if isinstance(n, bool) or not isinstance(n, int) or n < 0:
        return f"n_frames={n!r}, not a count of frames"
    cameras = meta.get("cameras", list(CAMERAS))
    if (not isinstance(cameras, list) or "center" not in cameras or len(set(cameras)) != len(cameras)
            or not set(cameras) <= set(CAMERAS)):
        return f"cameras={cameras!r}, not a list of distinct cameras among {', '.join(CAMERAS)} with the centre"
    files = meta.get("files")
    if not isinstance(files, dict):
        return "no files table"
    for name in ("frames.parquet", *(f"{c}.mp4" for c in cameras)):
        if name not in files:
            return f"no entry for {name} in its files table"
    for name, entry in files.items():
        size = entry.get("bytes") if isinstance(entry, dict) else None
        if isinstance(size, bool) or not isinstance(size, int) or not isinstance(entry.get("sha256"), str):
            return f"files table entry {name!r} is not its bytes and sha256"
    return None


class EpisodeWriter:
    """Writes one episode; ``add`` frames, then ``commit``. Leaving the ``with`` block without a
    commit (an exception, say) removes the partial episode.

    ``cameras``: the views the episode holds (its meta.json lists them): all three, or fewer, the
    centre always, for a car with fewer cameras (training then draws no sample of a missing view).
    ``commit`` is ``finish`` (close and hash the files) then ``publish`` (take the next index and
    rename the folder into place); :meth:`EpisodeStore.publish` makes several finished episodes
    visible together under one lock, for an import that is all or nothing.
    """

    def __init__(self, store: EpisodeStore, meta: dict[str, Any], cameras: tuple[str, ...] = CAMERAS):
        if "center" not in cameras or not set(cameras) <= set(CAMERAS) or len(set(cameras)) != len(cameras):
            raise StoreError(f"cameras {cameras!r}: distinct cameras among {', '.join(CAMERAS)}, the centre always")
        self.store = store
        self.cameras = tuple(c for c in CAMERAS if c in cameras)
        self.meta = dict(meta)
        self.tmp = store.episodes_dir / f".tmp-{uuid.uuid4().hex}"
        with store.lock():  # a cleaner holds the store lock too, so it never sees the folder unlocked
            self.tmp.mkdir(parents=True)
            self._lock_fd: int | None = _locked_fd(self.tmp / WRITER_LOCK)
        info = store.info
        self._videos: dict[str, Mp4Writer] = {}
        try:
            for c in self.cameras:
                self._videos[c] = Mp4Writer(self.tmp / f"{c}.mp4", fps=info["fps"], crf=info["crf"], pix_fmt="yuv444p")
        except BaseException:
            self.abort()
            raise
        self._rows: list[dict[str, Any]] = []
        self._state: list[dict[str, float]] = []
        self.episode_id: str | None = None
        self._final: dict[str, Any] | None = None  # the meta.json of a finished episode, before its index

    def add(self, frame: Frame, images: dict[str, np.ndarray], state: SceneTargets | None = None) -> None:
        """Append one frame; ``state`` (what the simulator knew of it) is given for every frame of an
        episode or for none; ``images`` holds one image per camera of the episode."""
        h, w = self.store.info["height"], self.store.info["width"]
        for c in self.cameras:
            img = images.get(c)
            if img is None:
                raise StoreError(f"{self.store.root}: frame {len(self._rows)} has no {c!r} image; the episode "
                                 f"holds {', '.join(self.cameras)}")
            if img.shape != (h, w, 3) or img.dtype != np.uint8:
                raise StoreError(f"{self.store.root}: camera {c!r} image {img.shape} {img.dtype}, "
                                 f"the store holds ({h}, {w}, 3) uint8")
            self._videos[c].write(img)
        if self._rows and (state is not None) != bool(self._state):
            raise StoreError(f"{self.store.root}: frame {len(self._rows)} {'has' if state is not None else 'lacks'} "
                             "a state row; an episode's frames all have one or none do")
        row = asdict(frame)
        row["frame_index"] = len(self._rows)
        self._rows.append(row)
        if state is not None:
            self._state.append(asdict(state))

    def add_table(self, name: str, rows: list[dict[str, Any]]) -> None:
        """Keep ``rows`` (one dict a frame, the same keys each) as ``<name>.parquet`` beside the frames:
        what one kind of episode records besides the frame schema (the car's: ``robot``, see
        ``crowdpilot.robot.world``); hashed and verified like every file of the episode."""
        if name in ("frames", "state", *CAMERAS) or not name.isidentifier():
            raise StoreError(f"table name {name!r}: a plain name other than frames, state and the cameras'")
        if rows and len(rows) != len(self._rows):
            raise StoreError(f"{self.store.root}: table {name!r} has {len(rows)} rows for {len(self._rows)} frames")
        pq.write_table(pa.Table.from_pylist(rows), self.tmp / f"{name}.parquet", compression="zstd")

    def commit(self, **final_meta: Any) -> str:
        """Finish the files, hash them and make the episode visible; returns its id."""
        self.finish(**final_meta)
        with self.store.lock():
            return self._publish_locked()

    def finish(self, **final_meta: Any) -> None:
        """Close the files and hash them; the episode stays invisible until published."""
        for v in self._videos.values():
            v.close()
        table = pa.Table.from_pylist(self._rows, schema=FRAME_SCHEMA)
        pq.write_table(table, self.tmp / "frames.parquet", compression="zstd")
        if self._state:
            pq.write_table(pa.Table.from_pylist(self._state, schema=STATE_SCHEMA), self.tmp / "state.parquet",
                           compression="zstd")
        files = {}
        for path in sorted(p for p in self.tmp.iterdir() if p.name != WRITER_LOCK):
            fsync_path(path)
            files[path.name] = {"bytes": path.stat().st_size, "sha256": _sha256(path)}
        self._final = {**self.meta, **final_meta, "cameras": list(self.cameras), "n_frames": len(self._rows),
                       "files": files, "format_version": FORMAT_VERSION, "created_unix_s": time.time()}

    def _publish_locked(self) -> str:
        """Give the finished episode the next index and rename it into place (the caller holds the
        store lock); returns its id."""
        if self._final is None:
            raise StoreError(f"{self.tmp}: publish before finish")
        meta = dict(self._final)
        index = self.store.next_index()
        episode_id = f"ep-{index:06d}"
        meta["episode_id"], meta["episode_index"] = episode_id, index
        _write_json(self.tmp / "meta.json", _sealed(meta))
        fsync_path(self.tmp / "meta.json")
        (self.tmp / WRITER_LOCK).unlink()  # under the store lock: no cleaner looks in between
        os.rename(self.tmp, self.store.episodes_dir / episode_id)
        fsync_path(self.store.episodes_dir)
        self._unlock()
        self.episode_id = episode_id
        return episode_id

    def abort(self) -> None:
        for v in self._videos.values():
            with contextlib.suppress(Exception):
                v.close()
        shutil.rmtree(self.tmp, ignore_errors=True)
        self._unlock()

    def _unlock(self) -> None:
        if self._lock_fd is not None:
            os.close(self._lock_fd)  # closing the only descriptor releases the flock
            self._lock_fd = None

    def __enter__(self) -> EpisodeWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if self.episode_id is None:
            self.abort()


class EpisodeStore:
    """A folder of episodes; ``create`` or ``open`` it, then write with ``writer`` and read back."""

    def __init__(self, root: Path, info: dict[str, Any]):
        self.root = root
        self.info = info
        self.episodes_dir = root / "episodes"
        self._hashes: dict[str, dict[str, Any]] | None = None  # the hash cache, read when first needed
        self._hashes_changed = False

    # -- opening ----------------------------------------------------------------------------------
    @classmethod
    def create(cls, root: str | Path, width: int, height: int, fps: int = 10, crf: int = 0) -> EpisodeStore:
        """A new store, or the existing one at ``root`` if it holds the same image size and rate.

        ``crf`` 0 (the default) codes the YUV 4:4:4 frames losslessly, so the pixels read back are
        the same on every run; they are not the written RGB, which the RGB to YUV step rounds by up
        to 1 grey level in red and green and 2 in blue (docs/store.md). With a lossy crf x264's
        choices, and so the decoded pixels, were seen to vary with the writing process's history.
        """
        root = Path(root)
        if not (root / "store.json").exists():
            if root.exists() and not all(_in_skeleton(p.name) for p in root.iterdir()):
                raise StoreError(f"{root}: exists and is not an episode store (no store.json)")
            root.mkdir(parents=True, exist_ok=True)
            with (root / ".lock").open("a") as f:  # two processes creating one store: the second opens it
                fcntl.flock(f, fcntl.LOCK_EX)
                if not (root / "store.json").exists():
                    info = _sealed({"format_version": FORMAT_VERSION, "fps": fps, "width": width, "height": height,
                                    "crf": crf, "cameras": list(CAMERAS), "codec": "h264 yuv444p", SEALED_META: True,
                                    "features": {k: str(v) for k, v in FRAME_FIELDS.items()}})
                    (root / "episodes").mkdir(exist_ok=True)
                    write_atomically(root / "store.json", lambda tmp: _write_json(tmp, info))  # never seen half
                    return cls(root, info)
        store = cls.open(root)
        have = (store.info["width"], store.info["height"], store.info["fps"])
        if have != (width, height, fps):
            raise StoreError(f"{root}: holds {have[0]}x{have[1]} images at {have[2]} Hz, "
                             f"not {width}x{height} at {fps} Hz")
        return store

    @classmethod
    def open(cls, root: str | Path) -> EpisodeStore:
        root = Path(root)
        path = root / "store.json"
        if not path.exists():
            raise StoreError(f"{root}: not an episode store (no store.json)")
        try:
            info = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise StoreError(f"{path}: not valid JSON ({exc})") from None
        if not isinstance(info, dict):
            raise StoreError(f"{path}: holds a {type(info).__name__}, not an object; the store is damaged")
        version = info.get("format_version")
        if version != FORMAT_VERSION:
            raise StoreError(f"{path}: format_version={version!r}, this crowdpilot reads {FORMAT_VERSION}")
        for key in ("width", "height", "fps"):
            value = info.get(key)
            if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
                raise StoreError(f"{path}: {key}={value!r}, not a positive integer; the store is damaged")
        if SEAL in info or SEALED_META in info:  # written by a crowdpilot that seals: both keys, and the hash holds
            problem = _seal_problem(info) or (None if info.get(SEALED_META) is True else f"no {SEALED_META}")
            if problem:
                raise StoreError(f"{path}: {problem}; the store is damaged")
        if not (root / "episodes").is_dir():
            raise StoreError(f"{root}: no episodes/ folder beside store.json; the store is damaged")
        return cls(root, info)

    @contextlib.contextmanager
    def lock(self):
        """The store lock, held for moments: creating and committing a writer's folder, cleaning."""
        with (self.root / ".lock").open("a") as f:
            fcntl.flock(f, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(f, fcntl.LOCK_UN)

    @contextlib.contextmanager
    def collection(self, what: str) -> Iterator[None]:
        """Hold the store for one collection (``what`` says which, to whoever is refused): another
        process's collection is refused at once with a StoreError naming the holder, rather than
        both deciding from the same episodes what is missing and recording it twice. Re-entrant in
        this process; the kernel drops the lock when its process dies."""
        key = os.path.realpath(self.root)
        if key in _collections:
            _collections[key][1] += 1
            try:
                yield
            finally:
                _collections[key][1] -= 1
            return
        path = self.root / COLLECTION_LOCK
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            holder = path.read_text(errors="replace").strip() or "a process starting"
            raise StoreError(f"{self.root}: another collection is writing to this store ({holder}); wait for it "
                             "to finish, or collect into another store") from None
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"pid {os.getpid()}: {what}\n".encode(), 0)
            _collections[key] = [fd, 1]
            yield
        finally:
            _collections.pop(key, None)
            os.close(fd)  # the only descriptor: the flock goes with it

    # -- writing ----------------------------------------------------------------------------------
    def writer(self, cameras: tuple[str, ...] = CAMERAS, **meta: Any) -> EpisodeWriter:
        """A writer for one episode of ``cameras`` (the centre always); ``meta`` (scenario, region,
        seed, source, iteration...) is kept."""
        return EpisodeWriter(self, meta, cameras)

    def publish(self, writers: list[EpisodeWriter]) -> list[str]:
        """Make finished episodes (``EpisodeWriter.finish``) visible, in order, under one hold of the
        store lock: no reader or writer sees some of them without the others' indexes taken."""
        with self.lock():
            return [w._publish_locked() for w in writers]

    def next_index(self) -> int:
        ids = self.episode_ids()
        return int(ids[-1][3:]) + 1 if ids else 0

    def link(self, other: EpisodeStore, episode_id: str) -> None:
        """Hold ``other``'s verified episode under the same id, its files hard links (an episode is never
        written after its commit), its ``meta.json`` written anew and sealed (an older store's is not);
        whole or not at all."""
        meta = other.verify(episode_id)
        tmp = self.episodes_dir / f".tmp-{uuid.uuid4().hex}"
        with self.lock():  # as a writer's: locked from the start, so `data clean` leaves it
            tmp.mkdir()
            fd = _locked_fd(tmp / WRITER_LOCK)
        try:
            for name in meta["files"]:
                os.link(other.episodes_dir / episode_id / name, tmp / name)
            _write_json(tmp / "meta.json", _sealed(meta))
            fsync_path(tmp / "meta.json")
            with self.lock():
                (tmp / WRITER_LOCK).unlink()
                os.rename(tmp, self.episodes_dir / episode_id)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        finally:
            os.close(fd)

    # -- reading ----------------------------------------------------------------------------------
    def episode_ids(self) -> list[str]:
        """Complete episodes, in index order."""
        if not self.episodes_dir.is_dir():
            return []
        return sorted(p.name for p in self.episodes_dir.iterdir() if p.name.startswith("ep-") and p.is_dir())

    def unfinished(self) -> list[Path]:
        """Folders left by writers that stopped before committing (safe to delete); a running
        writer's folder is not one of them."""
        out = []
        for p in sorted(self.episodes_dir.glob(".tmp-*")):
            with _writer_gone(p) as gone:
                if gone:
                    out.append(p)
        return out

    def remove_unfinished(self) -> int:
        """Delete the folders of writers that stopped before committing; returns how many. A folder
        whose writer still holds its lock is left alone."""
        removed = 0
        with self.lock():  # writers create (and lock) and commit their folders under it
            for p in sorted(self.episodes_dir.glob(".tmp-*")):
                with _writer_gone(p) as gone:
                    if gone:
                        shutil.rmtree(p, ignore_errors=True)
                        removed += 1
        return removed

    def meta(self, episode_id: str) -> dict[str, Any]:
        """The episode's ``meta.json``, once its shape is what the writer gives: an object with
        ``n_frames`` and a ``files`` table holding the frames and every camera's video (each with
        its bytes and SHA-256), so no file goes unchecked for want of an entry."""
        path = self.episodes_dir / episode_id / "meta.json"
        try:
            meta = json.loads(path.read_text())
        except FileNotFoundError:
            raise StoreError(f"{path}: missing; episode {episode_id} is corrupt") from None
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise StoreError(f"{path}: not valid JSON ({exc}); episode {episode_id} is corrupt") from None
        problem = _meta_problem(meta)
        if not problem and (self.info.get(SEALED_META) is True or SEAL in meta):  # an older store's are unsealed
            problem = _seal_problem(meta)
        if problem:
            raise StoreError(f"{path}: {problem}; episode {episode_id} is corrupt")
        return meta

    def verify(self, episode_id: str, save: bool = True) -> dict[str, Any]:
        """The episode's meta after checking every file's size and hash; StoreError names the culprit.
        ``save``: write the hashes found to the cache now (off: ``save_hashes`` later, once for many)."""
        meta = self.meta(episode_id)
        for name in meta["files"]:
            self._checked(episode_id, name, meta)
        if save:
            self.save_hashes()
        return meta

    def verify_episodes(self, episode_ids: list[str], on_episode: Callable[[], None] | None = None) -> None:
        """``verify`` each episode (StoreError at the first corrupt one), saving the hash cache once."""
        try:
            for ep in episode_ids:
                self.verify(ep, save=False)
                if on_episode:
                    on_episode()
        finally:
            self.save_hashes()

    def _checked(self, episode_id: str, name: str, meta: dict[str, Any]) -> Path:
        """The path of the episode's file ``name`` once its size and SHA-256 match ``meta``."""
        path = self.episodes_dir / episode_id / name
        want = meta["files"].get(name)
        if want is None:
            raise StoreError(f"{path}: not in meta.json's files table, nothing to check it against; "
                             f"episode {episode_id} is corrupt")
        if not path.exists():
            raise StoreError(f"{path}: missing; episode {episode_id} is corrupt")
        size = path.stat().st_size
        if size != want["bytes"]:
            raise StoreError(f"{path}: {size} bytes, {want['bytes']} were written; episode {episode_id} is corrupt")
        digest, cached = self._file_hash(path)
        if digest != want["sha256"] and cached:  # the cache itself may be what is damaged: hash again
            digest, _ = self._file_hash(path, fresh=True)
        if digest != want["sha256"]:
            raise StoreError(f"{path}: contents changed since written (SHA-256); episode {episode_id} is corrupt")
        return path

    def _file_hash(self, path: Path, fresh: bool = False) -> tuple[str, bool]:
        """(SHA-256 of the file, whether it came from the cache): cached while the file's size, mtime
        and ctime are those it was hashed at."""
        if self._hashes is None:
            self._hashes = _read_hash_cache(self.root / HASH_CACHE)
        key = path.relative_to(self.root).as_posix()
        now_ns = time.time_ns()
        st = path.stat()
        stamp = [st.st_size, st.st_mtime_ns, st.st_ctime_ns]
        entry = self._hashes.get(key)
        if not fresh and entry is not None and entry["stat"] == stamp:
            return entry["sha256"], True
        digest = _sha256(path)
        if max(st.st_mtime_ns, st.st_ctime_ns) < now_ns - RACY_NS:
            self._hashes[key] = {"stat": stamp, "sha256": digest}
            self._hashes_changed = True
        else:
            self._hashes.pop(key, None)
        return digest, False

    def save_hashes(self) -> None:
        """Write the hash cache (``HASH_CACHE`` in the store root) if this process found new hashes:
        merged with what other readers wrote, through a temporary file and ``os.replace``, so it is
        never half written. A store that cannot be written keeps no cache (its reads hash again)."""
        if not self._hashes_changed or self._hashes is None:
            return
        path = self.root / HASH_CACHE
        merged = {k: v for k, v in (_read_hash_cache(path) | self._hashes).items() if (self.root / k).exists()}
        try:
            write_atomically(path, lambda tmp: tmp.write_text(standard_json({"files": merged}, sort_keys=True) + "\n"))
        except OSError:
            return
        self._hashes, self._hashes_changed = merged, False

    def frames(self, episode_id: str) -> pa.Table:
        path = self._checked(episode_id, "frames.parquet", self.meta(episode_id))
        try:
            return pq.read_table(path)
        except (OSError, pa.ArrowException) as exc:
            raise StoreError(f"{path}: unreadable ({exc}); episode {episode_id} is corrupt") from None

    def scene_targets(self, episode_id: str) -> np.ndarray | None:
        """(N, 6) float32 privileged rows (columns ``sim.privileged.TARGET_FIELDS``), or None when the
        episode has none (a robot's, or one recorded before they were kept)."""
        meta = self.meta(episode_id)
        if "state.parquet" not in meta["files"]:
            return None
        path = self._checked(episode_id, "state.parquet", meta)
        try:
            table = pq.read_table(path)
        except (OSError, pa.ArrowException) as exc:
            raise StoreError(f"{path}: unreadable ({exc}); episode {episode_id} is corrupt") from None
        missing = [c for c in TARGET_FIELDS if c not in table.column_names]
        if missing:
            raise StoreError(f"{path}: no column {missing[0]!r}; episode {episode_id} is corrupt")
        return np.stack([table.column(c).to_numpy(zero_copy_only=False) for c in TARGET_FIELDS], axis=1)

    def table(self, episode_id: str, name: str) -> pa.Table | None:
        """A table the episode keeps beside its frames (:meth:`EpisodeWriter.add_table`; the car's
        ``robot``), verified, or None when it has none."""
        meta = self.meta(episode_id)
        if f"{name}.parquet" not in meta["files"]:
            return None
        path = self._checked(episode_id, f"{name}.parquet", meta)
        try:
            return pq.read_table(path)
        except (OSError, pa.ArrowException) as exc:
            raise StoreError(f"{path}: unreadable ({exc}); episode {episode_id} is corrupt") from None

    def cameras(self, episode_id: str) -> tuple[str, ...]:
        """The cameras the episode holds: all three, or fewer (the centre always) for an episode of a
        car with fewer cameras, such as one imported from a Donkeycar tub."""
        return tuple(self.meta(episode_id).get("cameras", CAMERAS))

    def images(self, episode_id: str, camera: str) -> np.ndarray:
        """(N, H, W, 3) uint8 frames of one camera."""
        if camera not in CAMERAS:
            raise StoreError(f"unknown camera {camera!r} (known: {', '.join(CAMERAS)})")
        meta = self.meta(episode_id)
        held = meta.get("cameras", list(CAMERAS))
        if camera not in held:
            raise StoreError(f"episode {episode_id}: no {camera} camera (it holds {', '.join(held)})")
        path = self._checked(episode_id, f"{camera}.mp4", meta)
        try:
            frames = read_mp4(path)
        except Exception as exc:  # noqa: BLE001 - any decoder failure means a damaged file
            raise StoreError(f"{path}: undecodable ({exc}); episode {episode_id} is corrupt") from None
        n = meta["n_frames"]
        if len(frames) != n:
            raise StoreError(f"{path}: {len(frames)} frames, meta.json says {n}; episode {episode_id} is corrupt")
        return frames

    def fingerprint(self, episode_ids: list[str] | None = None) -> str:
        """A short dataset version: the hash of the episodes' ids and file hashes, of verified
        episodes only (StoreError names a corrupt one; the hash cache makes this cheap)."""
        episode_ids = self.episode_ids() if episode_ids is None else episode_ids
        self.verify_episodes(episode_ids)
        h = hashlib.sha256()
        for ep in episode_ids:
            files = self.meta(ep)["files"]
            h.update(ep.encode())
            for name in sorted(files):
                h.update(files[name]["sha256"].encode())
        return h.hexdigest()[:16]


def summarize(store: EpisodeStore, skip_corrupt: bool = False) -> dict[str, Any]:
    """Counts for ``crowdpilot data info``: episodes and frames per sub-task, who drove, iteration, and
    episode source (the method that recorded it) and iteration; ``centre_only``: the episodes that
    hold the centre view only.

    A corrupt episode raises StoreError naming it, unless ``skip_corrupt``, which lists and skips it.
    """
    from crowdpilot.labels import SubTask

    per_task = {t.slug: {"episodes": 0, "frames": 0} for t in SubTask}
    per_source = {"expert": 0, "learner": 0, "intervention": 0}
    per_iteration: dict[int, dict[str, int]] = {}
    per_method: dict[tuple[str, int], dict[str, int]] = {}  # (episode source, iteration)
    corrupt: list[str] = []
    episodes = frames = centre_only = 0
    for ep in store.episode_ids():
        try:
            meta = store.verify(ep, save=False)
            table = store.frames(ep)
        except StoreError as exc:
            if not skip_corrupt:
                store.save_hashes()
                raise
            corrupt.append(str(exc))
            continue
        episodes += 1
        centre_only += meta.get("cameras", list(CAMERAS)) == ["center"]
        n = table.num_rows
        frames += n
        it = per_iteration.setdefault(int(meta.get("iteration", 0)), {"episodes": 0, "frames": 0})
        it["episodes"] += 1
        it["frames"] += n
        m = per_method.setdefault((str(meta.get("source", "?")), int(meta.get("iteration", 0))),
                                  {"episodes": 0, "frames": 0})
        m["episodes"] += 1
        m["frames"] += n
        task = np.asarray(table.column("subtask_expert"))
        for t in SubTask:
            k = int(np.sum(task == int(t)))
            if k:
                per_task[t.slug]["episodes"] += 1
                per_task[t.slug]["frames"] += k
        driver = np.asarray(table.column("driver"))
        per_source["expert"] += int(np.sum(driver == int(Driver.EXPERT)))
        per_source["learner"] += int(np.sum(driver == int(Driver.LEARNER)))
        per_source["intervention"] += int(np.sum(np.asarray(table.column("intervention"))))
    store.save_hashes()
    return {"episodes": episodes, "frames": frames, "centre_only": centre_only, "per_subtask": per_task,
            "per_source": per_source,
            "per_iteration": dict(sorted(per_iteration.items())),
            "per_source_iteration": [{"source": k[0], "iteration": k[1], **v} for k, v in sorted(per_method.items())],
            "corrupt": corrupt,
            "unfinished": [p.name for p in store.unfinished()], "format_version": store.info["format_version"],
            "fingerprint": store.fingerprint() if not corrupt else None, "duration_s": frames / store.info["fps"]}
