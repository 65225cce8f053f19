"""``panda-ilc compare``: agents × filters × scenarios × seeds, one resumable cell each.

Per cell (agent, filter, scenario, seed) the runner (:mod:`scripts.cell`) plays ``iterations``
ILC iterations of PandaILC-v0 from a seeded reset and reports: the final RMSE outside the
conflict windows (rad), the number of iterations needed to reach 1e-3 rad (or "never"), the
violation count and maximum (rad) over all iterations, the largest |u| (N·m), and the filter's
cost per step as a ratio to a bare env step measured in the same run (docs/benchmarks.md says
how it is timed). Results go to ``<out>/cells/*.json`` (one file per cell, see
:mod:`scripts.sweep`), ``<out>/comparison.csv`` and ``<out>/comparison.md``
(:mod:`scripts.comparison`), and ``<out>/run.json`` (provenance, :mod:`scripts.provenance`).
The README's table is rendered from a committed ``comparison.csv`` by ``panda-ilc report``
(:mod:`scripts.report`), the one writer of the README's results section.

Agents and filters are the names of :mod:`agents.registry`: a component that is not available
here, or that says it cannot serve the env, is reported as "not available: <reason>" and its
cells are skipped, never faked. Any other exception fails the cell: it is reported with its
traceback and the command exits with status 1.
"""

from __future__ import annotations

import argparse
import functools
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from agents.registry import AGENTS, FILTERS, SCENARIOS, available, get
from scripts.arguments import name_of
from scripts.cell import TIMINGS, build_configs, run_cell
from scripts.comparison import (
    cell_name,
    failures_markdown,
    markdown_table,
    print_summary,
    table_rows,
    write_csv,
)
from scripts.provenance import (
    REPO_ROOT,
    checkpoint_files,
    code_fingerprint,
    machine_description,
    provenance,
    write_result,
)
from scripts.sweep import prune, run_sweep
from scripts.tables import write_text

__all__ = ["FULL", "NOISE_PRESETS", "QUICK", "add_arguments", "main"]

NOISE_PRESETS: Mapping[str, Mapping[str, float]] = {
    "none": {},
    # Iteration-varying start error, encoder-level measurement noise and a small torque
    # disturbance: enough for seeds to matter, far below the task's amplitudes.
    "realistic": {"initial_state_noise": 1e-4, "measurement_noise": 2e-5, "disturbance": 0.01},
}
"""Environment noise presets (PandaILCEnv keyword arguments); the env is noise-free by default,
so without noise a deterministic agent gives the same result for every seed."""


# --------------------------------------------------------------------------- command line
QUICK: dict[str, Any] = {
    "agents": ["pd", "mfipc"],
    "filters": ["none", "dhi-cbf", "il-cbf"],
    "scenarios": ["paper"],
    "seeds": [0],
    "iterations": 5,
}
FULL: dict[str, Any] = {
    "agents": [
        "mfipc-paper",
        "mfipc",
        "mfipc-safe",
        "mfipc-feasible",
        "ilc",
        "ilc-safe",
        "ilc-feasible",
        "pd",
        *[n for n in AGENTS if n.startswith("rl-")],
    ],
    "filters": ["none", "dhi-cbf", "dhi-cbf-time", "dhi-cbf-iteration", "il-cbf", "oracle"],
    "scenarios": ["paper", "moving_boundary", "two_sided", "multi_joint"],
    "seeds": [0],
    "iterations": 50,
}


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The ``compare`` command's options."""
    p.add_argument(
        "--quick",
        action="store_true",
        help="the small CI grid: agents pd, mfipc x filters none, dhi-cbf, il-cbf on paper, "
        "5 iterations (its measured wall time: README, 'Comparison table')",
    )
    p.add_argument(
        "--agents", nargs="+", type=name_of("agent", AGENTS), metavar="NAME",
        help="agents, as `panda-ilc list` names them",
    )  # fmt: skip
    p.add_argument(
        "--filters", nargs="+", type=name_of("filter", FILTERS), metavar="NAME",
        help=f"filters (none: no filter; {', '.join(FILTERS)})",
    )  # fmt: skip
    p.add_argument(
        "--scenarios", nargs="+", type=name_of("scenario", SCENARIOS), metavar="NAME",
        help=f"scenarios ({', '.join(SCENARIOS)})",
    )  # fmt: skip
    p.add_argument("--seeds", nargs="+", type=int, help="trial seeds")
    p.add_argument("--iterations", type=int, help="ILC iterations per cell")
    p.add_argument("--duration", type=float, help="iteration length in s (default: scenario's)")
    p.add_argument(
        "--noise",
        type=name_of("noise preset", NOISE_PRESETS),
        default="none",
        help="environment noise preset (seeds only matter with noise)",
    )
    p.add_argument(
        "--timing",
        type=name_of("timing", TIMINGS),
        default="steps",
        help="steps (default): time every step, agent and filter apart, on the Python loop; "
        "iteration: time whole iterations only, so the loop runs compiled where it can "
        "(agents.loop; same numbers, no per-step cost columns)",
    )
    p.add_argument("--workers", type=int, default=1, help="local worker processes (default 1)")
    p.add_argument("--ray", action="store_true", help="run cells on Ray (pip install .[sweep])")
    p.add_argument("--ray-address", default=None, help="Ray cluster address (default: local)")
    p.add_argument("--force", action="store_true", help="recompute cells that are stored")
    p.add_argument(
        "--code",
        default=None,
        metavar="FINGERPRINT",
        help="with --table-only: tabulate the cells stored under this code fingerprint (quoted "
        "under every table) instead of the current code's",
    )
    p.add_argument(
        "--table-only",
        action="store_true",
        help="compute nothing: tabulate the cells already stored (e.g. while a sweep runs)",
    )
    p.add_argument("--out", type=Path, default=Path("results/compare"))
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def _resolve(args: argparse.Namespace) -> dict[str, Any]:
    preset = QUICK if args.quick else FULL
    # `is None`, not `or`: --iterations 0 must be refused, not replaced by the preset's 50
    grid = {k: v if getattr(args, k) is None else getattr(args, k) for k, v in preset.items()}
    for sc in grid["scenarios"]:
        get("scenario", sc)  # raises UnknownComponentError listing the valid names
    for name in grid["agents"]:
        get("agent", name)  # raises UnknownComponentError listing the valid names
    for name in grid["filters"]:
        get("filter", name)
    if grid["iterations"] < 1:
        raise SystemExit("--iterations must be >= 1")
    return grid


