import base64
import html
import json
import re

import numpy as np
import pytest

from crowdpilot.data.video import Mp4Writer
from crowdpilot.errors import RunError
from crowdpilot.evaluation import figures
from crowdpilot.evaluation.records import GrowthIteration, MetaMistakes, load_baselines, load_clips, load_growth
from crowdpilot.evaluation.report import ReportPaths, against_warm_start, build_report

# module-scoped fixtures: this module's tests share one worker (pyproject: --dist loadgroup)
pytestmark = pytest.mark.xdist_group("evaluation.test_report")

POLICIES = ["policy-000", "policy-001"]
ROADS = ["test-1", "test-2"]
ROUTE_M = {"test-1": 18.2, "test-2": 26.0}  # walking times 14.0 s and 20.0 s at 1.3 m/s
SCENARIOS = ["confronting", "crossing", "path_following", "pedestrian_following"]
CONFIG = {"seed": 7, "dagger": {"iterations": 1, "beta": 0.5}, "note": "<b>not markup</b>"}
VERSIONS = {"crowdpilot": "0.1.0", "python": "3.11.7", "torch": "2.4.0", "mujoco": "3.1.6"}
CLIP = "clips/policy-001-test-1-crossing-0.mp4"


def attempt(p: int, road: str, scenario: str, k: int) -> dict:
    """policy-000 succeeds on attempt 1 only, policy-001 always; TWI = 10 + 4k + 2p + road + 5 (pedestrian following)
    with attempt 1 censored; min surface distance 0.5 or 0.7 m; policy-000 collides in confronting attempt 0."""
    r = ROADS.index(road)
    collision = p == 0 and k == 0 and scenario == "confronting"
    success = p == 1 or k == 1
    outcome = "success" if success else "collision" if collision else "intervention"
    reason = {"crossing": "predicted to come within 0.30 m of pedestrian 1 in 0.5 s",
              "path_following": "about to leave the path in 1.0 s"}.get(scenario)  # following: not recorded
    return {"policy": POLICIES[p], "iteration": p, "road": road, "scenario": scenario, "attempt": k, "seed": 100 + k,
            "outcome": outcome, "success": success, "takeover_reason": reason if outcome == "intervention" else None,
            "interventions": 0 if k else 1, "twi_s": 10.0 + 4 * k + 2 * p + r + (5 if scenario == "pedestrian_following"
                                                                                  else 0),
            "censored": k == 1, "duration_s": 15.0, "route_length_m": ROUTE_M[road],
            "walk_time_s": ROUTE_M[road] / 1.3,
            "metrics": {"time_s": 15.0, "path_length_m": ROUTE_M[road], "mean_speed_mps": 1.2,
                        "min_surface_distance_m": 0.5 if k == 0 else 0.7, "intimate_fraction": 0.1,
                        "personal_fraction": 0.25, "mean_lateral_deviation_m": 0.125, "mean_abs_jerk_mps3": 0.5,
                        "max_abs_jerk_mps3": 2.0, "collision": collision,
                        # the meta-controller named the encounter on 4 + k of 10 frames (policy-000), all (policy-001)
                        "encounter_frames": 0 if scenario == "path_following" else 10,
                        "encounter_frames_named": 0 if scenario == "path_following" else 10 if p else 4 + k}}


def baseline(label: str, base: int) -> dict:
    return {"label": label, "iterations": [
        {"iteration": i, "expert_labelled_frames": 40, "cumulative_expert_labelled_frames": 5200 + 40 * i,
         "interventions": 6 - i, "collect_s": 20.1, "train_s": 60.3, "wall_s": 80.4,
         "success": {s: {"attempts": 8, "successes": min(8, base + i)} for s in SCENARIOS}} for i in (1, 2)]}


def write_json(path, data) -> None:
    path.write_text(json.dumps(data, indent=1))


