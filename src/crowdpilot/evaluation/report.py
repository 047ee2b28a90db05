"""The run report: a run directory's evaluation, dataset growth, baselines and clips as figures and tables.

:func:`build_report` writes ``report.html``, self-contained (figures and clips as base64 data URIs, inline CSS,
no external links), and ``report.md``, which references its figures in ``figures/*.png`` beside it and the clips
by relative path. Both carry the same sections. It reads only ``run.json`` and ``evaluation.json`` (required) and
``growth.json``, ``baselines.json`` and ``clips.json`` (optional) of the run directory; the same files give the
same bytes. The files are read into typed records (:mod:`crowdpilot.evaluation.records`, checked there once);
this module turns them into the document's sections (:mod:`crowdpilot.evaluation.document`, which renders them).

Units: times in seconds, distances in metres, jerk in m/s^3, fractions of steps in 0..1.
"""

from __future__ import annotations

import json
import math
import os
import statistics
from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from crowdpilot.errors import RunError
from crowdpilot.evaluation import figures
from crowdpilot.evaluation.document import Clip, Code, Image, Section, Table, Text, render_html, render_markdown
from crowdpilot.evaluation.records import (
    AttemptRecord,
    BaselineMethod,
    ClipRecord,
    Evaluation,
    GrowthIteration,
    MetaMistakes,
    RunRecord,
    load_baselines,
    load_clips,
    load_evaluation,
    load_growth,
    load_meta_mistakes,
    load_run,
)
from crowdpilot.evaluation.stats import CONFIDENCE, PairedChange, paired_change, wilson_interval
from crowdpilot.labels import SUCCESS_TASKS, TWI_TASKS, SubTask

SUBTASKS = tuple(s.slug for s in SubTask)
SUCCESS_SCENARIOS, TWI_SCENARIOS = SUCCESS_TASKS, TWI_TASKS
NONE = "–"
_TrendRow = tuple[str, int, int, PairedChange | None]  # policy label, successes, attempts, change against the first

SOCIAL_METRICS = (  # (metrics key, column header, digits)
    ("min_surface_distance_m", "mean min surface distance (m)", 2),
    ("personal_fraction", "mean personal fraction", 3),
    ("intimate_fraction", "mean intimate fraction", 3),
    ("mean_lateral_deviation_m", "mean lateral deviation (m)", 3),
    ("mean_abs_jerk_mps3", "mean abs jerk (m/s^3)", 2),
)


@dataclass(frozen=True)
class ReportPaths:
    """What :func:`build_report` wrote: the HTML page, the Markdown page and its PNG figures."""

    html: Path
    markdown: Path
    figures: list[Path]


# --- numbers -------------------------------------------------------------------------------------------------


def _finite(values: Iterable[Any]) -> list[float]:
    return [float(v) for v in values
            if isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)]


def _mean(values: Iterable[Any]) -> float | None:
    xs = _finite(values)
    return sum(xs) / len(xs) if xs else None


def _fmt(x: float | None, digits: int = 1) -> str:
    return NONE if x is None or not math.isfinite(x) else f"{x:.{digits}f}"


def _count(x: float | None) -> str:
    return NONE if x is None else f"{x:.0f}" if float(x).is_integer() else f"{x:g}"


def _ratio(s: int, n: int) -> str:
    return f"{s}/{n}" if n else NONE


def _pct(s: int, n: int) -> str:
    return f"{s}/{n} ({100 * s / n:.0f}%)" if n else NONE


def _ordered_scenarios(present: Iterable[str]) -> list[str]:
    present = set(present)
    return [s for s in SUBTASKS if s in present] + sorted(present - set(SUBTASKS))


def _policy_labels(ev: Evaluation) -> list[str]:
    """Display names: policy-000 is behaviour cloning, policy-00i DAgger iteration i (from the attempts' iteration,
    else the policy's place in the list)."""
    iteration = {}
    for a in ev.attempts:
        if a.iteration is not None:
            iteration.setdefault(a.policy, a.iteration)
    labels = []
    for k, p in enumerate(ev.policies):
        i = iteration.get(p, k)
        labels.append(f"{p} (BC)" if i == 0 else f"{p} (DAgger {i})")
    return labels


def _group(attempts: Iterable[AttemptRecord], *keys: str) -> dict[tuple, list[AttemptRecord]]:
    out: dict[tuple, list[AttemptRecord]] = defaultdict(list)
    for a in attempts:
        out[tuple(getattr(a, k) for k in keys)].append(a)
    return out


