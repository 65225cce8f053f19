"""``panda-ilc compare``: the cell runner reports what the env measured; tables; README region."""

from __future__ import annotations

import csv
import importlib.util
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import panda_ilc_env
from agents import registry
from scripts import cell, compare, comparison, provenance
from scripts.cli import main
from scripts.sweep import run_sweep


def _zero_run_metrics(scenario: str, iterations: int, duration: float) -> list[dict[str, float]]:
    env = panda_ilc_env.PandaILCEnv(scenario, duration=duration)
    out = []
    for i in range(iterations):
        env.reset(seed=0 if i == 0 else None)
        while True:
            *_, trunc, info = env.step(np.zeros(env.n_joints))
            if trunc:
                break
        out.append(info["episode_metrics"])
    return out


# One zero-torque cell without a filter on paper; the iteration count follows.
_ZERO_CELL = [
    "compare",
    "--agents",
    "zero",
    "--filters",
    "none",
    "--scenarios",
    "paper",
    "--iterations",
]


def test_smoke_compare_one_cell_end_to_end(tmp_path: Path, in_tmp_dir: Path) -> None:
    args = [*_ZERO_CELL, "2", "--duration", "0.5", "--out", str(tmp_path), "--no-progress"]
    assert main(args) == 0
    rows = list(csv.DictReader((tmp_path / "comparison.csv").read_text().splitlines()))
    assert len(rows) == 1
    expected = _zero_run_metrics("paper", 2, 0.5)
    assert float(rows[0]["final_rmse_outside_conflict"]) == pytest.approx(
        expected[-1]["rmse_outside_conflict"], rel=1e-12
    )
    assert float(rows[0]["max_abs_torque"]) == 0.0
    assert int(rows[0]["violation_count"]) == sum(m["violation_count"] for m in expected)
    # A ratio of two timings: only that it was measured (speed is for the benchmark scripts).
    assert np.isfinite(float(rows[0]["filter_cost_ratio"]))
    assert float(rows[0]["filter_cost_ratio"]) > 0
    md = (tmp_path / "comparison.md").read_text()
    run = json.loads((tmp_path / "run.json").read_text())
    assert "| zero | none | paper | 0 |" in md
    assert "| zero | none | paper | 0 |" in run["tables"]["main"]
    assert run["provenance"]["command"].startswith("panda-ilc compare --agents zero")
    files = sorted(p.stat().st_mtime_ns for p in (tmp_path / "cells").glob("*.json"))
    assert main(args) == 0  # the stored cell is reused, not rewritten
    assert sorted(p.stat().st_mtime_ns for p in (tmp_path / "cells").glob("*.json")) == files


def test_cell_reports_exactly_the_env_metrics_for_every_iteration(tmp_path: Path) -> None:
    configs = cell.build_configs(["zero"], ["none"], ["two_sided"], [3], 3, duration=0.2)
    (out,) = run_sweep(cell.run_cell, configs, tmp_path, show_progress=False).outcomes
    assert out.status == "ok"
    expected = _zero_run_metrics("two_sided", 3, 0.2)
    for got, want in zip(out.result["iterations"], expected, strict=True):
        for key in panda_ilc_env.METRIC_KEYS:
            assert got[key] == pytest.approx(want[key], rel=1e-12, abs=0.0)
    for timing in out.result["timing"]:
        for key in ("bare_step_us", "filtered_step_us", "act_us", "cycle_us"):
            assert np.isfinite(timing[key]) and timing[key] > 0, key


def test_trajectory_cells_store_the_last_iteration_arrays(tmp_path: Path) -> None:
    configs = cell.build_configs(
        ["zero"], ["none"], ["paper"], [0], 1, duration=0.1, trajectory=True
    )
    (out,) = run_sweep(
        cell.run_cell, configs, tmp_path, need_arrays=True, show_progress=False
    ).outcomes
    arrays = out.result["_arrays"]
    assert arrays["output"].shape == (101, 1) and arrays["input"].shape == (100, 1)
    assert arrays["act_ns"].shape == arrays["bare_step_ns"].shape == (100,)
    # Not a speed claim: the outer timer encloses the inner one by construction (the shim is
    # inside the step), so this holds for every sample whatever the load.
    assert (arrays["step_ns"] >= arrays["bare_step_ns"]).all()
    assert (arrays["bare_step_ns"] > 0).all()


