"""``panda-ilc robot``: filtered ILC iterations on a Franka through franky (PandaILCFranka-v0).

    panda-ilc robot --sim [--iterations 6] [--push-iterations 1] [--torque-limit 3.0]
                          [--agent mfipc] [--out results/robot]
    panda-ilc robot --host IP --upper-bound RAD --torque-limit N·m [--yes] ...

``--sim`` starts franky-sim's FR3 in this process on 127.0.0.1 and runs, behind the default
DHI-CBF filter, first a constant push toward the upper bound (``--push-fraction`` of the torque
box) and then a learning agent, and checks every physics step's **true** joint position (the
simulator's MuJoCo data, not the state the filter saw) against the bounds. It also runs the
push and the learning agent on PandaILC-v0 (MuJoCo, no robot) with and without a one-cycle
input delay, with this package's friction and with franky-sim's (``--delay-check``), which
separates the effect of the robot loop's delay from franky-sim's friction. ``--host`` runs the
same iterations on a real arm after a confirmation prompt, with the user's own bound; it has no
true-position check (the robot's own state is all there is).

Timing faults: ``--sim-process`` serves the simulator from a process of its own (in this process
it shares the interpreter, so its clock slows with the controller and a busy machine shows few
late cycles), and ``--load N`` runs N busy processes beside the controller for the whole run;
the late and missed cycles of each iteration are in the table.

Prints the per-iteration table (RMSE, violations, late cycles, the filter's cost per cycle),
saves the figure of the demo (``robot.png``) and writes ``robot.json`` (every row, the exact
command, git commit, clean tree or not, machine, package versions) in ``--out``.
"""

from __future__ import annotations

import argparse
import ipaddress
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

__all__ = ["AGENTS", "DEFAULT_TORQUE_LIMIT", "add_arguments", "main"]

DEFAULT_TORQUE_LIMIT = 3.0
"""Torque box (N·m) of the simulated run: franky-sim's FR3 has 1.137 N·m of dry friction on
joints 1-4, above the paper's 0.7 N·m (at which joint 1 does not move at all); 3 N·m leaves
1.9 N·m above friction, about 2.9 rad/s² on joint 1 (≈ 0.65 kg·m² measured at the start pose)."""

TRUE_TOLERANCE = 1e-4
"""A physics step counts as past a bound when its true position is past it by more than this
(rad)."""

AGENTS = ("mfipc", "ilc", "pd")
"""The learning agents ``--agent`` takes."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``panda-ilc robot``."""
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--sim", action="store_true", help="franky-sim on 127.0.0.1, in-process")
    where.add_argument("--host", help="address of a real Franka (asks for confirmation)")
    from panda_ilc_env.task import SCENARIOS
    from scripts.arguments import name_of

    p.add_argument(
        "--scenario", default="paper", type=name_of("scenario", SCENARIOS),
        help="task scenario (default paper)",
    )  # fmt: skip
    p.add_argument(
        "--agent", default="mfipc", type=name_of("agent", AGENTS), help="mfipc, ilc or pd"
    )
    p.add_argument("--iterations", type=int, default=6, help="learning-agent iterations")
    p.add_argument("--push-iterations", type=int, default=1, help="iterations of the constant push")
    p.add_argument(
        "--unfiltered-iterations",
        type=int,
        default=0,
        help="--sim only: then the agent without the filter (it tracks through the bound)",
    )
    p.add_argument("--push-fraction", type=float, default=0.8, help="push = this x the box")
    p.add_argument(
        "--torque-limit",
        type=float,
        default=None,
        help=f"torque box (N·m); default {DEFAULT_TORQUE_LIMIT} with --sim, required with --host",
    )
    p.add_argument("--upper-bound", type=float, default=None, help="constant upper bound (rad)")
    p.add_argument("--lower-bound", type=float, default=None, help="constant lower bound (rad)")
    p.add_argument("--duration", type=float, default=None, help="iteration length (s)")
    p.add_argument(
        "--relative-dynamics-factor", type=float, default=0.2, help="speed of the reset motion"
    )
    p.add_argument(
        "--sim-process", action="store_true",
        help="--sim only: serve the simulator from a process of its own (its clock then keeps "
        "the robot's time while the controller is late, as on a real arm)",
    )  # fmt: skip
    p.add_argument(
        "--load", type=int, default=0, metavar="N",
        help="N busy processes competing for the CPU during the run (timing faults)",
    )  # fmt: skip
    p.add_argument("--delay-check", action=argparse.BooleanOptionalAction, default=True)
    p.add_argument("--yes", action="store_true", help="skip the confirmation prompt (--host)")
    p.add_argument("--out", type=Path, default=Path("results/robot"))


