"""``panda-ilc compare``: agents × filters × scenarios × seeds, one resumable cell each.

Per cell (agent, filter, scenario, seed) the runner plays ``iterations`` ILC iterations of
PandaILC-v0 from a seeded reset and reports: the final RMSE outside the conflict windows (rad),
the number of iterations needed to reach 1e-3 rad (or "never"), the violation count and maximum
(rad) over all iterations, the largest |u| (N·m), and the filter's cost per step as a ratio to a
bare env step measured in the same run (docs/benchmarks.md says how it is timed). Results go
to ``<out>/cells/*.json`` (one file per cell, see :mod:`scripts.sweep`), ``<out>/comparison.csv``
and ``<out>/comparison.md``. The README's table is rendered from a committed
``comparison.csv`` by ``panda-ilc report`` (:mod:`scripts.report`), the one writer of the
README's results section.

Agents and filters are found through :data:`AGENTS` and :data:`FILTERS`, registries of named
factories that import their component lazily: a component that is not importable, or whose
factory raises :class:`ComponentIncompatible` when it is built (an SB3 checkpoint trained for
another joint count or observation size), is reported as "not available: <reason>" and its cells
are skipped, never faked. Any other exception (while building, or while the cell steps: an agent
returning NaN, a filter rejecting its input, a bug) fails the cell: it is reported with its
traceback and the command exits with status 1.
"""

from __future__ import annotations

import argparse
import csv
import datetime as _dt
import functools
import hashlib
import importlib
import importlib.util
import io
import json
import math
import os
import platform
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from scripts.sweep import (
    ARRAYS_KEY,
    CellOutcome,
    CellUnavailable,
    SweepSummary,
    progress,
    run_sweep,
)

__all__ = [
    "AGENTS",
    "FILTERS",
    "NOISE_PRESETS",
    "RMSE_TARGET",
    "ComponentIncompatible",
    "ComponentSpec",
    "ZeroAgent",
    "add_arguments",
    "available",
    "build_configs",
    "code_fingerprint",
    "git_describe",
    "machine_description",
    "main",
    "markdown_table",
    "run_cell",
    "summarise_cell",
    "table_rows",
    "write_csv",
]

REPO_ROOT = Path(__file__).resolve().parent.parent
RMSE_TARGET = 1e-3
"""The tracking target (rad) of the "iterations to reach" column (issue 4's target)."""

NOISE_PRESETS: Mapping[str, Mapping[str, float]] = {
    "none": {},
    # Iteration-varying start error, encoder-level measurement noise and a small torque
    # disturbance: enough for seeds to matter, far below the task's amplitudes.
    "realistic": {"initial_state_noise": 1e-4, "measurement_noise": 2e-5, "disturbance": 0.01},
}
"""Environment noise presets (PandaILCEnv keyword arguments); the env is noise-free by default,
so without noise a deterministic agent gives the same result for every seed."""


# --------------------------------------------------------------------------- registries
@dataclass(frozen=True)
class ComponentSpec:
    """A named agent or filter: ``build(env, seed)`` returns an agent / a wrapped env."""

    name: str
    description: str
    build: Callable[..., Any]
    probe: Callable[[], None]
    """Raises (ImportError, AttributeError, ...) if the component cannot be built here."""
    requires: tuple[str, ...] = ()
    """Top-level modules of optional dependencies the component imports only when it is built
    (e.g. ``stable_baselines3``); :func:`available` checks each with ``find_spec``, because the
    probe's own import is lazy and succeeds without them."""
    extra: str = ""
    """The pyproject extra that installs :attr:`requires` (named in the "not available" reason)."""


class ComponentIncompatible(CellUnavailable):
    """Raised by a component's ``build`` when the component says explicitly that it cannot serve
    this env (e.g. :class:`agents.sb3.CheckpointError`: a policy for another joint count). The
    cell is "not available", not failed; nothing else is treated this way."""


