"""Cost of the whole filtered learning loop against bare ``mj_step`` calls, per path.

The loop every benchmark, sweep and training run here repeats: the MFIPC agent acts, the DHI-CBF
safety filter (:class:`~safety_filter.DHICBFSafetyFilter`) corrects, PandaILC-v0 (through
``gym.make``) steps MuJoCo; ``--iterations`` ILC iterations of one trial, each timed whole
(``env.reset`` with the filter's ``start_iteration``, the agent's learning update, every step,
``end_iteration`` with the identification). After each iteration the torques it applied are
replayed by bare ``mujoco.mj_step`` calls on a fresh ``MjData`` of a copy of the env's model
(``data.ctrl`` written per step, as in ``scripts/bench_env_step.py``), timed the same way, so
that both share the machine's load; with numba installed the same torques are also replayed by a
compiled loop calling MuJoCo's C ``mj_step`` (as the fused path does), the floor of any loop.

Paths (``--backends``): ``python`` (the filter's Python step in run_iteration's Python loop),
``numba`` (the filter's compiled step in the Python loop), ``fused`` (the whole control step,
agent law + filter + env + mj_step, in one compiled loop: ``run_iteration(backend="numba")``).
Reported per scenario and path: the median time per iteration, the median of the per-iteration
ratios loop / bare (Python ``mj_step``) and loop / compiled bare, the ratio of the totals, the
filter's median time per step (the wrapper's ``timing_stats``; not measured on the fused path)
and the largest difference between the replayed and the env's final positions (0: the replays
are the same trajectory).

Usage::

    python -m scripts.bench_loop                                  # 50 iterations, both scenarios
    python -m scripts.bench_loop --iterations 5 --scenarios paper --backends fused

Writes ``results/bench_loop.json`` (``--out``) with the provenance (command, commit, machine,
package versions including numba).
"""

from __future__ import annotations

import argparse
import copy
import functools
import json
import statistics
import sys
import time
from collections.abc import Sequence
from importlib import metadata
from pathlib import Path
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

import panda_ilc_env
from agents import MFIPCAgent, run_iteration
from safety_filter import DHICBFFilter, DHICBFSafetyFilter
from safety_filter.backends import FAST_EXTRA, numba_available

__all__ = ["BACKENDS", "SCENARIOS", "main", "measure"]

SCENARIOS = ("paper", "multi_joint", "seven_joints")
"""Default scenarios: one joint, two and seven."""
BACKENDS = ("python", "numba", "fused")
"""The paths timed: ``python`` (the filter's Python step, the Python loop), ``numba`` (the
filter's compiled step inside the Python loop) and ``fused`` (the whole control step in one
compiled loop, :mod:`agents.loop`)."""
_PATHS = {"python": ("python", "python"), "numba": ("numba", "python"), "fused": ("numba", "numba")}


def _versions() -> dict[str, str | None]:
    out: dict[str, str | None] = {}
    for name in ("numba", "llvmlite"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def _warm_numba() -> float:
    """Load (or compile) the kernels outside the timed loops; seconds it took."""
    t0 = time.perf_counter()
    f = DHICBFFilter(1, 1e-3, -1.0, 1.0, backend="numba")
    f.start_iteration(1.0, -1.0)
    for k in range(3):
        f.filter(k, np.zeros(1), np.zeros(1), np.zeros(1))
    env = DHICBFSafetyFilter(gym.make(panda_ilc_env.ENV_ID, duration=0.5))
    run_iteration(env, MFIPCAgent(env), seed=0, backend="numba")  # the fused loop's kernels
    env.close()
    return time.perf_counter() - t0


def _bare_replay(
    model: mujoco.MjModel, qpos0: np.ndarray, idx: np.ndarray, torques: np.ndarray
) -> tuple[float, np.ndarray]:
    """Replay ``torques`` (T, n) N·m with bare mj_step on a fresh MjData; (seconds, final qpos of
    the controlled joints)."""
    data = mujoco.MjData(model)
    mujoco.mj_resetData(model, data)
    data.qpos[:] = qpos0
    mujoco.mj_forward(model, data)  # as the env's reset does
    rows = list(torques)  # row views made before the clock starts
    ctrl, step = data.ctrl, mujoco.mj_step
    t0 = time.perf_counter()
    for u in rows:
        ctrl[idx] = u
        step(model, data)
    elapsed = time.perf_counter() - t0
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
    replay: Any, model: mujoco.MjModel, qpos0: np.ndarray, idx: np.ndarray, torques: np.ndarray
) -> tuple[float, np.ndarray]:
    """:func:`_bare_replay` with the loop and mj_step in compiled code."""
    data = mujoco.MjData(model)
    mujoco.mj_resetData(model, data)
    data.qpos[:] = qpos0
    mujoco.mj_forward(model, data)
    tq = np.ascontiguousarray(torques)
    scratch = np.zeros(1)
    t0 = time.perf_counter()
    replay(model._address, data._address, data.ctrl, idx, tq, model.opt.timestep, scratch)
    elapsed = time.perf_counter() - t0
    return elapsed, data.qpos[idx].copy()


