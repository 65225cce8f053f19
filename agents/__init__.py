"""Agents for PandaILC-v0 behind one small protocol (:class:`agents.base.Agent`)."""

from __future__ import annotations

from agents.base import Agent, StepRecord, run_iteration
from agents.callable import CallableAgent, ZeroAgent
from agents.errors import AgentError, InvalidAgentConfigError, UnsupportedEnvError
from agents.ilc import ILCAgent
from agents.loop import IterationTrace, loop_backend
from agents.mfipc import MFIPCAgent
from agents.options import IterativeOptions, PDOptions
from agents.pd import PDAgent
from agents.sb3 import PolicyAgent, SB3Agent

__all__ = [
    "Agent",
    "AgentError",
    "CallableAgent",
    "ILCAgent",
    "InvalidAgentConfigError",
    "IterationTrace",
    "IterativeOptions",
    "MFIPCAgent",
    "PDAgent",
    "PDOptions",
    "PolicyAgent",
    "SB3Agent",
    "StepRecord",
    "UnsupportedEnvError",
    "ZeroAgent",
    "loop_backend",
    "run_iteration",
]
