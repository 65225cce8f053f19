"""The safety filter's cost per step.

Median wall time of a bare env step and of a filtered step (wrapper included), measured in
interleaved rounds of the same run with random actions (some outside the box), for one joint
(``paper``) and seven (``seven_joints``), with the default backend and with the Python
reference step; and the filter alone on infeasible inputs (the joint past the bound, moving
away), p99 in wall time and in thread CPU time (on a shared machine the wall-clock p99 is set by
the scheduler's time slices, not by the filter). Safety is measured elsewhere
(``scripts.robustness``, ``scripts.ablation``, ``scripts.fuzz_filter``).

Usage::

    python -m scripts.bench_filter --out docs/benchmarks/filter/cost

Writes ``bench_filter.json`` (the result file, :mod:`scripts.provenance`) to ``--out``.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import panda_ilc_env  # noqa: F401  (registers PandaILC-v0)
from agents.registry import make_filter
from safety_filter import DHICBFFilter

__all__ = ["TARGETS", "cost_benchmark", "main", "summarise"]

TARGETS = {"paper": 2.0, "seven_joints": 3.0, "p99_us": 50.0}
"""Filtered / bare step for one and seven joints, and the p99 of the filter alone (µs, one
joint) that the filter is held to."""


def _timed_steps(env: gym.Env[Any, Any], steps: int, seed: int) -> np.ndarray:
    base = env.unwrapped
    rng = np.random.default_rng(seed)
    umax = np.asarray(base.torque_limit)
    t = np.empty(steps)
    env.reset(seed=seed)
    for i in range(steps):
        a = rng.uniform(-umax, umax)
        t0 = time.perf_counter()
        _, _, term, trunc, _ = env.step(a)
        t[i] = time.perf_counter() - t0
        if term or trunc:
            env.reset()
    return t


def cost_benchmark(rounds: int = 10, steps: int = 2000) -> list[dict[str, Any]]:
    """Bare vs filtered step time (medians, same run, interleaved rounds) and p99 on
    infeasible inputs."""
    rows: list[dict[str, Any]] = []
    for scenario in ("paper", "seven_joints"):
        bare_env = gym.make("PandaILC-v0", scenario=scenario)
        filt_env = make_filter("dhi-cbf", gym.make("PandaILC-v0", scenario=scenario))
        # the Python reference step beside the default (compiled when the fast extra is in)
        py_env = make_filter(
            "dhi-cbf", gym.make("PandaILC-v0", scenario=scenario), backend="python"
        )
        bare, filt, py = [], [], []
        for r in range(rounds):
            bare.append(_timed_steps(bare_env, steps, r))
            filt.append(_timed_steps(filt_env, steps, r))
            py.append(_timed_steps(py_env, steps, r))
        mb, mf, mp = (float(np.median(np.concatenate(x)) * 1e6) for x in (bare, filt, py))
        rows.append(
            {
                "case": scenario,
                "bare_median_us": mb,
                "filtered_median_us": mf,
                "ratio": mf / mb,
                "filter_p99_us": filt_env.timing_stats()["p99_us"],
                "backend": str(getattr(filt_env.core, "backend", "python")),
                "python_median_us": mp,
                "python_ratio": mp / mb,
                "python_filter_p99_us": py_env.timing_stats()["p99_us"],
            }
        )
    # Infeasible inputs: the joint past the bound and moving away from the safe set.
    for n in (1, 7):
        f = DHICBFFilter(n, 1e-3, -0.7, 0.7)
        T = 5000
        f.start_iteration(np.full((T + 1, n), 0.1), np.full((T + 1, n), -0.1))
        rng = np.random.default_rng(0)
        t, tc = np.empty(T), np.empty(T)
        for k in range(T):
            y = rng.choice([-1.0, 1.0], n) * rng.uniform(0.1, 0.2, n)
            v = np.sign(y) * rng.uniform(0.5, 2.0, n)
            nom = rng.uniform(-0.7, 0.7, n)
            c0 = time.thread_time_ns()
            t0 = time.perf_counter()
            u, _ = f.filter(k, nom, y, v)
            t[k] = time.perf_counter() - t0
            tc[k] = (time.thread_time_ns() - c0) * 1e-9
            if not (np.isfinite(u).all() and (np.abs(u) <= 0.7).all()):
                raise RuntimeError("filter output outside the box")
        rows.append(
            {
                "case": f"infeasible{n}",
                "backend": f.backend,
                "filtered_median_us": float(np.median(t) * 1e6),
                "filter_p99_us": float(np.percentile(t, 99) * 1e6),
                "filter_cpu_p99_us": float(np.percentile(tc, 99) * 1e6),
            }
        )
    return rows


def summarise(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The summary the pages quote and the verdicts against :data:`TARGETS`."""
    from scripts.provenance import verdict

    by = {r["case"]: r for r in rows}
    p, s = by["paper"], by["seven_joints"]
    summary = {
        "paper": {k: p[k] for k in ("ratio", "bare_us", "p99_us", "python_ratio",
                                    "python_p99_us", "backend")},
        "seven": {k: s[k] for k in ("ratio", "bare_us", "p99_us", "python_ratio")},
        "infeasible1": {"cpu_p99_us": by["infeasible1"]["filter_cpu_p99_us"]},
        "infeasible7": {"cpu_p99_us": by["infeasible7"]["filter_cpu_p99_us"]},
    }  # fmt: skip
    verdicts = {
        "target.paper": verdict(p["ratio"] <= TARGETS["paper"],
                               "filtered / bare env step, median, one joint", p["ratio"],
                               TARGETS["paper"]),
        "target.seven": verdict(s["ratio"] <= TARGETS["seven_joints"],
                               "filtered / bare env step, median, seven joints", s["ratio"],
                               TARGETS["seven_joints"]),
        "target.p99": verdict(p["filter_p99_us"] <= TARGETS["p99_us"],
                             "p99 of the filter's step alone (µs), one joint",
                             p["filter_p99_us"], TARGETS["p99_us"]),
    }  # fmt: skip
    return {"summary": summary, "verdicts": verdicts}


def _named(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """The rows with the short keys of the summary (``bare_us``, ``p99_us``)."""
    ren = {"bare_median_us": "bare_us", "filter_p99_us": "p99_us",
           "python_filter_p99_us": "python_p99_us"}  # fmt: skip
    return [{**r, **{ren[k]: v for k, v in r.items() if k in ren}} for r in rows]


def main(argv: Sequence[str] | None = None) -> int:
    """Measure and write the result file."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--rounds", type=int, default=10, help="interleaved rounds (default 10)")
    p.add_argument("--steps", type=int, default=2000, help="steps per round (default 2000)")
    p.add_argument("--out", type=Path, default=Path("results/filter_cost"))
    a = p.parse_args(argv)
    import sys

    from scripts.provenance import provenance, write_result

    prov = provenance(["python", "-m", "scripts.bench_filter",
                       *(list(argv) if argv is not None else sys.argv[1:])])  # fmt: skip
    rows = _named(cost_benchmark(a.rounds, a.steps))
    write_result(a.out / "bench_filter.json", "cost", prov=prov, module="scripts.bench_filter",
                 **summarise(rows), rows=rows)  # fmt: skip
    for r in rows:
        print({k: (f"{v:.3g}" if isinstance(v, float) else v) for k, v in r.items()})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
