"""Per-step cost of PandaILC-v0's ``step`` against a bare ``mujoco.mj_step`` of the same model.

Three loops run interleaved in every repeat (their order rotates), so that they share the machine's
load: the unwrapped env, the env through ``gym.make`` (OrderEnforcing + PassiveEnvChecker), and
``mj_step`` on a copy of the env's own model (holding controller included) with the same
torques written to ``data.ctrl``; for one joint also the unwrapped env on its general array path
(``one_joint_fast_path = False``), the measurement behind keeping the one-joint float path.
Reported: the median per-step time of each loop and the median of the per-repeat ratios
env / bare (target: at most 3)::

    python -m scripts.bench_env_step                      # paper scenario, 1 joint
    python -m scripts.bench_env_step --scenario seven_joints --check
    python -m scripts.bench_env_step --out docs/benchmarks/env/paper.json
"""

from __future__ import annotations

import argparse
import copy
import statistics
import sys
import time
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

import panda_ilc_env

__all__ = ["TARGET_RATIO", "bare_block", "main", "measure"]

TARGET_RATIO = 3.0
"""The issue's bound on env.step / bare mj_step."""


def _env_loop(env: gym.Env[Any, Any], actions: list[np.ndarray]) -> Callable[[], float]:
    """One timed block of ``len(actions)`` env steps from the start of an iteration."""
    env.reset(seed=0)
    horizon = env.unwrapped.horizon
    if len(actions) > horizon:
        raise SystemExit(f"--steps must be at most the iteration length ({horizon})")

    def block() -> float:
        env.reset()  # every block starts at the start pose, as the bare loop does
        step = env.step
        t0 = time.perf_counter()
        for a in actions:
            step(a)
        return (time.perf_counter() - t0) / len(actions)

    return block


def _bare_loop(env: panda_ilc_env.PandaILCEnv, actions: list[np.ndarray]) -> Callable[[], float]:
    """The same torques through a bare mj_step on a copy of the env's model and start state."""
    # The torques the env applies after clipping: both loops integrate the same trajectory.
    lim = env.torque_limit
    return bare_block(env, [np.clip(a.astype(np.float64), -lim, lim) for a in actions])


def bare_block(env: panda_ilc_env.PandaILCEnv, torques: list[np.ndarray]) -> Callable[[], float]:
    """A timed block (s per step) of bare ``mj_step`` calls on a copy of ``env``'s model from its
    start pose, writing ``torques`` (N·m, one row per step) to the controlled joints' ``ctrl``."""
    model = copy.deepcopy(env.model)
    data = mujoco.MjData(model)
    idx = np.asarray(env.joint_ids, dtype=np.intp) - 1  # joint j (1-7) is qpos/ctrl j - 1
    start = env.initial_qpos.copy()

    def block() -> float:
        mujoco.mj_resetData(model, data)
        data.qpos[:] = start
        ctrl, step = data.ctrl, mujoco.mj_step
        t0 = time.perf_counter()
        for u in torques:
            ctrl[idx] = u
            step(model, data)
        return (time.perf_counter() - t0) / len(torques)

    return block


