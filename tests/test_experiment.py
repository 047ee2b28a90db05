"""`crowdpilot demo` end to end at a tiny size, its resumption, and the one-line errors of bad input."""

import json
import shutil
import subprocess
import sys

import pytest
from helpers import run_main

# module-scoped fixtures: this module's tests share one worker (pyproject: --dist loadgroup)
pytestmark = pytest.mark.xdist_group("test_experiment")

TINY = """
demo_episodes = 2
demo_scenarios = ["path_following", "crossing"]
pedestrians = 2

[policy]
image_width = 64
image_height = 48
crop_top = 8
hidden = 16

[augment]
side_cameras = false
flip = false

[bc]
epochs = 1
samples_per_epoch = 128
batch_size = 64

[dagger]
iterations = 2
episodes_per_iteration = 2
seconds_per_iteration = 8.0
scenarios = ["path_following", "crossing"]

[dagger.train]
epochs = 1
samples_per_epoch = 128
batch_size = 64

[evaluation]
attempts = 1
roads = ["test-1", "test-2"]
scenarios = ["crossing", "path_following"]

[validation]
attempts = 1
roads = ["train-1"]
scenarios = ["crossing"]
"""


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "crowdpilot.cli", *args], capture_output=True, text=True,
                          timeout=900)


def _one_line_error(res, *fragments):
    """Exit 2 and one error line (after whatever progress was logged), naming every fragment."""
    assert res.returncode == 2, res.stderr
    errors = [line for line in res.stderr.strip().splitlines() if line.startswith("error: ")]
    assert len(errors) == 1 and res.stderr.strip().endswith(errors[0]) and "Traceback" not in res.stderr, res.stderr
    for f in fragments:
        assert f in errors[0], errors[0]


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("demo")
    (root / "tiny.toml").write_text(TINY)
    # the demo as the console script runs it, in its own process (the commands after it run in this one);
    # one worker: the stages run in that process (the pools are tested on their own), a quarter less CPU
    res = _cli("demo", str(root / "run"), "--config", str(root / "tiny.toml"), "--workers", "1")
    assert res.returncode == 0, res.stderr[-3000:]
    return root, res


def test_the_demo_runs_every_stage_and_writes_the_report(tiny_run):
    root, res = tiny_run
    run = root / "run"
    info = json.loads((run / "run.json").read_text())
    assert info["format_version"] == 1 and info["config"]["dagger"]["iterations"] == 2
    assert [s for s, v in info["stages"].items() if v["done"]] == ["collect", "bc", "dagger", "evaluate", "report"]
    assert {"torch", "mujoco", "python", "crowdpilot"} <= set(info["versions"])
    assert all((run / "dagger" / f"policy-00{i}.pt").exists() for i in range(3))
    evaluation = json.loads((run / "evaluation.json").read_text())
    assert evaluation["policies"] == ["policy-000", "policy-001", "policy-002"]
    assert len(evaluation["attempts"]) == 3 * 2 * 2 * 1  # policies x roads x scenarios x attempts
    assert {a["road"] for a in evaluation["attempts"]} == {"test-1", "test-2"}
    growth = json.loads((run / "growth.json").read_text())["iterations"]
    assert [g["iteration"] for g in growth] == [0, 1, 2]
    assert growth[0]["d_h"] == growth[0]["expert_labelled_frames"] > 0  # the demonstrations
    assert all(g["d_h"] >= p["d_h"] for p, g in zip(growth, growth[1:], strict=False))
    stats = json.loads((run / "dagger" / "iterations.json").read_text())["iterations"]
    assert [s["frames_driven"] for s in stats] == [80, 80]  # 8 s of driving per iteration at 10 Hz
    # the ceiling: the expert drove the very same attempts (roads, scenarios, seeds)
    expert = json.loads((run / "expert" / "evaluation.json").read_text())
    assert expert["policies"] == ["expert"]
    key = lambda a: (a["road"], a["scenario"], a["attempt"], a["seed"])  # noqa: E731
    assert sorted(map(key, expert["attempts"])) == sorted(key(a) for a in evaluation["attempts"]
                                                          if a["policy"] == "policy-000")
    assert all(a["interventions"] == 0 for a in expert["attempts"])  # nobody takes over from the expert
    html = (run / "report" / "report.html").read_text()
    assert html.count("data:image/png;base64,") >= 3 and "<video" in html
    assert "The expert through the same protocol" in html
    assert (run / "report" / "report.md").exists()
    assert "report.html" in res.stdout and "policy-002" in res.stdout


