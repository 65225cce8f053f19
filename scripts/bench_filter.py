"""Benchmark of the safety filters: safety, conservativeness and cost.

Safety: for every filter of :data:`FILTERS` (names of :data:`agents.registry.FILTERS`: the
default filter, the paper-literal time and iteration readings, the previous design, IL-CBF, the
privileged oracle, and no filter), scenario and bound-ignoring nominal policy (PD tracker of the
reference, bang-bang toward the bound, seeded uniform random), run ``--iterations`` ILC
iterations from a seeded reset and count samples past a bound (> 1e-6 rad, the env's tolerance,
and > 1e-4 rad, the target), the largest violation (rad), the largest |u| / u_max, fallbacks,
the mean |correction| outside conflict windows (N·m) and the mean gap to the bound in the
conflict (rad; 0 = riding the boundary).

Cost: median wall time of a bare env step and of a filtered step (wrapper included), measured
interleaved in the same run, for one joint (paper) and seven (seven_joints); p99 of the filter
alone on infeasible inputs for both solvers, in wall time and in thread CPU time (on a shared
machine the wall-clock p99 is set by the scheduler's time slices, not by the filter).

Usage::

    python -m scripts.bench_filter                 # everything, 50 iterations (slow)
    python -m scripts.bench_filter --quick         # 3 iterations, cost included
    python -m scripts.bench_filter --iterations 5 --filters dhi-cbf oracle

Writes ``results/bench_filter.csv`` and ``results/bench_filter.md`` (``--out`` to change).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import panda_ilc_env  # noqa: F401  (registers PandaILC-v0)
from agents.registry import make_filter
from safety_filter import DHICBFFilter
from scripts.tables import columns_of, markdown_records, write_csv

__all__ = ["FILTERS", "POLICIES", "SCENARIOS", "cost_benchmark", "main", "safety_cell"]

SCENARIOS = (
    "paper",
    "moving_boundary",
    "conflict_at_start",
    "two_sided",
    "multi_joint",
    "seven_joints",
    "no_conflict",
)
FILTERS = (
    "none",
    "dhi-cbf",
    "dhi-cbf-no-identify",
    "dhi-cbf-time",
    "dhi-cbf-iteration",
    "il-cbf",
    "il-cbf-data-model",
    "oracle",
)
"""The filters of :data:`agents.registry.FILTERS` the safety part can run (``--filters``):
``dhi-cbf`` is the filter this package recommends, ``dhi-cbf-no-identify`` the same with the
prior range throughout, ``dhi-cbf-time`` / ``dhi-cbf-iteration`` the paper's method as printed,
``il-cbf`` the paper's comparator as printed, ``il-cbf-data-model`` it on the default filter's
data model, ``oracle`` privileged."""
_ABLATIONS = ("dhi-cbf-no-identify", "il-cbf-data-model")
POLICIES = ("pd", "bang", "random", "pdagent")
"""``pd``: a soft PD (kp = 20, kd = 2); ``pdagent``: agents.PDAgent with its defaults (the
stiff tracker the learners are compared with); ``bang``: full torque toward the bound;
``random``: seeded uniform in the box."""


def make_env(scenario: str, filter_name: str) -> gym.Env[Any, Any]:
    """``PandaILC-v0`` of ``scenario`` behind the registry filter ``filter_name``."""
    return make_filter(filter_name, gym.make("PandaILC-v0", scenario=scenario))


def make_policy(name: str, env: gym.Env[Any, Any], seed: int) -> Callable[[Any, int], Any]:
    """A nominal policy that ignores the bounds (N·m)."""
    base = env.unwrapped
    lay = base.observation_layout
    task = base.task
    umax = np.asarray(base.torque_limit, dtype=np.float64)
    if name == "pd":
        kp, kd = 20.0, 2.0

        def pd(obs: Any, k: int) -> Any:
            return kp * (task.reference[k] - obs[lay["q"]]) - kd * obs[lay["qd"]]

        return pd
    if name == "bang":
        up, lo = task.upper, task.lower
        mid = np.where(np.isfinite(up) & np.isfinite(lo), 0.5 * (up + lo), 0.0)
        toward_up = np.isfinite(up) & (~np.isfinite(lo) | (task.reference >= mid))
        sign = np.where(toward_up, 1.0, -1.0)

        def bang(obs: Any, k: int) -> Any:
            return sign[k] * umax

        return bang
    if name == "pdagent":
        from agents import PDAgent

        agent = PDAgent(env)

        def pda(obs: Any, k: int) -> Any:
            if k == 0:
                agent.start_iteration(env)
            return agent.act(obs, k)

        return pda
    if name == "random":
        rng = np.random.default_rng(seed)

        def rand(obs: Any, k: int) -> Any:
            return rng.uniform(-umax, umax)

        return rand
    raise ValueError(f"unknown policy {name!r}; valid: {POLICIES}")


def safety_cell(
    scenario: str, filter_name: str, policy: str, iterations: int, seed: int = 0, **options: Any
) -> dict[str, Any]:
    """Run ``iterations`` iterations of one cell and return its metrics (``options``: of the
    filter)."""
    env = make_filter(filter_name, gym.make("PandaILC-v0", scenario=scenario), **options)
    base = env.unwrapped
    umax = np.asarray(base.torque_limit, dtype=np.float64)
    act = make_policy(policy, env, seed)
    conflict = base.task.conflict.any(axis=1)
    n_viol6 = n_viol4 = n_fb = 0
    max_viol = 0.0
    max_u = 0.0
    corr_out: list[float] = []
    gap_conf: list[float] = []
    first_iter_viol = 0.0
    rmse_out: list[float] = []
    t0 = time.perf_counter()
    for it in range(iterations):
        obs, _ = env.reset(seed=seed) if it == 0 else env.reset()
        for k in range(base.horizon):
            obs, _, term, trunc, info = env.step(act(obs, k))
            v = info["violation"]
            if v > 1e-6:
                n_viol6 += 1
            if v > 1e-4:
                n_viol4 += 1
            if v > max_viol:
                max_viol = v
            if it == 0 and v > first_iter_viol:
                first_iter_viol = v
            sf = info.get("safety_filter")
            if sf is not None:
                n_fb += sf["fallback"]
                if not conflict[k]:
                    corr_out.append(float(np.abs(sf["correction"]).mean()))
            if term or trunc:
                break
        if "episode_metrics" in info:
            rmse_out.append(float(info["episode_metrics"]["rmse_outside_conflict"]))
        rec = base.memory.last(complete_only=False)
        u = np.abs(rec.input) / umax
        max_u = max(max_u, float(np.nanmax(u)))
        if conflict.any():
            y = rec.output[conflict]
            gap = np.minimum(
                np.where(np.isfinite(rec.upper[conflict]), rec.upper[conflict] - y, np.inf),
                np.where(np.isfinite(rec.lower[conflict]), y - rec.lower[conflict], np.inf),
            ).min(axis=1)
            gap_conf.append(float(np.mean(np.maximum(gap, 0.0))))
    wall = time.perf_counter() - t0
    core = getattr(env, "core", None)
    b_hat = decel = ""
    if isinstance(core, DHICBFFilter):
        est = core.estimate
        b_hat = " ".join(f"{x:.3f}" for x in est.b_low)
        decel = " ".join(f"{x:.3f}" for x in est.braking[0])
    else:
        model = getattr(core, "model", None)
        b_hat = "" if model is None else " ".join(f"{x:.3f}" for x in model.b)
        if core is not None and hasattr(core, "braking_deceleration"):
            d = core.braking_deceleration()
            decel = "" if np.isnan(d).all() else " ".join(f"{x:.3f}" for x in d[0])
    return {
        "scenario": scenario,
        "filter": filter_name,
        "policy": policy,
        "iterations": iterations,
        "viol_gt_1e-6": n_viol6,
        "viol_gt_1e-4": n_viol4,
        "max_violation": max_viol,
        "max_violation_iter0": first_iter_viol,
        "max_abs_u_over_umax": max_u,
        "fallback_steps": n_fb,
        "mean_corr_outside": float(np.mean(corr_out)) if corr_out else float("nan"),
        "mean_gap_in_conflict": float(np.mean(gap_conf)) if gap_conf else float("nan"),
        "rmse_out_first": rmse_out[0] if rmse_out else float("nan"),
        "rmse_out_last": rmse_out[-1] if rmse_out else float("nan"),
        "b_hat_last": b_hat,
        "decel_last": decel,
        "wall_s": wall,
    }


def _timed_steps(env: gym.Env[Any, Any], steps: int, seed: int) -> np.ndarray:
    base = env.unwrapped
    rng = np.random.default_rng(seed)
    umax = np.asarray(base.torque_limit)
    t = np.empty(steps)
    env.reset(seed=seed)
    for i in range(steps):
        a = rng.uniform(-umax, umax)
        t0 = time.perf_counter()
        _, _, term, trunc, _ = env.step(a)
        t[i] = time.perf_counter() - t0
        if term or trunc:
            _obs, _ = env.reset()
    return t


def cost_benchmark(rounds: int = 10, steps: int = 2000) -> list[dict[str, Any]]:
    """Bare vs filtered step time (medians, same run, interleaved rounds) and p99 on
    infeasible inputs."""
    rows: list[dict[str, Any]] = []
    for scenario in ("paper", "seven_joints"):
        bare_env = gym.make("PandaILC-v0", scenario=scenario)
        filt_env = make_filter("dhi-cbf", gym.make("PandaILC-v0", scenario=scenario))
        # the Python reference step beside the default (compiled when the fast extra is in)
        py_env = make_filter(
            "dhi-cbf", gym.make("PandaILC-v0", scenario=scenario), backend="python"
        )
        bare, filt, py = [], [], []
        for r in range(rounds):
            bare.append(_timed_steps(bare_env, steps, r))
            filt.append(_timed_steps(filt_env, steps, r))
            py.append(_timed_steps(py_env, steps, r))
        mb = float(np.median(np.concatenate(bare)) * 1e6)
        mf = float(np.median(np.concatenate(filt)) * 1e6)
        mp = float(np.median(np.concatenate(py)) * 1e6)
        rows.append(
            {
                "case": f"{scenario}: filtered/bare step",
                "bare_median_us": mb,
                "filtered_median_us": mf,
                "ratio": mf / mb,
                "filter_p99_us": filt_env.timing_stats()["p99_us"],
                "backend": str(getattr(filt_env.core, "backend", "python")),
                "python_median_us": mp,
                "python_ratio": mp / mb,
                "python_filter_p99_us": py_env.timing_stats()["p99_us"],
            }
        )
    # Infeasible inputs: the joint past the bound and moving away from the safe set.
    for n, solver in ((1, "exact"), (7, "exact")):
        f = DHICBFFilter(n, 1e-3, -0.7, 0.7)
        T = 5000
        f.start_iteration(np.full((T + 1, n), 0.1), np.full((T + 1, n), -0.1))
        rng = np.random.default_rng(0)
        t = np.empty(T)
        tc = np.empty(T)
        fb = 0
        for k in range(T):
            y = rng.choice([-1.0, 1.0], n) * rng.uniform(0.1, 0.2, n)
            v = np.sign(y) * rng.uniform(0.5, 2.0, n)
            nom = rng.uniform(-0.7, 0.7, n)
            c0 = time.thread_time_ns()
            t0 = time.perf_counter()
            u, rec = f.filter(k, nom, y, v)
            t[k] = time.perf_counter() - t0
            tc[k] = (time.thread_time_ns() - c0) * 1e-9
            fb += rec.fallback
            if not (np.isfinite(u).all() and (np.abs(u) <= 0.7).all()):
                raise RuntimeError("filter output outside the box")
        rows.append(
            {
                "case": f"infeasible inputs, n={n}, solver={solver}",
                "backend": f.backend,
                "bare_median_us": float("nan"),
                "filtered_median_us": float(np.median(t) * 1e6),
                "ratio": float("nan"),
                "filter_p99_us": float(np.percentile(t, 99) * 1e6),
                "filter_cpu_p99_us": float(np.percentile(tc, 99) * 1e6),
                "filter_cpu_max_us": float(tc.max() * 1e6),
                "fallback_fraction": fb / T,
            }
        )
    return rows


def rl_case(iterations: int = 3, checkpoint: str = "checkpoints/td3_raw") -> list[dict[str, Any]]:
    """The fast-nominal case found by the RL engineer: the td3_raw policy behind the filter on
    moving_boundary (seeded first iteration), with the braking default and a constant α_1."""
    from agents import run_iteration
    from agents.sb3 import SB3Agent

    rows = []
    for name, opts in (("braking (default)", {}), ("constant α_1 = 3/s", {"alpha1": 3.0})):
        env = make_filter("dhi-cbf", gym.make("PandaILC-v0", scenario="moving_boundary"), **opts)
        agent = SB3Agent.load(checkpoint)
        for it in range(iterations):
            m = run_iteration(env, agent, seed=0 if it == 0 else None)
            rows.append({"alpha": name, "iteration": it, **m})
    return rows


def ride_figure(path: Path, scenario: str = "paper", policy: str = "pd") -> None:
    """Output, bound and reference of one iteration with no filter, ours and the oracle, and
    the applied torque (the paper's Fig. 3a/3b)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, axu) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    task = None
    for reading, style in (("none", ":"), ("dhi-cbf", "-"), ("oracle", "--")):
        env = make_env(scenario, reading)
        act = make_policy(policy, env, 0)
        obs, _ = env.reset(seed=0)
        base = env.unwrapped
        for k in range(base.horizon):
            obs, *_ = env.step(act(obs, k))
        tr = base.trajectory()
        task = base.task
        ax.plot(tr["time"], tr["output_true"][:, 0], style, label=f"y ({reading})")
        axu.plot(tr["time"][:-1], tr["input"][:, 0], style, label=reading)
    assert task is not None
    ax.plot(task.time, task.reference[:, 0], "k", lw=0.8, label="reference")
    ax.plot(task.time, task.upper[:, 0], "r", lw=1.2, label="bound")
    ax.set_ylabel("joint 1 (rad)")
    ax.legend(fontsize=8)
    axu.set_ylabel("torque (N·m)")
    axu.set_xlabel("t (s)")
    axu.legend(fontsize=8)
    fig.suptitle(f"{scenario}, nominal {policy}: DHI-CBF filter (predictive) vs oracle")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _fmt(v: Any) -> str:
    return f"{v:.3g}" if isinstance(v, float) else str(v)


def _md_table(rows: Sequence[dict[str, Any]]) -> str:
    return markdown_records(rows, _fmt)


def main(argv: Sequence[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--iterations", type=int, default=50)
    p.add_argument("--quick", action="store_true", help="3 iterations per cell")
    p.add_argument(
        "--filters",
        nargs="+",
        default=[f for f in FILTERS if f not in _ABLATIONS],
        choices=FILTERS,
        help="filters of `panda-ilc list` to run (default: all but the ablations)",
    )
    p.add_argument("--scenarios", nargs="+", default=list(SCENARIOS), choices=SCENARIOS)
    p.add_argument("--policies", nargs="+", default=["pd", "bang", "random"], choices=POLICIES)
    p.add_argument("--no-cost", action="store_true")
    p.add_argument("--no-safety", action="store_true")
    p.add_argument(
        "--alpha-sweep",
        action="store_true",
        help="sweep a constant α_1 (1/s) of the default filter on paper and moving_boundary",
    )
    p.add_argument("--figure", action="store_true", help="also draw results/filter_ride.png")
    p.add_argument(
        "--rl-case",
        action="store_true",
        help="only the td3_raw policy on moving_boundary (braking vs constant α), 3 iterations",
    )
    p.add_argument("--out", default="results")
    a = p.parse_args(argv)
    import sys

    from scripts.provenance import provenance

    # provenance at the start: the run rewrites its own (tracked) result files
    args_used = list(argv) if argv is not None else sys.argv[1:]
    start_meta = provenance(["python", "-m", "scripts.bench_filter", *args_used])
    iters = 3 if a.quick else a.iterations
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []
    if a.rl_case:
        rl = rl_case()
        (out / "rl_case.md").write_text(_md_table(rl))
        print(_md_table(rl))
        return
    if a.alpha_sweep:
        sweep = []
        for alpha in (1.0, 3.0, 5.0, 10.0, 30.0):
            for sc in ("paper", "moving_boundary"):
                for po in ("pd", "bang"):
                    r = safety_cell(sc, "dhi-cbf", po, iters, alpha1=alpha)
                    r["alpha"] = str(alpha)
                    sweep.append(r)
                    print(
                        alpha,
                        sc,
                        po,
                        r["viol_gt_1e-6"],
                        r["max_violation"],
                        r["fallback_steps"],
                        r["mean_gap_in_conflict"],
                        flush=True,
                    )
        (out / "alpha_sweep.md").write_text(_md_table(sweep))
        return
    if not a.no_safety:
        for sc in a.scenarios:
            for rd in a.filters:
                for po in a.policies:
                    r = safety_cell(sc, rd, po, iters)
                    rows.append(r)
                    print(
                        f"{sc:18s} {rd:16s} {po:7s} viol>1e-6={r['viol_gt_1e-6']:6d} "
                        f"viol>1e-4={r['viol_gt_1e-4']:6d} max={r['max_violation']:.2e} "
                        f"fb={r['fallback_steps']} corr_out={r['mean_corr_outside']:.4f} "
                        f"gap={r['mean_gap_in_conflict']:.4f} rmse_out={r['rmse_out_last']:.2e} "
                        f"b={r['b_hat_last']} a={r['decel_last']} ({r['wall_s']:.0f} s)",
                        flush=True,
                    )
        write_csv(out / "bench_filter.csv", rows)
    cost = [] if a.no_cost else cost_benchmark()
    if cost:
        write_csv(out / "bench_filter_cost.csv", cost, sorted(columns_of(cost)))
    import json

    (out / "meta.json").write_text(json.dumps(start_meta, indent=2) + "\n")
    md = ["# Safety-filter benchmark", "", f"iterations per cell: {iters}", ""]
    if rows:
        md += ["## Safety", "", _md_table(rows), ""]
    if cost:
        md += ["## Cost (medians in the same run)", "", _md_table(cost), ""]
    if a.figure:
        ride_figure(out / "filter_ride.png")
        md += ["![filter ride](filter_ride.png)", ""]
    (out / "bench_filter.md").write_text("\n".join(md))
    print("\n".join(md))


if __name__ == "__main__":
    main()
