"""N RL training envs stepped together against N separate envs: time per plant step.

Two training chains (:func:`agents.sb3.make_rl_env`): ``filtered``, ``--scenario`` behind the
DHI-CBF filter with the residual-PD formulation and the log-error reward; ``shipped``, the chain
the shipped checkpoint ``checkpoints/residual_pd_sac_s0`` was trained on (its ``config.json``:
residual PD, log-error reward, no filter, a task drawn per iteration from the mixed set). Three
vector envs over the same N chains, given the same random actions:

- ``python``: SB3's ``DummyVecEnv``, the held plant steps in Python (``DecisionRate``);
- ``compiled``: ``DummyVecEnv``, each env's held steps on its compiled loop
  (:class:`agents.loop.CompiledDecisionRate`, the default chain);
- ``batched``: :class:`agents.vec_env.BatchedRLVecEnv` (the action map and the features once for
  all envs, no deep copy of the infos),

and a bare ``mj_step`` loop on a copy of one env's model writing torques to ``ctrl`` (the floor
per plant step). Every repeat runs one block of each, in rotating order, each block from the
start of an iteration (``--decisions`` vector steps, fewer than an iteration has, so no reset is
timed); reported: medians over the repeats of the time per vector step and per plant step, and
of the per-repeat ratios (``batched`` against ``compiled`` and ``python``, each against the bare
step), and the share of a vector step spent inside the compiled calls
(:attr:`agents.loop.CompiledDecisionRate.compiled_ns`: the physics, the filter's step and the
law; the rest is Python)::

    python -m scripts.bench_vec_env --out docs/benchmarks/rl/vec_env/bench_vec_env.json
    python -m scripts.bench_vec_env --chains filtered --scenario seven_joints --n-envs 4
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["CHAINS", "VEC_ENVS", "chain_config", "main", "measure"]

VEC_ENVS = ("python", "compiled", "batched")


CHAINS = ("filtered", "shipped")
SHIPPED = Path(__file__).resolve().parent.parent / "checkpoints" / "residual_pd_sac_s0"


def chain_config(chain: str, scenario: str, repeat: int) -> Any:
    """The :class:`~agents.sb3.RLEnvConfig` of a chain (``scenario``: the filtered chain's)."""
    from agents.sb3 import RLEnvConfig

    if chain == "filtered":
        return RLEnvConfig(
            scenario=scenario, filter="dhi-cbf", repeat=repeat, formulation="residual_pd",
            reward="log_error",
        )  # fmt: skip
    if chain == "shipped":
        env = json.loads((SHIPPED / "config.json").read_text())["env"]
        return RLEnvConfig.from_dict({**env, "repeat": repeat})
    raise SystemExit(f"unknown chain {chain!r}; valid: {', '.join(CHAINS)}")


def _vec_env(kind: str, cfg: Any, n_envs: int) -> Any:
    from agents.vec_env import decision_rates, make_rl_vec_env

    venv = make_rl_vec_env(cfg, n_envs, seed=0, batched=kind == "batched", monitor=True)
    if kind == "python":
        for rate in decision_rates(venv):
            rate.use_compiled = False
    return venv


def _vec_block(venv: Any, actions: list[np.ndarray], spent: list[float]) -> Callable[[], float]:
    """One timed block; appends to ``spent`` the share of it inside the compiled calls."""
    from agents.vec_env import decision_rates

    rates = decision_rates(venv)

    def block() -> float:
        venv.reset()
        step = venv.step
        ns0 = sum(r.compiled_ns for r in rates)
        t0 = time.perf_counter()
        for a in actions:
            step(a)
        wall = time.perf_counter() - t0
        spent.append((sum(r.compiled_ns for r in rates) - ns0) * 1e-9 / wall)
        return wall / len(actions)

    return block


def _bare_block(venv: Any, steps: int) -> Callable[[], float]:
    """mj_step on a copy of env 0's model from its start pose, writing seeded torques."""
    from scripts.bench_env_step import bare_block

    env = venv.get_attr("unwrapped", indices=[0])[0]
    rng = np.random.default_rng(0)
    lim = np.asarray(env.torque_limit, dtype=np.float64)
    return bare_block(env, [rng.uniform(-lim, lim) for _ in range(steps)])


def measure(
    chain: str, scenario: str, n_envs: int, decisions: int, repeats: int, repeat: int, seed: int
) -> list[dict[str, Any]]:
    """One row per vector env (and the bare step) for ``n_envs`` envs of a chain."""
    cfg = chain_config(chain, scenario, repeat)
    if cfg.tasks == "mixed":
        scenario = "mixed"
    venvs = {kind: _vec_env(kind, cfg, n_envs) for kind in VEC_ENVS}
    horizon = venvs["compiled"].get_attr("unwrapped", indices=[0])[0].horizon
    if decisions * repeat >= horizon:
        raise SystemExit(f"--decisions must be below {horizon // repeat} (one iteration)")
    rng = np.random.default_rng(seed)
    shape = (n_envs, *venvs["compiled"].action_space.shape)
    actions = [rng.uniform(-1.0, 1.0, shape).astype(np.float32) for _ in range(decisions)]
    shares: dict[str, list[float]] = {k: [] for k in venvs}
    blocks: dict[str, Callable[[], float]] = {
        k: _vec_block(v, actions, shares[k]) for k, v in venvs.items()
    }
    blocks["bare"] = _bare_block(venvs["compiled"], 2000)
    for b in blocks.values():  # compile and warm up
        b()
    names = list(blocks)
    times: dict[str, list[float]] = {k: [] for k in names}
    for r in range(repeats):
        for k in names[r % len(names) :] + names[: r % len(names)]:
            times[k].append(blocks[k]())
    for v in venvs.values():
        v.close()
    plant = {k: [t / (n_envs * repeat) for t in times[k]] for k in VEC_ENVS}
    bare = times["bare"]
    rows: list[dict[str, Any]] = []
    for k in VEC_ENVS:
        row: dict[str, Any] = {
            "chain": chain,
            "scenario": scenario,
            "n_envs": n_envs,
            "vec_env": k,
            "ms_per_vec_step_median": statistics.median(times[k]) * 1e3,
            "us_per_plant_step_median": statistics.median(plant[k]) * 1e6,
            "ratio_to_bare_median": statistics.median(
                p / b for p, b in zip(plant[k], bare, strict=True)
            ),
            # the share of the vector step inside the compiled calls (physics, filter, law)
            "compiled_share_median": statistics.median(shares[k][1:]),
            "repeats": repeats,
            "decisions": decisions,
            "repeat": repeat,
        }
        if k == "batched":
            for other in ("compiled", "python"):
                row[f"speedup_vs_{other}_median"] = statistics.median(
                    o / t for o, t in zip(times[other], times[k], strict=True)
                )
        rows.append(row)
    rows.append(
        {
            "chain": chain,
            "scenario": scenario,
            "n_envs": n_envs,
            "vec_env": "bare_mj_step",
            "us_per_plant_step_median": statistics.median(bare) * 1e6,
            "repeats": repeats,
        }
    )
    return rows


def vec_table(results: Sequence[dict[str, Any]]) -> str:
    """At the largest N: µs per plant step with the held steps in Python, compiled and batched,
    the batched step over a bare mj_step, its speed-ups, and the compiled call's share of it."""
    from scripts.tables import markdown_table

    n = max(r["n_envs"] for r in results)
    head = ["chain", "scenario", "Python (µs)", "compiled (µs)", "batched (µs)",
            "batched / bare mj_step", "batched vs Python, vs compiled",
            "compiled share of batched"]  # fmt: skip
    body = []
    for chain, scen in dict.fromkeys((r["chain"], r["scenario"]) for r in results):
        by = {r["vec_env"]: r for r in results
              if r["chain"] == chain and r["scenario"] == scen and r["n_envs"] == n}  # fmt: skip
        b = by["batched"]
        body.append([chain, scen, *(f"{by[k]['us_per_plant_step_median']:.2g}" for k in VEC_ENVS),
                     f"{b['ratio_to_bare_median']:.1f}×",
                     f"{b['speedup_vs_python_median']:.2f}×, "
                     f"{b['speedup_vs_compiled_median']:.2f}×",
                     f"{100 * b['compiled_share_median']:.0f} %"])  # fmt: skip
    return markdown_table(head, body)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the measurement, print it and write the JSON (with provenance)."""
    p = argparse.ArgumentParser(
        prog="python -m scripts.bench_vec_env",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--chains", nargs="+", choices=CHAINS, default=list(CHAINS))
    p.add_argument(
        "--scenario", nargs="+", default=["paper", "seven_joints"], help="of the filtered chain"
    )
    p.add_argument("--n-envs", type=int, nargs="+", default=[1, 2, 4, 8])
    p.add_argument("--decisions", type=int, default=200, help="vector steps per block")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--repeat", type=int, default=20, help="plant steps per decision")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("results") / "bench_vec_env.json")
    a = p.parse_args(argv)
    if min(a.n_envs) < 1 or a.decisions < 1 or a.repeats < 1 or a.repeat < 1:
        p.error("--n-envs, --decisions, --repeats and --repeat must be >= 1")
    from scripts.provenance import checkpoint_files, provenance, write_result

    meta = provenance(["python", "-m", "scripts.bench_vec_env", *(argv or sys.argv[1:])])
    results: list[dict[str, Any]] = []
    runs = [(c, s) for c in a.chains for s in (a.scenario if c == "filtered" else ["paper"])]
    for chain, scenario in runs:
        for n in a.n_envs:
            rows = measure(chain, scenario, n, a.decisions, a.repeats, a.repeat, a.seed)
            results += rows
            by = {r["vec_env"]: r for r in rows}
            print(
                f"{chain} {rows[0]['scenario']}, {n} envs, µs per plant step: "
                + ", ".join(f"{k} {by[k]['us_per_plant_step_median']:.1f}" for k in by)
                + f"; batched {by['batched']['speedup_vs_compiled_median']:.2f}x compiled, "
                f"{by['batched']['speedup_vs_python_median']:.2f}x python"
            )
    write_result(a.out, "vec", prov=meta, module="scripts.bench_vec_env",
                 summary={"n_envs": max(a.n_envs)}, tables={"main": vec_table(results)},
                 data=checkpoint_files(SHIPPED), results=results)  # fmt: skip
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