class ZeroAgent:
    """Applies zero torque at every step: the trivial baseline that needs nothing but the env."""

    def __init__(self, env: Any) -> None:
        self._u = np.zeros(env.unwrapped.n_joints)

    def start_iteration(self, env: Any) -> None:
        """Nothing to plan."""

    def act(self, observation: NDArray[np.float32], step: int) -> NDArray[np.float64]:
        """Zero torque (N·m)."""
        return self._u

    def end_iteration(self, env: Any, metrics: Mapping[str, float]) -> None:
        """Nothing to learn."""


def _import(module: str, name: str) -> Any:
    """``module.name``; ``module`` may list fallbacks, "pkg|pkg.sub": the first that has it."""
    errors = []
    for candidate in module.split("|"):
        try:
            return getattr(importlib.import_module(candidate), name)
        except (ImportError, AttributeError) as exc:
            errors.append(f"{candidate}.{name}: {exc}")
    raise ImportError("; ".join(errors))


def _agent_spec(name: str, description: str, module: str, cls: str, **kwargs: Any) -> ComponentSpec:
    def build(env: Any, seed: int) -> Any:
        return _import(module, cls)(env, **kwargs)

    return ComponentSpec(name, description, build, lambda: _import(module, cls) and None)


def _filter_spec(
    name: str, description: str, module: str, cls: str, **kwargs: Any
) -> ComponentSpec:
    def build(env: Any, seed: int) -> Any:
        return _import(module, cls)(env, **kwargs)

    return ComponentSpec(name, description, build, lambda: _import(module, cls) and None)


def _core_filter_spec(name: str, description: str, factory: str) -> ComponentSpec:
    """A filter core of :mod:`safety_filter.comparators` behind the generic wrapper."""

    def build(env: Any, seed: int) -> Any:
        wrapper = _import("safety_filter|safety_filter.wrapper", "SafetyFilterWrapper")
        return wrapper(env, _import("safety_filter|safety_filter.comparators", factory)())

    def probe() -> None:
        _import("safety_filter|safety_filter.wrapper", "SafetyFilterWrapper")
        _import("safety_filter|safety_filter.comparators", factory)

    return ComponentSpec(name, description, build, probe)


def _no_filter(env: Any, seed: int) -> Any:
    return env


def _checkpoint_agents() -> list[ComponentSpec]:
    """One agent per SB3 checkpoint directory under checkpoints/ (``rl-<dir>``), loaded lazily."""
    specs = []
    root = REPO_ROOT / "checkpoints"
    for path in sorted(root.glob("**/model.zip")) if root.is_dir() else []:
        ckpt = path.parent
        stem = ckpt.relative_to(root).as_posix().replace("/", "-") or "model"

        def build(env: Any, seed: int, _p: Path = ckpt) -> Any:
            checkpoint_error = _import("agents.sb3", "CheckpointError")
            try:
                agent = _import("agents.sb3", "SB3Agent").load(_p)
                # start_iteration is where SB3Agent checks the joint count and the observation
                # size against the env; calling it here makes a mismatch a build-time finding.
                agent.start_iteration(env)
            except checkpoint_error as exc:
                raise ComponentIncompatible(f"checkpoint {_p.name}: {exc}") from exc
            return agent

        specs.append(
            ComponentSpec(
                f"rl-{stem}",
                f"SB3 checkpoint {ckpt.relative_to(REPO_ROOT)}",
                build,
                lambda: _import("agents.sb3", "SB3Agent") and None,
                requires=("stable_baselines3",),
                extra="rl",
            )
        )
    return specs


