"""The learning benchmark's extra metrics on a hand-made trajectory, and a smoke run."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from scripts.bench_mfipc import extra_metrics, main


def _fake_env(
    y: np.ndarray, r: np.ndarray, up: np.ndarray, low: np.ndarray | None = None
) -> SimpleNamespace:
    rec = SimpleNamespace(output=y[:, None])
    lower = np.full((r.size, 1), -np.inf) if low is None else low[:, None]
    task = SimpleNamespace(dt=1e-3, reference=r[:, None], upper=up[:, None], lower=lower)
    memory = SimpleNamespace(last=lambda complete_only=True: rec)
    return SimpleNamespace(unwrapped=SimpleNamespace(memory=memory, task=task))


def test_extra_metrics_on_a_hand_made_trajectory() -> None:
    n = 3001
    r = np.zeros(n)
    r[1000:2000] = 1.0  # the reference jumps above the bound for 1 s
    up = np.full(n, 0.5)
    y = np.minimum(r, 0.5) - 0.01  # 1 cm below the bound in the conflict, 1 cm off elsewhere
    y[2000:2100] = -0.03  # after the conflict: 3 cm below the reference (the corner cut)
    m = extra_metrics(_fake_env(y, r, up), settle=0.2)  # type: ignore[arg-type]
    assert m["bound_gap"] == pytest.approx(0.01)
    assert m["exit_lead"] == pytest.approx(0.03)
    assert m["overshoot"] == 0.0  # the output never reaches the reference: no overshoot
    # The 200 ms either side of the window are dropped: only the 1 cm offset remains.
    assert m["rmse_outside_settled"] == pytest.approx(0.01)
    # Before the conflict only the 1 cm offset: 200 of the 2001 outside samples carry a share
    # 200·1e-4 / (1901·1e-4 + 100·9e-4) of the squared error.
    assert m["pre_conflict_share"] == pytest.approx(200e-4 / (1901e-4 + 100 * 9e-4))
    assert m["pre_conflict_max_error"] == pytest.approx(0.01)


def test_exit_lead_and_classic_overshoot_are_told_apart() -> None:
    n = 4001
    r = np.zeros(n)
    r[1000:2000] = 1.0  # conflict on the upper bound 1.0-2.0 s
    up = np.full(n, 0.5)
    y = np.minimum(r, 0.5)
    y[2000:2050] = -0.004  # leaves the bound: 4 mrad short of the reference (safe side) ...
    y[2050:2100] = 0.002  # ... then passes it by 2 mrad (the classic overshoot) ...
    y[2100:2200] = -0.001  # ... and a 1 mrad undershoot after the crossing counts for neither
    y[3100:3200] = 0.05  # more than 1 s after the end: ignored
    m = extra_metrics(_fake_env(y, r, up), settle=0.2)  # type: ignore[arg-type]
    assert m["exit_lead"] == pytest.approx(0.004)
    assert m["overshoot"] == pytest.approx(0.002)
    # A lower-bound conflict mirrors the signs.
    m = extra_metrics(_fake_env(-y, -r, np.full(n, np.inf), low=-up), settle=0.2)  # type: ignore[arg-type]
    assert m["exit_lead"] == pytest.approx(0.004) and m["overshoot"] == pytest.approx(0.002)
    # Rejoining from the safe side without passing the reference: no overshoot.
    y2 = np.minimum(r, 0.5)
    y2[2000:2100] = -np.linspace(0.003, 0.0, 100)
    m = extra_metrics(_fake_env(y2, r, up), settle=0.2)  # type: ignore[arg-type]
    assert m["exit_lead"] == pytest.approx(0.003) and m["overshoot"] == 0.0


def test_exit_floor_is_the_corner_cut_of_the_sharpest_turn() -> None:
    import gymnasium as gym

    import panda_ilc_env
    from scripts.bench_mfipc import exit_floor, true_inertia

    env = gym.make(panda_ilc_env.ENV_ID)
    u: Any = env.unwrapped
    J = float(true_inertia(env)[0])
    floor = exit_floor(env)
    # paper scenario: the reference leaves the bound at about 0.081 rad/s relative speed; a ≈
    # (0.7 − 0.05 − damping·v) / J ≈ 1.0 rad/s², so the floor is close to 0.8 mrad.
    a = (0.7 - float(u.model.dof_frictionloss[0])) / J
    assert 0.0814**2 / (8 * a) * 0.98 < floor < 0.0814**2 / (8 * a) * 1.05
    env.close()


def test_benchmark_smoke_run(tmp_path: Path) -> None:
    import json

    args = ["--iterations", "2", "--no-filter", "--agents", "pd", "mfipc"]
    assert main([*args, "--out", str(tmp_path)]) == 0
    doc = json.loads((tmp_path / "bench_mfipc.json").read_text())
    assert "| `pd` |" in doc["tables"]["paper"] and "| `mfipc` |" in doc["tables"]["paper"]
    assert set(doc["summary"]["rmse"]["paper"]) == {"pd", "mfipc"}
    assert doc["verdicts"]["target.mfipc"]["threshold"] == 1e-3
    assert (tmp_path / "bench_mfipc_curves.csv").read_text().count("\n") == 5  # header + 4


def test_the_estimator_columns_show_a_frozen_estimate_and_a_moving_one(tmp_path: Path) -> None:
    import csv
    import json

    from scripts.bench_mfipc import AGENT_SETS

    assert AGENT_SETS["estimator"] == ("mfipc-paper", "mfipc", "mfipc-frozen", "ilc")
    args = ["--iterations", "4", "--no-filter", "--noise", "realistic"]
    assert main([*args, "--agents", "mfipc", "mfipc-frozen", "ilc", "--out", str(tmp_path)]) == 0
    with (tmp_path / "bench_mfipc_curves.csv").open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert {r["noise"] for r in rows} == {"realistic"}
    last = {r["agent"]: r for r in rows if r["iteration"] == "3"}
    # the first PPD update (eq. 17) plans iteration 3: the gains changed after iteration 0
    assert float(last["mfipc"]["psi_rel_change"]) > 0.0
    assert float(last["mfipc-frozen"]["psi_rel_change"]) == 0.0
    assert last["ilc"]["psi_rel_change"] == ""  # no PPD estimate
    meta = json.loads((tmp_path / "bench_mfipc.json").read_text())
    assert meta["curves"] == 3 and meta["cpu_s"] > 0 and "--noise" in meta["provenance"]["command"]


def test_the_estimator_table_reads_the_marks_and_the_largest_movement_after_iteration_0() -> None:
    from scripts.bench_mfipc import estimator_table

    def row(agent: str, it: int, rmse: float, psi: float | None) -> dict[str, Any]:
        mean = None if psi is None else psi / 10
        return {"agent": agent, "scenario": "paper", "noise": "none", "iteration": it,
                "rmse_outside_conflict": rmse, "violation_count": it,
                "psi_rel_change": psi, "psi_rel_change_mean": mean}  # fmt: skip

    rows = [row("mfipc", i, 1e-3 / (i + 1), [0.0, 0.02, 0.005][i]) for i in range(3)]
    rows += [row("ilc", i, 2e-3, None) for i in range(3)]
    text = estimator_table(rows, marks=(1, 2))
    lines = text.splitlines()
    assert lines[0].startswith("| noise | scenario | agent | RMSE @1 | RMSE @2 | violating")
    assert (
        lines[2]
        == "| none | paper | MFIPC, converging variant | 5.00e-4 | 3.33e-4 | 3 | 2 % | 0.05 % |"
    )
    assert lines[3] == "| none | paper | P-type ILC | 2.00e-3 | 2.00e-3 | 3 | — | — |"


def test_the_summary_keeps_the_filtered_and_the_unfiltered_curves_apart() -> None:
    from scripts.bench_mfipc import summarise

    def row(filt: str, agent: str, it: int, rmse: float, viol: int) -> dict[str, object]:
        return {"filter": filt, "agent": agent, "scenario": "seven_joints", "iteration": it,
                "rmse_outside_conflict": rmse, "violation_count": viol}  # fmt: skip

    rows = [row("off", "pd", 0, 1.0, 50), row("off", "pd", 1, 2.0, 50),
            row("default", "pd", 0, 3.0, 0), row("default", "pd", 1, 4.0, 1)]  # fmt: skip
    s = summarise(rows, {})["summary"]
    assert s["rmse"] == {"seven_joints": {"pd": 4.0}}
    assert s["unfiltered"] == {"seven_joints": {"pd": 2.0}}
    assert s["violations"] == 1  # behind the filter only
    alone = summarise(rows[:2], {})["summary"]  # a run without the filter: its own curves
    assert alone["rmse"] == {"seven_joints": {"pd": 2.0}} and "unfiltered" not in alone