# --- the sections --------------------------------------------------------------------------------------------


def _n(k: int, stem: str, one: str = "", many: str = "s") -> str:
    return f"{k} {stem}{one if k == 1 else many}"


def _summary(ev: Evaluation, labels: list[str], trend: list[_TrendRow]) -> str:
    label = dict(zip(ev.policies, labels, strict=True))
    scenarios = sorted({a.scenario for a in ev.attempts})
    text = (f"{_n(len(ev.attempts), 'evaluation attempt')} of {_n(len(ev.policies), 'polic', 'y', 'ies')} on "
            f"{_n(len(ev.roads), 'road')} ({', '.join(ev.roads) or NONE}) across {_n(len(scenarios), 'scenario')}.")
    by_policy = _group((a for a in ev.attempts if a.scenario in SUCCESS_SCENARIOS), "policy")
    rates = [(sum(a.success for a in by_policy[(p,)]), len(by_policy[(p,)]), p) for p in ev.policies
             if by_policy.get((p,))]
    if rates:
        s, n, best = max(rates, key=lambda r: r[0] / r[1])  # the first policy wins a tie
        text += (f" Best mean success on the success scenarios (confronting, crossing): {label[best]} with "
                 f"{_pct(s, n)} successful attempts.")
    else:
        text += " No attempts of the success scenarios (confronting, crossing)."
    twi = _group((a for a in ev.attempts if a.scenario in TWI_SCENARIOS), "policy")
    medians = [(p, statistics.median(a.twi_s for a in twi[(p,)])) for p in ev.policies if twi.get((p,))]
    if len(medians) >= 2:
        (p0, m0), (p1, m1) = medians[0], medians[-1]
        text += " Median time without intervention on the TWI scenarios (path following, pedestrian following) "
        if f"{m0:.1f}" == f"{m1:.1f}":  # equal as printed
            text += f"stayed at {m0:.1f} s from {label[p0]} to {label[p1]}"
        else:
            text += f"{'rose' if m1 > m0 else 'fell'} from {m0:.1f} s ({label[p0]}) to {m1:.1f} s ({label[p1]})"
        if len(medians) > 2:
            text += f" (per policy: {', '.join(f'{m:.1f}' for _, m in medians)} s)"
    elif medians:
        text += (f" Median time without intervention on the TWI scenarios (path following, pedestrian following): "
                 f"{medians[0][1]:.1f} s ({label[medians[0][0]]})")
    else:
        text += " No attempts of the TWI scenarios (path following, pedestrian following)."
    if medians:
        walks = _mean(a.walk_time_s for a in ev.attempts if a.scenario in TWI_SCENARIOS)
        censored = sum(a.censored for a in ev.attempts if a.scenario in TWI_SCENARIOS)
        total = sum(len(v) for v in twi.values())
        text += (f"; {censored} of {total} of these attempts ended with no takeover (censored, so their time is a "
                 f"lower bound); the routes' mean walking time is {_fmt(walks)} s.")
    if len(trend) >= 2:
        label, _, _, change = trend[-1]
        text += (f" Successful attempts over all scenarios per policy: {', '.join(_pct(s, n) for _, s, n, _ in trend)};"
                 f" {label} against {trend[0][0]} on the same attempts: +{change.gained} / -{change.lost}, exact "
                 f"McNemar p = {change.p_value:.2f}.")
    return text


def _success_section(ev: Evaluation, labels: list[str]) -> tuple[Section, Image]:
    groups = _group(ev.attempts, "scenario", "policy", "road")
    counts = {k: (sum(a.success for a in v), len(v)) for k, v in groups.items()}
    png = figures.successes_png(counts, ev.policies, labels, ev.roads, SUCCESS_SCENARIOS)
    image = Image("successes", "successful attempts per road per policy",
                   "Successful attempts per road per policy, confronting and crossing; N under each road is the "
                   "number of attempts per policy, bars are labelled successes/N.", png)
    scenarios = _ordered_scenarios(a.scenario for a in ev.attempts)
    rows = []
    for p, label in zip(ev.policies, labels, strict=True):
        for road in [*ev.roads, "all roads"]:
            cells = []
            for s in scenarios:
                these = [a for a in ev.attempts if a.policy == p and a.scenario == s and road in (a.road, "all roads")]
                cells.append(_ratio(sum(a.success for a in these), len(these)))
            rows.append([label, road, *cells])
    table = Table(["policy", "road", *scenarios], rows, "Successful attempts / attempts per policy, road and "
                   "scenario (success is the metric of confronting and crossing; shown for all).", labels=2)
    outcomes = sorted({a.outcome for a in ev.attempts})
    by_policy = _group(ev.attempts, "policy")
    outcome_rows = [[label, str(len(by_policy.get((p,), []))),
                     *(str(sum(a.outcome == o for a in by_policy.get((p,), []))) for o in outcomes)]
                    for p, label in zip(ev.policies, labels, strict=True)]
    outcome_table = Table(["policy", "attempts", *outcomes], outcome_rows, "How the attempts ended, per policy.")
    return Section("Successful attempts per road", [image, table, outcome_table]), image


