"""Adapters: any callable ``f(observation, step) -> torque`` as an :class:`agents.base.Agent`, and
the zero-torque agent."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from agents.errors import InvalidAgentConfigError

__all__ = ["CallableAgent", "ZeroAgent"]

Policy = Callable[[NDArray[np.float32], int], Any]


class CallableAgent:
    """Wrap ``policy(observation, step) -> torque (N·m)``; it neither plans nor learns.

    Args:
        policy: the callable; its output is converted to a float64 array (the env clips it to
            the action space and rejects NaN/inf or a wrong shape).
        on_start: optional ``f(env)`` called at the start of each iteration.
        on_end: optional ``f(env, metrics)`` called at the end of each iteration.
    """

    def __init__(
        self,
        policy: Policy,
        *,
        on_start: Callable[[gym.Env[Any, Any]], None] | None = None,
        on_end: Callable[[gym.Env[Any, Any], Mapping[str, float]], None] | None = None,
    ) -> None:
        if not callable(policy):
            raise InvalidAgentConfigError(
                f"policy must be callable as policy(observation, step), got {policy!r}"
            )
        self.policy = policy
        self.on_start = on_start
        self.on_end = on_end

    def start_iteration(self, env: gym.Env[Any, Any]) -> None:
        """Call ``on_start`` if given."""
        if self.on_start is not None:
            self.on_start(env)

    def act(self, observation: NDArray[np.float32], step: int) -> NDArray[np.float64]:
        """The policy's torque (N·m) as a float64 array."""
        return np.asarray(self.policy(observation, step), dtype=np.float64)

    def end_iteration(self, env: gym.Env[Any, Any], metrics: Mapping[str, float]) -> None:
        """Call ``on_end`` if given."""
        if self.on_end is not None:
            self.on_end(env, metrics)


class ZeroAgent:
    """Applies zero torque at every step: the trivial baseline that needs nothing but the env."""

    def __init__(self, env: gym.Env[Any, Any]) -> None:
        base: Any = env.unwrapped
        self._u = np.zeros(base.n_joints)

    def start_iteration(self, env: gym.Env[Any, Any]) -> None:
        """Nothing to plan."""

    def act(self, observation: NDArray[np.float32], step: int) -> NDArray[np.float64]:
        """Zero torque (N·m)."""
        return self._u

    def end_iteration(self, env: gym.Env[Any, Any], metrics: Mapping[str, float]) -> None:
        """Nothing to learn."""
