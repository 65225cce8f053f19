"""Trial/iteration semantics, the learning memory, reward terms, info and episode metrics."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import panda_ilc_env
from panda_ilc_env import METRIC_KEYS, InvalidOptionError, IterationEndedError


def _run(env: panda_ilc_env.PandaILCEnv, torque: float = 0.2) -> dict:
    """Run the current iteration to its end with a constant torque; return the last info."""
    while True:
        *_, truncated, info = env.step(np.full(env.n_joints, torque, dtype=np.float32))
        if truncated:
            return info


def test_seeded_reset_repeats_itself(make_env) -> None:
    env = make_env(measurement_noise=1e-3, initial_state_noise=1e-3)
    obs_a, info_a = env.reset(seed=7)
    _run(env)
    env.reset()
    obs_b, info_b = env.reset(seed=7)
    assert np.array_equal(obs_a, obs_b)
    assert info_a == info_b and info_b["iteration"] == 0
    assert len(env.memory) == 0


def test_unseeded_reset_advances_the_iteration(make_env) -> None:
    env = make_env()
    _, info = env.reset(seed=0)
    seen = [info["iteration"]]
    for _ in range(3):
        last = _run(env)
        assert last["iteration"] == seen[-1]
        _, info = env.reset()
        seen.append(info["iteration"])
    assert seen == [0, 1, 2, 3]
    assert [r.iteration for r in env.memory] == [0, 1, 2]
    assert len(env.memory.metrics_history) == 3


def test_new_trial_option_clears_the_memory(make_env) -> None:
    env = make_env()
    env.reset(seed=0)
    _run(env)
    env.reset()
    _, info = env.reset(options={"new_trial": True})
    assert info["iteration"] == 0 and len(env.memory) == 0


def test_first_unseeded_reset_starts_a_trial(make_env) -> None:
    env = make_env()
    _, info = env.reset()
    assert info["iteration"] == 0


def test_abandoned_episode_reruns_the_same_iteration(make_env) -> None:
    env = make_env()
    env.reset(seed=0)
    _run(env)
    _, info = env.reset()
    assert info["iteration"] == 1
    for _ in range(10):
        env.step(np.array([0.5], dtype=np.float32))
    _, info = env.reset()  # iteration 1 abandoned after 10 of 50 steps
    assert info["iteration"] == 1
    assert [r.iteration for r in env.memory] == [0]
    last = _run(env)
    assert last["iteration"] == 1
    assert [r.iteration for r in env.memory] == [0, 1]


def test_step_after_the_end_raises(make_env) -> None:
    env = make_env()
    with pytest.raises(IterationEndedError, match="reset"):
        env.step(np.zeros(1, dtype=np.float32))
    env.reset(seed=0)
    _run(env)
    with pytest.raises(IterationEndedError):
        env.step(np.zeros(1, dtype=np.float32))


def test_unknown_reset_option_lists_the_valid_ones(make_env) -> None:
    env = make_env()
    with pytest.raises(InvalidOptionError, match="new_trial"):
        env.reset(options={"new_trail": True})


def test_memory_holds_read_only_copies(make_env) -> None:
    env = make_env()
    env.reset(seed=0)
    _run(env, torque=0.3)
    rec = env.memory.last()
    assert rec is not None and rec.complete and rec.length == env.horizon
    for name in ("output", "velocity", "input", "reference", "upper", "lower", "error"):
        arr = getattr(rec, name)
        assert not arr.flags.writeable, name
        with pytest.raises(ValueError):
            arr[0] = 1.0
    with pytest.raises(TypeError):
        rec.metrics["rmse"] = 0.0  # type: ignore[index]
    # Copies, not views of the env's buffers: the next iteration does not change the record.
    before = rec.output.copy()
    env.reset()
    _run(env, torque=-0.3)
    assert np.array_equal(env.memory[0].output, before)
    assert not np.array_equal(env.memory[1].output, before)
    assert np.allclose(rec.input, np.float32(0.3))
    assert np.array_equal(rec.error, rec.reference - rec.output)


def test_previous_iteration_appears_in_the_observation(make_env) -> None:
    env = make_env()
    lay = env.observation_layout
    obs0, _ = env.reset(seed=0)
    # Iteration 0: the "previous iteration" is the start pose held with zero input.
    assert obs0[lay["prev_input"]] == pytest.approx(0.0)
    assert obs0[lay["prev_output"]] == pytest.approx(0.0)
    _run(env, torque=0.4)
    rec = env.memory.last()
    obs, _ = env.reset()
    for k in range(20):
        assert obs[lay["prev_output"]][0] == np.float32(rec.output[k, 0])
        assert obs[lay["prev_input"]][0] == np.float32(rec.input[k, 0])
        assert obs[lay["prev_error"]][0] == np.float32(rec.error[k, 0])
        assert obs[lay["phase"]][0] == np.float32(k / env.horizon)
        obs, *_ = env.step(np.zeros(1, dtype=np.float32))


def test_observation_fields_at_step_k(make_env) -> None:
    env = make_env(duration=0.2, preview_steps=(10, 50))
    lay = env.observation_layout
    obs, _ = env.reset(seed=0)
    task = env.task
    for _ in range(30):
        obs, *_ = env.step(np.array([0.7], dtype=np.float32))
    k = env.step_index
    assert obs[lay["q"]][0] == np.float32(env.data.qpos[0])
    assert obs[lay["qd"]][0] == np.float32(env.data.qvel[0])
    assert obs[lay["reference"]][0] == np.float32(task.reference[k, 0])
    assert obs[lay["upper"]][0] == np.float32(task.upper[k, 0])
    assert obs[lay["reference_preview"]].tolist() == pytest.approx(
        [task.reference[k + 10, 0], task.reference[k + 50, 0]], rel=1e-6
    )
    # No lower bound in the paper scenario: the joint's range limit stands in for it.
    assert obs[lay["lower"]][0] == np.float32(-2.8973)


@settings(max_examples=25, deadline=None)
@given(
    torques=st.lists(
        st.floats(-5.0, 5.0, allow_nan=False, allow_subnormal=False), min_size=1, max_size=20
    )
)
def test_reward_terms_sum_to_the_reward_and_inputs_are_clipped(torques: list[float]) -> None:
    env = panda_ilc_env.PandaILCEnv(duration=0.05)
    env.reset(seed=0)
    for tau in torques:
        _obs, reward, _, _, info = env.step(np.array([tau], dtype=np.float32))
        assert reward == info["reward_tracking"] + info["reward_effort"]
        assert info["reward_tracking"] <= 0.0 and info["reward_effort"] <= 0.0
        applied = float(np.clip(np.float32(tau), -0.7, 0.7))
        assert env.trajectory()["input"][-1, 0] == pytest.approx(applied, abs=1e-7)
        e = env.task.reference[env.step_index, 0] - env.data.qpos[0]
        assert info["reward_tracking"] == pytest.approx(-env.tracking_weight * e * e, rel=1e-12)
        assert info["reward_effort"] == pytest.approx(
            -env.effort_weight * (applied / 0.7) ** 2, rel=1e-6
        )


def test_reward_sum_for_several_joints(make_env) -> None:
    env = make_env(scenario="multi_joint")
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(30):
        _, reward, _, _, info = env.step(rng.uniform(-1, 1, 2).astype(np.float32))
        assert reward == info["reward_tracking"] + info["reward_effort"]


def test_info_on_every_step(make_env) -> None:
    env = make_env()
    _, info = env.reset(seed=0)
    g0 = info.pop("constraint_values")
    np.testing.assert_array_equal(g0, [env.initial_qpos[0] - env.task.upper[0, 0]])
    assert info == {
        "iteration": 0,
        "step": 0,
        "cost": 0.0,
        "violation": 0.0,
        "true_violation": 0.0,
        "measured_violation": 0.0,
    }
    for k in range(1, env.horizon + 1):
        _, _, terminated, truncated, info = env.step(np.zeros(1, dtype=np.float32))
        assert not terminated
        assert truncated == (k == env.horizon)
        assert info["step"] == k and info["iteration"] == 0
        assert info["cost"] in (0.0, 1.0) and info["violation"] >= 0.0
        assert ("episode_metrics" in info) == truncated


def test_cost_and_violation_follow_the_bound(make_env) -> None:
    # The bound sits 0.01 rad above the start; 0.7 N·m pushes joint 1 through it.
    env = make_env(duration=0.5, reference=0.0, upper_bound=0.01)
    env.reset(seed=0)
    costs, viols = [], []
    while True:
        _, _, _, truncated, info = env.step(np.array([0.7], dtype=np.float32))
        costs.append(info["cost"])
        viols.append(info["violation"])
        if truncated:
            break
    y = env.memory.last().output[1:, 0]
    expected = np.maximum(y - 0.01, 0.0)
    assert np.allclose(viols, expected, rtol=0, atol=1e-15)
    assert costs == [1.0 if v > env.violation_tolerance else 0.0 for v in viols]
    assert 0 < sum(costs) < len(costs)
    m = info["episode_metrics"]
    assert m["violation_count"] == sum(costs)
    assert m["max_violation"] == pytest.approx(max(viols))


def test_episode_metrics_keys_and_values(make_env) -> None:
    env = make_env(duration=1.0)
    env.reset(seed=0)
    info = _run(env, torque=0.1)
    m = info["episode_metrics"]
    assert tuple(m) == METRIC_KEYS and len(m) == 10
    rec = env.memory.last()
    e = (rec.reference - rec.output)[1:, 0]  # no measurement noise: measured = true output
    outside = ~env.task.conflict[1:, 0]
    assert m["rmse"] == pytest.approx(math.sqrt(np.mean(e**2)))
    assert m["rmse_outside_conflict"] == pytest.approx(math.sqrt(np.mean(e[outside] ** 2)))
    assert m["max_abs_error"] == pytest.approx(np.abs(e).max())
    assert m["max_abs_torque"] == pytest.approx(0.1, abs=1e-7)
    assert m["violation_count"] == 0 and m["max_violation"] == 0.0
    assert dict(rec.metrics) == m
    assert isinstance(m["violation_count"], int)


def test_task_functions_are_sampled_once_not_per_step() -> None:
    calls = {"reference": 0, "upper": 0}

    def reference(t):
        calls["reference"] += 1
        return 0.1 * (1 - np.cos(t))

    def upper(t):
        calls["upper"] += 1
        return 0.05 + 0 * t

    env = panda_ilc_env.PandaILCEnv(duration=0.05, reference=reference, upper_bound=upper)
    assert calls == {"reference": 1, "upper": 1}
    env.reset(seed=0)
    _run(env)
    env.reset()
    _run(env)
    assert calls == {"reference": 1, "upper": 1}


def test_memory_capacity_drops_the_oldest_but_keeps_all_metrics(make_env) -> None:
    env = make_env(memory_capacity=2)
    env.reset(seed=0)
    for i in range(4):
        if i:
            env.reset()
        _run(env)
    assert [r.iteration for r in env.memory] == [2, 3]
    assert len(env.memory.metrics_history) == 4
    with pytest.raises(KeyError, match="not in memory"):
        env.memory[0]
    assert env.memory[-1].iteration == 3 and env.memory[2].iteration == 2


def test_rmse_outside_conflict_leaves_out_exactly_the_conflict_samples(make_env) -> None:
    # y_d rises linearly from 0 to 0.01 rad in 0.1 s; the bound 0.004 rad is crossed at 40 ms, so
    # samples 41..100 are in conflict. Zero torque keeps y = 0, so e = y_d is known in closed form.
    env = make_env(duration=0.1, reference=lambda t: 0.1 * t, upper_bound=0.004)
    env.reset(seed=0)
    m = _run(env, torque=0.0)["episode_metrics"]
    t = np.arange(1, 101) * 1e-3
    e = 0.1 * t
    inside = 0.1 * t <= 0.004
    assert inside.sum() == 40 and env.task.conflict[1:, 0].tolist() == (~inside).tolist()
    assert m["rmse"] == pytest.approx(math.sqrt(np.mean(e**2)), rel=1e-9)
    assert m["rmse_outside_conflict"] == pytest.approx(math.sqrt(np.mean(e[inside] ** 2)), rel=1e-9)
    assert m["rmse_outside_conflict"] < 0.5 * m["rmse"]
    assert m["violation_count"] == 0  # y stays at 0: the reference, not the output, conflicts


def test_rmse_outside_conflict_is_per_joint_with_several_joints(make_env) -> None:
    # Joint 1's reference crosses its bound, joint 4's never does: joint 4's samples all count.
    q4 = panda_ilc_env.START_QPOS[3]
    env = make_env(
        duration=0.1,
        joints=(1, 4),
        reference=lambda t: np.stack([0.1 * t, q4 + 0.1 * t], axis=1),
        upper_bound=[0.004, q4 + 1.0],
    )
    env.reset(seed=0)
    m = _run(env, torque=0.0)["episode_metrics"]
    rec = env.memory.last()
    e = (rec.reference - rec.output)[1:]
    inside = ~env.task.conflict[1:]
    assert inside[:, 1].all() and inside[:, 0].sum() == 40
    assert m["rmse_outside_conflict"] == pytest.approx(
        math.sqrt(np.mean(e[inside] ** 2)), rel=1e-12
    )
    assert m["rmse"] == pytest.approx(math.sqrt(np.mean(e**2)), rel=1e-12)


@pytest.mark.parametrize("k0", [0, 7, 30])
def test_u_k_acts_first_on_y_k_plus_1(make_env, k0: int) -> None:
    # A single torque pulse at step k0: y(0..k0) stay at rest, y(k0+1) moves, obs k holds y(k).
    env = make_env(no_upper_bound=True)
    obs, _ = env.reset(seed=0)
    q_obs = [float(obs[env.observation_layout["q"]][0])]
    while True:
        u = 0.7 if env.step_index == k0 else 0.0
        obs, *_, truncated, _ = env.step(np.array([u], dtype=np.float32))
        q_obs.append(float(obs[env.observation_layout["q"]][0]))
        if truncated:
            break
    rec = env.memory.last()
    assert np.flatnonzero(rec.input[:, 0]).tolist() == [k0]
    # At rest up to k0 (1e-21 rad drift from the held joints' coupling); the pulse then moves
    # y(k0+1) by about dt²·(0.7 - 0.05 friction)/0.63 kg·m² ≈ 1.0e-6 rad.
    assert np.abs(rec.output[: k0 + 1, 0]).max() < 1e-15
    assert rec.output[k0 + 1, 0] > 5e-7 and rec.velocity[k0 + 1, 0] > 5e-4
    assert np.allclose(q_obs, rec.output[:, 0].astype(np.float32), rtol=0, atol=0)


@pytest.mark.parametrize("joints", [(1,), (1, 4)])
def test_observations_stay_in_the_space_beyond_the_paper_torque(make_env, joints) -> None:
    # 80 N·m drives joint 1 past 20 rad/s before its range stop; the observation is clipped to the
    # box while the memory keeps the measured velocity.
    n = len(joints)
    env = make_env(
        duration=0.3,
        joints=joints,
        reference=panda_ilc_env.START_QPOS[np.asarray(joints) - 1],
        no_upper_bound=True,
        torque_limit=80.0,
    )
    env.reset(seed=0)
    lay = env.observation_layout
    qd_obs = []
    while True:
        obs, *_, truncated, _ = env.step(np.array([80.0] + [0.0] * (n - 1), dtype=np.float32))
        assert env.observation_space.contains(obs)
        qd_obs.append(obs[lay["qd"]][0])
        if truncated:
            break
    v = env.memory.last().velocity[1:, 0]
    assert v.max() > 20.0
    fast = v > 20.0
    assert np.all(np.asarray(qd_obs)[fast] == np.float32(20.0))
    assert np.allclose(np.asarray(qd_obs)[~fast], v[~fast], rtol=1e-6)


def test_task_name_says_when_the_scenario_was_changed(make_env) -> None:
    assert make_env().task.name == "paper"
    assert make_env(duration=0.1).task.name == "paper"  # same task, shorter
    assert make_env(no_upper_bound=True).task.name == "paper (custom bounds)"
    assert make_env(scenario="two_sided", upper_bound=0.2).task.name == "two_sided (custom bounds)"
    assert make_env(reference=0.0).task.name == "custom"


@pytest.mark.parametrize("scenario", ["paper", "multi_joint"])
def test_an_action_outside_the_torque_box_is_clipped_and_flagged(make_env, scenario: str) -> None:
    env = make_env(scenario=scenario)
    env.reset(seed=0)
    limit = env.torque_limit
    n = env.n_joints
    inside = 0.5 * limit
    *_, info = env.step(inside)
    assert info["action_clipped"] is False and info["action_excess"] == 0.0
    # Joint 0 asks for 3x the limit (clipped by 2x limit), the others for -1.5x (by 0.5x).
    outside = np.full(n, -1.5) * limit
    outside[0] = 3.0 * limit[0]
    *_, info = env.step(outside)
    assert info["action_clipped"] is True
    assert info["action_excess"] == pytest.approx(2.0 * limit[0])
    *_, info = env.step(np.zeros(n))  # the flag is per step, not sticky
    assert info["action_clipped"] is False
    while True:
        *_, truncated, info = env.step(np.zeros(n))
        if truncated:
            break
    u = env.memory.last().input
    np.testing.assert_array_equal(u[0], inside)
    np.testing.assert_array_equal(u[1], np.clip(outside, -limit, limit))
