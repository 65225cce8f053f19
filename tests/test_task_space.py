"""The task-space filter's pieces: constraints, kinematics, the coupled data model, the robust
QP, and the standalone filter on the shipped seven-joint Panda in MuJoCo."""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import panda_ilc_env  # noqa: F401
from panda_ilc_env.errors import InvalidOptionError
from panda_ilc_env.kinematics import MujocoKinematics
from safety_filter.constraints import Box, HalfSpace, Sphere
from safety_filter.coupled_model import CoupledGainModel, identify_coupled_gain
from safety_filter.coupled_qp import CoupledQP, project_one_row, worst_case
from safety_filter.errors import ConfigurationError, InvalidMeasurementError, InvalidNominalError
from safety_filter.kinematics import FiniteDifferenceKinematics
from safety_filter.task_space import TaskSpaceFilter


def _rng(seed: int = 0) -> np.random.Generator:
    return np.random.default_rng(seed)


# ---------------------------------------------------------------------------- constraints
def test_constraints_validate_and_list_choices() -> None:
    with pytest.raises(ConfigurationError, match="outside, inside"):
        Sphere(center=(0, 0, 0), radius=0.1, keep="around")  # type: ignore[arg-type]
    with pytest.raises(ConfigurationError, match="non-zero length"):
        HalfSpace(normal=(0, 0, 0), offset=0.1)
    with pytest.raises(ConfigurationError, match="3 finite numbers"):
        HalfSpace(normal=(1, 0), offset=0.1)
    with pytest.raises(ConfigurationError, match="radius must be > 0"):
        Sphere(center=(0, 0, 0), radius=-1.0)
    with pytest.raises(ConfigurationError, match="lower < upper"):
        Box(lower=(0, 0, 0), upper=(1, 0, 1))
    with pytest.raises(ConfigurationError, match="not finite"):
        HalfSpace((1, 0, 0), lambda t: np.where(t > 0.25, np.inf, 0.3)).bound([0.0, 0.5])
    with pytest.raises(ConfigurationError, match="site"):
        HalfSpace((1, 0, 0), 0.3, site="")
    h = HalfSpace((0, 0, -2), -0.6)
    with pytest.raises(dataclasses.FrozenInstanceError):
        h.offset = 1.0  # type: ignore[misc]


def test_barrier_values_gradients_and_time_derivatives() -> None:
    rng = _rng(1)
    table = HalfSpace(normal=(0, 0, -2), offset=-0.6)  # z >= 0.3
    h, grad, dh = table.barrier(np.array([0.1, 0.2, 0.5]), 0.0)
    assert h[0] == pytest.approx(0.2) and np.allclose(grad[0], [0, 0, 1]) and dh[0] == 0.0
    wall = HalfSpace(normal=(1, 0, 0), offset=lambda t: 0.45 - 0.005 * t)
    h, _, dh = wall.barrier([0.4, 0, 0], np.array([0.0, 2.0]))
    assert np.allclose(h[0], [0.05, 0.04]) and np.allclose(dh[0], -0.005)
    scalar_only = HalfSpace(normal=(1, 0, 0), offset=lambda t: 0.45 if t < 1.0 else 0.40)
    assert np.allclose(scalar_only.bound([0.0, 2.0]), [[0.45, 0.40]])
    for con in (
        Sphere(center=rng.normal(size=3), radius=0.2, keep="outside"),
        Sphere(center=rng.normal(size=3), radius=3.0, keep="inside"),
        Box(lower=(-1, -np.inf, -2), upper=(1, 2, np.inf)),
        HalfSpace(normal=rng.normal(size=3), offset=0.3),
    ):
        for _ in range(20):
            p = rng.normal(size=3)
            h, grad, _ = con.barrier(p, 0.0)
            for i in range(3):
                e = np.zeros(3)
                e[i] = 1e-6
                fd = (con.barrier(p + e, 0.0)[0] - con.barrier(p - e, 0.0)[0]) / 2e-6
                assert np.allclose(fd, grad[:, i], atol=1e-6)
    assert Box(lower=(-1, -np.inf, -2), upper=(1, 2, np.inf)).n_rows == 4