AGENTS: dict[str, ComponentSpec] = {
    s.name: s
    for s in [
        ComponentSpec(
            "zero", "zero torque (needs nothing)", lambda env, seed: ZeroAgent(env), lambda: None
        ),
        _agent_spec("pd", "PD tracker of the reference, no learning", "agents", "PDAgent"),
        _agent_spec(
            "mfipc-paper", "MFIPC, paper-literal (Table I)", "agents", "MFIPCAgent", variant="paper"
        ),
        _agent_spec(
            "mfipc", "MFIPC, the variant that converges on this plant", "agents", "MFIPCAgent"
        ),
        _agent_spec(
            "mfipc-safe",
            "MFIPC (converging variant) learning y_d clipped into the bounds",
            "agents",
            "MFIPCAgent",
            target="safe",
        ),
        _agent_spec(
            "mfipc-feasible",
            "MFIPC (converging variant) learning the torque-feasible target (clipped y_d, "
            "rounded corners)",
            "agents",
            "MFIPCAgent",
            target="feasible",
        ),
        _agent_spec(
            "ilc", "classical P-type ILC (phase lead, zero-phase Q-filter)", "agents", "ILCAgent"
        ),
        _agent_spec(
            "ilc-safe",
            "classical P-type ILC learning y_d clipped into the bounds",
            "agents",
            "ILCAgent",
            target="safe",
        ),
        _agent_spec(
            "ilc-feasible",
            "classical P-type ILC learning the torque-feasible target",
            "agents",
            "ILCAgent",
            target="feasible",
        ),
        *_checkpoint_agents(),
    ]
}
"""Named agents; ``available(AGENTS[name])`` says whether one can be built here."""

FILTERS: dict[str, ComponentSpec] = {
    s.name: s
    for s in [
        ComponentSpec("none", "no filter", _no_filter, lambda: None),
        _filter_spec(
            "dhi-cbf",
            "DHI-CBF, the project's default filter (safety_filter.DHICBFFilter)",
            "safety_filter|safety_filter.wrapper",
            "DHICBFSafetyFilter",
        ),
        _filter_spec(
            "dhi-cbf-v1",
            "DHI-CBF, the previous design (braking curve, noiseless model)",
            "safety_filter|safety_filter.wrapper",
            "DHICBFSafetyFilter",
            reading="predictive",
        ),
        _filter_spec(
            "dhi-cbf-time",
            "DHI-CBF, paper-literal: differences along time",
            "safety_filter|safety_filter.wrapper",
            "DHICBFSafetyFilter",
            reading="time",
        ),
        _filter_spec(
            "dhi-cbf-iteration",
            "DHI-CBF, differences along the iteration axis",
            "safety_filter|safety_filter.wrapper",
            "DHICBFSafetyFilter",
            reading="iteration",
        ),
        _core_filter_spec(
            "il-cbf", "IL-CBF comparator (iteration-domain first-order CBF)", "ILCBFFactory"
        ),
        _core_filter_spec(
            "oracle",
            "the default filter on the true MuJoCo state and gain (privileged)",
            "OracleModelFactory",
        ),
        _core_filter_spec(
            "oracle-v1",
            "the previous design's coupled HOCBF on the true dynamics (privileged)",
            "OracleFactory",
        ),
    ]
}
"""Named safety filters; "none" passes the env through."""


def available(spec: ComponentSpec) -> tuple[bool, str]:
    """Whether a component can be built here, and if not, why (the missing optional dependency or
    the import error)."""
    for module in spec.requires:
        try:
            found = importlib.util.find_spec(module) is not None
        except (ImportError, ValueError):  # a broken parent package / a module without a spec
            found = False
        if not found:
            hint = f" (pip install -e '.[{spec.extra}]')" if spec.extra else ""
            return False, f"needs {module}, which is not installed{hint}"
    try:
        spec.probe()
    except Exception as exc:
        return False, f"{type(exc).__name__}: {exc}"
    return True, ""


def _lookup(registry: Mapping[str, ComponentSpec], name: str, what: str) -> ComponentSpec:
    try:
        return registry[name]
    except KeyError:
        raise CellUnavailable(f"unknown {what} {name!r}; valid: {', '.join(registry)}") from None


