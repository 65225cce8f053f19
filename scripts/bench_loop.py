"""Cost of the whole filtered learning loop against bare ``mj_step`` calls, per path.

The loop every benchmark, sweep and training run here repeats: the MFIPC agent acts, the DHI-CBF
safety filter (:class:`~safety_filter.DHICBFSafetyFilter`) corrects, PandaILC-v0 (through
``gym.make``) steps MuJoCo; ``--iterations`` ILC iterations of one trial, each timed whole
(``env.reset`` with the filter's ``start_iteration``, the agent's learning update, every step,
``end_iteration`` with the identification). After each iteration the torques it applied are
replayed by bare ``mujoco.mj_step`` calls on a fresh ``MjData`` of a copy of the env's model
(``data.ctrl`` written per step, as in ``scripts/bench_env_step.py``), timed the same way, so
that both share the machine's load; with numba installed the same torques are also replayed by a
compiled loop calling MuJoCo's C ``mj_step`` (as the fused path does), the floor of any loop,
and by MuJoCo's own C rollout (``mujoco.rollout.rollout``, one thread; the floor of
``scripts.bench_paths``' ``loop`` row, which runs :func:`measure` on the ``auto`` path).

Paths (``--backends``): ``python`` (the filter's Python step in run_iteration's Python loop),
``numba`` (the filter's compiled step in the Python loop), ``fused`` (the whole control step,
agent law + filter + env + mj_step, in one compiled loop: ``run_iteration(backend="numba")``);
:func:`measure` also takes ``auto`` (the defaults: what a user gets).
Reported per scenario and path: the median time per iteration, the median of the per-iteration
ratios loop / bare (Python ``mj_step``) and loop / compiled bare, the ratio of the totals, the
filter's median time per step (the wrapper's ``timing_stats``; not measured on the fused path)
and the largest difference between the replayed and the env's final positions (0: the replays
are the same trajectory).

Usage::

    python -m scripts.bench_loop                                  # 50 iterations, both scenarios
    python -m scripts.bench_loop --iterations 5 --scenarios paper --backends fused

Writes the result file ``loop`` (``--out``, default ``results/bench_loop.json``; the committed
one is ``docs/benchmarks/filter/loop/bench_loop.json``): the provenance (command, commit,
machine, package versions including numba), every row, and the table and verdicts the pages
render (the compiled loop against 2× / 3× the bare ``mj_step``, one and seven joints).
"""

from __future__ import annotations

import argparse
import copy
import functools
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

import panda_ilc_env
from agents import MFIPCAgent, run_iteration
from safety_filter import DHICBFSafetyFilter
from safety_filter.backends import FAST_EXTRA, numba_available

__all__ = ["BACKENDS", "FLOORS", "SCENARIOS", "loop_table", "main", "measure", "rollout_floor"]

SCENARIOS = ("paper", "multi_joint", "seven_joints")
"""Default scenarios: one joint, two and seven."""
BACKENDS = ("python", "numba", "fused")
"""The paths timed: ``python`` (the filter's Python step, the Python loop), ``numba`` (the
filter's compiled step inside the Python loop) and ``fused`` (the whole control step in one
compiled loop, :mod:`agents.loop`)."""
_PATHS: dict[str, tuple[str | None, str]] = {
    "python": ("python", "python"),
    "numba": ("numba", "python"),
    "fused": ("numba", "numba"),
    "auto": (None, "auto"),  # the filter's and the loop's defaults
}
FLOORS = ("python", "compiled", "rollout")
"""The replays of each iteration's torques: ``mj_step`` called from Python, from compiled code
(with numba), and MuJoCo's C rollout."""


def _warm_numba() -> float:
    """Load (or compile) every compiled path (:func:`agents.warm_up.run`, their one list) in this
    process, outside the timed loops; seconds it took."""
    from agents import warm_up

    t0 = time.perf_counter()
    warm_up.run()
    return time.perf_counter() - t0