def make_run(root, baselines: bool = True, growth: bool = True):
    run = root / "run"
    (run / "clips").mkdir(parents=True)
    write_json(run / "run.json", {"format_version": 1, "kind": "crowdpilot-run", "config": CONFIG, "versions": VERSIONS,
                                  "stages": {"collect": {"done": True, "seconds": 41.2},
                                             "bc": {"done": True, "seconds": 90.0}}})
    attempts = [attempt(p, road, s, k) for p in range(2) for road in ROADS for s in SCENARIOS for k in range(2)]
    write_json(run / "evaluation.json", {"format_version": 1, "policies": POLICIES, "roads": ROADS,
                                         "walking_speed_mps": 1.3, "attempts": attempts})
    if growth:
        d_g0 = {"path_following": 3000, "confronting": 900, "pedestrian_following": 700, "crossing": 600}
        d_g1 = {"path_following": 3010, "confronting": 915, "pedestrian_following": 705, "crossing": 610}
        write_json(run / "growth.json", {"iterations": [
            {"iteration": 0, "d_h": 5200, "d_g": d_g0, "added_d_h": 5200, "added_d_g": d_g0, "interventions": 0,
             "expert_labelled_frames": 5200},
            {"iteration": 1, "d_h": 5240, "d_g": d_g1, "added_d_h": 40,
             "added_d_g": {k: d_g1[k] - d_g0[k] for k in d_g0}, "interventions": 6, "expert_labelled_frames": 40,
             "learner_frames": {"path_following": 150, "confronting": 20, "pedestrian_following": 20, "crossing": 10},
             "meta_agreed": {"path_following": 140, "confronting": 5, "pedestrian_following": 15, "crossing": 0}}],
            "meta_mistakes": {"every": 2, "frames": {"1": 100}, "mistakes": {"policy-000": {"1": 20},
                                                                             "policy-001": {"1": 8}}}})
    if baselines:
        write_json(run / "baselines.json", {"format_version": 1, "methods": {
            "lfi": baseline("LfI DAgger (ours)", 3), "hg_dagger": baseline("HG-DAgger", 1)}})
    with Mp4Writer(run / CLIP, fps=4, pix_fmt="yuv420p") as w:
        for k in range(4):
            w.write(np.full((48, 64, 3), 40 * k, np.uint8))
    write_json(run / "clips.json", {"clips": [
        {"file": CLIP, "policy": "policy-001", "road": "test-1", "scenario": "crossing", "attempt": 0,
         "outcome": "success", "caption": "yields to the crosser"},
        {"file": "clips/gone.mp4", "policy": "policy-000", "road": "test-2", "scenario": "confronting", "attempt": 1,
         "outcome": "collision"}]})
    return run


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    run = make_run(tmp_path_factory.mktemp("full"))
    paths = build_report(run)
    return run, paths, paths.html.read_text(encoding="utf-8"), paths.markdown.read_text(encoding="utf-8")


def test_d_h_held_to_the_situations_compares_the_driving_policy_with_the_warm_start():
    # policy i-1 drove iteration i; the warm start (policy-000) erred on 20, 40, 30 of the same frames
    meta = {"every": 2, "frames": {"3": 90, "1": 100, "2": 120},
            "mistakes": {"policy-000": {"1": 20, "2": 40, "3": 30}, "policy-001": {"1": 15, "2": 30, "3": 20},
                         "policy-002": {"1": 9, "2": 11, "3": 12}, "policy-003": {"1": 5, "2": 6, "3": 7}}}
    rows = against_warm_start(MetaMistakes(**meta))
    assert [(r["iteration"], r["frames"], r["driving_policy"], r["driving"], r["warm_start"]) for r in rows] == [
        (1, 100, "policy-000", 20, 20), (2, 120, "policy-001", 30, 40), (3, 90, "policy-002", 12, 30)]
    assert [r["ratio"] for r in rows] == [1.0, 0.75, 0.4]
    meta["mistakes"]["policy-000"]["2"] = 0  # no warm-start mistake there: no ratio
    assert against_warm_start(MetaMistakes(**meta))[1]["ratio"] is None
    # the dataset figure gets a third panel for them: 15 inches wide at 100 dpi instead of 11
    growth = [GrowthIteration(i, 100 + i, {"crossing": 10 + i}, 5, {"crossing": 1}, None, None) for i in range(4)]
    widths = [int.from_bytes(figures.dataset_png(growth, ["crossing"], held)[16:20], "big")
              for held in ((), against_warm_start(MetaMistakes(**meta)))]
    assert widths == [1100, 1500]


