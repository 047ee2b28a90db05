"""The expert driving alone: one episode of the campus env under ``pi*``, frame by frame.

This is what ``crowdpilot sim`` shows, what ``crowdpilot collect`` records for behaviour cloning,
and what the expert's success rate is measured with.
"""

from __future__ import annotations

from collections.abc import Callable

from crowdpilot.expert.scripted import ScriptedExpert
from crowdpilot.sim.env import CampusEnv

OnFrame = Callable[[dict, dict, "tuple[float, float] | None"], None]


def expert_episode(env: CampusEnv, expert: ScriptedExpert, seed: int, on_frame: OnFrame | None = None,
                   options: dict | None = None) -> dict:
    """Drive one seeded episode with ``expert``; returns the final ``info`` (with ``metrics``).
    ``options`` go to ``env.reset`` (e.g. ``{"scenario": "crossing"}``).

    ``on_frame(obs, info, action)`` sees every observation with the action chosen from it, and the
    last observation (after the episode ended) with ``action=None``.
    """
    expert.reset()
    obs, info = env.reset(seed=seed, options=options)
    while True:
        action = expert.act(info["state"])
        if on_frame:
            on_frame(obs, info, action)
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            if on_frame:
                on_frame(obs, info, None)
            return info
