"""The robustness benchmark: the CI-sized grid runs, the default filter has no violating cell,
and the committed summary is what the committed cells say."""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

from scripts import robustness

ROOT = Path(__file__).resolve().parents[1]


def _args(**kw):
    p = argparse.ArgumentParser()
    robustness.add_arguments(p)
    ns = p.parse_args([])
    for k, v in kw.items():
        setattr(ns, k, v)
    ns.argv = []
    return ns


def test_quick_grid_runs_and_the_default_filter_has_no_violation(tmp_path):
    status = robustness.main(_args(quick=True, out=str(tmp_path)))
    rows = list(csv.DictReader(open(tmp_path / "robustness.csv")))
    assert {r["filter"] for r in rows} == set(robustness.QUICK_FILTERS)
    default = [r for r in rows if r["filter"] == "default"]
    assert default and all(int(r["viol"]) == 0 for r in default)
    # the paper's method as printed is not safe on these cases: the grid can tell the difference
    assert any(int(r["viol"]) > 0 for r in rows if r["filter"] == "paper_time")
    assert status == 0
    meta = json.loads((tmp_path / "robustness.json").read_text())
    assert {"command", "commit", "clean_tree", "machine", "versions"} <= set(meta["provenance"])
    assert meta["tables"]["main"].count("|") > 10
    # the cells that draw random numbers ran on the held-out seed too, the others once
    held = meta["seeds"]["held_out"]
    assert held == int(meta["provenance"]["commit"][:8], 16)
    again = [r for r in rows if int(r["seed"]) == held]
    assert again and all(float(r["value"]) > 0 for r in again)  # noise cells
    assert {r["perturbation"] for r in again} < {r["perturbation"] for r in rows}
    s = meta["summary"]["random"]
    assert s["development"]["cells"] == s["held_out"]["cells"] > 0


def test_the_committed_table_is_the_committed_cells():
    from scripts.tables import read_csv

    out = ROOT / "docs" / "benchmarks" / "robustness"
    meta = json.loads((out / "robustness.json").read_text())
    dev = meta["seeds"]["development"]
    rows = [r for r in read_csv(out / "robustness.csv") if r.get("seed", dev) in (dev, None)]
    assert robustness.summary_table(rows) == meta["tables"]["main"]


def test_fuzz_script_runs_and_records_its_cases(tmp_path):
    from scripts import fuzz_filter

    out = tmp_path / "fuzz.json"
    argv = ["--cases", "3", "--seed", "3", "--held-out-seed", "4", "--out", str(out)]
    assert fuzz_filter.main(argv) == 0
    data = json.loads(out.read_text())
    for role, seed in (("development", 3), ("held_out", 4)):
        run = data["runs"][role]
        assert run["seed"] == seed and run["cases"] == 3
        assert sum(v["cases"] for v in run["by_delay"].values()) == 3
        assert run["failures"] == len(run["worst_cases"]) == data["summary"][role]["failures"]
    assert "held-out seed 4" in data["tables"]["by_delay"]
