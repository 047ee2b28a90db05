"""crowdpilot: imitation learning for a small robot car among pedestrians.

Importing it registers the gymnasium environment ``crowdpilot/Campus-v0`` (normalised actions;
:class:`crowdpilot.sim.env.CampusEnv` for the physical ones), so ``gym.make("crowdpilot/Campus-v0")``
after ``import crowdpilot`` and ``gym.make("crowdpilot:crowdpilot/Campus-v0")`` both find it; the
simulator itself is imported only when an environment is made.
"""

__version__ = "0.1.0"
ENV_ID = "crowdpilot/Campus-v0"


def _register_env() -> None:
    try:
        import gymnasium as gym
    except ImportError:  # the car's light install: no simulator to register
        return

    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point="crowdpilot.sim.env:CampusEnv", kwargs={"actions": "normalized"})


_register_env()


def library_versions() -> dict[str, str]:
    """Python's and the installed versions of crowdpilot and the libraries its results depend on,
    as run folders and pretrained weights record them."""
    import platform
    from importlib import metadata

    out = {"python": platform.python_version()}
    for dist in ("crowdpilot", "torch", "torchvision", "mujoco", "onnxruntime", "pyrvo", "numpy"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = "not installed"
    return out
