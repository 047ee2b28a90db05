"""The bad-input table: a user mistake on the command line, in a config or in a region file exits 2
with one line naming the culprit, and writes nothing (issue 28)."""

import os
import sys

import pytest

EVAL = ("rollout", "missing.pt")  # checked before the checkpoint is read

# (how the input is given, the input, the words the one line must hold)
CASES = [
    # command-line options
    ("argv", (*EVAL, "--episodes", "0"), "--episodes 0: must be at least 1"),
    ("argv", (*EVAL, "--episodes", "-2"), "--episodes -2: must be at least 1"),
    ("argv", (*EVAL, "--scenarios", " , "), "--scenarios ' , ': name at least one"),
    ("argv", (*EVAL, "--splits", ""), "--splits '': name at least one"),
    ("argv", ("sim", "--seed", "-3"), "--seed -3: a seed is a non-negative integer"),
    ("argv", ("tour", "--seed", "-1"), "--seed -1: a seed is a non-negative integer"),
    ("argv", ("collect", "--out", "{tmp}/store", "--seed", "-1"), "--seed -1: a seed is a non-negative integer"),
    ("argv", ("collect", "--out", "{tmp}/store", "--noise-rate", "inf"), "--noise-rate inf: expected a finite"),
    ("argv", ("collect", "--out", "{tmp}/store", "--noise-rate", "nan"), "--noise-rate nan: expected a finite"),
    ("argv", ("collect", "--out", "{tmp}/store", "--scenarios", ","), "--scenarios ',': name at least one"),
    ("argv", ("collect", "--out", "{tmp}/store", "--regions", ""), "--regions '': name at least one"),
    ("argv", ("train", "{tmp}/store", "--out", "{tmp}/p.pt", "--seed", "-4"), "--seed -4: a seed is a non-negative"),
    ("argv", ("pretrain", "{tmp}/w.pth", "--seed", "-1"), "--seed -1: a seed is a non-negative integer"),
    ("argv", ("evaluate", "{tmp}/run", "--oracle-subtask"), "--oracle-subtask: a diagnostic of the validation roads"),
    ("argv", ("collect", "--out", "{tmp}/store", "--episodes", "1000000000000"), "--episodes 1000000000000: within"),
    # `crowdpilot demo --config FILE`: refused before the run folder is made
    ("config", "demo_episodes = 100000000000000000000000", "demo_episodes=100000000000000000000000: within 1..1,0"),
    ("config", "seed = -1", "seed=-1: a seed is a non-negative integer"),
    ("config", "[dagger]\nseed = -5", "dagger.seed=-5: a seed is a non-negative integer"),
    ("config", "[bc]\nseed = -1", "bc.seed=-1: a seed is a non-negative integer"),
    ("config", "[evaluation]\nlayout_seed = -7", "evaluation.layout_seed=-7: a seed is a non-negative integer"),
    ("config", "[demo_noise]\nrate_per_s = inf", "demo_noise.rate_per_s=inf: expected a finite number"),
    ("config", "[demo_noise]\nrate_per_s = nan", "demo_noise.rate_per_s=nan: expected a finite number"),
    ("config", "[dagger]\nseconds_per_iteration = inf", "dagger.seconds_per_iteration=inf: expected a finite"),
    ("config", "demo_regions = []", "demo_regions: no region given"),
    ("config", "[dagger]\nregions = []", "dagger.regions: no region given"),
    ("config", "[evaluation]\nroads = []", "evaluation.roads: no region given"),
    ("config", "[evaluation]\nscenarios = []", "evaluation.scenarios=(): at least one scenario"),
    ("config", "demo_scenarios = []", "demo_scenarios=(): name at least one scenario"),
    ("config", "[policy]\nbackbone = \"resnet9000\"", "policy.backbone='resnet9000': not a torchvision"),
    ("config", "[policy]\nweights = \"missing.pth\"", "policy.weights='missing.pth': no such file"),
    ("config", "[policy]\nfreeze_until = \"layer3\"", "policy.weights='campus': none shipped for resnet18 up to"),
    ("config", "[dagger]\nscenarios = []", "dagger.scenarios=(): name at least one scenario"),
    # a region file in $CROWDPILOT_REGIONS, read by `crowdpilot regions`
    ("region", "[layout]\ntree_spacing_m = inf", "layout.tree_spacing_m=inf: expected a finite number"),
    ("region", "[layout]\ntree_spacing_m = nan", "layout.tree_spacing_m=nan: expected a finite number"),
    ("region", "[lighting]\nazimuth_deg = inf", "lighting.azimuth_deg=inf: expected a finite number"),
    ("region", "[lighting]\nazimuth_deg = -nan", "lighting.azimuth_deg=nan: expected a finite number"),
    # wording (item 12): a place said once, a missing field named, an option named as the user gave it
    ("region", "[layout]\nsurface = \"lava\"", "odd-1.toml: layout.surface='lava': one of footpath, street"),
    ("region", "[lighting]\nelevation_deg = 1", "odd-1.toml: lighting.elevation_deg=1.0: within 5..90"),
    ("region-file", "[layout]\ntree_spacing_m = 3", "odd-1.toml: no 'split' field (it has no default)"),
    ("config", "[bc]\nweight_decay = -1", "bad.toml: bc.weight_decay=-1.0: must not be negative"),
    ("config", "[dagger.train]\nweight_decay = -1", "bad.toml: dagger.train.weight_decay=-1.0: must not be"),
    ("config", "[policy]\nhidden = -1", "bad.toml: policy.hidden=-1: must be positive"),
    ("config", "foo = 1", "bad.toml: unknown field 'foo' (known: augment,"),
    ("argv", ("sim", "--pedestrians", "50"), "--pedestrians 50: within 0..20"),
    ("argv", ("collect", "--out", "{tmp}/store", "--pedestrians", "-1"), "--pedestrians -1: within 0..20"),
    ("argv", (*EVAL, "--pedestrians", "21"), "--pedestrians 21: within 0..20"),
    ("argv", ("dagger", "{tmp}/store", "--init", "p.pt", "--out", "{tmp}/d", "--pedestrians", "99"),
     "--pedestrians 99: within 0..20"),
]