def main(args: argparse.Namespace) -> int:
    """Run the comparison grid, write the CSV/markdown tables, print a summary."""
    if getattr(args, "code", None) and not args.table_only:
        raise SystemExit(
            "--code only goes with --table-only: cells are computed with the current code"
        )
    # recorded before any cell is written: the cells' own files would make the tree dirty
    prov = provenance(["panda-ilc", *getattr(args, "argv", ["compare"])])
    grid = _resolve(args)
    skipped = []
    for names, registry, what in (
        (grid["agents"], AGENTS, "agent"),
        (grid["filters"], FILTERS, "filter"),
    ):
        for n in list(names):
            ok, why = available(registry[n])
            if not ok:
                skipped.append(f"{what} {n}: not available: {why}")
                names.remove(n)
    code = args.code or code_fingerprint()
    configs = build_configs(
        grid["agents"],
        grid["filters"],
        grid["scenarios"],
        grid["seeds"],
        grid["iterations"],
        duration=args.duration,
        env_kwargs=NOISE_PRESETS[args.noise],
        code=code,
        timing=args.timing,
    )
    inner_bars = not args.no_progress and args.workers == 1 and not args.ray
    out: Path = args.out
    summary = run_sweep(
        functools.partial(run_cell, show_progress=inner_bars),
        configs,
        out / "cells",
        workers=args.workers,
        use_ray=args.ray,
        ray_address=args.ray_address,
        force=args.force,
        show_progress=not args.no_progress,
        compute=not args.table_only,
    )
    if not args.table_only:  # the cells of older code are no one's: the tool that wrote them goes
        prune(out / "cells", lambda c: c.get("code") == code)
    rows = table_rows(summary.outcomes)
    table = markdown_table(rows)
    recorded = sorted({str(o.result["git"]) for o in summary.outcomes if "git" in o.result})
    note = (
        f"({summary.describe()}; cells of code fingerprint {code}, commits "
        f"{', '.join(c[:7] for c in recorded) or 'not recorded'}. Filter cost: median filtered "
        f"env step / median bare env step, timed in the same steps. Env noise: {args.noise}.)"
    )
    write_csv(out / "comparison.csv", rows)
    ckpts = [f for d in sorted((REPO_ROOT / "checkpoints").iterdir()) if d.is_dir()
             for f in checkpoint_files(d)]  # fmt: skip
    write_result(
        out / "run.json", "compare", prov=prov, module="scripts.compare", summary={},
        tables={"main": f"{table}\n\n{note}"}, data=ckpts, grid=grid, noise=args.noise,
        machine=machine_description(), cell_commits=recorded, sweep=summary.describe(),
        skipped=skipped, errors=[{**cell_name(o.config), "message": o.message,
                                  "traceback": o.traceback} for o in summary.errors],
    )  # fmt: skip
    write_text(out / "comparison.md", f"{table}\n\n{note}\n{failures_markdown(summary)}")
    print_summary(summary, table, skipped, out)
    return 1 if summary.count("error") else 0


if __name__ == "__main__":
    import sys

    from scripts.cli import main as cli_main

    sys.exit(cli_main(["compare", *sys.argv[1:]]))
