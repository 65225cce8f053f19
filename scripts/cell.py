"""One cell of ``panda-ilc compare``: an agent behind a filter on a scenario from one trial seed.

Per cell (agent, filter, scenario, seed) :func:`run_cell` plays ``iterations`` ILC iterations of
PandaILC-v0 from a seeded reset (:func:`agents.base.run_iteration` with a per-step callback) and
reports the env's metrics per iteration, the filter's bookkeeping, and the timings: ``agent.act``,
the filtered env step, and the bare env step inside the filter (a
:class:`~panda_ilc_env.wrappers.StepTimer` directly on the env). :func:`summarise_cell` reduces
them to the comparison-table fields.

Components come from :mod:`agents.registry`. A component that is not available here, or whose
factory raises :class:`~agents.errors.IncompatibleComponentError` when it is built (an SB3
checkpoint trained for another joint count or observation size), makes the cell "not
available" (:class:`ComponentIncompatible`), never faked. Any other exception (while building,
or while the cell steps: an agent returning NaN, a filter rejecting its input, a bug) fails the
cell with its traceback.
"""

from __future__ import annotations

import datetime as _dt
import math
import time
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agents.base import StepRecord, run_iteration
from agents.errors import IncompatibleComponentError, UnknownComponentError
from agents.registry import available, get
from scripts.provenance import code_fingerprint, git_describe, machine_description
from scripts.sweep import ARRAYS_KEY, CellUnavailable, progress

__all__ = [
    "RMSE_TARGET",
    "TIMINGS",
    "ComponentIncompatible",
    "build_configs",
    "run_cell",
    "summarise_cell",
]

TIMINGS = ("steps", "iteration")
"""What a cell times: every step (agent and filter apart; the Python loop) or whole iterations
(the loop may run compiled)."""

RMSE_TARGET = 1e-3
"""The tracking target (rad) of the "iterations to reach" column."""


class ComponentIncompatible(CellUnavailable):
    """The cell's agent or filter says explicitly that it cannot serve this env (an
    :class:`~agents.errors.IncompatibleComponentError` at build time, e.g. a policy for another
    joint count): the cell is "not available", not failed; nothing else is treated this way."""


def build_configs(
    agents: Sequence[str],
    filters: Sequence[str],
    scenarios: Sequence[str],
    seeds: Sequence[int],
    iterations: int,
    *,
    duration: float | None = None,
    env_kwargs: Mapping[str, float] | None = None,
    trajectory: bool = False,
    code: str | None = None,
    timing: str = "steps",
) -> list[dict[str, Any]]:
    """The cell configs of a grid, in table order (scenario, agent, filter, seed).

    ``code`` is the source fingerprint to key the cells with (default: the current code's);
    ``timing`` "steps" or "iteration" (see :func:`run_cell`; only "iteration" enters the key).
    """
    if timing not in TIMINGS:
        raise ValueError(f"unknown timing {timing!r}; valid: {', '.join(TIMINGS)}")
    code = code or code_fingerprint()
    extra = {"timing": timing} if timing != "steps" else {}
    return [
        {
            "agent": a,
            "filter": f,
            "scenario": sc,
            "seed": int(s),
            "iterations": int(iterations),
            "duration": duration,
            "env": dict(env_kwargs or {}),
            "trajectory": trajectory,
            "code": code,
            **extra,
        }
        for sc in scenarios
        for a in agents
        for f in filters
        for s in seeds
    ]


class _TimedAgent:
    """The agent with each ``act`` timed into :attr:`last_ns` (ns)."""

    def __init__(self, agent: Any) -> None:
        self.agent = agent
        self.last_ns = 0

    def start_iteration(self, env: Any) -> None:
        self.agent.start_iteration(env)

    def act(self, observation: Any, step: int) -> Any:
        t0 = time.perf_counter_ns()
        u = self.agent.act(observation, step)
        self.last_ns = time.perf_counter_ns() - t0
        return u

    def end_iteration(self, env: Any, metrics: Mapping[str, float]) -> None:
        self.agent.end_iteration(env, metrics)


def _median(a: NDArray[Any]) -> float:
    return float(np.median(a)) if a.size else float("nan")