def _busy() -> None:  # pragma: no cover - runs in a child process
    """Burn one core until terminated (``--load``)."""
    while True:
        pass


def _start_load(n: int) -> list[Any]:
    """``n`` busy processes at normal priority."""
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")
    procs = [ctx.Process(target=_busy, daemon=True) for _ in range(n)]
    for p in procs:
        p.start()
    return procs


def _program() -> str:
    """How this process was started: the console script or ``python -m scripts.cli``."""
    return "python -m scripts.cli" if sys.argv[0].endswith("cli.py") else "panda-ilc"


def _agent(name: str, env: gym.Env[Any, Any]) -> Any:
    from agents.registry import make_agent

    return make_agent(name, env)


def _push(env: gym.Env[Any, Any], fraction: float) -> Any:
    from agents import CallableAgent

    box: Any = env.action_space
    u = np.asarray(box.high, dtype=np.float64) * fraction
    return CallableAgent(lambda obs, k: u)


def _run_iteration(
    env: gym.Env[Any, Any], agent: Any, seed: int | None
) -> tuple[dict[str, float], dict[str, Any]]:
    """One iteration (:func:`agents.run_iteration`); the metrics and the last step's info
    (robot error, cycle counts)."""
    from agents import run_iteration

    last: dict[str, Any] = {}
    metrics = run_iteration(env, agent, seed=seed, callback=lambda r: last.update(r.info))
    return metrics, last


def _row(
    phase: str,
    i: int,
    metrics: dict[str, float],
    info: dict[str, Any],
    env: gym.Env[Any, Any],
    sim: Any,
    wall: float,
) -> dict[str, Any]:
    base: Any = env.unwrapped
    stats = getattr(env, "timing_stats", None)
    nan = float("nan")
    timing = stats(reset=True) if stats is not None else {"median_us": nan, "p99_us": nan}
    # the robot env cannot see the true position (its true_* metrics are NaN): the row's true_*
    # are franky-sim's, below, or absent
    known = {k: v for k, v in metrics.items() if not k.startswith("true_")}
    row: dict[str, Any] = {
        "phase": phase,
        "iteration": i,
        **{k: float(v) for k, v in known.items()},
        "late_cycles": int(info.get("late_cycles", 0)),
        "missed_cycles": int(info.get("missed_cycles", 0)),
        "steps": int(info.get("step", 0)),
        "robot_error": base.robot_error,
        "filter_median_us": timing["median_us"],
        "filter_p99_us": timing["p99_us"],
        "wall_s": wall,
    }
    if sim is not None:
        _, viol = sim.true_violation(base.trajectory(), base.joint_ids)
        row["true_max_violation"] = float(viol.max()) if viol.size else float("nan")
        row["true_samples_past_1e-4"] = int(np.count_nonzero(viol > TRUE_TOLERANCE))
        row["true_samples"] = int(viol.size)
    return row


def _print_header(with_truth: bool) -> None:
    # "meas": the robot's measured joint position (what the env and the filter see, samples past
    # a bound by more than the env's 1e-6 rad); "true": franky-sim's own physics state at every
    # physics step, past by more than TRUE_TOLERANCE: two positions, two names
    truth = f" {'true_max':>10} {'true>1e-4':>9}" if with_truth else ""
    print(
        f"{'phase':>14} {'it':>3} {'rmse_out':>10} {'meas>1e-6':>9} {'meas_max':>9}{truth} "
        f"{'late':>5} {'missed':>6} {'filter µs':>10} {'error'}"
    )


def _print_row(r: dict[str, Any]) -> None:
    truth = (
        f" {r['true_max_violation']:10.2e} {r['true_samples_past_1e-4']:9d}"
        if "true_samples_past_1e-4" in r
        else ""
    )
    measured = int(r.get("measured_violation_count", r["violation_count"]))
    largest = r.get("measured_max_violation", r["max_violation"])
    print(
        f"{r['phase']:>14} {r['iteration']:3d} {r['rmse_outside_conflict']:10.3e} "
        f"{measured:9d} {largest:9.2e}{truth} {r['late_cycles']:5d} "
        f"{r['missed_cycles']:6d} {r['filter_median_us']:10.1f} {r['robot_error'] or ''}",
        flush=True,
    )


