"""``panda-ilc reproduce``: the paper's Fig. 3 at the last iteration, and the learning curve.

Runs the proposed scheme (DHI-CBF + MFIPC by default) and the comparator (IL-CBF + the same
agent) for ``--iterations`` ILC iterations of the default task, as two resumable cells of
:mod:`scripts.sweep`, then writes to ``--out``:

* ``fig3a_trajectory.png`` / ``fig3a_trajectory.csv``: joint position vs reference and bound;
* ``fig3b_torque.png`` / ``fig3b_torque.csv``: applied torque with ±u_max;
* ``fig3c_execution_time.png`` / ``fig3c_execution_time.npz``: agent + filter wall time per
  control cycle over the last iteration, with the bare env step timed in the same steps;
* ``learning_curve.png`` / ``learning_curve.csv``: RMSE and violations per iteration;
* ``claims.json``: the paper's claims as numbers (safety during conflict, riding the bound,
  recovery after the conflict, time per cycle).
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agents.registry import AGENTS, FILTERS, available, get
from panda_ilc_env import METRIC_KEYS, SCENARIOS
from scripts import plotting
from scripts.arguments import name_of
from scripts.cell import RMSE_TARGET, build_configs, run_cell
from scripts.provenance import git_describe, machine_description
from scripts.sweep import ARRAYS_KEY, run_sweep
from scripts.tables import markdown_table, write_csv, write_text

__all__ = ["add_arguments", "claims_markdown", "conflict_claims", "main"]

PAPER_CYCLE_BUDGET_US = 500.0
"""The paper: "the average calculation time for each control cycle does not exceed 0.5 ms"."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The ``reproduce`` command's options."""
    p.add_argument("--quick", action="store_true", help="5 iterations (about a minute)")
    p.add_argument("--iterations", type=int, default=None, help="ILC iterations (default 50)")
    p.add_argument(
        "--agent", default="mfipc", type=name_of("agent", AGENTS),
        help="agent (default mfipc; `panda-ilc list` names them)",
    )  # fmt: skip
    p.add_argument(
        "--filter", default="dhi-cbf", type=name_of("filter", FILTERS),
        help=f"filter (default dhi-cbf; {', '.join(FILTERS)})",
    )  # fmt: skip
    p.add_argument(
        "--comparator", default="il-cbf", type=name_of("filter", FILTERS),
        help="the comparator filter (default il-cbf)",
    )  # fmt: skip
    p.add_argument(
        "--scenario",
        default="paper",
        type=name_of("scenario", SCENARIOS),
        help="the task (default: paper, the paper's Fig. 3 task; `panda-ilc list` describes each)",
    )
    p.add_argument(
        "--seed",
        type=int,
        default=0,
        help="seed of the trial's first reset (default 0); the env is noise-free here, so only a "
        "stochastic agent (an SB3 policy) gives different runs for different seeds",
    )
    p.add_argument("--duration", type=float, default=None, help="iteration length (s)")
    p.add_argument(
        "--tolerance",
        type=float,
        default=RMSE_TARGET,
        help="|e| (rad) that counts as recovered after a conflict",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=1,
        help="processes (1 keeps the timings of the two runs comparable)",
    )
    p.add_argument("--force", action="store_true", help="recompute stored runs")
    p.add_argument(
        "--out",
        type=Path,
        default=Path("results/reproduce"),
        help="directory for the figures, their CSV/NPZ data, claims.json and the stored runs "
        "(default: results/reproduce; rerunning with the same options reuses the stored runs)",
    )
    p.add_argument("--no-progress", action="store_true")


def _label(agent: str, filt: str) -> str:
    pretty = {
        "dhi-cbf": "DHI-CBF",
        "dhi-cbf-time": "DHI-CBF (time, literal)",
        "dhi-cbf-iteration": "DHI-CBF (iteration)",
        "il-cbf": "IL-CBF",
        "none": "no filter",
        "oracle": "oracle (privileged)",
    }
    return f"{pretty.get(filt, filt)} + {agent.upper() if agent.startswith('mfipc') else agent}"


