"""The summaries of ``panda-ilc compare``: the comparison table (CSV and markdown) of the finished
cells, the failed cells with their tracebacks, and the console summary."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from scripts import tables
from scripts.cell import RMSE_TARGET
from scripts.sweep import CellOutcome, SweepSummary

__all__ = [
    "cell_name",
    "failures_markdown",
    "markdown_table",
    "print_summary",
    "slash",
    "table_rows",
    "write_csv",
]

_COLUMNS = [
    ("agent", "agent"),
    ("filter", "filter"),
    ("scenario", "scenario"),
    ("seed", "seed"),
    ("final_rmse_outside_conflict", "final RMSE outside conflict (rad)"),
    ("iterations_to_target", f"iterations to {RMSE_TARGET:g} rad"),
    ("violation_count", "violations (all iterations)"),
    ("max_violation", "max violation (rad)"),
    ("max_abs_torque", "max abs u (N·m)"),
    ("filter_cost_ratio", "filter cost (× bare step)"),
    ("cycle_us", "agent+filter per cycle (µs)"),
]


def table_rows(outcomes: Sequence[CellOutcome]) -> list[dict[str, Any]]:
    """One flat row per cell that has a result (computed now or reused from disk)."""
    rows = []
    for o in outcomes:
        if o.status not in ("ok", "cached"):
            continue
        s = o.result["summary"]
        row = {k: o.config[k] for k in ("agent", "filter", "scenario", "seed", "iterations")}
        row.update({k: s.get(k) for k, _ in _COLUMNS[4:]})
        row["bare_step_us"] = s.get("bare_step_us")
        row["filter_p99_us"] = s.get("filter_p99_us")
        row["unstable_iterations"] = s.get("unstable_iterations")
        row["cell_seconds"] = o.result.get("cell_seconds")
        rows.append(row)
    return rows


def _fmt(key: str, value: Any) -> str:
    if value is None:
        return "never" if key == "iterations_to_target" else "n/a"
    if isinstance(value, float):
        if not math.isfinite(value):
            return "n/a"
        if key in ("filter_cost_ratio",):
            return f"{value:.2f}"
        if key in ("cycle_us", "max_abs_torque"):
            return f"{value:.3g}" if key == "max_abs_torque" else f"{value:.1f}"
        return f"{value:.2e}" if value != 0 else "0"
    return str(value)


def markdown_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """The comparison as a GitHub markdown table (rad, N·m, µs as the headers say)."""
    return tables.markdown_table(
        [title for _, title in _COLUMNS], ([_fmt(k, r.get(k)) for k, _ in _COLUMNS] for r in rows)
    )


def write_csv(path: Path, rows: Sequence[Mapping[str, Any]]) -> None:
    """All rows as CSV (empty cells for missing values; the table's columns when empty)."""
    tables.write_csv(path, rows, None if rows else [k for k, _ in _COLUMNS])


def cell_name(config: Mapping[str, Any]) -> dict[str, Any]:
    """The agent, filter, scenario and seed of a cell config."""
    return {k: config.get(k) for k in ("agent", "filter", "scenario", "seed")}


def slash(config: Mapping[str, Any]) -> str:
    """``agent/filter/scenario/s<seed>``: how the console names a cell."""
    return "{agent}/{filter}/{scenario}/s{seed}".format(**cell_name(config))


def failures_markdown(summary: SweepSummary) -> str:
    """The failed cells with their tracebacks (empty when none failed): a table without them
    must not look complete."""
    if not summary.errors:
        return ""
    parts = [f"\n**{len(summary.errors)} cell(s) FAILED** (not in the table):\n"]
    for o in summary.errors:
        parts.append(f"\n`{slash(o.config)}`: {o.message}\n\n```\n{o.traceback.strip()}\n```\n")
    return "".join(parts)


def print_summary(summary: SweepSummary, table: str, skipped: list[str], out: Path) -> None:
    """Print the table, the skipped, unavailable and failed cells, and where the files are."""
    print(table)
    print()
    for line in skipped:
        print(f"skipped {line}")
    for o in summary.outcomes:
        if o.status == "unavailable":
            print(f"unavailable: {slash(o.config)}: {o.message}")
    for o in summary.errors:
        print(f"\nFAILED: {slash(o.config)}: {o.message}\n{o.traceback.rstrip()}")
    print(summary.describe())
    if summary.errors:
        print(f"{len(summary.errors)} cell(s) FAILED (tracebacks above and in {out / 'run.json'})")
    print(f"results: {out / 'comparison.csv'}, {out / 'comparison.md'}, cells in {out / 'cells'}")
