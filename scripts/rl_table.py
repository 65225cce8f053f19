"""The RL table from the result files of ``scripts.eval_rl`` runs.

    python -m scripts.rl_table --runs docs/benchmarks/rl/eval [--out docs/benchmarks/rl/table]

Reads each run's ``rows.csv`` and ``meta.json``. Per formulation and algorithm (checkpoints of
several seeds are one group), filter and task set (each named scenario; ``random``: every
``random:<seed>`` task of the development seeds, averaged per seed; ``held-out random``: those
drawn from each run's held-out seed), it reports the mean and the
spread (min-max) over seeds of the last iteration's RMSE outside the conflict, the training
decisions and iterations (robot time spent practising, mean over seeds), the worst violation
over every evaluated iteration, and, for the learning baselines (ILC, MFIPC, PD), the RMSE
after their iterations and how many iterations they need to reach the best RL group's mean.
Writes ``table.csv`` and ``meta.json`` (the result file: its fingerprint joins those of the
runs, so a stale evaluation stales the table) under ``--out``. With ``--retrained RUN`` (the
evaluation of a checkpoint re-trained from a shipped one's config) it also judges whether that
checkpoint lands within the seed spread of the recommended group.
"""

from __future__ import annotations

import argparse
import csv
import json
from collections import defaultdict
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from scripts.tables import markdown_table, write_csv

__all__ = ["build_table", "main"]

TRAINING_SCENARIO = "paper"


def _read(run: Path) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    rows = []
    with (run / "rows.csv").open(newline="") as fh:
        for r in csv.DictReader(fh):
            rows.append(r)
    meta = json.loads((run / "meta.json").read_text())
    return rows, meta


HELD_OUT = "held-out random"
"""The task set of the random references drawn from the held-out seed (scripts.eval_rl)."""


def task_set(scenario: str, held_out: Sequence[str] = ()) -> str:
    """:data:`HELD_OUT` for the held-out references, ``"random"`` for the other
    ``random:<seed>`` tasks, else the scenario's own name."""
    if scenario in held_out:
        return HELD_OUT
    return "random" if scenario.startswith("random:") else scenario


def _group_label(info: Mapping[str, Any]) -> str:
    env = info.get("env") or {}
    form = env.get("formulation", "torque")
    extra = []
    if env.get("reward", "env") != "log_error":
        extra.append("env reward")
    if env.get("tasks", "fixed") != "mixed":
        extra.append("paper only")
    if env.get("filter", "none") != "none":
        extra.append("trained behind filter")
    tail = f" ({', '.join(extra)})" if extra else ""
    return f"{form} / {str(info.get('algo', '?')).upper()}{tail}"


RECOMMENDED = "residual_pd / SAC"
"""The group whose accuracy the baselines' iteration counts refer to."""


def _decisions(info: Mapping[str, Any]) -> float:
    return float(info.get("training_decisions") or info.get("timesteps_done") or 0)


def _iterations(info: Mapping[str, Any]) -> float:
    """Counted by the trainer; for older checkpoints, plant steps over the 10 s horizon."""
    if info.get("training_iterations") is not None:
        return float(info["training_iterations"])
    env = info.get("env") or {}
    duration = float((env.get("env_kwargs") or {}).get("duration") or 10.0)
    return _decisions(info) * int(env.get("repeat", 20)) * 1e-3 / duration