def code_fingerprint() -> str:
    """Hash of the sources a cell's result depends on (env, filters, agents, this runner, and the
    checkpoints), so stored cells are recomputed after the code changes."""
    h = hashlib.sha256()
    for pkg in ("panda_ilc_env", "safety_filter", "agents"):
        for path in sorted((REPO_ROOT / pkg).rglob("*")):
            if path.suffix in (".py", ".xml") and "__pycache__" not in path.parts:
                h.update(path.relative_to(REPO_ROOT).as_posix().encode())
                h.update(path.read_bytes())
    h.update(Path(__file__).read_bytes())
    ckpt = REPO_ROOT / "checkpoints"
    for path in sorted(ckpt.rglob("*")) if ckpt.is_dir() else []:
        # The checkpoint itself, not the training logs that grow while a run is going.
        if path.is_file() and path.suffix in (".zip", ".json", ".pkl") and "logs" not in path.parts:
            h.update(path.relative_to(REPO_ROOT).as_posix().encode())
            h.update(path.read_bytes())
    return h.hexdigest()[:12]


def git_describe() -> str:
    """Short commit of the working tree, with "+dirty" when it has uncommitted changes."""
    import subprocess

    try:
        head = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            cwd=REPO_ROOT,
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=REPO_ROOT,
            capture_output=True,
            text=True,
            timeout=10,
        ).stdout
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return head + ("+dirty" if dirty.strip() else "")


def machine_description() -> str:
    """CPU model, core count, OS, Python and MuJoCo versions: quoted next to every timing."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        import mujoco

        mj = mujoco.__version__
    except ImportError:  # pragma: no cover - mujoco is a core dependency
        mj = "?"
    return (
        f"{cpu}, {os.cpu_count()} cores, {platform.system()} {platform.release()}, "
        f"Python {platform.python_version()}, MuJoCo {mj}"
    )


# --------------------------------------------------------------------------- one cell
class _StepTimer:
    """Times the bare env step from the inside: installed as an instance attribute on the
    unwrapped env, it is what every wrapper's ``self.env.step`` ends up calling."""

    def __init__(self, env: Any) -> None:
        self._step = env.step  # the bound class method
        self.last_ns = 0
        env.step = self

    def __call__(self, action: Any) -> Any:
        t0 = time.perf_counter_ns()
        out = self._step(action)
        self.last_ns = time.perf_counter_ns() - t0
        return out


def _median(a: NDArray[Any]) -> float:
    return float(np.median(a)) if a.size else float("nan")