def _delay_check(args: argparse.Namespace, task: dict[str, Any]) -> list[dict[str, Any]]:
    """The constant push and the learning agent behind the default filter on PandaILC-v0
    (MuJoCo, this package's Panda), with and without a one-cycle input delay (the action of
    step k applied at step k+1, as in the robot loop) and with the model's own friction or
    franky-sim's 1.137 N·m on the controlled joints: which of the two breaks what."""
    import panda_ilc_env
    from agents import run_iteration
    from panda_ilc_env.franka_sim import SIM_FRICTION
    from safety_filter import DHICBFSafetyFilter
    from scripts.ablation import ActionDelay

    rows = []
    for delayed in (False, True):
        for friction in (None, SIM_FRICTION):
            inner = gym.make(panda_ilc_env.ENV_ID, **task)
            base: Any = inner.unwrapped
            if friction is not None:
                base.model.dof_frictionloss[base._idx] = friction
            env = DHICBFSafetyFilter(ActionDelay(inner, 1) if delayed else inner)
            case = {"input_delay_cycles": int(delayed), "friction": friction}
            for phase, n in (("push", args.push_iterations), (args.agent, args.iterations)):
                agent = _push(env, args.push_fraction) if phase == "push" else _agent(phase, env)
                for i in range(n):
                    m = run_iteration(env, agent, seed=0 if i == 0 else None)
                    rows.append({**case, "phase": phase, "iteration": i, **m})
            env.close()
    return rows


def _step_response(inner: gym.Env[Any, Any], torque: float) -> list[dict[str, Any]]:
    """A torque step on the first controlled joint (0 for 100 cycles, then ``torque`` N·m),
    with libfranka's torque low-pass off (the env's default) and at libfranka's 100 Hz default,
    the rate limit lifted so that only the delay and the low-pass shape the response. Per case:
    the velocity increments (rad/s per cycle) of the 8 samples after the step and the robot
    cycles between the step's action and the first sample that moves, minus one (the input
    delay). Each case is an iteration abandoned after 110 steps."""
    base: Any = inner.unwrapped
    saved = (base.cutoff_frequency, base.max_delta_tau)
    rows = []
    for cutoff in (None, 100.0):
        base.cutoff_frequency = 1000.0 if cutoff is None else cutoff
        base.max_delta_tau = 100.0
        inner.reset(seed=0)
        a = np.zeros(base.n_joints)
        for k in range(110):
            a[0] = 0.0 if k < 100 else torque
            inner.step(a)
        tr = base.trajectory()
        v, rt = tr["velocity"][:, 0], tr["robot_time"]
        first = 101 + int(np.argmax(np.abs(v[101:]) > 1e-4))
        rows.append(
            {
                "cutoff_hz": cutoff,
                "torque": torque,
                "velocity_increments": np.diff(v[100:109]).tolist(),
                "robot_cycles": np.round(np.diff(rt[100:109]) * 1e3).astype(int).tolist(),
                "input_delay_cycles": int(np.rint((rt[first] - rt[100]) * 1e3)) - 1,
            }
        )
    base.cutoff_frequency, base.max_delta_tau = saved
    return rows


def _confirm(args: argparse.Namespace) -> bool:
    print(
        f"About to move a real robot at {args.host}: all seven joints go to the start pose, then "
        f"{args.push_iterations} constant-push and {args.iterations} learning iterations of "
        f"{args.agent} under torque control, |u| <= {args.torque_limit} N·m, upper bound "
        f"{args.upper_bound} rad, lower bound {args.lower_bound} rad. The safety filter is a "
        "software layer under the robot's own limits and reflexes: keep the user stop in hand."
    )
    return input("Type 'yes' to go on: ").strip().lower() == "yes"


def _span(values: Sequence[Any], fmt: str) -> str:
    lo, hi = format(min(values), fmt), format(max(values), fmt)
    return lo if lo == hi else f"{lo}–{hi}"


