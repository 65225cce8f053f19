"""The best safe trajectory (privileged / true model) and the tracking metric built on it."""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import pytest

import panda_ilc_env
from agents.base import run_iteration
from agents.pd import PDAgent
from panda_ilc_env.best_safe import (
    best_safe_for_env,
    plants_from_env,
    solve_best_safe,
    tracking_metrics,
)
from panda_ilc_env.errors import InvalidTaskError

BOUND = 0.4


def _fast_reference(t):
    """0.3 (1 - cos(pi t)) rad: past the 0.4 rad bound from 0.78 s to 1.22 s, and faster than
    the torque box allows (peak acceleration 2.96 rad/s²)."""
    return 0.3 * (1.0 - np.cos(np.pi * t))


def _env(**kwargs):
    kw = {"reference": _fast_reference, "upper_bound": BOUND, "duration": 2.0}
    kw.update(kwargs)
    return panda_ilc_env.PandaILCEnv("paper", **kw)


def _true_joint1(env):
    """Inertia, damping and friction of joint 1, read here from MuJoCo (not from the module)."""
    env.reset(seed=0)
    m = np.zeros((7, 7))
    mujoco.mj_fullM(env.model, env.data, m)
    return float(m[0, 0]), float(env.model.dof_damping[0]), float(env.model.dof_frictionloss[0])


def _net_torque(y, dt, inertia, damping):
    """J a(k) + d v(k+1) of a sampled trajectory that starts at rest."""
    v = np.concatenate(([0.0], np.diff(y) / dt))
    a = np.diff(v) / dt
    return inertia * a + damping * v[1:]


@pytest.fixture(scope="module")
def conflict_case():
    env = _env()
    return env, best_safe_for_env(env)


def test_inside_bounds_and_torque_box_with_the_true_model(conflict_case):
    env, best = conflict_case
    y = best.position[:, 0]
    assert y[0] == 0.0
    assert (y[1:] <= BOUND).all()
    J, d, f = _true_joint1(env)
    tau = _net_torque(y, env.dt, J, d)
    # Friction against the motion at its worst still leaves the applied torque in the box.
    assert np.abs(tau).max() + f <= env.torque_limit[0] + 1e-9
    assert np.abs(tau).max() > 0.6  # the box is used: the reference is too fast for it
    assert best.max_primal_residual < 1e-7 and best.max_dual_residual < 1e-6


def test_not_farther_than_a_hand_built_safe_trajectory(conflict_case):
    env, best = conflict_case
    J, d, f = _true_joint1(env)
    dt, T = env.dt, env.horizon
    r = env.task.reference[:, 0]
    target = np.minimum(r, BOUND - 0.01)  # the reference clipped under the bound
    net = env.torque_limit[0] - f
    y, v = np.zeros(T + 1), 0.0
    brake = 0.5 * net / J  # rad/s²: half the box's deceleration
    for k in range(T):  # a torque-saturated tracker of the clipped target that brakes in time
        a = 400.0 * (target[k + 1] - y[k]) - 40.0 * v
        v_cap = np.sqrt(2.0 * brake * max(BOUND - 0.002 - y[k], 0.0))
        a = min(a, (v_cap - v) / dt)
        hi = (net - d * v) / (J + d * dt)
        lo = (-net - d * v) / (J + d * dt)
        a = min(max(a, lo), hi)
        v += dt * a
        y[k + 1] = y[k] + dt * v
    assert (y[1:] <= BOUND).all()  # the hand-built trajectory is safe...
    assert np.abs(_net_torque(y, dt, J, d)).max() <= net + 1e-9  # ...and reachable
    assert (y != target).any()
    best_err = np.sum((best.position[1:, 0] - r[1:]) ** 2)
    assert best_err <= np.sum((y[1:] - r[1:]) ** 2)
    assert best_err <= np.sum((0.0 - r[1:]) ** 2)  # and better than staying at rest


def test_equals_the_reference_when_it_is_safe_and_reachable():
    env = panda_ilc_env.PandaILCEnv("no_conflict", duration=2.0)
    best = best_safe_for_env(env)
    np.testing.assert_array_equal(best.position, env.task.reference)
    assert best.rmse_to_reference == 0.0


@pytest.mark.slow
def test_a_wider_window_gives_the_same_answer(conflict_case):
    env, best = conflict_case
    wide = solve_best_safe(env.task, plants_from_env(env), [0.0], padding=2.0, use_cache=False)
    np.testing.assert_allclose(wide.position, best.position, atol=1e-7)


def test_payload_and_disturbance_tighten_the_yardstick(conflict_case):
    env, best = conflict_case
    heavy = _env(payload_mass=3.0, disturbance=0.05)
    (p,) = plants_from_env(heavy)
    assert p.inertia_max > p.inertia_min == pytest.approx(best.plants[0].inertia_min)
    assert p.net_limit == pytest.approx(best.plants[0].net_limit - 0.05)
    assert heavy.model.body_mass.sum() == pytest.approx(env.model.body_mass.sum())  # unchanged


def test_wrong_plant_count_is_refused(conflict_case):
    env, best = conflict_case
    with pytest.raises(InvalidTaskError):
        solve_best_safe(env.task, best.plants * 2, [0.0])


def test_metric_on_a_record(conflict_case):
    env, best = conflict_case
    agent = PDAgent(env)
    metrics = run_iteration(env, agent, seed=0)
    rec = env.memory.last()
    m = tracking_metrics(rec, best)
    assert m["rmse_outside_conflict"] == pytest.approx(metrics["rmse_outside_conflict"], rel=1e-12)
    gap = best.position[1:, 0] - rec.output[1:, 0]
    assert m["rmse_to_best_safe"] == pytest.approx(float(np.sqrt(np.mean(gap**2))), rel=1e-12)
    assert m["best_safe_rmse_outside_conflict"] == best.rmse_outside_conflict
    # A record that follows the best safe trajectory has no gap to it.
    perfect = dataclasses.replace(rec, output=best.position)
    assert tracking_metrics(perfect, best)["rmse_to_best_safe"] == 0.0
    assert tracking_metrics(perfect, best)["rmse_outside_conflict"] == pytest.approx(
        best.rmse_outside_conflict
    )
    other = panda_ilc_env.PandaILCEnv("no_conflict", duration=2.0)
    with pytest.raises(InvalidTaskError):
        tracking_metrics(rec, best_safe_for_env(other))