def run_cell(config: Mapping[str, Any], *, show_progress: bool = False) -> dict[str, Any]:
    """Run one cell (module-level, so worker processes can pickle it).

    ``config`` keys: agent, filter, scenario, seed, iterations, duration (s or None for the
    scenario's), env (extra PandaILCEnv keyword arguments), trajectory (store the last
    iteration's arrays), code (the source fingerprint, only part of the key).
    ``show_progress`` draws an iteration progress bar (not part of the config: it does not
    change the result).

    The loop is :func:`agents.base.run_iteration` with timers around ``agent.act`` and
    ``env.step``; the bare env step inside the filter is timed by :class:`_StepTimer`.
    """
    import panda_ilc_env

    started = time.perf_counter()
    commit = git_describe()  # at the start: the code this cell imports, not what lands during it
    agent_spec = _lookup(AGENTS, config["agent"], "agent")
    filter_spec = _lookup(FILTERS, config["filter"], "filter")
    for spec, what in ((agent_spec, "agent"), (filter_spec, "filter")):
        ok, why = available(spec)
        if not ok:
            raise CellUnavailable(f"{what} {spec.name!r} not available: {why}")
    seed = int(config["seed"])
    iterations = int(config["iterations"])
    base = panda_ilc_env.PandaILCEnv(
        config["scenario"], duration=config.get("duration"), **dict(config.get("env") or {})
    )
    try:
        env = filter_spec.build(base, seed)
        agent = agent_spec.build(env, seed)
    except ComponentIncompatible as exc:  # the only build failure that is not an error
        raise ComponentIncompatible(
            f"{config['agent']} + {config['filter']} cannot be built for scenario "
            f"{config['scenario']!r}: {exc}"
        ) from exc
    timer = _StepTimer(base)
    T = base.horizon
    act_ns = np.zeros(T, dtype=np.int64)
    step_ns = np.zeros(T, dtype=np.int64)
    inner_ns = np.zeros(T, dtype=np.int64)
    nominal = np.zeros((T, base.n_joints))
    correction = np.zeros((T, base.n_joints))  # |applied - nominal| per joint (N·m), filter's
    violation = np.zeros(T)  # info["violation"] of each step (rad): the env's own definition
    active = np.zeros(T, dtype=bool)
    fallback = np.zeros(T, dtype=bool)
    # "Outside conflict" as the env's rmse_outside_conflict: per sample and joint. u(k) acts
    # on y(k+1), so step k is judged by sample k+1.
    outside = ~np.asarray(base.task.conflict[1:], dtype=bool)
    per_iter: list[dict[str, float]] = []
    timing: list[dict[str, float]] = []
    pc = time.perf_counter_ns
    label = f"{config['agent']}/{config['filter']}/{config['scenario']}/s{seed}"
    # No except here: an exception while the cell steps (an agent returning NaN, a filter
    # rejecting its nominal input, a bug) is an error of this cell, reported with its traceback.
    with progress(iterations, label, enabled=show_progress, leave=False) as bar:
        k = 0
        for i in range(iterations):
            # Cleared at the start, so the last iteration's values stay for the arrays below.
            correction[:] = 0.0
            violation[:] = 0.0
            active[:] = False
            fallback[:] = False
            obs, _ = env.reset(seed=seed if i == 0 else None)
            agent.start_iteration(env)
            k = 0
            while True:
                t0 = pc()
                a = agent.act(obs, k)
                t1 = pc()
                obs, _, terminated, truncated, info = env.step(a)
                t2 = pc()
                if k < T:
                    act_ns[k] = t1 - t0
                    step_ns[k] = t2 - t1
                    inner_ns[k] = timer.last_ns
                    nominal[k] = a
                    violation[k] = info["violation"]
                    sf = info.get("safety_filter")
                    if sf is not None:
                        correction[k] = np.abs(sf["correction"])
                        active[k] = np.any(sf["active"])
                        fallback[k] = np.any(sf["fallback"])
                k += 1
                if terminated or truncated:
                    break
            metrics = dict(info["episode_metrics"])
            agent.end_iteration(env, metrics)
            n = min(k, T)
            overhead = step_ns[:n] - inner_ns[:n]
            cycle = act_ns[:n] + overhead
            metrics["steps"] = k
            metrics["unstable"] = bool(info.get("unstable", False))
            metrics["filter_active_steps"] = int(np.count_nonzero(active[:n]))
            metrics["filter_fallback_steps"] = int(np.count_nonzero(fallback[:n]))
            metrics["filter_mean_correction_outside_conflict"] = (
                float(np.mean(correction[:n][outside[:n]])) if outside[:n].any() else 0.0
            )
            metrics["filter_max_correction"] = float(np.max(correction[:n], initial=0.0))
            per_iter.append(metrics)
            timing.append(
                {
                    "bare_step_us": _median(inner_ns[:n]) / 1e3,
                    "filtered_step_us": _median(step_ns[:n]) / 1e3,
                    "filter_us": _median(overhead) / 1e3,
                    "filter_p99_us": float(np.percentile(overhead, 99)) / 1e3,
                    "act_us": _median(act_ns[:n]) / 1e3,
                    "cycle_us": _median(cycle) / 1e3,
                    "cycle_p99_us": float(np.percentile(cycle, 99)) / 1e3,
                }
            )
            bar.update()
            bar.set_postfix_str(f"rmse {metrics['rmse_outside_conflict']:.2e}")

    result: dict[str, Any] = {
        "iterations": per_iter,
        "timing": timing,
        "summary": summarise_cell(per_iter, timing),
        "conflict_windows": base.task.conflict_windows(),
        "violation_tolerance": base.violation_tolerance,
        "machine": machine_description(),
        "cell_seconds": time.perf_counter() - started,
        "git": commit,
        "finished_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
    }
    if config.get("trajectory"):
        traj = base.trajectory()
        n = min(k, T)
        result[ARRAYS_KEY] = {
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
            "act_ns": act_ns[:n].copy(),
            "step_ns": step_ns[:n].copy(),
            "bare_step_ns": inner_ns[:n].copy(),
        }
    env.close()
    return result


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
        "bare_step_us": float(np.median([_finite(t["bare_step_us"]) for t in timing])),
        "filter_us": float(np.median([_finite(t["filter_us"]) for t in timing])),
        "filter_p99_us": float(np.max([_finite(t["filter_p99_us"]) for t in timing])),
        "cycle_us": float(np.median([_finite(t["cycle_us"]) for t in timing])),
    }


