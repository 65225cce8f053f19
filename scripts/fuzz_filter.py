"""Random plants, sensors, bounds and nominals against the default filter: where it fails.

Each case draws 1-3 joints with inertia 0.03-10 kg·m², a torque box 0.3-5 N·m, damping, dry
friction up to 1.3x the box, a sinusoidal disturbance up to 0.3x the box, position noise up to
1e-4 rad, encoder steps up to 1e-5 rad, a measured, differenced or absent velocity, an input
delay of 0-3 steps (told to the filter), a constant, sinusoidal or two-sided bound and a push,
square-wave or random nominal, and runs 2 iterations of 2 s
(:class:`safety_filter.testing.JointPlant`). A case fails when the true position passes a bound
by more than 1e-4 rad + 3σ + the encoder step.

Usage::

    python -m scripts.fuzz_filter --seconds 120 --seed 1 --out docs/benchmarks/robustness/fuzz.json
"""

from __future__ import annotations

import argparse
import json
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from safety_filter import DHICBFFilter
from safety_filter.testing import JointPlant, SensorModel, run_filtered


def one_case(
    rng: np.random.Generator, i: int, gain_range: tuple[float, float] | None = None
) -> tuple[float, float, dict[str, Any]]:
    """Draw and run one case; returns (excess over the bound, tolerance, the case)."""
    n = int(rng.integers(1, 4))
    inertia = 10 ** rng.uniform(-1.5, 1.0, n)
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
    if kind == 0:
        up, lo = np.full((steps + 1, n), rng.uniform(0.02, 0.3)), None
    elif kind == 1:
        up = np.tile((0.1 + 0.05 * np.sin(2 * np.pi * rng.uniform(0.2, 3) * t))[:, None], (1, n))
        lo = np.full((steps + 1, n), -0.1)
    else:
        w = rng.uniform(0.02, 0.1)
        up, lo = np.full((steps + 1, n), w), -np.full((steps + 1, n), w)
    nom_kind = int(rng.integers(0, 3))

    def nom(k: int, y: Any, v: Any) -> Any:
        if nom_kind == 0:
            return np.full(n, umax)
        if nom_kind == 1:
            return np.full(n, umax if (k // 100) % 2 == 0 else -umax)
        return rng.uniform(-umax, umax, n)

    kw = {} if gain_range is None else {"gain_range": gain_range}
    core = DHICBFFilter(n, 1e-3, -umax, umax, input_delay=delay, **kw)
    r = run_filtered(plant, core, nom, up, lo, steps, np.zeros(n), iterations=2)
    q = r["q"]
    ex = float((q - up[None]).max())
    if lo is not None:
        ex = max(ex, float((lo[None] - q).max()))
    case = {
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
        "nominal": ["push", "square", "random"][nom_kind],
    }
    return ex, 1e-4 + 3 * noise + res, case


def main(argv: list[str] | None = None) -> int:
    """Run cases for ``--seconds``; write the failures and the counts to ``--out``."""
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--seconds", type=float, default=120.0)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--out", default="docs/benchmarks/robustness/fuzz.json")
    p.add_argument(
        "--gain-range",
        nargs=2,
        type=float,
        default=None,
        metavar=("LOW", "HIGH"),
        help="the filter's gain_range (rad/s² per N·m); default: the filter's default",
    )
    a = p.parse_args(argv)
    import sys

    from scripts.provenance import provenance

    meta = provenance(
        ["python", "-m", "scripts.fuzz_filter", *(argv if argv is not None else sys.argv[1:])]
    )
    rng = np.random.default_rng(a.seed)
    end = time.time() + a.seconds
    fails, cases, by_delay = [], 0, {d: [0, 0] for d in range(4)}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        while time.time() < end:
            cases += 1
            gr = None if a.gain_range is None else (a.gain_range[0], a.gain_range[1])
            ex, tol, case = one_case(rng, cases, gr)
            by_delay[case["delay"]][0] += 1
            if ex > tol:
                by_delay[case["delay"]][1] += 1
                fails.append({"excess": ex, "tolerance": tol, **case})
    fails.sort(key=lambda f: -f["excess"])
    meta.update(
        cases=cases,
        failures=len(fails),
        by_delay={str(d): {"cases": c, "failures": f} for d, (c, f) in by_delay.items()},
        worst=fails[:20],
    )
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(meta, indent=2) + "\n")
    print(f"{cases} cases, {len(fails)} failures; by delay: {meta['by_delay']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
