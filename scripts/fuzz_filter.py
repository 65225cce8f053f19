"""Random plants, sensors, bounds and nominals against the default filter: where it fails.

Each case draws 1-3 joints with inertia 0.03-10 kg·m² (``--inertia``), a torque box 0.3-5 N·m,
damping, dry friction up to 1.3x the box, a sinusoidal disturbance up to 0.3x the box, position
noise up to 1e-4 rad, encoder steps up to 1e-5 rad, a measured, differenced or absent velocity,
an input delay of 0-3 steps (told to the filter), a constant, sinusoidal or two-sided bound and
a push, square-wave or random nominal, and runs 2 iterations of 2 s
(:class:`safety_filter.testing.JointPlant`). A case fails when the true position passes a bound
by more than 1e-4 rad + 3σ + the encoder step. Each case has its own generator (seed, case
number): ``--replay`` reruns one.

Every run draws ``--cases`` cases on the development seed (``--seed``, the one the filter was
tuned on) and as many on a held-out seed derived from the commit
(:func:`scripts.provenance.held_out_seed`), reported side by side.

Usage::

    python -m scripts.fuzz_filter --cases 1000 --jobs 2 --out docs/benchmarks/robustness/fuzz.json
    python -m scripts.fuzz_filter --replay 1 17   # one case again
"""

from __future__ import annotations

import argparse
import json
import time
import warnings
from typing import Any

import numpy as np

from safety_filter import DHICBFFilter
from safety_filter.testing import JointPlant, SensorModel, run_filtered


