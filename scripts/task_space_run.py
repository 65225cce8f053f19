"""Agents behind the wired task-space filter on the task-space scenarios ("wall", "shelf"):
the tool's true path against the constraint, per iteration, and a figure.

For each scenario, agent (``agents.registry`` names: pd, mfipc, ilc, ...) and variant, a trial
of ``--iterations`` iterations behind ``DHICBFSafetyFilter(env)`` (the scenario's constraints,
the env's MuJoCo kinematics; the joint bounds beside them):

* ``data``: the filter as shipped (the coupled gain identified from its own record);
* ``oracle``: the same filter whose task-space rows use MuJoCo's true M(q)
  (:class:`scripts.bench_task_space.MujocoOracleGain`; privileged, as a model-based filter such
  as OSCBF would use the URDF's dynamics); the joint rows stay data-driven;
* ``none``: no filter (how far the agent itself goes past the constraint).

After every step the tcp's true position is read from the simulator's state (a private
``MjData`` at its ``qpos``, ``mj_kinematics``). Reported per iteration: samples past 1e-4 m of
the constraint, the largest excursion (m; negative: the closest approach), the closest approach
where the reference goes beyond the constraint (m; "not frozen" is ≤ 5 mm), samples past 1e-4
rad of the joint bounds, the episode's RMS tracking error (rad, the env's ``rmse``), the RMS
joint error outside the task-space conflict (rad, over the steps where the reference's tool is
inside the constraint) and the filter's fallback steps. The figure plots the tool's coordinate
along the constraint's normal against time, for the reference, the first and the last
iteration of each variant (first agent of the list).

Usage::

    python -m scripts.task_space_run --scenarios wall shelf --agents pd mfipc ilc \
        --iterations 3 --duration 5.0 --out docs/benchmarks/task_space/wired.json \
        --figure docs/benchmarks/task_space/wired_path.png
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from numpy.typing import NDArray

import panda_ilc_env  # registers PandaILC-v0; its SCENARIOS for the figure
from agents.base import StepRecord, run_iteration
from agents.registry import make_agent
from safety_filter.wrapper import ConstrainedFilterFactory, DHICBFSafetyFilter, SafetyFilterWrapper
from scripts.bench_task_space import MujocoOracleGain, tool_path
from scripts.provenance import provenance, write_result

__all__ = ["VARIANTS", "OracleGainFactory", "main", "run_trial", "summarise"]

VARIANTS: tuple[str, ...] = ("data", "oracle", "none")


class OracleGainFactory(ConstrainedFilterFactory):
    """The wrapper's factory with MuJoCo's true M(q) as the task-space rows' gain model."""

    def __call__(self, base: Any) -> Any:
        core = super().__call__(base)
        if core.task_space is not None:
            dofs = base.model.jnt_dofadr[np.asarray(base.joint_ids) - 1]
            core.task_space.gains = MujocoOracleGain(base.model, base.data, dofs)
        return core


def _wrap(env: gym.Env[Any, Any], variant: str) -> gym.Env[Any, Any]:
    if variant == "data":
        return DHICBFSafetyFilter(env)
    if variant == "oracle":
        return SafetyFilterWrapper(env, OracleGainFactory())
    return env


def _margins(con: Any, p: NDArray[np.float64], t: float) -> float:
    return float(np.min(con.bound(np.array([t]))[:, 0] - con.geometry(p, np.zeros(3), 0.0).phi))


