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

Every attempt is one job, fully determined by (policy, road, scenario, attempt): its seed is
``seed + 1000 * road_index + attempt`` — the same people for every policy — so results do not depend
on which backend (:mod:`crowdpilot.drive.parallel`) or how many workers ran them. Finished attempts
are appended to ``attempts.jsonl`` as they arrive; a rerun skips them, so an interrupted evaluation
resumes.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

from crowdpilot.config import require
from crowdpilot.drive.loop import DriveConfig, Tick, drive_episode
from crowdpilot.drive.parallel import Backend, run_jobs, worker_cache
from crowdpilot.errors import RunError
from crowdpilot.labels import SUCCESS_TASKS, TWI_TASKS
from crowdpilot.policy.export import onnx_for
from crowdpilot.policy.runtime import INFERENCE, load_driver
from crowdpilot.sim.world import WorldConfig

SUCCESS_SCENARIOS, TWI_SCENARIOS = SUCCESS_TASKS, TWI_TASKS  # scenario names equal the sub-task slugs
FORMAT_VERSION = 1


@dataclass(frozen=True)
class ProtocolConfig:
    """Which roads, scenarios and how many attempts (seconds, m/s)."""

    roads: tuple[str, ...] = ("test",)  # region names or the split "test"
    attempts: int = 20
    scenarios: tuple[str, ...] = SUCCESS_SCENARIOS + TWI_SCENARIOS
    seed: int = 50_000
    layout_seed: int = 7
    walking_speed_mps: float = 1.3
    clips_per_policy: int = 1  # the first attempt of the first success scenario on the first road
    inference: str = "onnx"  # a runtime of crowdpilot.policy.runtime: onnx, torch, torch-bf16, torch-compile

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

    def resolved_roads(self) -> tuple[str, ...]:
        from crowdpilot.sim.env import resolve_regions

        return resolve_regions(list(self.roads))


@dataclass(frozen=True)
class Attempt:
    """One attempt as a job for a worker: everything that determines it."""

    checkpoint: str
    policy: str
    iteration: int
    road: str
    scenario: str
    attempt: int
    seed: int
    layout_seed: int
    walking_speed_mps: float
    world: WorldConfig = WorldConfig()
    clip: str | None = None  # write an MP4 of the attempt here
    inference: str = "onnx"

    @property
    def key(self) -> tuple[str, str, str, int]:
        return (self.policy, self.road, self.scenario, self.attempt)


def _env(world: WorldConfig, width: int, height: int, cameras: tuple[str, ...]):
    from crowdpilot.sim.env import CampusEnv
    from crowdpilot.sim.scene import CameraRig

    return CampusEnv(scenario="path_following", region="test", camera=CameraRig(width=width, height=height),
                     world=world, cameras=cameras)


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


def run_attempt(job: Attempt) -> dict:
    """Drive one attempt in this worker (its env and policy cached); returns its record."""
    learner, cfg = worker_cache(("policy", job.checkpoint, Path(job.checkpoint).stat().st_mtime_ns, job.inference),
                                lambda: load_driver(job.checkpoint, job.inference))
    # the policy sees the centre camera alone; a clip shows all three
    cameras = ("left", "center", "right") if job.clip else ("center",)
    env = worker_cache(("env", job.world, cfg.image_width, cfg.image_height, cameras),
                       lambda: _env(job.world, cfg.image_width, cfg.image_height, cameras))
    return drive_attempt(env, learner, job)


def drive_attempt(env, learner, job: Attempt) -> dict:
    """One attempt of ``learner`` in ``env`` with the scripted expert watching (see the module docstring)."""
    from crowdpilot.expert.scripted import ScriptedExpert

    expert = ScriptedExpert(car=job.world.car, scenario=job.world.scenario)
    takeover_s: list[float] = []
    clip = _ClipRecorder(job.clip, env) if job.clip else None

    def on_tick(tick: Tick) -> None:
        if tick.intervention and not takeover_s:
            takeover_s.append(tick.info["state"].t_s)
        if clip:
            clip(tick)

    try:
        final = drive_episode(env, job.seed, expert, learner, UNASSISTED, on_tick,
                              options={"scenario": job.scenario, "region": job.road, "layout_seed": job.layout_seed})
    finally:
        if clip:
            clip.close()
    return attempt_record(job, final, env.world, takeover_s[0] if takeover_s else None)


