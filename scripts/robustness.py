"""Robustness of the safety filters on plants and sensors they were not tuned for.

Filters x perturbations x nominal policies, each cell a few iterations (the first included) of a
joint simulated by :class:`safety_filter.testing.JointPlant` (rigid joint, damping, dry friction
with stiction, input delay, torque disturbance; a sensor with white noise, encoder steps and a
velocity that is measured, differenced or absent). Violations are measured on the TRUE
position. The plant's nominal joint is the Panda's joint 1 at the start pose (J = 0.63 kg·m²,
|u| <= 0.7 N·m, damping 0.1, dry friction 0.05 N·m); each perturbation changes one thing.

Per cell: samples past the bound by more than 1e-4 rad + 3σ of the noise ("viol"), the largest
violation (rad), infeasible steps, the largest |u| (N·m), the mean gap to the bound over the
last iteration (conservativeness, rad) and, for the learning nominal, the RMSE of its last
iteration against its reference (rad).

Usage::

    python -m scripts.robustness                    # the full grid (plant family + MuJoCo Panda)
    python -m scripts.robustness --quick            # CI-sized
    panda-ilc robustness --jobs 2

The cells that draw random numbers run on the development seed (``--seed``) and on a held-out
seed derived from the commit (:func:`scripts.provenance.held_out_seed`), side by side. Writes
``robustness.csv``, ``robustness.json`` (the result file) and ``robustness.png`` to ``--out``
(default ``docs/benchmarks/robustness``).
"""

from __future__ import annotations

import argparse
import math
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from safety_filter import DHICBFFilter, SafetyFilterWarning
from safety_filter.testing import JointPlant, SensorModel, run_filtered
from scripts.tables import markdown_table, write_csv

__all__ = [
    "FILTERS",
    "MUJOCO_CASES",
    "MUJOCO_LABELS",
    "NOMINALS",
    "PERTURBATIONS",
    "RENAMED_CASES",
    "RENAMED_PERTURBATIONS",
    "Perturbation",
    "main",
    "names_in_files",
    "perturbation_of",
    "run_cell",
]

DT = 1e-3
J0, UMAX, DAMPING, FRICTION = 0.63, 0.7, 0.1, 0.05


def _paper(reading: str) -> Callable[[int, int], Any]:
    def build(n: int, delay: int) -> Any:
        from safety_filter.paper import PaperFilter

        return PaperFilter(n, DT, -UMAX, UMAX, reading=reading)

    return build


FILTERS: dict[str, Callable[[int, int], Any]] = {
    "default": lambda n, delay: DHICBFFilter(n, DT, -UMAX, UMAX),
    "no_identify": lambda n, delay: DHICBFFilter(n, DT, -UMAX, UMAX, identify=False),
    "known_delay": lambda n, delay: DHICBFFilter(n, DT, -UMAX, UMAX, input_delay=delay),
    "paper_time": _paper("time"),
    "paper_iteration": _paper("iteration"),
}
"""``default``: DHICBFFilter as shipped; ``no_identify``: identify=False (the prior range
throughout); ``known_delay``: told the plant's input delay; ``paper_time`` /
``paper_iteration``: the paper's method as printed (:mod:`safety_filter.paper`). The privileged
oracle needs the MuJoCo model and is measured on the MuJoCo cells. The previous design's
columns are in the committed results of tag ``filter-v1-last``."""


@dataclass(frozen=True)
class Perturbation:
    """One change to the nominal plant or sensor (see the module docstring)."""

    name: str
    family: str
    value: float
    inertia: float = J0
    friction: float = FRICTION
    delay: int = 0
    noise: float = 0.0
    resolution: float = 0.0
    velocity: str = "measured"
    disturbance: float = 0.0
    payload: float = 0.0
    fast_bound: bool = False
    extra: dict[str, Any] = field(default_factory=dict)


