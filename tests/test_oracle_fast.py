"""The privileged oracle on the fused loop: its read of the live MuJoCo state compiled
(safety_filter.oracle_step) before the default filter's compiled step gives the Python loop's
numbers bit for bit."""

from __future__ import annotations

import pickle
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import panda_ilc_env
from agents.base import run_iteration
from agents.loop import IterationTrace, loop_backend
from agents.mfipc import MFIPCAgent
from safety_filter.comparators import OracleModelFactory
from safety_filter.wrapper import SafetyFilterWrapper

numba = pytest.importorskip("numba", reason="the compiled read needs the extra panda-ilc[fast]")


def _run(backend: str, scenario: str, duration: float) -> tuple[Any, list[Any]]:
    env = SafetyFilterWrapper(
        gym.make(panda_ilc_env.ENV_ID, scenario=scenario, duration=duration),
        OracleModelFactory(backend=backend),
    )
    agent = MFIPCAgent(env)
    assert loop_backend(env, agent).backend == backend
    out = []
    base: Any = env.unwrapped
    for i in range(3):
        tr = IterationTrace(base.horizon, len(base.joint_ids))
        m = run_iteration(env, agent, seed=0 if i == 0 else None, backend=backend, trace=tr)
        out.append((m, tr))
    return env, out


@pytest.mark.parametrize(
    ("scenario", "duration"), [("conflict_at_start", 0.5), ("multi_joint", 0.3)]
)
def test_the_fused_oracle_is_the_python_oracle_bit_for_bit(scenario: str, duration: float) -> None:
    env_p, runs_p = _run("python", scenario, duration)
    env_n, runs_n = _run("numba", scenario, duration)
    for (mp, tp), (mn, tn) in zip(runs_p, runs_n, strict=True):
        assert mp == mn
        for field in ("nominal", "correction", "active", "fallback", "violation"):
            np.testing.assert_array_equal(getattr(tp, field), getattr(tn, field))
    if scenario == "conflict_at_start":
        assert sum(int(t.active.sum()) for _, t in runs_p) > 100  # the rows bind
    mp, mn = env_p.core.model, env_n.core.model
    for name in ("c_max", "c_min", "c_max_receding", "c_min_receding"):
        np.testing.assert_array_equal(getattr(mp, name), getattr(mn, name))
    np.testing.assert_array_equal(env_p.core.arrays.block, env_n.core.arrays.block)
    assert env_p.core.infeasible_steps == env_n.core.infeasible_steps


def test_the_oracle_pickles_without_this_process_addresses() -> None:
    env = SafetyFilterWrapper(gym.make(panda_ilc_env.ENV_ID, duration=0.05), OracleModelFactory())
    env.reset(seed=0)
    model = env.core.model
    assert model.loop_arrays() is model.loop_arrays()  # built once
    state = model.__getstate__()
    assert state["_oa"] is None
    assert pickle.loads(pickle.dumps(model))._oa is None
