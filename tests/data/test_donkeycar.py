"""Importing a Donkeycar tub, on a tub written by Donkeycar's own ``Tub`` class (donkeycar 5.3.0;
tests/fixtures/donkeycar/make_tub.py made it and says what it holds). No donkeycar is needed here."""

from __future__ import annotations

import json
import math
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from crowdpilot.data.donkeycar import TubCalibration, import_tub, read_tub
from crowdpilot.data.lerobot import export_lerobot
from crowdpilot.data.store import EpisodeStore, Frame
from crowdpilot.errors import ConfigError, StoreError, TubError
from crowdpilot.labels import Driver, Source, SubTask
from crowdpilot.learning.augment import AugmentConfig
from crowdpilot.learning.bc import TrainConfig, new_policy, train_bc
from crowdpilot.learning.dataset import cache_samples
from crowdpilot.policy.checkpoint import load_checkpoint
from crowdpilot.policy.model import PolicyConfig

# module-scoped fixtures: this module's tests share one worker (pyproject: --dist loadgroup)
pytestmark = pytest.mark.xdist_group("data.test_donkeycar")

TUB = Path(__file__).parents[1] / "fixtures" / "donkeycar" / "tub"
W, H = 80, 60  # the fixture's images
SESSION_0 = [i for i in range(20) if i not in (6, 7)]
SESSION_1 = list(range(20, 42))
AFTER_PAUSE = [i for i in range(42, 56) if i not in (50, 51, 52)]
PILOT = range(30, 38)


def _catalog() -> dict[int, dict]:
    """Every record of the fixture by its index, read as plain JSON lines."""
    out = {}
    for path in sorted(TUB.glob("catalog_*.catalog")):
        for line in path.read_text().splitlines():
            rec = json.loads(line)
            out[rec["_index"]] = rec
    return out


def _record_of(image: np.ndarray) -> int:
    """Which record a stored frame came from: its grey block is 20 + 4 * index (make_tub.py)."""
    h, w = image.shape[:2]
    level = float(image[round(24 * h / 60), round(8 * w / 80)].mean())
    return round((level - 20) / 4)


def _imported(root: Path, fps: int = 20, width: int = W, height: int = H, **kwargs):
    store = EpisodeStore.create(root, width, height, fps=fps)
    return store, import_tub(store, TUB, SubTask.CROSSING, **kwargs)


@pytest.fixture(scope="module")
def at_tub_rate(tmp_path_factory):
    """The fixture in a store at its own rate (20 Hz) and size: every kept record is a frame."""
    return _imported(tmp_path_factory.mktemp("donkey") / "store")


def test_every_kept_record_is_a_frame_with_its_image_and_mapped_labels(at_tub_rate):
    store, summary = at_tub_rate
    records = _catalog()
    assert (summary.records, summary.deleted, summary.frames, summary.resized_from) == (51, 5, 51, None)
    assert 19 < summary.tub_rate_hz < 20.5
    for ep in store.episode_ids():
        meta = store.meta(ep)
        assert meta["source"] == Source.DONKEYCAR and store.cameras(ep) == ("center",)
        assert set(meta["files"]) == {"frames.parquet", "center.mp4"}
        t = store.frames(ep).to_pydict()
        images = store.images(ep, "center")
        for k, image in enumerate(images):
            rec = records[_record_of(image)]
            assert t["timestamp_s"][k] == t["t_center_s"][k] == rec["_timestamp_ms"] / 1000
            assert math.isnan(t["speed_mps"][k]) and math.isnan(t["t_left_s"][k]) and math.isnan(t["t_right_s"][k])
            assert t["subtask_expert"][k] == int(SubTask.CROSSING) and t["subtask_learner"][k] == -1
            if rec["user/mode"] != "user":
                continue
            # Donkeycar's angle -1 is left, crowdpilot's left is positive; braking is standing
            assert t["expert_steer_deg"][k] == pytest.approx(-50.0 * rec["user/angle"], abs=1e-4)
            assert t["expert_speed_mps"][k] == pytest.approx(1.5 * max(rec["user/throttle"], 0.0), abs=1e-6)
            assert (t["executed_steer_deg"][k], t["executed_speed_mps"][k]) == (t["expert_steer_deg"][k],
                                                                                 t["expert_speed_mps"][k])
            assert (t["target_steer_deg"][k], t["target_speed_mps"][k]) == (t["expert_steer_deg"][k],
                                                                             t["expert_speed_mps"][k])
            assert t["driver"][k] == int(Driver.EXPERT) and math.isnan(t["learner_steer_deg"][k])
    braking = [s for ep in store.episode_ids() for s, i in
               zip(store.frames(ep).column("expert_speed_mps").to_pylist(),
                   [_record_of(im) for im in store.images(ep, "center")], strict=True) if i == 15]
    assert braking == [0.0]  # record 15's throttle is -0.4