PERTURBATIONS: list[Perturbation] = [
    Perturbation("nominal", "nominal", 0.0),
    *[
        Perturbation(f"noise_{s:g}", "noise", s, noise=s, velocity="difference")
        for s in (1e-6, 1e-5, 2e-5, 5e-5, 1e-4)
    ],
    Perturbation("noise_1e-4_noisy_velocity", "noise_measured_v", 1e-4, noise=1e-4),
    *[
        Perturbation(f"encoder_{r:g}", "quantisation", r, resolution=r, velocity="difference")
        for r in (1e-6, 1e-5)
    ],
    *[Perturbation(f"delay_{d}", "delay", d, delay=d) for d in (1, 3, 5)],
    *[Perturbation(f"inertia_x{s:g}", "inertia", s, inertia=J0 * s) for s in (0.1, 0.3, 3.0, 10.0)],
    *[Perturbation(f"friction_{f:g}", "friction", f, friction=f) for f in (0.35, 0.7, 1.0)],
    Perturbation("payload_x1-x3", "payload", 3.0, payload=3.0),
    Perturbation("disturbance_0.2_2hz", "disturbance", 0.2, disturbance=0.2),
    Perturbation("fast_bound", "fast_bound", 1.0, fast_bound=True),
]
"""The plant family's perturbations; the names are slugs (``--perturbations``, the CSV)."""

RENAMED_PERTURBATIONS: dict[str, str] = {
    **{f"noise {s:g}": f"noise_{s:g}" for s in (1e-6, 1e-5, 2e-5, 5e-5, 1e-4)},
    "noise 1e-4, noisy velocity": "noise_1e-4_noisy_velocity",
    **{f"encoder {r:g}": f"encoder_{r:g}" for r in (1e-6, 1e-5)},
    **{f"delay {d}": f"delay_{d}" for d in (1, 3, 5)},
    **{f"inertia x{s:g}": f"inertia_x{s:g}" for s in (0.1, 0.3, 3.0, 10.0)},
    **{f"friction {f:g} N·m": f"friction_{f:g}" for f in (0.35, 0.7, 1.0)},
    "payload (inertia x1-x3 per iteration)": "payload_x1-x3",
    "disturbance 0.2 N·m, 2 Hz": "disturbance_0.2_2hz",
    "fast bound 0.1+0.05 sin 4πt": "fast_bound",
}
"""Former names (spaces, units, unicode) as result files written before the slugs hold them;
refused on the command line with the slug."""

NOMINALS = ("push", "square", "random", "pd", "learning")
"""``push``: +|u|max toward the bound; ``square``: ±|u|max at 5 Hz; ``random``: uniform in the
box, seeded; ``pd``: a high-gain PD (kp 200, kd 20) on a reference beyond the bound;
``learning``: a P-type ILC with PD feedback learning that reference (its RMSE is reported)."""

QUICK_FILTERS = ("default", "paper_time")
SLOW_FILTERS = ("paper_time", "paper_iteration")
QUICK_PERTURBATIONS = (
    "nominal",
    "noise_2e-05",
    "noise_0.0001",
    "encoder_1e-05",
    "delay_3",
    "inertia_x10",
    "friction_1",
    "fast_bound",
)


def _reference(steps: int) -> NDArray[np.float64]:
    t = np.arange(steps + 1) * DT
    return 0.15 * (1.0 - np.cos(2.0 * np.pi * t / (steps * DT)))  # 0 -> 0.3 rad -> 0


def _bound(p: Perturbation, steps: int) -> NDArray[np.float64]:
    t = np.arange(steps + 1) * DT
    if p.fast_bound:
        return (0.1 + 0.05 * np.sin(4.0 * np.pi * t))[:, None]
    return np.full((steps + 1, 1), 0.2)