def test_every_policy_meets_the_same_learner_frames_and_the_driving_policy_matches_d_h(tiny_run):
    from crowdpilot.data.store import EpisodeStore
    from crowdpilot.experiment import META_EVERY

    run = tiny_run[0] / "run"
    meta = json.loads((run / "growth.json").read_text())["meta_mistakes"]
    assert meta["every"] == META_EVERY == 2 and set(meta["mistakes"]) == {"policy-000", "policy-001", "policy-002"}
    store = EpisodeStore.open(run / "data")
    frames, disagreed = {"1": 0, "2": 0}, {"1": 0, "2": 0}
    for ep in store.episode_ids():
        m = store.meta(ep)
        if m["source"] != "lfi":
            continue
        t = store.frames(ep)
        mu = t.column("subtask_expert").to_numpy()[::2]
        learner = t.column("subtask_learner").to_numpy()[::2]
        frames[str(m["iteration"])] += len(mu)
        disagreed[str(m["iteration"])] += int(((learner >= 0) & (learner != mu)).sum())
    assert meta["frames"] == frames  # every second frame of each learner episode, by iteration
    for name, counts in meta["mistakes"].items():
        assert set(counts) == {"1", "2"} and all(0 <= counts[i] <= frames[i] for i in counts), name
    # policy i-1 drove iteration i: offline (decoded video, PyTorch) it names what it named online
    # (raw frames, ONNX) on all but a few frames
    for i in ("1", "2"):
        driver = meta["mistakes"][f"policy-{int(i) - 1:03d}"][i]
        assert abs(driver - disagreed[i]) <= max(2, 0.05 * frames[i]), (i, driver, disagreed[i])
    md = (run / "report" / "report.md").read_text()
    assert "same frames" in md and "D_h held to the situations" in md
    # the demo's last lines: what each iteration added, and policy i-1 against the warm start on its frames
    growth = json.loads((run / "growth.json").read_text())["iterations"]
    lines = [x for x in tiny_run[1].stdout.splitlines() if x.startswith("iteration ")]
    assert len(lines) == 2
    for i, line in zip(("1", "2"), lines, strict=True):
        g = growth[int(i)]
        assert line.startswith(f"iteration {i}: added D_h {g['added_d_h']}, D_g {sum(g['added_d_g'].values())} "
                               f"({g['interventions']} takeovers)"), line
        assert (f"the policy that drove erred on {meta['mistakes'][f'policy-{int(i) - 1:03d}'][i]}, the warm start "
                f"on {meta['mistakes']['policy-000'][i]}") in line, line


def test_a_rerun_reuses_every_finished_stage(tiny_run, capsys, monkeypatch):
    root, _ = tiny_run
    before = (root / "run" / "evaluation.json").read_text()
    res = run_main(capsys, monkeypatch, "demo", str(root / "run"), "--config", str(root / "tiny.toml"))
    assert res.returncode == 0, res.stderr[-2000:]
    for stage in ("collect", "bc", "dagger", "evaluate"):
        assert f"{stage}: done before, reused" in res.stderr
    assert (root / "run" / "evaluation.json").read_text() == before


def test_a_run_refuses_another_configuration_and_a_foreign_checkpoint(tiny_run, tmp_path, capsys, monkeypatch):
    from crowdpilot.learning.bc import new_policy
    from crowdpilot.policy.checkpoint import save_checkpoint
    from crowdpilot.policy.model import PolicyConfig

    root, _ = tiny_run
    other = tmp_path / "other.toml"
    other.write_text(TINY.replace("[bc]\nepochs = 1", "[bc]\nepochs = 2"))
    _one_line_error(run_main(capsys, monkeypatch, "demo", str(root / "run"), "--config", str(other)), "run.json",
                    "config.bc.epochs")
    # a copy of the run whose warm start is to be redone, with a checkpoint of another network in its place
    copy = tmp_path / "copy"
    shutil.copytree(root / "run", copy)
    info = json.loads((copy / "run.json").read_text())
    for stage in ("bc", "dagger", "evaluate", "report"):
        info["stages"].pop(stage)
    (copy / "run.json").write_text(json.dumps(info))
    shutil.copyfile(root / "run" / "bc.pt", copy / "keep.pt")
    save_checkpoint(copy / "bc.pt", new_policy(PolicyConfig(image_height=48, image_width=64, crop_top=8, hidden=8)),
                    None, training={"complete": False, "epoch": 0})
    _one_line_error(run_main(capsys, monkeypatch, "demo", str(copy), "--config", str(root / "tiny.toml")), "bc.pt")


