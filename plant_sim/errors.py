"""The project's errors, in a module that imports nothing (catching one loads no YAML, no
Zenoh, no job store). :mod:`scanctl.errors` gathers them with the drivers' for scripts."""

from __future__ import annotations

__all__ = ["ConfigError", "ServiceError", "NoReply"]


class ConfigError(ValueError):
    """A config or message value is missing, unknown or out of range.

    Attributes
    ----------
    field : str
        Dotted path of the offending key, e.g. ``"tube.wall"``.
    reason : str
        Why it was rejected, for a person.
    """

    def __init__(self, field: str, reason: str):
        self.field = field
        self.reason = reason
        super().__init__(f"{field}: {reason}")

    def __reduce__(self):  # survives pickling (errors from a planner process)
        return (type(self), (self.field, self.reason))


class ServiceError(RuntimeError):
    """A service (a daemon, a plant) did not answer or refused: said in one line, exit code 3."""


class NoReply(ServiceError):
    """Nobody (allowed to) answered a query."""
