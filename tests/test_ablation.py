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
    for key in ("command", "commit", "clean_tree", "machine", "versions", "wall_s", "cpu_s"):
        assert key in meta
    assert meta["command"].startswith("python -m scripts.ablation --rows o1_a3")
    assert meta["grid"]["rows"]["o1_a3"] == {
        "label": "1st order, α₁ = 3/s, look-ahead",
        "order": 1,
        "alpha1": 3.0,
        "look_ahead": True,
    }
    md = (out / "ablation.md").read_text()
    assert "1st order, α₁ = 3/s, look-ahead" in md
    assert "2nd order, braking α₁, α₂ = 30/s, no look-ahead" in md
    before = md
    assert cli(["ablation", "--table", "--out", str(out)]) == 0
    assert (out / "ablation.md").read_text() == before


def test_claims_table_gives_two_verdicts_each_with_a_number_from_a_file() -> None:
    """Both verdict columns of the README's claims table are computed from committed files,
    each cell with at least one number besides the verdict."""
    root = Path(__file__).resolve().parents[1]
    template = (root / "docs/templates/results.md").read_text().splitlines()
    head = next(i for i, line in enumerate(template) if line.startswith("| the paper claims |"))
    cols = [c.strip() for c in template[head].strip("|").split("|")]
    assert cols[-2:] == ["verdict, paper's method as printed", "verdict, this project's method"]
    rows = []
    for line in template[head + 2 :]:
        if not line.startswith("|"):
            break
        rows.append([c.strip() for c in line.strip("|").split("|")])
    assert len(rows) == 6
    for cells in rows:
        for verdict in cells[-2:]:
            placeholders = verdict.count("{{")
            assert placeholders >= 2 or (
                placeholders == 1 and verdict.startswith("not measurable")
            ), verdict