def test_html_is_self_contained_with_every_figure_and_the_clip(built):
    run, paths, page, _ = built
    assert isinstance(paths, ReportPaths)
    assert paths.html == run / "report" / "report.html" and paths.markdown == run / "report" / "report.md"
    images = re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', page)
    assert len(images) == len(paths.figures) == 5
    for data, path in zip(images, paths.figures, strict=True):
        assert base64.b64decode(data).startswith(b"\x89PNG") and base64.b64decode(data) == path.read_bytes()
    videos = re.findall(r'<video controls[^>]*><source src="data:video/mp4;base64,([A-Za-z0-9+/=]+)" '
                        r'type="video/mp4">', page)
    assert len(videos) == 1 and base64.b64decode(videos[0]) == (run / CLIP).read_bytes()
    assert "clips/gone.mp4" in page and "missing; skipped" in page
    assert "yields to the crosser" in page
    assert "http" not in page and "href=" not in page and "<link" not in page and "<script" not in page


def test_tables_carry_the_fixture_numbers(built):
    _, _, page, _ = built

    def row(*cells, labels=1):
        return "<tr>" + "".join(f'<td class="l">{c}</td>' if k < labels else f"<td>{c}</td>"
                                for k, c in enumerate(cells)) + "</tr>"

    # successes per scenario in the order path_following, confronting, pedestrian_following, crossing
    assert row("policy-000 (BC)", "test-1", "1/2", "1/2", "1/2", "1/2", labels=2) in page
    assert row("policy-001 (DAgger 1)", "all roads", "4/4", "4/4", "4/4", "4/4", labels=2) in page
    # TWI of policy-001 on test-2, pedestrian following: 10+2+1+5 = 18 and 22 (censored) -> median 20
    assert row("policy-001 (DAgger 1)", "test-2", "pedestrian_following", "2", "20.0", "20.0", "18.0", "22.0", "1",
               labels=3) in page
    assert row("test-2", "path_following", "4", "20.0", labels=2) in page  # 26.0 m / 1.3 m/s
    # social: 2 collisions of policy-000; min surface distance mean of 0.5 and 0.7
    assert row("policy-000 (BC)", "16", "2", "0.60", "0.250", "0.100", "0.125", "0.50") in page
    assert row("1", "5240", "3010", "915", "705", "610", "40", "10", "15", "5", "10", "6", "40") in page
    # the meta-controller on iteration 1's frames: 160 of 200 named mu*, the other 40 are its D_h
    assert row("1", "140/150 (93%)", "5/20 (25%)", "15/20 (75%)", "0/10 (0%)", "160/200 (80%)") in page
    table = page.split("What D_h is made of")[1].split("</table>")[0]
    assert table.count("<tr>") == 2  # the header and iteration 1: the demonstrations had no learner
    # every policy on iteration 1's frames, and D_h held to them: policy-000 drove them (ratio 1)
    assert row("policy-001", "8/100 (8%)", "8/100 (8%)") in page
    assert row("1", "100", "policy-000", "20", "20", "1.00") in page
    # takeovers of policy-000: crossing and path following on two roads each, following not recorded
    assert row("policy-000 (BC)", "6", "2", "2", "0", "2") in page
    assert row("policy-001 (DAgger 1)", "0", "0", "0", "0", "0") in page
    # the meta-controller on the encounters: (4 + 5) x 2 roads of 40 frames per scenario for policy-000
    assert row("policy-000 (BC)", "18/40 (45%)", "18/40 (45%)", "18/40 (45%)") in page
    assert row("policy-001 (DAgger 1)", "40/40 (100%)", "40/40 (100%)", "40/40 (100%)") in page
    # baselines: lfi iteration 2, 5/8 everywhere -> rate 0.625
    assert row("2", "40", "5280", "4", "20.1", "60.3", "80.4", "5/8", "5/8", "5/8", "5/8", "0.625") in page
    assert "LfI DAgger (ours)" in page and "HG-DAgger" in page
    assert "policy-001 (DAgger 1) with 8/8 (100%)" in page  # summary: best policy
    # the trend: 2/4 per scenario (Wilson 15-85%) and 8/16 (28-72%) against 16/16 (81-100%); policy-001
    # won the 8 attempts policy-000 lost on the same seeds and lost none: exact McNemar p = 2 / 2^8
    assert row("policy-000 (BC)", *["2/4 (50%; 15-85%)"] * 4, "8/16 (50%; 28-72%)", "–", "–") in page
    assert row("policy-001 (DAgger 1)", *["4/4 (100%; 51-100%)"] * 4, "16/16 (100%; 81-100%)", "+8 / -0 of 16",
               "0.01") in page
    assert "with 4 attempts a scenario&#x27;s rate near one half is known to about +-35 percentage points" in page
    assert "rose from 15.0 s (policy-000 (BC)) to 17.0 s (policy-001 (DAgger 1))" in page