def _main(monkeypatch, capsys, *args) -> tuple[int, str]:
    """Run the CLI in this process: its exit code and stderr."""
    from crowdpilot import cli

    monkeypatch.setattr(sys, "argv", ["crowdpilot", *args])
    with pytest.raises(SystemExit) as exc:
        cli.main()
    return exc.value.code, capsys.readouterr().err


@pytest.mark.parametrize("kind, given, words", CASES, ids=[f"{c[0]}:{c[1]!r}"[:60] for c in CASES])
def test_a_user_mistake_is_one_line_naming_it_and_exit_2(tmp_path, monkeypatch, capsys, kind, given, words):
    monkeypatch.chdir(tmp_path)
    if kind == "argv":
        args = [a.replace("{tmp}", str(tmp_path)) for a in given]
    elif kind == "config":
        (tmp_path / "bad.toml").write_text(given + "\n")
        args = ["demo", str(tmp_path / "run"), "--config", str(tmp_path / "bad.toml")]
    else:
        regions = tmp_path / "regions"
        regions.mkdir()
        (regions / "odd-1.toml").write_text(('split = "train"\n' if kind == "region" else "") + given + "\n")
        monkeypatch.setenv("CROWDPILOT_REGIONS", str(regions))
        args = ["regions"]
    before = sorted(p.name for p in tmp_path.iterdir())
    code, stderr = _main(monkeypatch, capsys, *args)
    assert code == 2, stderr
    assert stderr.startswith("error: ") and words in stderr, stderr
    assert len(stderr.strip().splitlines()) == 1 and "Traceback" not in stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # no store, run folder or file made