def one_case(
    seed: int,
    i: int,
    gain_range: tuple[float, float] | None = None,
    inertia_range: tuple[float, float] = (0.03, 10.0),
) -> tuple[float, float, dict[str, Any]]:
    """Draw and run case ``i`` of ``seed``; returns (excess over the bound, tolerance, the case).

    Each case draws from its own generator, so ``--replay SEED I`` reruns exactly one case."""
    rng = np.random.default_rng([seed, i])
    n = int(rng.integers(1, 4))
    inertia = 10 ** rng.uniform(np.log10(inertia_range[0]), np.log10(inertia_range[1]), n)
    umax = float(10 ** rng.uniform(-0.5, 0.7))
    noise = float(rng.choice([0, 1e-6, 1e-5, 5e-5, 1e-4]))
    res = float(rng.choice([0, 0, 1e-6, 1e-5]))
    vel = str(rng.choice(["measured", "difference", "none"]))
    delay = int(rng.integers(0, 4))
    damp = float(10 ** rng.uniform(-3, 0.5))
    fric = float(rng.uniform(0, 1.3) * umax)
    amp, freq = float(rng.uniform(0, 0.3) * umax), float(rng.uniform(0.1, 5))

    def dist(t: float) -> Any:
        return np.full(n, amp * np.sin(2 * np.pi * freq * t))

    plant = JointPlant(
        inertia,
        damping=damp,
        friction=fric,
        delay=delay,
        disturbance=dist if amp > 0 else None,
        sensor=SensorModel(noise, res, vel, 10 * noise),
        seed=i,
    )  # type: ignore[arg-type]
    steps = 2000
    t = np.arange(steps + 1) * 1e-3
    kind = int(rng.integers(0, 3))
    level = float(rng.uniform(0.02, 0.3))
    bound_freq = float(rng.uniform(0.2, 3))
    w = float(rng.uniform(0.02, 0.1))
    if kind == 0:
        up, lo = np.full((steps + 1, n), level), None
    elif kind == 1:
        up = np.tile((0.1 + 0.05 * np.sin(2 * np.pi * bound_freq * t))[:, None], (1, n))
        lo = np.full((steps + 1, n), -0.1)
    else:
        up, lo = np.full((steps + 1, n), w), -np.full((steps + 1, n), w)
    nom_kind = int(rng.integers(0, 3))

    def nom(k: int, y: Any, v: Any) -> Any:
        if nom_kind == 0:
            return np.full(n, umax)
        if nom_kind == 1:
            return np.full(n, umax if (k // 100) % 2 == 0 else -umax)
        return rng.uniform(-umax, umax, n)

    kw: dict[str, Any] = {} if gain_range is None else {"gain_range": gain_range}
    core = DHICBFFilter(n, 1e-3, -umax, umax, input_delay=delay, **kw)
    r = run_filtered(plant, core, nom, up, lo, steps, np.zeros(n), iterations=2)
    q = r["q"]
    ex = float((q - up[None]).max())
    if lo is not None:
        ex = max(ex, float((lo[None] - q).max()))
    case = {
        "seed": seed,
        "case": i,
        "n": n,
        "inertia": inertia.round(4).tolist(),
        "umax": round(umax, 3),
        "noise": noise,
        "resolution": res,
        "velocity": vel,
        "delay": delay,
        "damping": round(damp, 4),
        "friction": round(fric, 3),
        "disturbance": [round(amp, 3), round(freq, 2)],
        "bound": ["constant", "sine + lower", "two-sided tube"][kind],
        "bound_level": round([level, bound_freq, w][kind], 3),
        "nominal": ["push", "square", "random"][nom_kind],
    }
    return ex, 1e-4 + 3 * noise + res, case


def _run(args: tuple[Any, ...]) -> tuple[float, float, dict[str, Any]]:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return one_case(*args)


def run(seed: int, cases: int, jobs: int, gr: Any, ir: Any) -> dict[str, Any]:
    """``cases`` cases of ``seed``: the counts, by input delay, and the 40 worst failures."""
    from scripts.sweep import map_jobs

    results = list(map_jobs(_run, [(seed, i, gr, ir) for i in range(cases)], jobs))
    fails, by_delay = [], {d: [0, 0] for d in range(4)}
    for ex, tol, case in results:
        by_delay[case["delay"]][0] += 1
        if ex > tol:
            by_delay[case["delay"]][1] += 1
            fails.append({"excess": ex, "tolerance": tol, **case})
    fails.sort(key=lambda f: -f["excess"])
    return {
        "seed": seed,
        "cases": cases,
        "failures": len(fails),
        "worst": fails[0]["excess"] if fails else 0.0,
        "by_delay": {str(d): {"cases": c, "failures": f} for d, (c, f) in by_delay.items()},
        "worst_cases": fails[:40],
    }


def by_delay_table(runs: dict[str, dict[str, Any]]) -> str:
    """Failures / cases per input delay, one column per seed."""
    from scripts.tables import markdown_table

    head = ["input delay (steps)", *(f"{role.replace('_', '-')} seed {r['seed']}"
                                     for role, r in runs.items())]  # fmt: skip
    rows = [[d, *(f"{r['by_delay'][d]['failures']} of {r['by_delay'][d]['cases']}"
                  for r in runs.values())] for d in ("0", "1", "2", "3")]  # fmt: skip
    return markdown_table(head, rows)


def main(argv: list[str] | None = None) -> int:
    """Run ``--cases`` cases on the development seed and on the held-out seed; write the
    result file (counts side by side, the worst failures) to ``--out``."""
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--cases", type=int, default=800, help="cases per seed (default 800)")
    p.add_argument("--seed", type=int, default=1, help="the development seed (default 1)")
    p.add_argument(
        "--held-out-seed",
        type=int,
        default=None,
        help="default: derived from the commit (scripts.provenance.held_out_seed)",
    )
    p.add_argument("--name", default="fuzz", help="the result's name (default fuzz)")
    p.add_argument("--jobs", type=int, default=1, help="worker processes")
    p.add_argument("--out", default="docs/benchmarks/robustness/fuzz.json")
    p.add_argument(
        "--gain-range",
        nargs=2,
        type=float,
        default=None,
        metavar=("LOW", "HIGH"),
        help="the filter's gain_range (rad/s² per N·m); default: the filter's default",
    )
    p.add_argument(
        "--replay",
        nargs=2,
        type=int,
        default=None,
        metavar=("SEED", "CASE"),
        help="rerun one case (its seed and case number from the result file) and print it",
    )
    p.add_argument(
        "--inertia",
        nargs=2,
        type=float,
        default=(0.03, 10.0),
        metavar=("LOW", "HIGH"),
        help="range of the joints' inertia, drawn log-uniformly (kg·m²; default 0.03 10)",
    )
    a = p.parse_args(argv)
    gr = None if a.gain_range is None else (a.gain_range[0], a.gain_range[1])
    ir = (a.inertia[0], a.inertia[1])
    if a.replay is not None:
        ex, tol, case = _run((a.replay[0], a.replay[1], gr, ir))
        print(json.dumps({"excess": ex, "tolerance": tol, **case}))
        return 0
    import sys

    from scripts.provenance import held_out_seed, provenance, write_result

    prov = provenance(
        ["python", "-m", "scripts.fuzz_filter", *(argv if argv is not None else sys.argv[1:])]
    )
    held = a.held_out_seed if a.held_out_seed is not None else held_out_seed(prov)
    t0 = time.perf_counter()
    runs = {"development": run(a.seed, a.cases, a.jobs, gr, ir),
            "held_out": run(held, a.cases, a.jobs, gr, ir)}  # fmt: skip
    summary = {role: {k: r[k] for k in ("seed", "cases", "failures", "worst")}
               for role, r in runs.items()}  # fmt: skip
    write_result(a.out, a.name, prov=prov, module="scripts.fuzz_filter", summary=summary,
                 tables={"by_delay": by_delay_table(runs)}, runs=runs,
                 wall_s=time.perf_counter() - t0)  # fmt: skip
    for role, r in runs.items():
        print(f"{role} seed {r['seed']}: {r['cases']} cases, {r['failures']} failures; "
              f"by delay: {r['by_delay']}")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