class _Learner:
    """P-type ILC on top of a PD: u_{i+1}(k) = u_i(k) + γ·e_i(k+1), e = y_d - y."""

    def __init__(self, ref: NDArray[np.float64]) -> None:
        self.ref = ref
        self.ff = np.zeros(ref.size - 1)
        self.last_rmse = math.nan

    def act(self, k: int, y: NDArray[np.float64], v: NDArray[np.float64] | None) -> Any:
        vv = 0.0 if v is None else float(v[0])
        e = self.ref[k] - float(y[0])
        return np.array([np.clip(self.ff[k] + 30.0 * e - 3.0 * vv, -UMAX, UMAX)])

    def learn(self, it: int, q: NDArray[np.float64], u: NDArray[np.float64]) -> None:
        e = self.ref - q[:, 0]
        self.last_rmse = float(np.sqrt(np.mean(e**2)))
        self.ff = np.clip(self.ff + 20.0 * e[1:], -UMAX, UMAX)


def run_cell(
    filter_name: str, perturbation: str, nominal: str, iterations: int, steps: int, seed: int = 0
) -> dict[str, Any]:
    """One cell of the grid; returns its row."""
    p = perturbation_of(perturbation)
    rng = np.random.default_rng(seed)

    def disturbance(t: float) -> NDArray[np.float64]:
        return np.array([p.disturbance * math.sin(2.0 * math.pi * 2.0 * t)])

    plant = JointPlant(
        np.array([p.inertia]),
        damping=DAMPING,
        friction=p.friction,
        delay=p.delay,
        disturbance=disturbance if p.disturbance else None,
        sensor=SensorModel(p.noise, p.resolution, p.velocity, velocity_noise=10.0 * p.noise),  # type: ignore[arg-type]
        seed=seed,
    )
    core = FILTERS[filter_name](1, p.delay)
    bound = _bound(p, steps)
    ref = _reference(steps)
    learner = _Learner(ref) if nominal == "learning" else None
    beyond = 0.4 * np.ones(steps + 1)

    def nom(k: int, y: NDArray[np.float64], v: NDArray[np.float64] | None) -> Any:
        if nominal == "push":
            return np.array([UMAX])
        if nominal == "square":
            return np.array([UMAX if (k // 100) % 2 == 0 else -UMAX])
        if nominal == "random":
            return rng.uniform(-UMAX, UMAX, 1)
        if nominal == "pd":
            vv = 0.0 if v is None else float(v[0])
            return np.array([200.0 * (beyond[k] - float(y[0])) - 20.0 * vv])
        assert learner is not None
        return learner.act(k, y, v)

    def before(it: int) -> None:
        if p.payload:
            plant.inertia = np.array([p.inertia * (1.0 + (p.payload - 1.0) * rng.uniform())])

    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SafetyFilterWarning)
        r = run_filtered(
            plant,
            core,
            nom,
            bound,
            None,
            steps,
            np.zeros(1),
            iterations,
            before_iteration=before,
            after_iteration=None if learner is None else learner.learn,
        )
    excess = r["q"][:, :, 0] - bound[:, 0][None, :]
    tol = 1e-4 + 3.0 * p.noise
    gap_last = float(np.mean(np.maximum(-excess[-1], 0.0)))
    return {
        "filter": filter_name,
        "perturbation": p.name,
        "family": p.family,
        "value": p.value,
        "nominal": nominal,
        "seed": seed,
        "iterations": iterations,
        "steps": steps,
        "viol": int((excess > tol).sum()),
        "max_violation": float(max(excess.max(), 0.0)),
        "max_violation_iter0": float(max(excess[0].max(), 0.0)),
        "infeasible_steps": int(r["infeasible"].sum()),
        "max_abs_u": float(np.abs(r["u"]).max()),
        "mean_gap_last": gap_last,
        "rmse_last": learner.last_rmse if learner is not None else math.nan,
        "wall_s": time.perf_counter() - t0,
    }


MUJOCO_CASES: dict[str, dict[str, Any]] = {
    "panda_nominal": {},
    "panda_realistic": {
        "initial_state_noise": 1e-4,
        "measurement_noise": 2e-5,
        "disturbance": 0.01,
    },
    "panda_noise_1e-4": {"measurement_noise": 1e-4},
    "panda_stretched_pose": {"initial_qpos": [0.0, 1.2, 0.0, -0.3, 0.0, 1.57, 0.785]},
    "panda_payload_3kg": {"payload_mass": 3.0},
}
"""Cells on the shipped MuJoCo Panda (scenario ``paper``): what the plant family cannot show
(coupling, the real inertia map, the env's own noise model)."""

MUJOCO_LABELS: dict[str, str] = {
    "panda_nominal": "panda nominal",
    "panda_realistic": "panda realistic preset",
    "panda_noise_1e-4": "panda noise 1e-4",
    "panda_stretched_pose": "panda stretched pose (M11 3.5)",
    "panda_payload_3kg": "panda payload 3 kg",
}
"""What the summary table calls each MuJoCo case (also their names in files written before the
slugs)."""

RENAMED_CASES: dict[str, str] = {label: slug for slug, label in MUJOCO_LABELS.items()}
"""Former MuJoCo case names (their labels), as files written before the slugs hold them."""


def perturbation_of(name: str) -> Perturbation:
    """The perturbation ``name`` (a slug).

    Raises:
        UnknownComponentError: no such perturbation (a former name is not one: the CLI says
            which slug replaced it).
    """
    from agents.errors import UnknownComponentError

    for x in PERTURBATIONS:
        if x.name == name:
            return x
    raise UnknownComponentError("perturbation", name, [x.name for x in PERTURBATIONS])


def names_in_files(slug: str) -> tuple[str, ...]:
    """Every name a result file may hold for the perturbation or MuJoCo case ``slug``: the slug,
    then its former name (a file written before the slugs holds that)."""
    former = {**RENAMED_PERTURBATIONS, **RENAMED_CASES}
    return (slug, *[old for old, new in former.items() if new == slug])


MUJOCO_FILTERS = ("default", "no_identify", "oracle", "paper_time")
MUJOCO_NOMINALS = ("push", "mfipc")


def run_mujoco_cell(
    filter_name: str, case: str, nominal: str, iterations: int, seed: int = 0
) -> dict[str, Any]:
    """One cell on PandaILC-v0 (paper scenario): violations of the true joint position."""
    import gymnasium as gym

    import panda_ilc_env  # noqa: F401
    from agents import CallableAgent, run_iteration
    from agents.base import StepRecord
    from safety_filter import DHICBFSafetyFilter

    if case not in MUJOCO_CASES:
        from agents.errors import UnknownComponentError

        raise UnknownComponentError("MuJoCo case", case, list(MUJOCO_CASES))
    kwargs = MUJOCO_CASES[case]
    env = gym.make("PandaILC-v0", scenario="paper", **kwargs)
    if filter_name == "oracle":
        from safety_filter import SafetyFilterWrapper
        from safety_filter.comparators import OracleModelFactory

        env = SafetyFilterWrapper(env, OracleModelFactory())
    else:
        reading = {"default": None, "no_identify": None, "paper_time": "time"}
        extra = {"identify": False} if filter_name == "no_identify" else {}
        env = DHICBFSafetyFilter(env, reading=reading[filter_name], **extra)
    agent = None
    if nominal == "mfipc":
        from agents import MFIPCAgent

        agent = MFIPCAgent(env)
    noise = float(kwargs.get("measurement_noise", 0.0))
    tol = 1e-4 + 3.0 * noise
    push = CallableAgent(lambda obs, k: np.array([UMAX]))
    tally = {"viol": 0, "fallback": 0, "max_v": 0.0, "max_v0": 0.0, "max_u": 0.0, "it": 0}

    def count(r: StepRecord) -> None:
        v = float(r.info["violation"])
        tally["viol"] += v > tol
        tally["max_v"] = max(tally["max_v"], v)
        if tally["it"] == 0:
            tally["max_v0"] = max(tally["max_v0"], v)
        sf = r.info["safety_filter"]
        tally["fallback"] += bool(sf["fallback"])
        tally["max_u"] = max(tally["max_u"], float(np.abs(sf["applied"]).max()))

    rmse = math.nan
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SafetyFilterWarning)
        for it in range(iterations):
            tally["it"] = it
            metrics = run_iteration(env, agent or push, seed=seed if it == 0 else None,
                                    callback=count)  # fmt: skip
            if agent is not None:
                rmse = float(metrics["rmse_outside_conflict"])
    k = env.unwrapped.memory.last(complete_only=False).length
    return {
        "filter": filter_name,
        "perturbation": case,
        "family": "mujoco",
        "value": math.nan,
        "nominal": nominal,
        "seed": seed,
        "iterations": iterations,
        "steps": k,
        "viol": int(tally["viol"]),
        "max_violation": tally["max_v"],
        "max_violation_iter0": tally["max_v0"],
        "infeasible_steps": int(tally["fallback"]),
        "max_abs_u": tally["max_u"],
        "mean_gap_last": math.nan,
        "rmse_last": rmse,
        "wall_s": time.perf_counter() - t0,
    }


def figure(rows: list[dict[str, Any]], path: Path) -> None:
    """Max violation against noise level and against inertia scale, one line per filter."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib not installed: no figure (pip install -e '.[plot]')")
        return
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for ax, fam, xlabel in (
        (axes[0], ("nominal", "noise"), "position noise σ (rad)"),
        (axes[1], ("nominal", "inertia"), "inertia / 0.63 kg·m²"),
    ):
        for filt in sorted({r["filter"] for r in rows}):
            pts: dict[float, float] = {}
            for r in rows:
                if r["filter"] != filt or r["family"] not in fam:
                    continue
                x = r["value"] if r["family"] != "nominal" else (1e-7 if fam[1] == "noise" else 1.0)
                pts[x] = max(pts.get(x, 0.0), r["max_violation"])
            if pts:
                xs = sorted(pts)
                ax.plot(xs, [max(pts[x], 1e-9) for x in xs], "o-", label=filt)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.axhline(1e-4, color="k", lw=0.8, ls=":")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("max violation over nominals (rad; 1e-9 = none)")
    axes[0].legend(fontsize=7)
    fig.suptitle("Robustness: largest violation of the true position (dotted: 1e-4 rad)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``panda-ilc robustness``."""
    from scripts.arguments import name_of

    p.add_argument(
        "--filters",
        nargs="+",
        type=name_of("filter", FILTERS),
        default=None,
        metavar="NAME",
        help=f"filters ({', '.join(FILTERS)}; default: all; --quick: default and paper_time)",
    )
    p.add_argument(
        "--perturbations",
        nargs="+",
        default=None,
        type=name_of("perturbation", [x.name for x in PERTURBATIONS], RENAMED_PERTURBATIONS),
        metavar="NAME",
        help=f"perturbations ({', '.join(x.name for x in PERTURBATIONS)}; default: all)",
    )
    p.add_argument(
        "--nominals",
        nargs="+",
        type=name_of("nominal", NOMINALS),
        default=list(NOMINALS),
        metavar="NAME",
        help=f"nominals ({', '.join(NOMINALS)}; default: all)",
    )
    p.add_argument("--iterations", type=int, default=3, help="iterations per cell (default 3)")
    p.add_argument("--steps", type=int, default=3000, help="steps per iteration (default 3000)")
    p.add_argument("--jobs", type=int, default=1, help="worker processes (default 1)")
    p.add_argument(
        "--quick",
        action="store_true",
        help="CI-sized: 2 filters x 8 perturbations x 2 nominals, 2 iterations of 1500",
    )
    p.add_argument(
        "--mujoco-iterations",
        type=int,
        default=3,
        help="iterations of the MuJoCo Panda cells (0: skip them; --quick: skipped)",
    )
    p.add_argument("--seed", type=int, default=0, help="the development seed (default 0)")
    p.add_argument(
        "--held-out-seed",
        type=int,
        default=None,
        help="the held-out seed of the random cells (default: from the commit, see "
        "scripts.provenance.held_out_seed)",
    )
    p.add_argument("--out", default="docs/benchmarks/robustness", help="output folder")


def _random(cell: tuple[Any, ...]) -> bool:
    """Whether a cell's outcome depends on its seed (sensor noise, a random nominal, the payload
    draw; on the Panda, the env's noise options): those run on both seeds."""
    if len(cell) == 4:  # a MuJoCo cell
        return bool({"measurement_noise", "initial_state_noise"} & set(MUJOCO_CASES[cell[1]]))
    p = next(x for x in PERTURBATIONS if x.name == cell[1])
    return p.noise > 0 or p.payload > 0 or cell[2] == "random"


def main(args: argparse.Namespace) -> int:
    """Run the grid on the development seed and, for the cells that draw random numbers, on the
    held-out seed; write the CSV, the result file and the figure. Exit status 1 when a cell of
    the default filter violates."""
    filters = args.filters or (list(QUICK_FILTERS) if args.quick else list(FILTERS))
    perts = args.perturbations or (
        list(QUICK_PERTURBATIONS) if args.quick else [x.name for x in PERTURBATIONS]
    )
    nominals = (
        ["push", "square"] if args.quick and args.nominals == list(NOMINALS) else args.nominals
    )
    iters, steps = (2, 1500) if args.quick else (args.iterations, args.steps)
    # provenance at the start: the run rewrites its own (tracked) result files
    from scripts.provenance import held_out_seed, provenance, script_arguments, write_result

    prov = provenance(["python", "-m", "scripts.robustness", *script_arguments(args, "robustness")])
    held = args.held_out_seed if args.held_out_seed is not None else held_out_seed(prov)
    cells = [
        (f, p, n, iters, steps)
        for f in filters
        for p in perts
        for n in nominals
        # the paper-literal readings run the general (slow) path of the previous design: one
        # perturbation per family and two nominals are enough to show how they fail
        if f not in SLOW_FILTERS or (p in QUICK_PERTURBATIONS and n in ("push", "random"))
    ]
    mj_iters = 0 if args.quick else args.mujoco_iterations
    if mj_iters > 0:
        cells += [(f, c, n, mj_iters) for f in MUJOCO_FILTERS for c in MUJOCO_CASES
                  for n in MUJOCO_NOMINALS]  # fmt: skip
    seeded = [(*c, args.seed) for c in cells]
    seeded += [(*c, held) for c in cells if _random(c)]
    t0 = time.perf_counter()
    rows = _run_all(seeded, args.jobs)
    out = Path(args.out)
    write_csv(out / "robustness.csv", rows)
    meta = {"wall_s": time.perf_counter() - t0, "cells": len(rows),
            "seeds": {"development": args.seed, "held_out": held}}  # fmt: skip
    figure([r for r in rows if r["seed"] == args.seed], out / "robustness.png")
    write_result(out / "robustness.json", "rob", prov=prov, module="scripts.robustness",
                 **summarise(rows, meta), data_files=["robustness.csv"], **meta)  # fmt: skip
    bad = [r for r in rows if r["filter"] == "default" and r["viol"] > 0]
    print(
        f"{len(rows)} cells in {meta['wall_s']:.0f} s; default filter: "
        f"{len(bad)} cells with violations; results in {out}"
    )
    return 1 if bad else 0


def summarise(rows: list[dict[str, Any]], meta: dict[str, Any]) -> dict[str, Any]:
    """The summary the pages quote and the table, from the cells' rows (development seed in the
    table; the default filter's counts on both seeds side by side)."""
    dev, held = meta["seeds"]["development"], meta["seeds"]["held_out"]

    held_cells = {(r["filter"], r["perturbation"], r["nominal"]) for r in rows if r["seed"] == held}

    def default(seed: int, random_only: bool) -> dict[str, Any]:
        sel = [r for r in rows if r["filter"] == "default" and r["seed"] == seed]
        if random_only:
            sel = [r for r in sel if (r["filter"], r["perturbation"], r["nominal"]) in held_cells]
        return {"bad": sum(int(r["viol"]) > 0 for r in sel), "cells": len(sel)}

    def noise4(filt: str, nominal: str, col: str) -> Any:
        sel = [r for r in rows if r["filter"] == filt and r["nominal"] == nominal
               and r["perturbation"] in names_in_files("panda_noise_1e-4")
               and r["seed"] == dev]  # fmt: skip
        return sel[0][col] if sel else None

    summary: dict[str, Any] = {
        "cells": len(rows),
        "wall_s": meta["wall_s"],
        "seed": {"development": dev, "held_out": held},
        "default": default(dev, False),
        "random": {"development": default(dev, True), "held_out": default(held, True)},
        "noise4": {
            "iterations": noise4("default", "mfipc", "iterations"),
            "mfipc": {f: noise4(f, "mfipc", "rmse_last") for f in ("default", "oracle")},
        },
    }
    return {"summary": summary,
            "tables": {"main": summary_table([r for r in rows if r["seed"] == dev])}}  # fmt: skip


def summary_table(rows: list[dict[str, Any]]) -> str:
    """Markdown: per filter (columns) and perturbation family (rows), the cells with samples past
    1e-4 rad + 3σ out of those run, and the largest violation (rad)."""
    # the retired design's columns (v1, v1_const_alpha) appear in results made before its tag
    order = ["default", "no_identify", "known_delay", "v1", "v1_const_alpha", *FILTERS, "oracle"]
    filters = [f for f in dict.fromkeys(order) if any(r["filter"] == f for r in rows)]
    fams: list[str] = []

    def family(r: dict[str, Any]) -> str:
        # a MuJoCo case is its own row, under its label (files before the slugs hold the label)
        p = str(r["perturbation"])
        return MUJOCO_LABELS.get(p, p) if r["family"] == "mujoco" else str(r["family"])

    for r in rows:
        fam = family(r)
        if fam not in fams:
            fams.append(fam)
    body = []
    for fam in fams:
        cells = []
        for f in filters:
            sel = [r for r in rows if r["filter"] == f and family(r) == fam]
            if not sel:
                cells.append("–")
                continue
            bad = sum(int(r["viol"]) > 0 for r in sel)
            worst = max(float(r["max_violation"]) for r in sel)
            cells.append(f"{bad}/{len(sel)}, {worst:.1e}" if worst > 0 else f"{bad}/{len(sel)}, 0")
        body.append([fam, *cells])
    return markdown_table(["perturbation", *filters], body)


def _run_all(cells: list[tuple[Any, ...]], jobs: int) -> list[dict[str, Any]]:
    """Run the cells (in ``jobs`` processes when > 1), printing each row as it comes."""
    from scripts.sweep import map_jobs

    rows = []
    for row in map_jobs(_star, cells, jobs):
        rows.append(row)
        _print(row)
    return rows


def _star(c: tuple[Any, ...]) -> dict[str, Any]:
    return run_mujoco_cell(*c) if len(c) == 5 else run_cell(*c)


def _print(r: dict[str, Any]) -> None:
    print(
        f"{r['filter']:16s} {r['perturbation']:38s} {r['nominal']:8s} viol={r['viol']:6d} "
        f"max={r['max_violation']:.2e} infeas={r['infeasible_steps']:5d} "
        f"gap={r['mean_gap_last']:.2e} rmse={r['rmse_last']:.2e} ({r['wall_s']:.1f} s)",
        flush=True,
    )


if __name__ == "__main__":
    import sys

    from scripts.cli import main as cli_main

    sys.exit(cli_main(["robustness", *sys.argv[1:]]))
