"""Tracking against the best safe trajectory: what a learner behind the filter still gains.

Per scenario, agent and iteration this runs the agent behind the default filter
(``safety_filter.DHICBFSafetyFilter``) and reads two numbers off each iteration's record
(:func:`panda_ilc_env.best_safe.tracking_metrics`):

* ``rmse_outside_conflict`` (rad): the env's metric, error to the reference where the reference
  is inside the bounds; it includes the error no safe controller can avoid;
* ``rmse_to_best_safe`` (rad): error to the best safe trajectory under the torque box
  (PRIVILEGED / true model: computed from the MuJoCo model, for evaluation only).

It also writes each scenario's floor, ``best_safe_rmse_outside_conflict``: the first reading for
the best safe trajectory itself. Results: ``<out>/tracking_gap.json`` (provenance, floors, every
iteration) and ``<out>/tracking_gap.csv`` (one row per iteration).

The comparison grid's wall time is ``python -m scripts.grid_time``.

    python -m scripts.tracking_gap --out docs/benchmarks/tracking
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from scripts.tables import markdown_table, write_csv

__all__ = ["AGENT_NAMES", "SCENARIOS", "main", "run_scenario"]

SCENARIOS = ("paper", "two_sided", "moving_boundary")
"""``paper`` and two scenarios the agents were not tuned on."""

AGENT_NAMES = ("mfipc", "ilc", "pd")
"""MFIPC (default variant), P-type ILC, and PD (no learning: the reference of a flat line)."""


def run_scenario(
    scenario: str, agent_names: Sequence[str], iterations: int, seed: int = 0
) -> dict[str, Any]:
    """Run each agent (:func:`agents.registry.make_agent` names) behind the default filter on
    ``scenario``; both readings per iteration."""
    import gymnasium as gym

    import panda_ilc_env  # noqa: F401  (registers PandaILC-v0)
    import safety_filter
    from agents.base import run_iteration
    from agents.registry import make_agent
    from panda_ilc_env.best_safe import best_safe_for_env, tracking_metrics

    started = time.perf_counter()
    best = best_safe_for_env(gym.make("PandaILC-v0", scenario=scenario))
    solve_s = time.perf_counter() - started
    rows: list[dict[str, Any]] = []
    for name in agent_names:
        env = safety_filter.DHICBFSafetyFilter(gym.make("PandaILC-v0", scenario=scenario))
        agent = make_agent(name, env)
        for i in range(iterations):
            metrics = run_iteration(env, agent, seed=seed if i == 0 else None)
            record = env.unwrapped.memory.last()
            m = tracking_metrics(record, best)
            rows.append(
                {
                    "scenario": scenario,
                    "agent": name,
                    "iteration": i,
                    "rmse_outside_conflict": m["rmse_outside_conflict"],
                    "rmse_to_best_safe": m["rmse_to_best_safe"],
                    "violation_count": int(metrics["violation_count"]),
                    "max_violation": float(metrics["max_violation"]),
                }
            )
        env.close()
    return {
        "scenario": scenario,
        "best_safe": {
            "rmse_outside_conflict": best.rmse_outside_conflict,
            "rmse_to_reference": best.rmse_to_reference,
            "max_bound_violation": best.max_bound_violation,
            "max_torque_excess": best.max_torque_excess,
            "max_primal_residual": best.max_primal_residual,
            "max_dual_residual": best.max_dual_residual,
            "solver_iterations": list(best.iterations),
            "solve_seconds": solve_s,
            "plants": [vars(p) for p in best.plants],
        },
        "rows": rows,
    }


def _write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    # floats in 7 significant digits, the rest as they are (scripts.tables writes the file)
    write_csv(
        path, [{k: (f"{v:.6e}" if isinstance(v, float) else v) for k, v in r.items()} for r in rows]
    )


_LABELS = {"mfipc": "MFIPC", "ilc": "P-type ILC", "pd": "PD (no learning)"}


def summarise(out: Mapping[str, Any]) -> dict[str, Any]:
    """The table (per scenario and agent, iteration 0 → the last) and the values the prose
    quotes: the floors, where the learners end, and the paper scenario at iteration 9."""
    rows = out["rows"]

    def curve(sc: str, ag: str, col: str) -> list[float]:
        sel = sorted((r for r in rows if r["scenario"] == sc and r["agent"] == ag),
                     key=lambda r: r["iteration"])  # fmt: skip
        return [float(r[col]) for r in sel]

    def g(v: float) -> str:
        mant, exp = f"{v:.1e}".split("e")
        return f"{mant}e{int(exp)}"

    head = ["scenario", "agent", "RMSE outside the conflict",
            "RMSE to the best safe trajectory (privileged)", "violating samples"]  # fmt: skip
    body = []
    for sc, best in out["scenarios"].items():
        for ag in dict.fromkeys(r["agent"] for r in rows if r["scenario"] == sc):
            o, b = curve(sc, ag, "rmse_outside_conflict"), curve(sc, ag, "rmse_to_best_safe")
            n = sum(
                int(r["violation_count"]) for r in rows if r["scenario"] == sc and r["agent"] == ag
            )
            body.append([sc, _LABELS.get(ag, ag), f"{g(o[0])} → {g(o[-1])}",
                         f"{g(b[0])} → {g(b[-1])}", f"{n:,}"])  # fmt: skip
        floor = f"{g(best['rmse_outside_conflict'])} (the floor)"
        body.append([sc, "best safe trajectory itself", floor, "—", "—"])
    summary: dict[str, Any] = {"iterations": out["iterations"]}
    for sc in ("paper", "two_sided"):
        if sc not in out["scenarios"]:
            continue
        s = summary[sc] = {
            "floor": out["scenarios"][sc]["rmse_outside_conflict"],
            "mfipc": {"out_last": curve(sc, "mfipc", "rmse_outside_conflict")[-1]},
        }
        for ag in ("mfipc", "ilc") if sc == "paper" else ("mfipc", "ilc", "pd"):
            b = curve(sc, ag, "rmse_to_best_safe")
            s.setdefault(ag, {})["best_last"] = b[-1]
            if sc == "paper":
                s[ag]["best_it9"] = b[min(9, len(b) - 1)]
    return {"summary": summary, "tables": {"main": markdown_table(head, body)}}


def main(argv: Sequence[str] | None = None) -> int:
    """Command line."""
    from scripts.provenance import provenance, write_result

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="paper only, 3 iterations (~1 min)")
    p.add_argument("--iterations", type=int, default=20, help="iterations per agent (20)")
    p.add_argument("--scenarios", nargs="+", default=list(SCENARIOS))
    p.add_argument("--agents", nargs="+", default=list(AGENT_NAMES), choices=AGENT_NAMES)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("results/tracking"))
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    command = ["python", "-m", "scripts.tracking_gap", *(sys.argv[1:] if argv is None else argv)]
    started = time.perf_counter()
    prov = provenance(command)  # at the start: the code that runs, whatever lands meanwhile
    scenarios = ["paper"] if args.quick else args.scenarios
    iterations = 3 if args.quick else args.iterations
    per = []
    for sc in scenarios:
        res = run_scenario(sc, args.agents, iterations, args.seed)
        per.append(res)
        for r in res["rows"]:
            if r["iteration"] in (0, iterations - 1):
                print(
                    f"{sc:>16} {r['agent']:>6} it {r['iteration']:2d}  outside "
                    f"{r['rmse_outside_conflict']:.3e}  to best safe {r['rmse_to_best_safe']:.3e}"
                )
        print(
            f"{sc:>16} floor (best safe, outside conflict) "
            f"{res['best_safe']['rmse_outside_conflict']:.3e}",
            flush=True,
        )
    out = {
        "label": "rmse_to_best_safe and the floors use the PRIVILEGED true model (evaluation only)",
        "filter": "safety_filter.DHICBFSafetyFilter (default options)",
        "iterations": iterations,
        "seed": args.seed,
        "wall_seconds": time.perf_counter() - started,
        "scenarios": {r["scenario"]: r["best_safe"] for r in per},
        "rows": [row for r in per for row in r["rows"]],
    }
    write_result(args.out / "tracking_gap.json", "tracking", prov=prov,
                 module="scripts.tracking_gap", **summarise(out), **out)  # fmt: skip
    _write_csv(args.out / "tracking_gap.csv", out["rows"])
    print(f"results: {args.out / 'tracking_gap.json'}, {args.out / 'tracking_gap.csv'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