def _bare_replay(
    model: mujoco.MjModel,
    qpos0: np.ndarray,
    idx: np.ndarray,
    torques: np.ndarray,
    now: Callable[[], float] = time.perf_counter,
) -> tuple[float, np.ndarray]:
    """Replay ``torques`` (T, n) N·m with bare mj_step on a fresh MjData; (seconds, final qpos of
    the controlled joints)."""
    data = mujoco.MjData(model)
    mujoco.mj_resetData(model, data)
    data.qpos[:] = qpos0
    mujoco.mj_forward(model, data)  # as the env's reset does
    rows = list(torques)  # row views made before the clock starts
    ctrl, step = data.ctrl, mujoco.mj_step
    t0 = now()
    for u in rows:
        ctrl[idx] = u
        step(model, data)
    elapsed = now() - t0
    return elapsed, data.qpos[idx].copy()


@functools.cache
def _compiled_replay() -> Any:
    """The bare replay with mj_step called from compiled code (as the fused loop calls it);
    built and compiled once per process."""
    import numba

    from panda_ilc_env.physics import Physics, physics_step

    step = numba.njit(cache=False)(physics_step)

    @numba.njit(cache=False)
    def replay(m: int, d: int, ctrl: Any, idx: Any, torques: Any, dt: float, scratch: Any) -> int:
        sim = Physics(m, d, dt, scratch)
        bad = 0
        for k in range(torques.shape[0]):
            for j in range(idx.shape[0]):
                ctrl[idx[j]] = torques[k, j]
            if step(sim, k + 1):
                bad += 1
        return bad

    return replay


def _bare_replay_compiled(
    replay: Any,
    model: mujoco.MjModel,
    qpos0: np.ndarray,
    idx: np.ndarray,
    torques: np.ndarray,
    now: Callable[[], float] = time.perf_counter,
) -> tuple[float, np.ndarray]:
    """:func:`_bare_replay` with the loop and mj_step in compiled code."""
    data = mujoco.MjData(model)
    mujoco.mj_resetData(model, data)
    data.qpos[:] = qpos0
    mujoco.mj_forward(model, data)
    tq = np.ascontiguousarray(torques)
    scratch = np.zeros(1)
    t0 = now()
    replay(model._address, data._address, data.ctrl, idx, tq, model.opt.timestep, scratch)
    elapsed = now() - t0
    return elapsed, data.qpos[idx].copy()


def rollout_floor(
    model: Any, qpos0: Any, idx: Any, torques: Any, now: Callable[[], float] = time.perf_counter
) -> tuple[float, Any]:
    """The C rollout of ``torques`` (T, n) N·m on the controlled joints ``idx`` from rest at
    ``qpos0``: (seconds, final qpos of those joints)."""
    from mujoco import rollout

    data = mujoco.MjData(model)
    mujoco.mj_resetData(model, data)
    data.qpos[:] = qpos0
    mujoco.mj_forward(model, data)  # as the env's reset does
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state0 = np.empty(mujoco.mj_stateSize(model, spec))
    mujoco.mj_getState(model, data, state0, spec)
    steps = torques.shape[0]
    control = np.zeros((1, steps, model.nu))
    control[0][:, idx] = torques
    states = np.empty((1, steps, state0.size))
    t0 = now()
    rollout.rollout(model, data, state0[None], control, state=states, nstep=steps)
    elapsed = now() - t0
    qpos = states[0, -1, 1 : 1 + model.nq]  # FULLPHYSICS: time, qpos, qvel, ...
    return elapsed, qpos[idx].copy()


