"""The project's exception types: one per kind of failure, each message naming the culprit.

The CLI turns any :class:`CrowdpilotError` into a one-line message and exit code 2; everything else
is a bug and keeps its traceback.
"""


class CrowdpilotError(Exception):
    """Base class of the errors a user can cause and fix."""


class ConfigError(CrowdpilotError, ValueError):
    """A config file, field or value is wrong (message names the file, field and value)."""


class UnknownNameError(ConfigError):
    """A scenario, region or other named thing does not exist (message lists the known names)."""


class ActionError(CrowdpilotError, ValueError):
    """An action sent to the world is not finite or out of its physical range."""


class RenderBackendError(CrowdpilotError, RuntimeError):
    """No OpenGL backend could render offscreen (message says what to install)."""


class StoreError(CrowdpilotError, RuntimeError):
    """An episode store is missing, of another format version, or holds a corrupt episode (named)."""


class CheckpointError(CrowdpilotError, RuntimeError):
    """A checkpoint is missing, not crowdpilot's, or made for another setting (field and values named)."""


class RunError(CrowdpilotError, RuntimeError):
    """A run directory is missing, half-written, or made by another configuration (path and field named)."""


class OutputError(CrowdpilotError, ValueError):
    """An output path cannot take the file: its folder is missing or not writable, it is a folder, or
    it is one of the command's own inputs (path named)."""


class TubError(CrowdpilotError, ValueError):
    """A Donkeycar tub to import is missing, malformed or holds a value out of range (file, line,
    field and value named)."""


class DeviceError(CrowdpilotError, RuntimeError):
    """An input device cannot be used: its library is not installed, or it has no display (what to do named)."""


class ExpertStopped(CrowdpilotError):
    """The person at an intervening expert's device stopped the session (closed its window, pressed Escape)."""


class TrainingError(CrowdpilotError, ValueError):
    """Nothing to train on: no labelled sample in the episodes given (the store or output named)."""
