"""PandaILC-v0: Franka Panda joint tracking in which each Gymnasium episode is one ILC iteration.

Importing this package registers ``PandaILC-v0`` (MuJoCo) and ``PandaILCFranka-v0`` (the same
task on a Franka through franky, imported only when that env is made);
``gym.make("panda_ilc_env:PandaILC-v0")`` also works in a fresh process without importing it first.
"""

from __future__ import annotations

import os

# Headless rendering: MuJoCo picks its GL backend when it is first imported. EGL works on
# machines with no display; a user's own choice is kept.
os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym

from panda_ilc_env.env import (
    ACTUATOR_LIMITS,
    DEFAULT_TORQUE_LIMIT,
    METRIC_KEYS,
    MODEL_PATH,
    PandaILCEnv,
)
from panda_ilc_env.errors import (
    InvalidActionError,
    InvalidOptionError,
    InvalidTaskError,
    IterationEndedError,
    PandaILCError,
    RenderingUnavailableError,
    RobotError,
    RobotUnavailableError,
)
from panda_ilc_env.memory import IterationMemory, IterationRecord
from panda_ilc_env.task import (
    SCENARIOS,
    START_QPOS,
    Scenario,
    TaskProfile,
    build_profile,
    get_scenario,
)

__all__ = [
    "ACTUATOR_LIMITS",
    "DEFAULT_TORQUE_LIMIT",
    "ENV_ID",
    "FRANKA_ENV_ID",
    "METRIC_KEYS",
    "MODEL_PATH",
    "SCENARIOS",
    "START_QPOS",
    "InvalidActionError",
    "InvalidOptionError",
    "InvalidTaskError",
    "IterationEndedError",
    "IterationMemory",
    "IterationRecord",
    "PandaILCEnv",
    "PandaILCError",
    "RenderingUnavailableError",
    "RobotError",
    "RobotUnavailableError",
    "Scenario",
    "TaskProfile",
    "build_profile",
    "get_scenario",
    "register_envs",
]

ENV_ID = "PandaILC-v0"
FRANKA_ENV_ID = "PandaILCFranka-v0"


def register_envs() -> None:
    """Register ``PandaILC-v0`` and ``PandaILCFranka-v0`` with gymnasium (idempotent)."""
    # No max_episode_steps: the envs truncate themselves at t = T, which depends on the task.
    if ENV_ID not in gym.registry:
        # gym.make_vec builds the native vector env (N envs stepped in one call) by default
        gym.register(
            id=ENV_ID,
            entry_point="panda_ilc_env.env:PandaILCEnv",
            vector_entry_point="panda_ilc_env.vector:PandaILCVectorEnv",
        )
    if FRANKA_ENV_ID not in gym.registry:
        # The entry point is a string, so franky is imported only when this env is made.
        gym.register(id=FRANKA_ENV_ID, entry_point="panda_ilc_env.franka:PandaILCFrankaEnv")


register_envs()
