"""The simulated campus: regions, layout, car, crowd, encounters, rendering and the gymnasium env.

``import crowdpilot`` registers the environment id ``crowdpilot/Campus-v0`` (see ``crowdpilot/__init__``).
"""

from crowdpilot.sim.env import ENV_ID, CampusEnv
from crowdpilot.sim.scenarios import Scenario

__all__ = ["ENV_ID", "CampusEnv", "Scenario"]
