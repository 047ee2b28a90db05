"""Where correct actions come from: the privileged scripted expert (and, later, human devices)."""

from crowdpilot.expert.scripted import ExpertConfig, ScriptedExpert, Takeover

__all__ = ["ExpertConfig", "ScriptedExpert", "Takeover"]
