"""Task-space constraints wired into the joint filter (``DHICBFFilter(constraints=...,
kinematics=...)``) and its wrapper (``DHICBFSafetyFilter(env, constraints=[...])``): the true
site position read from MuJoCo after every step, the joint bounds beside it, the scenarios
"wall" and "shelf", bad input, and nothing changed without constraints."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import panda_ilc_env  # noqa: F401
from panda_ilc_env.task import SCENARIOS
from safety_filter import Box, DHICBFFilter, DHICBFSafetyFilter, HalfSpace, Sphere
from safety_filter.errors import ConfigurationError
from safety_filter.kinematics import FiniteDifferenceKinematics
from scripts.bench_task_space import draw_constraint, tool_path

KP, KD = 2.0, 0.4  # the joint PD tracker of scripts/bench_task_space.py (N·m/rad, N·m·s/rad)


def _run_pd(env: Any, iterations: int) -> dict[str, Any]:
    """PD tracking of the reference behind the wrapped filter; after every step the true tcp
    margin of every constraint (m, from a private MjData at the simulator's qpos) and the
    largest joint-bound excursion (rad)."""
    u = env.unwrapped
    cons = env.core.task_space.constraints if env.core is not None else None
    truth = mujoco.MjData(u.model)
    ref = np.asarray(u.task.reference)
    idx = np.asarray(u.joint_ids) - 1
    tl = np.asarray(u.torque_limit)
    out: dict[str, Any] = {"margin": [], "joint": [], "acted": 0, "info_margin": []}
    for it in range(iterations):
        env.reset(seed=0) if it == 0 else env.reset()
        cons = env.core.task_space.constraints
        sid = {c.site: mujoco.mj_name2id(u.model, mujoco.mjtObj.mjOBJ_SITE, c.site) for c in cons}
        margins = np.empty((u.horizon, len(cons)))
        joint = np.empty(u.horizon)
        for k in range(u.horizon):
            q, v = u.data.qpos[idx], u.data.qvel[idx]
            k1 = min(k + 1, ref.shape[0] - 1)
            a = np.clip(KP * (ref[k] - q) + KD * ((ref[k1] - ref[k]) / u.dt - v), -tl, tl)
            _obs, _r, _te, _tr, info = env.step(a.astype(np.float32))
            truth.qpos[:] = u.data.qpos
            mujoco.mj_kinematics(u.model, truth)
            t1 = np.array([(k + 1) * u.dt])
            for i, c in enumerate(cons):
                geo = c.geometry(truth.site_xpos[sid[c.site]], np.zeros(3), 0.0)
                margins[k, i] = float(np.min(c.bound(t1)[:, 0] - geo.phi))
            qn = u.data.qpos[idx]
            joint[k] = max(np.max(qn - u.task.upper[k + 1]), np.max(u.task.lower[k + 1] - qn))
            ts = info["safety_filter"]["task_space"]
            out["acted"] += bool(ts["acted"].any())
            out["info_margin"].append(ts["margin"])
        out["margin"].append(margins)
        out["joint"].append(joint)
    return out


def _reference_margin(env: Any) -> np.ndarray:
    """Each constraint's margin along the reference's tool path (m; negative: past it)."""
    u = env.unwrapped
    path = tool_path(u)
    cons = u.task.constraints
    t = np.arange(path.shape[0]) * u.dt
    return np.array(
        [[float(np.min(c.bound(t[i : i + 1])[:, 0] - c.geometry(p, np.zeros(3), 0.0).phi))
          for c in cons] for i, p in enumerate(path)]
    )  # fmt: skip


@pytest.mark.parametrize("scenario", ["wall", "shelf"])
def test_wrapper_keeps_the_scenario_constraint_on_the_true_tool_position(scenario: str) -> None:
    """PD tracking through the wall / under the shelf, from the prior (the first iteration) and
    after one identification: 0 samples past 1e-4 m on MuJoCo's true tcp, 0 past 1e-4 rad of
    the joint bounds; the reference itself passes the constraint, the filter acted, and the
    info margins match the truth."""
    env = DHICBFSafetyFilter(gym.make("PandaILC-v0", scenario=scenario, duration=4.0))
    assert (_reference_margin(env) < -0.03).any()  # the tool path crosses it by > 3 cm
    res = _run_pd(env, iterations=2)
    for it in range(2):
        m, j = res["margin"][it], res["joint"][it]
        assert int((m < -1e-4).sum()) == 0, (it, float(m.min()))
        assert int((j > 1e-4).sum()) == 0, (it, float(j.max()))
    assert res["acted"] > 0
    info_m = np.array(res["info_margin"])  # at the measured position before each step
    true_m = np.concatenate(res["margin"])
    assert np.allclose(info_m[1:4000, 0], true_m[:3999, 0], atol=1e-5)
    env.close()


def test_a_random_draw_under_pd_tracking() -> None:
    """A wall, a plane moving in or a keep-out sphere drawn from an unseeded generator (the
    seed is in the message) across the seven-joint tool path, under PD tracking: 0 samples
    past 1e-4 m on the true tcp in the first iteration."""
    seed = int(np.random.SeedSequence().entropy % (2**31))
    rng = np.random.default_rng(seed)
    kind = str(rng.choice(["wall", "moving", "sphere"]))
    base = gym.make("PandaILC-v0", scenario="wall", duration=3.0)
    con = draw_constraint(rng, kind, tool_path(base.unwrapped), base.unwrapped.dt)
    env = DHICBFSafetyFilter(base, constraints=[con])
    res = _run_pd(env, iterations=1)
    m, j = res["margin"][0], res["joint"][0]
    assert int((m < -1e-4).sum()) == 0, (seed, kind, con, float(m.min()))
    assert int((j > 1e-4).sum()) == 0, (seed, kind, float(j.max()))
    env.close()


def test_bad_constraints_and_kinematics_raise_the_packages_errors() -> None:
    base = gym.make("PandaILC-v0", scenario="seven_joints", duration=1.0)
    with pytest.raises(ConfigurationError, match=r"its sites: .*flange.*tcp"):
        DHICBFSafetyFilter(base, constraints=[HalfSpace((1, 0, 0), 0.4, site="wrist")])
    with pytest.raises(ConfigurationError, match="HalfSpace, Sphere or Box"):
        DHICBFSafetyFilter(base, constraints=["a wall"])
    with pytest.raises(ConfigurationError, match="HalfSpace, Sphere or Box"):
        DHICBFSafetyFilter(base, constraints=0.3)
    with pytest.raises(ConfigurationError, match="reading=None"):
        DHICBFSafetyFilter(base, constraints=[HalfSpace((1, 0, 0), 0.4)], reading="time")
    kin = _planar_kinematics()
    with pytest.raises(ConfigurationError, match="kinematics must be callable"):
        DHICBFFilter(2, 1e-3, -1.0, 1.0, constraints=[HalfSpace((1, 0, 0), 0.4)])
    with pytest.raises(ConfigurationError, match="without constraints"):
        DHICBFFilter(2, 1e-3, -1.0, 1.0, kinematics=kin)
    with pytest.raises(ConfigurationError, match="for 2 joints, the filter for 3"):
        DHICBFFilter(3, 1e-3, -1.0, 1.0, constraints=[HalfSpace((1, 0, 0), 0.4)], kinematics=kin)
    with pytest.raises(ConfigurationError, match=r"unknown site 'tcp'.*kinematics' sites: tip"):
        DHICBFFilter(2, 1e-3, -1.0, 1.0, constraints=[HalfSpace((1, 0, 0), 0.4)], kinematics=kin)
    with pytest.raises(ConfigurationError, match="empty"):
        DHICBFFilter(2, 1e-3, -1.0, 1.0, constraints=[], kinematics=kin)


def _planar_kinematics() -> FiniteDifferenceKinematics:
    """A planar two-link arm (links 0.4 m and 0.3 m in the x-y plane): no MuJoCo."""

    def fk(q: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        a, b = q[0], q[0] + q[1]
        p = np.array([0.4 * np.cos(a) + 0.3 * np.cos(b), 0.4 * np.sin(a) + 0.3 * np.sin(b), 0.0])
        jac = np.array(
            [[-0.4 * np.sin(a) - 0.3 * np.sin(b), -0.3 * np.sin(b)],
             [0.4 * np.cos(a) + 0.3 * np.cos(b), 0.3 * np.cos(b)],
             [0.0, 0.0]]
        )  # fmt: skip
        return {"tip": (p, jac)}

    return FiniteDifferenceKinematics(fk, ["tip"], 2, {"tip": [0.7, 0.3]})


def _planar_plant_run(filt: DHICBFFilter, steps: int, seed: int) -> list[Any]:
    """A coupled two-joint plant (inertia matrix [[1.2, 0.3], [0.3, 0.5]] kg·m²) under random
    bang-bang with joint bounds, behind ``filt``; the records."""
    rng = np.random.default_rng(seed)
    minv = np.linalg.inv(np.array([[1.2, 0.3], [0.3, 0.5]]))
    q, v, dt = np.array([0.3, 0.5]), np.zeros(2), 1e-3
    filt.start_iteration(upper=[0.8, 1.0], lower=[-0.2, 0.0], position=q, velocity=v)
    recs, u_nom = [], np.array([1.0, -1.0])
    for k in range(steps):
        if rng.random() < 0.01:
            u_nom = rng.choice([-1.0, 1.0], size=2)
        u, rec = filt.filter(k, u_nom, q, v)
        recs.append(rec)
        v = v + dt * (minv @ u - 0.5 * v)
        q = q + dt * v
    filt.observe_next(q)
    filt.end_iteration()
    return recs


def test_where_the_task_rows_are_slack_the_core_is_the_joint_filter_bit_for_bit() -> None:
    """Constraints the arm never reaches (a plane 10 m away, a box around the workspace): at
    every step where the task-space QP is unconstrained (the nominal within the joint rows'
    intervals satisfies every task row), the input, Γ values and active rows are the joint
    filter's exactly, its rows and fallbacks included; the core needs neither gymnasium nor
    MuJoCo. (At the data model's prior the far constraints' pull rows still limit large input
    changes that the joint rows ask for: on this run about 30 % of the steps; the comparison
    runs up to the first of them.)"""
    kin = _planar_kinematics()
    far = [HalfSpace((1, 0, 0), 10.0, site="tip"), Box((-5, -5, -5), (5, 5, 5), site="tip")]
    plain = _planar_plant_run(DHICBFFilter(2, 1e-3, -1.0, 1.0, backend="python"), 1500, 3)
    withc = _planar_plant_run(
        DHICBFFilter(2, 1e-3, -1.0, 1.0, backend="python", constraints=far, kinematics=kin),
        1500,
        3,
    )
    slack = [b.task is not None and b.task.status == "unconstrained" for b in withc]
    acted_joint = 0
    for a, b, free in zip(plain, withc, slack, strict=True):
        assert a.task is None and b.task is not None and b.task.margin.shape == (2,)
        if not free:
            break  # the runs differ from here on
        assert np.array_equal(a.applied, b.applied)
        assert np.array_equal(a.gammas, b.gammas, equal_nan=True)
        assert np.array_equal(a.active, b.active)
        assert a.status == b.status and not b.task.acted.any()
        acted_joint += a.status != "unconstrained"
    assert acted_joint > 0  # the joint rows acted on the compared steps
    assert "task_space" not in plain[0].as_info() and "task_space" in withc[0].as_info()


def test_a_planar_arm_behind_a_wall_without_mujoco() -> None:
    """The core alone on a coupled two-joint plant under random bang-bang: the tip (at
    x = 0.59 m at the start, 0.70 m with the arm stretched) stays behind x ≤ 0.62 m within
    1e-4 m, on the record's margins."""
    kin = _planar_kinematics()
    wall = HalfSpace((1, 0, 0), 0.62, site="tip")
    recs = _planar_plant_run(
        DHICBFFilter(2, 1e-3, -1.0, 1.0, constraints=[wall], kinematics=kin), 3000, 5
    )
    margins = np.array([r.task.margin[0] for r in recs])
    assert margins.min() > -1e-4
    assert any(r.task.acted.any() for r in recs)


def test_no_constraints_leave_the_wrapper_and_its_info_unchanged() -> None:
    """seven_joints has no constraints: the wrapper builds no task-space stage, and ``[]`` on a
    scenario with a wall switches it off; the steps match the plain wrapper's exactly."""
    a = DHICBFSafetyFilter(gym.make("PandaILC-v0", scenario="seven_joints", duration=0.3))
    b = DHICBFSafetyFilter(
        gym.make("PandaILC-v0", scenario="seven_joints", duration=0.3), constraints=[]
    )
    off = DHICBFSafetyFilter(gym.make("PandaILC-v0", scenario="wall", duration=0.3), constraints=[])
    for env in (a, b, off):
        env.reset(seed=1)
        assert env.core.task_space is None
    rng = np.random.default_rng(0)
    for _ in range(300):
        act = rng.uniform(-0.7, 0.7, size=7).astype(np.float32)
        _, _, _, _, ia = a.step(act)
        _, _, _, _, ib = b.step(act)
        assert "task_space" not in ia["safety_filter"]
        assert np.array_equal(ia["safety_filter"]["applied"], ib["safety_filter"]["applied"])
    on = DHICBFSafetyFilter(gym.make("PandaILC-v0", scenario="wall", duration=0.3))
    on.reset(seed=1)
    assert on.core.task_space is not None and on.core.task_space.constraints == (
        SCENARIOS["wall"].constraints
    )


def test_scenarios_carry_constraints_the_reference_crosses() -> None:
    for name in ("wall", "shelf"):
        sc = SCENARIOS[name]
        assert sc.constraints and len(sc.joints) == 7
        env = gym.make("PandaILC-v0", scenario=name)
        assert env.unwrapped.task.constraints == sc.constraints
        assert (_reference_margin(env) < -0.04).any()
        assert _reference_margin(env)[0].min() > 0.02  # the start is well inside
        # the joint bounds do not cut the reference: the constraint is the conflict
        assert not env.unwrapped.task.conflict.any()
    assert isinstance(SCENARIOS["wall"].constraints[0], HalfSpace)
    assert not isinstance(SCENARIOS["shelf"].constraints[0], Sphere)