def measure(
    scenario: str,
    backend: str,
    iterations: int,
    duration: float | None = None,
    seed: int = 0,
    floors: Sequence[str] = FLOORS,
    warmup: int = 0,
    now: Callable[[], float] = time.perf_counter,
) -> dict[str, Any]:
    """The filtered MFIPC loop of ``iterations`` iterations on ``scenario`` on path ``backend``
    (:data:`BACKENDS` or ``auto``), each iteration followed by its replays ``floors``
    (:data:`FLOORS`; ``compiled`` only with numba) on the clock ``now``; the first ``warmup``
    iterations (the trial's set-up) are timed apart (``first_iterations_s``) and left out of the
    medians. Times in s (per iteration) and µs (per step)."""
    from agents.loop import loop_backend

    filter_backend, loop = _PATHS[backend]
    kwargs: dict[str, Any] = {"scenario": scenario}
    if duration is not None:
        kwargs["duration"] = duration
    env = DHICBFSafetyFilter(
        gym.make(panda_ilc_env.ENV_ID, **kwargs),
        **({} if filter_backend is None else {"backend": filter_backend}),
    )
    base: Any = env.unwrapped
    model = copy.deepcopy(base.model)  # the replays' own copy (holding controller included)
    idx = np.asarray(base.joint_ids, dtype=np.intp) - 1
    qpos0 = base.initial_qpos.copy()
    agent = MFIPCAgent(env)
    choice = loop_backend(env, agent, loop)  # type: ignore[arg-type]
    compiled = _compiled_replay() if "compiled" in floors and numba_available() else None
    replays: dict[str, Callable[[np.ndarray], tuple[float, np.ndarray]]] = {}
    if "python" in floors:
        replays["bare_s"] = lambda tq: _bare_replay(model, qpos0, idx, tq, now)
    if compiled is not None:
        replays["compiled_bare_s"] = lambda tq: _bare_replay_compiled(
            compiled, model, qpos0, idx, tq, now
        )
        _bare_replay_compiled(compiled, model, qpos0, idx, np.zeros((2, idx.size)))  # compile
    if "rollout" in floors:
        replays["rollout_s"] = lambda tq: rollout_floor(model, qpos0, idx, tq, now)
    times: dict[str, list[float]] = {"loop_s": [], **{k: [] for k in replays}}
    first: list[float] = []
    replay_diff = 0.0
    steps = 0
    for i in range(warmup + iterations):
        t0 = now()
        run_iteration(env, agent, seed=seed if i == 0 else None, backend=loop)
        elapsed = now() - t0
        if filter_backend is not None and env.core.backend != filter_backend:  # built at reset
            raise RuntimeError(f"the filter runs on {env.core.backend}, not {filter_backend}")
        if i < warmup:
            first.append(elapsed)
            continue
        times["loop_s"].append(elapsed)
        rec = base.memory.last()
        torques = np.asarray(rec.input[: rec.length], dtype=np.float64)
        steps = int(rec.length)
        for key, replay in replays.items():
            t, q_end = replay(torques)
            times[key].append(t)
            replay_diff = max(replay_diff, float(np.max(np.abs(q_end - rec.output[steps]))))
    filter_us = env.timing_stats()["median_us"] if choice.backend == "python" else None
    env.close()
    loop_s = times["loop_s"]
    out: dict[str, Any] = {
        "scenario": scenario,
        "backend": backend,
        "filter_backend": env.core.backend,
        "loop_backend": choice.backend,
        "loop_reason": choice.reason,
        "n_joints": int(base.n_joints),
        "iterations": iterations,
        "steps_per_iteration": steps,
        "first_iterations_s": first,
        "loop_s_per_iteration_median": statistics.median(loop_s),
        "loop_us_per_step_median": statistics.median(loop_s) / steps * 1e6,
        "filter_us_per_step_median": filter_us,
        "replay_max_abs_diff_rad": replay_diff,
        "per_iteration": times,
    }
    names = {"bare_s": "", "compiled_bare_s": "_to_compiled_bare", "rollout_s": "_to_rollout"}
    for key, suffix in names.items():
        if times.get(key):
            floor = key.removesuffix("_s")
            out[f"{floor}_s_per_iteration_median"] = statistics.median(times[key])
            out[f"{floor}_us_per_step_median"] = statistics.median(times[key]) / steps * 1e6
            out[f"ratio{suffix}_median"] = statistics.median(
                [a / b for a, b in zip(loop_s, times[key], strict=True)]
            )
    if times.get("bare_s"):
        out["ratio_total"] = sum(loop_s) / sum(times["bare_s"])
    return out


_LABELS = {"paper": "one joint", "multi_joint": "two joints", "seven_joints": "seven joints"}
_PATH_LABELS = {"python": "Python step, Python loop", "numba": "compiled step, Python loop",
                "fused": "compiled loop"}  # fmt: skip


