"""The simulated campus: regions, layout, car, crowd, encounters, rendering and the gymnasium env.

Importing this package registers the environment id ``crowdpilot/Campus-v0``.
"""

import gymnasium as gym

from crowdpilot.sim.env import ENV_ID, CampusEnv
from crowdpilot.sim.scenarios import Scenario

if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="crowdpilot.sim.env:CampusEnv")

__all__ = ["ENV_ID", "CampusEnv", "Scenario"]
