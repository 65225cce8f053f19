"""What the agents read from the task: the output they track and its velocity.

Nothing here touches the simulator's model: the joint inertia the gains need is identified from
data (:mod:`agents.identification`).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from agents.errors import InvalidAgentConfigError

__all__ = ["TARGETS", "base_env", "reference_velocity", "tracking_target"]

TARGETS = ("desired", "safe")
"""What a tracker follows: the desired output y_d, or y_d clipped into the safe set."""


def base_env(env: gym.Env[Any, Any]) -> Any:
    """The innermost env (``env.unwrapped``), typed loosely: agents read PandaILC attributes."""
    return env.unwrapped


def tracking_target(env: gym.Env[Any, Any], target: str = "desired") -> NDArray[np.float64]:
    """The output (rad, ``(T + 1, n)``) a tracker follows.

    ``"desired"``: the reference y_d. ``"safe"``: y_d clipped into ``[lower, upper]``, i.e. the
    bound where the two conflict, so the tracker rides the boundary itself instead of pushing
    against a safety filter.
    """
    if target not in TARGETS:
        raise InvalidAgentConfigError(f"target must be one of {TARGETS}, got {target!r}")
    task = base_env(env).task
    ref = np.asarray(task.reference, dtype=np.float64)
    if target == "safe":
        ref = np.clip(ref, np.asarray(task.lower), np.asarray(task.upper))
    return ref


def reference_velocity(env: gym.Env[Any, Any], target: str = "desired") -> NDArray[np.float64]:
    """Velocity (rad/s) of :func:`tracking_target`, shape ``(T + 1, n)``, central differences."""
    return np.gradient(tracking_target(env, target), base_env(env).task.dt, axis=0)
