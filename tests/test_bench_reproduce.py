"""``panda-ilc reproduce``: figures and their data, and the numbers behind the paper's claims."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import panda_ilc_env
from scripts import cell
from scripts.cli import main
from scripts.reproduce import conflict_claims
from scripts.sweep import run_sweep


def _synthetic(gap: float, settle_steps: int) -> tuple[dict[str, np.ndarray], list[Any]]:
    """A 1-joint run with a conflict on samples 100..199: the output rides ``gap`` below the
    bound, then converges to the reference ``settle_steps`` samples after the conflict."""
    T = 400
    t = np.arange(T + 1) * 1e-3
    ref = np.full(T + 1, 0.1)
    ref[100:200] = 0.3
    up = np.full(T + 1, 0.2)
    y = ref.copy()
    y[100:200] = 0.2 - gap
    y[200 : 200 + settle_steps] = 0.1 + 0.01  # 10 mrad off, then exactly on the reference
    arrays = {
        "time": t,
        "output": y[:, None],
        "reference": ref[:, None],
        "upper": up[:, None],
        "lower": np.full((T + 1, 1), -np.inf),
        "input": np.zeros((T, 1)),
        "conflict": (ref > up)[:, None],
        "violation": np.maximum(y - up, 0.0)[1:],
    }
    return arrays, [(0.1, 0.199)]


def _metrics(arrays: dict[str, np.ndarray]) -> dict[str, float]:
    """What the env reports for these arrays (the claims take it as given)."""
    viol = arrays["violation"]
    return {
        "violation_count": int(np.count_nonzero(viol > 1e-6)),
        "max_violation": float(viol.max()),
        "rmse_outside_conflict": 0.0,
    }


def test_claims_measure_the_gap_to_the_bound_and_the_recovery_time() -> None:
    arrays, windows = _synthetic(gap=2e-4, settle_steps=30)
    c = conflict_claims(arrays, windows, _metrics(arrays), tolerance=1e-3)
    assert c["violations_in_conflict"] == 0  # computed from the arrays ("violations" is copied)
    assert c["gap_to_bound_mean_rad"] == pytest.approx(2e-4)
    assert c["gap_to_bound_max_rad"] == pytest.approx(2e-4)
    (rec,) = c["recovery"]
    assert rec["conflict_end_s"] == pytest.approx(0.2)
    assert rec["recovery_time_s"] == pytest.approx(0.030)
    assert rec["max_abs_error_1s_after_rad"] == pytest.approx(0.01)


def test_claims_count_violations_past_the_bound() -> None:
    arrays, windows = _synthetic(gap=-5e-3, settle_steps=0)
    # Five more samples 1 mrad past the bound before the window (50..54, y_d below the bound
    # there): the env counts them, the in-window count must not.
    arrays["output"][50:55, 0] = 0.2 + 1e-3
    arrays["violation"] = np.maximum(arrays["output"][:, 0] - 0.2, 0.0)[1:]
    c = conflict_claims(arrays, windows, _metrics(arrays))
    # Computed by conflict_claims (violations / max_violation_rad are copied from the metrics):
    # the 100 samples past the bound, 5 mrad above it, inside the window; not the 105 in all.
    assert c["violations"] == 105
    assert c["violations_in_conflict"] == 100
    assert c["gap_to_bound_max_rad"] == pytest.approx(-5e-3)
    assert c["gap_to_bound_mean_rad"] == pytest.approx(-5e-3)
    assert c["recovery"][0]["recovery_time_s"] == 0.0


def test_claims_say_never_when_the_error_does_not_settle() -> None:
    arrays, windows = _synthetic(gap=0.0, settle_steps=201)  # off the reference to the very end
    assert (
        conflict_claims(arrays, windows, _metrics(arrays))["recovery"][0]["recovery_time_s"] is None
    )


def test_claims_judge_every_joint_not_only_the_first() -> None:
    """Joint 1 tracks with no conflict; joint 2 has the conflict and violates it by 5 mrad."""
    one, windows = _synthetic(gap=-5e-3, settle_steps=30)
    n = len(one["time"])
    free = {"reference": np.full(n, 0.1), "upper": np.full(n, np.inf)}
    arrays = dict(one)
    arrays["output"] = np.column_stack([free["reference"], one["output"][:, 0]])
    arrays["reference"] = np.column_stack([free["reference"], one["reference"][:, 0]])
    arrays["upper"] = np.column_stack([free["upper"], one["upper"][:, 0]])
    arrays["lower"] = np.full((n, 2), -np.inf)
    arrays["input"] = np.zeros((n - 1, 2))
    arrays["conflict"] = np.column_stack([np.zeros(n, dtype=bool), one["conflict"][:, 0]])
    c = conflict_claims(arrays, windows, _metrics(arrays))
    assert c["violations_in_conflict"] == 100
    assert c["gap_to_bound_mean_rad"] == pytest.approx(-5e-3)  # joint 2's gap, joint 1 ignored
    assert c["recovery"][0]["recovery_time_s"] == pytest.approx(0.030)  # joint 2's error


def test_claims_use_the_task_profile_windows_and_the_env_metrics(tmp_path: Path) -> None:
    """On a real cell the claims agree with the env: its windows, violations and RMSE."""
    (cfg,) = cell.build_configs(
        ["pd"], ["none"], ["conflict_at_start"], [0], 1, duration=0.4, trajectory=True
    )
    (out,) = run_sweep(
        cell.run_cell, [cfg], tmp_path, need_arrays=True, show_progress=False
    ).outcomes
    env = panda_ilc_env.PandaILCEnv("conflict_at_start", duration=0.4)
    r = out.result
    assert [tuple(w) for w in r["conflict_windows"]] == env.task.conflict_windows()
    (m,) = r["iterations"]
    c = conflict_claims(r["_arrays"], r["conflict_windows"], m)
    # Computed from the arrays: unfiltered PD follows y_d past the bound inside the window, and
    # those samples are some of the ones the env counted.
    assert 0 < c["violations_in_conflict"] <= m["violation_count"]
    assert c["gap_to_bound_mean_rad"] < 0  # on average past the bound it crosses


def test_smoke_reproduce_writes_every_figure_and_its_data(tmp_path: Path, in_tmp_dir: Path) -> None:
    status = main(
        [
            "reproduce",
            "--roles",
            "project",
            "--method",
            "project=zero/none",
            "--scenario",
            "conflict_at_start",
            "--duration",
            "0.4",
            "--iterations",
            "2",
            "--out",
            str(tmp_path),
            "--no-progress",
        ]
    )
    assert status == 0
    for stem in ("fig3a_trajectory", "fig3b_torque", "fig3c_execution_time", "learning_curve"):
        png = tmp_path / f"{stem}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rows = list(csv.DictReader((tmp_path / "fig3a_trajectory.csv").read_text().splitlines()))
    assert len(rows) == 401 and "y[none + zero]" in rows[0]
    assert (
        len(list(csv.DictReader((tmp_path / "fig3b_torque.csv").read_text().splitlines()))) == 400
    )
    curve = list(csv.DictReader((tmp_path / "learning_curve.csv").read_text().splitlines()))
    assert [r["iteration"] for r in curve] == ["1", "2"]
    with np.load(tmp_path / "fig3c_execution_time.npz") as npz:
        assert npz["cycle_us[none + zero]"].shape == (400,)
    claims = json.loads((tmp_path / "claims.json").read_text())
    m = claims["methods"]["project"]
    assert m["violations"] == 0 and m["cycle_over_bare_step_median"] > 0
    assert "cores" in claims["provenance"]["machine"]
    # judged alone, with no comparator: only the claims that need none
    assert set(claims["verdicts"]) == {"safety.project", "cycle.project"}
    assert "| none + zero |" in claims["tables"]["methods"]


# The whole --quick run (about a minute); CI runs the two-iteration smoke path above.
@pytest.mark.slow
def test_quick_reproduce(tmp_path: Path, in_tmp_dir: Path) -> None:
    assert main(["reproduce", "--quick", "--out", str(tmp_path), "--no-progress"]) == 0
    claims = json.loads((tmp_path / "claims.json").read_text())
    # --quick: this project's method and IL-CBF, the paper's pair
    assert claims["summary"]["iterations"] == 5
    assert set(claims["methods"]) == {"project", "ilcbf"}


def test_reproduce_help_explains_scenario_seed_and_out(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert main(["reproduce", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())  # argparse wraps lines at the terminal width
    assert "`panda-ilc list`" in text  # where the scenarios are described
    assert "noise-free" in text  # --seed says when it matters
    assert "default: results/reproduce" in text


def test_reproduce_rejects_an_unknown_scenario_before_running(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert main(["reproduce", "--scenario", "papr"]) == 2
    assert "unknown scenario 'papr'; did you mean 'paper'?" in capsys.readouterr().err


def _measured(viol: int, in_conflict: int, rmse: float, recovery: float | None,
              du: float = 1e-3, cycle: float = 10.0) -> dict[str, object]:  # fmt: skip
    return {"all_iterations": {"violation_count": viol}, "violations_in_conflict": in_conflict,
            "rmse_outside_conflict_rad": rmse, "torque_increment_rms_in_conflict": du,
            "recovery": [{"recovery_time_s": recovery}], "cycle_us_median": cycle}  # fmt: skip


def test_the_claims_can_fail_against_a_comparator_that_keeps_the_bound() -> None:
    from scripts.reproduce import judge

    v = judge({
        "project": _measured(0, 0, 2.36e-4, 0.05),
        "ilcbf": _measured(62177, 733, 7.1e-4, None, du=1e-2),
        "ilc": _measured(0, 0, 2.30e-4, 0.04),  # P-type ILC tracks a little better
        "oracle": _measured(0, 0, 2.40e-4, 0.06, cycle=600.0),
    })  # fmt: skip
    assert v["tracking.project.ilcbf"]["verdict"] == "holds"
    assert v["tracking.project.ilc"]["verdict"] == "fails"  # 2.36e-4 is not 2 % below 2.30e-4
    assert v["tracking.project.oracle"]["verdict"] == "fails"  # within 2 %: a tie
    assert v["tracking.project.oracle"]["threshold"] == pytest.approx(0.98 * 2.40e-4)
    # a comparator that does not keep the bound has no bound to leave: not measurable
    assert v["recovery.project.ilcbf"]["verdict"] == "not measurable"
    assert v["recovery.project.ilc"]["verdict"] == "fails"
    assert v["recovery.project.oracle"]["verdict"] == "holds"
    assert v["safety.project"]["verdict"] == "holds" and v["cycle.project"]["verdict"] == "holds"
    assert not any(k.startswith("torque") for k in v)  # clipped by the QP and the env: not judged
    unsafe = judge({"project": _measured(5, 5, 1e-4, 0.01), "ilc": _measured(0, 0, 2e-4, 0.02)})
    assert unsafe["safety.project"]["verdict"] == "fails"
    assert unsafe["riding.project.ilc"]["verdict"] == "fails"
    assert unsafe["recovery.project.ilc"]["verdict"] == "not measurable"
