"""The bad-input table: a user mistake on the command line, in a config or in a region file exits 2
with one line naming the culprit, and writes nothing (issue 28)."""

import os
import sys

import pytest

EVAL = ("eval", "missing.pt")  # checked before the checkpoint is read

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
        (regions / "odd-1.toml").write_text('split = "train"\n' + given + "\n")
        monkeypatch.setenv("CROWDPILOT_REGIONS", str(regions))
        args = ["regions"]
    before = sorted(p.name for p in tmp_path.iterdir())
    code, stderr = _main(monkeypatch, capsys, *args)
    assert code == 2, stderr
    assert stderr.startswith("error: ") and words in stderr, stderr
    assert len(stderr.strip().splitlines()) == 1 and "Traceback" not in stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # no store, run folder or file made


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
