"""Agents for PandaILC-v0 behind one small protocol (:class:`agents.base.Agent`)."""

from __future__ import annotations

from agents.base import Agent, run_iteration
from agents.errors import AgentError, InvalidAgentConfigError
from agents.pd import PDAgent

__all__ = [
    "Agent",
    "AgentError",
    "InvalidAgentConfigError",
    "PDAgent",
    "run_iteration",
]