def test_deleted_records_are_skipped_and_sessions_and_pauses_start_episodes(at_tub_rate):
    store, summary = at_tub_rate
    assert summary.episode_ids == store.episode_ids() == ["ep-000000", "ep-000001", "ep-000002"]
    got = [[_record_of(im) for im in store.images(ep, "center")] for ep in store.episode_ids()]
    # records 6-7 and 50-52 are deleted; 0.15 and 0.2 s holes stay within max_gap_s 0.3, the 2 s pause does not
    assert got == [SESSION_0, SESSION_1, AFTER_PAUSE]
    sessions = [store.meta(ep)["tub"]["session"] for ep in store.episode_ids()]
    assert sessions[0] != sessions[1] == sessions[2]
    # a tighter gap cuts at the deleted stretches too
    strict = read_tub(TUB)
    from crowdpilot.data.donkeycar import split_episodes

    cuts = [[r.index for r in e] for e in split_episodes(strict.records, max_gap_s=0.12)]
    assert cuts == [SESSION_0[:6], SESSION_0[6:], SESSION_1, AFTER_PAUSE[:8], AFTER_PAUSE[8:]]


def test_pilot_records_are_learner_frames_with_the_persons_values_as_the_experts(at_tub_rate):
    store, summary = at_tub_rate
    records = _catalog()
    ep = store.episode_ids()[1]
    t = store.frames(ep).to_pydict()
    index = [_record_of(im) for im in store.images(ep, "center")]
    assert (summary.learner_frames, summary.interventions) == (8, 1)
    for k, i in enumerate(index):
        rec = records[i]
        pilot = i in PILOT
        assert t["driver"][k] == int(Driver.LEARNER if pilot else Driver.EXPERT)
        assert t["intervention"][k] == (i == 38)  # the person takes over from the pilot
        if not pilot:
            continue
        assert t["learner_steer_deg"][k] == pytest.approx(-50.0 * rec["pilot/angle"], abs=1e-4)
        assert t["learner_speed_mps"][k] == pytest.approx(1.5 * rec["pilot/throttle"], abs=1e-6)
        # local_angle: the pilot steers, the person's throttle drives; local: the pilot does both
        throttle = rec["user/throttle"] if rec["user/mode"] == "local_angle" else rec["pilot/throttle"]
        assert t["executed_steer_deg"][k] == t["learner_steer_deg"][k]
        assert t["executed_speed_mps"][k] == pytest.approx(1.5 * throttle, abs=1e-6)
        assert math.isnan(t["target_steer_deg"][k]) and math.isnan(t["target_speed_mps"][k])
        if i == 37:  # no person's values in this record: no expert action
            assert math.isnan(t["expert_steer_deg"][k]) and math.isnan(t["expert_speed_mps"][k])
        else:
            assert t["expert_steer_deg"][k] == pytest.approx(-50.0 * rec["user/angle"], abs=1e-4)


def test_label_pilot_makes_the_persons_values_the_pilot_frames_targets(tmp_path):
    store, _ = _imported(tmp_path / "s", label_pilot=True)
    t = store.frames(store.episode_ids()[1]).to_pydict()
    for k in range(10, 17):  # records 30..36: the pilot's, with the person's values
        assert t["driver"][k] == int(Driver.LEARNER) and t["target_steer_deg"][k] == t["expert_steer_deg"][k]
    assert math.isnan(t["target_steer_deg"][17])  # record 37 has none to give


def test_a_store_at_10_hz_keeps_the_records_nearest_its_ticks_resized_to_its_size(tmp_path):
    store, summary = _imported(tmp_path / "s", fps=10, width=64, height=48)
    assert summary.resized_from == (80, 60) and summary.frames == 30
    got = [[_record_of(im) for im in store.images(ep, "center")] for ep in store.episode_ids()]
    assert got == [[0, 2, 4, 5, 8, 10, 12, 14, 16, 18, 19], [20, 22, 24, 26, 28, 30, 32, 34, 36, 38, 40, 41],
                   [42, 44, 46, 48, 49, 53, 54]]
    for ep in store.episode_ids():
        t = store.frames(ep).column("timestamp_s").to_numpy()
        ticks = t[0] + np.arange(round((t[-1] - t[0]) * 10) + 1) / 10
        assert np.all(np.diff(t) > 0) and len(t) in (len(ticks), len(ticks) - 1)  # a record per tick, none twice
        assert np.all(np.min(np.abs(t[:, None] - ticks[None]), axis=1) <= 0.05 + 1e-6)
    want = np.asarray(Image.open(TUB / "images" / "22_cam_image_array_.jpg").convert("RGB")
                      .resize((64, 48), Image.Resampling.BILINEAR), dtype=np.int16)
    stored = store.images(store.episode_ids()[1], "center")[1].astype(np.int16)
    assert np.abs(stored - want).max() <= 2  # the store's YUV rounding only


