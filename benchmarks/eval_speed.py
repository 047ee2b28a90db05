"""Evaluation speed: the protocol's attempts driven one at a time against side by side.

A job of ``side_by_side`` attempts is driven in lockstep by one worker, each attempt in its own env,
their frames inferred as one ONNX Runtime batch (:mod:`crowdpilot.evaluation.protocol`). This runs
the same attempts of one policy (the demo's configuration: ResNet-18, 64x48, the campus stem; its
upper layers freshly drawn, which end their attempts early, or ``--checkpoint`` a trained one)
serially in this process, pinned to one core, once per setting in alternation after an untimed
warm-up, and prints the median rendered steps per second of each setting, their ratio and whether
the attempts' records are identical.

    python benchmarks/eval_speed.py [--attempts 8] [--repeats 3] [--sizes 1,8] [--checkpoint P]
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from dataclasses import replace
from pathlib import Path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--attempts", type=int, default=8, help="attempts per road and scenario (4 roads, 2 scenarios)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--sizes", default="1,8", help="side_by_side settings to compare")
    parser.add_argument("--checkpoint", default=None, help="a trained policy (default: the demo's, freshly drawn)")
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})

    import torch

    from crowdpilot.drive.parallel import Backend
    from crowdpilot.evaluation.protocol import evaluate_policies
    from crowdpilot.experiment import ExperimentConfig
    from crowdpilot.learning.bc import new_policy
    from crowdpilot.policy.checkpoint import save_checkpoint

    torch.set_num_threads(1)
    cfg = ExperimentConfig()
    protocol = replace(cfg.evaluation, attempts=args.attempts, scenarios=("confronting", "path_following"),
                       clips_per_policy=0)
    with tempfile.TemporaryDirectory() as tmp:
        ckpt = Path(args.checkpoint) if args.checkpoint else Path(tmp) / "policy.pt"
        if not args.checkpoint:
            save_checkpoint(ckpt, new_policy(cfg.policy, seed=0), None, training={"complete": True})
        policies = [("policy", 0, str(ckpt))]
        sizes = [int(s) for s in args.sizes.split(",")]
        for n in sizes:  # untimed: the ONNX export and each setting's envs are built once, as in a worker
            evaluate_policies(policies, Path(tmp) / f"warm-{n}", replace(protocol, attempts=1, side_by_side=n),
                              cfg.world, Backend(kind="serial"), clips=False)
        rates: dict[int, list[float]] = {n: [] for n in sizes}
        records: dict[int, list] = {}
        for r in range(args.repeats):
            for n in sizes:
                out = Path(tmp) / f"run-{n}-{r}"
                t = time.perf_counter()
                ev = evaluate_policies(policies, out, replace(protocol, side_by_side=n), cfg.world,
                                       Backend(kind="serial"), clips=False)
                seconds = time.perf_counter() - t
                steps = sum(round(a["duration_s"] / cfg.world.car.dt_s) for a in ev["attempts"])
                rates[n].append(steps / seconds)
                records[n] = ev["attempts"]
                print(f"side_by_side={n}: {len(ev['attempts'])} attempts, {steps} steps in {seconds:.1f} s "
                      f"({steps / seconds:.0f} steps/s)", flush=True)
    base = statistics.median(rates[sizes[0]])
    for n in sizes:
        med = statistics.median(rates[n])
        same = records[n] == records[sizes[0]]
        print(f"side_by_side={n}: median {med:.0f} steps/s, {med / base:.2f}x side_by_side={sizes[0]}; "
              f"attempts identical: {same}")


if __name__ == "__main__":
    main()
