"""scripts/bench_env_step.py on a tiny run: every loop timed against the bare step it replays."""

from __future__ import annotations

import json
from pathlib import Path


def test_bench_env_step_times_each_loop_against_bare_mj_step(tmp_path: Path) -> None:
    from scripts import bench_env_step

    out = tmp_path / "env.json"
    assert bench_env_step.main(["--steps", "200", "--repeats", "2", "--out", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["provenance"]["command"].startswith("python -m scripts.bench_env_step")
    assert data["scenario"] == "paper" and data["n_joints"] == 1
    loops = set(data["ratio_median"])
    names = ("unwrapped", "gym.make", "unwrapped, general path")
    assert loops == {f"env.step ({k})" for k in names}
    assert set(data["median_us"]) == loops | {"bare mj_step"}
    # per step against the same-run bare step: positive whatever the machine's speed
    assert all(r > 0.0 for r in data["ratio_median"].values())