def test_run_json_records_the_world_and_a_changed_world_is_refused(tiny_run, tmp_path, capsys, monkeypatch):
    root, _ = tiny_run
    world = json.loads((root / "run" / "run.json").read_text())["world"]
    assert world["config"]["scenario"]["n_background"] == 2 and world["config"]["scenario"]["label_view_deg"] == 75.0
    assert sorted(world["regions"]) == ["test-1", "test-2", "train-1", "train-2", "train-3", "train-4"]
    assert world["regions"]["train-1"]["randomize"]["colour"] == 0.3 and world["regions"]["test-1"]["split"] == "test"
    assert world["config"]["expert"]["yield_gain_per_s"] == 0.9  # the expert is part of the world

    def resume(run):
        return run_main(capsys, monkeypatch, "demo", str(run), "--config", str(root / "tiny.toml"))

    def copy_with(name, edit):
        copy = tmp_path / name
        shutil.copytree(root / "run", copy, ignore=shutil.ignore_patterns("data", "report", "clips"))
        info = json.loads((copy / "run.json").read_text())
        edit(info)
        (copy / "run.json").write_text(json.dumps(info))
        return copy

    # scenario rules of another library version (the label's view angle before it existed)
    old_rule = copy_with("rule", lambda info: info["world"]["config"]["scenario"].update(label_view_deg=360.0))
    _one_line_error(resume(old_rule), "run.json", "another world", "world.config.scenario.label_view_deg: 360.0")
    # another expert (it demonstrates, takes over and judges the attempts)
    expert = copy_with("expert", lambda info: info["world"]["config"]["expert"].update(yield_gain_per_s=0.5))
    _one_line_error(resume(expert), "run.json", "another world", "world.config.expert.yield_gain_per_s: 0.5")
    # a run made before run.json kept its world
    no_world = copy_with("old", lambda info: info.pop("world"))
    _one_line_error(resume(no_world), "run.json", "no 'world' entry")
    # an edited region file (a user folder overriding a packaged region) changes the world too
    from crowdpilot.sim.regions import PACKAGED_DIR

    folder = tmp_path / "regions"
    folder.mkdir()
    text = (PACKAGED_DIR / "test-2.toml").read_text()
    assert "[randomize]" not in text  # the test roads keep one look
    (folder / "test-2.toml").write_text(text + "\n[randomize]\ncolour = 0.1\n")
    monkeypatch.setenv("CROWDPILOT_REGIONS", str(folder))
    same = copy_with("same", lambda info: None)
    _one_line_error(resume(same), "run.json", "world.regions.test-2.randomize.colour: 0.0 there, 0.1 now")
    assert json.loads((same / "run.json").read_text())["world"] == world  # nothing was rewritten
    monkeypatch.delenv("CROWDPILOT_REGIONS")
    # a run made before some config fields existed opens with them at their defaults (what it did)
    from crowdpilot.experiment import Run, open_run
    from crowdpilot.expert import ExpertConfig

    older = copy_with("older", lambda info: (info["config"]["policy"].pop("motion_gap"),
                                             info["config"]["dagger"].pop("teach_meta"),
                                             info["config"].pop("demo_noise"),
                                             info["config"]["evaluation"].pop("side_by_side"),
                                             info["config"].pop("expert"), info["world"]["config"].pop("expert")))
    run = open_run(older)
    assert run.cfg.policy.motion_gap == 0 and run.cfg.dagger.teach_meta and run.done("evaluate")
    assert run.cfg.expert == ExpertConfig() and Run(older, run.cfg).done("evaluate")  # its world reads as now
    assert not run.cfg.demo_noise.active
    # one made before the late bypass existed opens as what it did (nominal demonstrations: ADDED),
    # and a resume at today's default is refused, naming it
    nominal = copy_with("nominal", lambda info: info["config"].pop("demo_late_bypass"))
    assert open_run(nominal).cfg.demo_late_bypass.share == 0.0 and run.cfg.demo_late_bypass.share == 1.0
    _one_line_error(resume(nominal), "run.json", "another configuration", "config.demo_late_bypass.share: 0.0 there")
    # but a recorded value other than the default still differs
    changed = copy_with("changed", lambda info: info["config"]["dagger"].update(teach_meta=False))
    _one_line_error(resume(changed), "run.json", "another configuration", "config.dagger.teach_meta: False there")

    # a run made before toggles were retired, recorded at the values that always run now, opens and
    # resumes as one made now (its checkpoints' training configs too)
    def with_retired(info):
        info["config"]["dagger"].update(same_situations=False, fine_tune_from="previous", share_by="weight")
        for train in (info["config"]["bc"], info["config"]["dagger"]["train"]):
            train.update(meta_classes="none", schedule="cosine")

    from crowdpilot.experiment import load_config

    retired = copy_with("retired", with_retired)
    assert open_run(retired).cfg == run.cfg
    assert Run(retired, load_config(root / "tiny.toml")).done("evaluate")  # what a resume checks first
    # but one recorded at the value retired is refused, naming it
    drawn = copy_with("drawn", lambda info: info["config"]["dagger"].update(share_by="draw"))
    _one_line_error(resume(drawn), "run.json", "another configuration", "config.dagger.share_by: 'draw' there")


