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
from scripts.robustness import names_in_files as robustness_names

__all__ = ["FACTS", "SOURCES", "TABLES", "count", "fixed", "percent", "sci", "sig", "verdict"]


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


def percent(decimals: int) -> Callable[[Any], str]:
    """A fraction as a percentage (``0.27`` -> ``27 %``)."""
    return lambda v: f"{100.0 * float(v):.{decimals}f} %"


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
        Source("env_paper", _B + "env/paper.json"),
        Source("rlstep", _B + "rl/step_share/step_share.json"),
        Source("vecenv", _B + "rl/vec_env/bench_vec_env.json"),
        Source("gridtime", _B + "compare/grid_wall_time.json"),
        Source("env_seven", _B + "env/seven_joints.json"),
        # the ablation block (see "The ablation" below)
        Source("ablation", _B + "ablation/ablation.csv", _B + "ablation/ablation.json"),
        Source("ablation_run", _B + "ablation/ablation.json"),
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
# the slug, or the name a file written before the slugs holds
_NOISE = robustness_names("panda_noise_1e-4")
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

# The env's step against a bare mj_step (env/*.json, scripts/bench_env_step.py)
for src in ("env_paper", "env_seven"):
    key = src.split("_")[1]
    _fact(f"env.{key}.bare_us", src, ("median_us", "bare mj_step"), sig(2))
    for name, loop in (("unwrapped", "env.step (unwrapped)"), ("made", "env.step (gym.make)")):
        _fact(f"env.{key}.{name}.us", src, ("median_us", loop), sig(2))
        _fact(f"env.{key}.{name}.ratio", src, ("ratio_median", loop), fixed(2))
    _fact(f"env.{key}.repeats", src, ("repeats",), count)
_fact(
    "env.paper.general.us", "env_paper", ("median_us", "env.step (unwrapped, general path)"), sig(2)
)
_fact(
    "env.paper.general.ratio",
    "env_paper",
    ("ratio_median", "env.step (unwrapped, general path)"),
    fixed(2),
)

# The comparison grid's wall time, extrapolated from measured cells (compare/grid_wall_time.json)
for timing in ("steps", "iteration"):
    _fact(f"grid.{timing}.h", "gridtime", ("extrapolated_grid_s", timing), sig(2), scale=1 / 3600)
    _fact(f"grid.quick.{timing}.s", "gridtime", ("quick", timing, "wall_s"), sig(2))
_fact("grid.cells", "gridtime", ("grid_cells",), count)
_fact("grid.iterations", "gridtime", ("grid_iterations",), count)
_fact("grid.sample_cells", "gridtime", ("measured",), lambda v: count(len(v)), agg="raw")
_fact("grid.sample_iterations", "gridtime", ("settings", "iterations_per_measured_cell"), count)
_fact("grid.ratio", "gridtime", ("extrapolated_ratio_steps_to_iteration",), fixed(1))

# The env chain's share of SB3 training (rl/step_share/step_share.json)
for chain in ("filtered", "shipped"):
    for algo in ("sac", "ppo"):
        for path, vec in (("python", "dummy"), ("compiled", "dummy"), ("batched", "batched")):
            row = {"chain": chain, "algo": algo, "vec_env": vec}
            row["decision_rate"] = "python" if path == "python" else "compiled"
            key = f"rlstep.{chain}.{algo}.{path}"
            _fact(f"{key}.share", "rlstep", ("results", row, "env_share"), percent(0))
            _fact(f"{key}.learn_s", "rlstep", ("results", row, "learn_s"), sig(2))
            _fact(
                f"{key}.plant_us", "rlstep", ("results", row, "env_alone_us_per_plant_step"), sig(2)
            )
_RL0 = {"chain": "filtered", "algo": "sac", "decision_rate": "compiled", "vec_env": "dummy"}
_fact("rlstep.n_envs", "rlstep", ("results", _RL0, "n_envs"), count)
_fact("rlstep.timesteps", "rlstep", ("results", _RL0, "timesteps"), count)