def _build(config: Mapping[str, Any], timed: bool = True) -> tuple[Any, Any, Any, Any]:
    """The cell's bare env, its step timer, the filtered-and-timed env and the agent (without
    ``timed``: no step timers, the timer is None)."""
    from panda_ilc_env import PandaILCEnv
    from panda_ilc_env.wrappers import StepTimer

    try:
        agent_spec, filter_spec = get("agent", config["agent"]), get("filter", config["filter"])
    except UnknownComponentError as exc:
        raise CellUnavailable(str(exc)) from None
    for spec, what in ((agent_spec, "agent"), (filter_spec, "filter")):
        ok, why = available(spec)
        if not ok:
            raise CellUnavailable(f"{what} {spec.name!r} not available: {why}")
    seed = int(config["seed"])
    base = PandaILCEnv(
        config["scenario"], duration=config.get("duration"), **dict(config.get("env") or {})
    )
    bare = StepTimer(base) if timed else None
    try:
        env = StepTimer(filter_spec.build(bare, seed)) if timed else filter_spec.build(base, seed)
        agent = agent_spec.build(env, seed)
    except (ComponentIncompatible, IncompatibleComponentError) as exc:
        # the only build failure that is not an error
        raise ComponentIncompatible(
            f"{config['agent']} + {config['filter']} cannot be built for scenario "
            f"{config['scenario']!r}: {exc}"
        ) from exc
    return base, bare, env, agent


def run_cell(config: Mapping[str, Any], *, show_progress: bool = False) -> dict[str, Any]:
    """Run one cell (module-level, so worker processes can pickle it).

    ``config`` keys: agent, filter, scenario, seed, iterations, duration (s or None for the
    scenario's), env (extra PandaILCEnv keyword arguments), trajectory (store the last
    iteration's arrays), code (the source fingerprint, only part of the key).
    ``show_progress`` draws an iteration progress bar (not part of the config: it does not
    change the result). ``timing``: "steps" (default: every step timed, agent and filter apart,
    on run_iteration's Python loop) or "iteration" (only whole iterations timed, so the loop may
    run compiled, :mod:`agents.loop`; the per-step cost columns are then empty).
    """
    from agents.loop import IterationTrace, loop_backend

    started = time.perf_counter()
    commit = git_describe()  # at the start: the code this cell imports, not what lands during it
    timed = config.get("timing", "steps") == "steps"
    base, bare, env, agent = _build(config, timed)
    seed, iterations, T = int(config["seed"]), int(config["iterations"]), base.horizon
    # what the filter did, on either path; u(k) acts on y(k+1): step k is judged by sample k+1
    trace = IterationTrace(T, base.n_joints)
    outside = ~np.asarray(base.task.conflict[1:], dtype=bool)
    ns = np.zeros((3, T), dtype=np.int64)  # act, filtered step, bare step (ns)
    if timed:
        agent = _TimedAgent(agent)

        def record(r: StepRecord) -> None:
            if r.step < T:
                ns[:, r.step] = agent.last_ns, env.last_ns, bare.last_ns

    loop = loop_backend(env, agent, "python" if timed else "auto")
    per_iter: list[dict[str, Any]] = []
    timing: list[dict[str, Any]] = []
    label = f"{config['agent']}/{config['filter']}/{config['scenario']}/s{seed}"
    # No except here: an exception while the cell steps (an agent returning NaN, a filter
    # rejecting its nominal input, a bug) is an error of this cell, reported with its traceback.
    with progress(iterations, label, enabled=show_progress, leave=False) as bar:
        for i in range(iterations):
            t_it = time.perf_counter()
            metrics: dict[str, Any] = run_iteration(env, agent, seed=seed if i == 0 else None,
                                                    callback=record if timed else None,
                                                    trace=trace)  # fmt: skip
            t_it = time.perf_counter() - t_it
            n = min(trace.steps, T)
            metrics["steps"] = trace.steps
            metrics["unstable"] = base.memory.last(complete_only=False).status == "unstable"
            _filter_stats(metrics, trace.active, trace.fallback, np.abs(trace.correction),
                          outside, n)  # fmt: skip
            per_iter.append(metrics)
            if timed:
                act, step, inner = ns[0, :n], ns[1, :n], ns[2, :n]
                overhead, cycle = step - inner, act + step - inner
                timing.append({
                    "bare_step_us": _median(inner) / 1e3, "filtered_step_us": _median(step) / 1e3,
                    "filter_us": _median(overhead) / 1e3,
                    "filter_p99_us": float(np.percentile(overhead, 99)) / 1e3,
                    "act_us": _median(act) / 1e3, "cycle_us": _median(cycle) / 1e3,
                    "cycle_p99_us": float(np.percentile(cycle, 99)) / 1e3, "iteration_s": t_it,
                })  # fmt: skip
            else:
                timing.append({"iteration_s": t_it, "loop": loop.backend})
            bar.update()
            bar.set_postfix_str(f"rmse {metrics['rmse_outside_conflict']:.2e}")
    extra = {} if timed else {"loop": loop.backend, "loop_reason": loop.reason}
    result = _result(base, per_iter, timing, started, commit, **extra)
    if config.get("trajectory"):
        n = min(trace.steps, T)
        result[ARRAYS_KEY] = _arrays(base, n, trace.nominal, trace.violation)
        if timed:
            result[ARRAYS_KEY].update(act_ns=ns[0, :n].copy(), step_ns=ns[1, :n].copy(),
                                      bare_step_ns=ns[2, :n].copy())  # fmt: skip
    env.close()
    return result


