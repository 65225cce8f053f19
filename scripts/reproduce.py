"""``panda-ilc reproduce``: the paper's Fig. 3, its claims judged, and the learning curves.

Runs the methods of :data:`ROLES` for ``--iterations`` ILC iterations of the default task, as
resumable cells of :mod:`scripts.sweep` (cells of older code are deleted): this project's method
(MFIPC behind the default DHI-CBF filter), the paper's method as printed (the paper-literal
MFIPC behind the DHI-CBF time reading), and their comparators: IL-CBF with each learner (the
paper's comparator, which does not keep the bound here), the default filter on the true state
and gain (``oracle``, privileged) and P-type ILC behind the same filter. Writes to ``--out``:

* ``fig3a_trajectory.png`` / ``.csv``, ``fig3b_torque.png`` / ``.csv``: the paper's Fig. 3
  pair (this project's method and IL-CBF) at the last iteration;
* ``fig3c_execution_time.png`` / ``.npz``: agent + filter wall time per control cycle over the
  last iteration, with the bare env step timed in the same steps;
* ``learning_curve.png`` / ``.csv``: RMSE and violations per iteration of every method;
* ``claims.json``: the result file, with every method's numbers and each claim's verdicts
  (rule, value, threshold, comparator), computed here (:func:`judge`).
"""

from __future__ import annotations

import argparse
import functools
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agents.registry import available, get
from panda_ilc_env import METRIC_KEYS, SCENARIOS
from scripts import plotting
from scripts.arguments import name_of
from scripts.cell import RMSE_TARGET, build_configs, run_cell
from scripts.provenance import code_fingerprint, provenance, verdict, write_result
from scripts.sweep import ARRAYS_KEY, prune, run_sweep
from scripts.tables import markdown_table, write_csv

__all__ = ["COMPARATORS", "ROLES", "add_arguments", "conflict_claims", "judge", "main"]

PAPER_CYCLE_BUDGET_US = 500.0
"""The paper: "the average calculation time for each control cycle does not exceed 0.5 ms"."""
TRACKING_MARGIN = 0.02
""""Smaller tracking error" holds when the RMSE outside the conflict is at least this fraction
below the comparator's (closer is a tie, which the claim does not win)."""

ROLES: dict[str, tuple[str, str, str]] = {
    "project": ("mfipc", "dhi-cbf", "this project's method: MFIPC + DHI-CBF"),
    "paper": ("mfipc-paper", "dhi-cbf-time", "the paper's method as printed"),
    "ilcbf": ("mfipc", "il-cbf", "IL-CBF + MFIPC"),
    "ilcbf_paper": ("mfipc-paper", "il-cbf", "IL-CBF + paper-literal MFIPC"),
    "oracle": ("mfipc", "oracle", "MFIPC + the oracle filter (privileged)"),
    "ilc": ("ilc", "dhi-cbf", "P-type ILC + DHI-CBF"),
}
"""role: (agent, filter of :mod:`agents.registry`, label)."""
COMPARATORS: dict[str, tuple[str, ...]] = {
    "project": ("ilcbf", "oracle", "ilc"),
    "paper": ("ilcbf_paper", "oracle", "ilc"),
}
"""What each judged method is compared with: IL-CBF (the paper's comparator, with the same
learner) and the two that keep the bound, the oracle and P-type ILC behind the same filter."""
FIGURE_ROLES = ("project", "ilcbf")
"""The pair of the paper's Fig. 3."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The ``reproduce`` command's options."""
    p.add_argument("--quick", action="store_true", help="5 iterations (about a minute)")
    p.add_argument("--iterations", type=int, default=None, help="ILC iterations (default 50)")
    p.add_argument(
        "--roles",
        nargs="+",
        type=name_of("role", ROLES),
        default=None,
        metavar="ROLE",
        help=f"the methods to run ({', '.join(ROLES)}; default: all; --quick: project and ilcbf)",
    )
    p.add_argument(
        "--method",
        action="append",
        default=[],
        metavar="ROLE=AGENT/FILTER",
        help="run another agent/filter of `panda-ilc list` in a role",
    )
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


