"""Plant facts that agents derive their default gains from (no model is used for learning).

Gains are set from the joint-space inertia at the start pose so that a default works on any joint
of the Panda (joint 1 has 0.63 kg·m², joint 7 about 0.11 kg·m², armature included).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from numpy.typing import NDArray

from agents.errors import InvalidAgentConfigError

__all__ = ["TARGETS", "base_env", "joint_inertia", "reference_velocity", "tracking_target"]

TARGETS = ("desired", "safe")
"""What a tracker follows: the desired output y_d, or y_d clipped into the safe set."""


def base_env(env: gym.Env[Any, Any]) -> Any:
    """The innermost env (``env.unwrapped``), typed loosely: agents read PandaILC attributes."""
    return env.unwrapped


def joint_inertia(env: gym.Env[Any, Any]) -> NDArray[np.float64]:
    """Joint-space inertia (kg·m², diagonal) of the controlled joints at the start pose.

    Computed on a scratch ``MjData`` so the running simulation is not touched. An env that is not
    MuJoCo-based (a test plant, a real robot's adapter) may expose ``joint_inertia`` instead.
    """
    u: Any = env.unwrapped
    given = getattr(u, "joint_inertia", None)
    if given is not None:
        return np.asarray(given, dtype=np.float64).reshape(u.n_joints).copy()
    model = u.model
    data = mujoco.MjData(model)
    data.qpos[:] = u.initial_qpos
    mujoco.mj_forward(model, data)
    full = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data, full)
    idx = np.asarray(u.joint_ids) - 1
    return np.diag(full)[idx].copy()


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
