"""The run report: a run directory's evaluation, dataset growth, baselines and clips as figures and tables.

:func:`build_report` writes ``report.html``, self-contained (figures and clips as base64 data URIs, inline CSS,
no external links), and ``report.md``, which references its figures in ``figures/*.png`` beside it and the clips
by relative path. Both carry the same sections. It reads only ``run.json`` and ``evaluation.json`` (required) and
``growth.json``, ``baselines.json`` and ``clips.json`` (optional) of the run directory; the same files give the
same bytes.

Units: times in seconds, distances in metres, jerk in m/s^3, fractions of steps in 0..1.
"""

from __future__ import annotations

import base64
import html
import json
import math
import os
import statistics
from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from crowdpilot.errors import RunError
from crowdpilot.evaluation import figures
from crowdpilot.evaluation.stats import CONFIDENCE, PairedChange, paired_change, wilson_interval
from crowdpilot.labels import SUCCESS_TASKS, TWI_TASKS, SubTask

SUBTASKS = tuple(s.slug for s in SubTask)
SUCCESS_SCENARIOS, TWI_SCENARIOS = SUCCESS_TASKS, TWI_TASKS
FORMAT_VERSION = 1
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


# --- reading the run directory -------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Attempt:
    policy: str
    iteration: int | None
    road: str
    scenario: str
    attempt: int  # its index on the road: with road and scenario, the seed (the same people for every policy)
    outcome: str
    success: bool
    twi_s: float
    censored: bool
    walk_time_s: float | None
    metrics: dict[str, Any]
    takeover_reason: str | None = None  # the gate's words; None: no takeover, or not recorded


def _read_json(path: Path, missing: str | None = None) -> dict | None:
    """The JSON object in ``path``; None if the file is absent and ``missing`` is None, else RunError(missing)."""
    if not path.is_file():
        if missing is None:
            return None
        raise RunError(missing)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise RunError(f"{path}: not readable JSON ({e})") from e
    if not isinstance(data, dict):
        raise RunError(f"{path}: expected a JSON object, found {type(data).__name__}")
    return data


def _check_version(path: Path, data: dict, required: bool = True) -> None:
    if "format_version" not in data and not required:
        return
    version = data.get("format_version")
    if version != FORMAT_VERSION or isinstance(version, bool):
        raise RunError(f"{path}: format_version is {version!r}, this crowdpilot reads {FORMAT_VERSION}")


def _field(obj: dict, key: str, kind: type | tuple[type, ...], path: Path, where: str, default: Any = ...) -> Any:
    """``obj[key]`` checked to be of ``kind`` (a bool is no number); RunError naming ``path`` and ``where.key``."""
    if key not in obj:
        if default is not ...:
            return default
        raise RunError(f"{path}: {where}{key} is missing")
    value = obj[key]
    kinds = kind if isinstance(kind, tuple) else (kind,)
    if not isinstance(value, kinds) or (isinstance(value, bool) and bool not in kinds):
        names = " or ".join(k.__name__ for k in kinds)
        raise RunError(f"{path}: {where}{key} is {value!r}, expected {names}")
    return value


def _number(obj: dict, key: str, path: Path, where: str, default: Any = ...) -> float | None:
    """A number (None allowed only where there is a ``default``)."""
    kinds = (int, float) if default is ... else (int, float, type(None))
    value = _field(obj, key, kinds, path, where, default)
    return None if value is None else float(value)


def _frames(obj: dict, key: str, path: Path, where: str) -> dict[str, float]:
    """A ``{sub-task: frames}`` object, every value checked to be a number."""
    counts = _field(obj, key, dict, path, where)
    return {str(s): _number(counts, s, path, f"{where}{key}.") for s in counts}


def _load_run(run_dir: Path) -> dict:
    path = run_dir / "run.json"
    run = _read_json(path, f"{run_dir}: not a crowdpilot run (no run.json)")
    _check_version(path, run)
    kind = run.get("kind", "crowdpilot-run")
    if kind != "crowdpilot-run":
        raise RunError(f"{path}: kind is {kind!r}, expected 'crowdpilot-run'")
    for key in ("config", "versions", "stages"):
        _field(run, key, dict, path, "", {})
    return run


@dataclass(frozen=True)
class _Evaluation:
    policies: list[str]
    roads: list[str]
    walking_speed_mps: float | None
    attempts: list[_Attempt]