def _methods(args: argparse.Namespace) -> dict[str, tuple[str, str, str]]:
    roles = dict(ROLES)
    for item in args.method:
        role, _, pair = item.partition("=")
        agent, _, filt = pair.partition("/")
        if role not in ROLES or not agent or not filt:
            raise SystemExit(f"--method takes ROLE=AGENT/FILTER with ROLE one of "
                             f"{', '.join(ROLES)}; got {item!r}")  # fmt: skip
        roles[role] = (agent, filt, f"{filt} + {agent}")
    chosen = args.roles or (list(FIGURE_ROLES) if args.quick else list(ROLES))
    out = {}
    for role in chosen:
        agent, filt, _ = roles[role]
        ok_a, why_a = available(get("agent", agent))  # get raises listing the valid names
        ok_f, why_f = available(get("filter", filt))
        if ok_a and ok_f:
            out[role] = roles[role]
        else:
            print(f"skipped {role} ({agent} + {filt}): not available: {why_a or why_f}")
    return out


def main(args: argparse.Namespace) -> int:
    """Run the methods, write the figures, their data and the result file; print the tables."""
    iterations = args.iterations or (5 if args.quick else 50)
    out: Path = args.out
    prov = provenance(["panda-ilc", *getattr(args, "argv", ["reproduce"])])
    methods = _methods(args)
    if not methods:
        print("nothing to run: none of the requested agent/filter pairs is available")
        return 1
    code = code_fingerprint()
    configs = {
        role: build_configs([agent], [filt], [args.scenario], [args.seed], iterations,
                            duration=args.duration, trajectory=True, code=code)[0]
        for role, (agent, filt, _) in methods.items()
    }  # fmt: skip
    summary = run_sweep(
        functools.partial(run_cell, show_progress=not args.no_progress and args.workers == 1),
        list(configs.values()),
        out / "cells",
        workers=args.workers,
        force=args.force,
        need_arrays=True,
        show_progress=not args.no_progress,
    )
    prune(out / "cells", lambda c: c.get("code") == code)
    by_key = {(o.config["agent"], o.config["filter"]): o for o in summary.outcomes}
    runs: dict[str, dict[str, Any]] = {}
    for role, cfg in configs.items():
        o = by_key[(cfg["agent"], cfg["filter"])]
        if o.status in ("ok", "cached"):
            runs[role] = o.result
        else:
            print(f"{role}: {o.status}: {o.message}\n{o.traceback.rstrip()}")
    if not runs:
        return 1
    measured = {role: _measure(r, args.tolerance) for role, r in runs.items()}
    _figures(out, args, {methods[k][2]: r for k, r in runs.items()}, iterations)
    labels = {role: methods[role][2] for role in runs}
    verdicts = judge(measured)
    tables = {"methods": methods_table(measured, labels, iterations),
              "verdicts": verdicts_table(verdicts, measured, labels)}  # fmt: skip
    write_result(
        out / "claims.json", "claims", prov=prov, module="scripts.reproduce",
        summary={"iterations": iterations}, verdicts=verdicts, tables=tables,
        scenario=args.scenario, tolerance_rad=args.tolerance,
        methods={role: {"agent": methods[role][0], "filter": methods[role][1],
                        "label": labels[role], **measured[role]} for role in runs},
    )  # fmt: skip
    print(f"\n{tables['methods']}\n\n{tables['verdicts']}\n\n({summary.describe()}; in {out}/)")
    if summary.errors:
        print(f"{len(summary.errors)} run(s) FAILED: the figures show only the others")
        return 1
    return 0


def _measure(run: Mapping[str, Any], tolerance: float) -> dict[str, Any]:
    """One method's numbers: the conflict claims of its last iteration, its whole-run summary
    and its time per cycle (agent + filter, the bare env step subtracted)."""
    a = run[ARRAYS_KEY]
    c = conflict_claims(a, run["conflict_windows"], run["iterations"][-1], tolerance=tolerance,
                        violation_tolerance=run["violation_tolerance"])  # fmt: skip
    cyc = _cycle_us(a)
    bare = float(np.median(a["bare_step_ns"])) / 1e3
    c.update(
        all_iterations=run["summary"],
        curve=[{k: m.get(k) for k in METRIC_KEYS} for m in run["iterations"]],
        cycle_us_median=float(np.median(cyc)),
        cycle_us_p99=float(np.percentile(cyc, 99)),
        cycle_over_bare_step_median=float(np.median(cyc)) / bare,
        bare_env_step_us_median=bare,
    )
    return c


