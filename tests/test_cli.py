import subprocess
import sys

import av
import pytest


def _cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "crowdpilot.cli", *args], capture_output=True, text=True,
                          timeout=600, cwd=cwd)


def test_sim_writes_a_video_and_prints_metrics(tmp_path):
    out = tmp_path / "episode.mp4"
    res = _cli("sim", "--scenario", "crossing", "--region", "test-1", "--seed", "3", "--out", str(out),
               "--width", "64", "--height", "48", "--pedestrians", "4")
    assert res.returncode == 0, res.stderr
    assert "success" in res.stdout and "min_surface_distance_m" in res.stdout
    with av.open(str(out)) as container:
        stream = container.streams.video[0]
        frames = sum(1 for _ in container.decode(video=0))
        assert stream.codec_context.name == "h264"
        assert stream.width == 768 and stream.height % 2 == 0
    assert frames > 100  # one per control step, at 10 Hz


@pytest.mark.parametrize("args, message", [
    (("sim", "--scenario", "crossin"), "error: unknown scenario 'crossin'"),
    (("sim", "--region", "nowhere"), "error: unknown region 'nowhere'"),
    (("sim", "--width", "0"), "error: camera.width=0"),
    (("sim", "--pedestrians", "50"), "error: --pedestrians 50: within 0..20"),
    (("sim", "--out", "video.avi"), "error: --out video.avi"),
])
def test_bad_input_is_one_line_and_exit_2(args, message):
    res = _cli(*args)
    assert res.returncode == 2
    assert res.stderr.strip().startswith(message)
    assert len(res.stderr.strip().splitlines()) == 1
    assert "Traceback" not in res.stderr


def test_regions_lists_both_splits():
    res = _cli("regions")
    assert res.returncode == 0
    assert "train-1" in res.stdout and "test-4" in res.stdout


def test_export_refuses_to_overwrite_its_checkpoint_or_a_folder(tmp_path, monkeypatch, capsys):
    from crowdpilot.policy.checkpoint import save_checkpoint
    from crowdpilot.policy.model import HierarchicalPolicy, PolicyConfig

    ckpt = save_checkpoint(tmp_path / "p.pt", HierarchicalPolicy(PolicyConfig(image_height=24, image_width=32,
                                                                              crop_top=4, hidden=16)))
    before = ckpt.read_bytes()
    (tmp_path / "folder").mkdir()
    (tmp_path / "link.pt").symlink_to(ckpt)
    for out, message in ((ckpt, f"error: --out {ckpt}: is the input {ckpt} itself"),
                         (tmp_path / "link.pt", "itself; write to another file"),
                         (tmp_path / "folder", f"error: --out {tmp_path / 'folder'}: is a folder")):
        # in this process (a torch start-up a refusal; the exit status of a process: the tests above)
        code, stderr = _main(monkeypatch, capsys, "export", str(ckpt), "--out", str(out))
        assert code == 2 and message in stderr, stderr
        assert len(stderr.strip().splitlines()) == 1 and "Traceback" not in stderr
    assert ckpt.read_bytes() == before and list((tmp_path / "folder").iterdir()) == []


def _main(monkeypatch, capsys, *args) -> tuple[int, str]:
    """Run the CLI in this process (so tests can patch what it calls): its exit code and stderr."""
    from crowdpilot import cli

    monkeypatch.setattr(sys, "argv", ["crowdpilot", *args])
    with pytest.raises(SystemExit) as exc:
        cli.main()
    return exc.value.code, capsys.readouterr().err


