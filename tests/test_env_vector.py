"""Vectorised PandaILC-v0 (gymnasium and SB3): each episode is one iteration, advanced once."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import panda_ilc_env

EPISODES = 3
T = 50  # duration 0.05 s at 1 kHz


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_gym_make_vec_advances_the_iteration_once_per_episode(mode: str) -> None:
    envs = gym.make_vec("PandaILC-v0", num_envs=2, vectorization_mode=mode, duration=0.05)
    try:
        envs.reset(seed=[0, 1])
        ended: list[list[int]] = [[], []]
        # Autoreset NEXT_STEP: the step after a truncation is the reset of the next iteration.
        for _ in range(EPISODES * (T + 1) - 1):
            _, _, terminated, truncated, info = envs.step(np.full((2, 1), 0.1, dtype=np.float32))
            assert not terminated.any()
            for i in np.flatnonzero(truncated):
                ended[i].append(int(info["iteration"][i]))
                assert info["_episode_metrics"][i]
        assert ended == [[0, 1, 2], [0, 1, 2]]
        assert list(envs.get_attr("iteration")) == [EPISODES - 1] * 2
        memories = envs.get_attr("memory")
        assert [[r.iteration for r in m] for m in memories] == [[0, 1, 2]] * 2
    finally:
        envs.close()


@pytest.mark.parametrize("kind", ["dummy", "subproc"])
def test_sb3_vec_envs_advance_the_iteration_once_per_episode(kind: str) -> None:
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    fns = [lambda: panda_ilc_env.PandaILCEnv(duration=0.05) for _ in range(2)]
    venv = DummyVecEnv(fns) if kind == "dummy" else SubprocVecEnv(fns)
    try:
        venv.seed(0)
        venv.reset()
        ended: list[list[int]] = [[], []]
        got: list[np.ndarray] = []
        # SB3 resets a finished env inside the same step: T steps per iteration.
        for _ in range(EPISODES * T):
            _, rewards, dones, infos = venv.step(np.full((2, 1), 0.1, dtype=np.float32))
            got.append(rewards)
            for i in np.flatnonzero(dones):
                ended[i].append(infos[i]["iteration"])
                assert infos[i]["TimeLimit.truncated"]
                assert set(infos[i]["episode_metrics"]) == set(panda_ilc_env.METRIC_KEYS)
        assert ended == [[0, 1, 2], [0, 1, 2]]
        # Each sub-env's rewards are those of a plain env run alone (no noise: seed-independent).
        alone = panda_ilc_env.PandaILCEnv(duration=0.05)
        alone.reset(seed=0)
        want = []
        for it in range(EPISODES):
            if it:
                alone.reset()
            for _ in range(T):
                want.append(alone.step(np.full(1, 0.1, dtype=np.float32))[1])
        np.testing.assert_allclose(
            np.asarray(got), np.repeat(np.asarray(want)[:, None], 2, 1), rtol=1e-6
        )
        # After the last done the next iteration (3) has already been started by the auto-reset.
        assert venv.get_attr("iteration") == [EPISODES, EPISODES]
        assert venv.get_attr("step_index") == [0, 0]
    finally:
        venv.close()
