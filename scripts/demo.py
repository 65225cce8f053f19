"""``panda-ilc demo``, the main job: a learning agent on PandaILC-v0 without and behind the
DHI-CBF safety filter, printed per iteration and drawn in one figure.

    panda-ilc demo [--scenario paper] [--agent mfipc] [--filter none dhi-cbf]
                   [--iterations 10] [--noise none] [--seed 0] [--out results/demo.png]

(``python -m scripts.demo`` takes the same arguments.) Each ``--filter`` (the names of
``panda-ilc compare --filters``; ``none`` is no filter) is one run of ``--iterations`` iterations
from a seeded reset. Per iteration it prints the RMSE outside the conflict, the samples past a
bound of the **true** position (the joint, MuJoCo's state) and of the **measured** one (what the
sensor reports, what the agent and the filter see: the same without ``--noise``), the largest
true violation, and how many steps the filter **changed** the agent's action and by how much at
most. The figure (``--out``) has the learning curve, the violations per iteration of every run
and the last iteration of every run against the reference and the bounds, one panel per joint,
the samples past a bound in red; every row of the table goes to the ``.json`` beside it, with
the command, commit and package versions. The figure needs matplotlib (the ``plot`` extra);
without it the demo prints the table and the pip command, and exits 0. Nothing here needs torch or
stable-baselines3 (unless ``--agent`` names an ``rl-*`` checkpoint).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

import panda_ilc_env
from agents.base import run_iteration
from agents.loop import IterationTrace
from agents.registry import AGENTS, FILTERS, SCENARIOS, make_agent, make_filter
from scripts.arguments import name_of

__all__ = [
    "DEFAULT_AGENT",
    "DEFAULT_FILTERS",
    "NOISE",
    "PLOT_HINT",
    "add_arguments",
    "filter_label",
    "main",
    "run",
    "save_figure",
    "violation_mask",
]

DEFAULT_AGENT = "mfipc"
"""MFIPC, the paper's learning agent (the variant that converges on this plant)."""

DEFAULT_FILTERS = ("none", "dhi-cbf")
"""Without and behind the default filter: what the filter is for, in one figure."""

NOISE: dict[str, dict[str, float]] = {
    "none": {},
    # The comparison's "realistic" preset (scripts/compare.py): start error, sensor noise, torque
    # disturbance; here it makes the measured position differ from the true one.
    "realistic": {"initial_state_noise": 1e-4, "measurement_noise": 2e-5, "disturbance": 0.01},
}
"""``--noise`` presets: PandaILC-v0 keyword arguments."""

PLOT_HINT = "no figure: matplotlib is not installed; pip install -e '.[plot]' for the figure"
"""The line printed instead of saving the figure on a core-only install."""

_LABELS = {"none": "no filter", "dhi-cbf": "DHI-CBF filter"}


def filter_label(name: str) -> str:
    """The filter ``name`` as the table, the legend and the title call it."""
    return _LABELS.get(name, name)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``panda-ilc demo``."""
    p.add_argument(
        "--scenario",
        type=name_of("scenario", SCENARIOS),
        default="paper",
        help="the task (default paper, the paper's Fig. 3 task; `panda-ilc list` shows them)",
    )
    p.add_argument(
        "--agent",
        type=name_of("agent", AGENTS),
        default=DEFAULT_AGENT,
        help=f"the learning agent (default {DEFAULT_AGENT}; pd, ilc, mfipc-paper, ...: "
        "`panda-ilc list`)",
    )
    p.add_argument(
        "--filter",
        nargs="+",
        type=name_of("filter", FILTERS),
        default=list(DEFAULT_FILTERS),
        metavar="NAME",
        help="one run per filter, as `panda-ilc compare --filters` names them; none: no filter "
        f"(default: {' '.join(DEFAULT_FILTERS)})",
    )
    p.add_argument("--iterations", type=int, default=10, help="ILC iterations per run (default 10)")
    p.add_argument(
        "--noise",
        type=name_of("noise preset", NOISE),
        default="none",
        help="env noise preset: none (default) or realistic (start error, sensor noise, torque "
        "disturbance: the measured position is then not the true one)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of each run's first reset")
    p.add_argument(
        "--out", type=Path, default=Path("results/demo.png"), help="figure (default %(default)s)"
    )


def _have_matplotlib() -> bool:
    """Whether matplotlib can be imported (it is the optional ``plot`` extra)."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return False
    return True


