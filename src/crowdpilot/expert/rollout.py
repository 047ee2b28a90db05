"""The expert driving alone: one episode of the campus env under ``pi*``, frame by frame.

This is what ``crowdpilot sim`` shows, what ``crowdpilot collect`` records for behaviour cloning,
and what the expert's success rate is measured with.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

from crowdpilot.expert.noise import LateBypass, NoiseInjector, SteeringNoise
from crowdpilot.expert.scripted import ScriptedExpert
from crowdpilot.sim.env import CampusEnv

Action = tuple[float, float]
OnFrame = Callable[[dict, dict, "Action | None", "Action | None"], None]


def expert_episode(env: CampusEnv, expert: ScriptedExpert, seed: int, on_frame: OnFrame | None = None,
                   options: dict | None = None, noise: SteeringNoise = SteeringNoise(),
                   late: LateBypass = LateBypass()) -> dict:
    """Drive one seeded episode with ``expert``; returns the final ``info`` (with ``metrics``).
    ``options`` go to ``env.reset`` (e.g. ``{"scenario": "crossing"}``); with ``noise`` active the
    executed steering gets its impulses, with ``late`` active the executed action may come from an
    expert that starts its bypass late (:mod:`crowdpilot.expert.noise`; both drawn from ``seed``).

    ``on_frame(obs, info, action, executed)`` sees every observation with the expert's action for
    it and the action executed (the same without noise), and the last observation (after the
    episode ended) with both ``None``.
    """
    expert.reset()
    obs, info = env.reset(seed=seed, options=options)
    inject = NoiseInjector(noise, seed, expert.car.dt_s, expert.car.max_steer_deg) if noise.active else None
    start = late.draw(seed)
    driver = None if start is None else ScriptedExpert(dataclasses.replace(expert.cfg, bypass_start_m=start),
                                                       expert.car, expert.rules)
    while True:
        action = expert.act(info["state"])
        executed = action if driver is None else driver.act(info["state"])
        executed = inject(info["state"].t_s, executed) if inject else executed
        if on_frame:
            on_frame(obs, info, action, executed)
        obs, _, terminated, truncated, info = env.step(executed)
        if terminated or truncated:
            if on_frame:
                on_frame(obs, info, None, None)
            return info
