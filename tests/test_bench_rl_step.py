"""scripts/bench_rl_step.py on a tiny run: both decision-rate paths and the batched vector env,
shares in (0, 1]."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

pytest.importorskip("stable_baselines3", reason="needs the rl extra")
pytest.importorskip("numba", reason="the compiled decision rate needs the fast extra")


def test_bench_rl_step_times_both_paths_with_provenance(tmp_path: Path) -> None:
    from scripts import bench_rl_step

    out = tmp_path / "share.json"
    args = ["--algo", "ppo", "--n-envs", "1", "--timesteps", "64", "--repeat", "5"]
    args += ["--chains", "shipped"]
    assert bench_rl_step.main([*args, "--out", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["provenance"]["command"].startswith("python -m scripts.bench_rl_step --algo ppo")
    rows = data["results"]
    assert [(r["decision_rate"], r["vec_env"]) for r in rows] == [
        ("python", "dummy"),
        ("compiled", "dummy"),
        ("compiled", "batched"),
    ]
    for r in rows:
        # the env's steps are part of learn: a share, whatever the machine's speed
        assert 0.0 < r["env_share"] <= 1.0 and r["env_step_calls"] >= 64
