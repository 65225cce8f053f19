"""Learning curves of the agents behind the default filter (and without it).

Curves: for each agent (paper-literal MFIPC, MFIPC with lead = the default, classical ILC, PD) and
each of ``--scenarios``, with and without the DHI-CBF safety filter, ``--iterations`` ILC
iterations from a seeded reset. Per iteration: the env's metrics plus, clearly labelled,

* ``rmse_outside_settled``: RMSE outside the conflict window excluding ``--settle`` s on either
  side of it (where the filter brakes before the bound and where the output leaves it); computed
  from the *measured* output, so with ``--noise realistic`` it includes the noise,
* ``pre_conflict_share`` / ``pre_conflict_max_error``: the share of the squared error outside
  the window that lies in the ``--settle`` s before a conflict starts (where a filter brakes),
  and the largest |error| (rad) there,
* ``exit_lead``: after a conflict on an upper (lower) bound ends, the largest amount (rad) by
  which the output stays below (above) the reference within 1 s, i.e. on the reference's safe
  side: the corner the output cuts when it leaves the bound (it cannot be 0: see ``exit_floor``),
* ``overshoot`` (the classic one): after a conflict ends, once the output has reached the
  reference, the largest excursion (rad) past it, to the far side, within 1 s of the end; 0 if
  it never reaches it in that second,
* ``exit_floor``: the physics floor of ``exit_lead``, ``Δv²/(8 a)`` with ``Δv`` the relative
  speed (rad/s) of the reference and the bound where the conflict ends and ``a`` the
  deceleration the torque box gives, ``(u_lim − frictionloss) / J`` from the MuJoCo model at
  the start pose (the bench may read the model; the agents never do): the smallest corner cut
  of any output that stays inside the bound and rejoins the reference (largest over the
  conflict ends),
* ``bound_gap``: mean distance (rad) of the output from the active bound during the conflict
  (0 = riding the boundary),
* ``psi_rel_change`` / ``psi_rel_change_mean`` (MFIPC only, empty for the other agents): the
  largest and the mean of ``|Ψ̂_i/Ψ̂_1 − 1|`` over samples and joints, with ``Ψ̂_i`` the PPD
  estimate the agent planned iteration ``i`` with (``MFIPCAgent.psi_history[0]``) and ``Ψ̂_1``
  its initial value (``MFIPCAgent.psi_init``; with an identified inertia it is re-derived once
  after iteration 0, so iteration 0's value is 0 by construction): how far the estimator moved.

The estimator ablation (``--agent-set estimator``): paper-literal MFIPC, the converging variant
(default), the same with the PPD estimator frozen at ``Ψ̂_1`` (``mfipc-frozen``) and P-type ILC;
``--noise`` adds the environment noise presets of ``scripts.compare`` (one set of rows each).

Usage::

    python -m scripts.bench_mfipc                       # 50 iterations, filter on and off
    python -m scripts.bench_mfipc --quick               # 5 iterations, paper scenario only
    python -m scripts.bench_mfipc --no-filter --scenarios paper two_sided multi_joint
    python -m scripts.bench_mfipc --agent-set estimator --filter-only --jobs 2 --name mfest \
        --scenarios paper moving_boundary two_sided --noise none realistic

Writes ``bench_mfipc_curves.csv`` (one row per iteration) and ``bench_mfipc.json`` (the result
file, named ``--name``: provenance, fingerprint, summary, verdicts, tables, wall and CPU time) to
``--out`` (default ``results``) and prints the tables.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import panda_ilc_env
from agents import run_iteration
from agents.plant import base_env
from agents.registry import AGENTS, make_agent, make_filter
from scripts.compare import NOISE_PRESETS
from scripts.tables import markdown_table, write_csv

__all__ = [
    "AGENT_SETS",
    "DEFAULT_AGENTS",
    "ESTIMATOR_LABELS",
    "curve",
    "estimator_summary",
    "estimator_table",
    "extra_metrics",
    "main",
    "psi_movement",
    "summarise",
    "true_inertia",
]

DEFAULT_AGENTS = ("mfipc-paper", "mfipc", "ilc", "pd")
"""The agents of :data:`agents.registry.AGENTS` the default run compares (``--agents`` takes any
other, e.g. the ablations ``mfipc-ff`` or ``pd-fixed`` cited in docs/method_mfipc.md)."""

AGENT_SETS: dict[str, tuple[str, ...]] = {
    "default": DEFAULT_AGENTS,
    # what the PPD estimator contributes: the same converging MFIPC with it frozen at Ψ̂_1
    "estimator": ("mfipc-paper", "mfipc", "mfipc-frozen", "ilc"),
}
"""Named agent lists for ``--agent-set`` (it replaces ``--agents``)."""


def _make_env(
    scenario: str, use_filter: bool, env_options: Mapping[str, float] | None = None
) -> gym.Env[Any, Any]:
    env = gym.make(panda_ilc_env.ENV_ID, scenario=scenario, **dict(env_options or {}))
    return make_filter("dhi-cbf", env) if use_filter else env


def extra_metrics(env: gym.Env[Any, Any], settle: float) -> dict[str, float]:
    """``rmse_outside_settled``, ``pre_conflict_share``, ``pre_conflict_max_error``,
    ``exit_lead``, ``overshoot`` and ``bound_gap`` of the last iteration (rad; see the module
    docstring)."""
    u: Any = env.unwrapped
    rec = u.memory.last(complete_only=False)
    task = u.task
    y, r = np.asarray(rec.output), np.asarray(task.reference)
    up, low = np.asarray(task.upper), np.asarray(task.lower)
    above, below = r > up, r < low
    conflict = above | below
    n_settle = round(settle / task.dt)
    near = conflict.copy()
    for j in range(conflict.shape[1]):
        if conflict[:, j].any():
            edges = np.flatnonzero(np.diff(conflict[:, j].astype(np.int8)) != 0)
            for k in edges:
                near[max(0, k - n_settle) : k + n_settle + 2, j] = True
    e = r - y
    keep = ~near
    settled = float(np.sqrt(np.mean(e[keep] ** 2))) if keep.any() else float("nan")
    # Where the error outside the window sits: the ``settle`` s before each conflict starts.
    before = np.zeros_like(conflict)
    for j in range(conflict.shape[1]):
        starts = np.flatnonzero(~conflict[:-1, j] & conflict[1:, j]) + 1
        for k in starts:
            before[max(0, k - n_settle) : k, j] = True
    outside = ~conflict
    total = float(np.sum(e[outside] ** 2))
    pre_share = float(np.sum(e[before & outside] ** 2)) / total if total > 0 else float("nan")
    pre_max = float(np.abs(e[before]).max()) if before.any() else float("nan")
    exit_lead = 0.0
    overshoot = 0.0
    one_s = round(1.0 / task.dt)
    for j in range(conflict.shape[1]):
        for mask, sign in ((above[:, j], 1.0), (below[:, j], -1.0)):
            ends = np.flatnonzero(mask[:-1] & ~mask[1:])
            for k in ends:
                # sign·e > 0: the output is still on the reference's safe side (the corner cut).
                window = sign * e[k + 1 : k + 1 + one_s, j]
                if not window.size:
                    continue
                exit_lead = max(exit_lead, float(window.max()))
                crossed = np.flatnonzero(window <= 0.0)
                if crossed.size:  # reached the reference: how far it then goes past it
                    overshoot = max(overshoot, float(-window[crossed[0] :].min()))
    gaps = []
    for j in range(conflict.shape[1]):
        if above[:, j].any():
            gaps.append(up[above[:, j], j] - y[above[:, j], j])
        if below[:, j].any():
            gaps.append(y[below[:, j], j] - low[below[:, j], j])
    gap = float(np.mean(np.concatenate(gaps))) if gaps else float("nan")
    return {
        "rmse_outside_settled": settled,
        "pre_conflict_share": pre_share,
        "pre_conflict_max_error": pre_max,
        "exit_lead": exit_lead,
        "overshoot": overshoot,
        "bound_gap": gap,
    }


def psi_movement(agent: Any) -> tuple[float | None, float | None]:
    """Largest and mean ``|Ψ̂_i/Ψ̂_1 − 1|`` over samples and joints of an MFIPC agent's current
    PPD estimate (``psi_history[0]``, the one it planned the latest iteration with) against its
    initial value ``psi_init``; ``(None, None)`` for an agent without a PPD estimate."""
    history, init = getattr(agent, "psi_history", None), getattr(agent, "psi_init", None)
    if history is None or init is None:
        return None, None
    rel = np.abs(np.asarray(history[0]) / np.asarray(init) - 1.0)
    return float(rel.max()), float(rel.mean())


def curve(
    args: tuple[Any, ...],
) -> list[dict[str, Any]]:
    """One learning curve: ``(agent, scenario, filter, iterations, settle, seed, _)``,
    optionally followed by ``noise`` (a label) and ``env_options`` (PandaILC-v0 keyword
    arguments)."""
    name, scenario, use_filter, iterations, settle, seed, _ = args[:7]
    noise: str = args[7] if len(args) > 7 else "none"
    env_options: dict[str, float] | None = args[8] if len(args) > 8 else None
    env = _make_env(scenario, use_filter, env_options)
    agent = make_agent(name, env)
    floor = exit_floor(env)
    rows = []
    for i in range(iterations):
        t0 = time.perf_counter()
        m = run_iteration(env, agent, seed=seed if i == 0 else None)
        wall = time.perf_counter() - t0
        psi_max, psi_mean = psi_movement(agent)
        row: dict[str, Any] = {
            "agent": name,
            "scenario": scenario,
            "filter": "default" if use_filter else "off",
            "noise": noise,
            "iteration": i,
            **m,
            **extra_metrics(env, settle),
            "psi_rel_change": psi_max,
            "psi_rel_change_mean": psi_mean,
            "exit_floor": floor,
            "torque_limit": float(np.max(base_env(env).torque_limit)),
            "wall_s": wall,
        }
        rows.append(row)
    env.close()
    return rows


def true_inertia(env: gym.Env[Any, Any]) -> np.ndarray:
    """Diagonal of the joint-space inertia (kg·m²) of the controlled joints at the start pose,
    read from the MuJoCo model: ground truth for benchmarks and tests (agents never read it)."""
    import mujoco

    u: Any = env.unwrapped
    data = mujoco.MjData(u.model)
    data.qpos[:] = u.initial_qpos
    mujoco.mj_forward(u.model, data)
    full = np.zeros((u.model.nv, u.model.nv))
    mujoco.mj_fullM(u.model, data, full)
    return np.diag(full)[np.asarray(u.joint_ids) - 1]


def exit_floor(env: gym.Env[Any, Any]) -> float:
    """Physics floor (rad) of ``exit_lead``: the largest ``Δv²/(8 a)`` over the ends of the
    conflicts, with ``Δv`` the relative speed of reference and bound at the end (rad/s) and
    ``a = (u_lim − frictionloss − damping·|ẏ_d|) / J`` (rad/s²) from the MuJoCo model at the
    start pose. A parabola of curvature a is the sharpest turn the torque box allows; leaving
    the bound with it, tangent to the bound and to the reference, cuts the corner by Δv²/(8a).
    NaN if no conflict ends before the end of the iteration."""
    u: Any = env.unwrapped
    task = u.task
    r, up, low = (np.asarray(x, dtype=np.float64) for x in (task.reference, task.upper, task.lower))
    dofs = np.asarray(u.joint_ids) - 1
    J = true_inertia(env)
    speed = np.abs(np.gradient(r, task.dt, axis=0))
    floor = float("nan")
    for j in range(r.shape[1]):
        for mask, bound in ((r[:, j] > up[:, j], up[:, j]), (r[:, j] < low[:, j], low[:, j])):
            if not mask.any():
                continue
            rel = np.gradient(r[:, j] - bound, task.dt)
            for k in np.flatnonzero(mask[:-1] & ~mask[1:]):
                room = (
                    float(u.torque_limit[j])
                    - float(u.model.dof_frictionloss[dofs[j]])
                    - float(u.model.dof_damping[dofs[j]]) * float(speed[k, j])
                )
                a = max(room, 1e-9) / float(J[j])
                val = float(rel[k]) ** 2 / (8.0 * a)
                floor = val if not np.isfinite(floor) else max(floor, val)
    return floor


def _psi_move(curve_rows: Sequence[Mapping[str, Any]]) -> float | None:
    """max ``psi_rel_change`` from iteration 1 on (None for an agent without a PPD estimate)."""
    vals = [r.get("psi_rel_change") for r in curve_rows if int(r["iteration"]) >= 1]
    nums = [float(v) for v in vals if v not in (None, "")]
    return max(nums) if nums else None


ESTIMATOR_LABELS: dict[str, str] = {
    "mfipc-paper": "MFIPC, paper-literal",
    "mfipc": "MFIPC, converging variant",
    "mfipc-frozen": "MFIPC, converging variant, Ψ̂ frozen at Ψ̂_1",
    "ilc": "P-type ILC",
}
"""Row labels of :func:`estimator_table`, in its order."""


def _sci(v: Any) -> str:
    mant, exp = f"{float(v):.2e}".split("e")
    return f"{mant}e{int(exp)}"


def _pct(v: Any) -> str:
    if v is None:
        return "—"
    v = 100.0 * float(v)
    return "0 %" if v == 0 else f"{v:.2g} %" if v < 10 else f"{v:.0f} %"


def estimator_table(
    rows: Sequence[Mapping[str, Any]], marks: Sequence[int] = (1, 10, 20, 49)
) -> str:
    """The estimator ablation (``--agent-set estimator``) as a Markdown table, from the curves
    CSV's rows: per noise preset, scenario and agent, the RMSE outside the conflict (rad) at the
    iterations ``marks``, the violating samples over all iterations and how far Ψ̂ moved:
    ``max |Ψ̂_i/Ψ̂_1 − 1|`` over samples, joints and iterations ≥ 1, and the mean over samples
    and joints at the last iteration ("—": the agent has no PPD estimate)."""
    noises = list(dict.fromkeys(str(r.get("noise") or "none") for r in rows))
    scenarios = list(dict.fromkeys(str(r["scenario"]) for r in rows))
    head = ["noise", "scenario", "agent", *[f"RMSE @{m}" for m in marks]]
    head += ["violating samples", "Ψ̂ moved: max", "Ψ̂ moved: mean, last it."]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for noise in noises:
        for scenario in scenarios:
            for agent, label in ESTIMATOR_LABELS.items():
                c = [
                    r for r in rows
                    if str(r.get("noise") or "none") == noise
                    and r["scenario"] == scenario and r["agent"] == agent
                ]  # fmt: skip
                if not c:
                    continue
                by = {int(r["iteration"]): r for r in c}
                last = by[max(by)]
                cells = [noise, scenario, label]
                cells += [_sci(by[m]["rmse_outside_conflict"]) if m in by else "—" for m in marks]
                cells.append(f"{sum(int(r['violation_count']) for r in c):,}")
                cells.append(_pct(_psi_move(c)))
                mean = last.get("psi_rel_change_mean")
                cells.append(_pct(None if mean in (None, "") else mean))
                lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _paper_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """Per agent on the paper scenario: RMSE outside the conflict at iterations 0, 1 and the
    last, how the output leaves the bound, the rises, violations and the largest torque."""
    c = [r for r in rows if r["scenario"] == "paper"]
    last = max(int(r["iteration"]) for r in c)
    floor = float(c[0]["exit_floor"])
    head = ["agent", "RMSE out @0 (rad)", "@1", f"@{last}",
            f"exit_lead (mrad; floor {1e3 * floor:.2g})",
            "overshoot (mrad)", "pre_share", "rises > 2 % after it. 5",
            "violating samples, all iterations", "max \\|u\\| (N·m)"]  # fmt: skip
    body = []
    for agent in dict.fromkeys(str(r["agent"]) for r in c):
        a = sorted((r for r in c if r["agent"] == agent), key=lambda r: int(r["iteration"]))
        ro = [float(r["rmse_outside_conflict"]) for r in a]
        body.append([
            f"`{agent}`", *(_sci(ro[i]) for i in (0, 1, -1)),
            f"{1e3 * float(a[-1]['exit_lead']):.3g}",
            f"{1e3 * float(a[-1]['overshoot']):.3g}", f"{float(a[-1]['pre_conflict_share']):.2g}",
            _rises(ro), f"{sum(int(r['violation_count']) for r in a):,}",
            f"{max(float(r['max_abs_torque']) for r in a):.2f}",
        ])  # fmt: skip
    return markdown_table(head, body)


def _rises(ro: Sequence[float]) -> int:
    """Rises of more than 2 % from one iteration to the next, from iteration 5 on."""
    return sum(1 for i in range(5, len(ro)) if ro[i] > 1.02 * ro[i - 1])


def summarise(rows: Sequence[Mapping[str, Any]], meta: Mapping[str, Any]) -> dict[str, Any]:
    """The result file's summary, verdicts and tables: for the estimator set
    (:func:`estimator_summary`), else the last iteration, the violations, each curve's last
    RMSE outside the conflict, the paper scenario's table and the tracking targets."""
    from scripts.provenance import verdict

    if set(AGENT_SETS["estimator"]) <= {str(r["agent"]) for r in rows}:
        return estimator_summary(rows, meta)
    last = max(int(r["iteration"]) for r in rows)
    # behind the filter ("rmse", "violations") and, when the run has both, without it
    # ("unfiltered"); a run without the filter reports its own curves as "rmse"
    filtered = [r for r in rows if r.get("filter") != "off"] or list(rows)
    behind = {id(r) for r in filtered}
    rmse: dict[str, dict[str, float]] = {}
    plain: dict[str, dict[str, float]] = {}
    for r in rows:
        if int(r["iteration"]) == last:
            into = rmse if id(r) in behind else plain
            into.setdefault(str(r["scenario"]), {})[str(r["agent"])] = r["rmse_outside_conflict"]
    summary: dict[str, Any] = {
        "last_iteration": last,
        "violations": sum(int(r["violation_count"]) for r in filtered),
        "rmse": rmse,
    }
    if plain:
        summary["unfiltered"] = plain
    verdicts = {}
    for agent, v in rmse.get("paper", {}).items():
        for name, target in (("target", 1e-3), ("stretch", 1e-4)):
            verdicts[f"{name}.{agent}"] = verdict(
                float(v) <= target, f"RMSE outside the conflict at iteration {last} on paper (rad)",
                v, target,
            )  # fmt: skip
    tables = {"paper": _paper_table(rows)} if "paper" in rmse else {}
    return {"summary": summary, "verdicts": verdicts, "tables": tables}


