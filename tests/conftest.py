"""Shared pytest set-up: headless rendering and small PandaILC-v0 factories."""

from __future__ import annotations

import os

# MuJoCo picks its OpenGL backend when it is first imported; make that EGL (headless) whatever
# the test modules import first.
os.environ.setdefault("MUJOCO_GL", "egl")
# A cold compile cache is compiled in the test process (the first compiled test waits), not in
# the background: which backend "auto" picks must not depend on a race
os.environ.setdefault("PANDA_ILC_COMPILE", "inline")

from collections.abc import Callable, Iterator
from typing import Any

import pytest

import panda_ilc_env

SHORT = 0.05
"""Iteration length (s) that keeps env tests fast: 50 control steps."""


@pytest.fixture
def make_env() -> Iterator[Callable[..., panda_ilc_env.PandaILCEnv]]:
    """Factory of unwrapped envs (``duration=SHORT`` unless given); closes them afterwards."""
    made: list[panda_ilc_env.PandaILCEnv] = []

    def factory(**kwargs: Any) -> panda_ilc_env.PandaILCEnv:
        kwargs.setdefault("duration", SHORT)
        env = panda_ilc_env.PandaILCEnv(**kwargs)
        made.append(env)
        return env

    yield factory
    for env in made:
        env.close()


@pytest.fixture
def in_tmp_dir(tmp_path: Any, monkeypatch: pytest.MonkeyPatch) -> Any:
    """Run in a temporary directory: MuJoCo writes MUJOCO_LOG.TXT to the cwd on warnings."""
    monkeypatch.chdir(tmp_path)
    return tmp_path


def run_recording_actions(
    env: Any, agent: Any, seed: int | None = None
) -> tuple[dict[str, float], Any]:
    """``agents.run_iteration`` that also returns what the agent asked for at each step (before
    the env clips it into the torque box, and before any filter), shape ``(T, n)``, N·m."""
    import numpy as np

    from agents.base import run_iteration

    asked: list[Any] = []
    act = agent.act

    def recording_act(observation: Any, step: int) -> Any:
        u = act(observation, step)
        asked.append(np.array(u, dtype=np.float64, copy=True))
        return u

    agent.act = recording_act
    try:
        metrics = run_iteration(env, agent, seed=seed)
    finally:
        del agent.act  # back to the class's method
    return metrics, np.asarray(asked)