def _ceiling_section(run_dir: Path, ev: Evaluation, labels: list[str]) -> Section | None:
    """The scripted expert driving the same attempts (``expert/evaluation.json``): the ceiling,
    beside the last policy, with 95% intervals."""
    if not (run_dir / "expert" / "evaluation.json").is_file():
        return None
    expert = load_evaluation(run_dir / "expert")
    last, label = (ev.policies[-1], labels[-1]) if ev.policies else (None, NONE)
    rows = []
    for s in _ordered_scenarios(a.scenario for a in expert.attempts):
        cells = []
        for source, policy in ((expert, None), (ev, last)):
            these = [a for a in source.attempts if a.scenario == s and (policy is None or a.policy == policy)]
            if s in SUCCESS_SCENARIOS:
                cells.append(_interval(sum(a.success for a in these), len(these)))
            else:
                share = [a.twi_s / a.walk_time_s for a in these if a.walk_time_s]
                cells.append(f"median TWI {100 * statistics.median(share):.0f}% of the walk" if share else NONE)
        rows.append([s, *cells])
    table = Table(["scenario", "expert (ceiling)", label], rows,
                   "The scripted expert through the same protocol (the same roads, seeds and people; it drives, "
                   "nobody watches) against the last policy: successful attempts with 95% Wilson intervals, and "
                   "the median time without intervention as a share of the road's walking time.")
    return Section("The expert through the same protocol", [table])


def _crowds_section(run_dir: Path, ev: Evaluation, labels: list[str]) -> Section | None:
    """The last policy and the expert among real people replayed (``crowds/<name>/``, written by
    ``crowdpilot evaluate RUN --recorded-crowd NAME``) beside the same attempts among ORCA's walkers
    alone; None when no recorded crowd was driven."""
    folders = sorted(f for f in (run_dir / "crowds").glob("*") if (f / "evaluation.json").is_file()) \
        if (run_dir / "crowds").is_dir() else []
    if not folders or not ev.policies:
        return None
    last, label = ev.policies[-1], labels[-1]
    key = lambda a: (a.road, a.scenario, a.attempt)  # noqa: E731
    orca = {"policy": [a for a in ev.attempts if a.policy == last]}
    if (run_dir / "expert" / "evaluation.json").is_file():
        orca["expert"] = load_evaluation(run_dir / "expert").attempts
    drives = [("ORCA walkers", orca)]
    for folder in folders:
        crowd = {"policy": [a for a in load_evaluation(folder).attempts if a.policy == last]}
        if (folder / "expert" / "evaluation.json").is_file():
            crowd["expert"] = load_evaluation(folder / "expert").attempts
        drives.append((f"ORCA walkers and {folder.name} replayed", crowd))
    scenarios = [s for s in _ordered_scenarios(a.scenario for _, d in drives for v in d.values() for a in v)
                 if s in SUCCESS_SCENARIOS]
    rows = []
    for crowd_label, drive in drives:
        for who, attempts in drive.items():
            cells = []
            for s in scenarios:
                these = [a for a in attempts if a.scenario == s]
                cells.append(_interval(sum(a.success for a in these), len(these)))
            collisions = sum(a.outcome == "collision" for a in attempts)
            standing = sum(a.outcome == "collision" and str(a.metrics.get("detail", "")).endswith("the car standing")
                           for a in attempts)
            change = ""
            if crowd_label != drives[0][0] and who in drives[0][1]:
                c = paired_change({key(a): a.success for a in attempts}, {key(a): a.success for a in drives[0][1][who]})
                change = f"+{c.gained} / -{c.lost} (p = {c.p_value:.2f})"
            rows.append([crowd_label, label if who == "policy" else "expert", *cells,
                         f"{collisions}/{len(attempts)} ({standing})",
                         _fmt(_mean(a.metrics.get("min_surface_distance_m") for a in attempts), 2),
                         _fmt(_mean(a.metrics.get("intimate_fraction") for a in attempts), 3), change])
    table = Table(["people", "driver", *scenarios, "collisions (the car standing)", "mean min surface distance (m)",
                    "mean intimate fraction", "against ORCA alone (paired)"], rows,
                   "The same test attempts (roads, seeds, encounters) with real recorded people walking beside "
                   "the ORCA walkers, moving exactly as recorded and not making room for the car: successful "
                   "attempts with 95% Wilson intervals, and what changed against the ORCA walkers alone on the "
                   "same attempts (exact McNemar test). Collisions count every attempt of every scenario; in "
                   "brackets those where a person walked into the car as it stood.", labels=2)
    return Section("Among recorded people", [table])


