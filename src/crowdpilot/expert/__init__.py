"""Where correct actions come from: the privileged scripted expert, and a person as an intervening
expert (:mod:`crowdpilot.expert.contract`; at a keyboard or gamepad: :mod:`crowdpilot.expert.keyboard`;
with the car's RC transmitter: :mod:`crowdpilot.expert.transmitter`)."""

from crowdpilot.expert.config import ExpertConfig
from crowdpilot.expert.contract import ExpertInput, ExpertView, InterveningExpert

__all__ = ["ExpertConfig", "ExpertInput", "ExpertView", "InterveningExpert", "ScriptedExpert", "Takeover"]
_SCRIPTED = ("ScriptedExpert", "Takeover")


def __getattr__(name: str):
    # the scripted expert reads the simulator, imported only when asked for: the car has none
    if name in _SCRIPTED:
        from crowdpilot.expert import scripted

        return getattr(scripted, name)
    raise AttributeError(f"module 'crowdpilot.expert' has no attribute {name!r}")