def run_trial(
    scenario: str, agent: str, variant: str, *, iterations: int, duration: float, seed: int = 0
) -> dict[str, Any]:
    """One trial; per iteration the numbers of the module docstring and the tool's
    coordinate along the first constraint's normal (m, every 10th step)."""
    env = _wrap(gym.make("PandaILC-v0", scenario=scenario, duration=duration), variant)
    u: Any = env.unwrapped
    cons = u.task.constraints
    con = cons[0]
    truth = mujoco.MjData(u.model)
    sid = mujoco.mj_name2id(u.model, mujoco.mjtObj.mjOBJ_SITE, con.site)
    path = tool_path(u)
    t_grid = np.arange(path.shape[0]) * u.dt
    ref_margin = np.array([_margins(con, p, t) for p, t in zip(path, t_grid, strict=True)])
    beyond = ref_margin[1:] < 0.0
    idx = np.asarray(u.joint_ids) - 1
    pol = make_agent(agent, env)
    out: dict[str, Any] = {"scenario": scenario, "agent": agent, "variant": variant}
    out["reference_phi"] = (con.bound(t_grid[::10])[0] - ref_margin[::10]).tolist()
    its = []
    for it in range(iterations):
        margins = np.empty(u.horizon)
        joint = np.empty(u.horizon)
        phi = np.empty(u.horizon)
        err = np.empty(u.horizon)
        fallback = [0]

        def cb(
            r: StepRecord,
            margins: NDArray[np.float64] = margins,
            joint: NDArray[np.float64] = joint,
            phi: NDArray[np.float64] = phi,
            err: NDArray[np.float64] = err,
            fallback: list[int] = fallback,
        ) -> None:
            k = r.step
            truth.qpos[:] = u.data.qpos
            mujoco.mj_kinematics(u.model, truth)
            p = truth.site_xpos[sid]
            margins[k] = _margins(con, p, (k + 1) * u.dt)
            phi[k] = float(con.geometry(p, np.zeros(3), 0.0).phi[0])
            qn = u.data.qpos[idx]
            err[k] = float(np.sum((qn - u.task.reference[k + 1]) ** 2))
            joint[k] = max(np.max(qn - u.task.upper[k + 1]), np.max(u.task.lower[k + 1] - qn))
            sf = r.info.get("safety_filter")
            if sf is not None:
                fallback[0] += bool(sf["fallback"])

        metrics = run_iteration(
            env, pol, seed=seed if it == 0 else None, callback=cb, backend="python"
        )
        closest = float(margins[beyond].min()) if beyond.any() else math.nan
        its.append(
            {
                "past_1e-4_m": int((margins < -1e-4).sum()),
                "worst_m": float(-margins.min()),
                "closest_where_reference_beyond_m": closest,
                "joint_past_1e-4_rad": int((joint > 1e-4).sum()),
                "rms_error_rad": float(metrics.get("rmse", math.nan)),
                "rms_error_outside_task_conflict_rad": float(
                    np.sqrt(np.mean(err[~beyond]) / idx.size)
                ),
                "fallback_steps": fallback[0],
                "phi": phi[::10].tolist(),
            }
        )
    out["iterations"] = its
    env.close()
    return out


