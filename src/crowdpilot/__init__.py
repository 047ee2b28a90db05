"""crowdpilot: imitation learning for a small robot car among pedestrians."""

__version__ = "0.1.0"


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