def summarise(record: dict[str, Any]) -> dict[str, Any]:
    """The per-phase table and the values the pages quote, from the run's record."""
    from scripts.tables import markdown_table

    rows, check = record["rows"], record.get("delay_check", [])
    head = ["phase", "iterations", "largest true excursion past the bound, per iteration (rad; "
            "negative: stayed inside)", "samples past 1e-4 rad", "RMSE outside the conflict, per "
            "iteration (rad)", "late / missed cycles per iteration",
            "filter per cycle: median (p99)"]  # fmt: skip
    body = []
    for phase in dict.fromkeys(r["phase"] for r in rows):
        sel = [r for r in rows if r["phase"] == phase]
        filtered = not phase.endswith("-nofilter")
        body.append([
            "constant push" if phase == "push"
            else phase.replace("-nofilter", " without the filter")
            + (" behind the filter" if filtered else ""),
            len(sel), ", ".join(f"{r.get('true_max_violation', math.nan):.1e}" for r in sel),
            _span([r.get("true_samples_past_1e-4", -1) for r in sel], "d"),
            "—" if phase == "push" else ", ".join(f"{r['rmse_outside_conflict']:.1e}" for r in sel),
            f"{_span([r['late_cycles'] for r in sel], 'd')} / "
            f"{_span([r['missed_cycles'] for r in sel], 'd')}",
            f"{_span([r['filter_median_us'] for r in sel], '.2g')} µs "
            f"({_span([r['filter_p99_us'] for r in sel], '.3g')} µs)" if filtered else "—",
        ])  # fmt: skip
    agent = record["agent"]
    summary: dict[str, Any] = {
        "torque_limit": record["task"]["torque_limit"], "push_fraction": record["push_fraction"],
        "wall_s": record["wall_s"],
        "filter_share_pct": 0.1 * max(r["filter_median_us"] for r in rows if r["phase"] == agent),
    }  # fmt: skip
    if check:
        mf = [r for r in check if r["phase"] == agent]
        last = max(r["iteration"] for r in mf)

        def span(friction: Any, it: int) -> str:
            sel = [r for r in mf if r["friction"] == friction and r["iteration"] == it]
            return _span([r["rmse_outside_conflict"] for r in sel], ".1e")

        fr = max(r["friction"] or 0.0 for r in check)
        summary["friction"] = fr
        summary["mujoco"] = {
            "first": span(None, 0), "last": span(None, last),
            "friction_first": span(fr, 0), "friction_last": span(fr, last),
            "push_max": max(r["max_violation"] for r in check if r["phase"] == "push"),
            "mfipc_max": max(r["max_violation"] for r in mf),
        }  # fmt: skip
    return {"summary": summary, "tables": {"main": markdown_table(head, body)}}