def test_a_tub_slower_than_the_store_is_refused(tmp_path):
    store = EpisodeStore.create(tmp_path / "s", W, H, fps=30)
    with pytest.raises(TubError, match=r"records every 51 ms .* slower than .*30 Hz"):
        import_tub(store, TUB, SubTask.CROSSING)
    assert store.episode_ids() == [] and not list(store.episodes_dir.iterdir())


def test_the_calibration_maps_full_steering_and_throttle(tmp_path, monkeypatch, capsys):
    cal = TubCalibration(steer_deg_per_unit=30.0, max_speed_mps=2.0)
    assert (cal.steer_deg(-1.0), cal.steer_deg(1.0), cal.speed_mps(1.0), cal.speed_mps(-0.5)) == (30.0, -30.0, 2.0, 0.0)
    with pytest.raises(ConfigError, match="--steer-deg-per-unit=0.0"):
        TubCalibration(steer_deg_per_unit=0.0)
    car = tmp_path / "car.toml"
    car.write_text("max_steer_deg = 35.0\nmax_speed_mps = 1.2\n[steering]\nchannel = 0\n[throttle]\nchannel = 1\n")
    code, _, _ = _main(monkeypatch, capsys, "data", "import", str(TUB), str(tmp_path / "s"), "--subtask",
                    "path_following", "--calibration", str(car), "--max-speed-mps", "2.5", "--fps", "20")
    assert code == 0
    store = EpisodeStore.open(tmp_path / "s")
    assert store.meta("ep-000000")["tub"]["settings"]["calibration"] == {"steer_deg_per_unit": 35.0,
                                                                         "max_speed_mps": 2.5}
    t = store.frames("ep-000000").to_pydict()
    first = _catalog()[0]
    assert t["expert_steer_deg"][1] == pytest.approx(-35.0 * _catalog()[1]["user/angle"], abs=1e-4)
    assert t["expert_speed_mps"][0] == pytest.approx(2.5 * first["user/throttle"], abs=1e-6)
    assert set(t["subtask_expert"]) == {int(SubTask.PATH_FOLLOWING)}


def test_importing_again_adds_nothing_and_other_settings_are_refused(at_tub_rate):
    store, summary = at_tub_rate
    again = import_tub(store, TUB, SubTask.CROSSING)
    assert again.already_imported and again.episode_ids == summary.episode_ids
    assert store.episode_ids() == summary.episode_ids
    with pytest.raises(TubError, match="already imported .* with other settings"):
        import_tub(store, TUB, SubTask.CONFRONTING)


def _main(monkeypatch, capsys, *args) -> tuple[int, str, str]:
    """Run the CLI in this process: its exit code, stderr and stdout."""
    from crowdpilot import cli

    monkeypatch.setattr(sys, "argv", ["crowdpilot", *args])
    code = 0
    try:
        cli.main()
    except SystemExit as exc:
        code = int(exc.code or 0)
    captured = capsys.readouterr()
    return code, captured.err, captured.out


def _damaged(tmp_path: Path, kind: str) -> tuple[Path, str]:
    """A copy of the fixture with one thing wrong, and the words its error must say."""
    tub = tmp_path / "tub"
    shutil.copytree(TUB, tub)
    if kind == "no manifest":
        (tub / "manifest.json").unlink()
        return tub, f"{tub / 'manifest.json'}: missing"
    if kind == "truncated catalog line":
        path = tub / "catalog_2.catalog"
        lines = path.read_text().splitlines()
        path.write_text("\n".join(lines[:4] + [lines[4][:60]] + lines[5:]) + "\n")
        return tub, f"{path} line 5: not valid JSON (a catalog record"
    if kind == "missing image":
        (tub / "images" / "44_cam_image_array_.jpg").unlink()
        return tub, f"{tub / 'images' / '44_cam_image_array_.jpg'}: missing (the image of record 44"
    if kind == "angle out of range":
        path = tub / "catalog_1.catalog"
        lines = path.read_text().splitlines()
        lines[0] = json.dumps(json.loads(lines[0]) | {"user/angle": 3.0}, sort_keys=True)
        path.write_text("\n".join(lines) + "\n")
        return tub, f"{path} line 1: user/angle=3.0, outside Donkeycar's -1..1"
    if kind == "unknown mode":
        path = tub / "catalog_0.catalog"
        path.write_text(path.read_text().replace('"user/mode": "user"', '"user/mode": "autopilot"', 1))
        return tub, f"{path} line 1: user/mode='autopilot', not one of user, local_angle, local"
    if kind == "undecodable image":  # found only while writing: earlier episodes are written by then
        (tub / "images" / "54_cam_image_array_.jpg").write_bytes(b"\xff\xd8 not a jpeg")
        return tub, f"{tub / 'images' / '54_cam_image_array_.jpg'}: not a readable image"
    raise AssertionError(kind)


