"""Recording the expert's demonstrations into the store: the data collection of Algorithm 1.

Each frame keeps the three images, the expert's action (also the executed one: the expert drives),
``mu*`` as ``subtask_expert`` and the sim clock. Episodes are keyed by (source, scenario, seed):
re-running a collection skips the episodes already stored, so an interrupted one resumes.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

from crowdpilot.data.store import CAMERAS, EpisodeStore, Frame
from crowdpilot.expert.rollout import expert_episode
from crowdpilot.expert.scripted import ScriptedExpert
from crowdpilot.labels import Driver, Source
from crowdpilot.sim.env import CampusEnv
from crowdpilot.sim.scenarios import Scenario
from crowdpilot.sim.scene import CameraRig
from crowdpilot.sim.world import WorldConfig

SOURCE = Source.EXPERT.value


def collect_expert(store: EpisodeStore, scenarios: Sequence[Scenario], regions: Sequence[str], episodes: int,
                   seed: int = 0, world: WorldConfig = WorldConfig(), camera: CameraRig | None = None,
                   on_frame: Callable[[], None] | None = None) -> list[str]:
    """Record ``episodes`` expert episodes, cycling through ``scenarios``; returns the new episode ids.

    Episode ``k`` uses scenario ``scenarios[k % len]`` and seed ``seed + k`` (which also draws its
    region from ``regions``).
    """
    camera = camera or CameraRig(width=store.info["width"], height=store.info["height"])
    done = {(m.get("source"), m.get("scenario"), m.get("seed")) for m in map(store.meta, store.episode_ids())}
    env = CampusEnv(scenario=scenarios[0].value, region=list(regions), camera=camera, world=world)
    expert = ScriptedExpert(car=world.car, scenario=world.scenario)
    new_ids: list[str] = []
    try:
        for k in range(episodes):
            scenario, ep_seed = scenarios[k % len(scenarios)], seed + k
            if (SOURCE, scenario.value, ep_seed) in done:
                continue
            with store.writer(source=SOURCE, iteration=0, scenario=scenario.value, seed=ep_seed) as writer:

                def record(obs: dict, info: dict, action, writer=writer) -> None:
                    if action is None:
                        return  # the last observation has no action to pair with
                    t = info["state"].t_s
                    writer.add(Frame(timestamp_s=t, speed_mps=float(obs["speed"][0]),
                                     expert_steer_deg=action[0], expert_speed_mps=action[1],
                                     executed_steer_deg=action[0], executed_speed_mps=action[1],
                                     driver=int(Driver.EXPERT), subtask_expert=int(info["subtask"]),
                                     t_left_s=t, t_center_s=t, t_right_s=t),
                               {c: obs[c] for c in CAMERAS})
                    if on_frame:
                        on_frame()

                final = expert_episode(env, expert, ep_seed, record, options={"scenario": scenario.value})
                new_ids.append(writer.commit(region=final["region"], outcome=final["outcome"],
                                             metrics=final["metrics"]))
    finally:
        env.close()
    return new_ids