def violation_mask(env: gym.Env[Any, Any]) -> NDArray[np.bool_]:
    """Samples of the last iteration whose recorded position is past a bound by more than the
    env's violation tolerance, shape ``(T + 1, n)``: the samples counted in ``violation_count``
    (the true position in simulation, the measured one on a robot)."""
    u: Any = env.unwrapped
    tr = u.trajectory()
    y = np.asarray(tr["output_true"])
    past = np.maximum(y - np.asarray(tr["upper"]), np.asarray(tr["lower"]) - y)
    with np.errstate(invalid="ignore"):  # NaN samples after a divergence are not violations
        return np.asarray(past > u.violation_tolerance)


def _run_of(env: gym.Env[Any, Any], label: str, history: list[dict[str, float]]) -> Any:
    from scripts.plotting import DemoRun

    u: Any = env.unwrapped
    tr = u.trajectory()
    return DemoRun(label, list(history), np.asarray(tr["output_true"]), violation_mask(env))


def _plot(env: gym.Env[Any, Any], runs: Sequence[Any], title: str, caption: str, out: Path) -> None:
    from scripts.plotting import plot_demo

    u: Any = env.unwrapped
    task = u.task
    out.parent.mkdir(parents=True, exist_ok=True)
    plot_demo(
        out,
        np.asarray(task.time),
        np.asarray(task.reference),
        np.asarray(task.upper),
        np.asarray(task.lower),
        np.asarray(task.conflict),
        u.joint_ids,
        runs,
        title=title,
        caption=caption,
    )


def save_figure(
    env: gym.Env[Any, Any], history: list[dict[str, float]], title: str, out: Path
) -> None:
    """The demo's figure of one run that has just ended on ``env`` (``history``: its metrics per
    iteration) to ``out`` (PNG; parent directories are created). Needs matplotlib."""
    label = "DHI-CBF filter" if hasattr(env, "timing_stats") else "no filter"
    _plot(env, [_run_of(env, label, history)], title, "", out)


def _rises_after_identification(runs: Sequence[Any], inertia: Any) -> bool:
    """Whether an agent that identified its inertia after iteration 0 had a larger error in
    iteration 1 than in iteration 0 in some run (the gains changed in between)."""
    if inertia is None:
        return False
    return any(
        len(r.history) > 1
        and r.history[1]["rmse_outside_conflict"] > r.history[0]["rmse_outside_conflict"]
        for r in runs
    )


def _caption(runs: Sequence[Any], joint_ids: Sequence[int], inertia: Any) -> str:
    """What the figure cannot say by itself: the words, and why an error rises after
    iteration 0 when it does."""
    words = [
        "True position: the joint (MuJoCo's state); measured: what the sensor reports, what the "
        "agent and the filter see. A sample is past a bound beyond 1e-6 rad."
    ]
    if _rises_after_identification(runs, inertia):
        from agents.identification import INERTIA_PRIOR

        est = ", ".join(f"joint {jid} {J:.2f}" for jid, J in zip(joint_ids, inertia, strict=True))
        words.append(
            f"Iteration 0 runs on gains designed for a {INERTIA_PRIOR:g} kg·m² prior inertia; "
            f"from iteration 1 on they follow the inertia identified from iteration 0 ({est} "
            "kg·m²). Where that is below the prior the gains get softer, so iteration 1 tracks "
            "worse than iteration 0 before learning brings the error down "
            "(docs/method_mfipc.md, 'Where J comes from')."
        )
    return " ".join(words)


def _header() -> str:
    return (
        f"{'filter':>16} {'iter':>4} {'rmse_out (rad)':>14} {'true viol':>9} {'meas viol':>9} "
        f"{'true max (rad)':>14} {'changed':>7} {'max|Δu| N·m':>11}"
    )


def _filter_changes(trace: IterationTrace) -> tuple[int, float]:
    """Steps at which the filter changed the action, and the largest change (N·m)."""
    corr = np.abs(trace.correction[: trace.steps])
    return int((corr > 0).any(axis=1).sum()), float(corr.max(initial=0.0))