def _recovery(m: Mapping[str, Any]) -> float:
    """Seconds back within the tolerance after the first conflict (inf: never)."""
    t = m["recovery"][0]["recovery_time_s"] if m["recovery"] else None
    return math.inf if t is None else float(t)


def judge(measured: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """The paper's claims as verdicts (:func:`scripts.provenance.verdict`) for each judged
    method present (:data:`COMPARATORS`), against each of its comparators that ran.

    Not judged: "torque within ±0.7 N·m", which the QP and the env clip, so it cannot fail.
    A recovery is compared only between two methods that both keep the bound in the conflict
    (otherwise there is no bound to leave): "not measurable", for the method and for IL-CBF.
    """
    out: dict[str, dict[str, Any]] = {}
    for role, comps in COMPARATORS.items():
        if role not in measured:
            continue
        m = measured[role]
        n = m["all_iterations"]["violation_count"]
        out[f"safety.{role}"] = verdict(
            n == 0, "samples past a bound (> the env's 1e-6 rad) over all iterations", n, 0
        )
        cyc = m["cycle_us_median"]
        out[f"cycle.{role}"] = verdict(
            cyc <= PAPER_CYCLE_BUDGET_US, "median agent + filter time per cycle (µs)", cyc,
            PAPER_CYCLE_BUDGET_US,
        )  # fmt: skip
        for c in comps:
            if c not in measured:
                continue
            k = measured[c]
            du, du_c = (
                m.get("torque_increment_rms_in_conflict"),
                k.get("torque_increment_rms_in_conflict"),
            )
            out[f"riding.{role}.{c}"] = verdict(
                m["violations_in_conflict"] == 0 and du is not None and du_c is not None
                and du <= du_c,
                "no sample past the bound in the conflict, and an RMS torque increment there "
                "(N·m/step) no larger than the comparator's", du, du_c, c,
            )  # fmt: skip
            kept = m["violations_in_conflict"] == 0 and k["violations_in_conflict"] == 0
            out[f"recovery.{role}.{c}"] = verdict(
                _recovery(m) < _recovery(k),
                "seconds back within the tolerance after the conflict, below the comparator's "
                "(measurable when both keep the bound in the conflict)",
                m["recovery"][0]["recovery_time_s"] if m["recovery"] else None,
                k["recovery"][0]["recovery_time_s"] if k["recovery"] else None, c,
                measurable=kept,
            )  # fmt: skip
            r, r_c = m["rmse_outside_conflict_rad"], k["rmse_outside_conflict_rad"]
            out[f"tracking.{role}.{c}"] = verdict(
                r <= (1.0 - TRACKING_MARGIN) * r_c,
                f"RMSE outside the conflict at the last iteration (rad), at least "
                f"{TRACKING_MARGIN:.0%} below the comparator's", r,
                (1.0 - TRACKING_MARGIN) * r_c, c,
            )  # fmt: skip
    return out


def _g(x: Any, fmt: str = ".2e") -> str:
    return "never" if x is None else format(x, fmt)


def methods_table(
    measured: Mapping[str, Mapping[str, Any]], labels: Mapping[str, str], iterations: int
) -> str:
    """Safety, tracking and cost of every method that ran, side by side."""
    head = ["method", f"samples past the bound, {iterations} iterations", "largest violation (rad)",
            "RMSE outside the conflict, last iteration (rad)",
            "back within 1e-3 rad after the conflict (s)",
            "agent + filter per cycle, median (µs)"]  # fmt: skip
    rows = []
    for role, m in measured.items():
        s = m["all_iterations"]
        back = m["recovery"][0]["recovery_time_s"] if m["recovery"] else None
        rows.append([labels[role], f"{s['violation_count']:,}", _g(s["max_violation"]),
                     _g(m["rmse_outside_conflict_rad"]), _g(back, ".3f"),
                     f"{m['cycle_us_median']:.1f}"])  # fmt: skip
    return markdown_table(head, rows)


_CLAIMS = (
    ("safety", "safety kept during the conflict"),
    ("riding", "smooth riding of the bound"),
    ("recovery", "faster recovery"),
    ("tracking", "smaller tracking error"),
    ("cycle", "≤ 0.5 ms per control cycle"),
)


def verdicts_table(
    verdicts: Mapping[str, Mapping[str, Any]],
    measured: Mapping[str, Mapping[str, Any]],
    labels: Mapping[str, str],
) -> str:
    """One row per claim, one column per judged method: each verdict with its comparator."""
    judged = [r for r in COMPARATORS if r in measured]
    head = ["the paper claims", *(f"{labels[r]} (`{r}`)" for r in judged)]
    rows = []
    for claim, text in _CLAIMS:
        cells = []
        for role in judged:
            if f"{claim}.{role}" in verdicts:
                v = verdicts[f"{claim}.{role}"]
                cells.append(
                    f"**{v['verdict']}** ({_num(v['value'])}; threshold {_num(v['threshold'])})"
                )
                continue
            parts = []
            for c in COMPARATORS[role]:
                v = verdicts.get(f"{claim}.{role}.{c}")
                if v is not None:
                    parts.append(f"vs {labels[c]}: **{v['verdict']}** ({_num(v['value'])} against "
                                 f"{_num(v['threshold'])})")  # fmt: skip
            cells.append("; ".join(parts))
        rows.append([text, *cells])
    return markdown_table(head, rows)


def _num(x: Any) -> str:
    if x is None:
        return "never"
    if isinstance(x, int):
        return f"{x:,}"
    return f"{x:.3g}" if abs(x) >= 1e-2 or x == 0 else f"{x:.2e}"


def _figures(out: Path, args: argparse.Namespace, runs: Mapping[str, Any], iterations: int) -> None:
    """Fig. 3(a)-(c) of the paper's pair, their data, and every method's learning curve."""
    fig = {k: r for k, r in runs.items() if k in (ROLES[x][2] for x in FIGURE_ROLES)} or runs
    arrays = {name: r[ARRAYS_KEY] for name, r in fig.items()}
    first = next(iter(arrays.values()))
    t = np.asarray(first["time"])
    n_joints = np.asarray(first["reference"]).shape[1]
    plotting.plot_trajectory(
        out / "fig3a_trajectory.png", t, first["reference"], first["upper"], first["lower"],
        first["conflict"], {k: a["output"] for k, a in arrays.items()},
        title=f"Fig. 3(a): scenario {args.scenario!r}, iteration {iterations}",
    )  # fmt: skip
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
    plotting.plot_torque(out / "fig3b_torque.png", t, {k: a["input"] for k, a in arrays.items()},
                         limit)  # fmt: skip
    cols = {"time_s": t[:-1]}
    for k, a in arrays.items():
        for j in range(n_joints):
            cols[f"u[{k}]" + (f"_j{j}" if n_joints > 1 else "")] = a["input"][:, j]
    _csv(out / "fig3b_torque.csv", cols)
    cycles = {k: _cycle_us(a) for k, a in arrays.items()}
    bare = float(np.median(np.concatenate([a["bare_step_ns"] for a in arrays.values()]))) / 1e3
    from scripts.provenance import machine_description

    plotting.plot_execution_time(
        out / "fig3c_execution_time.png", t, cycles, bare,
        bare_by_method={k: float(np.median(a["bare_step_ns"])) / 1e3 for k, a in arrays.items()},
        machine=machine_description(), budget_us=PAPER_CYCLE_BUDGET_US,
    )  # fmt: skip
    np.savez_compressed(
        out / "fig3c_execution_time.npz",
        **{f"cycle_us[{k}]": v for k, v in cycles.items()},  # type: ignore[arg-type]
        **{f"act_us[{k}]": a["act_ns"] / 1e3 for k, a in arrays.items()},
        **{f"bare_step_us[{k}]": a["bare_step_ns"] / 1e3 for k, a in arrays.items()},
    )
    plotting.plot_learning_curve(out / "learning_curve.png",
                                 {k: r["iterations"] for k, r in runs.items()})  # fmt: skip
    curve = [
        {"method": k, "iteration": i, **{c: m.get(c) for c in METRIC_KEYS}}
        for k, r in runs.items()
        for i, m in enumerate(r["iterations"], start=1)
    ]
    write_csv(out / "learning_curve.csv", curve, ["method", "iteration", *METRIC_KEYS])
