"""Physics sanity of the shipped Panda model and the env's options (noise, disturbance, payload).

Stated tolerances (measured on the shipped model, deterministic):
* zero torque: joint 1 stays at q = 0 to 1e-12 rad over the 10 s paper iteration (measured
  ~5e-21 rad); with all seven joints torque-controlled, every joint stays at its start pose
  to 1e-12 rad (gravity is compensated; measured ~5e-18 rad).
* joint 1 tracking the paper reference under a PD agent: the held joints 2-7 stay within
  1.5e-4 rad of their start pose over the 10 s iteration (measured 8.2e-5 rad).
* joint 1 driven at the full 0.7 N·m for 2 s (reaching ~1.8 rad/s): held joints within 1.5e-3 rad
  (measured 0.89e-3 rad).
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

import panda_ilc_env
from panda_ilc_env import START_QPOS

HELD = [1, 2, 3, 4, 5, 6]  # 0-based indices of joints 2..7


def _run(env, policy) -> tuple[float, dict]:
    """Run one iteration; return the largest held-joint deviation (rad) and the last info."""
    obs, _ = env.reset(seed=0)
    held = np.asarray(env.held_joints, dtype=int) - 1
    worst = 0.0
    while True:
        obs, _, _, truncated, info = env.step(np.asarray(policy(obs), dtype=np.float32))
        if held.size:
            worst = max(worst, float(np.abs(env.data.qpos[held] - START_QPOS[held]).max()))
        if truncated:
            return worst, info


def _joint1_inertia(env) -> float:
    m = np.zeros((7, 7))
    mujoco.mj_fullM(env.model, env.data, m)
    return float(m[0, 0])


def test_model_names_and_limits(make_env) -> None:
    env = make_env()
    m = env.model
    assert [m.joint(i).name for i in range(7)] == [f"joint{i}" for i in range(1, 8)]
    assert m.opt.timestep == 0.001
    assert m.actuator_ctrlrange[:, 1].tolist() == [87, 87, 87, 87, 12, 12, 12]
    env.reset(seed=0)
    # Joint 1 at the start pose: 0.63 kg·m² including the 0.1 armature (see docs/method_env.md).
    assert _joint1_inertia(env) == pytest.approx(0.627, abs=2e-3)


def test_zero_torque_keeps_joint1_at_rest() -> None:
    env = panda_ilc_env.PandaILCEnv()  # the full 10 s paper iteration: ~0.3 s of compute
    worst, info = _run(env, lambda o: np.zeros(1))
    rec = env.memory.last()
    assert np.abs(rec.output[:, 0]).max() < 1e-12
    assert np.abs(rec.velocity[:, 0]).max() < 1e-12
    assert worst < 1e-12
    assert info["episode_metrics"]["max_abs_torque"] == 0.0


def test_zero_torque_keeps_all_seven_joints_at_rest() -> None:
    env = panda_ilc_env.PandaILCEnv(scenario="seven_joints", duration=2.0)
    _run(env, lambda o: np.zeros(7))
    assert np.abs(env.memory.last().output - START_QPOS).max() < 1e-12


def test_holding_controller_while_joint1_tracks() -> None:
    env = panda_ilc_env.PandaILCEnv()
    lay = env.observation_layout

    def pd(obs: np.ndarray) -> np.ndarray:
        return 30.0 * (obs[lay["reference"]] - obs[lay["q"]]) - 8.0 * obs[lay["qd"]]

    worst, info = _run(env, pd)
    assert worst < 1.5e-4
    # The PD really moved joint 1 along the reference (it is cut by the bound only in the
    # conflict window, where it violates it: this is a plain tracker, not a safe one).
    m = info["episode_metrics"]
    assert m["rmse_outside_conflict"] < 0.05
    assert np.abs(env.memory.last().output[:, 0]).max() > 0.45
    # Feasibility of the paper reference (task.py): it needs <= 0.13 N·m; this PD used 0.127.
    assert m["max_abs_torque"] < 0.2


def test_holding_controller_at_full_torque() -> None:
    env = panda_ilc_env.PandaILCEnv(duration=2.0, no_upper_bound=True)
    worst, _ = _run(env, lambda o: np.array([0.7]))
    rec = env.memory.last()
    assert rec.velocity[-1, 0] > 1.5  # rad/s: 0.7 N·m on ~0.63 kg·m² minus friction
    assert worst < 1.5e-3


def test_max_acceleration_matches_the_inertia(make_env) -> None:
    env = make_env(duration=0.2, no_upper_bound=True)
    env.reset(seed=0)
    j = _joint1_inertia(env)
    while not env.step(np.array([0.7], dtype=np.float32))[3]:
        pass
    v = env.memory.last().velocity[:, 0]
    accel = (v[-1] - v[0]) / 0.2
    # (0.7 - 0.05 friction - damping*v) / J
    assert accel == pytest.approx((0.7 - 0.05 - 0.1 * v.mean()) / j, rel=0.02)


@pytest.mark.parametrize("scenario", ["multi_joint", "seven_joints"])
def test_multi_joint_scenarios_track_with_a_pd(scenario: str) -> None:
    env = panda_ilc_env.PandaILCEnv(scenario=scenario, duration=3.0)
    lay = env.observation_layout
    assert env.action_space.shape == (len(env.joint_ids),)

    def pd(obs: np.ndarray) -> np.ndarray:
        return 30.0 * (obs[lay["reference"]] - obs[lay["q"]]) - 8.0 * obs[lay["qd"]]

    _, info = _run(env, pd)
    rec = env.memory.last()
    assert rec.complete
    err = np.abs(rec.reference - rec.output).max(axis=0)
    assert (err < 0.05).all(), err
    assert info["episode_metrics"]["max_abs_torque"] <= 0.7 + 1e-6


# ------------------------------------------------------------------------------ options
def test_measurement_noise_reaches_obs_and_memory_but_not_metrics(make_env) -> None:
    sigma = 1e-3
    env = make_env(duration=0.5, measurement_noise=sigma)
    lay = env.observation_layout
    obs, _ = env.reset(seed=0)
    q_obs, q_true = [obs[lay["q"]][0]], [env.data.qpos[0]]
    while True:
        obs, _, _, truncated, info = env.step(np.array([0.2], dtype=np.float32))
        q_obs.append(obs[lay["q"]][0])
        q_true.append(env.data.qpos[0])
        if truncated:
            break
    noise = np.asarray(q_obs, dtype=float) - np.asarray(q_true)
    assert np.std(noise) == pytest.approx(sigma, rel=0.15)
    rec = env.memory.last()
    assert np.allclose(rec.output[:, 0], q_obs, atol=1e-6)  # memory holds what was measured
    traj = env.trajectory()
    assert np.array_equal(traj["output_true"][:, 0], np.asarray(q_true))
    e_true = (traj["reference"] - traj["output_true"])[1:, 0]
    m = info["episode_metrics"]
    assert m["rmse"] == pytest.approx(math.sqrt(np.mean(e_true**2)), rel=1e-12)
    assert m["max_abs_error"] == pytest.approx(np.abs(e_true).max(), rel=1e-12)


def test_initial_state_noise_varies_per_iteration(make_env) -> None:
    sigma = 1e-3
    env = make_env(initial_state_noise=sigma)
    starts = []
    env.reset(seed=0)
    for _ in range(40):
        starts.append(env.data.qpos[0])
        assert env.data.qvel[0] == 0.0
        assert np.array_equal(env.data.qpos[1:], START_QPOS[1:])  # held joints: exact
        env.reset()
    starts = np.asarray(starts)
    assert len(set(starts.tolist())) == 40
    assert np.std(starts) == pytest.approx(sigma, rel=0.35)
    assert env.task.reference[0, 0] == 0.0


def test_identical_initial_condition_by_default(make_env) -> None:
    env = make_env()
    env.reset(seed=0)
    first = (env.data.qpos.copy(), env.data.qvel.copy())
    for _ in range(3):
        while not env.step(np.array([0.7], dtype=np.float32))[3]:
            pass
        env.reset()
        assert np.array_equal(env.data.qpos, first[0]) and np.array_equal(env.data.qvel, first[1])
        assert env.data.time == 0.0


def test_disturbance_is_bounded_and_varies_per_iteration(make_env) -> None:
    amp = 0.1
    env = make_env(duration=0.5, disturbance=amp)
    env.reset(seed=0)
    finals, applied = [], []
    for _ in range(4):
        while True:
            _, _, _, truncated, _ = env.step(np.zeros(1, dtype=np.float32))
            applied.append(env.data.qfrc_applied[0])
            assert np.all(env.data.qfrc_applied[1:] == 0.0)
            if truncated:
                break
        rec = env.memory.last()
        assert np.all(rec.input == 0.0)  # the memory holds the commanded torque only
        finals.append(rec.output[-1, 0])
        env.reset()
    applied = np.asarray(applied)
    assert np.abs(applied).max() <= amp and np.abs(applied).max() > 0.0
    assert len(set(finals)) == 4 and max(abs(f) for f in finals) > 0.0


def test_no_disturbance_by_default(make_env) -> None:
    env = make_env()
    env.reset(seed=0)
    while not env.step(np.zeros(1, dtype=np.float32))[3]:
        assert np.all(env.data.qfrc_applied == 0.0)


def test_payload_is_redrawn_each_iteration_from_the_nominal_mass(make_env) -> None:
    env = make_env(payload_mass=2.0)
    nominal = float(panda_ilc_env.PandaILCEnv(duration=0.05).model.body_mass[-1])
    fresh = mujoco.MjModel.from_xml_path(str(panda_ilc_env.MODEL_PATH))
    env.reset(seed=0)
    masses, inertias = [], []
    for _ in range(6):
        masses.append(env.payload)
        assert env.model.body_mass[-1] == pytest.approx(nominal + env.payload, abs=1e-12)
        # Derived constants follow the mass, as if the model were compiled with it.
        assert env.model.body_subtreemass[0] == pytest.approx(
            fresh.body_subtreemass[0] + env.payload, abs=1e-9
        )
        inertias.append(_joint1_inertia(env))
        env.reset()
    assert all(0.0 <= m <= 2.0 for m in masses) and len(set(masses)) == 6
    # A heavier hand means more joint-1 inertia (it sits ~0.3 m off the axis).
    assert np.corrcoef(masses, inertias)[0, 1] > 0.99
    env.close()
    assert env.model.body_mass[-1] == nominal
    assert np.array_equal(env.model.body_subtreemass, fresh.body_subtreemass)
    assert np.array_equal(env.model.dof_invweight0, fresh.dof_invweight0)


def test_payload_slows_joint1_by_its_inertia() -> None:
    def final_angle(**kw) -> tuple[float, float]:
        env = panda_ilc_env.PandaILCEnv(duration=0.5, no_upper_bound=True, **kw)
        env.reset(seed=0)
        j = _joint1_inertia(env)
        while not env.step(np.array([0.5], dtype=np.float32))[3]:
            pass
        return float(env.memory.last().output[-1, 0]), j

    q0, j0 = final_angle()
    q1, j1 = final_angle(payload_mass=2.0)
    assert j1 > j0 * 1.05
    assert q0 / q1 == pytest.approx(j1 / j0, rel=0.03)


def test_payload_is_gravity_compensated(make_env) -> None:
    env = make_env(scenario="seven_joints", duration=0.5, payload_mass=2.0)
    env.reset(seed=0)
    assert env.payload > 0.1
    while not env.step(np.zeros(7, dtype=np.float32))[3]:
        pass
    assert np.abs(env.memory.last().output - START_QPOS).max() < 1e-9


@pytest.mark.parametrize("joints", [(2,), (1, 7), (3, 5, 6), (1, 2, 3, 4, 5, 6, 7)])
def test_any_joint_selection(make_env, joints: tuple[int, ...]) -> None:
    n = len(joints)
    env = make_env(joints=joints, reference=START_QPOS[np.asarray(joints) - 1], no_upper_bound=True)
    assert env.joint_ids == joints and env.n_joints == n
    assert set(env.held_joints) == set(range(1, 8)) - set(joints)
    assert env.action_space.shape == (n,)
    obs, _ = env.reset(seed=0)
    assert obs.shape == env.observation_space.shape
    assert obs[env.observation_layout["q"]] == pytest.approx(START_QPOS[np.asarray(joints) - 1])
    while not env.step(np.full(n, 0.1, dtype=np.float32))[3]:
        pass
    rec = env.memory.last()
    assert rec.output.shape == (env.horizon + 1, n) and rec.input.shape == (env.horizon, n)
    assert (rec.output[-1] > rec.output[0]).all()  # every controlled joint moved with +0.1 N·m