def _signed_pct(v: float) -> str:
    return f"{v:+.0f} %" if abs(v) >= 100 else f"{v:+.2g} %"


def estimator_summary(rows: Sequence[Mapping[str, Any]], meta: Mapping[str, Any]) -> dict[str, Any]:
    """What the pages quote of the estimator ablation (``--agent-set estimator``): how freezing
    Ψ̂ and P-type ILC compare with the converging MFIPC, how far Ψ̂ moved, and the two verdicts
    on the paper's MFIPC ("learns"; "the estimator shapes the result")."""
    from scripts.provenance import verdict

    by = {(str(r.get("noise") or "none"), str(r["scenario"]), str(r["agent"]), int(r["iteration"])):
          r for r in rows}  # fmt: skip
    last = max(k[3] for k in by)

    def rmse(n: str, s: str, a: str, i: int) -> float:
        return float(by[(n, s, a, i)]["rmse_outside_conflict"])

    def rel(n: str, s: str, a: str, base: str, i: int) -> str:
        return _signed_pct(100.0 * (rmse(n, s, a, i) / rmse(n, s, base, i) - 1.0))

    def span(n: str, a: str, base: str) -> str:
        vals = [100.0 * (rmse(*k[:3], k[3]) / rmse(k[0], k[1], base, k[3]) - 1.0)
                for k in by if k[0] == n and k[2] == a and k[3] >= 1]  # fmt: skip
        return f"{_signed_pct(min(vals))} to {_signed_pct(max(vals))}"

    def curve(n: str, s: str, a: str) -> list[float]:
        return [rmse(n, s, a, i) for i in range(last + 1)]

    def psi(n: str, s: str, a: str, key: str) -> float:
        vals = [by[(n, s, a, i)][key] for i in range(1, last + 1)]
        vals = [float(v) for v in vals if v not in (None, "")]
        return 100.0 * (max(vals) if key == "psi_rel_change" else vals[-1])

    s: dict[str, Any] = {
        "last_iteration": last, "violations": sum(int(r["violation_count"]) for r in rows),
        "curves": meta["curves"], "jobs": meta["jobs"], "wall_min": meta["wall_s"] / 60,
        "cpu_min": meta["cpu_s"] / 60,
    }  # fmt: skip
    scen = ("paper", "moving_boundary", "two_sided")
    s["none"] = {sc: {"frozen_pct49": rel("none", sc, "mfipc-frozen", "mfipc", last),
                      "ilc_pct49": rel("none", sc, "mfipc", "ilc", last),
                      "mfipc-paper": {"rmse49": rmse("none", sc, "mfipc-paper", last)}}
                 for sc in scen}  # fmt: skip
    s["none"]["frozen_range"] = span("none", "mfipc-frozen", "mfipc")
    p = s["none"]["paper"]
    p["mfipc-paper"].update(
        rmse1=rmse("none", "paper", "mfipc-paper", 1),
        rmse10=rmse("none", "paper", "mfipc-paper", 10),
        rises=_rises(curve("none", "paper", "mfipc-paper")),
        psi_max_pct=psi("none", "paper", "mfipc-paper", "psi_rel_change"),
    )  # fmt: skip
    p["mfipc"] = {"rmse1": rmse("none", "paper", "mfipc", 1),
                  "rmse49": rmse("none", "paper", "mfipc", last),
                  "rises": _rises(curve("none", "paper", "mfipc")),
                  "psi_max_pct": psi("none", "paper", "mfipc", "psi_rel_change"),
                  "psi_mean_pct": psi("none", "paper", "mfipc", "psi_rel_change_mean")}  # fmt: skip
    s["none"]["two_sided"]["mfipc"] = {
        k: psi("none", "two_sided", "mfipc", c)
        for k, c in (("psi_max_pct", "psi_rel_change"), ("psi_mean_pct", "psi_rel_change_mean"))
    }
    pairs = (("frozen", ("mfipc-frozen", "mfipc")), ("ilc", ("mfipc", "ilc")))
    s["realistic"] = {sc: {f"{a}_pct{i}": rel("realistic", sc, *pair, i)
                           for a, pair in pairs for i in (10, last)} for sc in scen}  # fmt: skip
    s["realistic"]["frozen_range"] = span("realistic", "mfipc-frozen", "mfipc")
    s["realistic"]["paper"]["mfipc"] = {
        "psi_mean_pct": psi("realistic", "paper", "mfipc", "psi_rel_change_mean")
    }
    worst = max(rmse(n, sc, "mfipc-frozen", last) / rmse(n, sc, "mfipc", last) - 1.0
                for n in ("none", "realistic") for sc in scen)  # fmt: skip
    s["frozen_worst_pct49"] = _signed_pct(100.0 * worst)

    def learns(a: str) -> dict[str, Any]:
        c = curve("none", "paper", a)
        return verdict(c[-1] < c[1] and _rises(c) == 0,
                       "on paper without noise, the last RMSE outside the conflict below "
                       "iteration 1's and no rise > 2 % from iteration 5 on",
                       {"rmse1": c[1], "rmse_last": c[-1], "rises": _rises(c)}, None)  # fmt: skip

    verdicts = {
        "learns.paper": learns("mfipc-paper"),
        "learns.project": learns("mfipc"),
        "estimator.project": verdict(
            worst > 0.02, "freezing Ψ̂ at Ψ̂_1 makes the last iteration more than 2 % worse on "
            "some scenario and noise preset", worst, 0.02),
        # the literal scheme does not learn, so whether its estimator shapes a result it does
        # not reach cannot be measured
        "estimator.paper": verdict(False, "as for the project's method, on a scheme that learns",
                                   None, 0.02, measurable=False),
    }  # fmt: skip
    return {"summary": s, "verdicts": verdicts, "tables": {"main": estimator_table(rows)}}