# -- stores and checkpoints: the input is made by a setup ------------------------------------------------------


def _store(tmp):
    from helpers import small_store

    return small_store(tmp / "store")


def _flipped(name):
    def setup(tmp):
        from helpers import flip_byte

        flip_byte(_store(tmp).episodes_dir / "ep-000001" / name)
    return setup


def _meta(edit):
    """A store whose second episode's meta.json is ``edit``ed (a function of its parsed content, or bytes)."""
    def setup(tmp):
        import json

        path = _store(tmp).episodes_dir / "ep-000001" / "meta.json"
        path.write_bytes(edit if isinstance(edit, bytes) else json.dumps(edit(json.loads(path.read_text()))).encode())
    return setup


def _store_json(body):
    def setup(tmp):
        import json

        (_store(tmp).root / "store.json").write_text(json.dumps(body))
    return setup


def _no_episodes_folder(tmp):
    import shutil

    shutil.rmtree(_store(tmp).episodes_dir)


def _older_store(tmp):
    from helpers import as_written_before_seals

    as_written_before_seals(_store(tmp).root)


def _checkpoint(tmp, size=(32, 24)):
    from crowdpilot.policy.checkpoint import save_checkpoint
    from crowdpilot.policy.model import HierarchicalPolicy, PolicyConfig

    cfg = PolicyConfig(image_width=size[0], image_height=size[1], crop_top=4, hidden=16, weights=None)
    save_checkpoint(tmp / "p.pt", HierarchicalPolicy(cfg))


def _store_and_checkpoint(size):
    def setup(tmp):
        _store(tmp)
        _checkpoint(tmp, size)
    return setup


def _collected(tmp):
    """A store holding the demonstration `crowdpilot collect --scenarios crossing --regions train-1` records
    first (its meta.json as collect writes it), so a resume is checked without driving."""
    import dataclasses
    import json

    import numpy as np

    from crowdpilot.data.store import EpisodeStore, Frame
    from crowdpilot.sim.world import WorldConfig

    store = EpisodeStore.create(tmp / "store", 32, 24)
    world = json.loads(json.dumps(dataclasses.asdict(WorldConfig())))
    img = np.zeros((24, 32, 3), np.uint8)
    with store.writer(source="expert", iteration=0, scenario="crossing", seed=0, regions=["train-1"], world=world) as w:
        w.add(Frame(timestamp_s=0.0, speed_mps=0.0), {"left": img, "center": img, "right": img})
        w.commit(region="train-1", outcome="success", metrics={})


def _folder(tmp):
    (tmp / "ck").mkdir()


RESUME = ("collect", "--out", "{tmp}/store", "--episodes", "1", "--scenarios", "crossing", "--width", "32",
          "--height", "24")