def _result(
    base: Any,
    per_iter: list[dict[str, Any]],
    timing: list[dict[str, Any]],
    started: float,
    commit: str,
    **extra: Any,
) -> dict[str, Any]:
    """A cell's result from its per-iteration metrics and timings."""
    return {
        "iterations": per_iter,
        "timing": timing,
        "summary": summarise_cell(per_iter, timing),
        "conflict_windows": base.task.conflict_windows(),
        "violation_tolerance": base.violation_tolerance,
        "machine": machine_description(),
        "cell_seconds": time.perf_counter() - started,
        **extra,
        "git": commit,
        "finished_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
    }


def _arrays(base: Any, n: int, nominal: Any, violation: Any) -> dict[str, Any]:
    """The last iteration's arrays of its first ``n`` steps."""
    traj = base.trajectory()
    return {
        "time": traj["time"],
        "output": traj["output_true"],
        "output_measured": traj["output"],
        "reference": traj["reference"],
        "upper": traj["upper"],
        "lower": traj["lower"],
        "input": traj["input"],
        "nominal": nominal[:n].copy(),
        "conflict": base.task.conflict[: n + 1].copy(),
        "violation": violation[:n].copy(),
        "torque_limit": base.torque_limit.copy(),
    }


def _filter_stats(
    metrics: dict[str, Any], active: Any, fallback: Any, correction: Any, outside: Any, n: int
) -> None:
    """The filter's bookkeeping of one iteration's first ``n`` steps into ``metrics``."""
    metrics["filter_active_steps"] = int(np.count_nonzero(active[:n]))
    metrics["filter_fallback_steps"] = int(np.count_nonzero(fallback[:n]))
    metrics["filter_mean_correction_outside_conflict"] = (
        float(np.mean(correction[:n][outside[:n]])) if outside[:n].any() else 0.0
    )
    metrics["filter_max_correction"] = float(np.max(correction[:n], initial=0.0))


def _finite(x: Any) -> float:
    return float(x) if x is not None and math.isfinite(float(x)) else float("nan")


def summarise_cell(
    per_iter: Sequence[Mapping[str, Any]], timing: Sequence[Mapping[str, Any]]
) -> dict[str, Any]:
    """The comparison-table fields of one cell from its per-iteration metrics and timings.

    ``iterations_to_target`` is the iteration (1 = the first) from which
    ``rmse_outside_conflict`` stays at or below :data:`RMSE_TARGET` to the last iteration; None
    means never (including runs that touch the target and then leave it). The filter cost is
    the median over iterations of (median filtered step / median bare step), both timed in the
    same steps.
    """
    rmse = [_finite(m.get("rmse_outside_conflict")) for m in per_iter]
    # Reached = at or below the target from that iteration on: a run that touches the target
    # once and then diverges has not learned it.
    reach = None
    for i in range(len(rmse) - 1, -1, -1):
        if not rmse[i] <= RMSE_TARGET:
            break
        reach = i + 1
    ratios = [
        _finite(t["filtered_step_us"]) / _finite(t["bare_step_us"])
        for t in timing
        if _finite(t.get("bare_step_us")) > 0
    ]
    return {
        "final_rmse_outside_conflict": rmse[-1] if rmse else float("nan"),
        "final_rmse": _finite(per_iter[-1].get("rmse")) if per_iter else float("nan"),
        "iterations_to_target": reach,
        "violation_count": int(sum(int(m.get("violation_count") or 0) for m in per_iter)),
        "max_violation": max((_finite(m.get("max_violation")) for m in per_iter), default=0.0),
        "max_abs_torque": max((_finite(m.get("max_abs_torque")) for m in per_iter), default=0.0),
        "unstable_iterations": int(sum(bool(m.get("unstable")) for m in per_iter)),
        "filter_cost_ratio": float(np.median(ratios)) if ratios else float("nan"),
        "bare_step_us": float(np.median([_finite(t.get("bare_step_us")) for t in timing])),
        "filter_us": float(np.median([_finite(t.get("filter_us")) for t in timing])),
        "filter_p99_us": float(np.max([_finite(t.get("filter_p99_us")) for t in timing])),
        "cycle_us": float(np.median([_finite(t.get("cycle_us")) for t in timing])),
        "iteration_s": float(np.median([_finite(t.get("iteration_s")) for t in timing])),
    }
