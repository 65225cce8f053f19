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

__all__ = ["joint_inertia", "reference_velocity"]


def joint_inertia(env: gym.Env[Any, Any]) -> NDArray[np.float64]:
    """Joint-space inertia (kg·m², diagonal) of the controlled joints at the start pose.

    Computed on a scratch ``MjData`` so the running simulation is not touched. An env that is not
    MuJoCo-based (a test plant, a real robot's adapter) may expose ``joint_inertia`` instead.
    """
    u = env.unwrapped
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


def reference_velocity(env: gym.Env[Any, Any]) -> NDArray[np.float64]:
    """Velocity of the reference (rad/s), shape ``(T + 1, n)``, by central differences."""
    task = env.unwrapped.task
    return np.gradient(np.asarray(task.reference), task.dt, axis=0)