def _load_evaluation(run_dir: Path, name: str = "evaluation.json") -> _Evaluation:
    path = run_dir / name
    data = _read_json(path, f"{path}: the run has no evaluation yet; run it with `crowdpilot demo` or "
                            f"`crowdpilot evaluate`")
    _check_version(path, data)
    attempts = []
    for k, a in enumerate(_field(data, "attempts", list, path, "")):
        where = f"attempts[{k}]."
        if not isinstance(a, dict):
            raise RunError(f"{path}: attempts[{k}] is {a!r}, expected an object")
        attempts.append(_Attempt(
            policy=_field(a, "policy", str, path, where), iteration=_field(a, "iteration", (int, type(None)), path,
                                                                            where, None),
            road=_field(a, "road", str, path, where), scenario=_field(a, "scenario", str, path, where),
            attempt=_field(a, "attempt", int, path, where),
            outcome=_field(a, "outcome", str, path, where), success=_field(a, "success", bool, path, where),
            twi_s=_number(a, "twi_s", path, where), censored=_field(a, "censored", bool, path, where),
            walk_time_s=_number(a, "walk_time_s", path, where, None), metrics=_field(a, "metrics", dict, path, where),
            takeover_reason=_field(a, "takeover_reason", (str, type(None)), path, where, None)))
    policies = _ordered(_field(data, "policies", list, path, ""), (a.policy for a in attempts))
    roads = _ordered(_field(data, "roads", list, path, ""), (a.road for a in attempts))
    return _Evaluation(policies, roads, _number(data, "walking_speed_mps", path, "", None), attempts)


def _ordered(listed: Sequence, seen: Iterable[str]) -> list[str]:
    """``listed`` (as strings) followed by the names in ``seen`` it lacks, in order of appearance."""
    out = [str(x) for x in listed]
    for name in seen:
        if name not in out:
            out.append(name)
    return out


def _load_growth(run_dir: Path) -> list[dict] | None:
    """Growth iterations with cumulative and added frames (added ones derived from the cumulative where absent)."""
    path = run_dir / "growth.json"
    data = _read_json(path)
    if data is None:
        return None
    _check_version(path, data, required=False)
    out: list[dict] = []
    for k, it in enumerate(_field(data, "iterations", list, path, "")):
        where = f"iterations[{k}]."
        if not isinstance(it, dict):
            raise RunError(f"{path}: iterations[{k}] is {it!r}, expected an object")
        d_g = _frames(it, "d_g", path, where)
        prev = out[-1] if out else {"d_h": 0.0, "d_g": {}}
        added_d_g = _frames(it, "added_d_g", path, where) if "added_d_g" in it else None
        out.append({
            "iteration": _field(it, "iteration", int, path, where), "d_h": _number(it, "d_h", path, where),
            "d_g": d_g,
            "added_d_h": _number(it, "added_d_h", path, where, None),
            "added_d_g": added_d_g if added_d_g is not None else {s: v - prev["d_g"].get(s, 0.0)
                                                                  for s, v in d_g.items()},
            "interventions": _number(it, "interventions", path, where, None),
            "expert_labelled_frames": _number(it, "expert_labelled_frames", path, where, None),
            **{k: _frames(it, k, path, where) if k in it else None for k in ("learner_frames", "meta_agreed")}})
        if out[-1]["added_d_h"] is None:
            out[-1]["added_d_h"] = out[-1]["d_h"] - prev["d_h"]
    return out


def _load_meta_mistakes(run_dir: Path) -> dict | None:
    """``growth.json``'s ``meta_mistakes`` (every policy's meta-controller on the run's learner
    frames), or None where the run has none (runs made before it was recorded)."""
    path = run_dir / "growth.json"
    data = _read_json(path)
    if data is None or "meta_mistakes" not in data:
        return None
    block = _field(data, "meta_mistakes", dict, path, "")
    frames = _frames(block, "frames", path, "meta_mistakes.")
    mistakes = _field(block, "mistakes", dict, path, "meta_mistakes.")
    every = int(_number(block, "every", path, "meta_mistakes.", 1.0) or 1)
    return {"every": every, "frames": frames,
            "mistakes": {str(p): _frames(mistakes, p, path, "meta_mistakes.mistakes.") for p in mistakes}}


