"""Closed-loop evaluation of a policy alone in the simulator: it drives from the centre camera,
nobody takes over, and each episode ends in its outcome.

This is the quick check after behaviour cloning (``crowdpilot rollout``): success per scenario on
training and on test regions, through the one drive loop with the gate off. The paper's full
protocol (successful attempts per road, time without intervention) runs the same loop with the
expert's gate.
"""

from __future__ import annotations

import collections
from collections.abc import Callable, Sequence

from crowdpilot import seeds
from crowdpilot.drive.loop import DriveConfig, drive_episode
from crowdpilot.expert.scripted import ScriptedExpert
from crowdpilot.policy.model import HierarchicalPolicy
from crowdpilot.policy.runtime import TorchPolicy
from crowdpilot.sim.env import CampusEnv
from crowdpilot.sim.scenarios import Scenario
from crowdpilot.sim.scene import CameraRig
from crowdpilot.sim.world import WorldConfig


def policy_episode(env: CampusEnv, model: HierarchicalPolicy, seed: int, options: dict | None = None,
                   world: WorldConfig = WorldConfig()) -> dict:
    """One episode driven by ``model`` through the drive loop, nobody taking over (the scripted
    expert only gives ``mu*``); returns the final info (outcome, metrics) plus how often the
    meta-controller agreed with ``mu*``."""
    agreed: list[bool] = []  # per step: the meta-controller named mu*
    final = drive_episode(env, seed, ScriptedExpert.of(world),
                          TorchPolicy(model),  # with the earlier frames a motion_gap policy sees
                          DriveConfig(gate=False, assist_subtask=False),
                          lambda tick: agreed.append(not tick.meta_disagrees), options=options)
    final["meta_agreement"] = sum(agreed) / len(agreed)
    return final


def evaluate(model: HierarchicalPolicy, scenarios: Sequence[Scenario], regions: Sequence[str], episodes: int,
             seed: int = seeds.CLOSED_LOOP, world: WorldConfig = WorldConfig(),
             on_episode: Callable[[str, dict], None] | None = None) -> dict[str, dict]:
    """Per scenario: episodes, successes, the outcome counts and the mean meta-controller agreement."""
    cfg = model.cfg
    rig = CameraRig(width=cfg.image_width, height=cfg.image_height)
    results: dict[str, dict] = {}
    env = CampusEnv(scenario=scenarios[0].value, region=list(regions), camera=rig, world=world, cameras=("center",))
    try:
        for scenario in scenarios:
            outcomes: collections.Counter = collections.Counter()
            agreement = 0.0
            for k in range(episodes):
                info = policy_episode(env, model, seed + k, {"scenario": scenario.value}, world)
                outcomes[info["outcome"]] += 1
                agreement += info["meta_agreement"]
                if on_episode:
                    on_episode(scenario.value, info)
            results[scenario.value] = {"episodes": episodes, "success": outcomes["success"],
                                       "outcomes": dict(outcomes), "meta_agreement": agreement / episodes}
    finally:
        env.close()
    return results
