"""Import a Donkeycar tub (``datastore_v2``, Donkeycar 4.x and 5.x) into the episode store.

A tub is ``manifest.json`` (five JSON lines: inputs, types, user metadata, sessions, then
``{paths, current_index, max_len, deleted_indexes}``), ``catalog_N.catalog`` files of one JSON record
a line (each with a ``.catalog_manifest`` sidecar) and ``images/``. What maps to what
(docs/store.md has the table):

- each record not listed in ``deleted_indexes`` is a candidate frame; a new episode begins at a new
  ``_session_id`` and wherever two records kept in a row are more than ``max_gap_s`` apart (a pause
  in recording, or a deleted stretch);
- the store's clock picks the frames: each tick of ``1 / fps`` from an episode's first record takes
  the record nearest in time, each record once (a 20 Hz tub gives every other record to a 10 Hz
  store); a tub slower than the store is refused;
- ``cam/image_array`` is the centre view, resized to the store's size (PIL's bilinear filter,
  antialiased when shrinking; the aspect ratio follows the store's); the side views are absent
  (the episode's ``cameras`` is ``["center"]``), so training draws no recovery sample from them;
- ``user/angle`` and ``user/throttle`` (-1..1) are the person's action, through a
  :class:`TubCalibration`: steering ``-angle * steer_deg_per_unit`` degrees (Donkeycar's -1 is
  left, crowdpilot's left is positive), speed ``max(throttle, 0) * max_speed_mps`` (crowdpilot drives
  forwards only, so braking and reverse are 0 m/s);
- ``user/mode`` ``"user"``: the person drove (``driver`` expert, the action executed and its
  training target); ``"local_angle"`` (the pilot steers, the person's throttle) and ``"local"`` (the
  pilot drives): learner frames, ``pilot/angle`` and ``pilot/throttle`` the learner's action,
  the executed action what the car was sent, the person's values (where recorded) the expert's;
  the first person's frame after the pilot's is an ``intervention``. A pilot frame has no training
  target (the person's stick while the pilot drives is not known to be a correction) unless
  ``label_pilot``, which makes the person's values its target where they exist;
- the tub records no speed: ``speed_mps`` is NaN; ``timestamp_s`` and ``t_center_s`` are the
  record's ``_timestamp_ms`` (unix seconds); every frame's ``mu*`` is the sub-task given.

The import is all or nothing: the tub is read and checked whole first (a bad manifest, catalog
line or missing image is one :class:`~crowdpilot.errors.TubError` naming the file, line and field),
its episodes are written as unfinished folders, and published together at the end
(:meth:`EpisodeStore.publish`); any failure before that leaves the store as it was. A tub already
imported with the same settings is not imported again.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image, UnidentifiedImageError

from crowdpilot.config import require
from crowdpilot.data.store import EpisodeStore, EpisodeWriter, Frame
from crowdpilot.errors import TubError
from crowdpilot.labels import Driver, Source, SubTask
from crowdpilot.robot.calibration import CarCalibration

IMAGE_KEY = "cam/image_array"
MODES = ("user", "local_angle", "local")  # Donkeycar's drive modes: the person, pilot steering, pilot driving
MANIFEST_LINES = ("inputs", "types", "user metadata", "manifest metadata", "catalog metadata")
UNIT_TOLERANCE = 1e-6  # a control value this far past +-1 is Donkeycar's float rounding, clipped; beyond, refused
SLOWER_FACTOR = 1.5  # a tub whose median record interval exceeds this many store periods is too slow to import


@dataclass(frozen=True)
class TubCalibration:
    """How a tub's -1..1 controls become crowdpilot's action (degrees, left positive; m/s forward).

    The defaults take Donkeycar's full range as crowdpilot's: steering -1..1 as +50..-50 degrees
    (the policy's action space, ``CarConfig.max_steer_deg``) and throttle 1 as 1.5 m/s
    (``CarConfig.max_speed_mps``). A car config (:meth:`from_car`) takes its ``max_steer_deg`` and
    ``max_speed_mps``: right when the tub's car was calibrated so that +-1 reaches that car's
    steering limits and throttle 1 its top speed.
    """

    steer_deg_per_unit: float = 50.0  # degrees of steering at |user/angle| = 1
    max_speed_mps: float = 1.5  # m/s at user/throttle = 1 (linear; 0 and below: standing)

    def __post_init__(self) -> None:
        require(math.isfinite(self.steer_deg_per_unit) and 0.0 < self.steer_deg_per_unit <= 90.0,
                "--steer-deg-per-unit", self.steer_deg_per_unit, "degrees at full steering, within 0..90")
        require(math.isfinite(self.max_speed_mps) and 0.0 < self.max_speed_mps <= 10.0, "--max-speed-mps",
                self.max_speed_mps, "m/s at full throttle, within 0..10")

    @classmethod
    def from_car(cls, car: CarCalibration) -> TubCalibration:
        return cls(steer_deg_per_unit=car.max_steer_deg, max_speed_mps=car.max_speed_mps)

    def steer_deg(self, angle: float) -> float:
        """Degrees (left positive) for a Donkeycar angle (-1 left .. 1 right); NaN stays NaN."""
        return -angle * self.steer_deg_per_unit

    def speed_mps(self, throttle: float) -> float:
        """m/s for a Donkeycar throttle (-1..1); braking and reverse are 0; NaN stays NaN."""
        return throttle * self.max_speed_mps if not throttle < 0 else 0.0


@dataclass(frozen=True)
class TubRecord:
    """One kept record of a tub, in Donkeycar's units (controls -1..1, NaN where not recorded)."""

    index: int  # _index
    session: str  # _session_id ("" in tubs that do not record it)
    timestamp_s: float  # _timestamp_ms / 1000, unix seconds
    image: Path
    mode: str  # user/mode: one of MODES
    user_angle: float
    user_throttle: float
    pilot_angle: float
    pilot_throttle: float
    where: str  # "catalog_0.catalog line 3", for messages

    @property
    def driver(self) -> Driver:
        return Driver.EXPERT if self.mode == "user" else Driver.LEARNER

    @property
    def executed(self) -> tuple[float, float]:
        """(angle, throttle) the car was sent: the person's, the pilot's angle with the person's
        throttle (``local_angle``), or the pilot's (``local``)."""
        if self.mode == "user":
            return self.user_angle, self.user_throttle
        if self.mode == "local_angle":
            return self.pilot_angle, self.user_throttle
        return self.pilot_angle, self.pilot_throttle


@dataclass(frozen=True)
class Tub:
    """A tub read and checked whole: its kept records in index order, and what it skipped."""

    root: Path
    records: list[TubRecord]
    n_records: int  # records in the catalogs
    deleted: int  # of them, listed in deleted_indexes
    sha256: str  # of manifest.json and the catalogs (not the images): names this tub in the store

    @property
    def interval_s(self) -> float:
        """The median time between records of one session (s); NaN with fewer than two."""
        dt = [b.timestamp_s - a.timestamp_s for a, b in zip(self.records, self.records[1:], strict=False)
              if a.session == b.session]
        return float(np.median(dt)) if dt else float("nan")


@dataclass(frozen=True)
class ImportSummary:
    """What an import did: the episodes written (or found from an earlier import), frames, records."""

    tub: Path
    episode_ids: list[str]
    frames: int
    learner_frames: int
    interventions: int
    records: int  # kept in the tub (not deleted)
    deleted: int
    tub_rate_hz: float
    resized_from: tuple[int, int] | None  # (width, height) of the tub's images, when resized
    already_imported: bool = False


def _line(text: str, path: Path, number: int, what: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise TubError(f"{path} line {number}: not valid JSON ({what}; {exc.msg}; truncated?)") from None


def _read_text(path: Path, what: str) -> str:
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise TubError(f"{path}: missing ({what})") from None
    except UnicodeDecodeError:
        raise TubError(f"{path}: not UTF-8 text ({what})") from None
    except IsADirectoryError:
        raise TubError(f"{path}: a folder, not a file ({what})") from None


def _manifest(root: Path) -> tuple[list[str], list[str], dict]:
    """(inputs, catalog file names, catalog metadata) of ``root/manifest.json``."""
    if not root.is_dir():
        raise TubError(f"{root}: no such tub folder")
    path = root / "manifest.json"
    lines = _read_text(path, "a Donkeycar tub v2 has one").splitlines()
    if len(lines) < len(MANIFEST_LINES):
        raise TubError(f"{path}: {len(lines)} lines, a tub v2 manifest has {len(MANIFEST_LINES)} "
                       f"({', '.join(MANIFEST_LINES)})")
    parsed = [_line(lines[i], path, i + 1, what) for i, what in enumerate(MANIFEST_LINES)]
    inputs, types, _, _, catalogs = parsed
    if not isinstance(inputs, list) or not isinstance(types, list) or len(inputs) != len(types):
        raise TubError(f"{path} lines 1-2: inputs and types are not two lists of the same length")
    if IMAGE_KEY not in inputs or types[inputs.index(IMAGE_KEY)] != "image_array":
        raise TubError(f"{path} line 1: no {IMAGE_KEY!r} input of type image_array (inputs: {', '.join(inputs)})")
    if not isinstance(catalogs, dict):
        raise TubError(f"{path} line 5: not the catalog metadata object")
    for key, kind in (("paths", list), ("deleted_indexes", list)):
        if not isinstance(catalogs.get(key), kind):
            raise TubError(f"{path} line 5: {key}={catalogs.get(key)!r}, not a list")
    names = catalogs["paths"]
    if not names or not all(isinstance(n, str) and n and Path(n).name == n for n in names):
        raise TubError(f"{path} line 5: paths={names!r}, not a list of catalog file names")
    if not all(isinstance(i, int) and not isinstance(i, bool) for i in catalogs["deleted_indexes"]):
        raise TubError(f"{path} line 5: deleted_indexes holds something other than record indexes")
    return inputs, names, catalogs


def _control(rec: dict, key: str, where: str, required: bool) -> float:
    """A -1..1 control value of a record (NaN when absent and not ``required``)."""
    v = rec.get(key)
    if v is None:
        if required:
            raise TubError(f"{where}: no {key!r} (a record the person drove needs it)")
        return float("nan")
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise TubError(f"{where}: {key}={v!r}, not a finite number")
    if abs(v) > 1.0 + UNIT_TOLERANCE:
        raise TubError(f"{where}: {key}={v!r}, outside Donkeycar's -1..1")
    return min(max(float(v), -1.0), 1.0)


def _index(rec: Any, where: str) -> int:
    if not isinstance(rec, dict):
        raise TubError(f"{where}: holds a {type(rec).__name__}, not a record object")
    index = rec.get("_index")
    if isinstance(index, bool) or not isinstance(index, int) or index < 0:
        raise TubError(f"{where}: _index={index!r}, not a record index")
    return index


def _record(rec: dict, index: int, root: Path, where: str) -> TubRecord:
    stamp = rec.get("_timestamp_ms")
    if isinstance(stamp, bool) or not isinstance(stamp, int | float) or not math.isfinite(stamp):
        raise TubError(f"{where}: _timestamp_ms={stamp!r}, not a time in milliseconds")
    mode = rec.get("user/mode", "user")
    if mode not in MODES:
        raise TubError(f"{where}: user/mode={mode!r}, not one of {', '.join(MODES)}")
    name = rec.get(IMAGE_KEY)
    if not isinstance(name, str) or not name or Path(name).name != name:
        raise TubError(f"{where}: {IMAGE_KEY}={name!r}, not an image file name")
    image = root / "images" / name
    if not image.is_file():
        raise TubError(f"{image}: missing (the image of record {index}, {where})")
    session = rec.get("_session_id", "")
    user = mode == "user"
    return TubRecord(index=index, session=str(session), timestamp_s=float(stamp) / 1000.0, image=image, mode=mode,
                     user_angle=_control(rec, "user/angle", where, user),
                     user_throttle=_control(rec, "user/throttle", where, user),
                     pilot_angle=_control(rec, "pilot/angle", where, False),
                     pilot_throttle=_control(rec, "pilot/throttle", where, False), where=where)


def read_tub(path: str | Path) -> Tub:
    """Read and check a whole tub (manifest, every catalog line, every kept record's fields and
    image file; of a deleted record only its index); TubError names the first problem's file, line
    and field."""
    root = Path(path)
    _, names, catalogs = _manifest(root)
    digest = hashlib.sha256((root / "manifest.json").read_bytes())
    deleted = set(catalogs["deleted_indexes"])
    records: list[TubRecord] = []
    seen: dict[int, str] = {}
    n_records = n_deleted = 0
    for name in names:
        path = root / name
        text = _read_text(path, "listed in manifest.json")
        digest.update(name.encode() + b"\0" + text.encode())
        sidecar = path.with_suffix(".catalog_manifest")
        if sidecar.is_file():  # Donkeycar's index of the catalog: its first record's index is checked below
            first = _line(_read_text(sidecar, "catalog manifest").partition("\n")[0], sidecar, 1, "catalog manifest")
            start = first.get("start_index") if isinstance(first, dict) else None
        else:
            start = None
        for number, line in enumerate(text.splitlines(), 1):
            if not line.strip():
                continue
            where = f"{path} line {number}"
            rec = _line(line, path, number, "a catalog record")
            index = _index(rec, where)
            if number == 1 and isinstance(start, int) and index != start:
                raise TubError(f"{where}: _index={index}, its catalog manifest {sidecar.name} starts at {start}")
            if index in seen:
                raise TubError(f"{where}: _index={index} again (first at {seen[index]})")
            seen[index] = where
            n_records += 1
            if index in deleted:  # only its index matters: its image may be gone, its values junk
                n_deleted += 1
                continue
            records.append(_record(rec, index, root, where))
    records.sort(key=lambda r: r.index)
    return Tub(root=root, records=records, n_records=n_records, deleted=n_deleted, sha256=digest.hexdigest())


def split_episodes(records: list[TubRecord], max_gap_s: float) -> list[list[TubRecord]]:
    """Records in index order cut into episodes: at a new session, and where two records in a row
    are more than ``max_gap_s`` apart (or go back in time)."""
    episodes: list[list[TubRecord]] = []
    for r in records:
        if episodes:
            prev = episodes[-1][-1]
            dt = r.timestamp_s - prev.timestamp_s
            if r.session == prev.session and 0.0 <= dt <= max_gap_s:
                episodes[-1].append(r)
                continue
        episodes.append([r])
    return episodes


def resample(records: list[TubRecord], fps: int) -> list[TubRecord]:
    """The records the store's clock takes: for each tick ``t0 + k / fps`` up to the last record,
    the record nearest in time (the earlier of two as near), each record once."""
    t = np.array([r.timestamp_s for r in records])
    n_ticks = int(math.floor((t[-1] - t[0]) * fps + 0.5)) + 1
    ticks = t[0] + np.arange(n_ticks) / fps
    right = np.clip(np.searchsorted(t, ticks), 1, len(t) - 1) if len(t) > 1 else np.zeros(n_ticks, int)
    left = np.maximum(right - 1, 0)
    nearest = np.where(np.abs(t[right] - ticks) < np.abs(ticks - t[left]), right, left)
    return [records[i] for i in dict.fromkeys(nearest.tolist())]


def _image(record: TubRecord, width: int, height: int) -> tuple[np.ndarray, tuple[int, int]]:
    """The record's RGB image at the store's size, and its size in the tub (width, height)."""
    try:
        with Image.open(record.image) as im:
            size = im.size
            rgb = im.convert("RGB")
            if size != (width, height):
                rgb = rgb.resize((width, height), Image.Resampling.BILINEAR)
            return np.asarray(rgb, dtype=np.uint8), size
    except (UnidentifiedImageError, OSError, ValueError) as exc:
        raise TubError(f"{record.image}: not a readable image ({exc}; record {record.index}, {record.where})") from None


def _frames(episode: list[TubRecord], cal: TubCalibration, subtask: SubTask, label_pilot: bool) -> list[Frame]:
    frames = []
    prev_driver = None
    for r in episode:
        expert = (cal.steer_deg(r.user_angle), cal.speed_mps(r.user_throttle))
        angle, throttle = r.executed
        f = Frame(timestamp_s=r.timestamp_s, speed_mps=float("nan"),
                  expert_steer_deg=expert[0], expert_speed_mps=expert[1],
                  executed_steer_deg=cal.steer_deg(angle), executed_speed_mps=cal.speed_mps(throttle),
                  driver=int(r.driver), subtask_expert=int(subtask),
                  intervention=r.driver is Driver.EXPERT and prev_driver is Driver.LEARNER,
                  t_center_s=r.timestamp_s)
        if r.driver is Driver.LEARNER:
            f.learner_steer_deg, f.learner_speed_mps = cal.steer_deg(r.pilot_angle), cal.speed_mps(r.pilot_throttle)
        if r.driver is Driver.EXPERT or label_pilot:
            f.target_steer_deg, f.target_speed_mps = expert
        frames.append(f)
        prev_driver = r.driver
    return frames


def _settings(subtask: SubTask, cal: TubCalibration, max_gap_s: float, label_pilot: bool) -> dict[str, Any]:
    return {"subtask": subtask.slug, "calibration": asdict(cal), "max_gap_s": max_gap_s, "label_pilot": label_pilot}


def _earlier_import(store: EpisodeStore, tub: Tub, settings: dict[str, Any]) -> list[str]:
    """The episodes an earlier import of this tub wrote with these settings; TubError if it used others."""
    found = []
    for ep in store.episode_ids():
        meta = store.meta(ep)
        info = meta.get("tub")
        if meta.get("source") != Source.DONKEYCAR or not isinstance(info, dict) or info.get("sha256") != tub.sha256:
            continue
        if info.get("settings") != settings:
            raise TubError(f"{tub.root}: already imported into {store.root} as {ep} with other settings "
                           f"({info.get('settings')}); import it into another store")
        found.append(ep)
    return found


def tub_image_size(tub: Tub) -> tuple[int, int]:
    """(width, height) of the tub's first kept image, the size a new store takes by default."""
    if not tub.records:
        raise TubError(f"{tub.root}: no records to import ({tub.n_records} in its catalogs, {tub.deleted} deleted)")
    record = tub.records[0]
    try:
        with Image.open(record.image) as im:
            return im.size
    except (UnidentifiedImageError, OSError) as exc:
        raise TubError(f"{record.image}: not a readable image ({exc}; record {record.index}, {record.where})") from None


def import_tub(store: EpisodeStore, path: str | Path | Tub, subtask: SubTask,
               calibration: TubCalibration = TubCalibration(), max_gap_s: float = 0.3, label_pilot: bool = False,
               on_frame: Callable[[int, int], None] | None = None) -> ImportSummary:
    """Import the tub at ``path`` (or one :func:`read_tub` read) into ``store`` as episodes of
    source ``donkeycar`` (the module docstring says what maps to what); ``on_frame(done, total)``
    after each frame written.

    ``max_gap_s``: records further apart than this (s) start a new episode. ``label_pilot``: the
    person's values are the training target of the pilot's frames too (DAgger-style), not only of
    their own. Nothing is visible in the store until every episode is written."""
    require(math.isfinite(max_gap_s) and max_gap_s > 0, "--max-gap-s", max_gap_s, "seconds, above 0")
    tub = path if isinstance(path, Tub) else read_tub(path)
    if not tub.records:
        raise TubError(f"{tub.root}: no records to import ({tub.n_records} in its catalogs, {tub.deleted} deleted)")
    fps, width, height = int(store.info["fps"]), int(store.info["width"]), int(store.info["height"])
    interval = tub.interval_s
    if interval > SLOWER_FACTOR / fps:
        raise TubError(f"{tub.root}: records every {interval * 1000:.0f} ms (~{1 / interval:.1f} Hz), slower than "
                       f"{store.root}'s {fps} Hz; import into a store made at a lower rate (--fps)")
    rate = 1 / interval if interval > 0 else float("nan")
    settings = _settings(subtask, calibration, max_gap_s, label_pilot)
    earlier = _earlier_import(store, tub, settings)
    if earlier:
        frames = sum(store.meta(ep)["n_frames"] for ep in earlier)
        return ImportSummary(tub.root, earlier, frames, 0, 0, len(tub.records), tub.deleted, rate, None, True)
    episodes = [resample(e, fps) for e in split_episodes(tub.records, max_gap_s)]
    total = sum(len(e) for e in episodes)
    writers: list[EpisodeWriter] = []
    done = learner = interventions = 0
    resized: tuple[int, int] | None = None
    try:
        for k, episode in enumerate(episodes):
            frames = _frames(episode, calibration, subtask, label_pilot)
            w = store.writer(cameras=("center",), source=Source.DONKEYCAR.value, iteration=0,
                             subtask=subtask.slug, tub={"path": str(tub.root.resolve()), "sha256": tub.sha256,
                                                         "session": episode[0].session, "part": k,
                                                         "first_index": episode[0].index,
                                                         "last_index": episode[-1].index, "settings": settings})
            writers.append(w)
            for r, f in zip(episode, frames, strict=True):
                image, size = _image(r, width, height)
                if size != (width, height):
                    resized = size
                w.add(f, {"center": image})
                done += 1
                if on_frame:
                    on_frame(done, total)
            learner += sum(f.driver == int(Driver.LEARNER) for f in frames)
            interventions += sum(f.intervention for f in frames)
            w.finish()
        ids = store.publish(writers)
    except BaseException:
        for w in writers:
            if w.episode_id is None:
                w.abort()
        raise
    return ImportSummary(tub.root, ids, total, learner, interventions, len(tub.records), tub.deleted, rate, resized)