BAD = ("no manifest", "truncated catalog line", "missing image", "angle out of range", "unknown mode",
       "undecodable image")


@pytest.mark.parametrize("kind", BAD)
def test_a_bad_tub_is_one_line_naming_the_file_and_leaves_the_store_as_it_was(tmp_path, monkeypatch, capsys, kind):
    tub, words = _damaged(tmp_path, kind)
    store = EpisodeStore.create(tmp_path / "kept", W, H, fps=20)
    _three_camera_episode(store)  # an existing store with an episode in it
    before = sorted(p.name for p in store.episodes_dir.iterdir())
    code, err, _ = _main(monkeypatch, capsys, "data", "import", str(tub), str(store.root), "--subtask", "crossing")
    assert code == 2 and err.count("\n") == 1 and err.startswith("error: ") and words in err, err
    assert sorted(p.name for p in store.episodes_dir.iterdir()) == before  # no episode, no unfinished folder
    new = tmp_path / "new"
    code, err, _ = _main(monkeypatch, capsys, "data", "import", str(tub), str(new), "--subtask", "crossing")
    assert code == 2 and words in err and not new.exists()  # no empty store left behind


def test_a_deleted_record_needs_only_its_index(tmp_path):
    tub, _ = _damaged(tmp_path, "missing image")
    (tub / "images" / "6_cam_image_array_.jpg").unlink()  # record 6 is deleted: its image may go
    path = tub / "catalog_0.catalog"
    lines = path.read_text().splitlines()
    lines[7] = json.dumps({"_index": 7, "user/angle": "junk"})  # and record 7's values may be junk
    path.write_text("\n".join(lines) + "\n")
    (tub / "images" / "44_cam_image_array_.jpg").write_bytes((TUB / "images" / "44_cam_image_array_.jpg").read_bytes())
    read = read_tub(tub)
    assert (len(read.records), read.deleted) == (51, 5) and read.sha256 != read_tub(TUB).sha256


def test_a_bad_subtask_or_format_is_one_line(tmp_path, monkeypatch, capsys):
    code, err, _ = _main(monkeypatch, capsys, "data", "import", str(TUB), str(tmp_path / "s"), "--subtask", "parking")
    assert code == 2 and "--subtask 'parking': one of path_following, confronting" in err
    code, err, _ = _main(monkeypatch, capsys, "data", "import", str(TUB), str(tmp_path / "s"), "--subtask", "crossing",
                      "--format", "rosbag")
    assert code == 2 and "--format 'rosbag': 'donkeycar'" in err
    assert not (tmp_path / "s").exists()
    EpisodeStore.create(tmp_path / "s", W, H, fps=10)
    code, err, _ = _main(monkeypatch, capsys, "data", "import", str(TUB), str(tmp_path / "s"), "--subtask", "crossing",
                         "--fps", "20")
    assert code == 2 and "--fps 20: " in err and "holds fps 10" in err


def test_the_command_says_what_it_did(tmp_path, monkeypatch, capsys):
    code, _, out = _main(monkeypatch, capsys, "data", "import", str(TUB), str(tmp_path / "s"), "--subtask", "crossing",
                         "--width", "64", "--height", "48")
    assert code == 0
    said = " ".join(out.split())
    assert said.startswith("3 episodes (ep-000000..ep-000002), 30 frames at 10 Hz from 51 records (~20 Hz; 5 deleted "
                           "records skipped); 4 pilot frames, 1 takeover(s); centre view only; images resized from "
                           "80x60 to 64x48; in "), said
    code, _, out = _main(monkeypatch, capsys, "data", "import", str(TUB), str(tmp_path / "s"), "--subtask", "crossing")
    assert code == 0 and "already imported" in out and "nothing new" in out
    code, _, out = _main(monkeypatch, capsys, "data", "info", str(tmp_path / "s"))
    assert code == 0 and "(3 episodes of the centre view only)" in " ".join(out.split()) and "donkeycar" in out
    store = EpisodeStore.open(tmp_path / "s")
    assert (store.info["width"], store.info["height"], store.info["fps"]) == (64, 48, 10)
    assert len(store.episode_ids()) == 3


