"""The task-space filter on the shipped seven-joint Panda in MuJoCo: safety on random
constraints, and the cost of one step.

Safety (``--cases N``): for N seeded draws, a constraint drawn at random against the tool path
of the ``seven_joints`` reference (a wall whose plane the path crosses, a plane moving in, a
keep-out sphere on the path), and three nominal policies that ignore it (a joint PD tracking
the reference, a full push toward the constraint, random bang-bang on all joints), run
``--iterations`` iterations of :class:`safety_filter.task_space.TaskSpaceFilter` (from its prior,
identifying from its own record), of the oracle variant (``--variants oracle``: MuJoCo's true
M(q)) and of the nominal alone (``--variants none``: how far the policy itself goes past the
constraint).
The filter sees the measured joint positions and velocities only; the constraint's margin is
read from MuJoCo's true state after every step (a private ``MjData``, ``mj_kinematics``).
Reported per case and iteration: samples past 1e-4 m, the largest excursion (m; negative: the
closest approach), the closest approach where the reference goes beyond the constraint (m;
"not frozen" is ≤ 5 mm), steps on the data model's prior, fallbacks.

Cost (``--cost``): one filter step with seven joints and four task-space rows (a box's four
vertical sides, each with its pull row), timed in a PD-tracking run after an identification
iteration (the median and p99 of the step's wall time, the mean, and the loop's thread CPU
time per step, env included, for comparison: on a shared machine the wall-clock tail is set by
the scheduler), with the number of steps that called proxsuite.

Usage::

    python -m scripts.bench_task_space --cases 2 --seed 2000 --iterations 2 --duration 3.0 \
        --variants data oracle --out docs/benchmarks/task_space/safety.json
    python -m scripts.bench_task_space --cost --out docs/benchmarks/task_space/cost.json
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from numpy.typing import NDArray

import panda_ilc_env  # noqa: F401  (registers PandaILC-v0)
from panda_ilc_env.kinematics import MujocoKinematics
from safety_filter.constraints import Box, Constraint, HalfSpace, Sphere
from safety_filter.coupled_model import certain_deceleration
from safety_filter.errors import ConfigurationError
from safety_filter.task_space import TaskSpaceFilter

__all__ = [
    "CONSTRAINT_KINDS",
    "POLICIES",
    "VARIANTS",
    "MujocoOracleGain",
    "cost_benchmark",
    "draw_constraint",
    "main",
    "make_filter",
    "run_case",
]

CONSTRAINT_KINDS: tuple[str, ...] = ("wall", "moving", "sphere")
POLICIES: tuple[str, ...] = ("pd", "push", "bang")
VARIANTS: tuple[str, ...] = ("data", "oracle", "none")
"""What runs each draw: the data-driven filter, the MuJoCo M(q) oracle, no filter."""
KP, KD = 2.0, 0.4
"""The PD tracker's gains (N·m/rad, N·m·s/rad), per joint, clipped to the box by the env."""


