"""Exceptions raised by the agents; all derive from :class:`AgentError`."""

from __future__ import annotations

__all__ = ["AgentError", "InvalidAgentConfigError"]


class AgentError(Exception):
    """Base class of every error the agents raise on purpose."""


class InvalidAgentConfigError(AgentError, ValueError):
    """A gain, horizon or option that cannot define an agent; the message gives the valid range."""
