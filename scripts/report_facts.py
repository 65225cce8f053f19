"""The registry behind ``panda-ilc report``: result files, the facts read from them, the tables.

A fact is ``name -> (source, selector, aggregation, format)``; add one here and use it in
``docs/templates/results.md`` as ``{{name}}``. Selectors are paths into the loaded file: a JSON
file as parsed, a CSV file as a list of rows; on a list, ``{"column": value}`` keeps the
matching rows and a column name takes that column (see :func:`scripts.report.select`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

from scripts.report import Fact, Source, Table

__all__ = ["FACTS", "SOURCES", "TABLES", "count", "fixed", "sci", "sig", "verdict"]


# --------------------------------------------------------------------------- formats
def sci(digits: int) -> Callable[[Any], str]:
    """``2.4e-4`` style with ``digits`` significant digits; 0 stays ``0``."""

    def f(v: Any) -> str:
        v = float(v)
        if v == 0:
            return "0"
        mant, exp = f"{v:.{digits - 1}e}".split("e")
        return f"{mant}e{int(exp)}"

    return f


def sig(digits: int) -> Callable[[Any], str]:
    """``digits`` significant digits, plain notation (``0.58``, ``60``, ``11.2``)."""

    def f(v: Any) -> str:
        v = float(v)
        if v == 0:
            return "0"
        decimals = max(digits - 1 - math.floor(math.log10(abs(v))), 0)
        return f"{round(v, decimals):.{decimals}f}"

    return f


def fixed(decimals: int) -> Callable[[Any], str]:
    """``decimals`` digits after the point."""
    return lambda v: f"{float(v):.{decimals}f}"


def count(v: Any) -> str:
    """An integer with thousands separators."""
    return f"{round(float(v)):,}"


def verdict(
    test: Callable[[float], bool], yes: str = "holds", no: str = "fails"
) -> Callable[[Any], str]:
    """``yes`` when ``test(value)``, else ``no``: a verdict that follows the file."""
    return lambda v: yes if test(float(v)) else no


def _recovery(v: Any) -> str:
    if v is None:
        return "never within 1e-3 rad before the end"
    return f"back within 1e-3 rad {float(v):.3f} s after the conflict"


# --------------------------------------------------------------------------- sources
_B = "docs/benchmarks/"
SOURCES: dict[str, Source] = {
    s.name: s
    for s in (
        Source("claims", _B + "reproduce/claims.json"),
        Source("robustness", _B + "robustness/robustness.csv", _B + "robustness/robustness.json"),
        Source("robustness_run", _B + "robustness/robustness.json"),
        Source("cost", _B + "filter/cost/bench_filter_cost.csv", _B + "filter/cost/meta.json"),
        Source(
            "mfipc50",
            _B + "filter/mfipc_50/bench_mfipc_curves.csv",
            _B + "filter/mfipc_50/meta.json",
        ),
        Source(
            "variants",
            _B + "filter/mfipc_50_variants/bench_mfipc_curves.csv",
            _B + "filter/mfipc_50_variants/meta.json",
        ),
        Source("rl", _B + "rl/table/table.csv", _B + "rl/table/meta.json"),
        Source("reward_scale", _B + "rl/reward_scale/reward_scale.json"),
        Source(
            "compare",
            _B + "compare/paper_20/comparison.csv",
            _B + "compare/paper_20/run.json",
            commits=(_B + "compare/paper_20/cells/*.json", ("result", "git")),
        ),
        Source("robot", _B + "robot/robot.json"),
        Source("fuzz", _B + "robustness/fuzz.json"),
        Source("fuzz_light", _B + "robustness/fuzz_light.json"),
        Source("loop", _B + "filter/loop/bench_loop.json"),
        Source("tracking", _B + "tracking/tracking_gap.json"),
    )
}

# --------------------------------------------------------------------------- facts
_F: list[Fact] = []


def _fact(
    name: str,
    source: str,
    path: tuple[Any, ...],
    fmt: Callable[[Any], str],
    agg: str = "one",
    scale: float = 1.0,
) -> None:
    _F.append(Fact(name, source, path, fmt, agg, scale))


# Fig. 3 and the claims (reproduce/claims.json)
_fact("claims.iterations", "claims", ("iterations",), count)
for key, method in (("dhi", "DHI-CBF + MFIPC"), ("il", "IL-CBF + MFIPC")):
    m = ("methods", method)
    s = (*m, "summary_all_iterations")
    _fact(f"claims.{key}.violations", "claims", (*s, "violation_count"), count)
    _fact(f"claims.{key}.max_violation", "claims", (*s, "max_violation"), sig(3))
    _fact(f"claims.{key}.gap_mean_mrad", "claims", (*m, "gap_to_bound_mean_rad"), sig(2), scale=1e3)
    _fact(f"claims.{key}.gap_max_mrad", "claims", (*m, "gap_to_bound_max_rad"), sig(2), scale=1e3)
    _fact(f"claims.{key}.du_rms", "claims", (*m, "torque_increment_rms_in_conflict"), sci(2))
    _fact(f"claims.{key}.recovery", "claims", (*m, "recovery", 0, "recovery_time_s"), _recovery)
    _fact(f"claims.{key}.rmse_out", "claims", (*m, "rmse_outside_conflict_rad"), sci(2))
    _fact(f"claims.{key}.iterations_to_target", "claims", (*s, "iterations_to_target"), count)
    _fact(f"claims.{key}.cycle_median_us", "claims", (*m, "cycle_us_median"), sig(3))
    _fact(f"claims.{key}.cycle_p99_us", "claims", (*m, "cycle_us_p99"), sig(3))
    _fact(f"claims.{key}.cycle_ratio", "claims", (*m, "cycle_over_bare_step_median"), fixed(2))
    _fact(f"claims.{key}.max_u", "claims", (*s, "max_abs_torque"), fixed(2))
_DHI = ("methods", "DHI-CBF + MFIPC")
_fact("claims.dhi.safety_verdict", "claims", (*_DHI, "violations"), verdict(lambda v: v == 0))
_fact("claims.dhi.cycle_verdict", "claims", (*_DHI, "cycle_us_median"), verdict(lambda v: v <= 500))
_fact(
    "claims.dhi.torque_verdict",
    "claims",
    (*_DHI, "summary_all_iterations", "max_abs_torque"),
    verdict(lambda v: v <= 0.7 + 1e-9),
)

# The robustness grid (robustness/robustness.csv, robustness.json)
_fact("rob.cells", "robustness_run", ("cells",), count)
_fact("rob.wall_s", "robustness_run", ("wall_s",), fixed(0))
_fact("rob.default.bad", "robustness", ({"filter": "default"}, "viol"), count, "positive")
_fact("rob.default.cells", "robustness", ({"filter": "default"}, "viol"), count, "count")
_PT = {"filter": "paper_time", "family": "nominal"}
_fact("rob.paper_time.nominal.bad", "robustness", (_PT, "viol"), count, "positive")
_fact("rob.paper_time.nominal.cells", "robustness", (_PT, "viol"), count, "count")
_fact("rob.paper_time.nominal.max", "robustness", (_PT, "max_violation"), sig(2), "max")
_NOISE = "panda noise 1e-4"
for filt in ("default", "oracle", "v1"):
    sel = {"filter": filt, "perturbation": _NOISE, "nominal": "mfipc"}
    _fact(f"rob.noise4.mfipc.{filt}", "robustness", (sel, "rmse_last"), sci(2))
_fact(
    "rob.noise4.iterations",
    "robustness",
    ({"filter": "default", "perturbation": _NOISE, "nominal": "mfipc"}, "iterations"),
    count,
)
_fact(
    "rob.noise4.push.v1",
    "robustness",
    ({"filter": "v1", "perturbation": _NOISE, "nominal": "push"}, "max_violation"),
    sig(2),
)

# The filter's cost (filter/cost/bench_filter_cost.csv)
for key, case in (
    ("paper", "paper: filtered/bare step"),
    ("seven", "seven_joints: filtered/bare step"),
):
    row = {"case": case}
    _fact(f"cost.{key}.ratio", "cost", (row, "ratio"), fixed(2))
    _fact(f"cost.{key}.bare_us", "cost", (row, "bare_median_us"), sig(3))
    _fact(f"cost.{key}.v1_ratio", "cost", (row, "v1_ratio"), fixed(2))
    _fact(f"cost.{key}.p99_us", "cost", (row, "filter_p99_us"), sig(2))
for key, case in (
    ("paper", "paper: filtered/bare step"),
    ("seven", "seven_joints: filtered/bare step"),
):
    row = {"case": case}
    _fact(f"cost.{key}.python_ratio", "cost", (row, "python_ratio"), fixed(2))
    _fact(f"cost.{key}.python_p99_us", "cost", (row, "python_filter_p99_us"), sig(2))
    _fact(f"cost.{key}.backend", "cost", (row, "backend"), str)
_fact(
    "cost.paper.verdict",
    "cost",
    ({"case": "paper: filtered/bare step"}, "ratio"),
    verdict(lambda v: v <= 2.0, "met", "not met"),
)
_fact(
    "cost.seven.verdict",
    "cost",
    ({"case": "seven_joints: filtered/bare step"}, "ratio"),
    verdict(lambda v: v <= 3.0, "met", "not met"),
)
_fact(
    "cost.paper.p99_verdict",
    "cost",
    ({"case": "paper: filtered/bare step"}, "filter_p99_us"),
    verdict(lambda v: v <= 50.0, "met", "not met"),
)
for n in (1, 7):
    _fact(
        f"cost.infeasible{n}.cpu_p99_us",
        "cost",
        ({"case": f"infeasible inputs, n={n}, solver=exact"}, "filter_cpu_p99_us"),
        sig(2),
    )

# The whole filtered learning loop against bare mj_step (filter/loop/bench_loop.json)
for scen, key in (("paper", "paper"), ("seven_joints", "seven")):
    for backend in ("python", "numba"):
        row = {"scenario": scen, "backend": backend}
        _fact(f"loop.{key}.{backend}.ratio", "loop", ("results", row, "ratio_median"), fixed(2))
        _fact(
            f"loop.{key}.{backend}.us", "loop", ("results", row, "loop_us_per_step_median"), sig(3)
        )
        _fact(
            f"loop.{key}.{backend}.filter_us",
            "loop",
            ("results", row, "filter_us_per_step_median"),
            sig(2),
        )
    _fact(
        f"loop.{key}.bare_us",
        "loop",
        ("results", {"scenario": scen, "backend": "numba"}, "bare_us_per_step_median"),
        sig(2),
    )
    _fact(
        f"loop.{key}.verdict",
        "loop",
        ("results", {"scenario": scen, "backend": "numba"}, "ratio_median"),
        verdict(lambda v, t=2.0 if key == "paper" else 3.0: v <= t, "met", "not met"),
    )
_fact("loop.iterations", "loop", ("settings", "iterations"), count)
_fact("loop.numba", "loop", ("provenance", "versions", "numba"), str)

# MFIPC and the baselines behind the default filter (filter/mfipc_50*, per-iteration curves)
_fact("mfipc50.last_iteration", "mfipc50", ("iteration",), count, "max")
_fact("mfipc50.violations", "mfipc50", ("violation_count",), count, "sum")
for scen in ("paper", "moving_boundary", "two_sided"):
    for agent in ("mfipc", "ilc", "pd"):
        sel = {"agent": agent, "scenario": scen, "filter": "default"}
        base = f"mfipc50.{scen}.{agent}"
        _fact(f"{base}.rmse", "mfipc50", (sel, "rmse_outside_conflict"), sci(3), "last")
        if scen == "paper":
            _fact(f"{base}.rises", "mfipc50", (sel, "rmse_outside_conflict"), count, "rises")
            _fact(f"{base}.violations", "mfipc50", (sel, "violation_count"), count, "sum")
            _fact(f"{base}.max_u", "mfipc50", (sel, "max_abs_torque"), fixed(2), "max")
            _fact(f"{base}.exit_lead_mrad", "mfipc50", (sel, "exit_lead"), sig(2), "last", 1e3)
            _fact(f"{base}.overshoot_mrad", "mfipc50", (sel, "overshoot"), sig(2), "last", 1e3)
            _fact(
                f"{base}.target",
                "mfipc50",
                (sel, "rmse_outside_conflict"),
                verdict(lambda v: v <= 1e-3, "met", "not met"),
                "last",
            )
            _fact(
                f"{base}.stretch",
                "mfipc50",
                (sel, "rmse_outside_conflict"),
                verdict(lambda v: v <= 1e-4, "met", "not met"),
                "last",
            )
_fact(
    "mfipc50.paper.exit_floor_mrad",
    "mfipc50",
    ({"agent": "mfipc", "scenario": "paper"}, "exit_floor"),
    sig(2),
    "last",
    1e3,
)
for agent in ("mfipc-paper", "mfipc-feasible", "ilc-feasible"):
    sel = {"agent": agent, "scenario": "paper"}
    base = f"variants.{agent}"
    _fact(f"{base}.rmse", "variants", (sel, "rmse_outside_conflict"), sci(3), "last")
    _fact(f"{base}.rises", "variants", (sel, "rmse_outside_conflict"), count, "rises")
    _fact(f"{base}.violations", "variants", (sel, "violation_count"), count, "sum")
    _fact(f"{base}.max_u", "variants", (sel, "max_abs_torque"), fixed(2), "max")
    _fact(f"{base}.exit_lead_mrad", "variants", (sel, "exit_lead"), sig(3), "last", 1e3)
    _fact(f"{base}.overshoot", "variants", (sel, "overshoot"), sci(2), "last")

# RL (rl/table/table.csv, rl/reward_scale/reward_scale.json)
_RES = "residual_pd / SAC"
for filt in ("none", "dhi-cbf"):
    for tasks in ("paper", "two_sided", "random"):
        sel = {"agent": _RES, "filter": filt, "tasks": tasks}
        _fact(f"rl.residual.{filt}.{tasks}", "rl", (sel, "rmse_out_mean"), sci(2))
    for agent in ("pd", "ilc", "mfipc"):
        sel = {"agent": agent, "filter": filt, "tasks": "two_sided" if agent == "pd" else "paper"}
        _fact(f"rl.{agent}.{filt}.{sel['tasks']}", "rl", (sel, "rmse_out_mean"), sci(2))
_fact(
    "rl.residual.none.paper.range",
    "rl",
    ({"agent": _RES, "filter": "none", "tasks": "paper"}, "rmse_out_min"),
    sci(2),
)
_fact(
    "rl.residual.none.paper.max",
    "rl",
    ({"agent": _RES, "filter": "none", "tasks": "paper"}, "rmse_out_max"),
    sci(2),
)
_fact(
    "rl.torque.none.range",
    "rl",
    ({"agent": "torque / SAC", "filter": "none"}, "rmse_out_mean"),
    sig(2),
    "range",
)
_fact("rl.max_violation_filtered", "rl", ({"filter": "dhi-cbf"}, "max_violation"), sig(2), "max")
_RET = ("returns",)
_fact("reward.pd.env", "reward_scale", (*_RET, "PD (residual 0)", "env_total"), sig(3))
_fact("reward.ilc.env", "reward_scale", (*_RET, "ILC, iteration 21", "env_total"), sig(3))
_fact("reward.pd.rmse", "reward_scale", (*_RET, "PD (residual 0)", "rmse_outside_conflict"), sci(2))
_fact(
    "reward.ilc.rmse", "reward_scale", (*_RET, "ILC, iteration 21", "rmse_outside_conflict"), sci(2)
)

# Behind franky (robot/robot.json)
_fact("robot.torque_limit", "robot", ("task", "torque_limit"), sig(2))
_fact("robot.push_fraction", "robot", ("push_fraction",), sig(2))
_fact("robot.wall_s", "robot", ("wall_s",), fixed(0))
_fact("robot.friction", "robot", ("delay_check", {"phase": "push"}, "friction"), sig(4), "max")
for phase in ("push", "mfipc", "mfipc-nofilter"):
    rows = ("rows", {"phase": phase})
    base = f"robot.{phase}"
    _fact(f"{base}.iterations", "robot", (*rows, "iteration"), count, "count")
    _fact(f"{base}.true_max", "robot", (*rows, "true_max_violation"), sci(2), "list")
    _fact(f"{base}.true_past", "robot", (*rows, "true_samples_past_1e-4"), count, "range")
    _fact(f"{base}.late", "robot", (*rows, "late_cycles"), count, "range")
    _fact(f"{base}.missed", "robot", (*rows, "missed_cycles"), count, "range")
    _fact(f"{base}.rmse", "robot", (*rows, "rmse_outside_conflict"), sci(2), "list")
    if phase != "mfipc-nofilter":
        _fact(f"{base}.filter_median_us", "robot", (*rows, "filter_median_us"), sig(2), "range")
        _fact(f"{base}.filter_p99_us", "robot", (*rows, "filter_p99_us"), sig(3), "range")
_fact(
    "robot.mfipc.filter_share_pct",
    "robot",
    ("rows", {"phase": "mfipc"}, "filter_median_us"),
    sig(2),
    "max",
    0.1,
)
_MF = ("delay_check", {"phase": "mfipc"})
_fact(
    "robot.mujoco.first",
    "robot",
    (*_MF, {"friction": None, "iteration": 0}, "rmse_outside_conflict"),
    sci(2),
    "range",
)
_fact(
    "robot.mujoco.last",
    "robot",
    (*_MF, {"friction": None, "iteration": 7}, "rmse_outside_conflict"),
    sci(2),
    "range",
)
_fact(
    "robot.mujoco_friction.first",
    "robot",
    (*_MF, {"friction": 1.137, "iteration": 0}, "rmse_outside_conflict"),
    sci(2),
    "range",
)
_fact(
    "robot.mujoco_friction.last",
    "robot",
    (*_MF, {"friction": 1.137, "iteration": 7}, "rmse_outside_conflict"),
    sci(2),
    "range",
)
_fact(
    "robot.mujoco.push_max",
    "robot",
    ("delay_check", {"phase": "push"}, "max_violation"),
    sig(2),
    "max",
)
_fact("robot.mujoco.mfipc_max", "robot", (*_MF, "max_violation"), sci(2), "max")

# The fuzz run (robustness/fuzz*.json)
for key in ("fuzz", "fuzz_light"):
    _fact(f"{key}.cases", key, ("cases",), count)
    _fact(f"{key}.failures", key, ("failures",), count)
    for d in ("0", "1", "2", "3"):
        _fact(f"{key}.delay{d}.cases", key, ("by_delay", d, "cases"), count)
        _fact(f"{key}.delay{d}.failures", key, ("by_delay", d, "failures"), count)
_fact("fuzz.worst", "fuzz", ("worst", 0, "excess"), sig(2))
_fact("fuzz_light.worst", "fuzz_light", ("worst", 0, "excess"), sig(2))

# Tracking against the best safe trajectory (tracking/tracking_gap.json; privileged / true model)
_fact("tracking.iterations", "tracking", ("iterations",), count)
for sc in ("paper", "two_sided"):
    _fact(f"tracking.{sc}.floor", "tracking", ("scenarios", sc, "rmse_outside_conflict"), sci(2))
    for ag in ("mfipc", "ilc", "pd"):
        rows = ("rows", {"scenario": sc, "agent": ag})
        for col, short in (("rmse_outside_conflict", "out"), ("rmse_to_best_safe", "best")):
            for agg in ("first", "last"):
                _fact(f"tracking.{sc}.{ag}.{short}.{agg}", "tracking", (*rows, col), sci(2), agg)
        _fact(
            f"tracking.{sc}.{ag}.best.it9",
            "tracking",
            ("rows", {"scenario": sc, "agent": ag, "iteration": 9}, "rmse_to_best_safe"),
            sci(2),
        )
        _fact(
            f"tracking.{sc}.{ag}.violations", "tracking", (*rows, "violation_count"), count, "sum"
        )

FACTS: dict[str, Fact] = {f.name: f for f in _F}
if len(FACTS) != len(_F):  # pragma: no cover - a registry typo
    raise RuntimeError("two facts share a name")


# --------------------------------------------------------------------------- tables
def _comparison(rows: list[Mapping[str, Any]]) -> str:
    from scripts.compare import markdown_table

    return markdown_table([{k: v for k, v in r.items()} for r in rows])


def _rl(rows: list[Mapping[str, Any]]) -> str:
    from scripts.rl_table import RECOMMENDED, compact

    clean = [
        {
            **r,
            "iterations_to_reference": ""
            if r["iterations_to_reference"] is None
            else r["iterations_to_reference"],
        }
        for r in rows
    ]
    legend = (
        "RMSE outside the conflict (rad) at the last evaluated iteration, mean [min, max] over "
        "seeds; `random` is the mean over the held-out random references. For the baselines, "
        f"(N it.) is the first iteration at which they are as good as {RECOMMENDED}'s mean in "
        "that column, (never) within the evaluated iterations."
    )
    return compact(clean) + "\n\n" + legend


def _robustness(rows: list[Mapping[str, Any]]) -> str:
    from scripts.robustness import summary_table

    return summary_table([dict(r) for r in rows])


TABLES: dict[str, Table] = {
    t.name: t
    for t in (
        Table("comparison", "compare", _comparison),
        Table("rl", "rl", _rl),
        Table("robustness", "robustness", _robustness),
    )
}
