"""The records a run writes and its report reads, typed: an evaluation's attempts, the dataset's
growth per iteration, the baselines' iterations, the clips and the run itself.

Each file is read once into these dataclasses by its ``load_*`` function (or a record's
``from_json``), which checks every field it reads: a missing or mistyped one is a
:class:`~crowdpilot.errors.RunError` of one line naming the file and the field
(``evaluation.json: attempts[3].twi_s is missing``). ``to_json`` gives a record back as its file
holds it. Units: seconds, metres, frames.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from crowdpilot.errors import RunError

FORMAT_VERSION = 1


def read_json(path: Path, missing: str | None = None) -> dict | None:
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


def check_version(path: Path, data: dict, required: bool = True) -> None:
    if "format_version" not in data and not required:
        return
    version = data.get("format_version")
    if version != FORMAT_VERSION or isinstance(version, bool):
        raise RunError(f"{path}: format_version is {version!r}, this crowdpilot reads {FORMAT_VERSION}")


def field(obj: dict, key: str, kind: type | tuple[type, ...], path: Path, where: str, default: Any = ...) -> Any:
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


def number(obj: dict, key: str, path: Path, where: str, default: Any = ...) -> float | None:
    """A number (None allowed only where there is a ``default``)."""
    kinds = (int, float) if default is ... else (int, float, type(None))
    value = field(obj, key, kinds, path, where, default)
    return None if value is None else float(value)


def frames(obj: dict, key: str, path: Path, where: str) -> dict[str, float]:
    """A ``{sub-task: frames}`` object, every value checked to be a number."""
    counts = field(obj, key, dict, path, where)
    return {str(s): number(counts, s, path, f"{where}{key}.") for s in counts}


def _object(value: Any, path: Path, where: str) -> dict:
    if not isinstance(value, dict):
        raise RunError(f"{path}: {where} is {value!r}, expected an object")
    return value


def _ordered(listed: Sequence, seen: Iterable[str]) -> list[str]:
    """``listed`` (as strings) followed by the names in ``seen`` it lacks, in order of appearance."""
    out = [str(x) for x in listed]
    for name in seen:
        if name not in out:
            out.append(name)
    return out


# --- the evaluation (evaluation/protocol.py writes it) -------------------------------------------------------


@dataclass(frozen=True)
class AttemptRecord:
    """One evaluation attempt, as ``attempts.jsonl`` and ``evaluation.json`` hold it (in this field
    order). Fields that records of older runs lack read as None."""

    policy: str
    iteration: int | None  # the DAgger iteration of the policy (0: behaviour cloning); None: the expert
    road: str
    scenario: str
    attempt: int  # its index on the road: with road and scenario, the seed (the same people for every policy)
    seed: int | None
    outcome: str
    success: bool
    interventions: int | None
    takeover_reason: str | None  # the gate's words; None: no takeover, or not recorded
    twi_s: float  # time without intervention (s): to the first takeover, else the whole attempt (censored)
    censored: bool
    duration_s: float | None
    route_length_m: float | None
    walk_time_s: float | None  # the route at the protocol's walking speed (s)
    metrics: dict[str, Any]
    oracle_subtask: bool = False  # mu*'s head acted (a diagnostic, never a protocol attempt)

    @classmethod
    def from_json(cls, a: Any, path: Path, where: str) -> AttemptRecord:
        a = _object(a, path, where[:-1])
        count = (int, type(None))
        return cls(
            policy=field(a, "policy", str, path, where), iteration=field(a, "iteration", count, path, where, None),
            road=field(a, "road", str, path, where), scenario=field(a, "scenario", str, path, where),
            attempt=field(a, "attempt", int, path, where), seed=field(a, "seed", count, path, where, None),
            outcome=field(a, "outcome", str, path, where), success=field(a, "success", bool, path, where),
            interventions=field(a, "interventions", count, path, where, None),
            takeover_reason=field(a, "takeover_reason", (str, type(None)), path, where, None),
            twi_s=number(a, "twi_s", path, where), censored=field(a, "censored", bool, path, where),
            duration_s=number(a, "duration_s", path, where, None),
            route_length_m=number(a, "route_length_m", path, where, None),
            walk_time_s=number(a, "walk_time_s", path, where, None), metrics=field(a, "metrics", dict, path, where),
            oracle_subtask=field(a, "oracle_subtask", bool, path, where, False))

    def to_json(self) -> dict[str, Any]:
        """The record as the protocol writes it (``oracle_subtask`` only where it is set)."""
        out = {"policy": self.policy, "iteration": self.iteration, "road": self.road, "scenario": self.scenario,
               "attempt": self.attempt, "seed": self.seed, "outcome": self.outcome, "success": self.success,
               "interventions": self.interventions, "takeover_reason": self.takeover_reason, "twi_s": self.twi_s,
               "censored": self.censored, "duration_s": self.duration_s, "route_length_m": self.route_length_m,
               "walk_time_s": self.walk_time_s, "metrics": self.metrics}
        if self.oracle_subtask:
            out["oracle_subtask"] = True
        return out


@dataclass(frozen=True)
class Evaluation:
    """An ``evaluation.json``: the policies and roads (in their order, those only the attempts name
    after them) and every attempt."""

    policies: list[str]
    roads: list[str]
    walking_speed_mps: float | None
    attempts: list[AttemptRecord]


def load_evaluation(folder: Path, name: str = "evaluation.json") -> Evaluation:
    path = folder / name
    data = read_json(path, f"{path}: the run has no evaluation yet; run it with `crowdpilot demo` or "
                           f"`crowdpilot evaluate`")
    check_version(path, data)
    attempts = [AttemptRecord.from_json(a, path, f"attempts[{k}].")
                for k, a in enumerate(field(data, "attempts", list, path, ""))]
    policies = _ordered(field(data, "policies", list, path, ""), (a.policy for a in attempts))
    roads = _ordered(field(data, "roads", list, path, ""), (a.road for a in attempts))
    return Evaluation(policies, roads, number(data, "walking_speed_mps", path, "", None), attempts)


# --- the dataset's growth (experiment.py writes growth.json from the iterations' stats) -----------------------


@dataclass(frozen=True)
class GrowthIteration:
    """One iteration of ``growth.json`` (0: the demonstrations), frames per dataset: cumulative D_h
    and D_g per sub-task, what the iteration added, its takeovers and expert-labelled frames, and
    (where recorded) per sub-task mu* the learner frames its meta-controller decided and named mu* on."""

    iteration: int
    d_h: float
    d_g: dict[str, float]
    added_d_h: float
    added_d_g: dict[str, float]
    interventions: float | None
    expert_labelled_frames: float | None
    learner_frames: dict[str, float] | None = None
    meta_agreed: dict[str, float] | None = None

    @classmethod
    def from_json(cls, it: Any, path: Path, where: str, before: GrowthIteration | None) -> GrowthIteration:
        """The iteration at ``where``; what it added, where the file does not say, from the cumulative
        counts against ``before`` (the iteration before it)."""
        it = _object(it, path, where[:-1])
        d_g = frames(it, "d_g", path, where)
        d_h = number(it, "d_h", path, where)
        prev_d_h, prev_d_g = (before.d_h, before.d_g) if before else (0.0, {})
        added_d_h = number(it, "added_d_h", path, where, None)
        return cls(
            iteration=field(it, "iteration", int, path, where), d_h=d_h, d_g=d_g,
            added_d_h=d_h - prev_d_h if added_d_h is None else added_d_h,
            added_d_g=frames(it, "added_d_g", path, where) if "added_d_g" in it else {
                s: v - prev_d_g.get(s, 0.0) for s, v in d_g.items()},
            interventions=number(it, "interventions", path, where, None),
            expert_labelled_frames=number(it, "expert_labelled_frames", path, where, None),
            **{k: frames(it, k, path, where) if k in it else None for k in ("learner_frames", "meta_agreed")})

    def to_json(self) -> dict[str, Any]:
        out = {"iteration": self.iteration, "d_h": self.d_h, "d_g": self.d_g, "added_d_h": self.added_d_h,
               "added_d_g": self.added_d_g, "interventions": self.interventions,
               "expert_labelled_frames": self.expert_labelled_frames}
        return out | {k: v for k, v in (("learner_frames", self.learner_frames), ("meta_agreed", self.meta_agreed))
                      if v is not None}


@dataclass(frozen=True)
class MetaMistakes:
    """``growth.json``'s ``meta_mistakes``: every policy's meta-controller on the run's learner frames
    (every ``every``-th): per iteration (a string key) the frames, and per policy its mistakes on them."""

    every: int
    frames: dict[str, float]
    mistakes: dict[str, dict[str, float]]

    @classmethod
    def from_json(cls, block: Any, path: Path, where: str = "meta_mistakes.") -> MetaMistakes:
        block = _object(block, path, where[:-1])
        mistakes = field(block, "mistakes", dict, path, where)
        return cls(every=int(number(block, "every", path, where, 1.0) or 1),
                   frames=frames(block, "frames", path, where),
                   mistakes={str(p): frames(mistakes, p, path, f"{where}mistakes.") for p in mistakes})

    def to_json(self) -> dict[str, Any]:
        return {"every": self.every, "frames": self.frames, "mistakes": self.mistakes}


def load_growth(run_dir: Path) -> list[GrowthIteration] | None:
    """The iterations of ``growth.json``; None where the run has none."""
    path = run_dir / "growth.json"
    data = read_json(path)
    if data is None:
        return None
    check_version(path, data, required=False)
    out: list[GrowthIteration] = []
    for k, it in enumerate(field(data, "iterations", list, path, "")):
        out.append(GrowthIteration.from_json(it, path, f"iterations[{k}].", out[-1] if out else None))
    return out


def load_meta_mistakes(run_dir: Path) -> MetaMistakes | None:
    """``growth.json``'s ``meta_mistakes``, or None where the run has none (runs made before it was recorded)."""
    path = run_dir / "growth.json"
    data = read_json(path)
    if data is None or "meta_mistakes" not in data:
        return None
    return MetaMistakes.from_json(field(data, "meta_mistakes", dict, path, ""), path)