# (what is wrong, its setup, the command, the exit code, the words of the line: stderr's one line for
# exit 2, a line of stdout for 0)
FILE_CASES = [
    # item 1: nothing corrupt is trained on
    ("flipped byte in frames.parquet", _flipped("frames.parquet"), ("train", "{tmp}/store", "--out", "{tmp}/p.pt"),
     2, "ep-000001/frames.parquet: contents changed since written (SHA-256); episode ep-000001 is corrupt"),
    ("flipped byte in an MP4", _flipped("left.mp4"), ("train", "{tmp}/store", "--out", "{tmp}/p.pt"),
     2, "ep-000001/left.mp4: contents changed since written (SHA-256); episode ep-000001 is corrupt"),
    ("flipped byte, data info", _flipped("center.mp4"), ("data", "info", "{tmp}/store"), 2,
     "episode ep-000001 is corrupt"),
    ("flipped byte, skipped on request", _flipped("center.mp4"), ("data", "info", "{tmp}/store", "--skip-corrupt"),
     0, "skipped: "),
    ("flipped byte, export", _flipped("right.mp4"), ("data", "export", "{tmp}/store", "{tmp}/lerobot"), 2,
     "episode ep-000001 is corrupt"),
    # item 2: an export never overwrites its checkpoint
    ("export onto its checkpoint", _checkpoint, ("export", "{tmp}/p.pt", "--out", "{tmp}/p.pt"), 2,
     "is the input"),
    # item 3: the output is checked before training
    ("train --out in a missing folder", _store, ("train", "{tmp}/store", "--out", "{tmp}/nowhere/p.pt"), 2,
     "folder {tmp}/nowhere does not exist"),
    # item 7: a resume in another setting is refused, naming the field
    ("resume with other regions", _collected, (*RESUME, "--regions", "train-2"), 2,
     "was collected in another setting (regions: ['train-1'] there, ['train-2'] now)"),
    ("resume with other pedestrians", _collected, (*RESUME, "--regions", "train-1", "--pedestrians", "3"), 2,
     "world.scenario.n_background: 12 there, 3 now"),
    # item 9: a warm start of another image size
    ("dagger --init of another size", _store_and_checkpoint((64, 48)),
     ("dagger", "{tmp}/store", "--init", "{tmp}/p.pt", "--out", "{tmp}/d"), 2,
     "p.pt: a policy of 64x48 images, and the store {tmp}/store holds 32x24"),
    # item 10: malformed metadata is a corrupt episode or a damaged store, never a traceback
    ("empty meta.json", _meta(b""), ("data", "info", "{tmp}/store"), 2,
     "ep-000001/meta.json: not valid JSON"),
    ("meta.json of the wrong type", _meta(lambda m: [m]), ("data", "info", "{tmp}/store", "--skip-corrupt"), 0,
     "ep-000001/meta.json: holds a list, not an object; episode ep-000001 is corrupt"),
    ("empty files table", _meta(lambda m: {**m, "files": {}}), ("data", "info", "{tmp}/store"), 2,
     "no entry for frames.parquet in its files table; episode ep-000001 is corrupt"),
    ("store.json of the wrong type", _store_json([1]), ("data", "info", "{tmp}/store"), 2,
     "store.json: holds a list, not an object"),
    ("store without episodes/", _no_episodes_folder, ("data", "info", "{tmp}/store"), 2,
     "no episodes/ folder beside store.json; the store is damaged"),
    # item 12: an older store's non-standard JSON (Infinity) is read as written; a folder is no checkpoint
    ("Infinity in an older meta.json", _older_store, ("data", "info", "{tmp}/store"), 0, "2 episodes, 12 frames"),
    ("a folder as the checkpoint", _folder, ("rollout", "{tmp}/ck"), 2, "ck: is a folder, not a checkpoint file"),
    ("a folder to export", _folder, ("export", "{tmp}/ck", "--out", "{tmp}/p.onnx"), 2,
     "ck: is a folder, not a checkpoint file"),
]


def _snapshot(root):
    """Every file under ``root`` with its size and mtime, but the store's cache and lock files."""
    skip = {".sha256-cache.json", ".lock", ".collection.lock"}
    return {str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns) if p.is_file() else "folder"
            for p in root.rglob("*") if p.name not in skip}


@pytest.mark.parametrize("name, setup, command, code, words", FILE_CASES, ids=[c[0] for c in FILE_CASES])
def test_a_damaged_store_or_checkpoint_is_one_line_naming_it(tmp_path, monkeypatch, capsys, name, setup, command,
                                                             code, words):
    from crowdpilot import cli

    monkeypatch.chdir(tmp_path)
    setup(tmp_path)
    args = [a.replace("{tmp}", str(tmp_path)) for a in command]
    words = words.replace("{tmp}", str(tmp_path))
    before = _snapshot(tmp_path)
    monkeypatch.setattr(sys, "argv", ["crowdpilot", *args])
    with pytest.raises(SystemExit) as exc:
        cli.main()
    out, stderr = capsys.readouterr()
    assert (exc.value.code or 0) == code, stderr
    if code == 0:
        assert words in " ".join(out.split()), out  # the console wraps long lines
        assert "Traceback" not in stderr and "error" not in stderr, stderr
    else:  # (a progress display that was live leaves a blank line before it)
        assert stderr.strip().startswith("error: ") and words in stderr, stderr
        assert len(stderr.strip().splitlines()) == 1 and "Traceback" not in stderr
    assert _snapshot(tmp_path) == before  # nothing written, nothing removed