def loop_table(results: Sequence[dict[str, Any]]) -> str:
    """Per path (rows) and scenario (columns): the loop over the bare ``mj_step`` replay, with
    the filter's time per step on the Python loop, and the compiled loop over the compiled
    replay; the header gives each scenario's bare and compiled replay per step (µs)."""
    from scripts.tables import markdown_table

    by = {(r["scenario"], r["backend"]): r for r in results}
    scen = list(dict.fromkeys(r["scenario"] for r in results))

    def head(s: str) -> str:
        r = by.get((s, "fused")) or next(x for x in results if x["scenario"] == s)
        c = r.get("compiled_bare_us_per_step_median")
        compiled = "" if c is None else f", compiled {c:.2g}"
        return f"{_LABELS.get(s, s)} (bare {r['bare_us_per_step_median']:.2g} µs{compiled})"

    body = []
    for b in dict.fromkeys(r["backend"] for r in results):
        cells = []
        for s in scen:
            r = by.get((s, b))
            if r is None:
                cells.append("–")
            elif b == "fused":
                c = r.get("ratio_to_compiled_bare_median")
                tail = "" if c is None else f" ({c:.2f}× the compiled replay)"
                cells.append(f"**{r['ratio_median']:.2f}×**{tail}")
            else:
                cells.append(f"{r['ratio_median']:.2f}× (filter "
                             f"{r['filter_us_per_step_median']:.2g} µs/step)")  # fmt: skip
        body.append([_PATH_LABELS.get(b, b), *cells])
    return markdown_table(["loop / bare `mj_step`", *(head(s) for s in scen)], body)


def _summary(results: Sequence[dict[str, Any]], iterations: int, numba: str | None) -> Any:
    """The summary and the verdicts of the result file: the compiled loop over the bare
    ``mj_step`` replay against 2× (one joint) and 3× (seven joints), where both ran."""
    from scripts.provenance import verdict

    by = {r["scenario"]: r["ratio_median"] for r in results if r["backend"] == "fused"}
    ratio = {k: by[s] for k, s in (("paper", "paper"), ("seven", "seven_joints")) if s in by}
    goals = {"paper": (2.0, "one joint"), "seven": (3.0, "seven joints")}
    verdicts = {k: verdict(v <= goals[k][0], f"compiled loop / bare mj_step, {goals[k][1]}", v,
                           goals[k][0]) for k, v in ratio.items()}  # fmt: skip
    return {"iterations": iterations, "numba": numba, "ratio": ratio}, verdicts


def main(argv: Sequence[str] | None = None) -> int:
    """Run the benchmark, print the table and write the JSON; returns the exit code."""
    p = argparse.ArgumentParser(
        prog="python -m scripts.bench_loop",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--iterations", type=int, default=50)
    p.add_argument(
        "--scenarios", nargs="+", default=list(SCENARIOS), choices=sorted(panda_ilc_env.SCENARIOS)
    )
    p.add_argument("--backends", nargs="+", default=list(BACKENDS), choices=BACKENDS)
    p.add_argument("--duration", type=float, default=None, help="iteration length (s) override")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("results") / "bench_loop.json")
    a = p.parse_args(argv)
    if a.iterations < 1:
        p.error("--iterations must be at least 1")
    from scripts.provenance import provenance, write_result

    meta = provenance(["python", "-m", "scripts.bench_loop", *(argv or sys.argv[1:])])
    skipped = []
    backends = list(a.backends)
    numba_load_s = None
    if "numba" in backends or "fused" in backends:
        if numba_available():
            numba_load_s = _warm_numba()
        else:
            for b in ("numba", "fused"):
                if b in backends:
                    backends.remove(b)
                    skipped.append(
                        {"backend": b, "reason": f"numba is not installed (extra {FAST_EXTRA})"}
                    )
    results = [
        measure(s, b, a.iterations, a.duration, a.seed) for s in a.scenarios for b in backends
    ]
    summary, verdicts = _summary(results, a.iterations, meta["versions"].get("numba"))
    table = loop_table(results)
    settings = {**{k: getattr(a, k) for k in ("iterations", "scenarios", "backends", "duration",
                                               "seed")},
                "agent": "MFIPCAgent (defaults)",
                "filter": "DHICBFSafetyFilter (defaults) over gym.make('PandaILC-v0')"}  # fmt: skip
    write_result(a.out, "loop", prov=meta, module="scripts.bench_loop", summary=summary,
                 verdicts=verdicts, tables={"main": table}, settings=settings,
                 numba_load_s=numba_load_s, skipped=skipped, results=results)  # fmt: skip
    print(f"{a.iterations} filtered MFIPC iterations vs bare mj_step replays ({meta['machine']})")
    print(table)
    for s in skipped:
        print(f"skipped {s['backend']}: {s['reason']}")
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
