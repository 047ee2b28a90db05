"""How a policy meets the oncoming walker or the crosser, attempt by attempt, on the validation roads.

Drives the validation confronting attempts of one checkpoint through the protocol's own attempt
(the same attempts, people, gate and inference runtime as ``crowdpilot evaluate --roads
validation``) with a second scripted expert riding along to say what it would do, and prints for
each attempt the car's and the walker's offsets from the path's centre line (metres, left
positive), the policy's steering against the expert's (degrees, left positive) and the sub-task
the meta-controller named (P path following, C confronting, F following, X crossing) when the
walker is 14, 11, 9, 7, 5 and 3 m ahead. The expert's side (+1: it passes left of the walker) is
decided once, 9 m before the walker.
The summary sorts the failures: at 5 m the car on the other side of the walker than the expert's
(``wrong side``), on its side without the room (``too little``), or ended before the expert
decided (``before the decision``); and it counts the attempts whose car moved more than 0.1 m
towards the walker's side of the centre line between 14 and 9 m, before the expert decides.

With ``--scenario crossing`` it drives the crossing attempts instead and prints, when the car is
5, 4, 3 and 2.5 m short of the crosser's crossing line, how far the crosser is from the car's
lateral place (metres, its side of the car positive), the car's speed and the policy's speed
against the expert's (m/s) and the sub-task named; the summary gives, for the failures and the
successes, the median over attempts of the most the policy asked above the expert 4-2 m before the line.

    python benchmarks/encounter_trace.py CHECKPOINT [--attempts 6] [--scenario crossing]

48 attempts took ~3 minutes on 2 cores. Never the test roads: what this shows chooses designs.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np

DISTANCES_M = (14.0, 11.0, 9.0, 7.0, 5.0, 3.0)
LINE_DISTANCES_M = (5.0, 4.0, 3.0, 2.5)  # the car short of the crosser's crossing line
LETTERS = "PCFX"  # the sub-tasks named, in SubTask order


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", type=Path, help="a policy checkpoint (.pt)")
    parser.add_argument("--attempts", type=int, default=6, help="attempts per validation road")
    parser.add_argument("--scenario", choices=("confronting", "crossing"), default="confronting")
    args = parser.parse_args()
    if not args.checkpoint.is_file():
        raise SystemExit(f"{args.checkpoint}: no such checkpoint")
    if args.attempts < 1:
        raise SystemExit(f"--attempts {args.attempts}: at least 1")

    from crowdpilot.evaluation.protocol import _env, plan_attempts
    from crowdpilot.experiment import ExperimentConfig
    from crowdpilot.policy.runtime import load_driver

    cfg = ExperimentConfig()
    protocol = dataclasses.replace(cfg.validation, attempts=args.attempts, scenarios=(args.scenario,))
    jobs = plan_attempts([("policy", 0, str(args.checkpoint))], protocol, cfg.world)
    learner, policy = load_driver(args.checkpoint, jobs[0].inference)  # the runtime the protocol drives with
    env = _env(cfg.world, policy.image_width, policy.image_height, ("center",))
    print(f"validation roads at layout {protocol.layout_seed}, {args.attempts} {args.scenario} attempts a road; ",
          end="")
    (trace_confronting if args.scenario == "confronting" else trace_crossing)(env, jobs, learner)


def drive_rows(env, job, learner, row):
    """Drive ``job`` through the protocol's attempt with a second expert riding along; ``row(state,
    learner_output, shadow)`` gives a tuple per tick (None: nothing to keep). Returns the attempt's
    record and the rows as an array (None if no tick gave one)."""
    from crowdpilot.drive.loop import answer_steps
    from crowdpilot.evaluation.protocol import attempt_steps
    from crowdpilot.expert.scripted import ScriptedExpert

    shadow = ScriptedExpert.of(job.world)
    rows: list[tuple] = []

    def observe(tick) -> None:
        if tick.learner is not None:
            kept = row(tick.info["state"], tick.learner, shadow)
            if kept is not None:
                rows.append(kept)

    record = answer_steps(attempt_steps(env, job, observe), learner)
    return record, (np.asarray(rows, dtype=np.float64) if rows else None)


def nearest(table: np.ndarray, d: float, within: float) -> int | None:
    """The row whose first column (metres ahead) is nearest ``d``, or None if none is within ``within``."""
    i = int(np.argmin(np.abs(table[:, 0] - d)))
    return i if abs(table[i, 0] - d) <= within else None


def trace_confronting(env, jobs, learner) -> None:
    from crowdpilot.labels import SubTask

    def row(state, out, shadow):
        expert_steer = shadow.act(state)[0]  # every step, so its bypass side is decided as the gate's
        walkers = [e for e in state.encounters if e.kind is SubTask.CONFRONTING]
        if not walkers:
            return None
        e = walkers[0]
        return (e.ped_s - state.car_s, e.ped_d, state.car_d, out.steer_deg, expert_steer, int(out.subtask),
                shadow.decided_side(e.ped) or 0.0)

    counts = {"passed": 0, "wrong side": 0, "too little": 0, "before the decision": 0, "no walker": 0}
    drifted = {"passed": 0, "failed": 0}
    print("per distance: car offset, walker offset, steering policy/expert, sub-task named")
    for job in jobs:
        record, table = drive_rows(env, job, learner, row)
        if table is None:
            counts["no walker"] += 1
            print(f"{job.road} {job.attempt:2d} {record['outcome']}: the walker never came ahead")
            continue
        side = table[-1, 6]
        cells = []
        for d in DISTANCES_M:
            i = nearest(table, d, 0.6)
            if i is None:
                cells.append(f"{d:.0f}m -")
                continue
            _, ped, car, steer, expert, named, _ = table[i]
            cells.append(f"{d:.0f}m car {car:+.2f} ped {ped:+.2f} st {steer:+5.1f}/{expert:+5.1f} "
                         f"{LETTERS[int(named)]}")
        if record["success"]:
            kind = "passed"
        elif side == 0.0:  # ended (a takeover, the path left) before the walker was 9 m ahead
            kind = "before the decision"
        else:
            i = int(np.argmin(np.abs(table[:, 0] - 5.0)))
            kind = "wrong side" if np.sign(table[i, 2] - table[i, 1]) != side else "too little"
        counts[kind] += 1
        far, near = (int(np.argmin(np.abs(table[:, 0] - d))) for d in (14.0, 9.0))
        moved = table[near, 2] - table[far, 2]
        seen = max(abs(table[far, 0] - 14.0), abs(table[near, 0] - 9.0)) <= 0.6
        if seen and abs(moved) > 0.1 and moved * table[near, 1] > 0:
            drifted["passed" if record["success"] else "failed"] += 1
        reason = record.get("takeover_reason") or ("" if record["success"] else record["outcome"])
        print(f"{job.road} {job.attempt:2d} {kind:19s} side {side:+.0f} | " + " | ".join(cells) + f" | {reason}",
              flush=True)
    print(", ".join(f"{k} {v}" for k, v in counts.items()) + f" of {len(jobs)}")
    failed = len(jobs) - counts["passed"] - counts["no walker"]
    print(f"drifted towards the walker's side 14-9 m before it: {drifted['failed']} of {failed} failures, "
          f"{drifted['passed']} of {counts['passed']} successes")


def trace_crossing(env, jobs, learner) -> None:
    from crowdpilot.labels import SubTask

    def row(state, out, shadow):
        expert_speed = shadow.act(state)[1]
        crossers = [e for e in state.encounters if e.kind is SubTask.CROSSING and not e.done]
        if not crossers:
            return None
        e = crossers[0]
        return (e.anchor_s - state.car_s, e.ped_d - state.car_d, state.car.speed_mps, out.speed_mps, expert_speed,
                int(out.subtask))

    print("per distance to the crossing line: crosser from the car, car speed, speed policy/expert, sub-task named")
    counts = {"passed": 0, "failed": 0, "no crosser": 0}
    excess: dict[str, list[float]] = {"passed": [], "failed": []}  # per attempt: most above the expert, 4-2 m
    for job in jobs:
        record, table = drive_rows(env, job, learner, row)
        if table is None:
            counts["no crosser"] += 1
            print(f"{job.road} {job.attempt:2d} {record['outcome']}: no crosser came")
            continue
        cells = []
        for d in LINE_DISTANCES_M:
            i = nearest(table, d, 0.3)
            if i is None:
                cells.append(f"{d:g}m -")
                continue
            _, rel, v, speed, expert, named = table[i]
            cells.append(f"{d:g}m ped {rel:+.2f} v {v:.2f} sp {speed:.2f}/{expert:.2f} {LETTERS[int(named)]}")
        kind = "passed" if record["success"] else "failed"
        counts[kind] += 1
        near = (table[:, 0] <= 4.0) & (table[:, 0] >= 2.0)
        if near.any():
            excess[kind].append(float((table[near, 3] - table[near, 4]).max()))
        reason = record.get("takeover_reason") or ("" if record["success"] else record["outcome"])
        print(f"{job.road} {job.attempt:2d} {kind:6s} | " + " | ".join(cells) + f" | {reason}", flush=True)
    print(", ".join(f"{k} {v}" for k, v in counts.items()) + f" of {len(jobs)}")
    print("most the policy asked above the expert's speed 4-2 m before the line, median over attempts: " + ", ".join(
        f"{k} {np.median(v):+.2f} m/s" if v else f"{k} -" for k, v in excess.items()))


if __name__ == "__main__":
    main()