def _load_baselines(run_dir: Path) -> list[dict] | None:
    """Per method: key, label and its iterations (fields as in baselines.json, checked)."""
    path = run_dir / "baselines.json"
    data = _read_json(path)
    if data is None:
        return None
    _check_version(path, data)
    methods = []
    for key, m in _field(data, "methods", dict, path, "").items():
        if not isinstance(m, dict):
            raise RunError(f"{path}: methods.{key} is {m!r}, expected an object")
        iterations = []
        for k, it in enumerate(_field(m, "iterations", list, path, f"methods.{key}.")):
            where = f"methods.{key}.iterations[{k}]."
            if not isinstance(it, dict):
                raise RunError(f"{path}: {where[:-1]} is {it!r}, expected an object")
            success = {}
            for scenario, cell in _field(it, "success", dict, path, where, {}).items():
                if not isinstance(cell, dict):
                    raise RunError(f"{path}: {where}success.{scenario} is {cell!r}, expected an object")
                success[scenario] = (int(_number(cell, "successes", path, f"{where}success.{scenario}.")),
                                     int(_number(cell, "attempts", path, f"{where}success.{scenario}.")))
            row = {name: _number(it, name, path, where, None) for name in (
                "expert_labelled_frames", "cumulative_expert_labelled_frames", "interventions", "collect_s",
                "train_s", "wall_s")}
            row["iteration"] = _field(it, "iteration", int, path, where)
            row["success"] = success
            iterations.append(row)
        methods.append({"key": key, "label": str(m.get("label", key)), "iterations": iterations})
    return methods


def _load_clips(run_dir: Path) -> list[dict] | None:
    path = run_dir / "clips.json"
    data = _read_json(path)
    if data is None:
        return None
    _check_version(path, data, required=False)
    clips = []
    for k, c in enumerate(_field(data, "clips", list, path, "")):
        if not isinstance(c, dict):
            raise RunError(f"{path}: clips[{k}] is {c!r}, expected an object")
        clips.append({"file": _field(c, "file", str, path, f"clips[{k}]."), **{
            key: str(c.get(key, "?")) for key in ("policy", "road", "scenario", "attempt", "outcome")},
            "caption": str(c.get("caption", ""))})
    return clips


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


def _policy_labels(ev: _Evaluation) -> list[str]:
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


def _group(attempts: Iterable[_Attempt], *keys: str) -> dict[tuple, list[_Attempt]]:
    out: dict[tuple, list[_Attempt]] = defaultdict(list)
    for a in attempts:
        out[tuple(getattr(a, k) for k in keys)].append(a)
    return out


# --- the document: sections of blocks, rendered to HTML and to Markdown ----------------------------------------


@dataclass(frozen=True)
class _Text:
    text: str  # `code` spans allowed


@dataclass(frozen=True)
class _Code:
    text: str


@dataclass(frozen=True)
class _Table:
    header: Sequence[str]
    rows: Sequence[Sequence[str]]
    caption: str = ""
    labels: int = 1  # leading label columns; the others hold numbers


@dataclass(frozen=True)
class _Image:
    name: str  # figures/<name>.png
    title: str
    caption: str
    png: bytes


@dataclass(frozen=True)
class _Clip:
    path: Path
    caption: str


@dataclass
class _Section:
    title: str
    blocks: list = field(default_factory=list)


def _inline_html(text: str) -> str:
    parts = text.split("`")
    return "".join(f"<code>{html.escape(p)}</code>" if k % 2 else html.escape(p) for k, p in enumerate(parts))


CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", sans-serif; max-width: 1150px; margin: 2em auto;
       padding: 0 1em; color: #222; line-height: 1.45; }
