"""Exceptions raised by the agents; all derive from :class:`AgentError`."""

from __future__ import annotations

__all__ = ["AgentError", "InvalidAgentConfigError", "UnsupportedEnvError"]


class AgentError(Exception):
    """Base class of every error the agents raise on purpose."""


class InvalidAgentConfigError(AgentError, ValueError):
    """A gain, horizon or option that cannot define an agent; the message gives the valid range."""


class UnsupportedEnvError(AgentError, TypeError):
    """An env the agent cannot drive, e.g. a vector env given to an iteration agent (those plan
    a whole iteration from one env's memory, so they need a single PandaILC env)."""