class MujocoOracleGain:
    """The privileged comparison: G = M(q)⁻¹ read from the running simulation every step
    (``mj_fullM`` on a private ``MjData``), as a model-based filter (OSCBF-like) would use the
    dynamics from a URDF; the interface of
    :class:`~safety_filter.coupled_model.CoupledGainModel` (``row_model``, ``row_interval``,
    ``residual_upper``, ``record``, ...). The interval is 1 % of |G| per entry (the one-step
    change of q), the residual ``M⁻¹(qfrc_passive − qfrc_bias)`` ± the dry friction
    ``|M⁻¹|·frictionloss``. Not a data model: it shows what identification costs.

    Args:
        model, data: the simulator's ``MjModel`` and the ``MjData`` it steps (read only).
        dofs: the controlled joints' dof indices.
        relative: the interval's half-width relative to |G| per entry.
    """

    def __init__(
        self, model: Any, data: Any, dofs: NDArray[np.intp], relative: float = 0.01
    ) -> None:
        self._mj = mujoco
        self.model, self.data = model, data
        self._own = mujoco.MjData(model)
        self.dofs = np.asarray(dofs, dtype=np.intp)
        self.n = int(self.dofs.size)
        self.relative = float(relative)
        self.identified = np.ones(self.n, dtype=bool)
        self.noise = np.zeros(self.n)
        self.version = 0
        self._m = np.zeros((model.nv, model.nv))
        self._stamp = -1.0

    def _update(self) -> None:
        d = self.data
        if d.time == self._stamp:
            return
        self._stamp = d.time
        own, mj = self._own, self._mj
        own.qpos[:], own.qvel[:] = d.qpos, d.qvel
        mj.mj_forward(self.model, own)
        mj.mj_fullM(self.model, own, self._m)
        sel = np.ix_(self.dofs, self.dofs)
        g = np.linalg.inv(self._m)[sel]
        self.g_mid = g
        self.g_rad = self.relative * np.abs(g) + 1e-9
        r = (np.linalg.inv(self._m) @ (own.qfrc_passive - own.qfrc_bias))[self.dofs]
        fric = np.abs(g) @ np.asarray(self.model.dof_frictionloss)[self.dofs]
        self.c_max, self.c_min = r + fric, r - fric

    def row_interval(
        self, c: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(g_lo, g_hi)`` of ``g = cᵀ M(q)⁻¹`` for rows c (R, n)."""
        self._update()
        mid, rad = c @ self.g_mid, np.abs(c) @ self.g_rad
        return mid - rad, mid + rad

    def row_model(
        self,
        c: NDArray[np.float64],
        u_min: NDArray[np.float64],
        u_max: NDArray[np.float64],
        critical: int | None = None,
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], None, NDArray[np.float64]]:
        """As :meth:`safety_filter.coupled_model.CoupledGainModel.row_model`, from M(q)."""
        g_lo, g_hi = self.row_interval(c)
        return g_lo, g_hi, None, certain_deceleration(g_lo, g_hi, u_min, u_max)

    def residual_upper(self, c: NDArray[np.float64]) -> NDArray[np.float64]:
        """Upper bound of ``c·r`` (R,)."""
        self._update()
        return np.maximum(c * self.c_max, c * self.c_min).sum(axis=1)

    # the data model's life cycle: nothing to learn
    def start_iteration(self) -> None:
        """Nothing to do (no record)."""

    def record(self, position: Any, u: Any) -> bool:
        """Nothing to learn; False."""
        return False

    def observe_next(self, position: Any) -> None:
        """Nothing to do."""

    def end_iteration(self) -> bool:
        """Nothing to learn; False."""
        return False


def make_env(duration: float) -> Any:
    """The unwrapped seven-joint env (no noise, the paper's ±0.7 N·m box)."""
    return gym.make("PandaILC-v0", scenario="seven_joints", duration=duration).unwrapped


def tool_path(env: Any) -> NDArray[np.float64]:
    """The tcp position (T+1, 3) along the reference (its forward kinematics)."""
    kin = MujocoKinematics(
        env.model, [f"joint{j}" for j in env.joint_ids], env.initial_qpos, ("tcp",)
    )
    zero = np.zeros(env.n_joints)
    return np.array([kin(q, zero, ("tcp",))["tcp"].p for q in np.asarray(env.task.reference)])


def draw_constraint(
    rng: np.random.Generator, kind: str, path: NDArray[np.float64], dt: float
) -> Constraint:
    """A random constraint the reference's tool path crosses (the start at least 1 cm inside)."""
    p0 = path[0]
    for _ in range(1000):
        if kind in ("wall", "moving"):
            nrm = rng.normal(size=3)
            nrm /= np.linalg.norm(nrm)
            s = path @ nrm
            reach = float(s.max() - s[0])
            if reach < 0.04:
                continue
            off = float(s[0] + rng.uniform(0.3, 0.7) * reach)
            if kind == "wall":
                return HalfSpace(normal=tuple(nrm), offset=off)
            speed = float(rng.uniform(0.005, 0.03))
            floor = float(s[0] + 0.01)
            return HalfSpace(
                normal=tuple(nrm),
                offset=lambda t, o=off, v=speed, f=floor: np.maximum(o - v * t, f),
            )
        if kind == "sphere":
            r = float(rng.uniform(0.03, 0.08))
            k = int(rng.integers(path.shape[0] // 4, path.shape[0]))
            c = path[k] + rng.normal(size=3) * 0.3 * r
            if np.linalg.norm(p0 - c) > r + 0.01:
                return Sphere(center=tuple(c), radius=r, keep="outside")
            continue
        raise ConfigurationError(
            f"unknown constraint kind {kind!r}; valid: {', '.join(CONSTRAINT_KINDS)}"
        )
    raise ConfigurationError(f"no {kind} found that the tool path crosses")


def make_filter(env: Any, constraints: Sequence[Constraint], oracle: bool) -> TaskSpaceFilter:
    """The task-space filter on the env's kinematics; ``oracle``: MuJoCo's M(q) as its model."""
    kin = MujocoKinematics(env.model, [f"joint{j}" for j in env.joint_ids], env.initial_qpos)
    tl = np.asarray(env.torque_limit, dtype=np.float64)
    gain = (
        MujocoOracleGain(env.model, env.data, env.model.jnt_dofadr[np.asarray(env.joint_ids) - 1])
        if oracle
        else None
    )
    return TaskSpaceFilter(env.n_joints, env.dt, -tl, tl, constraints, kin, gain_model=gain)


def _policy(
    name: str, env: Any, rng: np.random.Generator, push_dir: NDArray[np.float64]
) -> Callable[[int, NDArray[np.float64], NDArray[np.float64]], NDArray[np.float64]]:
    tl = np.asarray(env.torque_limit, dtype=np.float64)
    ref = np.asarray(env.task.reference)
    dt = env.dt
    if name == "pd":

        def pd(k: int, q: NDArray[np.float64], v: NDArray[np.float64]) -> NDArray[np.float64]:
            k1 = min(k + 1, ref.shape[0] - 1)
            return np.clip(KP * (ref[k] - q) + KD * ((ref[k1] - ref[k]) / dt - v), -tl, tl)

        return pd
    if name == "push":
        u = tl * np.sign(push_dir)
        return lambda k, q, v: u
    if name == "bang":
        state = {
            "u": tl * rng.choice([-1.0, 1.0], size=tl.size),
            "next": rng.exponential(150, size=tl.size),
        }

        def bang(k: int, q: NDArray[np.float64], v: NDArray[np.float64]) -> NDArray[np.float64]:
            flip = k >= state["next"]
            if flip.any():
                state["u"] = np.where(flip, -state["u"], state["u"])
                state["next"] = np.where(
                    flip, k + rng.exponential(150, size=tl.size), state["next"]
                )
            return state["u"].copy()

        return bang
    raise ConfigurationError(f"unknown policy {name!r}; valid: {', '.join(POLICIES)}")


def run_case(
    kind: str,
    policy: str,
    seed: int,
    *,
    iterations: int = 2,
    duration: float = 4.0,
    oracle: bool = False,
    timings: list[float] | None = None,
    filtered: bool = True,
) -> dict[str, Any]:
    """One constraint draw under one policy for ``iterations`` iterations; the true margin
    (m, the tcp to the constraint, negative past it) read from MuJoCo after every step.
    ``filtered=False``: the nominal alone (how far the policy would go past the constraint)."""
    rng = np.random.default_rng(seed)
    env = make_env(duration)
    env.reset(seed=seed)
    path = tool_path(env)
    con = draw_constraint(rng, kind, path, env.dt)
    filt = make_filter(env, [con], oracle)
    truth = mujoco.MjData(env.model)
    sid = mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_SITE, "tcp")
    kin = filt.rows.kinematics
    zero = np.zeros(env.n_joints)
    sp = kin(env.initial_qpos[np.asarray(env.joint_ids) - 1], zero, ("tcp",))["tcp"]
    geo = con.geometry(sp.p, np.zeros(3), 0.0)
    push_dir = geo.grad[0] @ sp.jac  # φ grows toward the constraint: push along c = ∇φ·J
    pol = _policy(policy, env, rng, push_dir)
    beyond = (
        con.bound(np.arange(path.shape[0]) * env.dt)[0]
        - np.array([con.geometry(p, np.zeros(3), 0.0).phi[0] for p in path])
    ) < 0
    out: dict[str, Any] = {
        "kind": kind,
        "policy": policy,
        "seed": seed,
        "oracle": oracle,
        "filtered": filtered,
        "constraint": repr(con),
        "iterations": [],
    }
    idx = np.asarray(env.joint_ids) - 1
    for it in range(iterations):
        if it > 0:
            env.reset()
        q = env.data.qpos[idx].copy()
        v = env.data.qvel[idx].copy()
        if filtered:
            filt.start_iteration(env.horizon, q, v)
        margins = np.empty(env.horizon)
        held = fallback = 0
        for k in range(env.horizon):
            nominal = pol(k, q, v)
            if filtered:
                t0 = time.perf_counter()
                u, rec = filt.filter(k, nominal, q, v)
                if timings is not None:
                    timings.append(time.perf_counter() - t0)
                held += rec.prior
                fallback += rec.status == "infeasible"
            else:
                u = np.asarray(nominal, dtype=np.float64)
            env.step(u.astype(np.float32))
            truth.qpos[:] = env.data.qpos
            mujoco.mj_kinematics(env.model, truth)
            p = truth.site_xpos[sid]
            margins[k] = float(
                con.bound(np.array([(k + 1) * env.dt]))[0, 0]
                - con.geometry(p, np.zeros(3), 0.0).phi[0]
            )
            q = env.data.qpos[idx].copy()
            v = env.data.qvel[idx].copy()
        if filtered:
            filt.observe_next(q)
            filt.end_iteration()
        closest = float(margins[beyond[1:]].min()) if beyond[1:].any() else math.nan
        out["iterations"].append(
            {
                "past_1e-4": int((margins < -1e-4).sum()),
                "worst": float(-margins.min()),
                "closest_where_reference_beyond": closest,
                "prior_steps": held,
                "fallback_steps": fallback,
                "identified_rows": int(np.sum(getattr(filt.gains, "identified", np.ones(1)))),
            }
        )
    env.close()
    return out


def cost_benchmark(steps: int = 3000, seed: int = 0) -> dict[str, Any]:
    """One filter step with 7 joints and 4 task-space rows (a box's four vertical sides around
    the start, tight enough that the rows act), on a PD-tracking run; the filter is timed after
    an identification iteration so that its coupled rows, not the joint box, are in use."""
    env = make_env(steps * 1e-3)
    env.reset(seed=seed)
    idx = np.asarray(env.joint_ids) - 1
    kin = MujocoKinematics(
        env.model, [f"joint{j}" for j in env.joint_ids], env.initial_qpos, ("tcp",)
    )
    p0 = kin(env.initial_qpos[idx], np.zeros(7), ("tcp",))["tcp"].p
    box = Box(
        lower=(p0[0] - 0.05, p0[1] - 0.05, -np.inf), upper=(p0[0] + 0.05, p0[1] + 0.05, np.inf)
    )
    filt = make_filter(env, [box], oracle=False)
    rng = np.random.default_rng(seed)
    wall: list[float] = []
    cpu = 0.0
    qp_steps = 0
    held = 0
    for it in range(2):
        if it:
            env.reset()
        pol = _policy("pd", env, rng, np.zeros(7))
        q, v = env.data.qpos[idx].copy(), env.data.qvel[idx].copy()
        filt.start_iteration(env.horizon, q, v)
        solves0 = filt.qp.solves
        c0 = time.thread_time()  # per iteration: a call costs µs here (ms under profiling)
        for k in range(env.horizon):
            nominal = pol(k, q, v)
            t0 = time.perf_counter()
            u, rec = filt.filter(k, nominal, q, v)
            t1 = time.perf_counter()
            if it == 1:
                wall.append(t1 - t0)
                held += rec.prior
            env.step(u.astype(np.float32))
            q, v = env.data.qpos[idx].copy(), env.data.qvel[idx].copy()
        if it == 1:
            cpu = time.thread_time() - c0  # the whole loop's thread CPU time (env included)
            qp_steps = filt.qp.solves - solves0
        filt.observe_next(q)
        filt.end_iteration()
    w = np.array(wall) * 1e6
    env.close()
    return {
        "steps": len(wall),
        "rows": box.n_rows,
        "joints": 7,
        "wall_us": {
            "median": float(np.median(w)),
            "p99": float(np.percentile(w, 99)),
            "max": float(w.max()),
        },
        "loop_cpu_us_per_step": cpu * 1e6 / max(len(wall), 1),
        "wall_us_sum_per_step": float(w.mean()),
        "proxsuite_solves": int(qp_steps),
        "steps_at_prior": int(held),
        "target_p99_us": 100.0,
    }


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cases", type=int, default=0, help="random constraint draws per kind")
    parser.add_argument("--seed", type=int, default=1000, help="first seed of the draws")
    parser.add_argument("--iterations", type=int, default=2)
    parser.add_argument("--duration", type=float, default=4.0, help="iteration length (s)")
    parser.add_argument(
        "--variants",
        nargs="+",
        choices=VARIANTS,
        default=["data"],
        help="data: the data-driven filter; oracle: MuJoCo's M(q); none: the nominal alone",
    )
    parser.add_argument("--cost", action="store_true", help="time one step (7 joints, 4 rows)")
    parser.add_argument("--out", type=Path, default=None, help="JSON result file")
    args = parser.parse_args(argv)
    from scripts.provenance import provenance

    given = list(sys.argv[1:] if argv is None else argv)
    result: dict[str, Any] = {"provenance": provenance(["-m", "scripts.bench_task_space", *given])}
    if args.cases:
        cases = []
        for i in range(args.cases):
            for kind in CONSTRAINT_KINDS:
                for pol in POLICIES:
                    for name in args.variants:
                        orc, filtered = name == "oracle", name != "none"
                        r = run_case(
                            kind,
                            pol,
                            args.seed + i,
                            iterations=args.iterations,
                            duration=args.duration,
                            oracle=orc,
                            filtered=filtered,
                        )
                        its = r["iterations"]
                        past = sum(x["past_1e-4"] for x in its)
                        worst = max(x["worst"] for x in its)
                        closest = its[-1]["closest_where_reference_beyond"]
                        prior = [x["prior_steps"] for x in its]
                        fallback = [x["fallback_steps"] for x in its]
                        print(
                            f"{kind:7s} {pol:5s} seed {args.seed + i} {name:6s} "
                            f"past={past} worst={worst:+.2e} closest(last)={closest:.4f} "
                            f"prior={prior} fallback={fallback}",
                            flush=True,
                        )
                        cases.append(r)
        result["cases"] = cases
        filtered_cases = [r for r in cases if r["filtered"]]
        result["summary"] = {
            "cases": len(filtered_cases),
            "cases_past_1e-4": sum(
                any(x["past_1e-4"] for x in r["iterations"]) for r in filtered_cases
            ),
            "samples_past_1e-4": sum(
                x["past_1e-4"] for r in filtered_cases for x in r["iterations"]
            ),
        }
    if args.cost:
        result["cost"] = cost_benchmark()
        print(json.dumps(result["cost"], indent=1))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1, default=float) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