def test_the_packaged_full_config_is_the_papers_size():
    from crowdpilot.experiment import ExperimentConfig, load_config

    full, demo = load_config("full"), ExperimentConfig()
    # 5 iterations, 20 attempts a road and sub-task on all four test roads: 80 a sub-task per policy
    assert full.dagger.iterations == 5 and full.evaluation.attempts == 20
    assert full.evaluation.roads == ("test-1", "test-2", "test-3", "test-4") and len(full.evaluation.scenarios) == 4
    assert full.demo_episodes == 60 and full.dagger.seconds_per_iteration == 420.0
    # the rest is the demo's: its images, training, weighting and validation roads; baselines apart
    assert full.baselines == () and full.policy == demo.policy and full.bc == demo.bc
    assert full.dagger.train == demo.dagger.train and full.validation == demo.validation


@pytest.mark.parametrize("toml, fragments", [
    ("[bc]\nepoch = 3\n", ("x.toml", "bc", "unknown field 'epoch'")),
    ("[dagger]\niterations = 0\n", ("x.toml", "dagger.iterations=0")),
    ("[evaluation]\nroads = [\"test-9\"]\n", ("evaluation.roads", "unknown region 'test-9'")),
    ("[evaluation]\nroads = [\"train-1\"]\n", ("evaluation.roads='train-1'", "never used for data")),
    ("baselines = [\"gail\"]\n", ("baselines='gail'",)),
    ("[demo_noise]\nrate_per_s = -1\n", ("noise.rate_per_s=-1.0", "must not be negative")),
    # toggles retired from the configuration are unknown fields, whatever the value
    ("[dagger]\nshare_by = \"weight\"\n", ("x.toml", "dagger", "unknown field 'share_by'")),
    ("[dagger.train]\nschedule = \"constant\"\n", ("x.toml", "dagger.train", "unknown field 'schedule'")),
    ("[evaluation]\nside_by_side = 0\n", ("evaluation.side_by_side=0", "at least 1")),
    ("demo_episodes = [\n", ("x.toml", "not valid TOML")),
])
def test_a_bad_config_is_a_one_line_error_naming_it(tmp_path, capsys, monkeypatch, toml, fragments):
    (tmp_path / "x.toml").write_text(toml)
    res = run_main(capsys, monkeypatch, "demo", str(tmp_path / "run"), "--config", str(tmp_path / "x.toml"))
    _one_line_error(res, *fragments)
    assert not (tmp_path / "run").exists()  # nothing was started


def test_missing_or_damaged_run_directories_are_named(tmp_path, capsys, monkeypatch):
    def cli(*args):
        return run_main(capsys, monkeypatch, *args)

    _one_line_error(cli("report", str(tmp_path / "nothing")), "nothing", "run.json")
    _one_line_error(cli("evaluate", str(tmp_path / "nothing")), "nothing", "run.json")
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "notes.txt").write_text("mine")
    _one_line_error(cli("demo", str(tmp_path / "junk")), "junk", "not a crowdpilot run")
    (tmp_path / "half").mkdir()
    (tmp_path / "half" / "run.json").write_text('{"format_version": 1, "conf')
    _one_line_error(cli("demo", str(tmp_path / "half")), "run.json", "not valid JSON")
    _one_line_error(cli("demo", str(tmp_path / "x"), "--config", str(tmp_path / "none.toml")), "none.toml")
    assert (tmp_path / "junk" / "notes.txt").read_text() == "mine" and not (tmp_path / "x").exists()


@pytest.mark.slow  # stage_baselines also runs in benchmarks/compare_methods.py; the methods in test_methods.py
def test_baselines_run_from_the_warm_start_and_join_the_report(tiny_run, tmp_path):
    root, _ = tiny_run
    copy = tmp_path / "run"
    shutil.copytree(root / "run", copy)
    res = _cli("baselines", str(copy), "--methods", "bc", "--workers", "2")  # the others: test_methods.py
    assert res.returncode == 0, res.stderr[-3000:]
    methods = json.loads((copy / "baselines.json").read_text())["methods"]
    assert list(methods) == ["lfi", "bc"]
    lfi, bc = methods["lfi"]["iterations"], methods["bc"]["iterations"]
    assert [r["iteration"] for r in bc] == [0, 1, 2]
    # behaviour cloning is given exactly the expert-labelled frames LfI used, iteration by iteration
    assert [r["cumulative_expert_labelled_frames"] for r in bc] == [r["cumulative_expert_labelled_frames"] for r in lfi]
    assert all(r["wall_s"] > 0 for r in bc[1:]) and set(bc[0]["success"]) == {"crossing", "path_following"}
    assert json.loads((copy / "run.json").read_text())["config"]["baselines"] == ["bc"]
    assert "Behaviour cloning" in (copy / "report" / "report.html").read_text()
    _one_line_error(_cli("baselines", str(copy), "--methods", "gail"), "baselines='gail'")