h1 { border-bottom: 2px solid #444; } h2 { border-bottom: 1px solid #bbb; margin-top: 2em; }
table { border-collapse: collapse; margin: 0.6em 0 1.2em; font-size: 0.9em; }
th, td { border: 1px solid #999; padding: 0.2em 0.55em; text-align: right; }
th { background: #eee; } td.l { text-align: left; } caption { text-align: left; font-style: italic; padding: 0.2em 0; }
figure { margin: 1em 0; } figure img { max-width: 100%; } figcaption { font-style: italic; font-size: 0.9em; }
video { max-width: 100%; width: 480px; background: #000; }
pre { background: #f5f5f5; border: 1px solid #ccc; padding: 0.8em; overflow-x: auto; font-size: 0.85em; }
code { background: #f2f2f2; padding: 0 0.2em; }
"""


def _html(title: str, intro: list, sections: list[_Section]) -> str:
    out = ["<!DOCTYPE html>", '<html lang="en">', "<head>", '<meta charset="utf-8">',
           f"<title>{html.escape(title)}</title>", f"<style>{CSS}</style>", "</head>", "<body>",
           f"<h1>{html.escape(title)}</h1>"]
    out += [_html_block(b) for b in intro]
    for section in sections:
        out.append(f"<h2>{html.escape(section.title)}</h2>")
        out += [_html_block(b) for b in section.blocks]
    out += ["</body>", "</html>", ""]
    return "\n".join(out)


def _html_block(block: Any) -> str:
    if isinstance(block, _Text):
        return f"<p>{_inline_html(block.text)}</p>"
    if isinstance(block, _Code):
        return f"<pre>{html.escape(block.text)}</pre>"
    if isinstance(block, _Table):
        rows = ["<table>"]
        if block.caption:
            rows.append(f"<caption>{_inline_html(block.caption)}</caption>")
        rows.append("<tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in block.header) + "</tr>")
        for row in block.rows:
            rows.append("<tr>" + "".join(f'<td class="l">{html.escape(c)}</td>' if k < block.labels
                                         else f"<td>{html.escape(c)}</td>" for k, c in enumerate(row)) + "</tr>")
        rows.append("</table>")
        return "\n".join(rows)
    if isinstance(block, _Image):
        data = base64.b64encode(block.png).decode("ascii")
        return (f'<figure><img alt="{html.escape(block.title)}" src="data:image/png;base64,{data}">'
                f"<figcaption>{_inline_html(block.caption)}</figcaption></figure>")
    if isinstance(block, _Clip):
        data = base64.b64encode(block.path.read_bytes()).decode("ascii")
        return (f'<figure><video controls preload="metadata"><source src="data:video/mp4;base64,{data}" '
                f'type="video/mp4"></video><figcaption>{_inline_html(block.caption)}</figcaption></figure>')
    raise TypeError(f"no HTML for {block!r}")


def _md(title: str, intro: list, sections: list[_Section], out_dir: Path) -> str:
    out = [f"# {title}", ""]
    for b in intro:
        out += [_md_block(b, out_dir), ""]
    for section in sections:
        out += [f"## {section.title}", ""]
        for b in section.blocks:
            out += [_md_block(b, out_dir), ""]
    return "\n".join(out)


def _md_text(text: str) -> str:
    """``text`` with ``<`` and ``&`` outside `code` spans escaped, so it cannot turn into raw HTML."""
    parts = text.split("`")
    return "`".join(p if k % 2 else p.replace("&", "&amp;").replace("<", "&lt;") for k, p in enumerate(parts))


def _md_cell(text: str) -> str:
    return _md_text(text).replace("|", "\\|").replace("\n", " ")


def _md_block(block: Any, out_dir: Path) -> str:
    if isinstance(block, _Text):
        return _md_text(block.text)
    if isinstance(block, _Code):
        return f"```json\n{block.text}\n```"
    if isinstance(block, _Table):
        lines = [f"*{_md_text(block.caption)}*", ""] if block.caption else []
        lines.append("| " + " | ".join(_md_cell(h) for h in block.header) + " |")
        lines.append("|" + "|".join(":---" if k < block.labels else "---:" for k in range(len(block.header))) + "|")
        lines += ["| " + " | ".join(_md_cell(c) for c in row) + " |" for row in block.rows]
        return "\n".join(lines)
    if isinstance(block, _Image):
        return f"![{block.title}](figures/{block.name}.png)\n\n*{_md_text(block.caption)}*"
    if isinstance(block, _Clip):
        try:
            target = Path(os.path.relpath(block.path, out_dir)).as_posix()
        except ValueError:  # another drive
            target = block.path.as_posix()
        return f"[{_md_text(block.caption).replace('[', '(').replace(']', ')')}]({target.replace(' ', '%20')})"
    raise TypeError(f"no Markdown for {block!r}")


# --- the sections --------------------------------------------------------------------------------------------


def _n(k: int, stem: str, one: str = "", many: str = "s") -> str:
    return f"{k} {stem}{one if k == 1 else many}"


def _summary(ev: _Evaluation, labels: list[str], trend: list[_TrendRow]) -> str:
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


def _success_section(ev: _Evaluation, labels: list[str]) -> tuple[_Section, _Image]:
    groups = _group(ev.attempts, "scenario", "policy", "road")
    counts = {k: (sum(a.success for a in v), len(v)) for k, v in groups.items()}
    png = figures.successes_png(counts, ev.policies, labels, ev.roads, SUCCESS_SCENARIOS)
    image = _Image("successes", "successful attempts per road per policy",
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
    table = _Table(["policy", "road", *scenarios], rows, "Successful attempts / attempts per policy, road and "
                   "scenario (success is the metric of confronting and crossing; shown for all).", labels=2)
    outcomes = sorted({a.outcome for a in ev.attempts})
    by_policy = _group(ev.attempts, "policy")
    outcome_rows = [[label, str(len(by_policy.get((p,), []))),
                     *(str(sum(a.outcome == o for a in by_policy.get((p,), []))) for o in outcomes)]
                    for p, label in zip(ev.policies, labels, strict=True)]
    outcome_table = _Table(["policy", "attempts", *outcomes], outcome_rows, "How the attempts ended, per policy.")
    return _Section("Successful attempts per road", [image, table, outcome_table]), image


def _ceiling_section(run_dir: Path, ev: _Evaluation, labels: list[str]) -> _Section | None:
    """The scripted expert driving the same attempts (``expert/evaluation.json``): the ceiling,
    beside the last policy, with 95% intervals."""
    if not (run_dir / "expert" / "evaluation.json").is_file():
        return None
    expert = _load_evaluation(run_dir / "expert")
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
    table = _Table(["scenario", "expert (ceiling)", label], rows,
                   "The scripted expert through the same protocol (the same roads, seeds and people; it drives, "
                   "nobody watches) against the last policy: successful attempts with 95% Wilson intervals, and "
                   "the median time without intervention as a share of the road's walking time.")
    return _Section("The expert through the same protocol", [table])


def _crowds_section(run_dir: Path, ev: _Evaluation, labels: list[str]) -> _Section | None:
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
        orca["expert"] = _load_evaluation(run_dir / "expert").attempts
    drives = [("ORCA walkers", orca)]
    for folder in folders:
        crowd = {"policy": [a for a in _load_evaluation(folder).attempts if a.policy == last]}
        if (folder / "expert" / "evaluation.json").is_file():
            crowd["expert"] = _load_evaluation(folder / "expert").attempts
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
    table = _Table(["people", "driver", *scenarios, "collisions (the car standing)", "mean min surface distance (m)",
                    "mean intimate fraction", "against ORCA alone (paired)"], rows,
                   "The same test attempts (roads, seeds, encounters) with real recorded people walking beside "
                   "the ORCA walkers, moving exactly as recorded and not making room for the car: successful "
                   "attempts with 95% Wilson intervals, and what changed against the ORCA walkers alone on the "
                   "same attempts (exact McNemar test). Collisions count every attempt of every scenario; in "
                   "brackets those where a person walked into the car as it stood.", labels=2)
    return _Section("Among recorded people", [table])


def _interval(s: int, n: int) -> str:
    if not n:
        return NONE
    lo, hi = wilson_interval(s, n)
    return f"{s}/{n} ({100 * s / n:.0f}%; {100 * lo:.0f}-{100 * hi:.0f}%)"


def _outcomes(ev: _Evaluation, policy: str) -> dict[tuple[str, str, int], bool]:
    """Success per attempt (road, scenario, attempt index) of ``policy``: the same key is the same seed,
    so the same people, for every policy."""
    return {(a.road, a.scenario, a.attempt): a.success for a in ev.attempts if a.policy == policy}


def _trend(ev: _Evaluation, labels: list[str]) -> list[_TrendRow]:
    """(label, successes, attempts, change against the first policy or None) per policy, all scenarios."""
    first = _outcomes(ev, ev.policies[0]) if ev.policies else {}
    out = []
    for k, (p, label) in enumerate(zip(ev.policies, labels, strict=True)):
        mine = _outcomes(ev, p)
        out.append((label, sum(mine.values()), len(mine), paired_change(mine, first) if k else None))
    return out


def _trend_section(ev: _Evaluation, labels: list[str],
                   trend: list[_TrendRow]) -> tuple[_Section, _Image]:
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
    image = _Image("trend", "success rate over the iterations",
                   f"Success rate per policy over all roads, per scenario and for all scenarios together, with "
                   f"{pct} Wilson intervals (success: the episode ended at its goal with no takeover).", png)
    rows = []
    for j, (label, s, n, change) in enumerate(trend):
        vs = [NONE, NONE] if change is None else [f"+{change.gained} / -{change.lost} of {change.paired}",
                                                   f"{change.p_value:.2f}"]
        rows.append([label, *(_interval(*rates[sc][j]) for sc in scenarios), _interval(s, n), *vs])
    table = _Table(["policy", *scenarios, "all", "against the first policy: gained / lost", "McNemar p"], rows,
                   f"Successful attempts / attempts ({pct} Wilson interval) per policy and scenario over all roads, "
                   "and each policy against the first on the same attempts (same road, scenario and seed): the "
                   "attempts it won that the first lost, those it lost, and the two-sided p of the exact McNemar "
                   "test on them.")
    sizes = [n for name in scenarios for _, n in rates[name] if n]
    n = statistics.median_low(sizes) if sizes else 0
    lo, hi = wilson_interval(n // 2, n) if n else (0.0, 1.0)
    text = _Text(f"How far to trust a trend: with {n} attempts a scenario's rate near one half is known to about "
                 f"+-{50 * (hi - lo):.0f} percentage points (its interval). Policies are compared on the same "
                 "attempts; p below 0.05 says the difference is unlikely under no change (with several policies "
                 "compared, one in twenty such calls is wrong by chance).")
    return _Section("Success over the iterations", [image, table, text]), image


def _twi_section(ev: _Evaluation, labels: list[str]) -> tuple[_Section, _Image]:
    twi = [a for a in ev.attempts if a.scenario in TWI_SCENARIOS]
    groups = _group(twi, "scenario", "policy", "road")
    samples = {k: [(a.twi_s, a.censored) for a in v] for k, v in groups.items()}
    walks = {k: w for k, v in _group(twi, "scenario", "road").items()
             if (w := _mean(a.walk_time_s for a in v)) is not None}
    png = figures.twi_png(samples, walks, ev.policies, labels, ev.roads, TWI_SCENARIOS)
    image = _Image("twi", "time without intervention per road per policy",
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
    table = _Table(["policy", "road", "scenario", "attempts", "median (s)", "mean (s)", "min (s)", "max (s)",
                    "censored"], rows, "Time without intervention per policy, road and scenario; censored attempts "
                   "count at their (lower-bound) time.", labels=3)
    all_walks = _group(ev.attempts, "road", "scenario")
    speed = f" at {ev.walking_speed_mps:g} m/s" if ev.walking_speed_mps else ""
    walk_rows = [[road, s, str(len(v)), _fmt(_mean(a.walk_time_s for a in v))]
                 for road in ev.roads for s in _ordered_scenarios(a.scenario for a in ev.attempts)
                 if (v := all_walks.get((road, s)))]
    walk_table = _Table(["road", "scenario", "attempts", "mean walking time (s)"], walk_rows,
                        f"Walking time of each road's routes (route length / walking speed{speed}), mean over "
                        "its attempts.", labels=2)
    return _Section("Time without intervention", [image, table, walk_table]), image


def _ordinal(n: int) -> str:
    return {2: "second", 3: "third"}.get(n, f"{n}th")


def against_warm_start(meta: dict) -> list[dict]:
    """D_h held to the situations: per learner iteration ``i`` of ``meta`` (``growth.json``'s
    ``meta_mistakes``, its policies in iteration order, the warm start first), the mistakes on
    iteration i's frames of the policy that drove them (the ``i``-th, policy i-1) and of the warm
    start, and their ratio (None where the warm start made none; 1 for iteration 1 by construction).

    Added D_h rises when an iteration's situations are harder whatever the policy; the ratio
    falls only when the driving policy errs less than the warm start would on the same frames.
    """
    names = list(meta["mistakes"])
    rows = []
    for key in sorted(meta["frames"], key=int):
        i = int(key)
        if i < 1 or i > len(names):
            continue
        driving, warm = meta["mistakes"][names[i - 1]].get(key), meta["mistakes"][names[0]].get(key)
        if driving is None or warm is None:
            continue
        rows.append({"iteration": i, "frames": meta["frames"][key], "driving_policy": names[i - 1],
                     "driving": driving, "warm_start": warm, "ratio": driving / warm if warm else None})
    return rows


def _meta_table(meta: dict) -> _Table:
    iterations = sorted(meta["frames"], key=int)

    def cell(k: float | None, n: float) -> str:
        return _pct(int(k), int(n)) if k is not None else "-"

    rows = []
    for policy, counts in meta["mistakes"].items():
        total = sum(counts.get(i, 0.0) for i in iterations)
        rows.append([policy, *(cell(counts.get(i), meta["frames"][i]) for i in iterations),
                     cell(total, sum(meta["frames"].values()))])
    header = ["policy", *(f"iteration {i}'s frames ({_count(meta['frames'][i])})" for i in iterations), "all"]
    return _Table(header, rows,
                  "Every policy's meta-controller on the same frames: each iteration's learner frames"
                  + (f" (every {_ordinal(meta['every'])} one)" if meta["every"] > 1 else "")
                  + ", and the frames among them on which it names another sub-task than mu*. Added D_h counts "
                  "each policy on the states it drove into (policy i-1 on iteration i's frames, up to video "
                  "compression), which change from iteration to iteration; here they are held fixed. A "
                  "policy's own iterations' frames were in its training data; the later ones were not.")


def _growth_section(growth: list[dict] | None, meta: dict | None = None) -> tuple[_Section, _Image]:
    subtasks = _ordered_scenarios(s for it in growth or [] for s in (*it["d_g"], *it["added_d_g"]))
    held = against_warm_start(meta) if growth and meta is not None and meta["frames"] else []
    png = figures.dataset_png(growth or None, subtasks, held)
    caption = ("Dataset size (frames) per iteration per sub-task: cumulative D_h (meta-controller) and D_g per "
               "sub-task, and frames added per iteration (iteration 0 is the demonstrations; that axis is "
               "logarithmic when the additions differ by more than 50 times)"
               + ("; right, D_h held to the situations: on each learner iteration's frames the meta-controller "
                  "mistakes of the policy that drove them against the warm start's, and their ratio." if held
                  else "."))
    image = _Image("dataset", "dataset size per iteration per sub-task",
                   caption if growth else "No DAgger run: the run has no growth.json (or it lists no iterations).",
                   png)
    if not growth:
        return _Section("Dataset growth", [image, _Text("No DAgger run (no growth.json, or it lists no "
                                                        "iterations).")]), image
    rows = [[str(it["iteration"]), _count(it["d_h"]), *(_count(it["d_g"].get(s, 0.0)) for s in subtasks),
             _count(it["added_d_h"]), *(_count(it["added_d_g"].get(s, 0.0)) for s in subtasks),
             _count(it["interventions"]), _count(it["expert_labelled_frames"])] for it in growth]
    header = ["iteration", "D_h", *(f"D_g {s}" for s in subtasks), "added D_h", *(f"added D_g {s}" for s in subtasks),
              "interventions", "expert-labelled frames"]
    blocks = [image, _Table(header, rows, "Frames per dataset, cumulative and added.")]
    decided = [it for it in growth if it["learner_frames"] is not None and it["meta_agreed"] is not None]
    if decided:
        def agreed(it: dict, keys: Sequence[str]) -> str:
            return _pct(int(sum(it["meta_agreed"].get(k, 0) for k in keys)),
                        int(sum(it["learner_frames"].get(k, 0) for k in keys)))

        blocks.append(_Table(
            ["iteration", *subtasks, "all"],
            [[str(it["iteration"]), *(agreed(it, [s]) for s in subtasks), agreed(it, subtasks)] for it in decided],
            "What D_h is made of: of the iteration's frames on which the learner's meta-controller chose a "
            "sub-task (the previous iteration's policy), those on which it named mu*, per mu*; every other "
            "one joined D_h."))
    if meta is not None and meta["frames"]:
        blocks.append(_meta_table(meta))
        if held:
            blocks.append(_Table(
                ["iteration", "frames", "driving policy", "its mistakes (D_h)", "the warm start's", "ratio"],
                [[str(r["iteration"]), _count(r["frames"]), r["driving_policy"], _count(r["driving"]),
                  _count(r["warm_start"]), _fmt(r["ratio"], 2)] for r in held],
                "D_h held to the situations: on each iteration's frames, the meta-controller mistakes of the "
                "policy that drove them (the D_h it added, counted on these frames) against the warm start's on "
                "the same frames. Added D_h rises when an iteration's situations are harder whatever the policy; "
                "the ratio falls only when the policy errs less than the warm start would there."))
    return _Section("Dataset growth", blocks), image


def _baseline_rate(success: dict[str, tuple[int, int]]) -> float | None:
    """Mean success rate over the success scenarios present (over all scenarios if none is)."""
    cells = [v for k, v in success.items() if k in SUCCESS_SCENARIOS and v[1]] or [v for v in success.values() if v[1]]
    return sum(s / n for s, n in cells) / len(cells) if cells else None


def _baselines_section(methods: list[dict] | None, run_dir: Path) -> tuple[_Section, _Image | None]:
    if methods is None:
        return _Section("Baselines", [_Text(f"The baselines were not run (no baselines.json). Run them with "
                                            f"`crowdpilot baselines {run_dir}`.")]), None
    lines = []
    for m in methods:
        points = [(it["cumulative_expert_labelled_frames"], r) for it in m["iterations"]
                  if it["cumulative_expert_labelled_frames"] is not None
                  and (r := _baseline_rate(it["success"])) is not None]
        lines.append((m["label"], [x for x, _ in points], [y for _, y in points]))
    png = figures.baselines_png(lines, "success rate (mean over confronting, crossing)")
    image = _Image("baselines", "success vs expert-labelled frames per method",
                   "Success rate (mean over confronting and crossing) against cumulative expert-labelled frames, "
                   "one line per method.", png)
    blocks: list = [image]
    for m in methods:
        scenarios = _ordered_scenarios(s for it in m["iterations"] for s in it["success"])
        rows = []
        for it in m["iterations"]:
            rate = _baseline_rate(it["success"])
            rows.append([str(it["iteration"]), _count(it["expert_labelled_frames"]),
                         _count(it["cumulative_expert_labelled_frames"]), _count(it["interventions"]),
                         _fmt(it["collect_s"]), _fmt(it["train_s"]), _fmt(it["wall_s"]),
                         *(_ratio(*it["success"][s]) if s in it["success"] else NONE for s in scenarios),
                         _fmt(rate, 3)])
        header = ["iteration", "expert-labelled frames", "cumulative", "interventions", "collect (s)", "train (s)",
                  "wall (s)", *scenarios, "mean success rate"]
        blocks.append(_Table(header, rows, f"{m['label']} (`{m['key']}`)"))
    return _Section("Baselines", blocks), image


def _social_section(ev: _Evaluation, labels: list[str]) -> _Section:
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
    return _Section("Social navigation", [_Table(header, rows, caption)])


def _meta_section(ev: _Evaluation, labels: list[str]) -> _Section | None:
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
    return _Section("The meta-controller on the encounters", [_Table(["policy", *scenarios], rows, caption)])


TAKEOVER_KINDS = (  # (prefix of the gate's reason, column header)
    ("predicted to come within", "too close to a person"),
    ("about to leave the path", "leaving the path"),
    ("action differs", "far from the expert's action"),
)


def _takeover_section(ev: _Evaluation, labels: list[str]) -> _Section:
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
    return _Section("Why the expert took over", [_Table(header, rows, caption)])


def _clips_section(clips: list[dict] | None, run_dir: Path) -> _Section:
    if clips is None:
        return _Section("Clips", [_Text("No clips (no clips.json).")])
    blocks: list = []
    for c in clips:
        path = run_dir / c["file"]
        caption = f"{c['policy']} · {c['road']} · {c['scenario']} · attempt {c['attempt']} · {c['outcome']}"
        caption += f": {c['caption']}" if c["caption"] else ""
        if path.is_file():
            blocks.append(_Clip(path, caption))
        else:
            blocks.append(_Text(f"Clip `{c['file']}` ({caption}) is listed in clips.json but its file is missing; "
                                "skipped."))
    return _Section("Clips", blocks or [_Text("clips.json lists no clips.")])


def _run_section(run: dict) -> _Section:
    versions = [[str(k), str(v)] for k, v in run.get("versions", {}).items()]
    stages = []
    for name, st in run.get("stages", {}).items():
        st = st if isinstance(st, dict) else {}
        seconds = st.get("seconds")
        stages.append([str(name), "yes" if st.get("done") else "no",
                       _fmt(seconds if isinstance(seconds, int | float) and not isinstance(seconds, bool) else None)])
    return _Section("Run", [
        _Text("Configuration (`run.json` `config`):"),
        _Code(json.dumps(run.get("config", {}), indent=2, ensure_ascii=False)),
        _Table(["package", "version"], versions, "Versions."),
        _Table(["stage", "done", "seconds"], stages, "Stage timings.", labels=2)])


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
    run = _load_run(run_dir)
    ev = _load_evaluation(run_dir)
    growth, methods, clips = _load_growth(run_dir), _load_baselines(run_dir), _load_clips(run_dir)
    labels = _policy_labels(ev)

    trend = _trend(ev, labels)  # per policy: all scenarios, and the paired test against the first
    trend_section, trend_image = _trend_section(ev, labels, trend)
    success, success_image = _success_section(ev, labels)
    twi, twi_image = _twi_section(ev, labels)
    dataset, dataset_image = _growth_section(growth, _load_meta_mistakes(run_dir))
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
    intro = [_Text(sources), _Text(_summary(ev, labels, trend))]
    title = "crowdpilot run report"

    try:
        (out_dir / "figures").mkdir(parents=True, exist_ok=True)
        figure_paths = []
        for im in images:
            figure_paths.append(out_dir / "figures" / f"{im.name}.png")
            _write(figure_paths[-1], im.png)
        html_path, md_path = out_dir / "report.html", out_dir / "report.md"
        _write(html_path, _html(title, intro, sections).encode("utf-8"))
        _write(md_path, _md(title, intro, sections, out_dir).encode("utf-8"))
    except OSError as e:
        raise RunError(f"{out_dir}: cannot write the report ({e.strerror or e})") from e
    return ReportPaths(html=html_path, markdown=md_path, figures=figure_paths)