def _figure(runs: list[dict[str, Any]], dt: float, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    scenarios = list(dict.fromkeys(r["scenario"] for r in runs))
    fig, axes = plt.subplots(1, len(scenarios), figsize=(6 * len(scenarios), 4), squeeze=False)
    for ax, sc in zip(axes[0], scenarios, strict=True):
        mine = [r for r in runs if r["scenario"] == sc]
        agent = mine[0]["agent"]
        ref = np.asarray(mine[0]["reference_phi"])
        t = np.arange(ref.size) * 10 * dt
        con = panda_ilc_env.SCENARIOS[sc].constraints[0]
        ax.plot(t, ref, "k:", label="reference's tool path")
        ax.plot(t, con.bound(t)[0], "r-", lw=2, label="constraint (bound)")
        for r, color in zip(
            [r for r in mine if r["agent"] == agent],
            ("tab:blue", "tab:green", "tab:gray"),
            strict=False,
        ):
            for i, style in ((0, "--"), (len(r["iterations"]) - 1, "-")):
                phi = np.asarray(r["iterations"][i]["phi"])
                ax.plot(np.arange(phi.size) * 10 * dt, phi, style, color=color,
                        label=f"{r['variant']}, iteration {i}")  # fmt: skip
        ax.set_title(f"{sc}: {agent} behind the task-space filter")
        ax.set_xlabel("t (s)")
        ax.set_ylabel("tcp along the constraint's normal (m)")
        ax.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _table(runs: list[dict[str, Any]]) -> str:
    rows = [
        "| scenario | agent | variant | iteration | past 1e-4 m | largest excursion (m) | "
        "closest where the reference is beyond (m) | joint past 1e-4 rad | RMS error (rad) | "
        "RMS error outside the conflict (rad) | fallbacks |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in runs:
        for i, it in enumerate(r["iterations"]):
            rows.append(
                f"| {r['scenario']} | {r['agent']} | {r['variant']} | {i} | {it['past_1e-4_m']} | "
                f"{it['worst_m']:.4f} | {it['closest_where_reference_beyond_m']:.4f} | "
                f"{it['joint_past_1e-4_rad']} | {it['rms_error_rad']:.4f} | "
                f"{it['rms_error_outside_task_conflict_rad']:.4f} | "
                f"{it['fallback_steps']} |"
            )
    return "\n".join(rows)


def summarise(runs: list[dict[str, Any]], variant: str) -> dict[str, Any]:
    """The summary values of one variant's trials (keys prefixed with the variant): iterations,
    iterations and first iterations with a sample past 1e-4 m, samples past, the largest
    excursion (m), samples past 1e-4 rad of the joint bounds, the largest closest approach where
    the reference goes beyond the constraint in the last iteration (m: "not frozen" is ≤ 5 mm),
    and the mean RMS error outside the task-space conflict in the first and the last iteration
    (rad)."""
    its = [it for r in runs for it in r["iterations"]]
    if not its:
        return {}
    first = [r["iterations"][0] for r in runs]
    last = [r["iterations"][-1] for r in runs]
    return {
        f"{variant}_iterations": len(its),
        f"{variant}_iterations_past": sum(it["past_1e-4_m"] > 0 for it in its),
        f"{variant}_first_iterations_past": sum(it["past_1e-4_m"] > 0 for it in first),
        f"{variant}_samples_past": sum(it["past_1e-4_m"] for it in its),
        f"{variant}_max_excursion_m": max(it["worst_m"] for it in its),
        f"{variant}_joint_samples_past": sum(it["joint_past_1e-4_rad"] for it in its),
        f"{variant}_last_closest_max_m": max(it["closest_where_reference_beyond_m"] for it in last),
        f"{variant}_rms_outside_first_rad": float(
            np.mean([it["rms_error_outside_task_conflict_rad"] for it in first])
        ),
        f"{variant}_rms_outside_last_rad": float(
            np.mean([it["rms_error_outside_task_conflict_rad"] for it in last])
        ),
    }


def main(argv: Sequence[str] | None = None) -> int:
    """Run the trials, write the result file and the figure; returns the exit code."""
    p = argparse.ArgumentParser(prog="python -m scripts.task_space_run", description=__doc__)
    p.add_argument("--scenarios", nargs="+", default=["wall", "shelf"])
    p.add_argument("--agents", nargs="+", default=["pd", "mfipc", "ilc"])
    p.add_argument("--variants", nargs="+", default=["data", "oracle"], choices=VARIANTS)
    p.add_argument("--iterations", type=int, default=3)
    p.add_argument("--duration", type=float, default=5.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("docs/benchmarks/task_space/wired.json"))
    p.add_argument("--figure", type=Path, default=None)
    p.add_argument("--name", help="the result's name (default: task_space_<out's stem>)")
    argv = list(sys.argv[1:] if argv is None else argv)
    a = p.parse_args(argv)
    prov = provenance(["python", "-m", "scripts.task_space_run", *argv])
    t0 = time.perf_counter()
    runs = []
    for sc in a.scenarios:
        for agent in a.agents:
            for variant in a.variants:
                runs.append(
                    run_trial(sc, agent, variant, iterations=a.iterations,
                              duration=a.duration, seed=a.seed)
                )  # fmt: skip
                last = runs[-1]["iterations"]
                print(
                    sc, agent, variant, [(x["past_1e-4_m"], round(x["worst_m"], 4)) for x in last]
                )
    table = _table(runs)
    summary: dict[str, Any] = {"wall_time_s": time.perf_counter() - t0}
    for variant in a.variants:
        summary.update(summarise([r for r in runs if r["variant"] == variant], variant))
    name = a.name or f"task_space_{a.out.stem}"
    write_result(a.out, name, prov=prov, module="scripts.task_space_run",
                 summary=summary, tables={"iterations": table}, runs=runs)  # fmt: skip
    if a.figure is not None:
        _figure(runs, 1e-3, a.figure)
    print(table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
