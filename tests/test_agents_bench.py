"""The learning benchmark's extra metrics on a hand-made trajectory, and a smoke run."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from scripts.bench_mfipc import extra_metrics, main


def _fake_env(y: np.ndarray, r: np.ndarray, up: np.ndarray) -> SimpleNamespace:
    rec = SimpleNamespace(output=y[:, None])
    task = SimpleNamespace(
        dt=1e-3, reference=r[:, None], upper=up[:, None], lower=np.full((r.size, 1), -np.inf)
    )
    memory = SimpleNamespace(last=lambda complete_only=True: rec)
    return SimpleNamespace(unwrapped=SimpleNamespace(memory=memory, task=task))


def test_extra_metrics_on_a_hand_made_trajectory() -> None:
    n = 3001
    r = np.zeros(n)
    r[1000:2000] = 1.0  # the reference jumps above the bound for 1 s
    up = np.full(n, 0.5)
    y = np.minimum(r, 0.5) - 0.01  # 1 cm below the bound in the conflict, 1 cm off elsewhere
    y[2000:2100] = -0.03  # after the conflict: 3 cm below the reference (overshoot)
    m = extra_metrics(_fake_env(y, r, up), settle=0.2)  # type: ignore[arg-type]
    assert m["bound_gap"] == pytest.approx(0.01)
    assert m["overshoot"] == pytest.approx(0.03)
    # The 200 ms either side of the window are dropped: only the 1 cm offset remains.
    assert m["rmse_outside_settled"] == pytest.approx(0.01)
    # Before the conflict only the 1 cm offset: 200 of the 2001 outside samples carry a share
    # 200·1e-4 / (1901·1e-4 + 100·9e-4) of the squared error.
    assert m["pre_conflict_share"] == pytest.approx(200e-4 / (1901e-4 + 100 * 9e-4))
    assert m["pre_conflict_max_error"] == pytest.approx(0.01)


def test_benchmark_smoke_run(tmp_path: Path) -> None:
    args = ["--iterations", "2", "--no-filter", "--no-cost", "--agents", "pd", "mfipc"]
    assert main([*args, "--out", str(tmp_path)]) == 0
    text = (tmp_path / "bench_mfipc.md").read_text()
    assert "| paper | off | mfipc |" in text and "| paper | off | pd |" in text
    assert (tmp_path / "bench_mfipc_curves.csv").read_text().count("\n") == 5  # header + 4


def test_identification_table_compares_with_the_true_inertia(tmp_path: Path) -> None:
    assert main(["--identification", "--scenarios", "paper", "--out", str(tmp_path)]) == 0
    text = (tmp_path / "bench_mfipc_identification.md").read_text()
    row = next(line for line in text.splitlines() if line.startswith("| paper | 1 |"))
    ratio = float(row.split("|")[5])
    assert abs(ratio - 1.0) < 0.05 and "| ok |" in row
