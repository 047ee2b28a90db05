"""The paper's evaluation protocol (section V) in the simulator: attempts on unseen roads with the
expert watching.

A *road* is a test region with its layout fixed (``layout_seed``): the same route, trees and
objects on every attempt, new people each time. On every attempt the policy drives from the centre
camera through the drive loop while the scripted expert's gate watches, as the human did in the
paper; the first takeover ends the attempt (``takeover="restart"``). The policy is the whole
hierarchy: its meta-controller picks the head that acts (no ``mu*`` from the expert), so a wrong
sub-task shows as the mistake it leads to.

- **Successful attempt** (confronting, crossing): the episode ends in ``success`` — the walker was
  passed, or the crosser yielded to, and the route end reached — with no collision and no takeover.
- **Time without intervention** (path following, pedestrian following): the autonomous time from
  the start until the expert's first takeover, in seconds; when nobody took over it is the whole
  episode's time and the attempt is *censored* (a lower bound). It is compared with the time a
  person needs to walk the road, ``route_length_m / walking_speed_mps``.
- Each record keeps the gate's reason for the takeover (``takeover_reason``: a predicted
  collision or clearance breach, leaving the path, or an action far from the expert's), so a
  reader can see what the policy got wrong.
- Social-navigation measures of every attempt come from the simulator's episode metrics (minimum
  surface distance, time inside intimate and personal space, lateral deviation, jerk), cut at the
  takeover.

The policy named by the checkpoint :data:`EXPERT` is the scripted expert itself: it drives the
same attempts with no learner and no gate (nothing is rendered), the ceiling of the figures.

Every attempt is fully determined by (policy, road, scenario, attempt): its seed is
``seed + 1000 * road_index + attempt`` — the same people for every policy — so results do not depend
on which backend (:mod:`crowdpilot.drive.parallel`) or how many workers ran them. A job is up to
``side_by_side`` consecutive attempts of one policy, which its worker drives in lockstep, each in
its own env, their frames inferred as one batch (:func:`~crowdpilot.drive.loop.drive_side_by_side`):
the policy's weights are read once per step instead of once per attempt, and under ONNX Runtime an
attempt's result does not depend on the others beside it (tested). Finished attempts are appended
to ``attempts.jsonl`` as their jobs finish; a rerun skips them, so an interrupted evaluation resumes.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Generator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

from crowdpilot import seeds
from crowdpilot.config import require
from crowdpilot.data.files import finite_or_null, standard_json
from crowdpilot.drive.loop import DriveConfig, Query, Tick, answer_steps, drive_side_by_side, drive_steps
from crowdpilot.drive.parallel import Backend, run_jobs, worker_cache
from crowdpilot.errors import RunError
from crowdpilot.evaluation.records import AttemptRecord
from crowdpilot.labels import SUCCESS_TASKS, TWI_TASKS, Driver, SubTask
from crowdpilot.policy.export import onnx_for
from crowdpilot.policy.runtime import INFERENCE, load_driver
from crowdpilot.sim.world import WorldConfig

SUCCESS_SCENARIOS, TWI_SCENARIOS = SUCCESS_TASKS, TWI_TASKS  # scenario names equal the sub-task slugs
FORMAT_VERSION = 1
# the checkpoint name of the scripted expert driving through the protocol itself (no learner, no
# gate): the ceiling every policy's figures are shown against
EXPERT = "expert"


@dataclass(frozen=True)
class ProtocolConfig:
    """Which roads, scenarios and how many attempts (seconds, m/s)."""

    roads: tuple[str, ...] = ("test",)  # region names or the split "test"
    attempts: int = 20
    scenarios: tuple[str, ...] = SUCCESS_SCENARIOS + TWI_SCENARIOS
    seed: int = seeds.EVALUATION
    layout_seed: int = 7
    walking_speed_mps: float = 1.3
    clips_per_policy: int = 1  # the first attempt of the first success scenario on the first road
    inference: str = "onnx"  # a runtime of crowdpilot.policy.runtime: onnx, torch, torch-bf16, torch-compile
    # attempts a worker drives side by side, one batched forward pass a step: the demo's 192
    # attempts on 2 cores took 211 s one at a time, 187 s with 4, 161 s with 8, 191 s with 16 (a
    # job lasts as long as its longest attempt), the same attempts byte for byte (docs/experiments.md)
    side_by_side: int = 8

    def __post_init__(self) -> None:
        require(self.attempts >= 1, "evaluation.attempts", self.attempts, "at least 1")
        require(self.walking_speed_mps > 0, "evaluation.walking_speed_mps", self.walking_speed_mps, "must be positive")
        require(len(self.scenarios) >= 1, "evaluation.scenarios", self.scenarios, "at least one scenario")
        for s in self.scenarios:
            require(s in SUCCESS_SCENARIOS + TWI_SCENARIOS, "evaluation.scenarios", s,
                    f"one of {', '.join(SUCCESS_SCENARIOS + TWI_SCENARIOS)}")
        require(self.inference in INFERENCE, "evaluation.inference", self.inference,
                f"one of {', '.join(INFERENCE)}")
        require(self.clips_per_policy >= 0, "evaluation.clips_per_policy", self.clips_per_policy, "at least 0")
        require(self.side_by_side >= 1, "evaluation.side_by_side", self.side_by_side, "at least 1")

    def resolved_roads(self) -> tuple[str, ...]:
        from crowdpilot.sim.env import resolve_regions

        return resolve_regions(list(self.roads))


@dataclass(frozen=True)
class Attempt:
    """One attempt as a job for a worker: everything that determines it."""

    checkpoint: str
    policy: str
    iteration: int | None  # None: the expert's own attempts
    road: str
    scenario: str
    attempt: int
    seed: int
    layout_seed: int
    walking_speed_mps: float
    world: WorldConfig = WorldConfig()
    clip: str | None = None  # write an MP4 of the attempt here
    inference: str = "onnx"
    # a diagnostic, never the protocol's figure: the head of mu* acts at every step (the
    # meta-controller's choice is still counted), so the sub-task policies are measured alone
    oracle_subtask: bool = False

    @property
    def key(self) -> tuple[str, str, str, int]:
        return (self.policy, self.road, self.scenario, self.attempt)


def _env(world: WorldConfig, width: int, height: int, cameras: tuple[str, ...]):
    from crowdpilot.sim.env import CampusEnv
    from crowdpilot.sim.scene import CameraRig

    # the expert alone reads the world's state, not the images: nothing to render
    return CampusEnv(scenario="path_following", region="test", camera=CameraRig(width=width, height=height),
                     world=world, cameras=cameras or ("center",), render_cameras=bool(cameras))


class _ClipRecorder:
    """An MP4 of the attempt: camera row over the map, with who drives and the takeover marked."""

    def __init__(self, path: str, env):
        from crowdpilot.data.video import Mp4Writer
        from crowdpilot.sim.video import FrameComposer

        self.env, self.writer, self.composer = env, Mp4Writer(path), FrameComposer()
        self.marked = 0

    def __call__(self, tick: Tick) -> None:
        if tick.intervention:
            self.marked = 10
        caption = f"driver: {tick.driver.name.lower()}"
        if self.marked:
            caption += "  |  EXPERT TAKES OVER"
            self.marked -= 1
        views = {c: tick.obs[c] for c in ("left", "center", "right")}
        self.writer.write(self.composer.compose(self.env.world, views, caption))

    def close(self) -> None:
        self.writer.close()


UNASSISTED = DriveConfig(takeover="restart", assist_subtask=False)
ORACLE_SUBTASK = DriveConfig(takeover="restart", assist_subtask=True)


def run_attempts(jobs: tuple[Attempt, ...]) -> list[dict]:
    """Drive attempts of one policy side by side in this worker (its envs, one per slot, and the
    policy cached); returns their records in order."""
    job = jobs[0]
    if job.checkpoint == EXPERT:
        out = []
        for slot, job in enumerate(jobs):
            # no policy fixes an image size: a clip of the expert is filmed at the demo's 64x48
            cameras = ("left", "center", "right") if job.clip else ()
            env = worker_cache(("env", job.world, 64, 48, cameras, slot),
                               lambda job=job, cameras=cameras: _env(job.world, 64, 48, cameras))
            out.append(answer_steps(attempt_steps(env, job), None))
        return out
    learner, cfg = worker_cache(("policy", job.checkpoint, Path(job.checkpoint).stat().st_mtime_ns, job.inference),
                                lambda: load_driver(job.checkpoint, job.inference))
    steps = []
    for slot, job in enumerate(jobs):
        # the policy sees the centre camera alone; a clip shows all three
        cameras = ("left", "center", "right") if job.clip else ("center",)
        env = worker_cache(("env", job.world, cfg.image_width, cfg.image_height, cameras, slot),
                           lambda job=job, cameras=cameras: _env(job.world, cfg.image_width, cfg.image_height, cameras))
        steps.append(attempt_steps(env, job))
    return drive_side_by_side(steps, learner)


def drive_attempt(env, learner, job: Attempt) -> dict:
    """One attempt of ``learner`` in ``env`` with the scripted expert watching (see the module docstring)."""
    return answer_steps(attempt_steps(env, job), learner)


def attempt_steps(env, job: Attempt, observe: Callable[[Tick], None] | None = None) -> Generator[Query, object, dict]:
    """One attempt as a drive-loop generator (:func:`~crowdpilot.drive.loop.drive_steps`): it yields
    the learner's queries and returns the attempt's record; ``observe`` (a diagnostic's) sees every
    tick too."""
    from crowdpilot.expert.scripted import ScriptedExpert

    expert = ScriptedExpert.of(job.world)
    takeover_s: list[float] = []
    named = [0, 0]  # the learner's frames of an encounter (mu* not path following), and those mu named
    clip = _ClipRecorder(job.clip, env) if job.clip else None

    def on_tick(tick: Tick) -> None:
        if tick.intervention and not takeover_s:
            takeover_s.append(tick.info["state"].t_s)
        encounter = tick.subtask_expert is not SubTask.PATH_FOLLOWING
        if tick.learner is not None and tick.driver is Driver.LEARNER and encounter:
            named[0] += 1
            named[1] += tick.learner.subtask == tick.subtask_expert
        if clip:
            clip(tick)
        if observe:
            observe(tick)

    try:
        drive = ORACLE_SUBTASK if job.oracle_subtask else UNASSISTED
        final = yield from drive_steps(env, job.seed, expert, job.checkpoint != EXPERT, drive, on_tick, options={
            "scenario": job.scenario, "region": job.road, "layout_seed": job.layout_seed})
    finally:
        if clip:
            clip.close()
    return attempt_record(job, final, env.world, takeover_s[0] if takeover_s else None, tuple(named))


def attempt_record(job: Attempt, final: dict, world, takeover_s: float | None,
                   named: tuple[int, int] = (0, 0)) -> dict:
    """The attempt's record from the drive loop's final info and the world it ended in; ``named``:
    the learner's frames of an encounter and how many of them its meta-controller named as ``mu*``."""
    metrics = world.summary()
    metrics["encounter_frames"], metrics["encounter_frames_named"] = named
    outcome = "intervention" if final["ended_by_takeover"] else final["outcome"]
    metrics["collision"] = outcome == "collision"
    length = float(world.route.length_m)
    return AttemptRecord(
        policy=job.policy, iteration=job.iteration, road=job.road, scenario=job.scenario, attempt=job.attempt,
        seed=job.seed, outcome=outcome, success=outcome == "success", interventions=int(final["interventions"]),
        takeover_reason=final["takeover_reasons"][0] if final.get("takeover_reasons") else None,
        twi_s=float(metrics["time_s"]) if takeover_s is None else float(takeover_s), censored=takeover_s is None,
        duration_s=float(metrics["time_s"]), route_length_m=length, walk_time_s=length / job.walking_speed_mps,
        metrics=metrics,
        oracle_subtask=job.oracle_subtask,  # marked, so it is never reused as (or mixed with) a protocol attempt
    ).to_json()


def plan_attempts(policies: Sequence[tuple[str, int | None, str]], cfg: ProtocolConfig,
                  world: WorldConfig = WorldConfig(), clips_dir: Path | None = None,
                  oracle_subtask: bool = False) -> list[Attempt]:
    """Every attempt of the protocol for ``policies`` (name, iteration, checkpoint path), in a fixed
    order (with ``oracle_subtask``, the diagnostic where mu*'s head acts, see :class:`Attempt`)."""
    roads = cfg.resolved_roads()
    jobs = []
    for name, iteration, ckpt in policies:
        for r, road in enumerate(roads):
            for scenario in cfg.scenarios:
                for k in range(cfg.attempts):
                    clip = None
                    if clips_dir is not None and r == 0 and scenario == cfg.scenarios[0] and k < cfg.clips_per_policy:
                        clip = str(clips_dir / f"{name}-{road}-{scenario}-{k}.mp4")
                    jobs.append(Attempt(str(ckpt), name, iteration, road, scenario, k, seeds.attempt(cfg.seed, r, k),
                                        cfg.layout_seed, cfg.walking_speed_mps, world, clip, cfg.inference,
                                        oracle_subtask))
    return jobs


def evaluate_policies(policies: Sequence[tuple[str, int, str]], out_dir: str | Path,
                      cfg: ProtocolConfig = ProtocolConfig(), world: WorldConfig = WorldConfig(),
                      backend: Backend = Backend(), clips: bool = True,
                      on_attempt: Callable[[int, int], None] | None = None, oracle_subtask: bool = False) -> dict:
    """Run (or finish) the protocol; writes ``evaluation.json`` (and ``clips.json`` with the clips) in
    ``out_dir`` and returns the evaluation. ``on_attempt(done, total)`` reports progress. With
    ``oracle_subtask`` the head of mu* acts at every step (a diagnostic of the sub-task policies
    alone; its attempts are marked, and a folder holding the other kind is refused)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    jobs = plan_attempts(policies, cfg, world, out_dir / "clips" if clips else None, oracle_subtask)
    if cfg.inference == "onnx":
        for _, _, ckpt in policies:
            if ckpt != EXPERT:
                onnx_for(ckpt)  # once here, not in every worker
    log = out_dir / "attempts.jsonl"
    done: dict[tuple, dict] = {}
    if log.exists():
        lines = log.read_text().splitlines()
        for n, line in enumerate(lines, 1):
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                if n == len(lines):
                    break  # a line cut by a kill: that attempt runs again
                raise RunError(f"{log}: line {n} is not valid JSON") from None
            if rec.get("oracle_subtask", False) != oracle_subtask:
                raise RunError(f"{log}: line {n} is an attempt {'without' if oracle_subtask else 'with'} mu*'s head "
                               "acting (oracle_subtask); give this evaluation its own folder")
            done[(rec["policy"], rec["road"], rec["scenario"], rec["attempt"])] = rec
    todo = [j for j in jobs if j.key not in done or (j.clip and not Path(j.clip).exists())]
    groups = attempt_groups(todo, cfg.side_by_side)
    finished = len(jobs) - len(todo)
    if on_attempt:
        on_attempt(finished, len(jobs))
    with log.open("a") as f:
        def record(index: int, recs: list[dict]) -> None:
            nonlocal finished
            for job, rec in zip(groups[index], recs, strict=True):
                rec = finite_or_null(rec)  # as a resumed evaluation reads it back from the log
                f.write(standard_json(rec) + "\n")
                done[job.key] = rec
            f.flush()
            finished += len(recs)
            if on_attempt:
                on_attempt(finished, len(jobs))

        run_jobs(run_attempts, groups, backend, on_result=record)
    evaluation = {"format_version": FORMAT_VERSION, "policies": [p[0] for p in policies],
                  "roads": list(cfg.resolved_roads()), "walking_speed_mps": cfg.walking_speed_mps,
                  "config": asdict(cfg), "oracle_subtask": oracle_subtask, "attempts": [done[j.key] for j in jobs]}
    (out_dir / "evaluation.json").write_text(standard_json(evaluation, indent=1))
    if clips:
        (out_dir / "clips.json").write_text(standard_json({"clips": [
            {"file": str(Path(j.clip).relative_to(out_dir)), "policy": j.policy, "road": j.road,
             "scenario": j.scenario, "attempt": j.attempt, "outcome": done[j.key]["outcome"],
             "caption": f"{j.policy} on {j.road}, {j.scenario} attempt {j.attempt}: {done[j.key]['outcome']}"}
            for j in jobs if j.clip]}, indent=1))
    return evaluation


def attempt_groups(jobs: Sequence[Attempt], size: int) -> list[tuple[Attempt, ...]]:
    """``jobs`` in order, cut into runs of at most ``size`` consecutive attempts of one policy
    (checkpoint and runtime)."""
    groups: list[list[Attempt]] = []
    for job in jobs:
        last = groups[-1] if groups else None
        if last and len(last) < size and (last[0].checkpoint, last[0].inference) == (job.checkpoint, job.inference):
            last.append(job)
        else:
            groups.append([job])
    return [tuple(g) for g in groups]


def success_table(evaluation: dict) -> dict[str, dict[str, dict[str, int]]]:
    """policy -> scenario -> {"attempts", "successes"} over all roads."""
    table: dict[str, dict[str, dict[str, int]]] = {}
    for a in evaluation["attempts"]:
        cell = table.setdefault(a["policy"], {}).setdefault(a["scenario"], {"attempts": 0, "successes": 0})
        cell["attempts"] += 1
        cell["successes"] += bool(a["success"])
    return table
