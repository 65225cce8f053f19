"""Bad input gets a clear error and corrupts nothing: actions, custom tasks, options."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import panda_ilc_env
from panda_ilc_env import (
    SCENARIOS,
    InvalidActionError,
    InvalidOptionError,
    InvalidTaskError,
    PandaILCError,
)


def _snapshot(env: panda_ilc_env.PandaILCEnv) -> tuple:
    d = env.data
    return (d.time, d.qpos.copy(), d.qvel.copy(), d.ctrl.copy(), env.step_index)


def _same(a: tuple, b: tuple) -> bool:
    return (
        a[0] == b[0]
        and a[4] == b[4]
        and all(np.array_equal(x, y) for x, y in zip(a[1:4], b[1:4], strict=True))
    )


BAD_ACTIONS = [
    np.array([np.nan], dtype=np.float32),
    np.array([np.inf], dtype=np.float32),
    np.array([-np.inf]),
    np.zeros(2, dtype=np.float32),
    np.zeros(0, dtype=np.float32),
    np.zeros((1, 2)),
    ["a"],
    None,
]


@pytest.mark.parametrize("action", BAD_ACTIONS, ids=repr)
def test_bad_action_raises_before_mujoco(make_env, action) -> None:
    env = make_env()
    env.reset(seed=0)
    for _ in range(5):
        env.step(np.array([0.3], dtype=np.float32))
    before = _snapshot(env)
    with pytest.raises(InvalidActionError) as err:
        env.step(action)
    assert isinstance(err.value, ValueError)
    assert _same(before, _snapshot(env))
    assert env.data.ctrl[0] == pytest.approx(0.3)  # the last good torque, not zeroed by MuJoCo
    env.step(np.array([0.3], dtype=np.float32))  # the episode carries on
    assert env.step_index == 6


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("where", [0, 1])
def test_bad_multi_joint_action_raises(make_env, bad: float, where: int) -> None:
    env = make_env(scenario="multi_joint")
    env.reset(seed=0)
    a = np.array([0.1, 0.1])
    a[where] = bad
    before = _snapshot(env)
    with pytest.raises(InvalidActionError, match="finite"):
        env.step(a)
    assert _same(before, _snapshot(env))
    with pytest.raises(InvalidActionError, match=r"shape \(2,\)"):
        env.step(np.zeros(3))


def test_wrong_shape_message_names_the_joints(make_env) -> None:
    env = make_env()
    env.reset(seed=0)
    with pytest.raises(InvalidActionError, match=r"shape \(1,\).*\(1,\).*got shape \(3,\)"):
        env.step(np.zeros(3))


def test_unknown_scenario_lists_valid_names() -> None:
    with pytest.raises(InvalidTaskError) as err:
        gym.make("PandaILC-v0", scenario="papr")
    for name in SCENARIOS:
        assert name in str(err.value)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"reference": lambda t: np.where(t > 0.02, np.nan, 0.0)}, "NaN"),
        ({"reference": lambda t: np.where(t > 0.02, np.inf, 0.0)}, "inf"),
        ({"upper_bound": lambda t: np.full_like(t, np.nan)}, "NaN"),
        ({"upper_bound": -np.inf}, "-inf"),
        ({"lower_bound": np.inf, "no_upper_bound": True}, r"\+inf"),
        ({"reference": lambda t: np.zeros((t.size, 3))}, "shape"),
        ({"reference": lambda t: np.zeros(5)}, "shape"),
        ({"reference": "zero"}, "not text"),
        # numpy would read "0.3" as 0.3: text is refused, not parsed
        ({"upper_bound": "0.3"}, r"upper_bound: got '0.3'; give a number"),
        ({"lower_bound": ["-0.1"]}, "not text"),
        ({"upper_bound": lambda t: np.full(t.shape, "0.3")}, "not text"),
        ({"reference": [object()]}, "not numbers"),
        ({"reference": lambda t: [__import__("math").sin(x) for x in t] + 1}, "vectorised"),
        ({"upper_bound": 0.1, "lower_bound": 0.2}, "lower_bound > upper_bound"),
        ({"upper_bound": -0.1}, "outside the safe set"),
        ({"lower_bound": 0.05, "no_upper_bound": True}, "outside the safe set"),
        ({"reference": lambda t: 0.3 + 0 * t}, "starts at 0.3000 rad"),
        ({"reference": 3.5}, "outside the joint range"),
        ({"duration": 0.0}, "positive"),
        ({"duration": 0.005}, "at least 10"),
        ({"duration": 0.0505}, "whole number"),
        ({"joints": (1, 1)}, "distinct"),
        ({"joints": (0,)}, "1 to 7"),
        ({"joints": ()}, "1 to 7"),
    ],
)
def test_custom_task_is_validated_up_front(kwargs: dict, match: str) -> None:
    kwargs.setdefault("duration", 0.05)
    with pytest.raises(InvalidTaskError, match=match):
        panda_ilc_env.PandaILCEnv(**kwargs)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"torque_limit": 0.0}, r"\(0, actuator limit\]"),
        ({"torque_limit": -0.7}, "actuator limit"),
        ({"torque_limit": 88.0}, "87"),
        ({"torque_limit": 13.0, "joints": 5, "reference": 0.0}, "12"),
        ({"torque_limit": [0.7, 0.7]}, "one per joint"),
        ({"torque_limit": float("nan")}, "finite"),
        ({"measurement_noise": -1e-3}, ">= 0"),
        ({"disturbance": float("inf")}, ">= 0"),
        ({"payload_mass": -1.0}, ">= 0"),
        ({"render_mode": "human"}, "rgb_array"),
        ({"preview_steps": (0, 10)}, "positive"),
        ({"initial_qpos": [0.0] * 6}, "7 numbers"),
    ],
)
def test_options_are_validated(kwargs: dict, match: str) -> None:
    kwargs.setdefault("duration", 0.05)
    with pytest.raises((InvalidOptionError, InvalidTaskError), match=match) as err:
        panda_ilc_env.PandaILCEnv(**kwargs)
    assert isinstance(err.value, PandaILCError) and isinstance(err.value, ValueError)


def test_initial_qpos_outside_the_joint_range_is_refused() -> None:
    q = panda_ilc_env.START_QPOS.copy()
    q[3] = 0.0  # joint 4's range is [-3.0718, -0.0698]
    with pytest.raises(InvalidTaskError, match="outside the joint ranges"):
        panda_ilc_env.PandaILCEnv(duration=0.05, initial_qpos=q)


def test_per_joint_torque_limits_set_the_action_space(make_env) -> None:
    env = make_env(scenario="multi_joint", torque_limit=[0.7, 5.0])
    assert env.action_space.high.tolist() == pytest.approx([0.7, 5.0])
    env.reset(seed=0)
    env.step(np.array([10.0, -10.0], dtype=np.float32))
    assert env.trajectory()["input"][0].tolist() == pytest.approx([0.7, -5.0])


@settings(max_examples=30, deadline=None)
@given(
    up=st.floats(-0.5, 0.5, allow_nan=False),
    low=st.floats(-0.5, 0.5, allow_nan=False),
)
def test_constant_bounds_accepted_iff_they_contain_the_start(up: float, low: float) -> None:
    ok = low <= 0.0 <= up
    if ok:
        env = panda_ilc_env.PandaILCEnv(duration=0.05, upper_bound=up, lower_bound=low)
        assert env.task.upper[0, 0] == up and env.task.lower[0, 0] == low
        ref = env.task.reference[:, 0]
        assert env.task.conflict[:, 0].tolist() == ((ref > up) | (ref < low)).tolist()
    else:
        with pytest.raises(InvalidTaskError):
            panda_ilc_env.PandaILCEnv(duration=0.05, upper_bound=up, lower_bound=low)


def test_custom_functions_constants_and_arrays_all_work(make_env) -> None:
    env = make_env(
        duration=0.1,
        reference=lambda t: 0.1 * np.sin(2 * np.pi * t),
        upper_bound=lambda t: 0.05 + 0 * t,
        lower_bound=-0.2,
    )
    t = env.task.time
    assert np.allclose(env.task.reference[:, 0], 0.1 * np.sin(2 * np.pi * t))
    assert np.all(env.task.upper == 0.05) and np.all(env.task.lower == -0.2)
    assert env.task.conflict[:, 0].tolist() == (0.1 * np.sin(2 * np.pi * t) > 0.05).tolist()


@pytest.mark.parametrize("capacity", [0, -1, 2.5, "3", True])
def test_memory_capacity_is_validated(capacity) -> None:
    with pytest.raises(InvalidOptionError, match="memory_capacity"):
        panda_ilc_env.PandaILCEnv(duration=0.05, memory_capacity=capacity)
