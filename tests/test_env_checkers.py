"""PandaILC-v0 passes gymnasium's and stable-baselines3's environment checkers.

Each checker run records every warning; the test asserts the exact set, so a new warning fails.
The allow-list is short and every entry is justified next to it.
"""

from __future__ import annotations

import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env

import panda_ilc_env

# gymnasium warns when it is handed a wrapped env ("is different from the unwrapped version"):
# gym.make adds OrderEnforcing and PassiveEnvChecker, which is exactly what users run.
GYM_WRAPPED_ALLOWED = ("is different from the unwrapped version",)
# SB3 recommends a [-1, 1] action box; ours is in N·m on purpose (the paper's u in [-0.7, 0.7]
# N·m). gymnasium.wrappers.RescaleAction gives [-1, 1]; the test below shows that is then clean.
SB3_ALLOWED = ("symmetric and normalized Box action space",)


def _warnings_of(fn, *args, **kwargs) -> list[str]:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        fn(*args, **kwargs)
    return [str(w.message) for w in caught]


def _unexpected(messages: list[str], allowed: tuple[str, ...]) -> list[str]:
    return [m for m in messages if not any(a in m for a in allowed)]


def test_gymnasium_check_env_unwrapped_is_silent() -> None:
    # Made through gym.make so that it has a spec: the checker then also re-creates it in every
    # render mode ("rgb_array") and checks render().
    env = gym.make("PandaILC-v0", duration=0.05).unwrapped
    messages = _warnings_of(gym_check_env, env)
    assert messages == []


@pytest.mark.parametrize("scenario", ["paper", "two_sided", "seven_joints"])
def test_gymnasium_check_env_via_make(scenario: str) -> None:
    env = gym.make("PandaILC-v0", scenario=scenario, duration=0.05)
    messages = _warnings_of(gym_check_env, env)
    assert _unexpected(messages, GYM_WRAPPED_ALLOWED) == []
    assert len(messages) == 1  # the wrapped-env note, once


def test_sb3_check_env_only_warns_about_the_torque_box() -> None:
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = panda_ilc_env.PandaILCEnv(duration=0.05)
    messages = _warnings_of(sb3_check_env, env, warn=True)
    assert _unexpected(messages, SB3_ALLOWED) == []
    assert len(messages) == 1


def test_sb3_check_env_is_silent_with_rescaled_actions() -> None:
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    one = np.ones(1, dtype=np.float32)
    env = gym.wrappers.RescaleAction(panda_ilc_env.PandaILCEnv(duration=0.05), -one, one)
    messages = _warnings_of(sb3_check_env, env, warn=True)
    assert messages == []
    # -1 maps onto -0.7 N·m: the memory holds the torque actually applied.
    env.reset(seed=0)
    env.step(np.array([-1.0], dtype=np.float32))
    assert env.unwrapped.trajectory()["input"][0, 0] == pytest.approx(-0.7, abs=1e-6)


def test_step_types_are_what_sb3_wants() -> None:
    env = panda_ilc_env.PandaILCEnv(duration=0.05)
    env.reset(seed=0)
    obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
    assert type(reward) is float
    assert type(terminated) is bool and type(truncated) is bool
    assert obs.dtype == np.float32 and env.observation_space.contains(obs)


def test_make_by_module_path_in_a_fresh_process() -> None:
    code = (
        "import sys, gymnasium as gym\n"
        "assert 'panda_ilc_env' not in sys.modules\n"
        "env = gym.make('panda_ilc_env:PandaILC-v0', duration=0.05)\n"
        "obs, info = env.reset(seed=0)\n"
        "print(type(env.unwrapped).__name__, obs.shape, info['iteration'])\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["PandaILCEnv", "(21,)", "0"]