def test_summary_counts_iterations_to_target_and_aggregates_over_iterations() -> None:
    per_iter = [
        {
            "rmse_outside_conflict": 3e-3,
            "rmse": 4e-3,
            "violation_count": 2,
            "max_violation": 1e-4,
            "max_abs_torque": 0.2,
        },
        {
            "rmse_outside_conflict": 9e-4,
            "rmse": 2e-3,
            "violation_count": 0,
            "max_violation": 0.0,
            "max_abs_torque": 0.7,
        },
        {
            "rmse_outside_conflict": 5e-4,
            "rmse": 1e-3,
            "violation_count": 1,
            "max_violation": 3e-5,
            "max_abs_torque": 0.1,
        },
    ]
    timing = [
        {
            "bare_step_us": 10.0,
            "filtered_step_us": 30.0,
            "filter_us": 20.0,
            "filter_p99_us": 40.0,
            "cycle_us": 25.0,
        }
    ] * 3
    s = cell.summarise_cell(per_iter, timing)
    assert s["iterations_to_target"] == 2
    assert s["violation_count"] == 3 and s["max_violation"] == 1e-4
    assert s["max_abs_torque"] == 0.7 and s["final_rmse_outside_conflict"] == 5e-4
    assert s["filter_cost_ratio"] == pytest.approx(3.0)
    never = cell.summarise_cell(per_iter[:1], timing[:1])
    assert never["iterations_to_target"] is None
    left = cell.summarise_cell([per_iter[1], per_iter[0]], timing[:2])
    assert left["iterations_to_target"] is None  # touched the target, then left it
    # The maxima are over the iterations (the largest is the middle or the last one here), not
    # a copy of the first or the last iteration's value.
    assert left["max_violation"] == 1e-4 and left["violation_count"] == 2
    assert left["max_abs_torque"] == 0.7 and never["max_abs_torque"] == 0.2
    assert "never" in comparison.markdown_table(
        [{**never, "agent": "a", "filter": "f", "scenario": "s", "seed": 0}]
    )


