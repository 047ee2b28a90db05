"""The expert driving alone: one episode of the campus env under ``pi*``, frame by frame.

This is what ``crowdpilot sim`` shows and what the expert's success rate is measured with; the
learner-and-expert drive loop builds on the same env.
"""

from __future__ import annotations

from collections.abc import Callable

from crowdpilot.expert.scripted import ScriptedExpert
from crowdpilot.sim.env import CampusEnv


def expert_episode(env: CampusEnv, expert: ScriptedExpert, seed: int,
                   on_step: Callable[[dict, dict], None] | None = None) -> dict:
    """Drive one seeded episode with ``expert``; returns the final ``info`` (with ``metrics``).

    ``on_step(obs, info)`` is called after the reset and after every step, e.g. to write video.
    """
    expert.reset()
    obs, info = env.reset(seed=seed)
    if on_step:
        on_step(obs, info)
    while True:
        obs, _, terminated, truncated, info = env.step(expert.act(info["state"]))
        if on_step:
            on_step(obs, info)
        if terminated or truncated:
            return info