def test_sphere_curvature_bounds_the_second_derivative() -> None:
    rng = _rng(2)
    for keep in ("outside", "inside"):
        s = Sphere(center=(0.0, 0.0, 0.0), radius=0.5, keep=keep)
        for _ in range(50):
            p, pd = rng.normal(size=3), rng.normal(size=3)
            delta = 0.1
            bound = s.geometry(p, pd, delta).curvature[0]
            for _ in range(20):  # any velocity within delta of the estimate
                w = rng.normal(size=3)
                true_v = pd + delta * rng.uniform() * w / np.linalg.norm(w)
                eps = 1e-4
                phi = [s.geometry(p + k * eps * true_v, pd, 0.0).phi[0] for k in (-1, 0, 1)]
                second = (phi[0] - 2 * phi[1] + phi[2]) / eps**2  # vᵀ∇²φ v
                assert second <= bound + 1e-4


# ---------------------------------------------------------------------------- kinematics
@pytest.fixture(scope="module")
def panda() -> tuple[object, MujocoKinematics]:
    env = gym.make("PandaILC-v0", scenario="seven_joints").unwrapped
    kin = MujocoKinematics(env.model, [f"joint{j}" for j in env.joint_ids], env.initial_qpos)
    return env, kin


def test_mujoco_kinematics_jacobian_jdot_and_reach(panda: tuple[object, MujocoKinematics]) -> None:
    env, kin = panda
    rng = _rng(3)
    q0 = env.initial_qpos  # type: ignore[attr-defined]
    for _ in range(10):
        q = q0 + rng.uniform(-0.5, 0.5, 7)
        v = rng.normal(size=7)
        sp = kin(q, v, ("tcp",))["tcp"]
        eps = 1e-6
        jac_fd = np.stack(
            [
                (kin(q + eps * e, v, ("tcp",))["tcp"].p - kin(q - eps * e, v, ("tcp",))["tcp"].p)
                / (2 * eps)
                for e in np.eye(7)
            ],
            axis=1,
        )
        assert np.allclose(sp.jac, jac_fd, atol=1e-7)
        jd_fd = (
            (kin(q + eps * v, v, ("tcp",))["tcp"].jac - kin(q - eps * v, v, ("tcp",))["tcp"].jac)
            / (2 * eps)
            @ v
        )
        assert np.allclose(sp.jdot_v, jd_fd, atol=1e-6)
        assert (np.linalg.norm(sp.jac, axis=0) <= kin.reach("tcp") + 1e-12).all()
    with pytest.raises(InvalidOptionError, match="flange, tcp"):
        kin(q0, np.zeros(7), ("gripper",))
    with pytest.raises(InvalidOptionError, match="the model's sites: flange, tcp"):
        MujocoKinematics(env.model, ["joint1"], sites=["nope"])  # type: ignore[attr-defined]
    with pytest.raises(InvalidOptionError, match="joint1"):
        MujocoKinematics(env.model, ["elbow"])  # type: ignore[attr-defined]


def test_jdot_v_is_quadratic_in_v_with_gradient_twice_jdot(
    panda: tuple[object, MujocoKinematics],
) -> None:
    """The pull row's coefficient c_P = 2∇φ·J̇ is the gradient of ∇φ·J̇v in v."""
    env, kin = panda
    rng = _rng(9)
    q = env.initial_qpos + rng.uniform(-0.3, 0.3, 7)  # type: ignore[attr-defined]
    v = rng.normal(size=7)
    sp = kin(q, v, ("tcp",))["tcp"]
    assert np.allclose(sp.jdot @ v, sp.jdot_v)
    eps = 1e-5
    for e in np.eye(7):
        fd = (
            kin(q, v + eps * e, ("tcp",))["tcp"].jdot_v
            - kin(q, v - eps * e, ("tcp",))["tcp"].jdot_v
        ) / (2 * eps)
        assert np.allclose(fd, 2.0 * sp.jdot @ e, atol=1e-6)


