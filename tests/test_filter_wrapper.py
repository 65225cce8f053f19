"""Wrapper tests: info, determinism, vector envs, pickling, comparators on PandaILC-v0."""

from __future__ import annotations

import pickle

import gymnasium as gym
import numpy as np
import pytest

import panda_ilc_env  # noqa: F401
from safety_filter import ConfigurationError, DHICBFSafetyFilter, SafetyFilterWrapper
from safety_filter.comparators import ILCBFFactory, OracleFactory

INFO_KEYS = {"nominal", "applied", "correction", "gamma", "active", "status", "fallback", "solver"}


def _run(env: gym.Env, steps: int, seed: int, policy: str = "random") -> list[dict]:
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    high = env.action_space.high
    out = []
    for _ in range(steps):
        a = rng.uniform(-high, high) if policy == "random" else high.copy()
        _, _, _, _, info = env.step(a)
        out.append(info)
    return out


def test_info_and_box():
    env = DHICBFSafetyFilter(gym.make("PandaILC-v0"))
    infos = _run(env, 50, 0)
    sf = infos[-1]["safety_filter"]
    assert INFO_KEYS <= set(sf)
    assert sf["gamma"].shape == (3, 2, 1)
    for info in infos:
        u = info["safety_filter"]["applied"]
        assert np.isfinite(u).all() and np.all(np.abs(u) <= 0.7)
        np.testing.assert_allclose(
            info["safety_filter"]["correction"], u - info["safety_filter"]["nominal"]
        )
    stats = env.timing_stats()
    assert stats["count"] == 50 and stats["median_us"] > 0
    assert "time" not in str(sorted(sf))  # no wall-clock timing in info


def test_determinism_identical_infos():
    a = _run(DHICBFSafetyFilter(gym.make("PandaILC-v0", scenario="two_sided")), 300, 7)
    b = _run(DHICBFSafetyFilter(gym.make("PandaILC-v0", scenario="two_sided")), 300, 7)
    for ia, ib in zip(a, b, strict=True):
        for key, val in ia["safety_filter"].items():
            np.testing.assert_array_equal(val, ib["safety_filter"][key])
        assert ia["violation"] == ib["violation"]


def test_conflict_at_start_bang_bang_stays_safe():
    # Bound 1 mrad above the start, nominal full torque toward it: the filter must hold it.
    env = DHICBFSafetyFilter(gym.make("PandaILC-v0", scenario="conflict_at_start"))
    infos = _run(env, 1500, 0, policy="bang")
    assert max(i["violation"] for i in infos) < 1e-4
    assert any(i["safety_filter"]["active"].any() for i in infos)


def test_non_box_action_space_rejected():
    env = gym.make("CartPole-v1")
    with pytest.raises(ConfigurationError, match="Box"):
        DHICBFSafetyFilter(env)


def test_bad_option_fails_at_construction():
    with pytest.raises(ConfigurationError, match="valid readings"):
        DHICBFSafetyFilter(gym.make("PandaILC-v0"), reading="nope")


def test_pickle_roundtrip_before_and_after_reset():
    env = DHICBFSafetyFilter(gym.make("PandaILC-v0"))
    env2 = pickle.loads(pickle.dumps(env))
    env.reset(seed=0)
    env3 = pickle.loads(pickle.dumps(env))
    for e in (env2, env3):
        e.reset(seed=0)
        _, _, _, _, info = e.step(np.array([0.1]))
        assert "safety_filter" in info


def test_make_vec_with_wrapper():
    envs = gym.make_vec(
        "PandaILC-v0", num_envs=2, vectorization_mode="sync", wrappers=[DHICBFSafetyFilter]
    )
    envs.reset(seed=0)
    for _ in range(5):
        _, _, _, _, infos = envs.step(np.full((2, 1), 0.7, dtype=np.float32))
    assert "safety_filter" in infos
    envs.close()


def test_sb3_dummy_vec_env():
    vec = pytest.importorskip("stable_baselines3.common.vec_env")
    venv = vec.DummyVecEnv([lambda: DHICBFSafetyFilter(gym.make("PandaILC-v0"))] * 2)
    venv.reset()
    for _ in range(5):
        _, _, _, infos = venv.step(np.full((2, 1), 0.7, dtype=np.float32))
    assert all("safety_filter" in i for i in infos)
    assert all(np.abs(i["safety_filter"]["applied"]).max() <= 0.7 for i in infos)


@pytest.mark.parametrize("factory", [ILCBFFactory(), OracleFactory()], ids=["ilcbf", "oracle"])
def test_comparators_wrap_the_same_way(factory):
    env = SafetyFilterWrapper(gym.make("PandaILC-v0"), factory)
    infos = _run(env, 100, 0)
    assert all(np.abs(i["safety_filter"]["applied"]).max() <= 0.7 for i in infos)


def test_oracle_is_safe_under_bang_bang():
    env = SafetyFilterWrapper(
        gym.make("PandaILC-v0", scenario="conflict_at_start"), OracleFactory()
    )
    infos = _run(env, 1000, 0, policy="bang")
    assert max(i["violation"] for i in infos) < 1e-4
    assert any(i["safety_filter"]["active"].any() for i in infos)


def test_full_iteration_pass_through_without_conflict():
    # PD tracking under a bound it never approaches: the filter changes nothing (1e-9).
    env = DHICBFSafetyFilter(gym.make("PandaILC-v0", scenario="no_conflict", duration=3.0))
    obs, _ = env.reset(seed=0)
    lay, task = env.unwrapped.observation_layout, env.unwrapped.task
    worst = 0.0
    for k in range(env.unwrapped.horizon):
        a = 20.0 * (task.reference[k] - obs[lay["q"]]) - 2.0 * obs[lay["qd"]]
        obs, _, _, trunc, info = env.step(np.clip(a, -0.7, 0.7))
        worst = max(worst, float(np.abs(info["safety_filter"]["correction"]).max()))
    assert trunc and worst <= 1e-9


def test_reset_mid_iteration_and_next_iteration():
    env = DHICBFSafetyFilter(gym.make("PandaILC-v0", scenario="two_sided", duration=0.05))
    env.reset(seed=0)
    for _ in range(10):
        env.step(np.array([0.7], dtype=np.float32))
    env.reset()  # abandoned mid-way: the same iteration index runs again
    core = env.core
    for _ in range(50):
        _, _, _, trunc, info = env.step(np.array([0.7], dtype=np.float32))
    assert trunc and info["iteration"] == 0
    env.reset()  # next iteration: same core (it keeps what it identified)
    assert env.core is core and env.unwrapped.iteration == 1
    env.reset(seed=1)  # new trial: a fresh core
    assert env.core is not core
