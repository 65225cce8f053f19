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
    assert {"command", "commit", "clean_tree", "machine", "versions"} <= set(meta)
    assert (tmp_path / "robustness.md").read_text().count("|") > 10


def test_committed_summary_matches_the_committed_cells():
    out = ROOT / "docs" / "benchmarks" / "robustness"
    rows = list(csv.DictReader(open(out / "robustness.csv")))
    text = (out / "robustness.md").read_text()
    assert robustness.summary_table(rows) in text


def test_fuzz_script_runs_and_records_its_cases(tmp_path):
    from scripts import fuzz_filter

    out = tmp_path / "fuzz.json"
    assert fuzz_filter.main(["--cases", "3", "--seed", "3", "--out", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["cases"] >= 1
    assert sum(v["cases"] for v in data["by_delay"].values()) == data["cases"]
    assert data["failures"] == len(data["worst"]) or len(data["worst"]) == 20