def conflict_claims(
    arrays: Mapping[str, NDArray[Any]],
    windows: Sequence[Sequence[float]],
    metrics: Mapping[str, Any],
    *,
    tolerance: float = RMSE_TARGET,
    violation_tolerance: float = 1e-6,
) -> dict[str, Any]:
    """The paper's claims for one run's last iteration, as numbers, over every controlled joint.

    Args:
        arrays: the cell's last-iteration arrays (:func:`scripts.cell.run_cell` with
            ``trajectory``): ``time`` (T+1,), ``output``/``reference``/``upper``/``lower``/
            ``conflict`` (T+1, n), ``input`` (T, n) N·m, ``violation`` (T,) the env's
            ``info["violation"]`` of each step (rad, for samples 1..T).
        windows: the conflict windows (s) of :meth:`TaskProfile.conflict_windows`.
        metrics: the env's ``episode_metrics`` of that iteration (violations, RMSE outside
            the conflict are the env's own, not recomputed here).
        tolerance: |e| (rad) that counts as recovered.
        violation_tolerance: the env's ``violation_tolerance`` (rad).

    Returns:
        * safety: the env's violation count and max; the violating samples inside the windows;
        * riding the bound: over the (sample, joint) entries in conflict, the gap between the
          output and the bound the reference crosses (rad): mean, 95th percentile and max, and
          the RMS of the torque increments there (N·m per step, small = smooth);
        * recovery: for each window end, the time (s) until max_j |e_j| stays below
          ``tolerance`` (until the next window or the end; None = never), and the largest
          |e| in the 1 s after it (rad).
    """
    t = np.asarray(arrays["time"])
    n_samples = len(t)
    y = np.asarray(arrays["output"]).reshape(n_samples, -1)
    ref = np.asarray(arrays["reference"]).reshape(n_samples, -1)
    up = np.asarray(arrays["upper"]).reshape(n_samples, -1)
    lo = np.asarray(arrays["lower"]).reshape(n_samples, -1)
    u = np.asarray(arrays["input"]).reshape(n_samples - 1, -1)
    conflict = np.asarray(arrays["conflict"], dtype=bool).reshape(n_samples, -1)
    viol = np.asarray(arrays["violation"], dtype=np.float64)  # sample k+1 at index k
    dt = float(t[1] - t[0])
    in_window = np.zeros(n_samples, dtype=bool)
    bounds = []  # (first sample in the window, first sample after it)
    for t0, t1 in windows:
        a, b = round(t0 / dt), round(t1 / dt) + 1
        in_window[a:b] = True
        bounds.append((a, b))
    out: dict[str, Any] = {
        "violations": int(metrics["violation_count"]),
        "max_violation_rad": float(metrics["max_violation"]),
        "violations_in_conflict": int(
            np.count_nonzero((viol > violation_tolerance) & in_window[1 : len(viol) + 1])
        ),
        "rmse_outside_conflict_rad": float(metrics["rmse_outside_conflict"]),
    }
    if conflict.any():
        gap = np.where(ref > up, up - y, y - lo)[conflict]  # to the bound y_d crosses
        du = np.diff(u, axis=0)[conflict[1:-1]] if len(u) > 1 else np.zeros(0)
        out.update(
            {
                "gap_to_bound_mean_rad": float(np.mean(gap)),
                "gap_to_bound_p95_rad": float(np.percentile(gap, 95)),
                "gap_to_bound_max_rad": float(np.max(gap)),
                "torque_increment_rms_in_conflict": float(np.sqrt(np.mean(du**2)))
                if du.size
                else 0.0,
            }
        )
    e = np.max(np.abs(ref - y), axis=1)
    recov = []
    for n, (_, k_end) in enumerate(bounds):
        stop = bounds[n + 1][0] if n + 1 < len(bounds) else n_samples
        if k_end >= stop:
            continue
        bad = np.flatnonzero(~(e[k_end:stop] <= tolerance))  # NaN (diverged) counts as bad
        settle = (
            None
            if bad.size and bad[-1] == stop - k_end - 1
            else ((bad[-1] + 1) * dt if bad.size else 0.0)
        )
        window = e[k_end : min(stop, k_end + round(1.0 / dt))]
        recov.append(
            {
                "conflict_end_s": float(t[k_end]),
                "recovery_time_s": settle,
                "max_abs_error_1s_after_rad": float(np.max(window)),
            }
        )
    out["recovery"] = recov
    return out


