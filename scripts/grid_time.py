"""How long the comparison grid takes, before and after the compiled loop, from measured cells.

The full default grid of ``panda-ilc compare`` (:data:`scripts.compare.FULL`: every agent ×
filter × scenario, 50 iterations) takes CPU-hours, so it is not re-run to time it. This script
measures a sample of its cells, a few iterations each, with both cell timings of
:func:`scripts.cell.run_cell`: ``steps`` (every step timed on the Python loop: how the grid ran
before) and ``iteration`` (whole iterations, the compiled loop where the chain allows), in
the same run, one cell after the other. Every (agent, filter) pair of the grid is measured on
one scenario per joint count (``paper``: one joint, ``multi_joint``: two); the RL checkpoints
are represented by one of them (their cost is the policy's forward pass, the same network
size). The full grid's time is **extrapolated**: per measured cell, seconds per iteration
(after its first, which includes the trial's set-up) × the grid's iterations, plus the first
iteration, summed over the grid's cells of the same (agent, filter, joint count). Cells that
are not available (an RL policy on a task it was not trained for) count as 0.

Usage::

    python -m scripts.grid_time --out docs/benchmarks/compare/grid_wall_time.json
    python -m scripts.grid_time --iterations 2 --agents pd mfipc --filters none dhi-cbf
    python -m scripts.grid_time --timings iteration    # today's timing only
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

__all__ = ["main", "measure_cell"]


def measure_cell(
    agent: str, filter_name: str, scenario: str, iterations: int, timing: str
) -> dict[str, Any]:
    """Run one cell of ``iterations`` iterations with ``timing``; its wall times (s)."""
    from scripts.cell import build_configs, run_cell
    from scripts.sweep import CellUnavailable

    (config,) = build_configs([agent], [filter_name], [scenario], [0], iterations, timing=timing)
    t0 = time.perf_counter()
    try:
        result = run_cell(config)
    except CellUnavailable as exc:
        return {"available": False, "reason": str(exc)}
    wall = time.perf_counter() - t0
    it_s = [t.get("iteration_s") for t in result["timing"]]
    return {
        "available": True,
        "wall_s": wall,
        "loop": result.get("loop", "python"),
        "iteration_s": it_s if it_s and it_s[0] is not None else None,
    }


def _time_quick(timings: Sequence[str] = ("steps", "iteration")) -> dict[str, Any]:
    """Wall time (s) of ``panda-ilc compare --quick`` (each timing) into a temporary folder."""
    import tempfile

    from scripts.cli import main as cli

    out: dict[str, Any] = {}
    for timing in timings:
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            code = cli(["compare", "--quick", "--timing", timing, "--no-progress", "--out", tmp])
            out[timing] = {"wall_s": time.perf_counter() - t0, "exit": code}
    return out


def summarise(out: dict[str, Any]) -> dict[str, Any]:
    """What the pages quote: the extrapolated hours, the grid and sample sizes, the quick grid."""
    return {
        "h": {t: v / 3600 for t, v in out["extrapolated_grid_s"].items()},
        "quick_s": {t: v["wall_s"] for t, v in (out["quick"] or {}).items()},
        "cells": out["grid_cells"],
        "iterations": out["grid_iterations"],
        "sample_cells": len(out["measured"]),
        "sample_iterations": out["settings"]["iterations_per_measured_cell"],
    }


def main(argv: Sequence[str] | None = None) -> int:
    """Measure the sample, extrapolate the full grid, print and write the JSON."""
    from agents.registry import AGENTS, available
    from panda_ilc_env import get_scenario
    from scripts.cell import TIMINGS
    from scripts.compare import FULL
    from scripts.provenance import provenance, write_result

    p = argparse.ArgumentParser(
        prog="python -m scripts.grid_time",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--iterations", type=int, default=3, help="iterations per measured cell")
    p.add_argument("--agents", nargs="+", default=None, help="default: the full grid's")
    p.add_argument("--filters", nargs="+", default=None, help="default: the full grid's")
    p.add_argument("--out", type=Path, default=Path("results") / "grid_time.json")
    p.add_argument("--no-quick", action="store_true", help="do not time `compare --quick`")
    p.add_argument(
        "--timings", nargs="+", default=list(TIMINGS), choices=TIMINGS,
        help="the cell timings to measure (default: both)",
    )  # fmt: skip
    a = p.parse_args(argv)
    timings = list(a.timings)
    if a.iterations < 2:
        p.error("--iterations must be >= 2 (the first one carries the trial's set-up)")
    meta = provenance(["python", "-m", "scripts.grid_time", *(argv or sys.argv[1:])])
    grid_agents = list(a.agents or FULL["agents"])
    grid_filters = list(a.filters or FULL["filters"])
    grid_its = int(FULL["iterations"])
    # one measured scenario per joint count of the grid's scenarios (the first of each)
    joints_of = {sc: len(get_scenario(sc).joints) for sc in FULL["scenarios"]}
    probe_scenario: dict[int, str] = {}
    for sc, nj in joints_of.items():
        probe_scenario.setdefault(nj, sc)
    rl = [x for x in grid_agents if x.startswith("rl-") and available(AGENTS[x])[0]]
    rl_probe = "rl-residual_pd_sac_s0" if "rl-residual_pd_sac_s0" in rl else (rl[0] if rl else None)
    measured: list[dict[str, Any]] = []
    cache: dict[tuple[str, str, int, str], dict[str, Any]] = {}
    started = time.perf_counter()
    for agent in grid_agents:
        probe_agent = rl_probe if agent.startswith("rl-") else agent
        if probe_agent is None or not available(AGENTS[probe_agent])[0]:
            continue
        for f in grid_filters:
            for nj, sc in probe_scenario.items():
                for timing in timings:
                    key = (probe_agent, f, nj, timing)
                    if key not in cache:
                        cache[key] = measure_cell(probe_agent, f, sc, a.iterations, timing)
                        row = {"agent": probe_agent, "filter": f, "scenario": sc,
                               "timing": timing, **cache[key]}  # fmt: skip
                        measured.append(row)
                        print(
                            f"{probe_agent:<24}{f:<20}{sc:<14}{timing:<10}"
                            + (f"{row['wall_s']:8.1f} s" if row["available"] else "  n/a")
                        )
    sample_s = time.perf_counter() - started
    quick = _time_quick(timings) if not a.no_quick else None
    totals = {t: 0.0 for t in timings}
    cells = 0
    for agent in grid_agents:
        probe_agent = rl_probe if agent.startswith("rl-") else agent
        for f in grid_filters:
            for sc in FULL["scenarios"]:
                cells += 1
                for timing in timings:
                    m = cache.get((probe_agent or "", f, joints_of[sc], timing))
                    if not m or not m["available"]:
                        continue
                    # the first iteration (with the trial's set-up), then the median of the
                    # others for the rest, plus the cell's own set-up (building env and agent)
                    its = m["iteration_s"]
                    first, rest = its[0], statistics.median(its[1:])
                    totals[timing] += first + rest * (grid_its - 1) + (m["wall_s"] - sum(its))
    out = {
        "settings": {
            "iterations_per_measured_cell": a.iterations,
            "grid": {**FULL, "agents": grid_agents, "filters": grid_filters},
            "rl_probe": rl_probe,
            "timings": timings,
        },
        "measured": measured,
        "sample_wall_s": sample_s,
        "grid_cells": cells,
        "grid_iterations": grid_its,
        "extrapolated_grid_s": totals,
        "extrapolated_ratio_steps_to_iteration": totals["steps"] / totals["iteration"]
        if totals.get("iteration", 0.0) > 0 and "steps" in totals
        else None,
        "quick": quick,
    }
    write_result(a.out, "grid", prov=meta, module="scripts.grid_time", summary=summarise(out),
                 **out)  # fmt: skip
    h = {k: v / 3600 for k, v in totals.items()}
    print(
        f"full grid ({cells} cells × {grid_its} iterations), extrapolated: "
        + ", ".join(f"{v:.2f} h with --timing {k}" for k, v in h.items())
        + f" (sample of {len(measured)} cells in {sample_s:.0f} s)"
    )
    if quick:
        print("compare --quick: " + ", ".join(f"{t} {v['wall_s']:.0f} s" for t, v in quick.items()))
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
