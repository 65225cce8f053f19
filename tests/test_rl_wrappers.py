"""RL-facing wrappers: decision rate (held action, summed reward, truncation), actions, features."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from panda_ilc_env import PandaILCEnv
from panda_ilc_env.wrappers import (
    DecisionRate,
    FeatureMap,
    NormalizedAction,
    TrackingFeatures,
    action_to_torque,
)


class _Recorder(gym.Wrapper):
    """Records every action that reaches the plant and every per-step reward."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.actions: list[np.ndarray] = []
        self.rewards: list[float] = []
        self.costs: list[float] = []
        self.violations: list[float] = []

    def step(self, action):
        self.actions.append(np.array(action, copy=True))
        obs, r, te, tr, info = self.env.step(action)
        self.rewards.append(float(r))
        self.costs.append(info["cost"])
        self.violations.append(info["violation"])
        return obs, r, te, tr, info


def _short_env(duration: float = 0.05, **kw) -> PandaILCEnv:
    return PandaILCEnv("paper", duration=duration, **kw)


def test_decision_rate_holds_action_and_sums_reward() -> None:
    rec = _Recorder(_short_env())
    env = DecisionRate(rec, repeat=7)
    env.reset(seed=0)
    a = np.array([0.3], dtype=np.float32)
    _, reward, te, tr, info = env.step(a)
    assert len(rec.actions) == 7
    assert all(np.array_equal(x, a) for x in rec.actions)
    assert reward == pytest.approx(sum(rec.rewards), rel=1e-12, abs=0)
    assert info["plant_steps"] == 7
    assert info["step"] == 7
    assert not te and not tr


def test_decision_rate_truncates_at_horizon_with_short_last_decision() -> None:
    rec = _Recorder(_short_env(duration=0.05))  # T = 50 plant steps
    env = DecisionRate(rec, repeat=8)  # 6 full decisions + one of 2 steps
    env.reset(seed=0)
    steps = []
    while True:
        _, _, te, tr, info = env.step(np.array([0.7], dtype=np.float32))
        steps.append(info["plant_steps"])
        if te or tr:
            break
    assert steps == [8] * 6 + [2]
    assert tr and not te
    assert len(rec.actions) == 50
    assert "episode_metrics" in info
    assert env.unwrapped.step_index == env.unwrapped.horizon


def test_decision_rate_aggregates_cost_and_violation() -> None:
    # A bound just above the start: full torque upward crosses it within the first decisions.
    rec = _Recorder(PandaILCEnv("paper", duration=0.3, upper_bound=0.0005))
    env = DecisionRate(rec, repeat=25)
    env.reset(seed=0)
    costs, viols = [], []
    while True:
        _, _, te, tr, info = env.step(np.array([0.7], dtype=np.float32))
        costs.append(info["cost"])
        viols.append(info["violation"])
        if te or tr:
            break
    per = np.array(rec.costs).reshape(-1, 25)
    assert costs == per.sum(axis=1).tolist()
    assert viols == np.array(rec.violations).reshape(-1, 25).max(axis=1).tolist()
    assert sum(costs) > 0  # the bound was crossed: the aggregation was exercised


@pytest.mark.parametrize("repeat", [0, -3, 2.5, True])
def test_decision_rate_rejects_bad_repeat(repeat) -> None:
    with pytest.raises(ValueError, match="repeat"):
        DecisionRate(_short_env(), repeat=repeat)


@given(st.lists(st.floats(-3, 3, allow_nan=False), min_size=2, max_size=2))
@settings(max_examples=50, deadline=None)
def test_action_to_torque_is_affine_and_clipped(a: list[float]) -> None:
    low, high = np.array([-0.7, -2.0]), np.array([0.7, 1.0])
    u = action_to_torque(np.array(a), low, high)
    assert (u >= low - 1e-12).all() and (u <= high + 1e-12).all()
    c = np.clip(a, -1, 1)
    np.testing.assert_allclose(u, low + (c + 1) / 2 * (high - low), rtol=0, atol=1e-12)


def test_normalized_action_maps_unit_box_onto_torque_limits() -> None:
    rec = _Recorder(_short_env(torque_limit=0.5))
    env = NormalizedAction(rec)
    assert env.action_space.low.tolist() == [-1.0] and env.action_space.high.tolist() == [1.0]
    env.reset(seed=0)
    for a, expected in ((1.0, 0.5), (-1.0, -0.5), (0.5, 0.25), (4.0, 0.5)):
        env.step(np.array([a], dtype=np.float32))
        assert rec.actions[-1][0] == pytest.approx(expected, abs=1e-12)


def test_features_are_errors_and_margins() -> None:
    base = PandaILCEnv("two_sided", duration=1.0)
    env = TrackingFeatures(base)
    obs, _ = env.reset(seed=0)
    fmap = env.feature_map
    assert obs.shape == (fmap.size,) == env.observation_space.shape
    raw = None
    for _ in range(300):
        raw, *_ = base.step(np.array([0.3]))
    f = fmap(raw)
    lay = base.observation_layout
    q = raw[lay["q"]][0]
    assert f[0] == pytest.approx((raw[lay["reference"]][0] - q) / 0.05, rel=1e-5)
    assert f[1] == pytest.approx((raw[lay["reference_preview"]][0] - q) / 0.05, rel=1e-5)
    # margin to the upper bound at +0.3 rad, to the lower at -0.3 rad
    i_up = 1 + 3 + 1 + 1
    assert f[i_up] == pytest.approx((0.3 - q) / 0.1, rel=1e-5)
    assert f[i_up + 1] == pytest.approx((q + 0.3) / 0.1, rel=1e-5)
    assert np.isfinite(f).all() and f.dtype == np.float32


def test_features_of_absent_bounds_are_clipped() -> None:
    env = PandaILCEnv("paper", duration=0.1, no_upper_bound=True)
    obs, _ = env.reset(seed=0)
    f = FeatureMap.from_env(env)(obs)
    i_up = 1 + 3 + 1 + 1
    assert f[i_up] == pytest.approx(0.5 / 0.1)  # joint limit 2.9 rad away, clipped at 0.5 rad


def test_features_multi_joint_sizes() -> None:
    env = PandaILCEnv("multi_joint", duration=0.1)
    obs, _ = env.reset(seed=0)
    fmap = FeatureMap.from_env(env)
    assert fmap(obs).shape == (fmap.size,)
    assert fmap.size == 2 * (1 + 3 + 1 + 1 + 2 + 6 + 1 + 1 + 3) + 1


def test_features_without_memory_drop_the_memory_block() -> None:
    env = PandaILCEnv("paper", duration=0.1)
    obs, _ = env.reset(seed=0)
    full, short = FeatureMap.from_env(env), FeatureMap.from_env(env, memory=False)
    assert short.size == full.size - (1 + 1 + 3)
    np.testing.assert_array_equal(short(obs), full(obs)[: short.size])
