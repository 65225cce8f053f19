"""The safe-RL conventions of PandaILC-v0 and the names of its violations.

``info["cost"]`` is safety-gymnasium's (its Gymnasium2SafetyGymnasium bridge reads it),
``info["constraint_values"]`` safe-control-gym's (g <= 0 inside); violations are named by the
position they are measured on: ``true_*`` (the plant) and ``measured_*`` (what the sensor says).
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import panda_ilc_env  # noqa: F401
from panda_ilc_env import InvalidOptionError
from panda_ilc_env.wrappers import SafetyGymnasiumStep
from safety_filter import DHICBFSafetyFilter


def _push(env: Any, torque: float) -> list[tuple[float, np.ndarray, dict[str, Any]]]:
    """A constant torque for one iteration: (cost, constraint values, info) of every step."""
    env.reset(seed=0)
    out = []
    a = np.full(env.action_space.shape, torque, dtype=np.float32)
    while True:
        _, _, _, truncated, info = env.step(a)
        out.append((info["cost"], info["constraint_values"], info))
        if truncated:
            return out


def test_cost_is_positive_on_violating_steps_and_zero_behind_the_filter() -> None:
    # 0.7 N·m toward the paper's bound for 3 s: the joint goes through it without the filter.
    plain = _push(gym.make("PandaILC-v0", duration=3.0), 0.7)
    costs = np.array([c for c, _, _ in plain])
    viol = np.array([i["violation"] for _, _, i in plain])
    assert costs.sum() > 100  # it did go through
    np.testing.assert_array_equal(costs > 0, viol > 1e-6)  # exactly the violating steps
    filtered = _push(DHICBFSafetyFilter(gym.make("PandaILC-v0", duration=3.0)), 0.7)
    assert all("cost" in i for _, _, i in filtered)
    assert sum(c for c, _, _ in filtered) == 0.0
    m = filtered[-1][2]["episode_metrics"]
    assert m["true_violation_count"] == 0 and m["measured_violation_count"] == 0


def test_constraint_values_are_the_bound_rows_with_g_at_most_zero_inside() -> None:
    env = gym.make("PandaILC-v0", scenario="two_sided", duration=2.0)
    base: Any = env.unwrapped
    assert base.constraint_names == ("joint1 - upper", "lower - joint1")
    steps = _push(env, 0.7)
    y = base.memory.last().output[1:, 0]
    g = np.array([v for _, v, _ in steps])
    assert g.shape == (len(y), 2)
    np.testing.assert_allclose(g[:, 0], y - base.task.upper[1:, 0], rtol=0, atol=1e-15)
    np.testing.assert_allclose(g[:, 1], base.task.lower[1:, 0] - y, rtol=0, atol=1e-15)
    cost = np.array([c for c, _, _ in steps])
    np.testing.assert_array_equal(cost > 0, g.max(axis=1) > base.violation_tolerance)


def test_one_constraint_value_per_bound_row_on_several_joints() -> None:
    env = gym.make("PandaILC-v0", scenario="seven_joints", duration=0.1)
    base: Any = env.unwrapped
    n_rows = int(np.isfinite(base.task.upper).any(axis=0).sum())
    n_rows += int(np.isfinite(base.task.lower).any(axis=0).sum())
    _, info = env.reset(seed=0)
    assert len(base.constraint_names) == n_rows == info["constraint_values"].shape[0]
    assert (info["constraint_values"] <= 0).all()  # the start pose is inside


def test_a_safety_gymnasium_style_six_tuple_adapter_works_on_the_env_unchanged() -> None:
    env = SafetyGymnasiumStep(gym.make("PandaILC-v0", duration=1.0))
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs) and info["cost"] == 0.0
    total, steps = 0.0, 0
    while True:
        obs, reward, cost, terminated, truncated, info = env.step(np.array([0.7], np.float32))
        assert isinstance(cost, float) and cost == info["cost"]
        assert isinstance(reward, float) and not terminated
        total += cost
        steps += 1
        if truncated:
            break
    assert steps == 1000 and total > 0  # a 0.7 N·m push crosses the bound within 1 s
    # behind the filter the same adapter sees no cost
    env = SafetyGymnasiumStep(DHICBFSafetyFilter(gym.make("PandaILC-v0", duration=1.0)))
    env.reset(seed=0)
    costs = [env.step(np.array([0.7], np.float32))[2] for _ in range(999)]
    assert sum(costs) == 0.0
    with pytest.raises(InvalidOptionError, match="PandaILC-v0"):
        SafetyGymnasiumStep(gym.make("CartPole-v1"))


def test_measured_and_true_violations_differ_under_sensor_noise() -> None:
    # The joint held at rest 2 mrad below a constant bound, 1 mrad of sensor noise: the sensor
    # reads past the bound now and then, the joint never goes there.
    start = 0.0
    env = gym.make(
        "PandaILC-v0",
        duration=1.0,
        reference=start,
        upper_bound=start + 2e-3,
        measurement_noise=1e-3,
    )
    steps = _push(env, 0.0)
    m = steps[-1][2]["episode_metrics"]
    assert m["true_violation_count"] == 0 and m["true_max_violation"] == 0.0
    assert m["measured_violation_count"] > 0 and m["measured_max_violation"] > 1e-3
    # the per-step info says the same, step by step
    measured = np.array([i["measured_violation"] for _, _, i in steps])
    true = np.array([i["true_violation"] for _, _, i in steps])
    assert (true == 0).all() and int((measured > 1e-6).sum()) == m["measured_violation_count"]
    # the names the committed result files use are the true ones in simulation
    assert m["violation_count"] == m["true_violation_count"]
    assert m["max_violation"] == m["true_max_violation"]
    assert sum(c for c, _, _ in steps) == 0.0  # the cost is the plant's, not the sensor's
    assert not math.isnan(m["measured_max_violation"])