# -- training on imported episodes -----------------------------------------------------------------
# training at 32x24, a quarter of the cost of 64x48 (as tests/learning/test_bc.py)
CFG = PolicyConfig(image_height=24, image_width=32, crop_top=4, hidden=32, freeze_until="layer1", dropout=0.0)


def _three_camera_episode(store: EpisodeStore, n: int = 6) -> None:
    """A simulator-like episode beside the imported ones: three views, steering 10 degrees."""
    v, u = np.mgrid[0:store.info["height"], 0:store.info["width"]]
    with store.writer(source="expert", scenario="crossing", seed=0, iteration=0) as w:
        for k in range(n):
            img = np.stack([(u * 3 + k) % 256, (v * 4) % 256, np.full_like(u, 90)], -1).astype(np.uint8)
            w.add(Frame(timestamp_s=0.1 * k, speed_mps=1.0, expert_steer_deg=10.0, expert_speed_mps=1.0,
                        subtask_expert=int(SubTask.CROSSING)), {"left": img, "center": img, "right": img})
        w.commit()


def test_imported_episodes_train_on_the_centre_view_only_and_flip(tmp_path):
    store, summary = _imported(tmp_path / "s", fps=10, width=32, height=24)
    model = new_policy(CFG, seed=0)
    augment = AugmentConfig(side_cameras=True, flip=True, flip_noise_deg=0.0)
    samples = cache_samples(store, store.episode_ids(), model, augment, bf16=False)
    # one centre sample and its mirror per frame: no side-camera sample for want of side views
    assert len(samples) == 2 * summary.frames
    steer = samples.steer_deg.numpy()
    labels = np.concatenate([x for ep in store.episode_ids()
                             for t in [store.frames(ep).column("target_steer_deg").to_numpy()] for x in (t, -t)])
    np.testing.assert_allclose(steer, labels.astype(np.float32), atol=1e-5)  # no recovery correction added
    assert int(np.isnan(steer).sum()) == 2 * summary.learner_frames  # the pilot's frames teach mu* only
    # beside a three-camera episode, that one gives six samples a frame and the imported ones still two
    _three_camera_episode(store)
    mixed = cache_samples(store, store.episode_ids(), model, augment, bf16=False)
    assert len(mixed) == 2 * summary.frames + 6 * 6
    side = mixed.steer_deg[2 * summary.frames:].numpy()
    assert sorted(set(np.round(np.abs(side), 3))) != [10.0]  # the side views carry their corrections
    rows = train_bc(model, mixed, tmp_path / "p.pt", TrainConfig(epochs=1, batch_size=32, bf16=False))  # 3 steps
    assert len(rows) == 1 and all(math.isfinite(r["meta_ce"]) and math.isfinite(r["action_ce"]) for r in rows)
    loaded, _ = load_checkpoint(tmp_path / "p.pt")
    with torch.no_grad():
        out = loaded(torch.from_numpy(store.images("ep-000000", "center")[:2]))
    assert all(torch.isfinite(o).all() for o in out)


def test_a_store_of_imported_episodes_exports_its_centre_view_and_a_mixed_one_is_refused(tmp_path):
    store, summary = _imported(tmp_path / "s")
    out = export_lerobot(store, tmp_path / "lerobot")
    info = json.loads((out.root / "meta" / "info.json").read_text())
    assert [k for k in info["features"] if k.startswith("observation.images.")] == ["observation.images.center"]
    assert info["total_frames"] == summary.frames
    _three_camera_episode(store)
    with pytest.raises(StoreError, match="episode ep-000003: holds the cameras left, center, right"):
        export_lerobot(store, tmp_path / "mixed")
    assert not (tmp_path / "mixed").exists()


def test_imported_episodes_are_demonstrations_that_dagger_fine_tunes_on(at_tub_rate):
    from crowdpilot.learning.aggregate import demonstration_stats, training_episodes

    store, _ = at_tub_rate
    imported = store.episode_ids()
    assert imported and training_episodes(store, "lfi", 2) == imported
    assert demonstration_stats(store)["episodes"] == len(imported)
