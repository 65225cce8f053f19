"""scripts/bench_paths.py on tiny sizes: every cheap row runs and lands in the result file with
its goal; the C rollout replays the very trajectory the loop produced. (The cold-start,
no-cache and grid rows run whole processes and grids: their mechanisms are tested in
tests/test_fastpath.py and tests/test_grid_time.py.)"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from scripts import bench_paths

pytest.importorskip("numba", reason="the compiled paths need panda-ilc[fast] (numba)")


def test_bench_paths_writes_every_cheap_row_with_its_goal(tmp_path: Path) -> None:
    pytest.importorskip("stable_baselines3", reason="the policy row needs the extra [rl]")
    out = tmp_path / "paths.json"
    code = bench_paths.main(
        ["--rows", "loop", "breakdown", "filter_step", "comparators", "policy", "vec_env",
         "--iterations", "2", "--duration", "0.3", "--cell-iterations", "1",
         "--comparators", "dhi-cbf", "il-cbf", "--checkpoints", "td3_raw",
         "--decisions", "20", "--vec-steps", "20", "--vec-rounds", "2", "--num-envs", "4",
         "--clock", "cpu", "--out", str(out)]
    )  # fmt: skip
    assert code == 0
    data = json.loads(out.read_text())
    assert data["provenance"]["command"].startswith("python -m scripts.bench_paths --rows loop")
    assert data["provenance"]["versions"]["mujoco"] and data["provenance"]["versions"]["numba"]
    loops = data["rows"]["loop"]
    assert [r["n_joints"] for r in loops] == [1, 7]
    for r in loops:
        assert r["loop"] == "numba", r["loop_reason"]
        assert r["replay_max_abs_diff_rad"] == 0.0  # the floor replayed the same trajectory
        assert math.isfinite(r["ratio_median"]) and r["ratio_median"] > 0
        assert len(r["per_iteration"]["loop_s"]) == 2
    br = data["rows"]["breakdown"]
    assert br["kernel_timed"] and br["kernel_calls_median"] >= 1
    assert br["ms_median"]["total"] >= br["ms_median"]["kernel"] > 0
    fs = data["rows"]["filter_step"]
    assert fs["filter_backend"] == "numba" and fs["steps"] == 300
    cells = data["rows"]["comparators"]["cells"]
    assert cells["dhi-cbf"]["ratio_to_default"] == 1.0 and cells["il-cbf"]["available"]
    pol = data["rows"]["policy"]["checkpoints"]["td3_raw"]
    assert pol["forward"] == "numpy" and pol["decision_us_numpy"] > 0
    vec = data["rows"]["vec_env"]["4"]
    assert vec["num_envs"] == 4 and vec["filtered"]["native_ratio"] > 0
    assert data["settings"]["clock"] == "cpu"
    whats = [g["what"] for g in data["goals"]]
    assert any("C rollout, seven_joints" in w for w in whats)
    assert any("make_vec" in w for w in whats) and any("RL iteration" in w for w in whats)
    for g in data["goals"]:
        assert g["met"] in (True, False)