def measure(
    scenario: str,
    backend: str,
    iterations: int,
    duration: float | None = None,
    seed: int = 0,
) -> dict[str, Any]:
    """The filtered MFIPC loop of ``iterations`` iterations on ``scenario`` on path ``backend``
    (:data:`BACKENDS`), each iteration followed by its bare replays (mj_step from Python, and
    from compiled code when numba is there); times in s (per iteration) and µs (per step)."""
    filter_backend, loop = _PATHS[backend]
    kwargs: dict[str, Any] = {"scenario": scenario}
    if duration is not None:
        kwargs["duration"] = duration
    env = DHICBFSafetyFilter(gym.make(panda_ilc_env.ENV_ID, **kwargs), backend=filter_backend)
    base: Any = env.unwrapped
    model = copy.deepcopy(base.model)  # the bare loop's own copy (holding controller included)
    idx = np.asarray(base.joint_ids, dtype=np.intp) - 1
    qpos0 = base.initial_qpos.copy()
    agent = MFIPCAgent(env)
    replay = _compiled_replay() if numba_available() else None
    loop_s: list[float] = []
    bare_s: list[float] = []
    cbare_s: list[float] = []
    replay_diff = 0.0
    steps = 0
    for i in range(iterations):
        t0 = time.perf_counter()
        run_iteration(env, agent, seed=seed if i == 0 else None, backend=loop)
        loop_s.append(time.perf_counter() - t0)
        if env.core.backend != filter_backend:  # built at the first reset
            raise RuntimeError(f"the filter runs on {env.core.backend}, not {filter_backend}")
        rec = base.memory.last()
        torques = np.asarray(rec.input[: rec.length], dtype=np.float64)
        steps = int(rec.length)
        elapsed, q_end = _bare_replay(model, qpos0, idx, torques)
        bare_s.append(elapsed)
        replay_diff = max(replay_diff, float(np.max(np.abs(q_end - rec.output[rec.length]))))
        if replay is not None:
            if i == 0:  # compile outside the clock
                _bare_replay_compiled(replay, model, qpos0, idx, torques[:2])
            elapsed, q_end = _bare_replay_compiled(replay, model, qpos0, idx, torques)
            cbare_s.append(elapsed)
            replay_diff = max(replay_diff, float(np.max(np.abs(q_end - rec.output[rec.length]))))
    filter_us = env.timing_stats()["median_us"] if loop == "python" else None
    env.close()
    ratios = [a / b for a, b in zip(loop_s, bare_s, strict=True)]
    out = {
        "scenario": scenario,
        "backend": backend,
        "filter_backend": filter_backend,
        "loop_backend": loop,
        "n_joints": int(base.n_joints),
        "iterations": iterations,
        "steps_per_iteration": steps,
        "loop_s_per_iteration_median": statistics.median(loop_s),
        "bare_s_per_iteration_median": statistics.median(bare_s),
        "loop_us_per_step_median": statistics.median(loop_s) / steps * 1e6,
        "bare_us_per_step_median": statistics.median(bare_s) / steps * 1e6,
        "ratio_median": statistics.median(ratios),
        "ratio_total": sum(loop_s) / sum(bare_s),
        "filter_us_per_step_median": filter_us,
        "replay_max_abs_diff_rad": replay_diff,
        "per_iteration": {"loop_s": loop_s, "bare_s": bare_s, "compiled_bare_s": cbare_s},
    }
    if cbare_s:
        out["compiled_bare_us_per_step_median"] = statistics.median(cbare_s) / steps * 1e6
        out["ratio_to_compiled_bare_median"] = statistics.median(
            [a / b for a, b in zip(loop_s, cbare_s, strict=True)]
        )
    return out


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
    from scripts.provenance import provenance

    args_used = list(argv) if argv is not None else sys.argv[1:]
    meta = provenance(["python", "-m", "scripts.bench_loop", *args_used])
    meta["versions"].update(_versions())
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
    out = {
        **meta,  # at the top level as in the other result files (panda-ilc report reads it)
        "provenance": meta,
        "settings": {
            "iterations": a.iterations,
            "scenarios": a.scenarios,
            "backends": a.backends,
            "duration": a.duration,
            "seed": a.seed,
            "agent": "MFIPCAgent (defaults)",
            "filter": "DHICBFSafetyFilter (defaults) over gym.make('PandaILC-v0')",
        },
        "numba_load_s": numba_load_s,
        "skipped": skipped,
        "results": results,
    }
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(out, indent=2) + "\n")
    print(f"{a.iterations} filtered MFIPC iterations vs bare mj_step replays ({meta['machine']})")
    print(
        f"{'scenario':<14}{'backend':<8}{'loop µs/step':>13}{'bare µs/step':>13}"
        f"{'filter µs':>10}{'ratio (median)':>16}{'ratio (total)':>15}"
    )
    for r in results:
        fu = r["filter_us_per_step_median"]
        print(
            f"{r['scenario']:<14}{r['backend']:<8}{r['loop_us_per_step_median']:>13.2f}"
            f"{r['bare_us_per_step_median']:>13.2f}{'-' if fu is None else f'{fu:.2f}':>10}"
            f"{r['ratio_median']:>16.2f}{r['ratio_total']:>15.2f}"
        )
    for s in skipped:
        print(f"skipped {s['backend']}: {s['reason']}")
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