# --------------------------------------------------------------------------- tables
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
    """The comparison as a GitHub markdown table."""
    header = "| " + " | ".join(title for _, title in _COLUMNS) + " |"
    rule = "|" + "|".join("---" for _ in _COLUMNS) + "|"
    body = ["| " + " | ".join(_fmt(k, r.get(k)) for k, _ in _COLUMNS) + " |" for r in rows]
    return "\n".join([header, rule, *body])


def write_csv(path: Path, rows: Sequence[Mapping[str, Any]]) -> None:
    """All rows as CSV (empty cells for missing values)."""
    buf = io.StringIO()
    fields = list(rows[0]) if rows else [k for k, _ in _COLUMNS]
    w = csv.DictWriter(buf, fieldnames=fields)
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in fields})
    _write_text(path, buf.getvalue())


def _write_text(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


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
    p.add_argument("--quick", action="store_true", help="the small CI grid (a couple of minutes)")
    p.add_argument("--agents", nargs="+", help=f"agents (known: {', '.join(AGENTS)})")
    p.add_argument("--filters", nargs="+", help=f"filters (known: {', '.join(FILTERS)})")
    p.add_argument("--scenarios", nargs="+", help="scenarios of panda_ilc_env.SCENARIOS")
    p.add_argument("--seeds", nargs="+", type=int, help="trial seeds")
    p.add_argument("--iterations", type=int, help="ILC iterations per cell")
    p.add_argument("--duration", type=float, help="iteration length in s (default: scenario's)")
    p.add_argument(
        "--noise",
        choices=list(NOISE_PRESETS),
        default="none",
        help="environment noise preset (seeds only matter with noise)",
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
) -> list[dict[str, Any]]:
    """The cell configs of a grid, in table order (scenario, agent, filter, seed).

    ``code`` is the source fingerprint to key the cells with (default: the current code's).
    """
    code = code or code_fingerprint()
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
        }
        for sc in scenarios
        for a in agents
        for f in filters
        for s in seeds
    ]


def _resolve(args: argparse.Namespace) -> dict[str, Any]:
    preset = QUICK if args.quick else FULL
    grid = {k: getattr(args, k) or v for k, v in preset.items()}
    import panda_ilc_env

    for sc in grid["scenarios"]:
        panda_ilc_env.get_scenario(sc)  # raises InvalidTaskError listing the valid names
    for names, registry, what in (
        (grid["agents"], AGENTS, "agent"),
        (grid["filters"], FILTERS, "filter"),
    ):
        unknown = [n for n in names if n not in registry]
        if unknown:
            raise SystemExit(f"unknown {what}(s) {unknown}; valid: {', '.join(registry)}")
    if grid["iterations"] < 1:
        raise SystemExit("--iterations must be >= 1")
    return grid