# N RL envs stepped together against N separate envs (rl/vec_env/bench_vec_env.json)
for chain, scen, key in (
    ("filtered", "paper", "one"),
    ("filtered", "seven_joints", "seven"),
    ("shipped", "mixed", "shipped"),
):
    for n in (1, 2, 4, 8):
        for vec in ("python", "compiled", "batched"):
            row = {"chain": chain, "scenario": scen, "n_envs": n, "vec_env": vec}
            _fact(
                f"vec.{key}.{n}.{vec}.us",
                "vecenv",
                ("results", row, "us_per_plant_step_median"),
                sig(2),
            )
            _fact(
                f"vec.{key}.{n}.{vec}.ratio",
                "vecenv",
                ("results", row, "ratio_to_bare_median"),
                fixed(1),
            )
        row = {"chain": chain, "scenario": scen, "n_envs": n, "vec_env": "batched"}
        _fact(
            f"vec.{key}.{n}.compiled_share",
            "vecenv",
            ("results", row, "compiled_share_median"),
            percent(0),
        )
        for other in ("compiled", "python"):
            _fact(
                f"vec.{key}.{n}.speedup_{other}",
                "vecenv",
                ("results", row, f"speedup_vs_{other}_median"),
                fixed(2),
            )

# The whole filtered learning loop against bare mj_step (filter/loop/bench_loop.json)
for scen, key in (("paper", "paper"), ("multi_joint", "two"), ("seven_joints", "seven")):
    for backend in ("python", "numba", "fused"):
        row = {"scenario": scen, "backend": backend}
        _fact(f"loop.{key}.{backend}.ratio", "loop", ("results", row, "ratio_median"), fixed(2))
        _fact(
            f"loop.{key}.{backend}.us", "loop", ("results", row, "loop_us_per_step_median"), sig(3)
        )
        _fact(
            f"loop.{key}.{backend}.cratio",
            "loop",
            ("results", row, "ratio_to_compiled_bare_median"),
            fixed(2),
        )
        if backend != "fused":
            _fact(
                f"loop.{key}.{backend}.filter_us",
                "loop",
                ("results", row, "filter_us_per_step_median"),
                sig(2),
            )
    _fact(
        f"loop.{key}.bare_us",
        "loop",
        ("results", {"scenario": scen, "backend": "fused"}, "bare_us_per_step_median"),
        sig(2),
    )
    _fact(
        f"loop.{key}.cbare_us",
        "loop",
        ("results", {"scenario": scen, "backend": "fused"}, "compiled_bare_us_per_step_median"),
        sig(2),
    )
    _fact(
        f"loop.{key}.verdict",
        "loop",
        ("results", {"scenario": scen, "backend": "fused"}, "ratio_median"),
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


# --------------------------------------------------------------------------- the ablation
# (ablation/ablation.csv: one row per filter x scenario x nominal, scripts/ablation.py)
def _ablation_facts() -> None:
    from scripts.ablation import ROWS, SCENARIOS, names_in_files

    _fact("abl.cells", "ablation_run", ("cells",), count)
    _fact("abl.wall_min", "ablation_run", ("wall_s",), sig(2), scale=1 / 60)
    _fact("abl.cpu_min", "ablation_run", ("cpu_s",), sig(2), scale=1 / 60)
    _fact("abl.jobs", "ablation_run", ("jobs",), count)
    _fact("abl.iterations", "ablation_run", ("grid", "iterations"), count)
    _fact("abl.learning_iterations", "ablation_run", ("grid", "learning_iterations"), count)
    keys = {"paper": "paper", "noise_1e-4": "noise", "payload_3kg": "payload"}
    keys |= {"fast_bound": "fast", "delay_3": "delay"}
    for name in ROWS:
        sel = {"row": name}
        base = f"abl.{name}"
        _fact(f"{base}.viol", "ablation", (sel, "viol"), count, "sum")
        _fact(f"{base}.bad", "ablation", (sel, "viol"), count, "positive")
        _fact(f"{base}.cells", "ablation", (sel, "viol"), count, "count")
        _fact(f"{base}.max", "ablation", (sel, "max_violation"), sig(2), "max")
        _fact(f"{base}.infeasible", "ablation", (sel, "infeasible_steps"), count, "sum")
        _fact(
            f"{base}.safe", "ablation", (sel, "viol"), verdict(lambda v: v == 0, "safe", "unsafe"),
            "sum",
        )  # fmt: skip
        learn = {"row": name, "scenario": "paper", "nominal": "mfipc"}
        _fact(f"{base}.rmse", "ablation", (learn, "rmse_outside_conflict_last"), sci(2))
        _fact(f"{base}.gap_mrad", "ablation", (learn, "gap_conflict_last"), sig(2), scale=1e3)
        _fact(f"{base}.gap", "ablation", (learn, "gap_conflict_last"), sig(2))
        _fact(f"{base}.filter_us", "ablation", (learn, "filter_median_us"), sig(2))
        _fact(f"{base}.cost", "ablation", (sel, "cost_ratio"), sig(2), "max")
        for scen in SCENARIOS:
            # the slug, or the name a file written before the slugs holds
            ss = {"row": name, "scenario": names_in_files(scen)}
            _fact(f"{base}.{keys[scen]}.viol", "ablation", (ss, "viol"), count, "sum")
            _fact(f"{base}.{keys[scen]}.max", "ablation", (ss, "max_violation"), sig(2), "max")
            _fact(
                f"{base}.{keys[scen]}.infeasible", "ablation", (ss, "infeasible_steps"), count,
                "sum",
            )  # fmt: skip
    # the paper's DHI-CBF as printed against its comparator, same learner, same cells
    paper_mfipc = ({"scenario": "paper", "nominal": "mfipc"},)
    _fact(
        "abl.claim.time.tracking_verdict",
        "ablation",
        paper_mfipc,
        _compare_rows("rmse_outside_conflict_last", "paper_time", "ilcbf"),
        "raw",
    )
    _fact(
        "abl.claim.time.safety_verdict",
        "ablation",
        ({"row": "paper_time", "scenario": "paper"}, "viol"),
        verdict(lambda v: v == 0),
        "sum",
    )
    _fact(
        "abl.claim.time.riding_verdict",
        "ablation",
        ({"row": "paper_time", "scenario": "paper", "nominal": "mfipc"}, "gap_conflict_last"),
        verdict(lambda v: v >= 0.0),
    )
    _fact(
        "abl.claim.time.cycle_verdict",
        "ablation",
        ({"row": "paper_time", "scenario": "paper", "nominal": "mfipc"}, "filter_median_us"),
        verdict(lambda v: v <= 500.0),
    )


def _compare_rows(column: str, ours: str, theirs: str) -> Callable[[Any], str]:
    """The verdict "holds" when row ``ours`` has a smaller ``column`` than ``theirs``."""

    def f(rows: Any) -> str:
        by = {r["row"]: float(r[column]) for r in rows}
        return "holds" if by[ours] < by[theirs] else "fails"

    return f


_ablation_facts()
_fact(
    "rob.paper_time.max_u",
    "robustness",
    ({"filter": "paper_time"}, "max_abs_u"),
    fixed(2),
    "max",
)
_fact(
    "rob.paper_time.torque_verdict",
    "robustness",
    ({"filter": "paper_time"}, "max_abs_u"),
    verdict(lambda v: v <= 0.7 + 1e-9),
    "max",
)


# this project's method against IL-CBF in the claims file (reproduce/claims.json)
def _claims_verdict(test: Callable[[Mapping[str, Any], Mapping[str, Any]], bool]) -> Any:
    def f(methods: Any) -> str:
        return "holds" if test(methods["DHI-CBF + MFIPC"], methods["IL-CBF + MFIPC"]) else "fails"

    return f


def _recovers_faster(d: Mapping[str, Any], il: Mapping[str, Any]) -> bool:
    td, ti = d["recovery"][0]["recovery_time_s"], il["recovery"][0]["recovery_time_s"]
    return td is not None and (ti is None or td < ti)


_fact(
    "claims.dhi.riding_verdict",
    "claims",
    ("methods",),
    _claims_verdict(
        lambda d, il: (
            d["violations_in_conflict"] == 0
            and d["torque_increment_rms_in_conflict"] < il["torque_increment_rms_in_conflict"]
        )
    ),
    "raw",
)
_fact(
    "claims.dhi.recovery_verdict", "claims", ("methods",), _claims_verdict(_recovers_faster), "raw"
)
_fact(
    "claims.dhi.tracking_verdict",
    "claims",
    ("methods",),
    _claims_verdict(lambda d, il: d["rmse_outside_conflict_rad"] < il["rmse_outside_conflict_rad"]),
    "raw",
)
_fact("claims.dhi.violations_in_conflict", "claims", (*_DHI, "violations_in_conflict"), count)
_fact(
    "claims.il.violations_in_conflict",
    "claims",
    ("methods", "IL-CBF + MFIPC", "violations_in_conflict"),
    count,
)
# --------------------------------------------------------------------------- end of the ablation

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
    from scripts.comparison import markdown_table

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


def _ablation(rows: list[Mapping[str, Any]]) -> str:
    from scripts.ablation import summary_table

    return summary_table([dict(r) for r in rows])


def _ablation_scenarios(rows: list[Mapping[str, Any]]) -> str:
    from scripts.ablation import scenario_table

    return scenario_table([dict(r) for r in rows])


TABLES: dict[str, Table] = {
    t.name: t
    for t in (
        Table("comparison", "compare", _comparison),
        Table("rl", "rl", _rl),
        Table("robustness", "robustness", _robustness),
        Table("ablation", "ablation", _ablation),
        Table("ablation_scenarios", "ablation", _ablation_scenarios),
    )
}


# --------------------------------------------------------------------------- the docs' blocks
# Facts and sources of the rendered blocks of docs/ (templates docs/templates/<block>.md other
# than results.md): the reference pages quote only numbers read from committed files.
def _round_count(digits: int) -> Callable[[Any], str]:
    """``digits`` significant digits, as an integer with thousands separators (``-143,000``)."""

    def f(v: Any) -> str:
        v = float(v)
        if v == 0:
            return "0"
        return count(round(v, digits - 1 - math.floor(math.log10(abs(v)))))

    return f


def _mean_of(column: str, keep: Callable[[Mapping[str, Any]], bool], fmt: Callable[[Any], str]):
    """The mean of ``column`` over the rows that ``keep`` accepts (for an ``agg="raw"`` fact)."""

    def f(rows: Any) -> str:
        vals = [float(r[column]) for r in rows if keep(r)]
        if not vals:
            raise ValueError(f"no rows to average for {column!r}")
        return fmt(sum(vals) / len(vals))

    return f


def _best_row(column: str, show: str | None, fmt: Callable[[Any], str]) -> Callable[[Any], str]:
    """The row with the smallest ``column``: its ``show`` column, or the value itself."""

    def f(rows: Any) -> str:
        best = min(rows, key=lambda r: float(r[column]))
        return str(best[show]) if show else fmt(best[column])

    return f


def _returns(
    fn: Callable[[Mapping[str, Any]], float], fmt: Callable[[Any], str]
) -> Callable[[Any], str]:
    return lambda returns: fmt(fn(returns))


def _docs_blocks() -> tuple[list[Source], list[Fact]]:
    sources = [
        Source("probe", _B + "rl/probe/rows.csv", _B + "rl/probe/meta.json"),
        Source("probe_run", _B + "rl/probe/meta.json"),
        *(
            Source(f"design_shipped{s}", _B + f"robustness/design/shipped_seed{s}.json")
            for s in (5, 7, 9)
        ),
    ]
    facts: list[Fact] = []

    def fact(
        name: str,
        source: str,
        path: tuple[Any, ...],
        fmt: Any,
        agg: str = "one",
        scale: float = 1.0,
    ) -> None:
        facts.append(Fact(name, source, path, fmt, agg, scale))

    # docs/method_mfipc.md, "Measured" (filter/mfipc_50*, per-iteration curves)
    for agent, src in (
        ("mfipc", "mfipc50"),
        ("ilc", "mfipc50"),
        ("pd", "mfipc50"),
        ("mfipc-feasible", "variants"),
        ("ilc-feasible", "variants"),
        ("mfipc-paper", "variants"),
    ):
        sel = {"agent": agent, "scenario": "paper", "filter": "default"}
        base = f"doc.mfipc.{agent}"
        for it in (0, 1):
            fact(
                f"{base}.rmse{it}", src, ({**sel, "iteration": it}, "rmse_outside_conflict"), sci(3)
            )
        fact(f"{base}.rmse_last", src, (sel, "rmse_outside_conflict"), sci(3), "last")
        fact(f"{base}.exit_lead_mrad", src, (sel, "exit_lead"), sig(3), "last", 1e3)
        fact(f"{base}.overshoot", src, (sel, "overshoot"), sci(3), "last")
        fact(f"{base}.pre_share", src, (sel, "pre_conflict_share"), sig(2), "last")
        fact(f"{base}.rises", src, (sel, "rmse_outside_conflict"), count, "rises")
        fact(f"{base}.violations", src, (sel, "violation_count"), count, "sum")
        fact(f"{base}.max_u", src, (sel, "max_abs_torque"), sig(3), "max")

    # docs/method_rl.md, the reward's scale (rl/reward_scale/reward_scale.json)
    ret = ("returns",)
    for key, row, tracking in (
        ("pd", "PD (residual 0)", sig(2)),
        ("ilc", "ILC, iteration 21", sci(2)),
    ):
        fact(f"doc.reward.{key}.tracking", "reward_scale", (*ret, row, "env_tracking"), tracking)
        fact(f"doc.reward.{key}.effort", "reward_scale", (*ret, row, "env_effort"), sig(3))
    for key, row in (
        ("zero", "zero torque"),
        ("pd", "PD (residual 0)"),
        ("ilc", "ILC, iteration 21"),
    ):
        fact(f"doc.reward.{key}.log", "reward_scale", (*ret, row, "log_error"), _round_count(3))
    fact("doc.reward.zero.env", "reward_scale", (*ret, "zero torque", "env_total"), count)
    pd_, ilc_ = "PD (residual 0)", "ILC, iteration 21"
    fact(
        "doc.reward.rmse_ratio",
        "reward_scale",
        ret,
        _returns(
            lambda r: r[pd_]["rmse_outside_conflict"] / r[ilc_]["rmse_outside_conflict"],
            _round_count(1),
        ),
        "raw",
    )
    fact(
        "doc.reward.return_change_pct",
        "reward_scale",
        ret,
        _returns(lambda r: 100 * (1 - r[ilc_]["env_total"] / r[pd_]["env_total"]), fixed(0)),
        "raw",
    )

    # docs/method_rl.md, the probe (rl/probe/rows.csv, meta.json)
    for key in ("sac_log_error", "td3_log_error", "sac_env"):
        for it in (0, 1):
            rows = ({"agent": key, "iteration": it},)
            fact(
                f"doc.probe.{key}.paper{it}",
                "probe",
                ({"agent": key, "iteration": it, "scenario": "paper"}, "rmse_outside_conflict"),
                sci(2),
            )
            fact(
                f"doc.probe.{key}.random{it}",
                "probe",
                rows,
                _mean_of(
                    "rmse_outside_conflict",
                    lambda r: str(r["scenario"]).startswith("random"),
                    sci(2),
                ),
                "raw",
            )
        fact(
            f"doc.probe.{key}.decisions",
            "probe_run",
            ("checkpoints", key, "training_decisions"),
            count,
        )

    # docs/method_rl.md, the full-torque formulation (rl/table/table.csv)
    def torque_rows(rows: Any) -> Any:
        return [r for r in rows if str(r["agent"]).startswith("torque /")]

    plain = ({"filter": "none", "tasks": "paper"},)
    fact(
        "doc.rl.torque.best_paper",
        "rl",
        plain,
        lambda rows: _best_row("rmse_out_mean", None, sig(2))(torque_rows(rows)),
        "raw",
    )
    fact(
        "doc.rl.torque.best_agent",
        "rl",
        plain,
        lambda rows: _best_row("rmse_out_mean", "agent", str)(torque_rows(rows)),
        "raw",
    )
    fact("doc.rl.torque.rows", "rl", plain, lambda rows: count(len(torque_rows(rows))), "raw")

    # docs/method_filter.md, the fuzz of the shipped step (robustness/design/shipped_seed*.json)
    for s in (5, 7, 9):
        src = f"design_shipped{s}"
        fact(f"doc.design.s{s}.cases", src, ("cases",), count)
        fact(f"doc.design.s{s}.failures", src, ("failures",), count)
        fact(f"doc.design.s{s}.worst", src, ("worst", 0, "excess"), sig(2))
        for d in ("1", "2"):
            fact(f"doc.design.s{s}.delay{d}", src, ("by_delay", d, "failures"), count)
    return sources, facts


_DOC_SOURCES, _DOC_FACTS = _docs_blocks()
for _s in _DOC_SOURCES:
    if _s.name in SOURCES:  # pragma: no cover - a registry typo
        raise RuntimeError(f"two sources share the name {_s.name!r}")
    SOURCES[_s.name] = _s
for _f in _DOC_FACTS:
    if _f.name in FACTS:  # pragma: no cover - a registry typo
        raise RuntimeError(f"two facts share the name {_f.name!r}")
    FACTS[_f.name] = _f
# ------------------------------------------------------------------------ end of the docs' blocks


# --------------------------------------------------------------------------- the MFIPC estimator
# (filter/mfipc_estimator: `scripts/bench_mfipc.py --agent-set estimator`, per-iteration curves
# of paper-literal MFIPC, the converging variant, it with Ψ̂ frozen at Ψ̂_1, and P-type ILC, behind
# the default filter, without noise and with the "realistic" preset of scripts/compare.py)
_MFEST_FIRST = len(_F)
_MFEST = _B + "filter/mfipc_estimator/"
SOURCES["mfest"] = Source(
    "mfest", _MFEST + "bench_mfipc_curves.csv", _MFEST + "meta.json"
)  # fmt: skip
SOURCES["mfest_run"] = Source("mfest_run", _MFEST + "meta.json")
_MFEST_SCENARIOS = ("paper", "moving_boundary", "two_sided")
_MFEST_NOISES = ("none", "realistic")


def _signed_pct(v: Any) -> str:
    """A signed percentage with two significant digits: ``+0.32 %``, ``-6.1 %``, ``+122 %``."""
    v = float(v)
    return f"{v:+.0f} %" if abs(v) >= 100 else f"{v:+.2g} %"


def _pct(v: Any) -> str:
    """A percentage (of a value already scaled by 100) with two significant digits."""
    return f"{sig(2)(v)} %"


def _rmse_by(rows: Any) -> dict[tuple[str, str, str, int], float]:
    return {
        (str(r["noise"]), str(r["scenario"]), str(r["agent"]), int(r["iteration"])): float(
            r["rmse_outside_conflict"]
        )
        for r in rows
    }


def _rel(agent: str, base: str) -> Callable[[Any], str]:
    """100·(RMSE of ``agent`` / RMSE of ``base`` − 1) on rows of one noise, scenario, iteration."""

    def f(rows: Any) -> str:
        by = {str(r["agent"]): float(r["rmse_outside_conflict"]) for r in rows}
        return _signed_pct(100.0 * (by[agent] / by[base] - 1.0))

    return f


def _rel_range(agent: str, base: str) -> Callable[[Any], str]:
    """The smallest and largest 100·(RMSE of ``agent`` / RMSE of ``base`` − 1) over the
    scenarios and iterations ≥ 1 of the rows."""

    def f(rows: Any) -> str:
        by = _rmse_by(rows)
        vals = [
            100.0 * (v / by[(n, s, base, i)] - 1.0)
            for (n, s, a, i), v in by.items()
            if a == agent and i >= 1
        ]
        return f"{_signed_pct(min(vals))} to {_signed_pct(max(vals))}"

    return f


def _converges(rows: Any, yes: str = "holds", no: str = "fails") -> str:
    """``yes`` when one curve's RMSE outside the conflict ends below its iteration-1 value and
    never rises by more than 2 % from one iteration to the next from iteration 5 on."""
    c = sorted(rows, key=lambda r: int(r["iteration"]))
    ro = [float(r["rmse_outside_conflict"]) for r in c]
    rises = sum(1 for i in range(5, len(ro)) if ro[i] > 1.02 * ro[i - 1])
    return yes if ro[-1] < ro[1] and rises == 0 else no


def _frozen_worst(rows: Any) -> float:
    """The largest RMSE(frozen) / RMSE(adaptive) − 1 at the last iteration over the scenarios and
    noise presets of the rows."""
    by = _rmse_by(rows)
    last = max(k[3] for k in by)
    return max(
        v / by[(n, s, "mfipc", i)] - 1.0
        for (n, s, a, i), v in by.items()
        if a == "mfipc-frozen" and i == last
    )


def _estimator_matters(rows: Any) -> str:
    """The verdict "holds" when freezing Ψ̂ worsens the last iteration's RMSE by more than 2 % in
    some scenario and noise preset of the rows, else "fails"."""
    return "holds" if _frozen_worst(rows) > 0.02 else "fails"


def _estimator_facts() -> None:
    _fact("mfest.last_iteration", "mfest", ("iteration",), count, "max")
    _fact("mfest.violations", "mfest", ("violation_count",), count, "sum")
    _fact("mfest.curves", "mfest_run", ("curves",), count)
    _fact("mfest.jobs", "mfest_run", ("jobs",), count)
    _fact("mfest.wall_min", "mfest_run", ("wall_s",), sig(2), scale=1 / 60)
    _fact("mfest.cpu_min", "mfest_run", ("cpu_s",), sig(2), scale=1 / 60)
    for noise in _MFEST_NOISES:
        for scen in _MFEST_SCENARIOS:
            cur = {"noise": noise, "scenario": scen}
            base = f"mfest.{noise}.{scen}"
            for it in (10, 49):
                at = ({**cur, "iteration": it},)
                _fact(f"{base}.frozen_pct{it}", "mfest", at, _rel("mfipc-frozen", "mfipc"), "raw")
                _fact(f"{base}.ilc_pct{it}", "mfest", at, _rel("mfipc", "ilc"), "raw")
            for agent in ("mfipc-paper", "mfipc", "mfipc-frozen", "ilc"):
                sel = {**cur, "agent": agent}
                for it in (1, 10, 49):
                    _fact(
                        f"{base}.{agent}.rmse{it}", "mfest",
                        ({**sel, "iteration": it}, "rmse_outside_conflict"), sci(3),
                    )  # fmt: skip
                _fact(f"{base}.{agent}.rises", "mfest", (sel, "rmse_outside_conflict"), count,
                      "rises")  # fmt: skip
            for agent in ("mfipc-paper", "mfipc"):
                sel = {**cur, "agent": agent}
                _fact(
                    f"{base}.{agent}.psi_max_pct", "mfest", (sel, "psi_rel_change"), _pct, "max",
                    100.0,
                )  # fmt: skip
                _fact(
                    f"{base}.{agent}.psi_mean_pct", "mfest", (sel, "psi_rel_change_mean"), _pct,
                    "last", 100.0,
                )  # fmt: skip
        _fact(
            f"mfest.{noise}.frozen_range", "mfest", ({"noise": noise},),
            _rel_range("mfipc-frozen", "mfipc"), "raw",
        )  # fmt: skip
        _fact(
            f"mfest.{noise}.ilc_range", "mfest", ({"noise": noise},), _rel_range("mfipc", "ilc"),
            "raw",
        )  # fmt: skip
    # the two-verdict rows of the MFIPC claims (paper scenario, no noise)
    for key, agent in (("paper", "mfipc-paper"), ("project", "mfipc")):
        one = ({"noise": "none", "scenario": "paper", "agent": agent},)
        _fact(f"mfest.claim.learns.{key}", "mfest", one, _converges, "raw")
    _fact(
        "mfest.claim.estimator.paper",
        "mfest",
        ({"noise": "none", "scenario": "paper", "agent": "mfipc-paper"},),
        lambda rows: _converges(
            rows, "not measured (no frozen paper-literal run)", "not measurable"
        ),
        "raw",
    )
    _fact("mfest.claim.estimator.project", "mfest", (), _estimator_matters, "raw")
    _fact(
        "mfest.frozen_worst_pct49", "mfest", (),
        lambda rows: _signed_pct(100.0 * _frozen_worst(rows)), "raw",
    )  # fmt: skip


_estimator_facts()
for _f in _F[_MFEST_FIRST:]:
    if _f.name in FACTS:  # pragma: no cover - a registry typo
        raise RuntimeError(f"two facts share the name {_f.name!r}")
    FACTS[_f.name] = _f


def _estimator_table(rows: list[Mapping[str, Any]]) -> str:
    from scripts.bench_mfipc import estimator_table

    return estimator_table([dict(r) for r in rows])


TABLES["mfipc_estimator"] = Table("mfipc_estimator", "mfest", _estimator_table)
# --------------------------------------------------------------------------- end of the estimator