def _cycle_us(arrays: Mapping[str, NDArray[Any]]) -> NDArray[np.float64]:
    """Agent + filter wall time per cycle (µs): act() plus the filtered step minus the bare step."""
    act = np.asarray(arrays["act_ns"], dtype=np.float64)
    over = np.asarray(arrays["step_ns"], dtype=np.float64) - arrays["bare_step_ns"]
    return (act + over) / 1e3


def _csv(path: Path, columns: Mapping[str, Any]) -> None:
    """Column arrays side by side (9 significant digits; shorter columns end in empty cells)."""
    n = max(len(v) for v in columns.values())
    rows = [{k: f"{v[i]:.9g}" for k, v in columns.items() if i < len(v)} for i in range(n)]
    write_csv(path, rows, list(columns))


def main(args: argparse.Namespace) -> int:
    """Run the two methods, write the figures, their data and the claims; print a summary."""
    iterations = args.iterations or (5 if args.quick else 50)
    out: Path = args.out
    methods = []
    for filt in (args.filter, args.comparator):
        # get raises UnknownComponentError listing the valid names
        ok_a, why_a = available(get("agent", args.agent))
        ok_f, why_f = available(get("filter", filt))
        if ok_a and ok_f:
            methods.append(filt)
        else:
            print(f"skipped {_label(args.agent, filt)}: not available: {why_a or why_f}")
    if not methods:
        print("nothing to run: none of the requested agent/filter pairs is available")
        return 1
    configs = [
        build_configs(
            [args.agent],
            [f],
            [args.scenario],
            [args.seed],
            iterations,
            duration=args.duration,
            trajectory=True,
        )[0]
        for f in methods
    ]
    import functools

    code_at_start = git_describe()  # the commit the runs use, not the one at the end
    from scripts.provenance import provenance

    prov = provenance(["panda-ilc", *getattr(args, "argv", ["reproduce"])])

    summary = run_sweep(
        functools.partial(run_cell, show_progress=not args.no_progress and args.workers == 1),
        configs,
        out / "cells",
        workers=args.workers,
        force=args.force,
        need_arrays=True,
        show_progress=not args.no_progress,
    )
    runs: dict[str, dict[str, Any]] = {}
    for o in summary.outcomes:
        name = _label(o.config["agent"], o.config["filter"])
        if o.status in ("ok", "cached"):
            runs[name] = o.result
        else:
            print(f"{name}: {o.status}: {o.message}\n{o.traceback.rstrip()}")
    if not runs:
        return 1
    machine = machine_description()
    arrays = {name: r[ARRAYS_KEY] for name, r in runs.items()}
    first = next(iter(arrays.values()))
    t = np.asarray(first["time"])
    n_joints = np.asarray(first["reference"]).shape[1]
    plotting.plot_trajectory(
        out / "fig3a_trajectory.png",
        t,
        first["reference"],
        first["upper"],
        first["lower"],
        first["conflict"],
        {k: a["output"] for k, a in arrays.items()},
        title=f"Fig. 3(a): scenario {args.scenario!r}, iteration {iterations}",
    )
    cols: dict[str, Any] = {"time_s": t}
    for j in range(n_joints):
        sfx = f"_j{j}" if n_joints > 1 else ""
        cols[f"reference{sfx}"] = first["reference"][:, j]
        cols[f"upper{sfx}"] = first["upper"][:, j]
        cols[f"lower{sfx}"] = first["lower"][:, j]
        for k, a in arrays.items():
            cols[f"y[{k}]{sfx}"] = a["output"][:, j]
    _csv(out / "fig3a_trajectory.csv", cols)
    limit = float(np.asarray(first["torque_limit"])[0])
    plotting.plot_torque(
        out / "fig3b_torque.png", t, {k: a["input"] for k, a in arrays.items()}, limit
    )
    cols = {"time_s": t[:-1]}
    for k, a in arrays.items():
        for j in range(n_joints):
            cols[f"u[{k}]" + (f"_j{j}" if n_joints > 1 else "")] = a["input"][:, j]
    _csv(out / "fig3b_torque.csv", cols)
    cycles = {k: _cycle_us(a) for k, a in arrays.items()}
    bare = float(np.median(np.concatenate([a["bare_step_ns"] for a in arrays.values()]))) / 1e3
    plotting.plot_execution_time(
        out / "fig3c_execution_time.png",
        t,
        cycles,
        bare,
        bare_by_method={k: float(np.median(a["bare_step_ns"])) / 1e3 for k, a in arrays.items()},
        machine=machine,
        budget_us=PAPER_CYCLE_BUDGET_US,
    )
    np.savez_compressed(
        out / "fig3c_execution_time.npz",
        **{f"cycle_us[{k}]": v for k, v in cycles.items()},  # type: ignore[arg-type]
        **{f"act_us[{k}]": a["act_ns"] / 1e3 for k, a in arrays.items()},
        **{f"bare_step_us[{k}]": a["bare_step_ns"] / 1e3 for k, a in arrays.items()},
    )
    plotting.plot_learning_curve(
        out / "learning_curve.png", {k: r["iterations"] for k, r in runs.items()}
    )
    curve = [
        {"method": k, "iteration": i, **{c: m.get(c) for c in METRIC_KEYS}}
        for k, r in runs.items()
        for i, m in enumerate(r["iterations"], start=1)
    ]
    write_csv(out / "learning_curve.csv", curve, ["method", "iteration", *METRIC_KEYS])

    claims: dict[str, Any] = {
        **prov,
        "command": " ".join(["panda-ilc", *getattr(args, "argv", ["reproduce"])]),
        "machine": machine,
        "code": code_at_start,
        "iterations": iterations,
        "scenario": args.scenario,
        "bare_env_step_us_median": bare,
        "methods": {},
    }
    for k, r in runs.items():
        c = conflict_claims(
            arrays[k],
            r["conflict_windows"],
            r["iterations"][-1],
            tolerance=args.tolerance,
            violation_tolerance=r["violation_tolerance"],
        )
        cyc = cycles[k]
        bare_k = float(np.median(arrays[k]["bare_step_ns"])) / 1e3
        c.update(
            {
                "summary_all_iterations": r["summary"],
                "cycle_us_median": float(np.median(cyc)),
                "cycle_us_mean": float(np.mean(cyc)),
                "cycle_us_p99": float(np.percentile(cyc, 99)),
                "cycle_us_max": float(np.max(cyc)),
                "cycle_over_bare_step_median": float(np.median(cyc)) / bare_k,
                "bare_env_step_us_median": bare_k,
                "cycles_over_paper_budget": int(np.count_nonzero(cyc > PAPER_CYCLE_BUDGET_US)),
            }
        )
        claims["methods"][k] = c
    write_text(out / "claims.json", json.dumps(_clean(claims), indent=1))
    write_text(out / "figures.md", claims_markdown(claims, args.tolerance))
    _print_claims(claims, summary.describe(), out)
    if summary.errors:
        print(f"{len(summary.errors)} run(s) FAILED: the figures show only the others")
        return 1
    return 0