def _interval(s: int, n: int) -> str:
    if not n:
        return NONE
    lo, hi = wilson_interval(s, n)
    return f"{s}/{n} ({100 * s / n:.0f}%; {100 * lo:.0f}-{100 * hi:.0f}%)"


def _outcomes(ev: Evaluation, policy: str) -> dict[tuple[str, str, int], bool]:
    """Success per attempt (road, scenario, attempt index) of ``policy``: the same key is the same seed,
    so the same people, for every policy."""
    return {(a.road, a.scenario, a.attempt): a.success for a in ev.attempts if a.policy == policy}


def _trend(ev: Evaluation, labels: list[str]) -> list[_TrendRow]:
    """(label, successes, attempts, change against the first policy or None) per policy, all scenarios."""
    first = _outcomes(ev, ev.policies[0]) if ev.policies else {}
    out = []
    for k, (p, label) in enumerate(zip(ev.policies, labels, strict=True)):
        mine = _outcomes(ev, p)
        out.append((label, sum(mine.values()), len(mine), paired_change(mine, first) if k else None))
    return out


def _trend_section(ev: Evaluation, labels: list[str],
                   trend: list[_TrendRow]) -> tuple[Section, Image]:
    scenarios = _ordered_scenarios(a.scenario for a in ev.attempts)
    cells = _group(ev.attempts, "scenario", "policy")
    rates: dict[str, list[tuple[int, int]]] = {}
    for name in [*scenarios, "all"]:
        rates[name] = []
        for p in ev.policies:
            these = [a for s in (scenarios if name == "all" else [name]) for a in cells.get((s, p), [])]
            rates[name].append((sum(a.success for a in these), len(these)))
    intervals = {name: [wilson_interval(s, n) for s, n in v] for name, v in rates.items()}
    pct = f"{100 * CONFIDENCE:.0f}%"
    png = figures.trend_png(rates, labels, intervals)
    image = Image("trend", "success rate over the iterations",
                   f"Success rate per policy over all roads, per scenario and for all scenarios together, with "
                   f"{pct} Wilson intervals (success: the episode ended at its goal with no takeover).", png)
    rows = []
    for j, (label, s, n, change) in enumerate(trend):
        vs = [NONE, NONE] if change is None else [f"+{change.gained} / -{change.lost} of {change.paired}",
                                                   f"{change.p_value:.2f}"]
        rows.append([label, *(_interval(*rates[sc][j]) for sc in scenarios), _interval(s, n), *vs])
    table = Table(["policy", *scenarios, "all", "against the first policy: gained / lost", "McNemar p"], rows,
                   f"Successful attempts / attempts ({pct} Wilson interval) per policy and scenario over all roads, "
                   "and each policy against the first on the same attempts (same road, scenario and seed): the "
                   "attempts it won that the first lost, those it lost, and the two-sided p of the exact McNemar "
                   "test on them.")
    sizes = [n for name in scenarios for _, n in rates[name] if n]
    n = statistics.median_low(sizes) if sizes else 0
    lo, hi = wilson_interval(n // 2, n) if n else (0.0, 1.0)
    text = Text(f"How far to trust a trend: with {n} attempts a scenario's rate near one half is known to about "
                 f"+-{50 * (hi - lo):.0f} percentage points (its interval). Policies are compared on the same "
                 "attempts; p below 0.05 says the difference is unlikely under no change (with several policies "
                 "compared, one in twenty such calls is wrong by chance).")
    return Section("Success over the iterations", [image, table, text]), image


def _twi_section(ev: Evaluation, labels: list[str]) -> tuple[Section, Image]:
    twi = [a for a in ev.attempts if a.scenario in TWI_SCENARIOS]
    groups = _group(twi, "scenario", "policy", "road")
    samples = {k: [(a.twi_s, a.censored) for a in v] for k, v in groups.items()}
    walks = {k: w for k, v in _group(twi, "scenario", "road").items()
             if (w := _mean(a.walk_time_s for a in v)) is not None}
    png = figures.twi_png(samples, walks, ev.policies, labels, ev.roads, TWI_SCENARIOS)
    image = Image("twi", "time without intervention per road per policy",
                   "Time without intervention (s) per road per policy, path following and pedestrian following: "
                   "autonomous seconds until the expert's first takeover. White points are censored attempts "
                   "(no takeover; the time is a lower bound); the dashed line is the road's walking time.", png)
    rows = []
    for p, label in zip(ev.policies, labels, strict=True):
        for road in ev.roads:
            for s in TWI_SCENARIOS:
                these = groups.get((s, p, road))
                if not these:
                    continue
                t = [a.twi_s for a in these]
                rows.append([label, road, s, str(len(t)), _fmt(statistics.median(t)), _fmt(sum(t) / len(t)),
                             _fmt(min(t)), _fmt(max(t)), str(sum(a.censored for a in these))])
    table = Table(["policy", "road", "scenario", "attempts", "median (s)", "mean (s)", "min (s)", "max (s)",
                    "censored"], rows, "Time without intervention per policy, road and scenario; censored attempts "
                   "count at their (lower-bound) time.", labels=3)
    all_walks = _group(ev.attempts, "road", "scenario")
    speed = f" at {ev.walking_speed_mps:g} m/s" if ev.walking_speed_mps else ""
    walk_rows = [[road, s, str(len(v)), _fmt(_mean(a.walk_time_s for a in v))]
                 for road in ev.roads for s in _ordered_scenarios(a.scenario for a in ev.attempts)
                 if (v := all_walks.get((road, s)))]
    walk_table = Table(["road", "scenario", "attempts", "mean walking time (s)"], walk_rows,
                        f"Walking time of each road's routes (route length / walking speed{speed}), mean over "
                        "its attempts.", labels=2)
    return Section("Time without intervention", [image, table, walk_table]), image


def _ordinal(n: int) -> str:
    return {2: "second", 3: "third"}.get(n, f"{n}th")


def against_warm_start(meta: MetaMistakes) -> list[dict]:
    """D_h held to the situations: per learner iteration ``i`` of ``meta`` (``growth.json``'s
    ``meta_mistakes``, its policies in iteration order, the warm start first), the mistakes on
    iteration i's frames of the policy that drove them (the ``i``-th, policy i-1) and of the warm
    start, and their ratio (None where the warm start made none; 1 for iteration 1 by construction).

    Added D_h rises when an iteration's situations are harder whatever the policy; the ratio
    falls only when the driving policy errs less than the warm start would on the same frames.
    """
    names = list(meta.mistakes)
    rows = []
    for key in sorted(meta.frames, key=int):
        i = int(key)
        if i < 1 or i > len(names):
            continue
        driving, warm = meta.mistakes[names[i - 1]].get(key), meta.mistakes[names[0]].get(key)
        if driving is None or warm is None:
            continue
        rows.append({"iteration": i, "frames": meta.frames[key], "driving_policy": names[i - 1],
                     "driving": driving, "warm_start": warm, "ratio": driving / warm if warm else None})
    return rows


def _meta_table(meta: MetaMistakes) -> Table:
    iterations = sorted(meta.frames, key=int)

    def cell(k: float | None, n: float) -> str:
        return _pct(int(k), int(n)) if k is not None else "-"

    rows = []
    for policy, counts in meta.mistakes.items():
        total = sum(counts.get(i, 0.0) for i in iterations)
        rows.append([policy, *(cell(counts.get(i), meta.frames[i]) for i in iterations),
                     cell(total, sum(meta.frames.values()))])
    header = ["policy", *(f"iteration {i}'s frames ({_count(meta.frames[i])})" for i in iterations), "all"]
    return Table(header, rows,
                  "Every policy's meta-controller on the same frames: each iteration's learner frames"
                  + (f" (every {_ordinal(meta.every)} one)" if meta.every > 1 else "")
                  + ", and the frames among them on which it names another sub-task than mu*. Added D_h counts "
                  "each policy on the states it drove into (policy i-1 on iteration i's frames, up to video "
                  "compression), which change from iteration to iteration; here they are held fixed. A "
                  "policy's own iterations' frames were in its training data; the later ones were not.")


def _growth_section(growth: list[GrowthIteration] | None, meta: MetaMistakes | None = None) -> tuple[Section, Image]:
    subtasks = _ordered_scenarios(s for it in growth or [] for s in (*it.d_g, *it.added_d_g))
    held = against_warm_start(meta) if growth and meta is not None and meta.frames else []
    png = figures.dataset_png(growth or None, subtasks, held)
    caption = ("Dataset size (frames) per iteration per sub-task: cumulative D_h (meta-controller) and D_g per "
               "sub-task, and frames added per iteration (iteration 0 is the demonstrations; that axis is "
               "logarithmic when the additions differ by more than 50 times)"
               + ("; right, D_h held to the situations: on each learner iteration's frames the meta-controller "
                  "mistakes of the policy that drove them against the warm start's, and their ratio." if held
                  else "."))
    image = Image("dataset", "dataset size per iteration per sub-task",
                   caption if growth else "No DAgger run: the run has no growth.json (or it lists no iterations).",
                   png)
    if not growth:
        return Section("Dataset growth", [image, Text("No DAgger run (no growth.json, or it lists no "
                                                        "iterations).")]), image
    rows = [[str(it.iteration), _count(it.d_h), *(_count(it.d_g.get(s, 0.0)) for s in subtasks),
             _count(it.added_d_h), *(_count(it.added_d_g.get(s, 0.0)) for s in subtasks),
             _count(it.interventions), _count(it.expert_labelled_frames)] for it in growth]
    header = ["iteration", "D_h", *(f"D_g {s}" for s in subtasks), "added D_h", *(f"added D_g {s}" for s in subtasks),
              "interventions", "expert-labelled frames"]
    blocks = [image, Table(header, rows, "Frames per dataset, cumulative and added.")]
    decided = [it for it in growth if it.learner_frames is not None and it.meta_agreed is not None]
    if decided:
        def agreed(it: GrowthIteration, keys: Sequence[str]) -> str:
            return _pct(int(sum(it.meta_agreed.get(k, 0) for k in keys)),
                        int(sum(it.learner_frames.get(k, 0) for k in keys)))

        blocks.append(Table(
            ["iteration", *subtasks, "all"],
            [[str(it.iteration), *(agreed(it, [s]) for s in subtasks), agreed(it, subtasks)] for it in decided],
            "What D_h is made of: of the iteration's frames on which the learner's meta-controller chose a "
            "sub-task (the previous iteration's policy), those on which it named mu*, per mu*; every other "
            "one joined D_h."))
    if meta is not None and meta.frames:
        blocks.append(_meta_table(meta))
        if held:
            blocks.append(Table(
                ["iteration", "frames", "driving policy", "its mistakes (D_h)", "the warm start's", "ratio"],
                [[str(r["iteration"]), _count(r["frames"]), r["driving_policy"], _count(r["driving"]),
                  _count(r["warm_start"]), _fmt(r["ratio"], 2)] for r in held],
                "D_h held to the situations: on each iteration's frames, the meta-controller mistakes of the "
                "policy that drove them (the D_h it added, counted on these frames) against the warm start's on "
                "the same frames. Added D_h rises when an iteration's situations are harder whatever the policy; "
                "the ratio falls only when the policy errs less than the warm start would there."))
    return Section("Dataset growth", blocks), image


def _baseline_rate(success: dict[str, tuple[int, int]]) -> float | None:
    """Mean success rate over the success scenarios present (over all scenarios if none is)."""
    cells = [v for k, v in success.items() if k in SUCCESS_SCENARIOS and v[1]] or [v for v in success.values() if v[1]]
    return sum(s / n for s, n in cells) / len(cells) if cells else None


def _baselines_section(methods: list[BaselineMethod] | None, run_dir: Path) -> tuple[Section, Image | None]:
    if methods is None:
        return Section("Baselines", [Text(f"The baselines were not run (no baselines.json). Run them with "
                                            f"`crowdpilot baselines {run_dir}`.")]), None
    lines = []
    for m in methods:
        points = [(it.cumulative_expert_labelled_frames, r) for it in m.iterations
                  if it.cumulative_expert_labelled_frames is not None and (r := _baseline_rate(it.success)) is not None]
        lines.append((m.label, [x for x, _ in points], [y for _, y in points]))
    png = figures.baselines_png(lines, "success rate (mean over confronting, crossing)")
    image = Image("baselines", "success vs expert-labelled frames per method",
                   "Success rate (mean over confronting and crossing) against cumulative expert-labelled frames, "
                   "one line per method.", png)
    blocks: list = [image]
    for m in methods:
        scenarios = _ordered_scenarios(s for it in m.iterations for s in it.success)
        rows = []
        for it in m.iterations:
            rate = _baseline_rate(it.success)
            rows.append([str(it.iteration), _count(it.expert_labelled_frames),
                         _count(it.cumulative_expert_labelled_frames), _count(it.interventions),
                         _fmt(it.collect_s), _fmt(it.train_s), _fmt(it.wall_s),
                         *(_ratio(*it.success[s]) if s in it.success else NONE for s in scenarios),
                         _fmt(rate, 3)])
        header = ["iteration", "expert-labelled frames", "cumulative", "interventions", "collect (s)", "train (s)",
                  "wall (s)", *scenarios, "mean success rate"]
        blocks.append(Table(header, rows, f"{m.label} (`{m.key}`)"))
    return Section("Baselines", blocks), image


def _social_section(ev: Evaluation, labels: list[str]) -> Section:
    by_policy = _group(ev.attempts, "policy")
    rows = []
    for p, label in zip(ev.policies, labels, strict=True):
        these = by_policy.get((p,), [])
        collisions = sum(bool(a.metrics.get("collision", a.outcome == "collision")) for a in these)
        rows.append([label, str(len(these)), str(collisions),
                     *(_fmt(_mean(a.metrics.get(key) for a in these), digits) for key, _, digits in SOCIAL_METRICS)])
    header = ["policy", "attempts", "collisions", *(h for _, h, _ in SOCIAL_METRICS)]
    caption = ("Per policy over all its attempts (all roads and scenarios); means skip values that are not finite "
               "(no pedestrian met: infinite distance).")
    return Section("Social navigation", [Table(header, rows, caption)])


def _meta_section(ev: Evaluation, labels: list[str]) -> Section | None:
    """How often each policy's meta-controller named the encounter it drove through (``metrics``'
    ``encounter_frames`` and ``encounter_frames_named`` of each attempt); None for older records."""
    scenarios = [s for s in SUBTASKS if s != SubTask.PATH_FOLLOWING.slug]
    groups = _group(ev.attempts, "policy", "scenario")
    rows, seen = [], False
    for p, label in zip(ev.policies, labels, strict=True):
        cells = []
        for s in scenarios:
            these = [a for a in groups.get((p, s), []) if isinstance(a.metrics.get("encounter_frames"), int)]
            frames = sum(a.metrics["encounter_frames"] for a in these)
            named = sum(int(a.metrics.get("encounter_frames_named", 0)) for a in these)
            seen = seen or bool(frames)
            cells.append(f"{named}/{frames} ({100 * named / frames:.0f}%)" if frames else "-")
        rows.append([label, *cells])
    if not seen:
        return None
    caption = ("Of the frames the learner drove while an encounter was the sub-task (mu* not path following), "
               "those on which its meta-controller named it. A sub-task's head acts only when it is named: "
               "an oncoming walker named pedestrian following or path following is not passed aside.")
    return Section("The meta-controller on the encounters", [Table(["policy", *scenarios], rows, caption)])


TAKEOVER_KINDS = (  # (prefix of the gate's reason, column header)
    ("predicted to come within", "too close to a person"),
    ("about to leave the path", "leaving the path"),
    ("action differs", "far from the expert's action"),
)


def _takeover_section(ev: Evaluation, labels: list[str]) -> Section:
    by_policy = _group(ev.attempts, "policy")
    rows = []
    for p, label in zip(ev.policies, labels, strict=True):
        taken = [a for a in by_policy.get((p,), []) if a.outcome == "intervention"]
        counts = [sum(bool(a.takeover_reason and a.takeover_reason.startswith(prefix)) for a in taken)
                  for prefix, _ in TAKEOVER_KINDS]
        rows.append([label, str(len(taken)), *map(str, counts), str(len(taken) - sum(counts))])
    header = ["policy", "takeovers", *(h for _, h in TAKEOVER_KINDS), "other or not recorded"]
    caption = ("The gate's reason for each attempt's takeover (`takeover_reason` in `attempts.jsonl`): the "
               "learner's action, held for the gate's horizon, was predicted to break a person's clearance or "
               "leave the path, or stayed far from the expert's for a second.")
    return Section("Why the expert took over", [Table(header, rows, caption)])


def _clips_section(clips: list[ClipRecord] | None, run_dir: Path) -> Section:
    if clips is None:
        return Section("Clips", [Text("No clips (no clips.json).")])
    blocks: list = []
    for c in clips:
        path = run_dir / c.file
        caption = f"{c.policy} · {c.road} · {c.scenario} · attempt {c.attempt} · {c.outcome}"
        caption += f": {c.caption}" if c.caption else ""
        if path.is_file():
            blocks.append(Clip(path, caption))
        else:
            blocks.append(Text(f"Clip `{c.file}` ({caption}) is listed in clips.json but its file is missing; "
                                "skipped."))
    return Section("Clips", blocks or [Text("clips.json lists no clips.")])


def _run_section(run: RunRecord) -> Section:
    versions = [[str(k), str(v)] for k, v in run.versions.items()]
    stages = []
    for name, st in run.stages.items():
        st = st if isinstance(st, dict) else {}
        seconds = st.get("seconds")
        stages.append([str(name), "yes" if st.get("done") else "no",
                       _fmt(seconds if isinstance(seconds, int | float) and not isinstance(seconds, bool) else None)])
    return Section("Run", [
        Text("Configuration (`run.json` `config`):"),
        Code(json.dumps(run.config, indent=2, ensure_ascii=False)),
        Table(["package", "version"], versions, "Versions."),
        Table(["stage", "done", "seconds"], stages, "Stage timings.", labels=2)])


# --- the entry point -----------------------------------------------------------------------------------------


def _write(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def build_report(run_dir: str | Path, out_dir: str | Path | None = None) -> ReportPaths:
    """Write ``report.html`` and ``report.md`` (with ``figures/*.png``) for ``run_dir`` into ``out_dir``
    (default ``run_dir/report``); RunError if the run has no run.json, no evaluation or a malformed file."""
    run_dir = Path(run_dir)
    out_dir = Path(out_dir) if out_dir is not None else run_dir / "report"
    run = load_run(run_dir)
    ev = load_evaluation(run_dir)
    growth, methods, clips = load_growth(run_dir), load_baselines(run_dir), load_clips(run_dir)
    labels = _policy_labels(ev)

    trend = _trend(ev, labels)  # per policy: all scenarios, and the paired test against the first
    trend_section, trend_image = _trend_section(ev, labels, trend)
    success, success_image = _success_section(ev, labels)
    twi, twi_image = _twi_section(ev, labels)
    dataset, dataset_image = _growth_section(growth, load_meta_mistakes(run_dir))
    baselines, baselines_image = _baselines_section(methods, run_dir)
    images = [im for im in (trend_image, success_image, twi_image, dataset_image, baselines_image) if im is not None]
    ceiling = _ceiling_section(run_dir, ev, labels)
    meta = _meta_section(ev, labels)
    crowds = _crowds_section(run_dir, ev, labels)
    sections = [trend_section, *([ceiling] if ceiling else []), success, twi, dataset, baselines,
                _social_section(ev, labels), *([crowds] if crowds else []),
                _takeover_section(ev, labels), *([meta] if meta else []), _clips_section(clips, run_dir),
                _run_section(run)]
    found = [n for n in ("run.json", "evaluation.json", "growth.json", "baselines.json", "clips.json")
             if (run_dir / n).is_file()]
    absent = [n for n in ("growth.json", "baselines.json", "clips.json") if n not in found]
    sources = f"Run `{run_dir.resolve()}`, generated from {', '.join(f'`{n}`' for n in found)}"
    sources += f" (absent: {', '.join(f'`{n}`' for n in absent)})." if absent else "."
    intro = [Text(sources), Text(_summary(ev, labels, trend))]
    title = "crowdpilot run report"

    try:
        (out_dir / "figures").mkdir(parents=True, exist_ok=True)
        figure_paths = []
        for im in images:
            figure_paths.append(out_dir / "figures" / f"{im.name}.png")
            _write(figure_paths[-1], im.png)
        html_path, md_path = out_dir / "report.html", out_dir / "report.md"
        _write(html_path, render_html(title, intro, sections).encode("utf-8"))
        _write(md_path, render_markdown(title, intro, sections, out_dir).encode("utf-8"))
    except OSError as e:
        raise RunError(f"{out_dir}: cannot write the report ({e.strerror or e})") from e
    return ReportPaths(html=html_path, markdown=md_path, figures=figure_paths)
