"""The one exception family of cablegrad.

Every message names the input, what was expected and what to do.
"""

from __future__ import annotations


class CablegradError(Exception):
    """Base of every error cablegrad raises on purpose."""


class SceneError(CablegradError, ValueError):
    """A scene, scene file, mesh or cable that cannot be used as given."""


class PluginError(CablegradError, LookupError):
    """An unknown plugin name, or a plugin whose framework is not installed."""


class MissingFrameworkError(PluginError, ImportError):
    """A backend's framework (Warp, PyTorch, JAX) is not installed."""


class SimulationError(CablegradError, RuntimeError):
    """A rollout that became unstable (NaN, inf or runaway velocities).

    `members`: for a batch of rollouts, the members found unstable (None where not known), so a
    multi-start run can drop them and go on with the others.
    """

    def __init__(self, message: str = "", members=None):
        super().__init__(message)
        self.members = None if members is None else tuple(int(m) for m in members)


class InputError(CablegradError, ValueError):
    """An array argument with the wrong shape, dtype or values."""


class SceneWarning(UserWarning):
    """Something in a scene that works but probably is not what was meant."""


class PluginWarning(UserWarning):
    """A plugin that loaded but not as its author meant: a name clash, a misspelled hook."""