def test_config_versions_and_stages_appear_escaped(built):
    _, _, page, md = built
    assert html.escape(json.dumps(CONFIG, indent=2)) in page and "<b>not markup</b>" not in page
    assert json.dumps(CONFIG, indent=2) in md
    for doc in (page, md):
        for name, version in VERSIONS.items():
            assert name in doc and version in doc
        assert "41.2" in doc and "collect" in doc


def test_markdown_references_figures_and_clips_and_has_the_same_sections(built):
    _, paths, page, md = built
    for path in paths.figures:
        assert path.is_file() and path.parent == paths.markdown.parent / "figures"
        assert f"](figures/{path.name})" in md
    assert f"](../{CLIP})" in md and "clips/gone.mp4" in md
    assert "| policy-000 (BC) | test-1 | 1/2 | 1/2 | 1/2 | 1/2 |" in md
    assert re.findall(r"^## (.+)$", md, re.M) == re.findall(r"<h2>(.+?)</h2>", page)


def test_same_inputs_give_the_same_bytes(built, tmp_path):
    run, paths, page, _ = built
    again = build_report(run, tmp_path / "again")
    assert again.html.read_text(encoding="utf-8") == page
    assert [p.read_bytes() for p in again.figures] == [p.read_bytes() for p in paths.figures]


def test_without_baselines_or_growth_the_report_says_so(tmp_path):
    run = make_run(tmp_path, baselines=False, growth=False)
    paths = build_report(run, tmp_path / "out")
    page, md = paths.html.read_text(encoding="utf-8"), paths.markdown.read_text(encoding="utf-8")
    assert len(paths.figures) == 4 and page.count("data:image/png;base64,") == 4
    for doc in (page, md):
        assert "baselines were not run" in doc and f"crowdpilot baselines {run}" in doc
        assert "No DAgger run" in doc


def test_no_run_json(tmp_path):
    with pytest.raises(RunError, match="no run.json"):
        build_report(tmp_path)


def test_run_json_of_another_format_version(tmp_path):
    run = make_run(tmp_path)
    write_json(run / "run.json", {"format_version": 2, "kind": "crowdpilot-run"})
    with pytest.raises(RunError, match=r"run\.json: format_version is 2"):
        build_report(run)


def test_run_json_not_json(tmp_path):
    run = make_run(tmp_path)
    (run / "run.json").write_text("{oops")
    with pytest.raises(RunError, match=r"run\.json: not readable JSON"):
        build_report(run)


def test_missing_evaluation(tmp_path):
    run = make_run(tmp_path)
    (run / "evaluation.json").unlink()
    with pytest.raises(RunError, match=r"evaluation\.json: the run has no evaluation yet.*crowdpilot evaluate"):
        build_report(run)


def test_attempt_without_a_field_is_named(tmp_path):
    run = make_run(tmp_path)
    data = json.loads((run / "evaluation.json").read_text())
    del data["attempts"][3]["twi_s"]
    write_json(run / "evaluation.json", data)
    with pytest.raises(RunError, match=r"evaluation\.json: attempts\[3\]\.twi_s is missing"):
        build_report(run)