def measure(
    scenario: str = "paper", steps: int = 2000, repeats: int = 15, warmup: int = 2
) -> dict[str, Any]:
    """Time the three loops; per-step times in µs and env/bare ratios (medians over repeats)."""
    unwrapped = panda_ilc_env.PandaILCEnv(scenario=scenario)
    made = gym.make("PandaILC-v0", scenario=scenario)
    n, lim = unwrapped.n_joints, unwrapped.torque_limit
    rng = np.random.default_rng(0)
    # Precomputed float32 actions (as an RL policy hands them over), some beyond the limits.
    actions = [(rng.uniform(-1.2, 1.2, n) * lim).astype(np.float32) for _ in range(steps)]
    loops = {
        "bare mj_step": _bare_loop(unwrapped, actions),
        "env.step (unwrapped)": _env_loop(unwrapped, actions),
        "env.step (gym.make)": _env_loop(made, actions),
    }
    if n == 1:  # the one-joint float path against the general array path it shortcuts
        general = panda_ilc_env.PandaILCEnv(scenario=scenario)
        general.one_joint_fast_path = False
        loops["env.step (unwrapped, general path)"] = _env_loop(general, actions)
    names = list(loops)
    times: dict[str, list[float]] = {k: [] for k in names}
    for r in range(warmup + repeats):
        order = names[r % len(names) :] + names[: r % len(names)]
        for name in order:
            t = loops[name]()
            if r >= warmup:
                times[name].append(t * 1e6)
    bare = times["bare mj_step"]
    result: dict[str, Any] = {
        "scenario": scenario,
        "n_joints": n,
        "steps_per_block": steps,
        "repeats": repeats,
        "median_us": {k: statistics.median(v) for k, v in times.items()},
        "ratio_median": {},
    }
    for name in names[1:]:
        ratios = [a / b for a, b in zip(times[name], bare, strict=True)]
        result["ratio_median"][name] = statistics.median(ratios)
    return result


def main(argv: list[str] | None = None) -> int:
    """Print the benchmark table; with ``--check`` exit 1 if a ratio is above the target."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--scenario", default="paper", choices=sorted(panda_ilc_env.SCENARIOS))
    p.add_argument("--steps", type=int, default=2000, help="steps per timed block")
    p.add_argument("--repeats", type=int, default=15, help="timed blocks per loop")
    p.add_argument(
        "--json", "--out", dest="json", help="also write the result (with provenance) to this JSON"
    )
    p.add_argument("--check", action="store_true", help=f"exit 1 if a ratio > {TARGET_RATIO}")
    args = p.parse_args(argv)
    res = measure(args.scenario, args.steps, args.repeats)
    print(
        f"PandaILC-v0 step cost, scenario {res['scenario']!r} ({res['n_joints']} joint(s)), "
        f"{res['repeats']} interleaved repeats of {res['steps_per_block']} steps"
    )
    for name, us in res["median_us"].items():
        ratio = res["ratio_median"].get(name)
        extra = f"   ratio to bare: {ratio:.2f}x" if ratio is not None else ""
        print(f"  {name:<36} median {us:7.2f} µs/step{extra}")
    worst = max(res["ratio_median"].values())
    verdict = "PASS" if worst <= TARGET_RATIO else "FAIL"
    print(f"  target <= {TARGET_RATIO:.0f}x bare mj_step: {verdict} (worst {worst:.2f}x)")
    if args.json:
        from scripts.provenance import provenance, verdict, write_result

        args_used = list(argv) if argv is not None else sys.argv[1:]
        prov = provenance(["python", "-m", "scripts.bench_env_step", *args_used])
        short = {"bare mj_step": "bare", "env.step (unwrapped)": "unwrapped",
                 "env.step (gym.make)": "made",
                 "env.step (unwrapped, general path)": "general"}  # fmt: skip
        summary: dict[str, Any] = {"repeats": res["repeats"]}
        for name, us in res["median_us"].items():
            key = short.get(name, name)
            summary[key] = {"us": us}
            if key != "bare":
                summary[key]["ratio"] = res["ratio_median"][name]
        if args.scenario != "paper":
            summary.pop("repeats")
        name = "env_paper" if args.scenario == "paper" else f"env_{args.scenario}"
        write_result(args.json, name, prov=prov, module="scripts.bench_env_step", summary=summary,
                     verdicts={"ratio": verdict(worst <= TARGET_RATIO,
                                                "the slowest env step over a bare mj_step, median",
                                                worst, TARGET_RATIO)}, **res)  # fmt: skip
    return 1 if args.check and worst > TARGET_RATIO else 0


if __name__ == "__main__":
    sys.exit(main())