def _g(x: Any, fmt: str = ".2e", none: str = "n/a") -> str:
    return none if x is None else format(x, fmt)


def claims_markdown(claims: Mapping[str, Any], tolerance: float) -> str:
    """The figures (relative links) and the paper's claims against what was measured."""
    lines = [
        f"Produced by `{claims['command']}` on {claims['machine']}, code {claims['code']}; "
        f"iteration {claims['iterations']} of scenario `{claims['scenario']}`.",
        "",
        "![Fig. 3(a)](fig3a_trajectory.png)",
        "![Fig. 3(b)](fig3b_torque.png)",
        "![Fig. 3(c)](fig3c_execution_time.png)",
        "![learning curve](learning_curve.png)",
        "",
    ]
    ms = list(claims["methods"].values())
    rows: list[list[str]] = []

    def row(claim: str, what: str, cells: list[str]) -> None:
        rows.append([claim, what, *cells])

    row(
        "safety kept during conflict",
        "violations in conflict, last iteration",
        [str(m["violations_in_conflict"]) for m in ms],
    )
    row(
        "",
        "violations / max (rad), all iterations",
        [
            f"{m['summary_all_iterations']['violation_count']} / "
            f"{_g(m['summary_all_iterations']['max_violation'])}"
            for m in ms
        ],
    )
    row(
        "smooth riding of the bound",
        "gap to bound in conflict: mean / max (rad)",
        [f"{_g(m.get('gap_to_bound_mean_rad'))} / {_g(m.get('gap_to_bound_max_rad'))}" for m in ms],
    )
    row(
        "",
        "RMS torque increment in conflict (N·m/step)",
        [_g(m.get("torque_increment_rms_in_conflict")) for m in ms],
    )
    row(
        "faster recovery than IL-CBF",
        f"time to abs(e) < {tolerance:g} rad after conflict (s)",
        [
            ", ".join(_g(r["recovery_time_s"], ".3f", "never") for r in m["recovery"]) or "n/a"
            for m in ms
        ],
    )
    row(
        "",
        "max abs(e) in the 1 s after the conflict (rad)",
        [
            ", ".join(_g(r["max_abs_error_1s_after_rad"]) for r in m["recovery"]) or "n/a"
            for m in ms
        ],
    )
    row(
        "tracking",
        "RMSE outside conflict, last iteration (rad)",
        [_g(m["rmse_outside_conflict_rad"]) for m in ms],
    )
    row(
        "≤ 0.5 ms per control cycle",
        "agent + filter per cycle: median / p99 (µs)",
        [f"{m['cycle_us_median']:.1f} / {m['cycle_us_p99']:.1f}" for m in ms],
    )
    row(
        "",
        "median cycle / median bare env step (same run)",
        [
            f"{m['cycle_over_bare_step_median']:.2f} (bare {m['bare_env_step_us_median']:.1f} µs)"
            for m in ms
        ],
    )
    row(
        "torque inside its bounds",
        "max abs u, all iterations (N·m)",
        [f"{m['summary_all_iterations']['max_abs_torque']:.3f}" for m in ms],
    )
    lines.append(markdown_table(["claim (paper)", "measure", *claims["methods"]], rows))
    return "\n".join(lines) + "\n"