def test_recorded_crowds_are_set_beside_the_orca_walkers_on_the_same_attempts(tmp_path):
    run = make_run(tmp_path, baselines=False, growth=False)
    assert "Among recorded people" not in build_report(run).markdown.read_text(encoding="utf-8")
    # among the recorded people policy-001 loses every crossing attempt (two of them to people walking into
    # the standing car), everything else as before; the expert's ceiling only there
    crowd = run / "crowds" / "zara01"
    (crowd / "expert").mkdir(parents=True)
    mine = [attempt(1, road, s, k) for road in ROADS for s in SCENARIOS for k in range(2)]
    for a in mine:
        if a["scenario"] == "crossing":
            a.update(outcome="collision", success=False)
            a["metrics"] = a["metrics"] | {"detail": "hit pedestrian 30 (recorded walker)"
                                           + (", the car standing" if a["attempt"] == 0 else "")}
    write_json(crowd / "evaluation.json", {"format_version": 1, "policies": ["policy-001"], "roads": ROADS,
                                           "walking_speed_mps": 1.3, "attempts": mine})
    expert = [dict(attempt(1, road, s, k), policy="expert", iteration=None) for road in ROADS for s in SCENARIOS
              for k in range(2)]
    write_json(crowd / "expert" / "evaluation.json", {"format_version": 1, "policies": ["expert"], "roads": ROADS,
                                                      "walking_speed_mps": 1.3, "attempts": expert})
    md = build_report(run).markdown.read_text(encoding="utf-8")
    section = md.split("## Among recorded people", 1)[1].split("\n## ", 1)[0]
    rows = [line for line in section.splitlines() if line.startswith("| ORCA")]
    assert len(rows) == 3  # the policy among ORCA's walkers (no expert/ there), the policy and the expert among both
    assert rows[0].startswith("| ORCA walkers | policy-001") and "| 4/4 (100%" in rows[0]
    policy, ceiling = rows[1], rows[2]
    assert policy.startswith("| ORCA walkers and zara01 replayed | policy-001")
    cells = [c.strip() for c in policy.strip("|").split("|")]
    assert cells[2].startswith("4/4") and cells[3].startswith("0/4")  # confronting kept, crossing lost
    assert cells[4] == "4/16 (2)" and cells[-1] == "+0 / -4 (p = 0.12)"
    assert ceiling.startswith("| ORCA walkers and zara01 replayed | expert") and ceiling.rstrip().endswith("|  |")


@pytest.mark.parametrize("file, damage, words", [
    ("growth.json", lambda d: d["iterations"][1].update(d_h="many"),
     r"growth\.json: iterations\[1\]\.d_h is 'many', expected int or float$"),
    ("growth.json", lambda d: d["iterations"][0].update(d_g=None),
     r"growth\.json: iterations\[0\]\.d_g is None, expected dict$"),
    ("growth.json", lambda d: d["meta_mistakes"]["mistakes"].update({"policy-001": {"1": True}}),
     r"growth\.json: meta_mistakes\.mistakes\.policy-001\.1 is True, expected int or float$"),
    ("baselines.json", lambda d: d["methods"]["lfi"]["iterations"][0]["success"]["crossing"].pop("attempts"),
     r"baselines\.json: methods\.lfi\.iterations\[0\]\.success\.crossing\.attempts is missing$"),
    ("baselines.json", lambda d: d["methods"].update(hg_dagger=[]),
     r"baselines\.json: methods\.hg_dagger is \[\], expected an object$"),
    ("clips.json", lambda d: d["clips"].append("clips/x.mp4"),
     r"clips\.json: clips\[2\] is 'clips/x\.mp4', expected an object$"),
], ids=["a count not a number", "no dict", "a bool as a count", "a missing cell", "not an object", "a bare name"])
def test_a_damaged_record_is_one_line_naming_the_file_and_field(tmp_path, file, damage, words):
    run = make_run(tmp_path)
    data = json.loads((run / file).read_text())
    damage(data)
    write_json(run / file, data)
    load = {"growth.json": load_growth, "baselines.json": load_baselines, "clips.json": load_clips}[file]
    with pytest.raises(RunError, match=words) as info:
        if file == "growth.json":
            from crowdpilot.evaluation.records import load_meta_mistakes

            load(run), load_meta_mistakes(run)
        else:
            load(run)
    assert str(info.value).startswith(str(run / file)) and "\n" not in str(info.value)


def test_records_give_back_what_their_files_hold(tmp_path):
    run = make_run(tmp_path)
    growth = json.loads((run / "growth.json").read_text())
    assert [it.to_json() for it in load_growth(run)] == growth["iterations"]
    assert MetaMistakes.from_json(growth["meta_mistakes"], run / "growth.json").to_json() == growth["meta_mistakes"]
    methods = json.loads((run / "baselines.json").read_text())["methods"]
    loaded = load_baselines(run)
    assert [m.key for m in loaded] == list(methods)
    assert [[it.to_json() for it in m.iterations] for m in loaded] == [m["iterations"] for m in methods.values()]
