"""Shared pytest set-up: headless rendering and small PandaILC-v0 factories."""

from __future__ import annotations

import os

# MuJoCo picks its OpenGL backend when it is first imported; make that EGL (headless) whatever
# the test modules import first.
os.environ.setdefault("MUJOCO_GL", "egl")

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
