"""How exact must a learner be? The scripted expert, made imperfect in one way at a time, drives the
validation attempts as the learner does: through the takeover gate, unassisted, as the protocol
judges a policy.

Each perturbation is one way a policy from pixels can fall short of the expert:

- ``side=wrong``: it passes every oncoming walker on the other side than the expert would (the
  side is decided at ``bypass_start_m``, 9 m, where the walker's offset from the path's centre is
  0.8-2.7 pixels of a 64-pixel-wide image); ``side=coin``: a fair coin picks the side, as a
  policy that cannot read that offset would;
- ``delay=K``: it acts on what it saw K control steps (K/10 s) before;
- ``noise=S``: Gaussian steering noise of S degrees on every step.

The perturbed expert names ``mu*`` as its sub-task (a perfect meta-controller), so the table
isolates the action. Prints one row per perturbation: successes per scenario with 95% Wilson
intervals, and the gate's first reasons. Nothing is rendered (the perturbed expert reads the
simulator's state), so 48 attempts take 20-50 s on one core.

    python benchmarks/tolerance.py [--attempts 6] [--perturbations none,side=wrong,side=coin,delay=3,noise=4]
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import time
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Perturbation:
    """One way to fall short of the expert (see the module docstring)."""

    side: str = "expert"  # "expert", "wrong" or "coin"
    delay: int = 0  # control steps
    noise_deg: float = 0.0

    @classmethod
    def parse(cls, text: str) -> Perturbation:
        if text == "none":
            return cls()
        key, _, value = text.partition("=")
        if key == "side" and value in ("wrong", "coin"):
            return cls(side=value)
        if key == "delay" and value.isdigit():
            return cls(delay=int(value))
        if key == "noise":
            try:
                return cls(noise_deg=float(value))
            except ValueError:
                pass
        raise SystemExit(f"--perturbations: {text!r} is none of none, side=wrong, side=coin, delay=K, noise=S")


def _sided_expert():
    from crowdpilot.expert.scripted import ScriptedExpert

    class SidedExpert(ScriptedExpert):
        """The scripted expert passing oncoming walkers on the side ``side`` picks: "wrong" (the one with
        less room) or "coin"."""

        def __init__(self, side: str, rng: np.random.Generator, **kw):
            super().__init__(**kw)
            self.side, self.rng = side, rng

        def bypass_side(self, enc) -> float:
            room = super().bypass_side(enc)
            if self.side == "wrong":
                return -room
            return float(self.rng.choice((-1.0, 1.0))) if self.side == "coin" else room

    return SidedExpert


class PerturbedExpert:
    """A learner for the drive loop that is the scripted expert reading ``env``'s state, perturbed."""

    def __init__(self, env, perturbation: Perturbation, seed: int):
        world = env.world_cfg
        self.env, self.p = env, perturbation
        self.rng = np.random.default_rng(seed)
        self.expert = _sided_expert()(perturbation.side, self.rng, car=world.car, scenario=world.scenario)
        self.history: list[tuple[float, float]] = []

    def reset(self) -> None:
        self.expert.reset()
        self.history = []

    def __call__(self, frame, subtask):
        from crowdpilot.policy.model import PolicyOutput

        state = self.env.world.privileged()
        steer, speed = self.expert.act(state)
        if self.p.noise_deg:  # within the car's limits, as a policy's decoded action is
            limit = self.expert.car.max_steer_deg
            steer = float(np.clip(steer + self.rng.normal(0.0, self.p.noise_deg), -limit, limit))
        self.history.append((steer, speed))
        steer, speed = self.history[max(0, len(self.history) - 1 - self.p.delay)]
        return PolicyOutput(state.subtask, steer, speed, (), (), ())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--attempts", type=int, default=0, help="attempts per road and scenario (0: the "
                        "validation protocol's)")
    parser.add_argument("--perturbations", default="none,side=wrong,side=coin,delay=3,noise=4")
    args = parser.parse_args()

    from crowdpilot.drive.loop import answer_steps
    from crowdpilot.evaluation.protocol import attempt_steps, plan_attempts
    from crowdpilot.evaluation.stats import wilson_interval
    from crowdpilot.experiment import ExperimentConfig
    from crowdpilot.sim.env import CampusEnv

    cfg = ExperimentConfig()
    protocol = dataclasses.replace(cfg.validation, attempts=args.attempts) if args.attempts else cfg.validation
    env = CampusEnv(scenario="path_following", region="train", world=cfg.world, render_cameras=False)
    print(f"validation roads at layout {protocol.layout_seed}, {protocol.attempts} attempts a road and scenario; "
          "the expert perturbed drives as the learner, through the gate")
    print("| perturbation | " + " | ".join(protocol.scenarios) + " | first takeover reasons |")
    print("|---" * (len(protocol.scenarios) + 2) + "|")
    for text in args.perturbations.split(","):
        perturbation = Perturbation.parse(text.strip())
        t0 = time.perf_counter()
        records = []
        for job in plan_attempts([(text, 0, "perturbed")], protocol, cfg.world):
            learner = PerturbedExpert(env, perturbation, job.seed)
            records.append(answer_steps(attempt_steps(env, job), learner))
        cells = []
        for s in protocol.scenarios:
            these = [r for r in records if r["scenario"] == s]
            k, n = sum(r["success"] for r in these), len(these)
            lo, hi = wilson_interval(k, n)
            cells.append(f"{k}/{n} ({100 * lo:.0f}-{100 * hi:.0f}%)")
        reasons = collections.Counter((r["takeover_reason"] or r["outcome"]).split(" in ")[0].split(" of ")[0]
                                      for r in records if not r["success"])
        top = "; ".join(f"{v} x {k}" for k, v in reasons.most_common(3))
        print(f"| {text} | " + " | ".join(cells) + f" | {top} |  ({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
