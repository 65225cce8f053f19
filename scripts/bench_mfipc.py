"""Benchmark of the learning agents: cost of MFIPC, and learning curves of every agent.

Cost (medians, same run): per-step ``act()`` of each agent, per-iteration update
(``start_iteration`` that learns), and the wall time of a full ``--iterations`` run of MFIPC on
the default scenario without the filter (and with it, unless ``--no-filter``).

Curves: for each agent (paper-literal MFIPC, MFIPC with lead = the default, classical ILC, PD) and
each of ``--scenarios``, with and without the DHI-CBF safety filter, ``--iterations`` ILC
iterations from a seeded reset. Per iteration: the env's metrics plus, clearly labelled,

* ``rmse_outside_settled``: RMSE outside the conflict window excluding ``--settle`` s on either
  side of it (where the filter brakes before the bound and where the output leaves it); computed
  from the *measured* output, so with ``--env measurement_noise=...`` it includes the noise,
* ``pre_conflict_share`` / ``pre_conflict_max_error``: the share of the squared error outside
  the window that lies in the ``--settle`` s before a conflict starts (where a filter brakes),
  and the largest |error| (rad) there,
* ``exit_lead``: after a conflict on an upper (lower) bound ends, the largest amount (rad) by
  which the output stays below (above) the reference within 1 s, i.e. on the reference's safe
  side: the corner the output cuts when it leaves the bound (it cannot be 0: see ``exit_floor``),
* ``overshoot`` (the classic one): after a conflict ends, once the output has reached the
  reference, the largest excursion (rad) past it, to the far side, within 1 s of the end; 0 if
  it never reaches it in that second,
* ``exit_floor``: the physics floor of ``exit_lead``, ``Δv²/(8 a)`` with ``Δv`` the relative
  speed (rad/s) of the reference and the bound where the conflict ends and ``a`` the
  deceleration the torque box gives, ``(u_lim − frictionloss) / J`` from the MuJoCo model at
  the start pose (the bench may read the model; the agents never do): the smallest corner cut
  of any output that stays inside the bound and rejoins the reference (largest over the
  conflict ends),
* ``bound_gap``: mean distance (rad) of the output from the active bound during the conflict
  (0 = riding the boundary),
* ``psi_rel_change`` / ``psi_rel_change_mean`` (MFIPC only, empty for the other agents): the
  largest and the mean of ``|Ψ̂_i/Ψ̂_1 − 1|`` over samples and joints, with ``Ψ̂_i`` the PPD
  estimate the agent planned iteration ``i`` with (``MFIPCAgent.psi_history[0]``) and ``Ψ̂_1``
  its initial value (``MFIPCAgent.psi_init``; with an identified inertia it is re-derived once
  after iteration 0, so iteration 0's value is 0 by construction): how far the estimator moved.

The estimator ablation (``--agent-set estimator``): paper-literal MFIPC, the converging variant
(default), the same with the PPD estimator frozen at ``Ψ̂_1`` (``mfipc-frozen``) and P-type ILC;
``--noise`` adds the environment noise presets of ``scripts.compare`` (one set of rows each).

Identification (``--identification``): per scenario and joint, the inertia the agents identify
from iteration 0 (:mod:`agents.identification`) against the true joint-space inertia at the start
pose read from the MuJoCo model (the bench may read the model; the agents never do).

Usage::

    python -m scripts.bench_mfipc                       # 50 iterations, filter on and off
    python -m scripts.bench_mfipc --quick               # 5 iterations, paper scenario only
    python -m scripts.bench_mfipc --no-filter --scenarios paper two_sided multi_joint
    python -m scripts.bench_mfipc --agent-set estimator --filter-only --no-cost --jobs 2 \
        --scenarios paper moving_boundary two_sided --noise none realistic

Writes ``results/bench_mfipc_curves.csv``, ``results/bench_mfipc_cost.csv``,
``results/bench_mfipc.md`` and ``results/meta.json`` (provenance, :mod:`scripts.provenance`, with
the run's wall and CPU time) (``--out`` to change the directory) and prints the tables.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import panda_ilc_env
from agents import MFIPCAgent, run_iteration
from agents.base import Agent
from agents.plant import base_env
from agents.registry import AGENTS, make_agent, make_filter
from scripts.compare import NOISE_PRESETS
from scripts.tables import markdown_records, write_csv

__all__ = [
    "AGENT_SETS",
    "DEFAULT_AGENTS",
    "ENV_OPTIONS",
    "ESTIMATOR_LABELS",
    "cost_benchmark",
    "curve",
    "estimator_table",
    "extra_metrics",
    "identification_table",
    "main",
    "psi_movement",
    "true_inertia",
]

DEFAULT_AGENTS = ("mfipc-paper", "mfipc", "ilc", "pd")
"""The agents of :data:`agents.registry.AGENTS` the default run compares (``--agents`` takes any
other, e.g. the ablations ``mfipc-ff`` or ``pd-fixed`` cited in docs/method_mfipc.md)."""

AGENT_SETS: dict[str, tuple[str, ...]] = {
    "default": DEFAULT_AGENTS,
    # what the PPD estimator contributes: the same converging MFIPC with it frozen at Ψ̂_1
    "estimator": ("mfipc-paper", "mfipc", "mfipc-frozen", "ilc"),
}
"""Named agent lists for ``--agent-set`` (it replaces ``--agents``)."""


ENV_OPTIONS: dict[str, float] = {}
"""Extra ``PandaILC-v0`` keyword arguments (``--env key=value``), e.g. measurement_noise."""


BRAKING_OPTIONS: dict[str, float] = {}
""":class:`~safety_filter.DHICBFFilter` keyword arguments (``--filter-option key=value``), e.g.
``braking_fraction=0.7``."""


def _make_env(
    scenario: str,
    use_filter: bool,
    alpha: float | None = None,
    env_options: dict[str, float] | None = None,
) -> gym.Env[Any, Any]:
    options: dict[str, Any] = dict(ENV_OPTIONS if env_options is None else env_options)
    env = gym.make(panda_ilc_env.ENV_ID, scenario=scenario, **options)
    if use_filter:
        if alpha is not None:  # a constant class-K α_1 (1/s) instead of the braking curve
            return make_filter("dhi-cbf", env, alpha1=alpha, **BRAKING_OPTIONS)
        env = make_filter("dhi-cbf", env, **BRAKING_OPTIONS)
    return env


def _filter_label(use_filter: bool, alpha: float | None) -> str:
    if not use_filter:
        return "off"
    if BRAKING_OPTIONS:
        return "default(" + ",".join(f"{k}={v:g}" for k, v in BRAKING_OPTIONS.items()) + ")"
    return f"alpha1={alpha:g}" if alpha is not None else "default"


def extra_metrics(env: gym.Env[Any, Any], settle: float) -> dict[str, float]:
    """``rmse_outside_settled``, ``pre_conflict_share``, ``pre_conflict_max_error``,
    ``exit_lead``, ``overshoot`` and ``bound_gap`` of the last iteration (rad; see the module
    docstring)."""
    u: Any = env.unwrapped
    rec = u.memory.last(complete_only=False)
    task = u.task
    y, r = np.asarray(rec.output), np.asarray(task.reference)
    up, low = np.asarray(task.upper), np.asarray(task.lower)
    above, below = r > up, r < low
    conflict = above | below
    n_settle = round(settle / task.dt)
    near = conflict.copy()
    for j in range(conflict.shape[1]):
        if conflict[:, j].any():
            edges = np.flatnonzero(np.diff(conflict[:, j].astype(np.int8)) != 0)
            for k in edges:
                near[max(0, k - n_settle) : k + n_settle + 2, j] = True
    e = r - y
    keep = ~near
    settled = float(np.sqrt(np.mean(e[keep] ** 2))) if keep.any() else float("nan")
    # Where the error outside the window sits: the ``settle`` s before each conflict starts.
    before = np.zeros_like(conflict)
    for j in range(conflict.shape[1]):
        starts = np.flatnonzero(~conflict[:-1, j] & conflict[1:, j]) + 1
        for k in starts:
            before[max(0, k - n_settle) : k, j] = True
    outside = ~conflict
    total = float(np.sum(e[outside] ** 2))
    pre_share = float(np.sum(e[before & outside] ** 2)) / total if total > 0 else float("nan")
    pre_max = float(np.abs(e[before]).max()) if before.any() else float("nan")
    exit_lead = 0.0
    overshoot = 0.0
    one_s = round(1.0 / task.dt)
    for j in range(conflict.shape[1]):
        for mask, sign in ((above[:, j], 1.0), (below[:, j], -1.0)):
            ends = np.flatnonzero(mask[:-1] & ~mask[1:])
            for k in ends:
                # sign·e > 0: the output is still on the reference's safe side (the corner cut).
                window = sign * e[k + 1 : k + 1 + one_s, j]
                if not window.size:
                    continue
                exit_lead = max(exit_lead, float(window.max()))
                crossed = np.flatnonzero(window <= 0.0)
                if crossed.size:  # reached the reference: how far it then goes past it
                    overshoot = max(overshoot, float(-window[crossed[0] :].min()))
    gaps = []
    for j in range(conflict.shape[1]):
        if above[:, j].any():
            gaps.append(up[above[:, j], j] - y[above[:, j], j])
        if below[:, j].any():
            gaps.append(y[below[:, j], j] - low[below[:, j], j])
    gap = float(np.mean(np.concatenate(gaps))) if gaps else float("nan")
    return {
        "rmse_outside_settled": settled,
        "pre_conflict_share": pre_share,
        "pre_conflict_max_error": pre_max,
        "exit_lead": exit_lead,
        "overshoot": overshoot,
        "bound_gap": gap,
    }


def psi_movement(agent: Any) -> tuple[float | None, float | None]:
    """Largest and mean ``|Ψ̂_i/Ψ̂_1 − 1|`` over samples and joints of an MFIPC agent's current
    PPD estimate (``psi_history[0]``, the one it planned the latest iteration with) against its
    initial value ``psi_init``; ``(None, None)`` for an agent without a PPD estimate."""
    history, init = getattr(agent, "psi_history", None), getattr(agent, "psi_init", None)
    if history is None or init is None:
        return None, None
    rel = np.abs(np.asarray(history[0]) / np.asarray(init) - 1.0)
    return float(rel.max()), float(rel.mean())


def curve(
    args: tuple[Any, ...],
) -> list[dict[str, Any]]:
    """One learning curve: ``(agent, scenario, filter, iterations, settle, seed, alpha)``,
    optionally followed by ``noise`` (a label) and ``env_options`` (PandaILC-v0 keyword
    arguments; default :data:`ENV_OPTIONS`)."""
    name, scenario, use_filter, iterations, settle, seed, alpha = args[:7]
    noise: str = args[7] if len(args) > 7 else "none"
    env_options: dict[str, float] | None = args[8] if len(args) > 8 else None
    env = _make_env(scenario, use_filter, alpha, env_options)
    agent = make_agent(name, env)
    floor = exit_floor(env)
    rows = []
    for i in range(iterations):
        t0 = time.perf_counter()
        m = run_iteration(env, agent, seed=seed if i == 0 else None)
        wall = time.perf_counter() - t0
        psi_max, psi_mean = psi_movement(agent)
        row: dict[str, Any] = {
            "agent": name,
            "scenario": scenario,
            "filter": _filter_label(use_filter, alpha),
            "noise": noise,
            "iteration": i,
            **m,
            **extra_metrics(env, settle),
            "psi_rel_change": psi_max,
            "psi_rel_change_mean": psi_mean,
            "exit_floor": floor,
            "torque_limit": float(np.max(base_env(env).torque_limit)),
            "wall_s": wall,
        }
        rows.append(row)
    env.close()
    return rows


def true_inertia(env: gym.Env[Any, Any]) -> np.ndarray:
    """Diagonal of the joint-space inertia (kg·m²) of the controlled joints at the start pose,
    read from the MuJoCo model: ground truth for benchmarks and tests (agents never read it)."""
    import mujoco

    u: Any = env.unwrapped
    data = mujoco.MjData(u.model)
    data.qpos[:] = u.initial_qpos
    mujoco.mj_forward(u.model, data)
    full = np.zeros((u.model.nv, u.model.nv))
    mujoco.mj_fullM(u.model, data, full)
    return np.diag(full)[np.asarray(u.joint_ids) - 1]


def exit_floor(env: gym.Env[Any, Any]) -> float:
    """Physics floor (rad) of ``exit_lead``: the largest ``Δv²/(8 a)`` over the ends of the
    conflicts, with ``Δv`` the relative speed of reference and bound at the end (rad/s) and
    ``a = (u_lim − frictionloss − damping·|ẏ_d|) / J`` (rad/s²) from the MuJoCo model at the
    start pose. A parabola of curvature a is the sharpest turn the torque box allows; leaving
    the bound with it, tangent to the bound and to the reference, cuts the corner by Δv²/(8a).
    NaN if no conflict ends before the end of the iteration."""
    u: Any = env.unwrapped
    task = u.task
    r, up, low = (np.asarray(x, dtype=np.float64) for x in (task.reference, task.upper, task.lower))
    dofs = np.asarray(u.joint_ids) - 1
    J = true_inertia(env)
    speed = np.abs(np.gradient(r, task.dt, axis=0))
    floor = float("nan")
    for j in range(r.shape[1]):
        for mask, bound in ((r[:, j] > up[:, j], up[:, j]), (r[:, j] < low[:, j], low[:, j])):
            if not mask.any():
                continue
            rel = np.gradient(r[:, j] - bound, task.dt)
            for k in np.flatnonzero(mask[:-1] & ~mask[1:]):
                room = (
                    float(u.torque_limit[j])
                    - float(u.model.dof_frictionloss[dofs[j]])
                    - float(u.model.dof_damping[dofs[j]]) * float(speed[k, j])
                )
                a = max(room, 1e-9) / float(J[j])
                val = float(rel[k]) ** 2 / (8.0 * a)
                floor = val if not np.isfinite(floor) else max(floor, val)
    return floor


def identification_table(scenarios: Sequence[str], seed: int = 0) -> list[dict[str, Any]]:
    """Identified vs true inertia per scenario and joint (iteration 0 of the default MFIPC)."""
    rows: list[dict[str, Any]] = []
    for scenario in scenarios:
        env = _make_env(scenario, False)
        agent = MFIPCAgent(env)
        run_iteration(env, agent, seed=seed)
        est = agent.identification
        truth = true_inertia(env)
        if est is None:
            raise RuntimeError("MFIPCAgent(env) did not identify the inertia after iteration 0")
        for j, jid in enumerate(base_env(env).joint_ids):
            rows.append(
                {
                    "scenario": scenario,
                    "joint": jid,
                    "J_true": float(truth[j]),
                    "J_identified": float(est.estimate[j]),
                    "ratio": float(est.estimate[j] / truth[j]),
                    "rel_std_err": float(est.relative_error[j]),
                    "b": float(est.damping[j]),
                    "c": float(est.friction[j]),
                    "J_used": float(est.inertia[j]),
                    "status": est.reasons[j],
                }
            )
        env.close()
    return rows


def _median_time(fn: Callable[[], Any], repeats: int) -> float:
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - t0)
    return statistics.median(samples)


def cost_benchmark(
    iterations: int, with_filter: bool, alpha: float | None = None
) -> list[dict[str, Any]]:
    """Median per-call cost of act() and of the learning update, and full-run wall times."""
    rows: list[dict[str, Any]] = []
    env = _make_env("paper", False)
    for name in DEFAULT_AGENTS:
        agent = make_agent(name, env)
        run_iteration(env, agent, seed=0)
        run_iteration(env, agent)
        run_iteration(env, agent)
        obs, _ = env.reset()
        agent.start_iteration(env)
        T = base_env(env).horizon

        def acts(agent: Agent = agent, obs: Any = obs, batch: int = 2000) -> None:
            for k in range(batch):
                agent.act(obs, k)

        per_act = _median_time(acts, 15) / 2000
        rec = base_env(env).memory.last()
        update = float("nan")
        if hasattr(agent, "plan_next"):
            # plan_next + Q-filter on the latest record: what start_iteration does once.
            saved = {k: v for k, v in vars(agent).items()}

            def learn(agent: Any = agent, rec: Any = rec) -> None:
                plan = agent.plan_next(rec, agent.realised_feedforward(rec))
                if agent.q_filter is not None:
                    agent.q_filter(plan)

            update = _median_time(learn, 15)
            vars(agent).update(saved)
        rows.append(
            {"what": f"{name}: act() per step", "median_s": per_act, "steps": T, "note": ""}
        )
        rows.append(
            {"what": f"{name}: learning update per iteration", "median_s": update, "steps": T,
             "note": "plan_next + Q-filter, all T samples"}
        )  # fmt: skip
    for use_filter in (False, True) if with_filter else (False,):
        e = _make_env("paper", use_filter, alpha)
        agent = MFIPCAgent(e)
        t0 = time.perf_counter()
        for i in range(iterations):
            run_iteration(e, agent, seed=0 if i == 0 else None)
        wall = time.perf_counter() - t0
        rows.append(
            {"what": f"mfipc: {iterations}-iteration run, paper scenario"
             + (" + DHI-CBF filter" if use_filter else ""),
             "median_s": wall, "steps": iterations * T, "note": "total wall time"}
        )  # fmt: skip
        e.close()
    env.close()
    return rows


def _summary(rows: list[dict[str, Any]], marks: Sequence[int]) -> list[dict[str, Any]]:
    out = []

    def key(r: dict[str, Any]) -> tuple[str, str, str, str]:
        return (r.get("noise", "none"), r["scenario"], r["filter"], r["agent"])

    keys = sorted({key(r) for r in rows})
    noisy = any(k[0] != "none" for k in keys)
    for k in keys:
        noise, scenario, filt, name = k
        c = [r for r in rows if key(r) == k]
        c.sort(key=lambda r: r["iteration"])
        last = c[-1]
        ro = [r["rmse_outside_conflict"] for r in c]
        rises = sum(1 for i in range(5, len(ro)) if ro[i] > 1.02 * ro[i - 1])
        row: dict[str, Any] = {"noise": noise} if noisy else {}
        row.update({"scenario": scenario, "filter": filt, "agent": name})
        for m in marks:
            if m < len(c):
                row[f"rmse_out@{m}"] = c[m]["rmse_outside_conflict"]
        row.update(
            {
                "iters": len(c),
                "rmse_out_settled(last)": last["rmse_outside_settled"],
                "pre_share(last)": last["pre_conflict_share"],
                "pre_max|e|(last)": last["pre_conflict_max_error"],
                "rises>2%(it>=5)": rises,
                "exit_lead(last)": last["exit_lead"],
                "overshoot(last)": last["overshoot"],
                "exit_floor": last["exit_floor"],
                "bound_gap(last)": last["bound_gap"],
                "violations(last)": int(last["violation_count"]),
                "max_viol(all)": max(r["max_violation"] for r in c),
                "max|u|(all)": max(r["max_abs_torque"] for r in c),
                "psi_move(it>=1)": _psi_move(c),
                "s/iter": statistics.median(r["wall_s"] for r in c),
            }
        )
        out.append(row)
    return out


def _psi_move(curve_rows: Sequence[Mapping[str, Any]]) -> float | None:
    """max ``psi_rel_change`` from iteration 1 on (None for an agent without a PPD estimate)."""
    vals = [r.get("psi_rel_change") for r in curve_rows if int(r["iteration"]) >= 1]
    nums = [float(v) for v in vals if v not in (None, "")]
    return max(nums) if nums else None


def _fmt(v: Any) -> str:
    if v is None:
        return "—"
    if isinstance(v, float):
        return f"{v:.3g}" if abs(v) >= 1e-3 or v == 0 else f"{v:.2e}"
    return str(v)


def _markdown(rows: list[dict[str, Any]]) -> str:
    return markdown_records(rows, _fmt)


ESTIMATOR_LABELS: dict[str, str] = {
    "mfipc-paper": "MFIPC, paper-literal",
    "mfipc": "MFIPC, converging variant",
    "mfipc-frozen": "MFIPC, converging variant, Ψ̂ frozen at Ψ̂_1",
    "ilc": "P-type ILC",
}
"""Row labels of :func:`estimator_table`, in its order."""


def _sci(v: Any) -> str:
    mant, exp = f"{float(v):.2e}".split("e")
    return f"{mant}e{int(exp)}"


def _pct(v: Any) -> str:
    if v is None:
        return "—"
    v = 100.0 * float(v)
    return "0 %" if v == 0 else f"{v:.2g} %" if v < 10 else f"{v:.0f} %"


def estimator_table(
    rows: Sequence[Mapping[str, Any]], marks: Sequence[int] = (1, 10, 20, 49)
) -> str:
    """The estimator ablation (``--agent-set estimator``) as a Markdown table, from the curves
    CSV's rows: per noise preset, scenario and agent, the RMSE outside the conflict (rad) at the
    iterations ``marks``, the violating samples over all iterations and how far Ψ̂ moved:
    ``max |Ψ̂_i/Ψ̂_1 − 1|`` over samples, joints and iterations ≥ 1, and the mean over samples
    and joints at the last iteration ("—": the agent has no PPD estimate)."""
    noises = list(dict.fromkeys(str(r.get("noise") or "none") for r in rows))
    scenarios = list(dict.fromkeys(str(r["scenario"]) for r in rows))
    head = ["noise", "scenario", "agent", *[f"RMSE @{m}" for m in marks]]
    head += ["violating samples", "Ψ̂ moved: max", "Ψ̂ moved: mean, last it."]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for noise in noises:
        for scenario in scenarios:
            for agent, label in ESTIMATOR_LABELS.items():
                c = [
                    r for r in rows
                    if str(r.get("noise") or "none") == noise
                    and r["scenario"] == scenario and r["agent"] == agent
                ]  # fmt: skip
                if not c:
                    continue
                by = {int(r["iteration"]): r for r in c}
                last = by[max(by)]
                cells = [noise, scenario, label]
                cells += [_sci(by[m]["rmse_outside_conflict"]) if m in by else "—" for m in marks]
                cells.append(f"{sum(int(r['violation_count']) for r in c):,}")
                cells.append(_pct(_psi_move(c)))
                mean = last.get("psi_rel_change_mean")
                cells.append(_pct(None if mean in (None, "") else mean))
                lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the benchmark; returns the exit code."""
    p = argparse.ArgumentParser(prog="python -m scripts.bench_mfipc", description=__doc__)
    p.add_argument("--iterations", type=int, default=50)
    p.add_argument("--scenarios", nargs="+", default=["paper"])
    p.add_argument("--agents", nargs="+", default=list(DEFAULT_AGENTS), choices=list(AGENTS))
    p.add_argument(
        "--agent-set",
        choices=list(AGENT_SETS),
        default=None,
        help="a named list of agents (replaces --agents): 'estimator' = mfipc-paper, mfipc, "
        "mfipc-frozen, ilc",
    )
    p.add_argument(
        "--noise",
        nargs="+",
        choices=list(NOISE_PRESETS),
        default=["none"],
        help="environment noise presets of scripts.compare, one set of curves each",
    )
    p.add_argument("--no-filter", action="store_true", help="skip the filtered runs")
    p.add_argument("--filter-only", action="store_true", help="skip the unfiltered runs")
    p.add_argument("--no-cost", action="store_true", help="skip the cost benchmark")
    p.add_argument(
        "--filter-alpha",
        type=float,
        default=None,
        help="constant class-K gains (1/s), both orders, of the previous filter design",
    )
    p.add_argument(
        "--env",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="extra numeric env options, e.g. measurement_noise=1e-4 disturbance=0.02",
    )
    p.add_argument(
        "--filter-option",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="numeric DHICBFFilter options, e.g. braking_fraction=0.7 confidence=2",
    )
    p.add_argument("--settle", type=float, default=0.2, help="s excluded around conflicts")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--jobs", type=int, default=1, help="worker processes for the curves")
    p.add_argument("--quick", action="store_true", help="5 iterations, paper scenario")
    p.add_argument(
        "--identification",
        action="store_true",
        help="only the identified-vs-true inertia table of --scenarios (then exit)",
    )
    p.add_argument("--out", type=Path, default=Path("results"))
    a = p.parse_args(argv)
    import sys

    from scripts.provenance import provenance

    # provenance at the start: the run rewrites its own (tracked) result files
    args_used = list(argv) if argv is not None else sys.argv[1:]
    start_meta = provenance(["python", "-m", "scripts.bench_mfipc", *args_used])
    t_run = time.perf_counter()
    if a.quick:
        a.iterations, a.scenarios = 5, ["paper"]
    for item in a.env:
        key, sep, value = item.partition("=")
        if not sep:
            p.error(f"--env takes KEY=VALUE pairs, got {item!r}")
        ENV_OPTIONS[key] = float(value)
    for item in a.filter_option:
        key, sep, value = item.partition("=")
        if not sep:
            p.error(f"--filter-option takes KEY=VALUE pairs, got {item!r}")
        BRAKING_OPTIONS[key] = float(value)
    if a.filter_option and a.jobs > 1:
        p.error(
            "--filter-option works with --jobs 1 only (worker processes do not see the options)"
        )
    if a.agent_set is not None:
        a.agents = list(AGENT_SETS[a.agent_set])
    if a.identification:
        ident = identification_table(a.scenarios, a.seed)
        write_csv(a.out / "bench_mfipc_identification.csv", ident)
        (a.out / "bench_mfipc_identification.md").write_text(_markdown(ident) + "\n")
        print(_markdown(ident))
        return 0
    filters = [
        f for f in (False, True) if not (f and a.no_filter) and not (not f and a.filter_only)
    ]
    if any(filters):
        try:
            from safety_filter import DHICBFSafetyFilter  # noqa: F401
        except ImportError:
            print("safety_filter.DHICBFSafetyFilter is not available: filtered runs skipped")
            filters = [f for f in filters if not f]

    if not a.no_cost:
        cost = cost_benchmark(a.iterations, with_filter=any(filters), alpha=a.filter_alpha)
        write_csv(a.out / "bench_mfipc_cost.csv", cost)
        print(_markdown(cost))
    else:
        cost = []
    jobs = [
        (
            name, sc, f, a.iterations, a.settle, a.seed, a.filter_alpha,
            noise, {**NOISE_PRESETS[noise], **ENV_OPTIONS},
        )
        for noise in a.noise
        for f in filters
        for sc in a.scenarios
        for name in a.agents
    ]  # fmt: skip
    rows: list[dict[str, Any]] = []
    if a.jobs > 1:
        with ProcessPoolExecutor(a.jobs) as pool:
            for r in pool.map(curve, jobs):
                rows += r
    else:
        for job in jobs:
            rows += curve(job)
            print(f"done {job[0]} {job[1]} filter={job[2]} noise={job[7]}", flush=True)
    wall_s = time.perf_counter() - t_run
    import resource

    cpu_s = sum(
        u.ru_utime + u.ru_stime
        for u in (
            resource.getrusage(resource.RUSAGE_SELF),
            resource.getrusage(resource.RUSAGE_CHILDREN),
        )
    )
    write_csv(a.out / "bench_mfipc_curves.csv", rows)
    marks = [m for m in (0, 1, 5, 10, 20, 49) if m < a.iterations] + [a.iterations - 1]
    summary = _summary(rows, sorted(set(marks)))
    text = (
        "# bench_mfipc\n\n`python -m scripts.bench_mfipc "
        + " ".join(argv if argv is not None else __import__("sys").argv[1:])
        + "`\n\n## Cost (medians)\n\n"
        + _markdown(cost)
        + "\n\n## Learning (rmse_out = RMSE outside the conflict window, rad)\n\n"
        + _markdown(summary)
        + "\n"
    )
    (a.out / "bench_mfipc.md").write_text(text)
    import json

    run = {"curves": len(jobs), "jobs": a.jobs, "wall_s": wall_s, "cpu_s": cpu_s}
    (a.out / "meta.json").write_text(json.dumps({**start_meta, **run}, indent=2) + "\n")
    print(_markdown(summary))
    print(f"wrote {a.out / 'bench_mfipc.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
