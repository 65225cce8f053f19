"""Where the time of RL training goes: the env chain's steps against the learner's own work.

Trains SB3 on the project's RL env (:func:`agents.sb3.make_rl_env`: features → normalised
action → decision rate → [log-error reward] → [residual PD] → [filter] → PandaILC-v0, in a
vector env of ``--n-envs`` envs; the chains of ``scripts.bench_vec_env``: ``filtered``, the
paper task behind the DHI-CBF filter, and ``shipped``, the chain of the shipped checkpoint
``residual_pd_sac_s0``, mixed tasks without a filter) for ``--timesteps`` decisions and times every
``VecEnv.step`` (all envs, all held plant steps, the filter included) against the whole
``learn`` call, in the same run. The share of the env in training bounds what any faster env
path (a compiled or batched vector env) can save there: a share s saves at most a fraction s.
Also times the same chain stepped with random actions alone (per plant step). Each algorithm
runs three times in the same run: in SB3's ``DummyVecEnv`` with the held plant steps in Python
(``DecisionRate``) and on the compiled loop (:class:`agents.loop.CompiledDecisionRate`, the
default of :func:`agents.sb3.make_rl_env`), and in :class:`agents.vec_env.BatchedRLVecEnv`
(the same numbers in all three).

Usage::

    python -m scripts.bench_rl_step --out docs/benchmarks/rl/step_share/step_share.json
    python -m scripts.bench_rl_step --algo ppo --n-envs 4 --timesteps 4000
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["VARIANTS", "main", "measure"]

VARIANTS = ((False, "dummy"), (True, "dummy"), (True, "batched"))
"""(compiled decision rate, vector env) of the measured runs."""


def measure(
    algo: str,
    n_envs: int,
    timesteps: int,
    repeat: int,
    learning_starts: int,
    seed: int,
    compiled: bool = True,
    vec_env: str = "dummy",
    chain: str = "filtered",
) -> dict[str, Any]:
    """Train ``algo`` for ``timesteps`` decisions and time the env's steps inside it (s);
    ``compiled``: the held plant steps on the compiled loop
    (:class:`agents.loop.CompiledDecisionRate`), else in Python; ``vec_env``: "dummy" (SB3's
    ``DummyVecEnv``) or "batched" (:class:`agents.vec_env.BatchedRLVecEnv`); ``chain``: one of
    :data:`scripts.bench_vec_env.CHAINS`."""
    import torch

    from agents.sb3 import algorithm_class
    from agents.vec_env import decision_rates, make_rl_vec_env
    from scripts.bench_vec_env import chain_config

    torch.set_num_threads(1)
    cfg = chain_config(chain, "paper", repeat)
    venv = make_rl_vec_env(cfg, n_envs, seed=seed, batched=vec_env == "batched")
    for rate in decision_rates(venv):
        rate.use_compiled = compiled
    spent = [0.0]
    calls = [0]
    inner = venv.step_wait

    def timed_step_wait() -> Any:
        t0 = time.perf_counter()
        out = inner()
        spent[0] += time.perf_counter() - t0
        calls[0] += 1
        return out

    venv.step_wait = timed_step_wait  # type: ignore[method-assign]
    kwargs: dict[str, Any] = {"seed": seed, "device": "cpu", "verbose": 0}
    if algo in ("sac", "td3"):
        kwargs["learning_starts"] = learning_starts
    else:
        kwargs["n_steps"] = max(64, timesteps // (2 * n_envs))
        kwargs["batch_size"] = kwargs["n_steps"]  # a factor of n_steps * n_envs
    model = algorithm_class(algo)("MlpPolicy", venv, **kwargs)
    t0 = time.perf_counter()
    model.learn(total_timesteps=timesteps)
    learn_s = time.perf_counter() - t0
    env_s, env_calls = spent[0], calls[0]
    # the chain alone, random actions
    venv.reset()
    rng = np.random.default_rng(seed)
    steps = 200
    t0 = time.perf_counter()
    for _ in range(steps):
        venv.step(rng.uniform(-1.0, 1.0, (n_envs, *venv.action_space.shape)).astype(np.float32))
    alone_s = time.perf_counter() - t0
    venv.close()
    return {
        "algo": algo,
        "chain": chain,
        "decision_rate": "compiled" if compiled else "python",
        "vec_env": vec_env,
        "n_envs": n_envs,
        "timesteps": timesteps,
        "repeat": repeat,
        "learning_starts": learning_starts if algo in ("sac", "td3") else None,
        "learn_s": learn_s,
        "env_step_s": env_s,
        "env_step_calls": env_calls,
        "env_share": env_s / learn_s,
        "env_alone_ms_per_vec_step": alone_s / steps * 1e3,
        "env_alone_us_per_plant_step": alone_s / (steps * n_envs * repeat) * 1e6,
    }


def share_table(results: Sequence[dict[str, Any]]) -> str:
    """The env chain's share of SB3's training time per chain and algorithm, one column per
    variant (held steps in Python, compiled, batched)."""
    from scripts.tables import markdown_table

    head = ["chain", "algorithm", "Python", "N compiled", "batched"]
    order = [("python", "dummy"), ("compiled", "dummy"), ("compiled", "batched")]
    body = []
    for chain in dict.fromkeys(r["chain"] for r in results):
        for algo in dict.fromkeys(r["algo"] for r in results if r["chain"] == chain):
            by = {(r["decision_rate"], r["vec_env"]): r for r in results
                  if r["chain"] == chain and r["algo"] == algo}  # fmt: skip
            cells = [f"{100 * by[k]['env_share']:.0f} % ({by[k]['learn_s']:.2g} s)"
                     if k in by else "—" for k in order]  # fmt: skip
            body.append([chain, algo.upper(), *cells])
    return markdown_table(head, body)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the measurement, print it and write the JSON (with provenance)."""
    p = argparse.ArgumentParser(
        prog="python -m scripts.bench_rl_step",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--algo", nargs="+", default=["sac", "ppo"], choices=("ppo", "sac", "td3"))
    p.add_argument("--n-envs", type=int, default=4)
    p.add_argument(
        "--chains",
        nargs="+",
        choices=("filtered", "shipped"),
        default=["filtered", "shipped"],
        help="the training chains (scripts.bench_vec_env.CHAINS)",
    )
    p.add_argument("--timesteps", type=int, default=3000, help="decisions per algorithm")
    p.add_argument("--repeat", type=int, default=20, help="plant steps per decision")
    p.add_argument("--learning-starts", type=int, default=500, help="SAC/TD3 random steps")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("results") / "rl_step_share.json")
    a = p.parse_args(argv)
    if a.n_envs < 1 or a.timesteps < 1:
        p.error("--n-envs and --timesteps must be >= 1")
    from scripts.provenance import provenance, write_result

    meta = provenance(["python", "-m", "scripts.bench_rl_step", *(argv or sys.argv[1:])])
    results = [
        measure(
            algo, a.n_envs, a.timesteps, a.repeat, a.learning_starts, a.seed, compiled, vec, chain
        )
        for chain in a.chains
        for algo in a.algo
        for compiled, vec in VARIANTS
    ]
    write_result(a.out, "rlstep", prov=meta, module="scripts.bench_rl_step",
                 summary={"n_envs": a.n_envs, "timesteps": a.timesteps},
                 tables={"main": share_table(results)}, results=results)  # fmt: skip
    for r in results:
        print(
            f"{r['chain']} {r['algo']} ({r['decision_rate']} decision rate, {r['vec_env']}): "
            f"learn {r['learn_s']:.1f} s, "
            f"env steps {r['env_step_s']:.1f} s "
            f"({100 * r['env_share']:.0f} %), chain alone {r['env_alone_us_per_plant_step']:.1f} "
            "µs per plant step"
        )
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
