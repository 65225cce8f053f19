"""scripts/bench_vec_env.py on a tiny run: every vector env and the bare step, with provenance."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from safety_filter.backends import numba_available

pytest.importorskip("stable_baselines3", reason="needs the rl extra")


def test_bench_vec_env_times_every_vector_env(tmp_path: Path) -> None:
    from scripts import bench_vec_env

    out = tmp_path / "vec.json"
    args = ["--scenario", "paper", "--n-envs", "2", "--decisions", "5", "--repeats", "2"]
    args += ["--chains", "filtered", "shipped"]
    assert bench_vec_env.main([*args, "--out", str(out)]) == 0
    data = json.loads(out.read_text())
    cmd = data["provenance"]["command"]
    assert cmd.startswith("python -m scripts.bench_vec_env --scenario paper")
    for chain, scenario in (("filtered", "paper"), ("shipped", "mixed")):
        rows = {r["vec_env"]: r for r in data["results"] if r["chain"] == chain}
        assert list(rows) == ["python", "compiled", "batched", "bare_mj_step"]
        for k in ("python", "compiled", "batched"):
            r = rows[k]
            assert r["n_envs"] == 2 and r["decisions"] == 5 and r["scenario"] == scenario
            # per plant step against the same-run bare step: whatever the machine's speed
            assert r["us_per_plant_step_median"] > 0.0 and r["ratio_to_bare_median"] > 0.0
        # the python rows run no compiled step; the others do when numba is there
        assert rows["python"]["compiled_share_median"] == 0.0
        share = rows["batched"]["compiled_share_median"]
        assert (0.0 < share < 1.0) if numba_available() else share == 0.0


def test_bench_vec_env_refuses_a_block_longer_than_an_iteration(tmp_path: Path) -> None:
    from scripts import bench_vec_env

    with pytest.raises(SystemExit, match="decisions"):
        bench_vec_env.main(
            ["--scenario", "paper", "--n-envs", "1", "--decisions", "600", "--repeats", "1",
             "--out", str(tmp_path / "x.json")]
        )  # fmt: skip