def test_imagenet_weights_without_a_network_are_one_line_naming_the_url(tmp_path, monkeypatch, capsys):
    """Item 11: `--weights imagenet` with no network (none here, and none a test may count on)."""
    import urllib.error

    import torch.hub

    def offline(*args, **kwargs):
        raise urllib.error.URLError(OSError(-2, "Name or service not known"))

    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))  # nothing cached
    monkeypatch.setattr(torch.hub, "urlopen", offline)
    _store(tmp_path)
    code, stderr = _main(monkeypatch, capsys, "train", str(tmp_path / "store"), "--out", str(tmp_path / "p.pt"),
                         "--weights", "imagenet")
    assert code == 2 and len(stderr.strip().splitlines()) == 1 and "Traceback" not in stderr, stderr
    assert stderr.startswith("error: policy.weights='imagenet': https://download.pytorch.org/models/resnet18-")
    assert "could not be fetched ([Errno -2] Name or service not known)" in stderr
    assert not (tmp_path / "p.pt").exists()


def test_operating_system_errors_are_one_line_naming_the_path(tmp_path, monkeypatch, capsys):
    """Item 11: a file where a folder must be, a file where a store must be, a config that is not UTF-8."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "afile").write_text("x")
    (tmp_path / "binary.toml").write_bytes(b"\xff\xfe\x00seed = 1\n")
    cases = [(("collect", "--out", str(tmp_path / "afile" / "store"), "--episodes", "1"), "afile"),
             (("demo", str(tmp_path / "run"), "--config", str(tmp_path / "binary.toml")), "not a UTF-8 text file"),
             (("data", "info", str(tmp_path / "afile")), "afile")]
    for args, words in cases:
        code, stderr = _main(monkeypatch, capsys, *args)
        assert code == 2, (args, stderr)
        assert stderr.startswith("error: ") and words in stderr, (args, stderr)
        assert len(stderr.strip().splitlines()) == 1 and "Traceback" not in stderr, stderr


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes anywhere: no permission to deny")
def test_a_place_without_permission_is_one_line(tmp_path, monkeypatch, capsys):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        code, stderr = _main(monkeypatch, capsys, "collect", "--out", str(locked / "store"), "--episodes", "1")
    finally:
        locked.chmod(0o700)
    assert code == 2 and stderr.startswith("error: ") and "Permission denied" in stderr, stderr
    assert len(stderr.strip().splitlines()) == 1 and "Traceback" not in stderr


def test_a_collection_that_fails_at_once_leaves_no_empty_store(tmp_path, monkeypatch, capsys):
    """Item 12: the store a failed `collect` made is removed when it holds nothing; one that held
    episodes before is left as it was."""
    import crowdpilot.data.collect as collect
    from crowdpilot.errors import CrowdpilotError

    def fail(*args, **kwargs):
        raise CrowdpilotError("the workers could not start")

    monkeypatch.setattr(collect, "collect_expert", fail)
    code, stderr = _main(monkeypatch, capsys, "collect", "--out", str(tmp_path / "store"), "--episodes", "1")
    assert code == 2 and "the workers could not start" in stderr
    assert not (tmp_path / "store").exists()
    from helpers import small_store

    kept = small_store(tmp_path / "kept")
    code, _ = _main(monkeypatch, capsys, "collect", "--out", str(kept.root), "--episodes", "1",
                    "--width", "32", "--height", "24")
    assert code == 2 and len(kept.episode_ids()) == 2  # a store that was there stays
