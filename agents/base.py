"""The agent protocol shared by every controller in :mod:`agents`, and the iteration runner.

An agent sees one ILC iteration at a time::

    agent.start_iteration(env)          # after env.reset(): read env.unwrapped.memory, plan
    u = agent.act(obs, step)            # step k = 0 .. T-1, torque in N·m
    agent.end_iteration(env, metrics)   # after truncation: learn from the finished iteration

``env`` may be wrapped (for example by the safety filter); agents reach the task and the memory
through ``env.unwrapped``. The memory records the torque that was actually applied, so an ILC
agent behind a filter learns from the filtered input.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any, NamedTuple, Protocol, SupportsFloat, runtime_checkable

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from agents.errors import AgentError
from agents.loop import IterationTrace, LoopBackend, loop_backend, run_fused

__all__ = ["Agent", "StepCallback", "StepRecord", "run_iteration"]


@runtime_checkable
class Agent(Protocol):
    """A controller that runs one ILC iteration at a time."""

    def start_iteration(self, env: gym.Env[Any, Any]) -> None:
        """Called after ``env.reset()``, before the first :meth:`act` of an iteration."""

    def act(self, observation: NDArray[np.float32], step: int) -> NDArray[np.float64]:
        """Torque (N·m) for control step ``step`` (0-based) given the current observation."""

    def end_iteration(self, env: gym.Env[Any, Any], metrics: Mapping[str, float]) -> None:
        """Called once the iteration has ended (the env's memory holds it)."""


class StepRecord(NamedTuple):
    """What :func:`run_iteration` hands its callback after each env step."""

    step: int
    """Control step k (0-based) whose action was just applied."""
    action: Any
    """The agent's torque (N·m) for step k, as :meth:`Agent.act` returned it (before any filter
    or clipping)."""
    observation: Any
    """The observation after the step."""
    reward: SupportsFloat
    terminated: bool
    truncated: bool
    info: dict[str, Any]


StepCallback = Callable[[StepRecord], None]
"""Called after every env step of an iteration (the way stable-baselines3 callbacks hook training);
its return value is ignored."""


def run_iteration(
    env: gym.Env[Any, Any],
    agent: Agent,
    *,
    seed: int | None = None,
    options: dict[str, Any] | None = None,
    callback: StepCallback | None = None,
    backend: LoopBackend = "auto",
    trace: IterationTrace | None = None,
) -> dict[str, float]:
    """Run one ILC iteration of ``agent`` on ``env`` and return ``info["episode_metrics"]``.

    Resets ``env`` (unseeded by default: the next iteration of the current trial; pass ``seed``
    to start a new trial), calls the agent until the episode ends, then hands it the metrics.
    ``callback``, if given, is called with a :class:`StepRecord` after every step.

    ``backend``: "auto" (default) runs the iteration as one compiled loop when every component
    has a compiled part and no callback is given (:mod:`agents.loop`; the same numbers, no
    per-step ``info``), else in Python; "python" always in Python; "numba" compiled or
    :class:`~agents.errors.AgentError`. :func:`agents.loop.loop_backend` says which path a pair
    takes. ``trace``, an :class:`agents.loop.IterationTrace`, is cleared and filled with the
    iteration's nominal actions and what the filter did, on either path.
    """
    if callback is not None and backend == "numba":
        raise AgentError(
            'a per-step callback needs the Python loop: use backend="auto" or "python"'
        )
    choice = loop_backend(env, agent, "python" if callback is not None else backend)
    obs, _ = env.reset(seed=seed, options=options)
    agent.start_iteration(env)
    if trace is not None:
        trace.clear()
    if choice.backend == "numba":
        fused = run_fused(env, agent, trace)
        if fused is not None:
            return fused
        if backend == "numba":
            raise AgentError("the compiled loop declined this iteration (a component has no stage)")
    if trace is not None:
        user, tr = callback, trace

        def callback(r: StepRecord) -> None:
            tr.record(r.step, r.action, r.info)
            if user is not None:
                user(r)

    info = _steps(env, agent, obs, callback)
    metrics: dict[str, float] = dict(info["episode_metrics"])
    agent.end_iteration(env, metrics)
    return metrics


def _steps(
    env: gym.Env[Any, Any], agent: Agent, obs: Any, callback: StepCallback | None
) -> dict[str, Any]:
    """Step ``env`` with ``agent`` from ``obs`` until the episode ends; the last step's info."""
    step = 0
    while True:
        action = agent.act(obs, step)
        obs, reward, terminated, truncated, info = env.step(action)
        if callback is not None:
            callback(StepRecord(step, action, obs, reward, terminated, truncated, info))
        step += 1
        if terminated or truncated:
            return info