# --- the baselines (experiment.py writes baselines.json) ------------------------------------------------------


@dataclass(frozen=True)
class BaselineIteration:
    """One iteration of a baseline method: its expert-labelled frames (and their running total), takeovers,
    wall times (s) and per scenario (successes, attempts)."""

    iteration: int
    success: dict[str, tuple[int, int]]
    expert_labelled_frames: float | None = None
    cumulative_expert_labelled_frames: float | None = None
    interventions: float | None = None
    collect_s: float | None = None
    train_s: float | None = None
    wall_s: float | None = None

    @classmethod
    def from_json(cls, it: Any, path: Path, where: str) -> BaselineIteration:
        it = _object(it, path, where[:-1])
        success = {}
        for scenario, cell in field(it, "success", dict, path, where, {}).items():
            cell = _object(cell, path, f"{where}success.{scenario}")
            success[scenario] = (int(number(cell, "successes", path, f"{where}success.{scenario}.")),
                                 int(number(cell, "attempts", path, f"{where}success.{scenario}.")))
        return cls(iteration=field(it, "iteration", int, path, where), success=success, **{
            name: number(it, name, path, where, None) for name in (
                "expert_labelled_frames", "cumulative_expert_labelled_frames", "interventions", "collect_s",
                "train_s", "wall_s")})

    def to_json(self) -> dict[str, Any]:
        return {"iteration": self.iteration, "expert_labelled_frames": self.expert_labelled_frames,
                "cumulative_expert_labelled_frames": self.cumulative_expert_labelled_frames,
                "interventions": self.interventions, "collect_s": self.collect_s, "train_s": self.train_s,
                "wall_s": self.wall_s,
                "success": {s: {"attempts": n, "successes": k} for s, (k, n) in self.success.items()}}