def _row(label: str, i: int, m: dict[str, Any], filtered: bool) -> str:
    changed = f"{m['filter_changed_steps']:7d}" if filtered else f"{'-':>7}"
    largest = f"{m['filter_max_correction']:11.3f}" if filtered else f"{'-':>11}"
    return (
        f"{label:>16} {i:4d} {m['rmse_outside_conflict']:14.3e} "
        f"{int(m['true_violation_count']):9d} {int(m['measured_violation_count']):9d} "
        f"{m['true_max_violation']:14.2e} {changed} {largest}"
    )


def _record(
    args: argparse.Namespace, filters: Sequence[str], runs: Sequence[Any], elapsed: float
) -> dict[str, Any]:
    """What the demo writes next to its figure: every row of the table, and how it was made
    (command, commit, clean tree, machine, package versions)."""
    from scripts.provenance import provenance

    return {
        **provenance(["panda-ilc", *getattr(args, "argv", ["demo"])]),
        "scenario": args.scenario,
        "agent": args.agent,
        "noise": args.noise,
        "seed": args.seed,
        "wall_s": elapsed,
        "rows": [
            {"filter": name, "iteration": i, **m}
            for name, r in zip(filters, runs, strict=True)
            for i, m in enumerate(r.history)
        ],
    }


def run(args: argparse.Namespace) -> int:
    """Run ``panda-ilc demo``; returns the exit status."""
    if args.iterations < 1:
        print("panda-ilc demo: --iterations must be at least 1", file=sys.stderr)
        return 2
    filters = list(dict.fromkeys(args.filter))  # each once, in the order given
    scenario = panda_ilc_env.SCENARIOS[args.scenario]
    joints = ", ".join(str(j) for j in scenario.joints)
    names = " and ".join(filter_label(f) for f in filters)
    print(
        f"{args.agent} on {args.scenario} (joint{'s' if len(scenario.joints) > 1 else ''} "
        f"{joints}, {scenario.duration:g} s), {args.iterations} iterations, {names}"
        + ("" if args.noise == "none" else f", noise {args.noise}")
    )
    print(
        "  true viol / meas viol: samples past a bound of the true / the measured position; "
        "changed: steps the filter changed the action"
    )
    print(_header())
    runs, env, inertia = [], None, None
    start = time.perf_counter()
    for name in filters:
        if env is not None:
            env.close()
        env = make_filter(name, gym.make(panda_ilc_env.ENV_ID, scenario=args.scenario,
                                         **NOISE[args.noise]))  # fmt: skip
        agent = make_agent(args.agent, env)
        base: Any = env.unwrapped
        trace = IterationTrace(base.horizon, base.n_joints)
        history: list[dict[str, float]] = []
        for i in range(args.iterations):
            m: dict[str, Any] = run_iteration(
                env, agent, seed=args.seed if i == 0 else None, trace=trace
            )
            m["filter_changed_steps"], m["filter_max_correction"] = _filter_changes(trace)
            history.append(m)
            print(_row(filter_label(name), i, m, name != "none"), flush=True)
        runs.append(_run_of(env, filter_label(name), history))
        est = getattr(agent, "identification", None)
        if est is not None and inertia is None:
            inertia = np.asarray(est.inertia)
            joints_j = ", ".join(
                f"joint {jid}: {J:.3f} kg·m² ({why})"
                for jid, J, why in zip(base.joint_ids, est.inertia, est.reasons, strict=True)
            )
            print(f"  inertia identified from iteration 0 (gains re-derived): {joints_j}")
    elapsed = time.perf_counter() - start
    assert env is not None  # at least one filter: argparse's nargs="+"
    title = f"{args.agent} on {args.scenario}: {names}"
    record = _record(args, filters, runs, elapsed)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    data = args.out.with_suffix(".json")
    data.write_text(json.dumps(record, indent=1) + "\n")
    if _have_matplotlib():
        caption = _caption(runs, env.unwrapped.joint_ids, inertia)
        _plot(env, runs, title, caption, args.out)
        print(f"{len(filters)} x {args.iterations} iterations in {elapsed:.1f} s; "
              f"figure saved to {args.out}, numbers to {data}")  # fmt: skip
    else:
        print(f"{len(filters)} x {args.iterations} iterations in {elapsed:.1f} s; numbers saved "
              f"to {data}; {PLOT_HINT}")  # fmt: skip
    env.close()
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m scripts.demo ARGS``: the same as ``panda-ilc demo ARGS``."""
    from scripts.cli import main as cli_main

    return cli_main(["demo", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    sys.exit(main())