def test_finite_difference_kinematics_matches_mujoco(
    panda: tuple[object, MujocoKinematics],
) -> None:
    env, kin = panda

    def fk(q: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        sp = kin(q, np.zeros(7), ("tcp",))["tcp"]
        return {"tcp": (sp.p, sp.jac)}

    fd = FiniteDifferenceKinematics(fk, ("tcp",), 7, {"tcp": kin.reach("tcp")}, step=1e-5)
    q = env.initial_qpos + 0.1  # type: ignore[attr-defined]
    v = _rng(4).normal(size=7)
    assert np.allclose(
        fd(q, v, ("tcp",))["tcp"].jdot_v, kin(q, v, ("tcp",))["tcp"].jdot_v, atol=1e-6
    )


# ---------------------------------------------------------------------------- data model
def _random_inertia(rng: np.random.Generator, n: int) -> np.ndarray:
    a = rng.normal(size=(n, n))
    return a @ a.T / n + 0.3 * np.eye(n)


def _simulate(g: np.ndarray, u: np.ndarray, dt: float, r: np.ndarray) -> np.ndarray:
    """Positions of the linear plant a = G u + r (semi-implicit Euler), from rest at 0."""
    t_len, n = u.shape
    y = np.zeros((t_len + 1, n))
    v = np.zeros(n) + 0.3  # moving: windows need the joints in motion
    for k in range(t_len):
        v = v + dt * (g @ u[k] + r)
        y[k + 1] = y[k] + dt * v
    return y


def test_identified_intervals_contain_the_true_gain_matrix() -> None:
    rng = _rng(5)
    n, dt, t_len = 4, 1e-3, 6000
    g_true = np.linalg.inv(_random_inertia(rng, n))
    # piecewise-constant random inputs, independent across joints
    u = np.repeat(rng.uniform(-0.3, 0.3, size=(t_len // 50, n)), 50, axis=0)
    y = _simulate(g_true, u, dt, r=np.full(n, 0.5))
    fit = identify_coupled_gain([(y, u)], dt, window=200)
    assert (fit.windows >= 4).all()
    assert (np.abs(fit.g - g_true) <= 3.0 * fit.se).all()
    model = CoupledGainModel(n, dt)
    model.start_iteration()
    for k in range(t_len):
        model.record(y[k], u[k])
    model.observe_next(y[-1])
    model.end_iteration()
    assert model.identified.all() and not model.at_prior
    lo, hi = model.g_mid - model.g_rad, model.g_mid + model.g_rad
    assert ((g_true >= lo) & (g_true <= hi)).all()
    c = rng.normal(size=(5, n))
    g_lo, g_hi = model.row_interval(c)
    assert ((c @ g_true >= g_lo - 1e-12) & (c @ g_true <= g_hi + 1e-12)).all()


def test_inputs_the_data_cannot_separate_leave_their_entries_wide() -> None:
    """Joints 0 and 1 always get the same input (a tracker that couples them): only the sum of
    their columns is identifiable, so those entries must not get a narrow interval."""
    rng = _rng(6)
    n, dt, t_len = 3, 1e-3, 6000
    g_true = np.linalg.inv(_random_inertia(rng, n))
    base = np.repeat(rng.uniform(-0.3, 0.3, size=(t_len // 50, 2)), 50, axis=0)
    u = np.stack([base[:, 0], base[:, 0], base[:, 1]], axis=1)
    y = _simulate(g_true, u, dt, r=np.zeros(n))
    fit = identify_coupled_gain([(y, u)], dt, window=200)
    assert np.isinf(fit.se[:, :2]).all()  # entries of the inseparable columns: no information
    assert np.isfinite(fit.se[:, 2]).all()


def test_spectral_prior_row_is_sound_for_every_inertia_in_range() -> None:
    rng = _rng(7)
    n = 5
    model = CoupledGainModel(n, 1e-3, gain_range=(0.5, 5.0))
    assert model.at_prior
    u_box = np.full(n, 0.7)
    for _ in range(200):
        c = rng.normal(size=(3, n))
        g_lo, g_hi, basis, decel = model.row_model(c, -u_box, u_box, critical=int(rng.integers(3)))
        du = rng.normal(size=n) * 0.3
        bound = (
            worst_case(g_lo, g_hi, du @ basis) if basis is not None else worst_case(g_lo, g_hi, du)
        )
        for _ in range(20):  # symmetric G with its spectrum in the range
            qm, _ = np.linalg.qr(rng.normal(size=(n, n)))
            g = qm @ np.diag(rng.uniform(0.5, 5.0, n)) @ qm.T
            assert ((c @ g) @ du <= bound + 1e-9).all()
            # the certain deceleration: braking along −ĉ within the box reaches it
            unit = c / np.linalg.norm(c, axis=1, keepdims=True)
            t = np.min(np.where(unit != 0, 0.7 / np.abs(unit), np.inf), axis=1)
            assert (np.einsum("rj,jk,rk->r", c, g, unit) * t >= decel - 1e-9).all()


# ---------------------------------------------------------------------------- QP
def test_qp_answers_are_verified_and_one_row_closed_form_matches_proxsuite() -> None:
    rng = _rng(8)
    n, r_max = 7, 4
    qp = CoupledQP(n, r_max)
    seen = set()
    for _ in range(400):
        r = int(rng.integers(1, r_max + 1))
        mid = rng.normal(size=(r, n))
        rad = np.abs(rng.normal(size=(r, n))) * 0.2
        g_lo, g_hi = mid - rad, mid + rad
        u_ref = rng.uniform(-0.5, 0.5, n)
        lo, hi = np.full(n, -0.7), np.full(n, 0.7)
        nominal = rng.uniform(-0.7, 0.7, n)
        room = rng.normal(size=r) * 0.3
        basis = None
        if rng.uniform() < 0.3:
            basis, _ = np.linalg.qr(rng.normal(size=(n, n)))
        sol = qp.solve(nominal, u_ref, lo, hi, g_lo, g_hi, room, basis)
        seen.add((sol.status, sol.solver))
        assert np.isfinite(sol.u).all() and (sol.u >= lo).all() and (sol.u <= hi).all()
        du = (sol.u - u_ref) @ (np.eye(n) if basis is None else basis)
        slack = room - worst_case(g_lo, g_hi, du)
        assert np.allclose(slack, sol.slack)
        if sol.status != "infeasible":
            assert (slack >= -1e-9 * np.abs(g_hi).sum(axis=1) - 1e-9).all()
        else:
            assert sol.fallback and sol.max_violation > 0
    assert {"exact", "proxsuite", "maxmin"} <= {s for _, s in seen}
    # the one-row closed form against proxsuite on the same problems
    for _ in range(200):
        mid = rng.normal(size=(1, n))
        rad = np.abs(rng.normal(size=(1, n))) * 0.3
        u_ref, nominal = rng.uniform(-0.5, 0.5, n), rng.uniform(-0.7, 0.7, n)
        room = rng.normal(size=1) * 0.3
        x = project_one_row(
            nominal - u_ref,
            -0.7 - u_ref,
            0.7 - u_ref,
            mid[0] - rad[0],
            mid[0] + rad[0],
            float(room[0]),
        )
        xq, _info, _it = qp._solve_qp(
            nominal, u_ref, np.full(n, -0.7), np.full(n, 0.7), mid - rad, mid + rad, room, np.eye(n)
        )
        if x is not None and xq is not None:
            assert np.allclose(u_ref + x, u_ref + xq[:n] - xq[n:], atol=1e-5)


# ---------------------------------------------------------------------------- the filter
def test_filter_refuses_bad_input_and_unknown_sites(panda: tuple[object, MujocoKinematics]) -> None:
    env, kin = panda
    with pytest.raises(ConfigurationError, match="flange, tcp"):
        TaskSpaceFilter(7, 1e-3, -0.7, 0.7, [HalfSpace((1, 0, 0), 0.5, site="wrist")], kin)
    f = TaskSpaceFilter(7, 1e-3, -0.7, 0.7, [HalfSpace((1, 0, 0), 0.5)], kin)
    q0 = env.initial_qpos  # type: ignore[attr-defined]
    f.start_iteration(100, q0)
    with pytest.raises(InvalidNominalError):
        f.filter(0, np.full(7, np.nan), q0)
    with pytest.raises(InvalidMeasurementError):
        f.filter(0, np.zeros(7), q0[:3])
    u, rec = f.filter(0, np.zeros(7), q0)  # the refused calls changed nothing
    assert rec.margin.shape == (1,) and rec.margin[0] > 0 and np.isfinite(u).all()


@pytest.mark.parametrize(("kind", "seed"), [("wall", 7000), ("moving", 7001), ("sphere", 7002)])
def test_no_sample_past_a_random_constraint_under_pd_tracking(kind: str, seed: int) -> None:
    """A joint PD tracks the reference through a constraint drawn at random against its tool
    path; the filter starts from its prior."""
    from scripts.bench_task_space import run_case

    r = run_case(kind, "pd", seed, iterations=1, duration=2.0)
    assert r["iterations"][0]["past_1e-4"] == 0, r


@pytest.mark.slow
@pytest.mark.parametrize(
    ("kind", "seed"), [(k, s) for s in range(7100, 7104) for k in ("wall", "moving", "sphere")]
)
def test_no_sample_past_random_constraints_over_iterations(kind: str, seed: int) -> None:
    """PD tracking over iterations (identification from the filter's own record). Full pushes
    and random bang-bang on all joints pass the constraint on some draws (velocity-product
    accelerations the braking plan does not foresee: docs/method_task_space.md, "Limits"); the
    benchmark counts them, this test does not hide them behind chosen seeds."""
    from scripts.bench_task_space import run_case

    r = run_case(kind, "pd", seed, iterations=2, duration=3.0)
    assert all(it["past_1e-4"] == 0 for it in r["iterations"]), r


@pytest.mark.parametrize("kind", ["wall", "sphere"])
def test_oracle_rows_reach_the_constraint(kind: str) -> None:
    """With M(q) known, the same rows let the tool come within 5 mm where the reference goes
    beyond the constraint (the rows are not what keeps the data-driven filter away)."""
    from scripts.bench_task_space import run_case

    r = run_case(kind, "pd", 7200, iterations=1, duration=2.0, oracle=True)
    it = r["iterations"][0]
    assert it["past_1e-4"] == 0
    assert it["closest_where_reference_beyond"] <= 5e-3, r


def test_true_site_is_read_from_mujoco_state() -> None:
    """The harness's truth is MuJoCo's own kinematics of the simulator's qpos."""
    env = gym.make("PandaILC-v0", scenario="seven_joints").unwrapped
    env.reset(seed=0)
    truth = mujoco.MjData(env.model)
    truth.qpos[:] = env.data.qpos
    mujoco.mj_kinematics(env.model, truth)
    kin = MujocoKinematics(env.model, [f"joint{j}" for j in env.joint_ids], env.initial_qpos)
    assert np.allclose(
        kin(env.data.qpos.copy(), np.zeros(7), ("tcp",))["tcp"].p, truth.site_xpos[1]
    )
