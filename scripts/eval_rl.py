"""Evaluate RL checkpoints raw and behind the DHI-CBF filter, next to MFIPC and PD.

    python -m scripts.eval_rl [--checkpoints checkpoints/*] [--scenarios ...] [--seeds 0 1 2]
                              [--iterations 3] [--filters none dhi-cbf] [--baselines mfipc pd]
                              [--baseline-iterations 20] [--out results/rl_eval]

A scenario is a named one of PandaILC-v0 or ``random:<seed>``, the random smooth task
:func:`panda_ilc_env.wrappers.random_task` draws from ``numpy.random.default_rng(seed)`` (the
held-out references: training draws come from the training seed's stream).
Every agent runs ``--iterations`` ILC iterations (``run_iteration`` at 1 kHz; the first one
seeded, then the next iterations of the same trial) per scenario, seed and filter. RL policies do
not learn across iterations; MFIPC does, so it gets ``--baseline-iterations`` and its first and
last iterations are both reported. Writes ``rows.csv`` (one row per iteration), ``summary.csv``
(per agent, filter and scenario) and ``meta.json`` (the provenance, the fingerprint of the code
and checkpoints it ran, the held-out scenarios, each checkpoint's training config) under
``--out``: the input of ``scripts.rl_table``.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import panda_ilc_env  # noqa: F401  (registers PandaILC-v0)
from agents.base import Agent, run_iteration
from agents.registry import get, make_agent
from agents.sb3 import FILTERS, SB3Agent, wrap_filter
from panda_ilc_env.errors import InvalidTaskError
from panda_ilc_env.wrappers import random_task
from scripts.tables import write_csv

__all__ = ["evaluate", "main", "make_eval_env", "summarise"]

SINGLE_JOINT_SCENARIOS = (
    "paper",
    "moving_boundary",
    "conflict_at_start",
    "two_sided",
    "no_conflict",
)

ROW_KEYS = (
    "agent",
    "trained_with",
    "filter",
    "scenario",
    "seed",
    "iteration",
    "rmse",
    "rmse_outside_conflict",
    "max_abs_error",
    "violation_count",
    "max_violation",
    "u_min",
    "u_max",
    "wall_s",
)

AgentFactory = Callable[[gym.Env[Any, Any]], Agent]


def _baseline_factory(name: str) -> AgentFactory:
    """The registry agent ``name`` as a factory of one env (raises UnknownComponentError now)."""
    get("agent", name)
    return lambda env: make_agent(name, env)


def make_eval_env(scenario: str, duration: float | None = None) -> gym.Env[Any, Any]:
    """The plain 1 kHz env of a named scenario or of ``random:<seed>``."""
    kw: dict[str, Any] = {} if duration is None else {"duration": duration}
    if scenario.startswith("random:"):
        try:
            seed = int(scenario.split(":", 1)[1])
        except ValueError:
            raise InvalidTaskError(
                f"a random scenario is 'random:<integer seed>', got {scenario!r}"
            ) from None
        task = random_task(np.random.default_rng(seed), 10.0 if duration is None else duration)
        return gym.make("PandaILC-v0", scenario="paper", **task)
    return gym.make("PandaILC-v0", scenario=scenario, **kw)


def evaluate(
    name: str,
    trained_with: str,
    factory: AgentFactory,
    *,
    scenarios: Sequence[str],
    seeds: Sequence[int],
    filters: Sequence[str],
    iterations: int,
    duration: float | None = None,
    progress: Any = None,
) -> list[dict[str, Any]]:
    """Per-iteration metrics of one agent over scenarios x filters x seeds."""
    rows: list[dict[str, Any]] = []
    for scenario in scenarios:
        for filt in filters:
            for seed in seeds:
                env = wrap_filter(make_eval_env(scenario, duration), filt, {})
                agent = factory(env)
                for i in range(iterations):
                    t0 = time.perf_counter()
                    m = run_iteration(env, agent, seed=seed if i == 0 else None)
                    wall = time.perf_counter() - t0
                    u = env.unwrapped.memory.last().input
                    rows.append(
                        {
                            "agent": name,
                            "trained_with": trained_with,
                            "filter": filt,
                            "scenario": scenario,
                            "seed": seed,
                            "iteration": i,
                            **{k: m[k] for k in ROW_KEYS if k in m},
                            "u_min": float(np.min(u)),
                            "u_max": float(np.max(u)),
                            "wall_s": round(wall, 3),
                        }
                    )
                    if progress is not None:
                        progress.update(1)
                env.close()
    return rows


def summarise(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per agent, filter and scenario: first/last-iteration RMSE (mean over seeds), violations
    over all iterations, torque range."""
    groups: dict[tuple[str, str, str], list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["agent"], r["filter"], r["scenario"]), []).append(r)
    out = []
    for (agent, filt, scen), rs in groups.items():
        last_i = max(r["iteration"] for r in rs)
        first = [r for r in rs if r["iteration"] == 0]
        last = [r for r in rs if r["iteration"] == last_i]
        out.append(
            {
                "agent": agent,
                "trained_with": rs[0]["trained_with"],
                "filter": filt,
                "scenario": scen,
                "iterations": last_i + 1,
                "seeds": len(first),
                "rmse_first": float(np.mean([r["rmse"] for r in first])),
                "rmse_last": float(np.mean([r["rmse"] for r in last])),
                "rmse_out_last": float(np.mean([r["rmse_outside_conflict"] for r in last])),
                "violations": int(sum(int(r["violation_count"]) for r in rs)),
                "max_violation": float(max(r["max_violation"] for r in rs)),
                "u_min": float(min(r["u_min"] for r in rs)),
                "u_max": float(max(r["u_max"] for r in rs)),
            }
        )
    return out


