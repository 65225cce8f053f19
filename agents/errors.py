"""Exceptions raised by the agents; all derive from :class:`AgentError`."""

from __future__ import annotations

from collections.abc import Sequence

from panda_ilc_env.errors import unknown_name_message

__all__ = [
    "AgentError",
    "ComponentUnavailableError",
    "IncompatibleComponentError",
    "InvalidAgentConfigError",
    "UnknownComponentError",
    "UnsupportedEnvError",
]


class AgentError(Exception):
    """Base class of every error the agents raise on purpose."""


class InvalidAgentConfigError(AgentError, ValueError):
    """A gain, horizon or option that cannot define an agent; the message gives the valid range."""


class UnsupportedEnvError(AgentError, TypeError):
    """An env the agent cannot drive, e.g. a vector env given to an iteration agent (those plan
    a whole iteration from one env's memory, so they need a single PandaILC env)."""


class UnknownComponentError(AgentError, LookupError):
    """A component name (agent, filter, scenario) that the registry does not hold; the message
    gives the closest valid name and lists them all."""

    def __init__(self, kind: str, name: str, valid: Sequence[str]) -> None:
        self.kind, self.name, self.valid = kind, name, list(valid)
        super().__init__(unknown_name_message(kind, name, self.valid))

    def __str__(self) -> str:
        return str(self.args[0])

    def __reduce__(self) -> tuple[type, tuple[str, str, list[str]]]:
        return type(self), (self.kind, self.name, self.valid)


class ComponentUnavailableError(AgentError, ImportError):
    """A registered component whose optional dependency is not installed here; the message names
    it and the extra that installs it."""


class IncompatibleComponentError(AgentError):
    """A component that says explicitly it cannot serve this env (e.g. an SB3 checkpoint trained
    for another joint count or observation size)."""
