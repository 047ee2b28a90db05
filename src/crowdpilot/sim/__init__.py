"""The simulated campus: regions, layout, car, crowd, encounters, rendering and the gymnasium env.

``import crowdpilot`` registers the environment id ``crowdpilot/Campus-v0`` (see ``crowdpilot/__init__``).
The environment is imported when first asked for, so the geometry the episode store uses does not
pull in the renderer and the crowd (the car's light install has neither).
"""

__all__ = ["ENV_ID", "CampusEnv", "Scenario"]


def __getattr__(name: str):
    if name in ("ENV_ID", "CampusEnv"):
        from crowdpilot.sim import env

        return getattr(env, name)
    if name == "Scenario":
        from crowdpilot.sim.scenarios import Scenario

        return Scenario
    raise AttributeError(f"module 'crowdpilot.sim' has no attribute {name!r}")
