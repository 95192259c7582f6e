"""Exceptions of the factory. Each message is one line naming the file/element/robot at fault."""


class FactoryError(Exception):
    """Base class of the factory's user-facing errors."""


class ScenarioError(FactoryError):
    """A floor plan (MJCF) or scenario override is invalid; the message names file and element."""


class PhysicsError(FactoryError):
    """The simulation became unhealthy (NaN, a robot tipped over or left the floor)."""


class ActionError(FactoryError, ValueError):
    """An action passed to the environment is invalid (unknown agent, out of range, missing)."""
