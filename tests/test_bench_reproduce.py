"""``panda-ilc reproduce``: figures and their data, and the numbers behind the paper's claims."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from scripts.cli import main
from scripts.reproduce import conflict_claims


def _synthetic(gap: float, settle_steps: int) -> dict[str, np.ndarray]:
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
    conflict = ref > up
    return {
        "time": t,
        "output": y[:, None],
        "reference": ref[:, None],
        "upper": up[:, None],
        "lower": np.full((T + 1, 1), -np.inf),
        "input": np.zeros((T, 1)),
        "conflict": conflict[:, None],
    }


def test_claims_measure_the_gap_to_the_bound_and_the_recovery_time() -> None:
    c = conflict_claims(_synthetic(gap=2e-4, settle_steps=30), tolerance=1e-3)
    assert c["violations"] == 0 and c["violations_in_conflict"] == 0
    assert c["gap_to_bound_mean_rad"] == pytest.approx(2e-4)
    assert c["gap_to_bound_max_rad"] == pytest.approx(2e-4)
    (rec,) = c["recovery"]
    assert rec["conflict_end_s"] == pytest.approx(0.2)
    assert rec["recovery_time_s"] == pytest.approx(0.030)
    assert rec["max_abs_error_1s_after_rad"] == pytest.approx(0.01)


def test_claims_count_violations_past_the_bound() -> None:
    c = conflict_claims(_synthetic(gap=-5e-3, settle_steps=0))
    assert c["violations"] == 100 and c["violations_in_conflict"] == 100
    assert c["max_violation_rad"] == pytest.approx(5e-3)
    assert c["recovery"][0]["recovery_time_s"] == 0.0


def test_claims_say_never_when_the_error_does_not_settle() -> None:
    arrays = _synthetic(gap=0.0, settle_steps=201)  # off the reference to the very end
    assert conflict_claims(arrays)["recovery"][0]["recovery_time_s"] is None


def test_smoke_reproduce_writes_every_figure_and_its_data(tmp_path: Path, in_tmp_dir: Path) -> None:
    status = main(
        [
            "reproduce",
            "--agent",
            "zero",
            "--filter",
            "none",
            "--comparator",
            "none",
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
    rows = list(csv.DictReader((tmp_path / "fig3a_trajectory.csv").open()))
    assert len(rows) == 401 and "y[no filter + zero]" in rows[0]
    assert len(list(csv.DictReader((tmp_path / "fig3b_torque.csv").open()))) == 400
    curve = list(csv.DictReader((tmp_path / "learning_curve.csv").open()))
    assert [r["iteration"] for r in curve] == ["1", "2"]
    with np.load(tmp_path / "fig3c_execution_time.npz") as npz:
        assert npz["cycle_us[no filter + zero]"].shape == (400,)
    claims = json.loads((tmp_path / "claims.json").read_text())
    m = claims["methods"]["no filter + zero"]
    assert m["violations"] == 0 and m["cycle_over_bare_step_median"] > 0
    assert "Xeon" in claims["machine"] or "cores" in claims["machine"]


@pytest.mark.slow
def test_quick_reproduce(tmp_path: Path, in_tmp_dir: Path) -> None:
    assert main(["reproduce", "--quick", "--out", str(tmp_path), "--no-progress"]) == 0
    claims = json.loads((tmp_path / "claims.json").read_text())
    assert claims["iterations"] == 5 and claims["methods"]
    for m in claims["methods"].values():
        assert m["summary_all_iterations"]["max_abs_torque"] <= 0.7 + 1e-12