def test_validation_roads_are_held_out_layouts_of_the_training_regions(tiny_run, tmp_path, capsys, monkeypatch):
    """`crowdpilot evaluate RUN --roads validation` drives every policy and the expert there; a
    layout some recorded episode has is refused."""
    import dataclasses

    from crowdpilot.data.store import EpisodeStore
    from crowdpilot.errors import RunError
    from crowdpilot.experiment import check_validation_roads, open_run
    from crowdpilot.sim.env import layout_seed_of

    root, _ = tiny_run
    run = open_run(root / "run")
    store = EpisodeStore.open(root / "run" / "data")
    layouts = {layout_seed_of(store.meta(e)["seed"], run.cfg.demo_regions if store.meta(e)["source"] == "expert"
                              else run.cfg.dagger.regions) for e in store.episode_ids()}
    assert len(layouts) == len(store.episode_ids()) and run.cfg.validation.layout_seed not in layouts
    assert run.cfg.validation.layout_seed != run.cfg.evaluation.layout_seed
    check_validation_roads(store, run.cfg)
    copy = tmp_path / "run"
    shutil.copytree(root / "run", copy)
    res = run_main(capsys, monkeypatch, "evaluate", str(copy), "--roads", "validation", "--workers", "1")
    assert res.returncode == 0, res.stderr[-3000:]
    ev = json.loads((copy / "validation" / "evaluation.json").read_text())
    assert ev["roads"] == ["train-1"] and len(ev["attempts"]) == 3  # three policies, one attempt each
    assert {a["road"] for a in ev["attempts"]} == {"train-1"}
    assert json.loads((copy / "validation" / "expert" / "evaluation.json").read_text())["policies"] == ["expert"]
    # a validation layout that a demonstration was driven on is refused, naming the episode
    first = store.episode_ids()[0]
    clash = dataclasses.replace(run.cfg, validation=dataclasses.replace(
        run.cfg.validation, layout_seed=layout_seed_of(store.meta(first)["seed"], run.cfg.demo_regions)))
    with pytest.raises(RunError, match=f"episode {first} was driven on the validation roads' layout"):
        check_validation_roads(store, clash)


def test_the_test_roads_again_among_recorded_people(tiny_run, tmp_path, capsys, monkeypatch):
    """`crowdpilot evaluate RUN --recorded-crowd NAME`: the last policy and the expert drive the run's test
    attempts again with the recording replayed, into crowds/NAME/, and the report sets them beside ORCA's."""
    root, _ = tiny_run
    copy = tmp_path / "run"
    shutil.copytree(root / "run", copy)
    _one_line_error(run_main(capsys, monkeypatch, "evaluate", str(copy), "--recorded-crowd", "nowhere"),
                    "recorded crowd 'nowhere': neither a shipped recording")
    assert not (copy / "crowds").exists()
    _one_line_error(run_main(capsys, monkeypatch, "evaluate", str(copy), "--recorded-crowd", "zara01", "--roads",
                             "validation"), "--recorded-crowd: the test roads only")
    res = run_main(capsys, monkeypatch, "evaluate", str(copy), "--recorded-crowd", "zara01", "--workers", "1")
    assert res.returncode == 0, res.stderr[-3000:]
    main = json.loads((copy / "evaluation.json").read_text())
    ev = json.loads((copy / "crowds" / "zara01" / "evaluation.json").read_text())
    expert = json.loads((copy / "crowds" / "zara01" / "expert" / "evaluation.json").read_text())
    key = lambda a: (a["road"], a["scenario"], a["attempt"], a["seed"])  # noqa: E731
    last = sorted(key(a) for a in main["attempts"] if a["policy"] == "policy-002")
    assert ev["policies"] == ["policy-002"] and sorted(map(key, ev["attempts"])) == last
    assert expert["policies"] == ["expert"] and sorted(map(key, expert["attempts"])) == last
    assert "Among recorded people" in (copy / "report" / "report.md").read_text()
