"""Agents for PandaILC-v0 behind one small protocol (:class:`agents.base.Agent`)."""

from __future__ import annotations

from agents.base import Agent, run_iteration

__all__ = ["Agent", "run_iteration"]