def _find_checkpoints(paths: Sequence[str] | None) -> list[Path]:
    if paths is not None:  # an explicit empty list means "no checkpoints"
        return [Path(p) for p in paths]
    return sorted(p.parent for p in Path("checkpoints").glob("*/config.json"))


def build_parser() -> argparse.ArgumentParser:
    """The command-line interface."""
    p = argparse.ArgumentParser(
        prog="python -m scripts.eval_rl", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("--checkpoints", nargs="*", default=None, help="default: checkpoints/*/")
    p.add_argument("--scenarios", nargs="+", default=list(SINGLE_JOINT_SCENARIOS))
    p.add_argument(
        "--held-out-references",
        type=int,
        default=3,
        metavar="N",
        help="add N random references random:<s>, <s+1>, ... with s the held-out seed derived "
        "from the commit (scripts.provenance.held_out_seed), reported apart (default 3)",
    )
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--iterations", type=int, default=3)
    p.add_argument(
        "--iterations-iteration-residual",
        type=int,
        default=None,
        help="iterations for iteration_residual checkpoints (default: --iterations)",
    )
    p.add_argument("--filters", nargs="+", choices=FILTERS, default=list(FILTERS))
    p.add_argument(
        "--baselines",
        nargs="*",
        default=["mfipc", "pd"],
        help="agents of `panda-ilc list` evaluated beside the checkpoints (default mfipc pd)",
    )
    p.add_argument("--baseline-iterations", type=int, default=20)
    p.add_argument("--baseline-seeds", nargs="+", type=int, default=[0])
    p.add_argument("--duration", type=float, default=None, help="override the iteration length")
    p.add_argument("--out", type=Path, default=Path("results/rl_eval"))
    p.add_argument(
        "--merge",
        nargs="+",
        type=Path,
        default=None,
        help="only combine the rows.csv of earlier (e.g. parallel) runs into one summary",
    )
    p.add_argument("--no-progress", action="store_true")
    return p


_INT_KEYS = ("seed", "iteration", "violation_count")
_STR_KEYS = ("agent", "trained_with", "filter", "scenario")


def _read_rows(paths: Sequence[Path]) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    for path in paths:
        with path.open(newline="") as fh:
            for r in csv.DictReader(fh):
                rows.append(
                    {
                        k: (v if k in _STR_KEYS else int(v) if k in _INT_KEYS else float(v))
                        for k, v in r.items()
                    }
                )
    return rows


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point."""
    import torch
    from tqdm import tqdm

    torch.set_num_threads(1)
    args = build_parser().parse_args(argv)
    from scripts.provenance import checkpoint_files, fingerprint, held_out_seed, provenance

    # Before any work: the tree may change while a long run goes on.
    started = provenance(["python", "-m", "scripts.eval_rl",
                          *(sys.argv[1:] if argv is None else argv)])  # fmt: skip
    held = held_out_seed(started)
    held_out = [f"random:{held + i}" for i in range(args.held_out_references)]
    args.scenarios = [*args.scenarios, *held_out]
    ckpts = _find_checkpoints(args.checkpoints)
    n_cells = len(args.scenarios) * len(args.filters)
    it_ir = args.iterations_iteration_residual or args.iterations
    total = n_cells * (
        len(ckpts) * len(args.seeds) * max(args.iterations, it_ir)
        + len(args.baselines) * len(args.baseline_seeds) * args.baseline_iterations
    )
    rows: list[dict[str, Any]] = []
    trained: dict[str, Any] = {}
    common = {"scenarios": args.scenarios, "filters": args.filters, "duration": args.duration}
    if args.merge:
        rows = _read_rows(args.merge)
        ckpts, args.baselines, total = [], [], 0
    with tqdm(total=total, disable=args.no_progress, desc="iterations") as bar:
        for ck in ckpts:
            agent = SB3Agent.load(ck)
            name = ck.name
            trained[name] = {
                k: agent.metadata.get(k)
                for k in ("algo", "command", "training_decisions", "training_iterations",
                          "timesteps_done", "wall_time_s", "env")
            }  # fmt: skip
            trained[name]["seed"] = agent.metadata.get("args", {}).get("seed")
            ir = agent.config.formulation == "iteration_residual"
            rows += evaluate(
                name,
                agent.config.filter,
                lambda env, a=agent: a,
                seeds=args.seeds,
                iterations=it_ir if ir else args.iterations,
                progress=bar,
                **common,
            )
        for b in args.baselines:
            rows += evaluate(
                b,
                "-",
                _baseline_factory(b),
                seeds=args.baseline_seeds,
                iterations=args.baseline_iterations,
                progress=bar,
                **common,
            )
    args.out.mkdir(parents=True, exist_ok=True)
    if rows:
        write_csv(args.out / "rows.csv", rows)
        write_csv(args.out / "summary.csv", summarise(rows))
    (args.out / "args.json").write_text(json.dumps(vars(args), default=str))
    data = [f for ck in ckpts for f in checkpoint_files(ck)]
    # the input of scripts.rl_table, which renders it: provenance and fingerprint, no schema
    meta = {**started, "fingerprint": fingerprint(["scripts.eval_rl"], data),
            "held_out_scenarios": held_out, "checkpoints": trained}  # fmt: skip
    (args.out / "meta.json").write_text(json.dumps(meta, indent=2, default=str) + "\n")
    worst = {}
    for r in rows:
        key = (r["agent"], r["filter"])
        worst[key] = max(worst.get(key, 0.0), float(r["max_violation"]))
    for (agent, filt), v in worst.items():
        print(f"{agent} ({filt}): largest violation {v:.2e} rad over every iteration")
    print(f"wrote {args.out / 'rows.csv'}, {args.out / 'summary.csv'}, {args.out / 'meta.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
