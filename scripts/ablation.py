"""What keeps the joint inside? The safety filters' ingredients one at a time, on the Panda.

Rows are filters, each behind the same nominals on the same scenarios with the same seeds:

* the paper's method as printed: DHI-CBF ``reading="time"`` (eq. 26 with forward differences
  per sample) and ``reading="iteration"`` (Δ along iterations), and IL-CBF (Definition 3 /
  eq. 7, :func:`safety_filter.paper.il_cbf`), all on the paper's data model;
* this project's data model (:class:`safety_filter.DHICBFFilter`, docs/method_filter.md) with
  the barrier varied: the first-order CBF ``Γ_1(k+1) >= 0`` at constant α_1 = 1, 3, 10, 30 /s
  and with the braking curve as α_1; the second order with a constant α_1 (3 and 30 /s, no
  braking curve); the second order with the braking curve (the default), each with and without
  the look-ahead envelope on the bound (``look_ahead``).

Scenarios: ``paper`` (MuJoCo Panda, joint 1, 10 s) and perturbations of it taken from
``scripts/robustness.py``: position noise 1e-4 rad, a 3 kg payload (heavier joint), a fast
bound (0.40 + 0.05 sin 4πt rad, falling at up to 7.9 rad/s² against ≈ 1 available) and a
3-step input delay (an action-delay wrapper under the filter). Nominals: ``pd``
(agents.PDAgent), ``bang`` (full torque toward the bound) and ``mfipc`` (agents.MFIPCAgent
default, learning over its iterations).

Per cell: samples whose true position is past the bound by more than 1e-4 rad (``viol``, all
iterations) and the largest violation (rad); infeasible steps (the max-min fallback); in the
last iteration, the RMSE outside the conflict (the env's ``rmse_outside_conflict``: samples
where the reference itself is inside the bounds) and the mean gap to the bound during the
conflict (rad, true position); the filter's median step time over the median step time of the
unfiltered env measured in the same cell (``cost_ratio``; both on the Python backend, under
whatever load the machine had).

Usage::

    python -m scripts.ablation --jobs 2                    # the full grid
    python -m scripts.ablation --quick --out /tmp/abl      # a small grid

Writes ``ablation.csv`` (one row per cell) and ``ablation.json`` (the result file: provenance,
fingerprint, the summary the pages quote, the tables, the grid, wall and CPU time) to ``--out``
(default ``docs/benchmarks/ablation``).
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
import warnings
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from scripts.tables import write_csv

__all__ = [
    "NOMINALS",
    "RENAMED_SCENARIOS",
    "ROWS",
    "SCENARIOS",
    "Row",
    "Scenario",
    "main",
    "names_in_files",
    "run_cell",
    "scenario_of",
    "summarise",
    "summary_table",
]

TOLERANCE = 1e-4
"""A sample violates when the true position is past the bound by more than this (rad)."""


@dataclass(frozen=True)
class Row:
    """One filter of the ablation.

    Attributes:
        name: short key (CSV, ``--rows``).
        label: what the README calls it.
        group: "paper" (as printed), "order1" or "order2" (this project's data model).
        reading: the :mod:`safety_filter.paper` reading ("time", "iteration"), "ilcbf", or None
            (DHICBFFilter).
        options: DHICBFFilter options (``order``, ``alpha1``, ``axis``, ``look_ahead``).
    """

    name: str
    label: str
    group: str
    reading: str | None = None
    options: dict[str, Any] = field(default_factory=dict)


def _core_rows() -> list[Row]:
    rows: list[Row] = []
    for look in (True, False):
        suffix, la = ("", "look-ahead") if look else ("_nola", "no look-ahead")
        for a in (1.0, 3.0, 10.0, 30.0):
            rows.append(
                Row(
                    f"o1_a{a:g}{suffix}",
                    f"1st order, α₁ = {a:g}/s, {la}",
                    "order1",
                    options={"order": 1, "alpha1": a, "look_ahead": look},
                )
            )
        rows.append(
            Row(
                f"o1_braking{suffix}",
                f"1st order, braking α₁, {la}",
                "order1",
                options={"order": 1, "look_ahead": look},
            )
        )
        for a in (3.0, 30.0):
            rows.append(
                Row(
                    f"o2_a{a:g}{suffix}",
                    f"2nd order, α₁ = {a:g}/s, α₂ = 30/s, {la}",
                    "order2",
                    options={"alpha1": a, "look_ahead": look},
                )
            )
        rows.append(
            Row(
                f"o2_braking{suffix}",
                f"2nd order, braking α₁, α₂ = 30/s, {la}" + (" (default)" if look else ""),
                "order2",
                options={"look_ahead": look},
            )
        )
    return rows


ROWS: dict[str, Row] = {
    r.name: r
    for r in [
        Row("paper_time", "DHI-CBF as printed (reading time)", "paper", reading="time"),
        Row("paper_iteration", "DHI-CBF, iteration reading", "paper", reading="iteration"),
        Row("ilcbf", "IL-CBF as printed", "paper", reading="ilcbf"),
        *(
            Row(
                f"ilcbf_dm_a{round(10 * a):02d}",
                f"IL-CBF (1st order along iterations) on this data model, α = {a:g}",
                "order1",
                options={"order": 1, "alpha1": a, "axis": "iteration"},
            )
            for a in (0.1, 0.5)
        ),
        *_core_rows(),
    ]
}
"""The filters, in table order."""


def fast_upper_bound(t: NDArray[np.float64]) -> NDArray[np.float64]:
    """0.40 + 0.05 sin(4πt) rad: a bound that falls faster than the joint can brake."""
    return 0.40 + 0.05 * np.sin(4.0 * np.pi * np.asarray(t))


@dataclass(frozen=True)
class Scenario:
    """The paper scenario with at most one perturbation (env options, or an input delay)."""

    name: str
    """The slug (``--scenarios``, the CSV's ``scenario`` column)."""
    label: str
    """What the tables call it."""
    env_options: dict[str, Any] = field(default_factory=dict)
    delay: int = 0


SCENARIOS: dict[str, Scenario] = {
    s.name: s
    for s in [
        Scenario("paper", "paper"),
        Scenario("noise_1e-4", "noise 1e-4", {"measurement_noise": 1e-4}),
        Scenario("payload_3kg", "payload 3 kg", {"payload_mass": 3.0}),
        Scenario("fast_bound", "fast bound", {"upper_bound": fast_upper_bound}),
        Scenario("delay_3", "delay 3", delay=3),
    ]
}
"""``paper`` and four perturbations of ``scripts/robustness.py``'s families on the MuJoCo Panda."""

RENAMED_SCENARIOS: dict[str, str] = {
    s.label: s.name for s in SCENARIOS.values() if s.label != s.name
}
"""Former scenario names (with spaces), as result files written before the slugs hold them: read
from files through :func:`scenario_of`; on the command line they are refused with the slug."""


def scenario_of(name: str) -> Scenario:
    """The scenario a result file's ``scenario`` column names (a slug, or a former name)."""
    return SCENARIOS[RENAMED_SCENARIOS.get(name, name)]


def names_in_files(slug: str) -> tuple[str, ...]:
    """Every name a result file may hold for scenario ``slug`` (the slug, then its former
    name), for code that reads either."""
    return (slug, *[old for old, new in RENAMED_SCENARIOS.items() if new == slug])


NOMINALS = ("pd", "bang", "mfipc")
"""``pd``: agents.PDAgent (defaults); ``bang``: full torque toward the bound; ``mfipc``:
agents.MFIPCAgent (defaults), the learning agent whose RMSE is reported."""

QUICK: dict[str, Any] = {
    "rows": ["paper_time", "o1_a3", "o1_a30", "o2_a30", "o2_braking", "o2_braking_nola"],
    "scenarios": ["paper", "fast_bound"],
    "nominals": ["bang", "mfipc"],
    "iterations": 1,
    "learning_iterations": 2,
}


def _make_env(row: Row, scenario: Scenario, duration: float | None) -> tuple[Any, Any]:
    """The cell's env and the :class:`~panda_ilc_env.wrappers.StepTimer` on its bare step
    (the filter's cost is compared with it in the same cell)."""
    import gymnasium as gym

    import panda_ilc_env  # noqa: F401
    from panda_ilc_env.wrappers import StepTimer
    from safety_filter import DHICBFSafetyFilter, SafetyFilterWrapper

    opts = dict(scenario.env_options)
    if duration is not None:
        opts["duration"] = duration
    timer = StepTimer(gym.make("PandaILC-v0", scenario="paper", **opts))
    env: Any = timer
    if scenario.delay:
        env = ActionDelay(env, scenario.delay)
    if row.reading == "ilcbf":
        from safety_filter.paper import PaperFilterFactory

        return SafetyFilterWrapper(env, PaperFilterFactory(il_cbf=True)), timer
    if row.reading is not None:
        return DHICBFSafetyFilter(env, reading=row.reading), timer
    # every row of the data model on the Python reference: costs compare like with like
    return DHICBFSafetyFilter(env, backend="python", **row.options), timer


class ActionDelay(gym.Wrapper[Any, Any, Any, Any]):
    """The plant applies each input ``delay`` steps after it was sent (zero torque until then),
    as a real actuator loop would; a filter above it is not told."""

    def __init__(self, env: Any, delay: int) -> None:
        super().__init__(env)
        self.delay = delay
        self._pipe: deque[Any] = deque()

    def reset(self, **kwargs: Any) -> Any:
        shape: Any = self.env.action_space.shape
        self._pipe = deque(np.zeros(shape) for _ in range(self.delay))
        return self.env.reset(**kwargs)

    def step(self, action: Any) -> Any:
        self._pipe.append(np.asarray(action, dtype=np.float64).copy())
        return self.env.step(self._pipe.popleft())


def _nominal(name: str, env: Any) -> Any:
    """The cell's agent: agents.PDAgent, agents.MFIPCAgent, or full torque toward the bound."""
    from agents import CallableAgent
    from agents.registry import make_agent

    if name in ("pd", "mfipc"):
        return make_agent(name, env)
    if name == "bang":
        base = env.unwrapped
        task = base.task
        umax = np.asarray(base.torque_limit, dtype=np.float64)
        up, lo = task.upper, task.lower
        mid = np.where(np.isfinite(up) & np.isfinite(lo), 0.5 * (up + lo), 0.0)
        toward_up = np.isfinite(up) & (~np.isfinite(lo) | (task.reference >= mid))
        sign = np.where(toward_up, 1.0, -1.0)
        return CallableAgent(lambda obs, k: sign[min(k, sign.shape[0] - 1)] * umax)
    from agents.errors import UnknownComponentError

    raise UnknownComponentError("nominal", name, NOMINALS)


def run_cell(
    row: str,
    scenario: str,
    nominal: str,
    iterations: int,
    seed: int = 0,
    duration: float | None = None,
) -> dict[str, Any]:
    """One cell: ``iterations`` iterations of ``nominal`` behind filter ``row`` on ``scenario``."""
    from agents import run_iteration
    from agents.errors import UnknownComponentError
    from agents.loop import IterationTrace
    from safety_filter import SafetyFilterWarning

    if row not in ROWS:
        raise UnknownComponentError("filter row", row, list(ROWS))
    if scenario not in SCENARIOS:
        raise UnknownComponentError("scenario", scenario, list(SCENARIOS))
    r, sc = ROWS[row], SCENARIOS[scenario]
    t0, c0 = time.perf_counter(), time.process_time()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SafetyFilterWarning)
        env, timer = _make_env(r, sc, duration)
        base = env.unwrapped
        agent = _nominal(nominal, env)
        trace = IterationTrace(base.horizon, base.n_joints)
        env_ns: list[int] = []
        n_viol = infeasible = 0
        max_v = 0.0
        for it in range(iterations):
            metrics = run_iteration(env, agent, seed=seed if it == 0 else None, trace=trace,
                                    callback=lambda rec: env_ns.append(timer.last_ns))  # fmt: skip
            v = trace.violation[: trace.steps]
            n_viol += int(np.count_nonzero(v > TOLERANCE))
            max_v = max(max_v, float(v.max(initial=0.0)))
            infeasible += int(np.count_nonzero(trace.fallback[: trace.steps]))
        traj = base.trajectory()  # the last iteration's true trajectory
    conflict = base.task.conflict.any(axis=1)
    y = traj["output_true"]
    gap = np.minimum(traj["upper"] - y, y - traj["lower"]).min(axis=1)
    sel = conflict[: gap.shape[0]]
    filt = env.timing_stats()
    env_us = statistics.median(env_ns) / 1e3
    out = {
        "row": row,
        "label": r.label,
        "group": r.group,
        "scenario": scenario,
        "nominal": nominal,
        "iterations": iterations,
        "steps": trace.steps,
        "viol": n_viol,
        "max_violation": max_v,
        "infeasible_steps": infeasible,
        "rmse_outside_conflict_last": float(metrics["rmse_outside_conflict"]),
        "gap_conflict_last": float(np.mean(gap[sel])) if sel.any() else math.nan,
        "filter_median_us": filt["median_us"],
        "env_median_us": env_us,
        "cost_ratio": filt["median_us"] / env_us,
        "wall_s": time.perf_counter() - t0,
        "cpu_s": time.process_time() - c0,
    }
    env.close()
    return out


def _star(c: tuple[Any, ...]) -> dict[str, Any]:
    return run_cell(*c)


def _print(r: dict[str, Any]) -> None:
    print(
        f"{r['row']:18s} {r['scenario']:13s} {r['nominal']:6s} viol={r['viol']:6d} "
        f"max={r['max_violation']:.2e} infeas={r['infeasible_steps']:5d} "
        f"rmse={r['rmse_outside_conflict_last']:.2e} gap={r['gap_conflict_last']:.2e} "
        f"cost={r['cost_ratio']:.2f} ({r['wall_s']:.1f} s)",
        flush=True,
    )


def _fmt(x: float, digits: int = 2) -> str:
    if not math.isfinite(x):
        return "–"
    return "0" if x == 0 else f"{x:.{digits - 1}e}"


def _per_filter(rows: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Per filter row: cells with violations / cells, violating samples, largest violation,
    infeasible steps (all scenarios and nominals); the learning agent's RMSE outside the
    conflict and gap during the conflict on ``paper`` (its last iteration); the median cost
    ratio over the cells."""
    order = [name for name in ROWS if any(r["row"] == name for r in rows)]
    out = []
    for name in order:
        sel = [r for r in rows if r["row"] == name]
        learn = [r for r in sel if r["nominal"] == "mfipc" and r["scenario"] == "paper"]
        out.append(
            {
                "row": name,
                "label": ROWS[name].label,
                "group": ROWS[name].group,
                "cells": len(sel),
                "cells_violating": sum(int(r["viol"]) > 0 for r in sel),
                "viol": sum(int(r["viol"]) for r in sel),
                "max_violation": max(float(r["max_violation"]) for r in sel),
                "infeasible_steps": sum(int(r["infeasible_steps"]) for r in sel),
                "rmse_paper_mfipc": float(learn[0]["rmse_outside_conflict_last"])
                if learn
                else math.nan,
                "gap_paper_mfipc": float(learn[0]["gap_conflict_last"]) if learn else math.nan,
                "cost_ratio": statistics.median(float(r["cost_ratio"]) for r in sel),
            }
        )
    return out


def summary_table(rows: Sequence[dict[str, Any]]) -> str:
    """Per filter row as a Markdown table (see :func:`_per_filter`)."""
    lines = [
        "| filter | cells violating | samples > 1e-4 rad | max violation (rad) | "
        "infeasible steps | MFIPC RMSE outside conflict (rad) | MFIPC gap in conflict (rad) | "
        "cost / env step |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for s in _per_filter(rows):
        lines.append(
            f"| {s['label']} | {s['cells_violating']}/{s['cells']} | {s['viol']} | "
            f"{_fmt(s['max_violation'])} | {s['infeasible_steps']} | "
            f"{_fmt(s['rmse_paper_mfipc'], 3)} | {_fmt(s['gap_paper_mfipc'])} | "
            f"{s['cost_ratio']:.1f} |"
        )
    return "\n".join(lines)


def scenario_table(rows: Sequence[dict[str, Any]]) -> str:
    """Per filter (rows) and scenario (columns): violating samples over all nominals and the
    largest violation (rad)."""
    scen = [s for s in SCENARIOS if any(scenario_of(r["scenario"]).name == s for r in rows)]
    order = [name for name in ROWS if any(r["row"] == name for r in rows)]
    labels = [SCENARIOS[s].label for s in scen]
    lines = ["| filter | " + " | ".join(labels) + " |", "|---" * (len(scen) + 1) + "|"]
    for name in order:
        cells = []
        for s in scen:
            sel = [r for r in rows if r["row"] == name and scenario_of(r["scenario"]).name == s]
            if not sel:
                cells.append("–")
                continue
            n = sum(int(r["viol"]) for r in sel)
            worst = max(float(r["max_violation"]) for r in sel)
            cells.append(f"{n}, {_fmt(worst)}")
        lines.append(f"| {ROWS[name].label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


_ROW_FACTS: dict[str, tuple[str, ...]] = {
    "paper_time": ("viol", "bad", "cells", "max", "cost"),
    "paper_iteration": ("viol", "bad", "cells"),
    "ilcbf": ("viol", "bad", "cells"),
    "ilcbf_dm_a01": ("viol", "bad", "cells", "max", "safe", "infeasible"),
    "ilcbf_dm_a05": ("viol", "bad", "max", "safe"),
    "o1_a1": ("viol", "safe", "rmse"),
    "o1_a3": ("viol", "safe", "rmse", "gap_mrad"),
    "o1_a10": ("viol", "bad", "max", "safe"),
    "o1_a30": ("viol", "bad", "max", "safe", "rmse"),
    "o1_braking": ("viol", "safe", "rmse", "infeasible"),
    "o2_a3": ("viol",),
    "o2_a30": ("viol", "bad"),
    "o2_braking": ("viol", "rmse", "gap_mrad", "infeasible", "cost"),
}
"""What the pages quote of each row (all scenarios and nominals; rmse and gap: MFIPC's last
iteration on paper)."""
_FAST_FACTS: dict[str, tuple[str, ...]] = {
    "o1_a3": ("viol",),
    "o1_a3_nola": ("viol", "max"),
    "o1_braking_nola": ("viol", "max"),
    "o2_braking": ("infeasible",),
    "o2_braking_nola": ("viol", "infeasible"),
}
"""What the pages quote of each row on the fast bound (all nominals)."""


def _stat(rows: Sequence[Mapping[str, Any]], stat: str) -> Any:
    learn = [r for r in rows if r["nominal"] == "mfipc" and r["scenario"] == "paper"]
    viol = [int(r["viol"]) for r in rows]
    return {
        "viol": lambda: sum(viol),
        "bad": lambda: sum(v > 0 for v in viol),
        "cells": lambda: len(rows),
        "max": lambda: max(float(r["max_violation"]) for r in rows),
        "infeasible": lambda: sum(int(r["infeasible_steps"]) for r in rows),
        "safe": lambda: "safe" if sum(viol) == 0 else "unsafe",
        "cost": lambda: max(float(r["cost_ratio"]) for r in rows),
        "rmse": lambda: float(learn[0]["rmse_outside_conflict_last"]),
        "gap_mrad": lambda: 1e3 * float(learn[0]["gap_conflict_last"]),
    }[stat]()


def summarise(rows: Sequence[Mapping[str, Any]], meta: Mapping[str, Any]) -> dict[str, Any]:
    """The ablation's summary, verdict and tables (the result file's ``summary``, ``verdicts``,
    ``tables``): the values the pages quote, from the cells' rows and the run's settings."""
    fast = next(n for n, s in SCENARIOS.items() if s.env_options.get("upper_bound") is
                fast_upper_bound)  # fmt: skip
    by_row = {n: [r for r in rows if r["row"] == n] for n in ROWS}
    summary: dict[str, Any] = {
        "cells": len(rows),
        "wall_min": meta["wall_s"] / 60,
        "cpu_min": meta["cpu_s"] / 60,
        "jobs": meta["jobs"],
        "iterations": meta["grid"]["iterations"],
        "learning_iterations": meta["grid"]["learning_iterations"],
    }
    learns = {r["row"] for r in rows if r["nominal"] == "mfipc" and r["scenario"] == "paper"}
    for name, stats in _ROW_FACTS.items():
        if by_row[name]:  # (MFIPC's columns only where it ran on paper)
            summary[name] = {s: _stat(by_row[name], s) for s in stats
                             if name in learns or s not in ("rmse", "gap_mrad")}  # fmt: skip
    for name, stats in _FAST_FACTS.items():
        sel = [r for r in by_row[name] if r["scenario"] in names_in_files(fast)]
        if sel:
            summary.setdefault(name, {})["fast"] = {s: _stat(sel, s) for s in stats}
    # IL-CBF's best reading: the paper's claims compare with it where one keeps the bound
    il = {n: by_row[n] for n in ROWS if n.startswith("ilcbf") and by_row[n]}
    verdicts = {}
    if il:
        from scripts.provenance import verdict

        best = min(il, key=lambda n: (_stat(il[n], "viol"), _stat(il[n], "max")))
        summary["ilcbf_best"] = {"label": ROWS[best].label, "viol": _stat(il[best], "viol"),
                                 "cells": len(il[best]), "bad": _stat(il[best], "bad")}  # fmt: skip
        verdicts["ilcbf_keeps_bound"] = verdict(
            any(_stat(v, "viol") == 0 for v in il.values()),
            "some reading of IL-CBF has no sample past the bound in any cell",
            {n: _stat(v, "viol") for n, v in il.items()}, 0,
        )  # fmt: skip
    tables = {"rows": summary_table(rows), "scenarios": scenario_table(rows)}
    return {"summary": summary, "verdicts": verdicts, "tables": tables}


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``panda-ilc ablation``."""
    from scripts.arguments import name_of

    p.add_argument(
        "--rows", nargs="+", type=name_of("filter row", ROWS), default=None, metavar="ROW",
        help=f"filters ({', '.join(ROWS)})",
    )  # fmt: skip
    p.add_argument(
        "--scenarios", nargs="+", type=name_of("scenario", SCENARIOS, RENAMED_SCENARIOS),
        default=None, metavar="NAME", help=f"scenarios ({', '.join(SCENARIOS)})",
    )  # fmt: skip
    p.add_argument(
        "--nominals", nargs="+", type=name_of("nominal", NOMINALS), default=None, metavar="NAME",
        help=f"nominals ({', '.join(NOMINALS)})",
    )  # fmt: skip
    p.add_argument(
        "--iterations", type=int, default=2, help="iterations per pd/bang cell (default 2)"
    )
    p.add_argument(
        "--learning-iterations",
        type=int,
        default=5,
        help="iterations per mfipc cell (default 5)",
    )
    p.add_argument("--seed", type=int, default=0, help="reset seed of every cell (default 0)")
    p.add_argument(
        "--duration",
        type=float,
        default=None,
        help="iteration length (s) instead of the scenario's 10 s (for tests)",
    )
    p.add_argument("--jobs", type=int, default=1, help="worker processes (default 1)")
    p.add_argument(
        "--quick",
        action="store_true",
        help="a small grid: 6 filters x 2 scenarios x (bang 1 iteration, mfipc 2)",
    )
    p.add_argument("--out", default="docs/benchmarks/ablation", help="output folder")


def main(args: argparse.Namespace) -> int:
    """Run the grid and write the CSV and the result file."""
    out = Path(args.out)
    q = QUICK if args.quick else {}
    rows = args.rows or q.get("rows") or list(ROWS)
    scenarios = args.scenarios or q.get("scenarios") or list(SCENARIOS)
    nominals = args.nominals or q.get("nominals") or list(NOMINALS)
    iters = int(q.get("iterations", args.iterations))
    learn_iters = int(q.get("learning_iterations", args.learning_iterations))
    from scripts.provenance import provenance, script_arguments, write_result

    prov = provenance(["python", "-m", "scripts.ablation", *script_arguments(args, "ablation")])
    meta: dict[str, Any] = {"grid": {
        "rows": {name: {"label": ROWS[name].label, **ROWS[name].options} for name in rows},
        "scenarios": scenarios,
        "nominals": nominals,
        "iterations": iters,
        "learning_iterations": learn_iters,
        "seed": args.seed,
        "duration": args.duration,
        "tolerance_rad": TOLERANCE,
    }}  # fmt: skip
    # the paper's readings are the slowest cells: first, so the workers end together
    cells = [
        (r, s, n, learn_iters if n == "mfipc" else iters, args.seed, args.duration)
        for r in sorted(rows, key=lambda x: ROWS[x].group != "paper")
        for s in scenarios
        for n in nominals
    ]
    t0 = time.perf_counter()
    from scripts.sweep import map_jobs

    results: list[dict[str, Any]] = []
    for res in map_jobs(_star, cells, args.jobs):
        results.append(res)
        _print(res)
    order = {name: i for i, name in enumerate(ROWS)}
    scen = {name: i for i, name in enumerate(SCENARIOS)}
    results.sort(key=lambda r: (order[r["row"]], scen[r["scenario"]], NOMINALS.index(r["nominal"])))
    write_csv(out / "ablation.csv", results)
    meta.update(wall_s=time.perf_counter() - t0, cpu_s=sum(r["cpu_s"] for r in results),
                jobs=args.jobs, cells=len(results))  # fmt: skip
    write_result(out / "ablation.json", "abl", prov=prov, module="scripts.ablation",
                 **summarise(results, meta), data_files=["ablation.csv"], **meta)  # fmt: skip
    print(summary_table(results))
    print(f"{len(results)} cells in {meta['wall_s']:.0f} s wall, {meta['cpu_s']:.0f} s CPU; "
          f"results in {out}")  # fmt: skip
    return 0


if __name__ == "__main__":
    import sys

    from scripts.cli import main as cli_main

    sys.exit(cli_main(["ablation", *sys.argv[1:]]))
