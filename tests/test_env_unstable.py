"""A numerically unstable simulation ends the episode (truncated, flagged), never auto-resets."""

from __future__ import annotations

import numpy as np
import pytest

from panda_ilc_env import METRIC_KEYS, IterationEndedError

pytestmark = pytest.mark.usefixtures("in_tmp_dir")  # MuJoCo logs its warning to MUJOCO_LOG.TXT


def _steps(env, n: int, torque: float = 0.3) -> np.ndarray:
    obs = None
    for _ in range(n):
        obs, *_ = env.step(np.array([torque], dtype=np.float32))
    return obs


@pytest.mark.parametrize("value", [np.nan, 1e12])
@pytest.mark.parametrize("at_step", [0, 1, 17])
def test_corrupted_velocity_ends_the_episode(make_env, value: float, at_step: int) -> None:
    env = make_env()
    obs, _ = env.reset(seed=0)
    if at_step:
        obs = _steps(env, at_step)
    env.data.qvel[0] = value
    out, reward, terminated, truncated, info = env.step(np.array([0.3], dtype=np.float32))
    assert truncated and not terminated
    assert info["unstable"] is True
    assert info["mujoco_warnings"]["mjWARN_BADQVEL"] >= 1
    assert reward == 0.0 and info["step"] == at_step + 1
    # The last good observation is returned, not MuJoCo's silently reset state.
    assert np.array_equal(out, obs)
    assert set(info["episode_metrics"]) == set(METRIC_KEYS)
    rec = env.memory.last(complete_only=False)
    assert rec is not None and rec.status == "unstable" and not rec.complete
    assert rec.length == at_step + 1
    assert np.isnan(rec.output[at_step + 1 :]).all()
    assert env.memory.last() is None  # no complete iteration: agents do not learn from it
    with pytest.raises(IterationEndedError):
        env.step(np.zeros(1, dtype=np.float32))
    _, info = env.reset()
    assert info["iteration"] == 1


def test_unstable_model_is_caught(make_env) -> None:
    # A strongly negative damping makes the integration blow up within a few steps.
    env = make_env(duration=1.0)
    env.model.dof_damping[0] = -1e6
    env.reset(seed=0)
    truncated, k = False, 0
    while not truncated:
        _, _, _, truncated, info = env.step(np.array([0.7], dtype=np.float32))
        k += 1
    assert info.get("unstable") is True and k < env.horizon
    assert np.isfinite(info["episode_metrics"]["max_abs_torque"])
    # Until the divergence the outputs are finite; the metrics use only those samples.
    rec = env.memory.last(complete_only=False)
    assert np.isfinite(rec.output[:k]).all()


def test_a_healthy_episode_is_not_flagged(make_env) -> None:
    env = make_env()
    env.reset(seed=0)
    while True:
        _, _, _, truncated, info = env.step(np.array([0.7], dtype=np.float32))
        assert "unstable" not in info
        if truncated:
            break
    assert env.memory.last().complete
