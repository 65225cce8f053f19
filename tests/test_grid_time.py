"""scripts/grid_time.py on a two-cell sample: both timings measured, the grid extrapolated."""

from __future__ import annotations

import json
from pathlib import Path

from scripts import grid_time


def test_grid_time_measures_both_timings_and_extrapolates(tmp_path: Path) -> None:
    out = tmp_path / "gt.json"
    args = ["--iterations", "2", "--agents", "pd", "--filters", "none", "--no-quick"]
    assert grid_time.main([*args, "--out", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["provenance"]["command"].startswith("python -m scripts.grid_time --iterations 2")
    rows = data["measured"]
    assert {(r["scenario"], r["timing"]) for r in rows} == {
        (s, t) for s in ("paper", "multi_joint") for t in ("steps", "iteration")
    }
    for r in rows:
        assert (
            r["available"] and len(r["iteration_s"]) == 2 and r["wall_s"] >= sum(r["iteration_s"])
        )
    # pd × none on the grid's four scenarios
    assert data["grid_cells"] == 4
    assert all(v > 0 for v in data["extrapolated_grid_s"].values())