def attempt_record(job: Attempt, final: dict, world, takeover_s: float | None) -> dict:
    """The attempt's record from the drive loop's final info and the world it ended in."""
    metrics = world.summary()
    outcome = "intervention" if final["ended_by_takeover"] else final["outcome"]
    metrics["collision"] = outcome == "collision"
    length = float(world.route.length_m)
    return {"policy": job.policy, "iteration": job.iteration, "road": job.road, "scenario": job.scenario,
            "attempt": job.attempt, "seed": job.seed, "outcome": outcome, "success": outcome == "success",
            "interventions": int(final["interventions"]),
            "takeover_reason": final["takeover_reasons"][0] if final.get("takeover_reasons") else None,
            "twi_s": float(metrics["time_s"]) if takeover_s is None else float(takeover_s),
            "censored": takeover_s is None, "duration_s": float(metrics["time_s"]), "route_length_m": length,
            "walk_time_s": length / job.walking_speed_mps, "metrics": metrics}


def plan_attempts(policies: Sequence[tuple[str, int, str]], cfg: ProtocolConfig, world: WorldConfig = WorldConfig(),
                  clips_dir: Path | None = None) -> list[Attempt]:
    """Every attempt of the protocol for ``policies`` (name, iteration, checkpoint path), in a fixed order."""
    roads = cfg.resolved_roads()
    jobs = []
    for name, iteration, ckpt in policies:
        for r, road in enumerate(roads):
            for scenario in cfg.scenarios:
                for k in range(cfg.attempts):
                    clip = None
                    if clips_dir is not None and r == 0 and scenario == cfg.scenarios[0] and k < cfg.clips_per_policy:
                        clip = str(clips_dir / f"{name}-{road}-{scenario}-{k}.mp4")
                    jobs.append(Attempt(str(ckpt), name, iteration, road, scenario, k, cfg.seed + 1000 * r + k,
                                        cfg.layout_seed, cfg.walking_speed_mps, world, clip, cfg.inference))
    return jobs


def evaluate_policies(policies: Sequence[tuple[str, int, str]], out_dir: str | Path,
                      cfg: ProtocolConfig = ProtocolConfig(), world: WorldConfig = WorldConfig(),
                      backend: Backend = Backend(), clips: bool = True,
                      on_attempt: Callable[[int, int], None] | None = None) -> dict:
    """Run (or finish) the protocol; writes ``evaluation.json`` (and ``clips.json`` with the clips) in
    ``out_dir`` and returns the evaluation. ``on_attempt(done, total)`` reports progress."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    jobs = plan_attempts(policies, cfg, world, out_dir / "clips" if clips else None)
    if cfg.inference == "onnx":
        for _, _, ckpt in policies:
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
            done[(rec["policy"], rec["road"], rec["scenario"], rec["attempt"])] = rec
    todo = [j for j in jobs if j.key not in done or (j.clip and not Path(j.clip).exists())]
    finished = len(jobs) - len(todo)
    if on_attempt:
        on_attempt(finished, len(jobs))
    with log.open("a") as f:
        def record(index: int, rec: dict) -> None:
            nonlocal finished
            f.write(json.dumps(rec) + "\n")
            f.flush()
            done[todo[index].key] = rec
            finished += 1
            if on_attempt:
                on_attempt(finished, len(jobs))

        run_jobs(run_attempt, todo, backend, on_result=record)
    evaluation = {"format_version": FORMAT_VERSION, "policies": [p[0] for p in policies],
                  "roads": list(cfg.resolved_roads()), "walking_speed_mps": cfg.walking_speed_mps,
                  "config": asdict(cfg), "attempts": [done[j.key] for j in jobs]}
    (out_dir / "evaluation.json").write_text(json.dumps(evaluation, indent=1))
    if clips:
        (out_dir / "clips.json").write_text(json.dumps({"clips": [
            {"file": str(Path(j.clip).relative_to(out_dir)), "policy": j.policy, "road": j.road,
             "scenario": j.scenario, "attempt": j.attempt, "outcome": done[j.key]["outcome"],
             "caption": f"{j.policy} on {j.road}, {j.scenario} attempt {j.attempt}: {done[j.key]['outcome']}"}
            for j in jobs if j.clip]}, indent=1))
    return evaluation


def success_table(evaluation: dict) -> dict[str, dict[str, dict[str, int]]]:
    """policy -> scenario -> {"attempts", "successes"} over all roads."""
    table: dict[str, dict[str, dict[str, int]]] = {}
    for a in evaluation["attempts"]:
        cell = table.setdefault(a["policy"], {}).setdefault(a["scenario"], {"attempts": 0, "successes": 0})
        cell["attempts"] += 1
        cell["successes"] += bool(a["success"])
    return table
