"""Same seed, same rollout, bit for bit; an env pickled mid-episode continues identically."""

from __future__ import annotations

import copy
import pickle

import gymnasium as gym
import numpy as np
import pytest

import panda_ilc_env

NOISY = {
    "initial_state_noise": 1e-3,
    "measurement_noise": 1e-4,
    "disturbance": 0.05,
    "payload_mass": 1.0,
}


def _rollout(env: gym.Env, seed: int, iterations: int = 3) -> list[np.ndarray]:
    """Observations, rewards and infos of a multi-iteration rollout with seeded random actions."""
    rng = np.random.default_rng(seed)
    out: list[np.ndarray] = []
    obs, _ = env.reset(seed=seed)
    for i in range(iterations):
        if i:
            obs, _ = env.reset()
        out.append(obs)
        while True:
            action = rng.uniform(env.action_space.low, env.action_space.high)
            obs, reward, _, truncated, info = env.step(action.astype(np.float32))
            out += [obs, np.array([reward, info["cost"], info["violation"]])]
            if truncated:
                out.append(np.array(list(info["episode_metrics"].values()), dtype=float))
                break
    u = env.unwrapped
    out += [r.output for r in u.memory] + [r.input for r in u.memory]
    return out


def _identical(a: list[np.ndarray], b: list[np.ndarray]) -> bool:
    return len(a) == len(b) and all(
        np.array_equal(x, y, equal_nan=True) for x, y in zip(a, b, strict=True)
    )


@pytest.mark.parametrize(
    ("scenario", "options"),
    [("paper", {}), ("paper", NOISY), ("multi_joint", NOISY), ("seven_joints", {})],
)
def test_same_seed_gives_bit_identical_rollouts(scenario: str, options: dict) -> None:
    make = lambda: gym.make("PandaILC-v0", scenario=scenario, duration=0.1, **options)  # noqa: E731
    a = _rollout(make(), seed=11)
    b = _rollout(make(), seed=11)
    assert _identical(a, b)


def test_different_seeds_differ_when_noise_is_on() -> None:
    make = lambda: panda_ilc_env.PandaILCEnv(duration=0.1, **NOISY)  # noqa: E731
    assert not _identical(_rollout(make(), seed=1), _rollout(make(), seed=2))


def test_a_new_trial_with_the_same_seed_replays_the_noise(make_env) -> None:
    env = make_env(**NOISY)
    a = _rollout(env, seed=5, iterations=2)
    b = _rollout(env, seed=5, iterations=2)  # same env object, reseeded
    assert _identical(a, b)


@pytest.mark.parametrize("options", [{}, NOISY])
@pytest.mark.parametrize("clone", ["pickle", "deepcopy"])
def test_pickled_mid_episode_continues_identically(make_env, options: dict, clone: str) -> None:
    env = make_env(duration=0.1, **options)
    env.reset(seed=3)
    for _ in range(40):
        env.step(np.array([0.3], dtype=np.float32))
    twin = pickle.loads(pickle.dumps(env)) if clone == "pickle" else copy.deepcopy(env)
    assert twin.step_index == 40 and twin.iteration == 0
    # The twin owns its MuJoCo state: stepping it does not move the original.
    assert twin.data is not env.data

    def finish(e: panda_ilc_env.PandaILCEnv) -> list[np.ndarray]:
        rng = np.random.default_rng(0)
        seq: list[np.ndarray] = []
        for it in range(2):
            if it:
                seq.append(e.reset()[0])
            while True:
                obs, r, _, tr, info = e.step(rng.uniform(-0.7, 0.7, 1).astype(np.float32))
                seq += [obs, np.array([r, info["violation"]])]
                if tr:
                    break
        return seq + [rec.output for rec in e.memory]

    assert _identical(finish(env), finish(twin))


def test_wrapped_env_pickles(make_env) -> None:
    env = gym.make("PandaILC-v0", duration=0.05)
    env.reset(seed=0)
    env.step(np.zeros(1, dtype=np.float32))
    twin = pickle.loads(pickle.dumps(env))
    a = env.step(np.full(1, 0.5, dtype=np.float32))[0]
    b = twin.step(np.full(1, 0.5, dtype=np.float32))[0]
    assert np.array_equal(a, b)


def test_pickled_memory_stays_read_only(make_env) -> None:
    env = make_env()
    env.reset(seed=0)
    while not env.step(np.array([0.2], dtype=np.float32))[3]:
        pass
    twin = pickle.loads(pickle.dumps(env))
    rec, orig = twin.memory.last(), env.memory.last()
    assert rec is not None and orig is not None
    assert np.array_equal(rec.output, orig.output) and dict(rec.metrics) == dict(orig.metrics)
    assert not rec.output.flags.writeable and not rec.input.flags.writeable
    assert not twin.task.reference.flags.writeable
    with pytest.raises(TypeError):
        rec.metrics["rmse"] = 0.0  # type: ignore[index]
