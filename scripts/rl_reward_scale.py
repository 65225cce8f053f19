"""Per-iteration return of the env reward and of the log-error reward for reference controllers.

    python -m scripts.rl_reward_scale [--scenario paper] [--out docs/benchmarks/rl/reward_scale]

Runs one iteration each of zero torque, PD (the fixed-gain PD under the residual formulations,
:class:`agents.residual.ResidualLaw` with a zero residual), PD with the same law plus a constant
0.01 N·m offset, and ILC after 20 iterations, on the plain env, and sums per plant step the
env's ``reward_tracking`` and ``reward_effort`` and the
:class:`panda_ilc_env.wrappers.TrackingReward` reward. Shows how much each reward separates a
good tracker from a better one. Writes ``reward_scale.json`` (the result file) under ``--out``.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["main", "returns"]


def returns(env: Any, agent: Any, seed: int | None = 0) -> dict[str, float]:
    """Sums over one iteration of ``agent`` (:func:`agents.run_iteration`) of the env's reward
    terms and of the log-error reward."""
    from agents import run_iteration
    from panda_ilc_env.wrappers import LOG_ERROR_SCALE

    sums = {"env_tracking": 0.0, "env_effort": 0.0, "log_error": 0.0}

    def add(r: Any) -> None:
        sums["env_tracking"] += r.info["reward_tracking"]
        sums["env_effort"] += r.info["reward_effort"]
        e2 = -r.info["reward_tracking"] / env.unwrapped.tracking_weight
        sums["log_error"] += -math.log1p(e2 / LOG_ERROR_SCALE**2)

    m = run_iteration(env, agent, seed=seed, callback=add)
    return {**sums, "env_total": sums["env_tracking"] + sums["env_effort"],
            "rmse_outside_conflict": float(m["rmse_outside_conflict"])}  # fmt: skip


def summarise(returns: dict[str, dict[str, float]]) -> dict[str, Any]:
    """What the pages quote: each controller's returns and RMSE, and how little the env's
    return separates PD from a much better ILC."""
    zero, pd, ilc = (returns[k] for k in ("zero torque", "PD (residual 0)", "ILC, iteration 21"))
    keys = ("env_total", "env_tracking", "env_effort", "log_error", "rmse_outside_conflict")
    return {
        "zero": {"env": zero["env_total"], "log": zero["log_error"]},
        "pd": {k: pd[k] for k in keys},
        "ilc": {k: ilc[k] for k in keys},
        "rmse_ratio": pd["rmse_outside_conflict"] / ilc["rmse_outside_conflict"],
        "return_change": 1.0 - ilc["env_total"] / pd["env_total"],
    }


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point."""
    from agents import CallableAgent, ILCAgent, run_iteration
    from agents.residual import ResidualLaw
    from panda_ilc_env import PandaILCEnv
    from scripts.provenance import provenance, write_result

    p = argparse.ArgumentParser(prog="python -m scripts.rl_reward_scale")
    p.add_argument("--scenario", default="paper")
    p.add_argument("--out", type=Path, default=Path("docs/benchmarks/rl/reward_scale"))
    args = p.parse_args(argv)
    prov = provenance(["python", "-m", "scripts.rl_reward_scale",
                       *(sys.argv[1:] if argv is None else argv)])  # fmt: skip

    env = PandaILCEnv(args.scenario)
    law = ResidualLaw("residual_pd")
    out: dict[str, Any] = {}
    out["zero torque"] = returns(env, CallableAgent(lambda o, k: np.zeros(1)))

    def pd(offset: float) -> Any:
        def f(o: Any, k: int) -> Any:
            if k == 0:
                law.start(env)
            return law(o, k, np.array([offset]))

        return CallableAgent(f)

    out["PD (residual 0)"] = returns(env, pd(0.0))
    out["PD + 0.01 N·m"] = returns(env, pd(0.01))
    agent = ILCAgent(env)
    for i in range(20):
        run_iteration(env, agent, seed=0 if i == 0 else None)
    out["ILC, iteration 21"] = returns(env, agent, seed=None)
    write_result(args.out / "reward_scale.json", "reward", prov=prov,
                 module="scripts.rl_reward_scale", summary=summarise(out), scenario=args.scenario,
                 returns=out)  # fmt: skip
    for name, r in out.items():
        print(
            f"{name:>20}: env tracking {r['env_tracking']:.4g}, effort {r['env_effort']:.4g}, "
            f"log-error {r['log_error']:.4g}, RMSE outside conflict "
            f"{r['rmse_outside_conflict']:.3g} rad"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
