"""PolicyAgent: any callable policy at a lower decision rate, run by run_iteration at 1 kHz."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from conftest import run_recording_actions

import panda_ilc_env  # noqa: F401  (registers PandaILC-v0)
from agents import PolicyAgent, run_iteration
from agents.sb3 import CheckpointError, RLEnvConfig, make_rl_env


def _pd_policy(features: np.ndarray) -> np.ndarray:
    """A PD law on the feature vector: error (rad/0.05) and its slope (rad/s/0.2) terms."""
    e, qd, slope = features[0], features[4], features[5]
    return np.array([np.clip(0.5 * e + 0.3 * (slope - qd), -1.0, 1.0)])


def test_callable_policy_holds_and_tracks() -> None:
    env = gym.make("PandaILC-v0", scenario="no_conflict", duration=2.0)
    calls: list[float] = []

    def policy(x: np.ndarray) -> np.ndarray:
        a = _pd_policy(x)
        calls.append(float(a[0]))
        return a

    agent = PolicyAgent(policy, repeat=25, torque_low=-0.7, torque_high=0.7)
    # The agent's own torques, before the env clips them (the env's record is always in the box).
    m, asked = run_recording_actions(env, agent, seed=0)
    u = asked[:, 0]
    assert len(calls) == agent.decisions == 2000 // 25
    assert (u.reshape(-1, 25) == u.reshape(-1, 25)[:, :1]).all()
    # The policy's action a in [-1, 1] mapped onto [-0.7, 0.7] by hand: -0.7 + (a + 1) 0.7.
    np.testing.assert_allclose(u[::25], 0.7 * np.array(calls), rtol=0, atol=1e-12)
    assert np.abs(u).max() <= 0.7
    zero = PolicyAgent(lambda x: np.zeros(1), repeat=25, torque_low=-0.7, torque_high=0.7)
    m0 = run_iteration(env, zero, seed=0)
    assert m["rmse"] < 0.5 * m0["rmse"]  # the feedback does track better than doing nothing


def test_policy_agent_equals_wrapper_chain() -> None:
    cfg = RLEnvConfig(scenario="two_sided", env_kwargs={"duration": 1.0}, repeat=20)
    chain = make_rl_env(cfg)
    obs, _ = chain.reset(seed=0)
    while True:
        obs, _, te, tr, _ = chain.step(_pd_policy(obs))
        if te or tr:
            break
    env = gym.make("PandaILC-v0", scenario="two_sided", duration=1.0)
    # NormalizedAction maps onto the env's float32 action box: use the same numbers.
    box = env.action_space
    agent = PolicyAgent(_pd_policy, repeat=20, torque_low=box.low, torque_high=box.high)
    run_iteration(env, agent, seed=0)
    np.testing.assert_array_equal(
        env.unwrapped.memory.last().input, chain.unwrapped.memory.last().input
    )


def test_raw_observation_policy_and_size_check() -> None:
    env = gym.make("PandaILC-v0", duration=0.1)
    n_obs = env.observation_space.shape[0]
    seen: list[int] = []

    def policy(x: np.ndarray) -> np.ndarray:
        seen.append(x.size)
        return np.zeros(1)

    agent = PolicyAgent(policy, repeat=10, torque_low=-0.7, torque_high=0.7, features=False)
    run_iteration(env, agent, seed=0)
    assert set(seen) == {n_obs}
    bad = PolicyAgent(policy, repeat=10, torque_low=-0.7, torque_high=0.7, obs_size=3)
    env.reset(seed=0)
    with pytest.raises(CheckpointError, match="expects 3 inputs"):
        bad.start_iteration(env)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"repeat": 0}, "repeat"),
        ({"repeat": 5, "torque_low": 0.7, "torque_high": -0.7}, "below"),
    ],
)
def test_policy_agent_bad_config(kwargs: dict, match: str) -> None:
    full = {"torque_low": -0.7, "torque_high": 0.7, **kwargs}
    with pytest.raises(ValueError, match=match):
        PolicyAgent(lambda x: x, **full)


def test_env_config_rejects_unknown_filter_and_keys() -> None:
    with pytest.raises(CheckpointError, match="none, dhi-cbf"):
        RLEnvConfig(filter="shield")
    with pytest.raises(CheckpointError, match="unknown env config keys"):
        RLEnvConfig.from_dict({"scenario": "paper", "colour": "red"})
    cfg = RLEnvConfig(scenario="two_sided", env_kwargs={"duration": 1.0}, repeat=5)
    assert RLEnvConfig.from_dict(cfg.to_dict()) == cfg


_CHECKPOINTS = sorted(
    p.parent for p in (Path(__file__).parents[1] / "checkpoints").glob("*/config.json")
)


@pytest.mark.skipif(not _CHECKPOINTS, reason="no committed checkpoints under checkpoints/")
@pytest.mark.parametrize("path", _CHECKPOINTS, ids=[p.name for p in _CHECKPOINTS])
def test_committed_checkpoints_load_and_run(path: Path) -> None:
    from agents import SB3Agent

    agent = SB3Agent.load(path)
    meta = agent.metadata
    assert meta["command"].startswith("python -m scripts.train_rl --algo " + meta["algo"])
    assert (path / "model.zip").stat().st_size < 2_000_000
    env = gym.make("PandaILC-v0", duration=0.5)
    # The agent's own torques, before the env clips them (the env's record is always in the box).
    m, u = run_recording_actions(env, agent, seed=0)
    assert agent.decisions == 500 // agent.repeat
    assert u.shape == (500, 1)
    assert np.isfinite(u).all() and np.abs(u).max() <= 0.7 + 1e-6
    assert np.isfinite(m["rmse"])