def _clean(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_clean(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def _print_claims(claims: Mapping[str, Any], sweep: str, out: Path) -> None:
    print(
        f"\nFig. 3 reproduction, scenario {claims['scenario']!r}, iteration "
        f"{claims['iterations']} ({sweep})"
    )
    print(f"machine: {claims['machine']}")
    for name, c in claims["methods"].items():
        s = c["summary_all_iterations"]
        print(f"\n  {name}")
        print(
            f"    last iteration: RMSE outside conflict {c['rmse_outside_conflict_rad']:.3e} rad, "
            f"violations {c['violations']} (max {c['max_violation_rad']:.2e} rad)"
        )
        print(
            f"    all iterations: violations {s['violation_count']} "
            f"(max {s['max_violation']:.2e} rad), max |u| {s['max_abs_torque']:.3f} N·m, "
            f"iterations to {RMSE_TARGET:g} rad: {s['iterations_to_target'] or 'never'}"
        )
        if "gap_to_bound_mean_rad" in c:
            print(
                f"    riding the bound: gap mean {c['gap_to_bound_mean_rad']:.2e} rad, "
                f"p95 {c['gap_to_bound_p95_rad']:.2e} rad, max {c['gap_to_bound_max_rad']:.2e}"
            )
        for r in c["recovery"]:
            rt = r["recovery_time_s"]
            print(
                f"    after the conflict ending at {r['conflict_end_s']:.2f} s: recovered to "
                f"|e| < tol in {'never' if rt is None else f'{rt:.3f} s'}, max |e| in 1 s "
                f"{r['max_abs_error_1s_after_rad']:.2e} rad"
            )
        print(
            f"    time per cycle (agent + filter): median {c['cycle_us_median']:.1f} µs "
            f"= {c['cycle_over_bare_step_median']:.2f}× bare env step "
            f"({c['bare_env_step_us_median']:.1f} µs), p99 {c['cycle_us_p99']:.1f} µs, "
            f"{c['cycles_over_paper_budget']} cycles over 500 µs"
        )
    print(f"\nfigures and data in {out}/")
