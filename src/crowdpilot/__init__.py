"""crowdpilot: imitation learning for a small robot car among pedestrians."""

__version__ = "0.1.0"