def test_unavailable_component_is_skipped_with_its_reason(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def probe() -> None:
        raise ImportError("No module named 'not_built_yet'")

    spec = registry.ComponentSpec("ghost", "a missing agent", lambda env, seed: None, probe)
    monkeypatch.setitem(registry.AGENTS, "ghost", spec)
    ok, why = registry.available(spec)
    assert not ok and "not_built_yet" in why
    configs = cell.build_configs(["ghost", "zero"], ["none"], ["paper"], [0], 1, duration=0.05)
    outcomes = run_sweep(cell.run_cell, configs, tmp_path, show_progress=False).outcomes
    assert [o.status for o in outcomes] == ["unavailable", "ok"]
    assert "ghost" in outcomes[0].message and "not available" in outcomes[0].message
    assert len(list(tmp_path.glob("*.json"))) == 1


def test_unknown_names_fail_with_the_valid_choices(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["compare", "--agents", "nope", "--out", str(tmp_path)]) == 2
    assert "unknown agent 'nope'; valid: zero, pd" in capsys.readouterr().err
    assert main(["compare", "--agents", "zero", "--scenarios", "nope", "--out", str(tmp_path)]) == 2
    assert "unknown scenario 'nope'; valid: " in capsys.readouterr().err


def test_code_fingerprint_is_part_of_the_cell_config() -> None:
    (cfg,) = cell.build_configs(["zero"], ["none"], ["paper"], [0], 1)
    assert cfg["code"] == provenance.code_fingerprint() and len(cfg["code"]) == 12


# The whole --quick grid (about a minute); CI runs the one-cell end-to-end path above.
@pytest.mark.slow
def test_quick_compare_runs_and_resumes(tmp_path: Path, in_tmp_dir: Path) -> None:
    args = ["compare", "--quick", "--out", str(tmp_path), "--no-progress"]
    assert main(args) == 0
    rows: list[dict[str, Any]] = list(
        csv.DictReader((tmp_path / "comparison.csv").read_text().splitlines())
    )
    # (No check of max_abs_torque <= 0.7 here: it is the env's clipped record, inside the box
    # whatever the agents do; the agents' own outputs are checked in tests/test_agents_*.)
    assert rows and {r["agent"] for r in rows} <= set(compare.QUICK["agents"])
    files = sorted(p.stat().st_mtime_ns for p in (tmp_path / "cells").glob("*.json"))
    assert main(args) == 0  # everything reused: no cell file rewritten
    assert sorted(p.stat().st_mtime_ns for p in (tmp_path / "cells").glob("*.json")) == files


def test_filter_bookkeeping_matches_the_applied_and_nominal_torques(tmp_path: Path) -> None:
    ok, why = registry.available(registry.FILTERS["dhi-cbf"])
    if not ok or not registry.available(registry.AGENTS["pd"])[0]:
        pytest.skip(f"needs the DHI-CBF filter and the PD agent: {why}")
    configs = cell.build_configs(
        ["pd"], ["dhi-cbf"], ["conflict_at_start"], [0], 1, duration=0.4, trajectory=True
    )
    (out,) = run_sweep(
        cell.run_cell, configs, tmp_path, need_arrays=True, show_progress=False
    ).outcomes
    assert out.status == "ok", out.message
    (m,) = out.result["iterations"]
    arrays = out.result["_arrays"]
    applied_minus_nominal = np.abs(arrays["input"] - arrays["nominal"]).max()
    assert m["filter_active_steps"] > 0  # the bound sits 1 mrad above the start: it must act
    assert m["filter_max_correction"] == pytest.approx(applied_minus_nominal, abs=1e-9)
    (nofilter,) = cell.build_configs(["pd"], ["none"], ["paper"], [0], 1, duration=0.05)
    plain = cell.run_cell(nofilter)["iterations"][0]
    assert plain["filter_active_steps"] == 0 and plain["filter_max_correction"] == 0.0


@pytest.mark.skipif(importlib.util.find_spec("ray") is not None, reason="ray is installed")
def test_cli_ray_without_ray_is_a_clear_error_not_a_traceback(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["compare", "--agents", "zero", "--filters", "none", "--scenarios", "paper"]
    assert main([*args, "--ray", "--out", str(tmp_path), "--no-progress"]) == 2
    assert "pip install 'panda-ilc[sweep]'" in capsys.readouterr().err
    assert not list(tmp_path.rglob("*.json"))


def test_table_only_with_code_tabulates_cells_of_an_earlier_code_version(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    base = [*_ZERO_CELL, "1", "--duration", "0.05", "--out", str(tmp_path), "--no-progress"]
    old = "0123456789ab"
    (cfg,) = cell.build_configs(["zero"], ["none"], ["paper"], [0], 1, duration=0.05, code=old)
    run_sweep(cell.run_cell, [cfg], tmp_path / "cells", show_progress=False)
    assert main([*base, "--table-only"]) == 0  # current code: that cell is not found
    assert not list(csv.DictReader((tmp_path / "comparison.csv").read_text().splitlines()))
    assert main([*base, "--table-only", "--code", old]) == 0
    (row,) = csv.DictReader((tmp_path / "comparison.csv").read_text().splitlines())
    assert row["agent"] == "zero" and old in (tmp_path / "comparison.md").read_text()
    assert main([*base, "--code", old]) == 2
    assert "--code only goes with --table-only" in capsys.readouterr().err


def test_list_shows_scenarios_and_marks_rl_agents_unavailable_without_sb3(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    rl = [n for n in registry.AGENTS if n.startswith("rl-")]
    assert rl, "the committed checkpoints/ should give rl-* agents"
    # None in sys.modules: find_spec returns None and `import stable_baselines3` fails, as on a
    # core-only install (agents.sb3 itself imports SB3 lazily, so it still imports).
    monkeypatch.setitem(sys.modules, "stable_baselines3", None)
    assert main(["list"]) == 0
    lines = {line.split()[0]: line for line in capsys.readouterr().out.splitlines()[1:]}
    for name in panda_ilc_env.SCENARIOS:
        assert name in lines
    for name in rl:
        assert "not available: needs stable_baselines3" in lines[name]
        assert "'.[rl]'" in lines[name]
    assert lines["mfipc"].endswith("[available]")
    assert lines["dhi-cbf"].endswith("[available]")


def test_rl_agents_are_available_when_sb3_is_importable() -> None:
    if importlib.util.find_spec("stable_baselines3") is None:
        pytest.skip("stable-baselines3 is not installed here")
    rl = [s for n, s in registry.AGENTS.items() if n.startswith("rl-")]
    assert rl and all(registry.available(s) == (True, "") for s in rl)


@pytest.mark.parametrize("filter_name", ["dhi-cbf", "none"])
def test_iteration_timing_gives_the_same_cell_as_step_timing(
    tmp_path: Path, filter_name: str
) -> None:
    # timing="iteration" may run the compiled loop; the cell's numbers must not change
    pytest.importorskip("numba", reason="the compiled loop needs the optional extra [fast]")
    results = {}
    for timing in cell.TIMINGS:
        configs = cell.build_configs(
            ["mfipc"], [filter_name], ["paper"], [0], 2, duration=2.0, trajectory=True,
            timing=timing,
        )  # fmt: skip
        (out,) = run_sweep(
            cell.run_cell, configs, tmp_path / timing, need_arrays=True, show_progress=False
        ).outcomes
        assert out.status == "ok", out
        results[timing] = out.result
    steps, it = results["steps"], results["iteration"]
    assert it["loop"] == "numba", it["loop_reason"]
    for a, b in zip(steps["iterations"], it["iterations"], strict=True):
        assert a == b
    for key in ("nominal", "violation", "input", "output"):
        assert np.array_equal(steps["_arrays"][key], it["_arrays"][key]), key
    assert np.isfinite(it["summary"]["iteration_s"]) and np.isnan(it["summary"]["cycle_us"])
    with pytest.raises(ValueError, match="valid: steps, iteration"):
        cell.build_configs(["mfipc"], ["none"], ["paper"], [0], 1, timing="fast")