def main(args: argparse.Namespace) -> int:
    """Run ``panda-ilc robot``; returns the exit status."""
    import panda_ilc_env
    from panda_ilc_env.franka_sim import FrankaSimulator, FrankaSimulatorProcess
    from safety_filter import DHICBFSafetyFilter
    from scripts.provenance import script_arguments

    argv = script_arguments(args, "robot")
    if args.iterations < 1 or args.push_iterations < 0 or args.unfiltered_iterations < 0:
        print(
            "panda-ilc robot: need --iterations >= 1, --push-iterations >= 0 and "
            "--unfiltered-iterations >= 0",
            file=sys.stderr,
        )
        return 2
    if args.unfiltered_iterations and not args.sim:
        print("panda-ilc robot: --unfiltered-iterations is for --sim only", file=sys.stderr)
        return 2
    if args.sim_process and not args.sim:
        print("panda-ilc robot: --sim-process is for --sim only", file=sys.stderr)
        return 2
    if args.load < 0:
        print(f"panda-ilc robot: --load must be >= 0, got {args.load}", file=sys.stderr)
        return 2
    if args.host is not None:
        try:
            ipaddress.ip_address(args.host)
        except ValueError:
            print(
                f"panda-ilc robot: --host must be an IP address, got {args.host!r}", file=sys.stderr
            )
            return 2
        if args.torque_limit is None or (args.upper_bound is None and args.lower_bound is None):
            print(
                "panda-ilc robot: on a real arm give your own --torque-limit and bound "
                "(--upper-bound and/or --lower-bound, rad)",
                file=sys.stderr,
            )
            return 2
        if not args.yes and not _confirm(args):
            print("not confirmed: nothing was moved")
            return 1
    torque_limit = DEFAULT_TORQUE_LIMIT if args.torque_limit is None else args.torque_limit
    task: dict[str, Any] = {"scenario": args.scenario, "torque_limit": torque_limit}
    if args.upper_bound is not None:
        task["upper_bound"] = args.upper_bound
    if args.lower_bound is not None:
        task["lower_bound"] = args.lower_bound
    if args.duration is not None:
        task["duration"] = args.duration
    host = "127.0.0.1" if args.sim else args.host

    from scripts.provenance import provenance

    prov = provenance([_program(), "robot", *argv])
    record: dict[str, Any] = {
        "host": "franky-sim on 127.0.0.1" if args.sim else "real robot",
        "task": task,
        "agent": args.agent,
        "push_fraction": args.push_fraction,
        "true_tolerance": TRUE_TOLERANCE,
        "sim_process": bool(args.sim_process),
        "load_processes": int(args.load),
    }
    rows: list[dict[str, Any]] = []
    history: list[dict[str, float]] = []
    simulator = FrankaSimulatorProcess if args.sim_process else FrankaSimulator
    sim = simulator(host=host) if args.sim else None
    if sim is not None:
        sim.start()
    load = _start_load(args.load)
    start = time.perf_counter()
    try:
        inner = gym.make(
            panda_ilc_env.FRANKA_ENV_ID,
            host=host,
            relative_dynamics_factor=args.relative_dynamics_factor,
            **task,
        )
        env = DHICBFSafetyFilter(inner)
        print(
            f"{args.push_iterations} push + {args.iterations} {args.agent} iterations behind the "
            f"DHI-CBF filter on {record['host']}, scenario {args.scenario!r}, "
            f"|u| <= {torque_limit} N·m"
        )
        _print_header(sim is not None)
        phases = [
            ("push", args.push_iterations, env),
            (args.agent, args.iterations, env),
            (f"{args.agent}-nofilter", args.unfiltered_iterations, inner),
        ]
        stopped = False
        for phase, n, run_env in phases:
            if n == 0 or stopped:
                continue
            agent = (
                _push(env, args.push_fraction) if phase == "push" else _agent(args.agent, run_env)
            )
            for i in range(n):
                if sim is not None:
                    sim.clear_record()
                t0 = time.perf_counter()
                # seed 0 on the first: a new trial (memory and filter cleared) per phase
                metrics, info = _run_iteration(run_env, agent, 0 if i == 0 else None)
                row = _row(phase, i, metrics, info, run_env, sim, time.perf_counter() - t0)
                rows.append(row)
                if phase == args.agent:
                    history.append(metrics)
                _print_row(row)
                if row["robot_error"]:
                    print("robot error: stopping here")
                    stopped = True
                    break
            if phase == args.agent and history:
                from scripts.demo import save_figure

                args.out.mkdir(parents=True, exist_ok=True)
                save_figure(
                    env,
                    history,
                    f"{args.agent} + DHI-CBF on {record['host']}, scenario {args.scenario}",
                    args.out / "robot.png",
                )
        if args.sim:
            record["step_response"] = _step_response(inner, torque_limit)
            for r in record["step_response"]:
                inc = ", ".join(f"{x:.2e}" for x in r["velocity_increments"][:5])
                print(
                    f"torque step, low-pass {r['cutoff_hz'] or 'off'}: input delay "
                    f"{r['input_delay_cycles']} cycle(s), velocity increments {inc} rad/s/cycle"
                )
        env.close()
    finally:
        for p in load:
            p.terminate()
        if sim is not None:
            sim.stop()
    record["rows"] = rows
    record["wall_s"] = time.perf_counter() - start
    if args.sim and args.delay_check:
        print(
            "PandaILC-v0 (MuJoCo) behind the same filter, without and with a one-cycle input "
            "delay, with the model's friction and with franky-sim's:"
        )
        record["delay_check"] = _delay_check(args, task)
        cases = sorted(
            {(r["input_delay_cycles"], r["friction"] or 0.0) for r in record["delay_check"]}
        )
        for delay, friction in cases:
            for phase in ("push", args.agent):
                sel = [
                    r
                    for r in record["delay_check"]
                    if r["phase"] == phase
                    and r["input_delay_cycles"] == delay
                    and (r["friction"] or 0.0) == friction
                ]
                if not sel:
                    continue
                print(
                    f"  delay {delay}, friction {friction or 'model'}, {phase:>6}: true violations "
                    f"{[int(r['violation_count']) for r in sel]}, max "
                    f"{max(r['max_violation'] for r in sel):.2e} rad, rmse_out "
                    f"{sel[0]['rmse_outside_conflict']:.2e} -> "
                    f"{sel[-1]['rmse_outside_conflict']:.2e}"
                )
    from scripts.provenance import write_result

    write_result(args.out / "robot.json", "robot", prov=prov, module="scripts.robot",
                 **summarise(record), **record)  # fmt: skip
    print(f"wrote {args.out / 'robot.json'} and {args.out / 'robot.png'}")
    return 0
