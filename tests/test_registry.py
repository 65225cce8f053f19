"""The component registry, run_iteration's per-step callback and the StepTimer wrapper."""

from __future__ import annotations

import pickle
import re
import sys
from typing import Any

import numpy as np
import pytest

import panda_ilc_env
from agents import CallableAgent, PDAgent, StepRecord, ZeroAgent, run_iteration
from agents.errors import (
    ComponentUnavailableError,
    InvalidAgentConfigError,
    UnknownComponentError,
)
from agents.registry import AGENTS, FILTERS, SCENARIOS, available, get, make_agent, make_filter
from agents.registry import make_env as make_registry_env
from panda_ilc_env.wrappers import StepTimer
from safety_filter import DHICBFSafetyFilter


def test_every_library_scenario_is_registered_and_builds_its_env() -> None:
    assert list(SCENARIOS) == list(panda_ilc_env.SCENARIOS)
    env = make_registry_env("two_sided", duration=0.05)
    assert isinstance(env, panda_ilc_env.PandaILCEnv) and env.horizon == 50
    env.close()


@pytest.mark.parametrize(
    ("kind", "name", "hint", "valid"),
    [
        ("agent", "nope", "", "zero, pd, mfipc-paper"),
        ("agent", "mfipx", " did you mean 'mfipc'?", "zero, pd, mfipc-paper"),
        ("filter", "dhi", " did you mean 'dhi-cbf'?", "none, dhi-cbf"),
        ("scenario", "x", "", "paper"),
        ("scenario", "papr", " did you mean 'paper'?", "paper"),
    ],
)
def test_unknown_names_raise_the_typed_error_with_the_closest_and_the_valid_names(
    kind: Any, name: str, hint: str, valid: str
) -> None:
    expected = f"unknown {kind} '{name}';{hint} valid: {valid}"
    with pytest.raises(UnknownComponentError, match=re.escape(expected)):
        get(kind, name)
    err = UnknownComponentError(kind, name, ["a", "b"])
    assert str(pickle.loads(pickle.dumps(err))) == str(err)  # crosses worker processes


def test_factories_build_the_named_component_with_its_options(make_env: Any) -> None:
    env = make_env()
    filtered = make_filter("dhi-cbf", env)
    assert isinstance(filtered, DHICBFSafetyFilter)
    assert make_filter("none", env) is env
    assert isinstance(make_agent("pd-desired", filtered), PDAgent)
    with pytest.raises(InvalidAgentConfigError, match="target must be one of"):
        make_agent("pd", filtered, target="nowhere")  # options reach the agent's class
    assert isinstance(make_agent("zero", env), ZeroAgent)


def test_an_agent_without_its_optional_dependency_is_unavailable_not_imported(
    monkeypatch: pytest.MonkeyPatch, make_env: Any
) -> None:
    rl = [n for n in AGENTS if n.startswith("rl-")]
    assert rl
    monkeypatch.setitem(sys.modules, "stable_baselines3", None)
    ok, why = available(AGENTS[rl[0]])
    assert not ok and "stable_baselines3" in why and "'.[rl]'" in why
    with pytest.raises(ComponentUnavailableError, match="not available here: needs"):
        make_agent(rl[0], make_env())
    assert all(available(s)[0] for s in FILTERS.values())


def test_the_callback_sees_every_step_and_the_result_is_unchanged(make_env: Any) -> None:
    plain_env, hooked_env = make_env(), make_env()
    plain = run_iteration(plain_env, PDAgent(plain_env), seed=3)
    seen: list[StepRecord] = []
    agent = PDAgent(hooked_env)
    hooked = run_iteration(hooked_env, agent, seed=3, callback=seen.append)
    assert hooked == plain
    assert [r.step for r in seen] == list(range(hooked_env.horizon))
    assert seen[-1].truncated and not any(r.truncated for r in seen[:-1])
    assert "episode_metrics" in seen[-1].info


def test_the_callback_gets_the_agents_action_before_the_env_clips_it(make_env: Any) -> None:
    env = make_env()
    big = 100.0 * np.asarray(env.action_space.high, dtype=np.float64)  # far outside the box
    seen: list[StepRecord] = []
    metrics = run_iteration(env, CallableAgent(lambda obs, k: big), callback=seen.append)
    np.testing.assert_array_equal(seen[0].action, big)
    assert metrics["max_abs_torque"] == pytest.approx(float(env.unwrapped.torque_limit[0]))


def test_step_timer_times_the_inner_step_and_changes_nothing(make_env: Any) -> None:
    timed = StepTimer(make_env())
    assert timed.last_ns == 0
    timed.reset(seed=0)
    out = timed.step(np.zeros(timed.action_space.shape))
    assert timed.last_ns > 0
    reference = make_env()
    reference.reset(seed=0)
    np.testing.assert_array_equal(out[0], reference.step(np.zeros(reference.action_space.shape))[0])
    # wrappers above it still reach the PandaILC env
    assert isinstance(DHICBFSafetyFilter(timed).unwrapped, panda_ilc_env.PandaILCEnv)


def test_the_estimator_ablation_is_the_default_mfipc_with_the_estimator_frozen(
    make_env: Any,
) -> None:
    from agents import MFIPCAgent

    env = make_env(duration=1.0)
    frozen, default = make_agent("mfipc-frozen", env), make_agent("mfipc", env)
    assert isinstance(frozen, MFIPCAgent) and isinstance(default, MFIPCAgent)
    assert (frozen.estimator, frozen.variant) == ("frozen", default.variant)
    assert default.estimator == "adaptive"
