"""scripts/ablation.py on a tiny grid: the files it writes and what they say."""

from __future__ import annotations

import csv
import json
from pathlib import Path

from scripts.cli import main as cli


def test_ablation_tiny_grid_writes_csv_json_and_summary(tmp_path: Path) -> None:
    out = tmp_path / "abl"
    argv = [
        "ablation",
        "--rows", "o1_a3", "o2_braking_nola",
        "--scenarios", "paper",
        "--nominals", "bang",
        "--iterations", "1",
        "--duration", "0.5",
        "--out", str(out),
    ]  # fmt: skip
    assert cli(argv) == 0
    rows = list(csv.DictReader((out / "ablation.csv").open()))
    assert [r["row"] for r in rows] == ["o1_a3", "o2_braking_nola"]
    for r in rows:
        assert r["scenario"] == "paper" and r["nominal"] == "bang"
        assert int(r["steps"]) == 500
        assert float(r["cost_ratio"]) > 0.0
        assert int(r["viol"]) >= 0
    meta = json.loads((out / "ablation.json").read_text())
    for key in ("command", "commit", "clean_tree", "machine", "versions"):
        assert key in meta["provenance"]
    assert meta["provenance"]["command"].startswith("python -m scripts.ablation --rows o1_a3")
    assert meta["wall_s"] > 0 and meta["cpu_s"] > 0
    assert meta["grid"]["rows"]["o1_a3"] == {
        "label": "1st order, α₁ = 3/s, look-ahead",
        "order": 1,
        "alpha1": 3.0,
        "look_ahead": True,
    }
    assert "1st order, α₁ = 3/s, look-ahead" in meta["tables"]["rows"]
    assert "2nd order, braking α₁, α₂ = 30/s, no look-ahead" in meta["tables"]["scenarios"]
    assert meta["summary"]["o1_a3"]["viol"] == int(rows[0]["viol"])
    # no IL-CBF row ran: the verdict on its best reading has nothing to judge
    assert "ilcbf_keeps_bound" not in meta["verdicts"]