def main(args: argparse.Namespace) -> int:
    """Run the comparison grid, write the CSV/markdown tables, print a summary."""
    if getattr(args, "code", None) and not args.table_only:
        raise SystemExit(
            "--code only goes with --table-only: cells are computed with the current code"
        )
    from scripts.provenance import provenance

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
    configs = build_configs(
        grid["agents"],
        grid["filters"],
        grid["scenarios"],
        grid["seeds"],
        grid["iterations"],
        duration=args.duration,
        env_kwargs=NOISE_PRESETS[args.noise],
        code=args.code,
    )
    inner_bars = not args.no_progress and args.workers == 1 and not args.ray
    code_at_start = git_describe()  # the commit the cells run with, not the one at the end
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
    rows = table_rows(summary.outcomes)
    table = markdown_table(rows)
    recorded = sorted({str(o.result["git"]) for o in summary.outcomes if "git" in o.result})
    commits = ", ".join(recorded) if recorded else code_at_start
    if args.table_only and not recorded:
        commits = "as recorded when the cells were computed"
    machine = machine_description()
    command = " ".join(["panda-ilc", *getattr(args, "argv", ["compare"])])
    note = (
        f"Produced by `{command}` ({summary.describe()}) on {machine}, code {commits} "
        f"(fingerprint {configs[0]['code'] if configs else '-'}). Filter cost: median "
        f"filtered env step / median bare env step, timed in the same steps. Env noise: "
        f"{args.noise}."
    )
    failed = _failures_markdown(summary)
    write_csv(out / "comparison.csv", rows)
    _write_text(out / "comparison.md", f"{table}\n\n{note}\n{failed}")
    (out / "run.json").write_text(
        json.dumps(
            {
                **prov,
                "grid": grid,
                "noise": args.noise,
                "machine": machine,
                "summary": summary.describe(),
                "skipped": skipped,
                "errors": [
                    {**_cell_name(o.config), "message": o.message, "traceback": o.traceback}
                    for o in summary.errors
                ],
            },
            indent=1,
        )
    )
    _print_summary(summary, table, skipped, out)
    return 1 if summary.count("error") else 0


def _cell_name(config: Mapping[str, Any]) -> dict[str, Any]:
    return {k: config.get(k) for k in ("agent", "filter", "scenario", "seed")}


def _slash(config: Mapping[str, Any]) -> str:
    return "{agent}/{filter}/{scenario}/s{seed}".format(**_cell_name(config))


def _failures_markdown(summary: SweepSummary) -> str:
    """The failed cells with their tracebacks (empty when none failed): a table without them
    must not look complete."""
    if not summary.errors:
        return ""
    parts = [f"\n**{len(summary.errors)} cell(s) FAILED** (not in the table):\n"]
    for o in summary.errors:
        parts.append(f"\n`{_slash(o.config)}`: {o.message}\n\n```\n{o.traceback.strip()}\n```\n")
    return "".join(parts)


def _print_summary(summary: SweepSummary, table: str, skipped: list[str], out: Path) -> None:
    print(table)
    print()
    for line in skipped:
        print(f"skipped {line}")
    for o in summary.outcomes:
        if o.status == "unavailable":
            print(f"unavailable: {_slash(o.config)}: {o.message}")
    for o in summary.errors:
        print(f"\nFAILED: {_slash(o.config)}: {o.message}\n{o.traceback.rstrip()}")
    print(summary.describe())
    if summary.errors:
        print(f"{len(summary.errors)} cell(s) FAILED (tracebacks above and in {out / 'run.json'})")
    print(f"results: {out / 'comparison.csv'}, {out / 'comparison.md'}, cells in {out / 'cells'}")