def build_table(
    runs: Sequence[Path], reference: str = RECOMMENDED
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Rows of the table (one per group x filter x task set) and the inputs' provenance.

    The baselines' ``iterations_to_reference`` is the first iteration (1-based) whose RMSE
    outside the conflict is at most the ``reference`` group's mean on the same filter and task
    set ("never" within the evaluated iterations, "" without that group)."""
    per_iter: dict[tuple[str, str, str, str], dict[int, float]] = defaultdict(dict)
    worst: dict[tuple[str, str], float] = defaultdict(float)
    info: dict[str, dict[str, Any]] = {}
    metas = []
    held: list[str] = []
    for run in runs:
        rows, meta = _read(run)
        metas.append({"run": str(run), **{k: v for k, v in meta.items() if k != "checkpoints"}})
        info.update(meta.get("checkpoints", {}))
        held += meta.get("held_out_scenarios", [])
        for r in rows:
            key = (r["agent"], r["filter"], r["scenario"], r["seed"])
            per_iter[key][int(r["iteration"])] = float(r["rmse_outside_conflict"])
            wk = (r["agent"], r["filter"])
            worst[wk] = max(worst[wk], float(r["max_violation"]))

    def curve(agent: str, filt: str, scen: str) -> list[float]:
        seeds = [k for k in per_iter if k[:3] == (agent, filt, scen)]
        if not seeds:
            return []
        its = per_iter[seeds[0]]
        return [float(np.mean([per_iter[s][i] for s in seeds])) for i in sorted(its)]

    scen_of: dict[str, list[str]] = defaultdict(list)
    filters: list[str] = []
    for a, f, sc, _ in per_iter:
        if sc not in scen_of[a]:
            scen_of[a].append(sc)
        if f not in filters:
            filters.append(f)
    groups: dict[str, list[str]] = defaultdict(list)
    for name in info:
        groups[_group_label(info[name])].append(name)
    baselines = [a for a in scen_of if a not in info]
    tsets = list(dict.fromkeys(task_set(sc, held) for a in scen_of for sc in scen_of[a]))
    tsets.sort(key=lambda t: (t != TRAINING_SCENARIO, t in ("random", HELD_OUT), t))

    out: list[dict[str, Any]] = []
    for label, names in groups.items():
        for filt in filters:
            for tset in tsets:
                vals, bests, best_its = [], [], []
                for n in names:
                    scens = [
                        s for s in scen_of[n] if task_set(s, held) == tset and curve(n, filt, s)
                    ]
                    if not scens:
                        continue
                    curves = np.array([curve(n, filt, s) for s in scens])
                    c = curves.mean(axis=0)
                    vals.append(float(c[-1]))
                    bests.append(float(c.min()))
                    best_its.append(int(np.argmin(c)))
                if not vals:
                    continue
                out.append(
                    {
                        "agent": label,
                        "filter": filt,
                        "tasks": tset,
                        "seeds": len(vals),
                        "rmse_out_mean": float(np.mean(vals)),
                        "rmse_out_min": float(np.min(vals)),
                        "rmse_out_max": float(np.max(vals)),
                        "best_rmse_out_mean": float(np.mean(bests)),
                        "best_iteration_mean": float(np.mean(best_its)),
                        "eval_iterations": len(c),
                        "training_decisions": float(np.mean([_decisions(info[n]) for n in names])),
                        "training_iterations": float(
                            np.mean([_iterations(info[n]) for n in names])
                        ),
                        "max_violation": max(worst.get((n, filt), 0.0) for n in names),
                        "iterations_to_reference": "",
                    }
                )
    for b in baselines:
        for filt in filters:
            for tset in tsets:
                scens = [s for s in scen_of[b] if task_set(s, held) == tset and curve(b, filt, s)]
                if not scens:
                    continue
                c = np.array([curve(b, filt, s) for s in scens]).mean(axis=0)
                ref = [
                    r
                    for r in out
                    if r["agent"] == reference and r["filter"] == filt and r["tasks"] == tset
                ]
                target = ref[0]["rmse_out_mean"] if ref else float("nan")
                hit = np.flatnonzero(c <= target)
                out.append(
                    {
                        "agent": b,
                        "filter": filt,
                        "tasks": tset,
                        "seeds": 1,
                        "rmse_out_mean": float(c[-1]),
                        "rmse_out_min": float(c[-1]),
                        "rmse_out_max": float(c[-1]),
                        "best_rmse_out_mean": float(c.min()),
                        "best_iteration_mean": float(np.argmin(c)),
                        "eval_iterations": len(c),
                        "training_decisions": 0.0,
                        "training_iterations": 0.0,
                        "max_violation": worst[(b, filt)],
                        "iterations_to_reference": (
                            "" if not ref else int(hit[0]) + 1 if hit.size else "never"
                        ),
                    }
                )
    return out, {"inputs": metas}


def compact(rows: Sequence[Mapping[str, Any]], reference: str = RECOMMENDED) -> str:
    """One line per agent: the last iteration's RMSE outside the conflict per filter and task
    set (mean [min, max] over seeds; for baselines also the iterations they need to reach the
    ``reference`` group's mean), training cost, and the worst violation behind the filter."""
    agents = list(dict.fromkeys(r["agent"] for r in rows))
    filters = list(dict.fromkeys(r["filter"] for r in rows))
    tsets = list(dict.fromkeys(r["tasks"] for r in rows))
    idx = {(r["agent"], r["filter"], r["tasks"]): r for r in rows}
    cols = [(f, t) for f in filters for t in tsets]
    header = [
        "agent",
        "seeds",
        *(f"{'plain' if f == 'none' else f} · {t}" for f, t in cols),
        "training decisions",
        "training iterations",
        "max violation behind the filter (rad)",
    ]
    body = []
    for a in agents:
        cells = []
        first = next(r for r in rows if r["agent"] == a)
        for f, t in cols:
            r = idx.get((a, f, t))
            if r is None:
                cells.append("-")
                continue
            c = f"{r['rmse_out_mean']:.1e}"
            if r["seeds"] > 1:
                c += f" [{r['rmse_out_min']:.1e}, {r['rmse_out_max']:.1e}]"
            hit = r["iterations_to_reference"]
            if hit == "never":
                c += " (never)"
            elif hit != "":
                c += f" ({hit} it.)"
            cells.append(c)
        filt = [r for r in rows if r["agent"] == a and r["filter"] != "none"]
        viol = f"{max(r['max_violation'] for r in filt):.1e}" if filt else "-"
        dec = f"{first['training_decisions']:,.0f}" if first["training_decisions"] else "-"
        its = f"{first['training_iterations']:,.0f}" if first["training_iterations"] else "-"
        body.append([a, first["seeds"], *cells, dec, its, viol])
    return markdown_table(header, body)


def build_parser() -> argparse.ArgumentParser:
    """The command-line interface."""
    p = argparse.ArgumentParser(
        prog="python -m scripts.rl_table", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("--runs", nargs="+", type=Path, required=True)
    p.add_argument("--out", type=Path, default=Path("docs/benchmarks/rl/table"))
    p.add_argument("--reference", default=RECOMMENDED, help="group label the baselines chase")
    return p


_RES = RECOMMENDED


def summarise(rows: Sequence[Mapping[str, Any]], retrained: Sequence[Mapping[str, Any]] = (),
              ) -> dict[str, Any]:  # fmt: skip
    """What the pages quote of the table, the compact table itself and, with the rows of a
    re-trained checkpoint, whether it lands within the recommended group's seed spread."""
    from scripts.provenance import verdict

    idx = {(r["agent"], r["filter"], r["tasks"]): r for r in rows}

    def mean(agent: str, filt: str, tasks: str) -> Any:
        r = idx.get((agent, filt, tasks))
        return None if r is None else r["rmse_out_mean"]

    # (the held-out column is there, "n/a", for runs made before the evaluations drew it)
    tsets = [t for t in ("paper", "two_sided", "random") if (_RES, "none", t) in idx] + [HELD_OUT]
    torque = [r for r in rows if str(r["agent"]).startswith("torque /") and r["filter"] == "none"
              and r["tasks"] == "paper"]  # fmt: skip
    best = min(torque, key=lambda r: r["rmse_out_mean"]) if torque else None
    res = idx.get((_RES, "none", "paper"), {})
    plain_torque = [r["rmse_out_mean"] for r in rows
                    if r["agent"] == "torque / SAC" and r["filter"] == "none"]  # fmt: skip
    summary = {
        "residual": {f: {t.replace("-", "_").replace(" ", "_"): mean(_RES, f, t) for t in tsets}
                     for f in ("none", "dhi-cbf")},
        "residual_spread": {"min": res.get("rmse_out_min"), "max": res.get("rmse_out_max")},
        "ilc": mean("ilc", "dhi-cbf", "paper"),
        "mfipc": mean("mfipc", "dhi-cbf", "paper"),
        "pd_two_sided": mean("pd", "dhi-cbf", "two_sided"),
        "torque_range": {"min": min(plain_torque, default=None),
                         "max": max(plain_torque, default=None)},
        "torque_best": {} if best is None else {
            "rmse": best["rmse_out_mean"], "agent": best["agent"], "rows": len(torque)},
        "max_violation_filtered": max((r["max_violation"] for r in rows
                                       if r["filter"] == "dhi-cbf"), default=None),
    }  # fmt: skip
    verdicts = {}
    for r in retrained:
        ref = idx.get((_RES, r["filter"], r["tasks"]))
        if ref is None:
            continue
        verdicts[f"retrained.{r['filter']}.{r['tasks']}"] = verdict(
            ref["rmse_out_min"] <= r["rmse_out_mean"] <= ref["rmse_out_max"],
            f"the re-trained checkpoint's RMSE outside the conflict within the [min, max] of "
            f"{_RES}'s seeds", r["rmse_out_mean"], [ref["rmse_out_min"], ref["rmse_out_max"]],
            _RES,
        )  # fmt: skip
    legend = (
        "RMSE outside the conflict (rad) at the last evaluated iteration, mean [min, max] over "
        f"seeds; `random` is the mean over the random references of the development seeds, "
        f"`{HELD_OUT}` over those drawn from the held-out seed. For the baselines, (N it.) is the "
        f"first iteration at which they are as good as {_RES}'s mean in that column, (never) "
        "within the evaluated iterations."
    )
    return {"summary": summary, "verdicts": verdicts,
            "tables": {"main": compact(rows) + "\n\n" + legend}}  # fmt: skip


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point."""
    import sys

    from scripts.provenance import provenance, write_result

    p = build_parser()
    p.add_argument(
        "--retrained",
        type=Path,
        default=None,
        metavar="RUN",
        help="an eval_rl run of a checkpoint re-trained from a shipped one's config: judged "
        f"against the seed spread of {RECOMMENDED} (verdicts retrained.*)",
    )
    args = p.parse_args(argv)
    prov = provenance(
        ["python", "-m", "scripts.rl_table", *(sys.argv[1:] if argv is None else argv)]
    )
    rows, meta = build_table(args.runs, args.reference)
    retrained: list[dict[str, Any]] = []
    if args.retrained is not None:
        again, _ = build_table([args.retrained], args.reference)
        retrained = [r for r in again if r["agent"] == args.reference]
    write_csv(args.out / "table.csv", rows)
    inputs = [m.get("fingerprint", {}).get("files", {}) for m in meta["inputs"]]
    res = summarise(rows, retrained)
    write_result(args.out / "meta.json", "rl", prov=prov, module="scripts.rl_table", **res,
                 upstream=inputs, data_files=["table.csv"], **meta)  # fmt: skip
    print(res["tables"]["main"])
    for name, v in res["verdicts"].items():
        print(f"{name}: {v['verdict']} ({v['value']:.3g} in {v['threshold']})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
