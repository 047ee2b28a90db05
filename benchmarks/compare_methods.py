"""LfI DAgger against the baselines on one harness, at the expert-labelled frames each used.

Runs (or resumes) the experiment of ``compare_methods.toml`` in a run folder: demonstrations, one
behaviour-cloning warm start, five iterations of every method (LfI, behaviour cloning at LfI's
expert-labelled frames, DAgger with a beta schedule, HG-DAgger, the Sirius-style ablation), each
policy evaluated by the protocol on the four test roads; then prints, per method and iteration,
the cumulative expert-labelled frames, interventions, wall time and the successes per scenario.

    python benchmarks/compare_methods.py [RUN] [--workers 2]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from crowdpilot.drive.parallel import Backend
from crowdpilot.experiment import load_config, run_experiment

SCENARIOS = ("confronting", "crossing", "path_following", "pedestrian_following")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", nargs="?", default="compare-run", help="run folder (resumed if it exists)")
    parser.add_argument("--workers", type=int, default=0, help="rollout processes (0: one per core)")
    args = parser.parse_args()
    cfg = load_config(Path(__file__).with_name("compare_methods.toml"))
    run = run_experiment(args.run, cfg, Backend(kind="local", workers=args.workers),
                         log=lambda line: print(line, flush=True))
    methods = json.loads((run.root / "baselines.json").read_text())["methods"]
    print(f"\n{'method':<30} {'it':>2} {'labels':>7} {'interv':>6} {'wall s':>7}  "
          + "  ".join(f"{s[:12]:>12}" for s in SCENARIOS))
    for m in methods.values():
        for row in m["iterations"]:
            cells = [row["success"].get(s, {"successes": 0, "attempts": 0}) for s in SCENARIOS]
            print(f"{m['label']:<30} {row['iteration']:>2} {row['cumulative_expert_labelled_frames']:>7} "
                  f"{row['interventions']:>6} {row['wall_s']:>7.0f}  "
                  + "  ".join(f"{c['successes']:>9}/{c['attempts']:<2}" for c in cells))
    print(f"\nstages: {json.dumps(run.info['stages'])}")


if __name__ == "__main__":
    main()