@pytest.mark.parametrize("case", ["missing folder", "file as folder", "read-only", "a folder", "log a folder"])
def test_train_refuses_an_unwritable_out_before_it_trains(tmp_path, monkeypatch, capsys, case):
    import errno
    import os
    import tempfile

    from helpers import small_store

    from crowdpilot.learning import bc, dataset

    store = small_store(tmp_path / "s", episodes=1, frames=2)

    def started(*args, **kwargs):
        raise AssertionError("training started")

    monkeypatch.setattr(bc, "train_bc", started)
    monkeypatch.setattr(dataset, "cache_samples", started)
    (tmp_path / "file").write_text("")
    (tmp_path / "dir").mkdir()
    out, words = {"missing folder": (tmp_path / "nowhere" / "p.pt", f"folder {tmp_path / 'nowhere'} does not exist"),
                  "file as folder": (tmp_path / "file" / "p.pt", f"{tmp_path / 'file'} is not a folder"),
                  "read-only": (tmp_path / "p.pt", f"cannot write in {tmp_path} (Read-only file system)"),
                  "a folder": (tmp_path / "dir", "is a folder; give a file name"),
                  "log a folder": (tmp_path / "q.pt", "is a folder; give a file name")}[case]
    if case == "read-only":  # root writes through permission bits, so the file system's refusal is stood in for
        def read_only(*args, **kwargs):
            raise OSError(errno.EROFS, os.strerror(errno.EROFS))

        monkeypatch.setattr(tempfile, "NamedTemporaryFile", read_only)
    if case == "log a folder":
        (tmp_path / "q.pt.csv").mkdir()
    code, stderr = _main(monkeypatch, capsys, "train", str(store.root), "--out", str(out), "--epochs", "1")
    assert code == 2, stderr
    assert len(stderr.strip().splitlines()) == 1 and words in stderr and "Traceback" not in stderr
    named = tmp_path / "q.pt.csv" if case == "log a folder" else out
    assert stderr.startswith(f"error: --out{' log' if case == 'log a folder' else ''} {named}: ")


def test_collect_and_train_default_to_the_experiments_settings(tmp_path, monkeypatch, capsys):
    import dataclasses

    from helpers import small_store

    from crowdpilot.data import collect
    from crowdpilot.experiment import ExperimentConfig
    from crowdpilot.learning import bc, dataset

    exp = ExperimentConfig()
    seen = {}

    def collected(store, scenarios, regions, episodes, seed, world, rig, **kwargs):
        seen["collect"] = (rig.width, rig.height, tuple(s.value for s in scenarios), episodes, seed, world)
        return []

    monkeypatch.setattr(collect, "collect_expert", collected)
    code, stderr = _main(monkeypatch, capsys, "collect", "--out", str(tmp_path / "new"))
    assert code == 0, stderr
    assert seen["collect"] == (exp.policy.image_width, exp.policy.image_height, exp.demo_scenarios,
                               exp.demo_episodes, exp.seed, exp.world)

    def cached(store, episodes, model, augment, **kwargs):
        seen["augment"] = augment
        return list(range(6))  # six samples, as far as the command counts them

    def trained(model, samples, out, cfg, fingerprint, **kwargs):
        seen["train"] = (model.cfg, cfg)
        return [{"epoch": 1}]

    monkeypatch.setattr(dataset, "cache_samples", cached)
    monkeypatch.setattr(bc, "train_bc", trained)
    store = small_store(tmp_path / "s")
    code, stderr = _main(monkeypatch, capsys, "train", str(store.root), "--out", str(tmp_path / "p.pt"))
    assert code == 0, stderr
    policy, train = seen["train"]
    assert policy == dataclasses.replace(exp.policy, image_width=32, image_height=24, crop_top=4)  # the campus stem
    assert train == exp.bc and seen["augment"] == exp.augment  # lighting augmentation on


def test_the_old_name_of_rollout_still_works_and_says_so(monkeypatch, capsys):
    code, stderr = _main(monkeypatch, capsys, "eval", "missing.pt", "--episodes", "0")
    assert code == 2
    assert stderr.splitlines() == ["note: `crowdpilot eval` is now `crowdpilot rollout` (the old name goes in a later "
                                   "release)", "error: --episodes 0: must be at least 1"]
