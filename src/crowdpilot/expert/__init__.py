"""Where correct actions come from: the privileged scripted expert, and a person as an intervening
expert (:mod:`crowdpilot.expert.contract`; at a keyboard or gamepad: :mod:`crowdpilot.expert.keyboard`)."""

from crowdpilot.expert.contract import ExpertInput, ExpertView, InterveningExpert
from crowdpilot.expert.scripted import ExpertConfig, ScriptedExpert, Takeover

__all__ = ["ExpertConfig", "ExpertInput", "ExpertView", "InterveningExpert", "ScriptedExpert", "Takeover"]
