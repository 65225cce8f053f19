"""Performance at the physics for every path a user runs: one run, every row, one result file.

The floor is MuJoCo's own C rollout (``mujoco.rollout.rollout``, one thread): the same torques
from the same state, no Python per step. Rows (``--rows``, default all), each with its goal:

``loop``
    The filtered MFIPC loop (``run_iteration``, compiled where it can be) per steady iteration,
    against the C rollout of the torques it applied, one joint (``paper``) and seven
    (``seven_joints``); median of the per-iteration ratios (goals 1.1 and 1.2). The replay must
    end where the env ended (``replay_max_abs_diff_rad``: 0 when it is the same trajectory).
``breakdown``
    Where a steady seven-joint iteration goes: the compiled kernel's calls (time and how often
    it returns to Python), the env's reset with the filter's start, the agent's start and end
    (the learning update), the filter's end of iteration and its refits; the rest is Python
    between the kernel's calls.
``filter_step``
    The filter's step against the env's step over a whole seven-joint iteration on the Python
    loop (the filter compiled), mean (refits included) and median (goal: mean 1.5).
``cold_start``
    A fresh process (import, ``gym.make``, wrap, first filtered iteration) with an empty compile
    cache, timed from its spawn (goal 2.5 s), and when its filter took the compiled step; the
    same with the cache warm, and with ``PANDA_ILC_COMPILE=inline`` (compiling before the first
    iteration, as before). What it said on stderr is kept.
``no_cache``
    A fresh process of a read-only copy of the package with a read-only home: the path it runs
    and what it says (goal: the Python path and one line).
``comparators``
    A comparison cell's time per iteration on ``paper`` (``scripts.grid_time.measure_cell``)
    for the default filter and the comparators, and their ratio to the default (goal 2).
``policy``
    An SB3 policy's decision (``model.predict`` against the numpy pass of
    :mod:`agents.numpy_policy`) and an RL iteration against an MFIPC iteration (goal 2).
``vec_env``
    ``gym.make_vec("PandaILC-v0", num_envs=4)`` per-env throughput against one ``gym.make`` env,
    the native vector env and ``SyncVectorEnv``, with and without a filter per env (goal 0.9).
``grid``
    ``compare --quick`` measured and the full grid estimated from measured cells
    (``scripts.grid_time``, ``--timing iteration``), serial seconds (goal: 30 min on 2 cores).

Timed parts are interleaved where two are compared, and medians reported; the package versions
are in the provenance. Usage::

    python -m scripts.bench_paths --out results/bench_paths.json
    python -m scripts.bench_paths --rows loop breakdown --iterations 5
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["COMPARATORS", "ROWS", "main", "read_only_run"]

ROWS = (
    "loop",
    "breakdown",
    "filter_step",
    "cold_start",
    "no_cache",
    "comparators",
    "policy",
    "vec_env",
    "grid",
)
COMPARATORS = ("dhi-cbf", "dhi-cbf-time", "dhi-cbf-iteration", "il-cbf", "oracle")
"""The default filter first (the ratios' denominator), then the comparators of the grid
(:data:`scripts.compare.FULL`)."""

ROOT = Path(__file__).resolve().parent.parent
CLOCKS = ("wall", "cpu")
"""``wall``: ``time.perf_counter`` (what a user waits); ``cpu``: ``time.thread_time``, the CPU
time of the benchmark's thread (every timed loop here is single-threaded): robust to other
processes' load, equal to the wall time on a quiet machine."""
_now: Callable[[], float] = time.perf_counter

GOALS = {
    "loop_one_joint": 1.1,
    "loop_seven_joints": 1.2,
    "filter_step_mean": 1.5,
    "cold_start_s": 2.5,
    "comparator_ratio": 2.0,
    "rl_iteration_ratio": 2.0,
    "vec_env_ratio": 0.9,
    "full_grid_s_on_two_cores": 1800.0,
}


def _filtered_env(scenario: str, duration: float | None, **filter_kwargs: Any) -> Any:
    import gymnasium as gym

    import panda_ilc_env
    from safety_filter import DHICBFSafetyFilter

    kw: dict[str, Any] = {"scenario": scenario}
    if duration is not None:
        kw["duration"] = duration
    return DHICBFSafetyFilter(gym.make(panda_ilc_env.ENV_ID, **kw), **filter_kwargs)


def _ensure_compiled() -> dict[str, Any]:
    """Compile (or load) the steps outside every clock; where and how long."""
    from safety_filter import fastpath

    t0 = time.perf_counter()
    where = fastpath.compile_now()
    return {"cache": str(where), "seconds": time.perf_counter() - t0}


# ---------------------------------------------------------------------------- rows
def row_loop(scenario: str, iterations: int, duration: float | None) -> dict[str, Any]:
    """Steady filtered MFIPC iterations on the default path against the C rollout of the same
    torques (:func:`scripts.bench_loop.measure` with the ``rollout`` floor, the first
    iteration apart)."""
    from scripts.bench_loop import measure

    r = measure(scenario, "auto", iterations, duration, floors=("rollout",), warmup=1, now=_now)
    loop_s, floor_s = r["per_iteration"]["loop_s"], r["per_iteration"]["rollout_s"]
    return {
        "scenario": scenario,
        "n_joints": r["n_joints"],
        "loop": r["loop_backend"],
        "loop_reason": r["loop_reason"],
        "steps_per_iteration": r["steps_per_iteration"],
        "first_iteration_s": r["first_iterations_s"][0],
        "loop_s_median": r["loop_s_per_iteration_median"],
        "floor_s_median": r["rollout_s_per_iteration_median"],
        "ratio_median": r["ratio_to_rollout_median"],
        "above_floor_ms_per_joint": (statistics.median(loop_s) - statistics.median(floor_s))
        * 1e3
        / r["n_joints"],
        "replay_max_abs_diff_rad": r["replay_max_abs_diff_rad"],
        "per_iteration": {"loop_s": loop_s, "floor_s": floor_s},
    }


class _Clock:
    """Time (total and per call) and calls of methods wrapped on instances (benchmark
    instrumentation)."""

    def __init__(self) -> None:
        self.s: dict[str, float] = defaultdict(float)
        self.n: dict[str, int] = defaultdict(int)
        self.each: dict[str, list[float]] = defaultdict(list)
        self.inside: set[str] = set()

    def wrap(self, obj: Any, name: str, label: str) -> Callable[[], None]:
        """Time ``obj.name`` under ``label`` until the returned undo is called."""
        f = getattr(obj, name)

        def timed(*a: Any, **k: Any) -> Any:
            self.inside.add(label)
            t0 = _now()
            try:
                return f(*a, **k)
            finally:
                self.each[label].append(_now() - t0)
                self.s[label] += self.each[label][-1]
                self.n[label] += 1
                self.inside.discard(label)

        setattr(obj, name, timed)
        return lambda: delattr(obj, name) if name in vars(obj) else None


@contextlib.contextmanager
def _timed_kernel(clock: _Clock) -> Iterator[bool]:
    """The compiled loop's kernel calls timed (True), or False where the loop has no
    ``_kernel`` module attribute with a compiled ``run_steps`` to time."""
    import types

    import agents.loop as loop_module

    kernel = getattr(loop_module, "_kernel", None)
    name = next((n for n in ("run_steps_compiled", "run_steps") if hasattr(kernel, n)), None)
    if kernel is None or name is None:
        yield False
        return
    proxy = types.SimpleNamespace(**{k: getattr(kernel, k) for k in dir(kernel)})
    clock.wrap(proxy, name, "kernel")
    loop_module._kernel = proxy
    try:
        yield True
    finally:
        loop_module._kernel = kernel


def row_breakdown(iterations: int, duration: float | None) -> dict[str, Any]:
    """Where steady seven-joint iterations go (medians over ``iterations``)."""
    from agents import MFIPCAgent, run_iteration

    env = _filtered_env("seven_joints", duration)
    agent = MFIPCAgent(env)
    t0 = _now()
    run_iteration(env, agent, seed=0)
    first = _now() - t0
    parts: dict[str, list[float]] = defaultdict(list)
    calls: list[int] = []
    timed_kernel = []
    for _ in range(iterations):
        clock = _Clock()
        undo = [
            clock.wrap(env, "reset", "reset (env + filter start)"),
            clock.wrap(env.core, "start_iteration", "filter start (plan)"),
            clock.wrap(env.core, "end_iteration", "filter end (with its refit)"),
            clock.wrap(agent, "start_iteration", "agent start"),
            clock.wrap(agent, "end_iteration", "agent end (learning update)"),
        ]
        model = getattr(env.core, "model", None)
        if model is not None and hasattr(model, "_refit"):
            f = model._refit

            def refit(*a: Any, _f: Any = f, _c: Any = clock, **k: Any) -> Any:
                label = (
                    "refit at the end"
                    if _c.inside & {"filter end (with its refit)"}
                    else ("refits inside the iteration")
                )
                t = _now()
                try:
                    return _f(*a, **k)
                finally:
                    _c.s[label] += _now() - t
                    _c.n[label] += 1

            model._refit = refit
            undo.append(lambda m=model: delattr(m, "_refit"))
        with _timed_kernel(clock) as kernel_is_timed:
            timed_kernel.append(kernel_is_timed)
            t0 = _now()
            run_iteration(env, agent)
            total = _now() - t0
        for u in undo:
            u()
        parts["total"].append(total)
        for k, v in clock.s.items():
            parts[k].append(v)
        calls.append(clock.n.get("kernel", 0))
        accounted = sum(
            clock.s.get(k, 0.0)
            for k in (
                "reset (env + filter start)", "agent start", "agent end (learning update)",
                "filter end (with its refit)", "refits inside the iteration", "kernel",
            )
        )  # fmt: skip
        parts["rest (Python between the kernel's calls)"].append(total - accounted)
    env.close()
    return {
        "scenario": "seven_joints",
        "first_iteration_of_a_trial_ms": first * 1e3,
        "ms_median": {k: statistics.median(v) * 1e3 for k, v in parts.items()},
        "kernel_calls_median": statistics.median(calls) if all(timed_kernel) else None,
        "kernel_timed": all(timed_kernel),
        "note": "the filter start is inside the reset, the end-of-iteration refit inside the "
        "filter end; the rest is the Python work between the kernel's calls (re-tunes, "
        "hand-backs, the iteration's last step)",
    }


def row_filter_step(duration: float | None) -> dict[str, Any]:
    """The filter's step against the env's, every step of a steady seven-joint iteration on
    the Python loop (the filter compiled)."""
    from agents import MFIPCAgent, run_iteration

    env = _filtered_env("seven_joints", duration)
    agent = MFIPCAgent(env)
    run_iteration(env, agent, seed=0, backend="python")
    clock = _Clock()
    clock.wrap(env.core, "filter", "filter")
    clock.wrap(env.env, "step", "env")
    run_iteration(env, agent, backend="python")
    backend = env.core.backend
    env.close()
    f, e = np.asarray(clock.each["filter"]), np.asarray(clock.each["env"])
    return {
        "scenario": "seven_joints",
        "filter_backend": backend,
        "steps": int(f.size),
        "filter_us_mean": float(f.mean() * 1e6),
        "filter_us_median": float(np.median(f) * 1e6),
        "env_us_mean": float(e.mean() * 1e6),
        "env_us_median": float(np.median(e) * 1e6),
        "ratio_mean": float(f.mean() / e.mean()),
        "ratio_median": float(np.median(f) / np.median(e)),
    }


_CHILD = r"""
import sys, time
t_start = time.perf_counter()
import gymnasium as gym
import panda_ilc_env
from safety_filter import DHICBFSafetyFilter
from agents import MFIPCAgent, run_iteration
t_import = time.perf_counter()
env = DHICBFSafetyFilter(gym.make("PandaILC-v0"))
agent = MFIPCAgent(env)
t_built = time.perf_counter()
run_iteration(env, agent, seed=0)
t_first = time.perf_counter()
print("FIRST", env.filter_backend, t_import - t_start, t_built - t_import, t_first - t_built,
      flush=True)
follow = float(sys.argv[1])
k = 1
while follow > 0 and env.filter_backend != "numba" and time.perf_counter() - t_first < follow:
    run_iteration(env, agent)
    k += 1
print("FOLLOW", env.filter_backend, k, time.perf_counter() - t_first, flush=True)
"""


def _fresh_process(env: dict[str, str], follow_s: float, cwd: str | None = None) -> dict[str, Any]:
    """Run the first-iteration script in a fresh interpreter; times from its spawn."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(
        [sys.executable, "-c", _CHILD, str(follow_s)],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=cwd,
    )  # fmt: skip
    out: dict[str, Any] = {}
    assert proc.stdout is not None
    for line in proc.stdout:
        parts = line.split()
        if parts[:1] == ["FIRST"]:
            out["first_iteration_from_spawn_s"] = time.perf_counter() - t0
            out["first_backend"] = parts[1]
            out["import_s"], out["build_s"], out["first_iteration_s"] = map(float, parts[2:5])
        elif parts[:1] == ["FOLLOW"]:
            out["final_backend"] = parts[1]
            out["iterations_until_compiled"] = int(parts[2])
            out["compiled_after_s"] = float(parts[3])
    _, err = proc.communicate(timeout=600)
    out["exit"] = proc.returncode
    out["said"] = [x for x in err.splitlines() if "panda-ilc:" in x]
    if proc.returncode != 0:
        out["stderr_tail"] = err[-2000:]
    return out


def _child_env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PANDA_ILC_COMPILE",)}
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [env.get("PYTHONPATH")])])
    env.update(extra)
    return env


def row_cold_start(follow_s: float) -> dict[str, Any]:
    """Fresh processes: an empty cache (the default mode), the same cache once warm, and an
    empty cache compiled before the first iteration (``inline``)."""
    from safety_filter import fastpath

    out: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as cold, tempfile.TemporaryDirectory() as inline:
        out["cold"] = _fresh_process(_child_env(NUMBA_CACHE_DIR=cold), follow_s)
        deadline = time.monotonic() + 300  # the background compilation, if still running
        marker = list(Path(cold).glob("panda-ilc-compiled-*.json"))
        while not marker and time.monotonic() < deadline:
            time.sleep(0.5)
            marker = list(Path(cold).glob("panda-ilc-compiled-*.json"))
        log = Path(cold) / "panda-ilc-compile.log"
        out["background_log"] = log.read_text().strip().splitlines()[-1:] if log.is_file() else []
        out["warm"] = _fresh_process(_child_env(NUMBA_CACHE_DIR=cold), 0.0)
        out["inline"] = _fresh_process(
            _child_env(NUMBA_CACHE_DIR=inline, **{fastpath.ENV_VAR: "inline"}), 0.0
        )
    return out


def read_only_run(
    cmd: Sequence[str], env: dict[str, str], read_only: Sequence[Path], cwd: Path, timeout: float
) -> subprocess.CompletedProcess[str] | None:
    """Run ``cmd`` with the directories ``read_only`` not writable: permission bits, or for
    root (whom they do not stop) read-only bind mounts in a private mount namespace; None when
    neither is possible here."""
    cmd = list(cmd)
    if os.geteuid() == 0:
        if shutil.which("unshare") is None:
            return None
        remount = "mount --bind /tmp /tmp && mount -o remount,ro,bind /tmp /tmp"
        if subprocess.run(["unshare", "-m", "sh", "-c", remount], capture_output=True).returncode:
            return None
        mounts = " && ".join(
            f"mount --bind '{d}' '{d}' && mount -o remount,ro,bind '{d}' '{d}'" for d in read_only
        )
        quoted = " ".join("'" + c.replace("'", "'\\''") + "'" for c in cmd)
        cmd = ["unshare", "-m", "sh", "-c", f"{mounts} && exec {quoted}"]
        return subprocess.run(
            cmd, env=env, capture_output=True, text=True, timeout=timeout, cwd=cwd
        )
    dirs = [p for d in read_only for p in [d, *d.rglob("*")] if p.is_dir()]
    for p in dirs:
        p.chmod(0o555)
    try:
        return subprocess.run(
            cmd, env=env, capture_output=True, text=True, timeout=timeout, cwd=cwd
        )
    finally:
        for p in dirs:
            p.chmod(0o755)


def row_no_cache() -> dict[str, Any]:
    """A read-only copy of the package and a read-only home: the path and what is said."""
    with tempfile.TemporaryDirectory() as tmp:
        t = Path(tmp)
        pkg, home = t / "pkg", t / "home"
        for name in ("safety_filter", "agents", "panda_ilc_env"):
            shutil.copytree(ROOT / name, pkg / name, ignore=shutil.ignore_patterns("__pycache__"))
        home.mkdir()
        env = {
            k: v
            for k, v in os.environ.items()
            if k not in ("NUMBA_CACHE_DIR", "XDG_CACHE_HOME", "PANDA_ILC_COMPILE", "PYTHONPATH")
        }
        env.update(HOME=str(home), PYTHONPATH=str(pkg))
        t0 = time.perf_counter()
        proc = read_only_run([sys.executable, "-c", _CHILD, "0"], env, [pkg, home], t, 300)
        wall = time.perf_counter() - t0
    if proc is None:
        return {"skipped": "no way to make a read-only directory here"}
    first = [x.split() for x in proc.stdout.splitlines() if x.startswith("FIRST")]
    said = [x for x in proc.stderr.splitlines() if "panda-ilc:" in x]
    return {
        "exit": proc.returncode,
        "backend": first[0][1] if first else None,
        "process_s": wall,
        "said": said,
        "traceback": "Traceback" in proc.stderr,
        "falls_back_and_says_so": proc.returncode == 0
        and bool(first)
        and first[0][1] == "python"
        and len(said) == 1,
    }


def row_comparators(iterations: int, filters: Sequence[str]) -> dict[str, Any]:
    """A cell's seconds per steady iteration on ``paper`` per filter, and the ratio to the
    default filter's."""
    from scripts.grid_time import measure_cell

    cells = {}
    for f in filters:
        m = measure_cell("mfipc", f, "paper", iterations + 1, "iteration")
        its = m.get("iteration_s") if m.get("available") else None
        cells[f] = {
            "available": m.get("available"),
            "loop": m.get("loop"),
            "s_per_iteration_median": statistics.median(its[1:]) if its else None,
            "first_iteration_s": its[0] if its else None,
        }
    ref = cells.get(filters[0], {}).get("s_per_iteration_median")
    for c in cells.values():
        s = c["s_per_iteration_median"]
        c["ratio_to_default"] = s / ref if s and ref else None
    return {"scenario": "paper", "agent": "mfipc", "default": filters[0], "cells": cells}


def row_policy(checkpoints: Sequence[str], decisions: int, iterations: int) -> dict[str, Any]:
    """Per decision: model.predict against the numpy pass; per iteration: an RL agent (numpy
    and predict) against MFIPC on the plain paper env."""
    import gymnasium as gym

    import panda_ilc_env
    from agents import MFIPCAgent, SB3Agent, run_iteration

    def iteration_s(agent: Any) -> float:
        env = gym.make(panda_ilc_env.ENV_ID)
        run_iteration(env, agent, seed=0)
        ts = []
        for _ in range(iterations):
            t0 = _now()
            run_iteration(env, agent)
            ts.append(_now() - t0)
        env.close()
        return statistics.median(ts)

    mfipc_env = gym.make(panda_ilc_env.ENV_ID)
    mfipc_s = iteration_s(MFIPCAgent(mfipc_env))
    mfipc_env.close()
    out: dict[str, Any] = {"mfipc_iteration_s": mfipc_s, "checkpoints": {}}
    for name in checkpoints:
        path = ROOT / "checkpoints" / name
        if not path.is_dir():
            out["checkpoints"][name] = {"skipped": f"{path} not found"}
            continue
        fast, slow = SB3Agent.load(path), SB3Agent.load(path, forward="predict")
        x = np.random.default_rng(0).normal(size=(decisions, fast.obs_size or 1))
        per = {"numpy": [], "predict": []}
        for _ in range(5):  # interleaved blocks
            for label, agent in (("numpy", fast), ("predict", slow)):
                t0 = _now()
                for row in x:
                    agent.policy(row)
                per[label].append((_now() - t0) / decisions)
        entry = {
            "forward": fast.forward,
            "forward_reason": fast.forward_reason,
            "decision_us_numpy": statistics.median(per["numpy"]) * 1e6,
            "decision_us_predict": statistics.median(per["predict"]) * 1e6,
            "rl_iteration_s_numpy": iteration_s(fast),
            "rl_iteration_s_predict": iteration_s(slow),
        }
        entry["ratio_to_mfipc_numpy"] = entry["rl_iteration_s_numpy"] / mfipc_s
        entry["ratio_to_mfipc_predict"] = entry["rl_iteration_s_predict"] / mfipc_s
        out["checkpoints"][name] = entry
    return out


def row_vec_env(num_envs: int, steps: int, rounds: int) -> dict[str, Any]:
    """Per-env throughput of the vector envs against one env (interleaved rounds)."""
    import gymnasium as gym

    import panda_ilc_env
    from safety_filter import DHICBFSafetyFilter

    out: dict[str, Any] = {"num_envs": num_envs}
    for filtered in (False, True):

        def one(filtered: bool = filtered) -> Any:
            env = gym.make(panda_ilc_env.ENV_ID)
            return DHICBFSafetyFilter(env) if filtered else env

        single = one()
        single.reset(seed=0)
        sync = gym.vector.SyncVectorEnv([one] * num_envs)
        sync.reset(seed=0)
        native = gym.make_vec(panda_ilc_env.ENV_ID, num_envs=num_envs, safety_filter=filtered)
        native.reset(seed=0)
        a = np.zeros(single.action_space.shape, dtype=np.float32)
        batch = np.zeros((num_envs, *a.shape), dtype=np.float32)
        per: dict[str, list[float]] = {"single": [], "sync": [], "native": []}
        done = 0
        for _ in range(rounds):
            if done + steps * 1.05 > 9000:  # stay inside one iteration: no reset timed
                for e in (single, sync, native):
                    e.reset()
                done = 0
            t0 = _now()
            for _ in range(steps):
                single.step(a)
            per["single"].append((_now() - t0) / steps)
            for label, v in (("sync", sync), ("native", native)):
                t0 = _now()
                for _ in range(steps):
                    v.step(batch)
                per[label].append((_now() - t0) / steps / num_envs)
            done += steps
        for e in (single, sync, native):
            e.close()
        out["filtered" if filtered else "plain"] = {
            "single_us": statistics.median(per["single"]) * 1e6,
            "sync_us_per_env": statistics.median(per["sync"]) * 1e6,
            "native_us_per_env": statistics.median(per["native"]) * 1e6,
            "sync_ratio": statistics.median(
                [s / v for s, v in zip(per["single"], per["sync"], strict=True)]
            ),
            "native_ratio": statistics.median(
                [s / v for s, v in zip(per["single"], per["native"], strict=True)]
            ),
        }
    return out


def row_grid(
    iterations: int, agents: Sequence[str] | None = None, filters: Sequence[str] | None = None
) -> dict[str, Any]:
    """``compare --quick`` measured and the full grid estimated (``scripts.grid_time``; the
    full grid's agents and filters unless given)."""
    from scripts import grid_time

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "grid_time.json"
        argv = ["--iterations", str(iterations), "--timings", "iteration", "--out", str(out)]
        if agents:
            argv += ["--agents", *agents]
        if filters:
            argv += ["--filters", *filters]
        grid_time.main(argv)
        data = json.loads(out.read_text())
    full = data["extrapolated_grid_s"]["iteration"]
    return {
        "quick_wall_s": (data.get("quick") or {}).get("iteration", {}).get("wall_s"),
        "full_grid_estimated_s_serial": full,
        "full_grid_estimated_s_on_two_cores": full / 2,
        "grid_cells": data["grid_cells"],
        "grid_iterations": data["grid_iterations"],
        "measured_cells": len(data["measured"]),
        "iterations_per_measured_cell": iterations,
        "agents": list(agents) if agents else "the full grid's",
        "filters": list(filters) if filters else "the full grid's",
    }


# ---------------------------------------------------------------------------- the table
def _goals(rows: dict[str, Any]) -> list[dict[str, Any]]:
    """Each measured goal: what, the value, the goal and whether it is met."""
    out = []

    def add(what: str, value: Any, goal: float, higher_is_better: bool = False) -> None:
        met = None if value is None else (value >= goal if higher_is_better else value <= goal)
        out.append({"what": what, "value": value, "goal": goal, "met": met})

    for r in rows.get("loop", []):
        key = "loop_one_joint" if r["n_joints"] == 1 else "loop_seven_joints"
        add(f"filtered MFIPC loop / C rollout, {r['scenario']}", r["ratio_median"], GOALS[key])
    if "filter_step" in rows:
        add("filter step / env step (mean, 7 joints)", rows["filter_step"]["ratio_mean"],
            GOALS["filter_step_mean"])  # fmt: skip
    if "cold_start" in rows:
        add("fresh process, empty cache: first filtered iteration (s from spawn)",
            rows["cold_start"]["cold"].get("first_iteration_from_spawn_s"),
            GOALS["cold_start_s"])  # fmt: skip
    if "comparators" in rows:
        for f, c in rows["comparators"]["cells"].items():
            if f != rows["comparators"]["default"]:
                add(f"cell per iteration {f} / default", c["ratio_to_default"],
                    GOALS["comparator_ratio"])  # fmt: skip
    if "policy" in rows:
        for name, c in rows["policy"]["checkpoints"].items():
            if "ratio_to_mfipc_numpy" in c:
                add(f"RL iteration ({name}) / MFIPC iteration", c["ratio_to_mfipc_numpy"],
                    GOALS["rl_iteration_ratio"])  # fmt: skip
    for n, r in rows.get("vec_env", {}).items():
        for kind in ("plain", "filtered"):
            add(f"make_vec(num_envs={n}) per-env throughput / single env ({kind})",
                r[kind]["native_ratio"], GOALS["vec_env_ratio"], True)  # fmt: skip
    if "grid" in rows:
        g = rows["grid"]
        full = g["agents"] == g["filters"] == "the full grid's"
        add("full grid on 2 cores (s, estimated)" + ("" if full else ": a partial grid"),
            g["full_grid_estimated_s_on_two_cores"] if full else None,
            GOALS["full_grid_s_on_two_cores"])  # fmt: skip
    if "no_cache" in rows and "skipped" not in rows["no_cache"]:
        ok = rows["no_cache"]["falls_back_and_says_so"]
        out.append({"what": "no writable cache: Python path, one line", "value": ok,
                    "goal": True, "met": ok})  # fmt: skip
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """Run the chosen rows, print the goals and write the JSON; returns the exit code."""
    p = argparse.ArgumentParser(
        prog="python -m scripts.bench_paths",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--rows", nargs="+", default=list(ROWS), choices=ROWS)
    p.add_argument("--iterations", type=int, default=10, help="steady iterations per loop row")
    p.add_argument("--duration", type=float, default=None, help="iteration length (s) override")
    p.add_argument("--cell-iterations", type=int, default=3, help="steady iterations per cell")
    p.add_argument("--comparators", nargs="+", default=list(COMPARATORS), metavar="FILTER")
    p.add_argument("--checkpoints", nargs="+", default=["ppo_raw", "sac_raw", "td3_raw"])
    p.add_argument("--decisions", type=int, default=500, help="decisions per timed block")
    p.add_argument("--vec-steps", type=int, default=300, help="steps per timed vector block")
    p.add_argument("--vec-rounds", type=int, default=15)
    p.add_argument("--follow", type=float, default=60.0, help="s to follow a cold process")
    p.add_argument("--grid-iterations", type=int, default=2)
    p.add_argument("--grid-agents", nargs="+", default=None, help="default: the full grid's")
    p.add_argument("--grid-filters", nargs="+", default=None, help="default: the full grid's")
    p.add_argument(
        "--clock", choices=CLOCKS, default="wall",
        help="wall time (default) or the thread's CPU time (robust to a loaded machine)",
    )  # fmt: skip
    p.add_argument("--num-envs", type=int, nargs="+", default=[4, 16])
    p.add_argument("--out", type=Path, default=Path("results") / "bench_paths.json")
    a = p.parse_args(argv)
    global _now
    _now = time.perf_counter if a.clock == "wall" else time.thread_time
    if a.iterations < 1 or a.cell_iterations < 1:
        p.error("--iterations and --cell-iterations must be at least 1")
    from agents.registry import FILTERS

    unknown = [f for f in a.comparators if f not in FILTERS]
    if unknown:
        p.error(f"unknown filter {unknown[0]!r}; valid: {', '.join(FILTERS)}")
    from scripts.provenance import provenance

    args_used = list(argv) if argv is not None else sys.argv[1:]
    meta = provenance(["python", "-m", "scripts.bench_paths", *args_used])
    rows: dict[str, Any] = {}
    compiled = _ensure_compiled()
    for row in a.rows:
        t0 = time.perf_counter()
        if row == "loop":
            rows[row] = [row_loop(s, a.iterations, a.duration) for s in ("paper", "seven_joints")]
        elif row == "breakdown":
            rows[row] = row_breakdown(a.iterations, a.duration)
        elif row == "filter_step":
            rows[row] = row_filter_step(a.duration)
        elif row == "cold_start":
            rows[row] = row_cold_start(a.follow)
        elif row == "no_cache":
            rows[row] = row_no_cache()
        elif row == "comparators":
            rows[row] = row_comparators(a.cell_iterations, a.comparators)
        elif row == "policy":
            rows[row] = row_policy(a.checkpoints, a.decisions, a.cell_iterations)
        elif row == "vec_env":
            rows[row] = {str(n): row_vec_env(n, a.vec_steps, a.vec_rounds) for n in a.num_envs}
        elif row == "grid":
            rows[row] = row_grid(a.grid_iterations, a.grid_agents, a.grid_filters)
        print(f"{row}: {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    goals = _goals(rows)
    out = {
        **meta,
        "provenance": meta,
        "settings": vars(a) | {"out": str(a.out)},
        "compiled": compiled,
        "rows": rows,
        "goals": goals,
    }
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(out, indent=2, default=str) + "\n")
    print(f"{'what':<72}{'value':>10}{'goal':>8}  met")
    for g in goals:
        v = g["value"]
        shown = f"{v:.3g}" if isinstance(v, float) else str(v)
        print(f"{g['what']:<72}{shown:>10}{g['goal']!s:>8}  {g['met']}")
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