@dataclass(frozen=True)
class BaselineMethod:
    key: str  # the method's name (crowdpilot.learning.methods)
    label: str
    iterations: list[BaselineIteration]


def load_baselines(run_dir: Path) -> list[BaselineMethod] | None:
    """Per method of ``baselines.json``, in its order; None where the baselines were not run."""
    path = run_dir / "baselines.json"
    data = read_json(path)
    if data is None:
        return None
    check_version(path, data)
    methods = []
    for key, m in field(data, "methods", dict, path, "").items():
        m = _object(m, path, f"methods.{key}")
        iterations = [BaselineIteration.from_json(it, path, f"methods.{key}.iterations[{k}].")
                      for k, it in enumerate(field(m, "iterations", list, path, f"methods.{key}."))]
        methods.append(BaselineMethod(key, str(m.get("label", key)), iterations))
    return methods


# --- clips and the run ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ClipRecord:
    """A video of one attempt (``file`` relative to the run folder), as ``clips.json`` lists it."""

    file: str
    policy: str = "?"
    road: str = "?"
    scenario: str = "?"
    attempt: str = "?"
    outcome: str = "?"
    caption: str = ""

    @classmethod
    def from_json(cls, c: Any, path: Path, where: str) -> ClipRecord:
        c = _object(c, path, where[:-1])
        return cls(file=field(c, "file", str, path, where), **{
            key: str(c.get(key, "?")) for key in ("policy", "road", "scenario", "attempt", "outcome")},
            caption=str(c.get("caption", "")))


def load_clips(run_dir: Path) -> list[ClipRecord] | None:
    path = run_dir / "clips.json"
    data = read_json(path)
    if data is None:
        return None
    check_version(path, data, required=False)
    return [ClipRecord.from_json(c, path, f"clips[{k}].") for k, c in enumerate(field(data, "clips", list, path, ""))]


@dataclass(frozen=True)
class RunRecord:
    """What the report shows of ``run.json``: the configuration, the library versions and the stages."""

    config: dict[str, Any]
    versions: dict[str, Any]
    stages: dict[str, Any]


def load_run(run_dir: Path) -> RunRecord:
    path = run_dir / "run.json"
    run = read_json(path, f"{run_dir}: not a crowdpilot run (no run.json)")
    check_version(path, run)
    kind = run.get("kind", "crowdpilot-run")
    if kind != "crowdpilot-run":
        raise RunError(f"{path}: kind is {kind!r}, expected 'crowdpilot-run'")
    return RunRecord(*(field(run, key, dict, path, "", {}) for key in ("config", "versions", "stages")))