def main(argv: Sequence[str] | None = None) -> int:
    """Run the benchmark; returns the exit code."""
    p = argparse.ArgumentParser(prog="python -m scripts.bench_mfipc", description=__doc__)
    p.add_argument("--iterations", type=int, default=50)
    p.add_argument("--scenarios", nargs="+", default=["paper"])
    p.add_argument("--agents", nargs="+", default=list(DEFAULT_AGENTS), choices=list(AGENTS))
    p.add_argument(
        "--agent-set",
        choices=list(AGENT_SETS),
        default=None,
        help="a named list of agents (replaces --agents): 'estimator' = mfipc-paper, mfipc, "
        "mfipc-frozen, ilc",
    )
    p.add_argument(
        "--noise",
        nargs="+",
        choices=list(NOISE_PRESETS),
        default=["none"],
        help="environment noise presets of scripts.compare, one set of curves each",
    )
    p.add_argument("--no-filter", action="store_true", help="skip the filtered runs")
    p.add_argument("--filter-only", action="store_true", help="skip the unfiltered runs")
    p.add_argument("--settle", type=float, default=0.2, help="s excluded around conflicts")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--jobs", type=int, default=1, help="worker processes for the curves")
    p.add_argument("--quick", action="store_true", help="5 iterations, paper scenario")
    p.add_argument("--name", default="mfipc", help="the result file's name (default mfipc)")
    p.add_argument("--out", type=Path, default=Path("results"))
    a = p.parse_args(argv)
    import sys

    from scripts.provenance import provenance, write_result

    # provenance at the start: the run rewrites its own (tracked) result files
    args_used = list(argv) if argv is not None else sys.argv[1:]
    prov = provenance(["python", "-m", "scripts.bench_mfipc", *args_used])
    t_run = time.perf_counter()
    if a.quick:
        a.iterations, a.scenarios = 5, ["paper"]
    if a.agent_set is not None:
        a.agents = list(AGENT_SETS[a.agent_set])
    filters = [
        f for f in (False, True) if not (f and a.no_filter) and not (not f and a.filter_only)
    ]
    jobs = [
        (name, sc, f, a.iterations, a.settle, a.seed, None, noise, dict(NOISE_PRESETS[noise]))
        for noise in a.noise
        for f in filters
        for sc in a.scenarios
        for name in a.agents
    ]
    from scripts.sweep import map_jobs

    rows: list[dict[str, Any]] = []
    for job, r in zip(jobs, map_jobs(curve, jobs, a.jobs), strict=True):
        rows += r
        print(f"done {job[0]} {job[1]} filter={job[2]} noise={job[7]}", flush=True)
    import resource

    cpu_s = sum(
        u.ru_utime + u.ru_stime
        for u in (
            resource.getrusage(resource.RUSAGE_SELF),
            resource.getrusage(resource.RUSAGE_CHILDREN),
        )
    )
    write_csv(a.out / "bench_mfipc_curves.csv", rows)
    meta = {"curves": len(jobs), "jobs": a.jobs, "wall_s": time.perf_counter() - t_run,
            "cpu_s": cpu_s}  # fmt: skip
    res = summarise(rows, meta)
    write_result(a.out / "bench_mfipc.json", a.name, prov=prov, module="scripts.bench_mfipc",
                 **res, data_files=["bench_mfipc_curves.csv"], **meta)  # fmt: skip
    for table in res["tables"].values():
        print(table)
    print(f"wrote {a.out / 'bench_mfipc.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
