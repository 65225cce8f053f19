"""scripts/bench_loop.py on tiny sizes: the result file it writes (what the pages render), the
replays of the same torques, and the numba backend skipped with a reason when numba is absent."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from scripts import bench_loop


def _run(tmp_path: Path, *extra: str) -> dict:
    out = tmp_path / "loop.json"
    code = bench_loop.main(
        ["--iterations", "2", "--duration", "0.3", "--scenarios", "paper", "--out", str(out),
         *extra]
    )  # fmt: skip
    assert code == 0
    return json.loads(out.read_text())


def test_bench_loop_writes_both_backends_with_provenance(tmp_path: Path) -> None:
    pytest.importorskip("numba", reason="the numba backend needs panda-ilc[fast] (numba)")
    data = _run(tmp_path)
    assert [r["backend"] for r in data["results"]] == ["python", "numba", "fused"]
    for r in data["results"]:
        assert r["scenario"] == "paper" and r["n_joints"] == 1
        assert r["steps_per_iteration"] == 300 and len(r["per_iteration"]["loop_s"]) == 2
        # both bare loops replayed the very trajectory the filtered loop produced
        assert r["replay_max_abs_diff_rad"] == 0.0
        assert len(r["per_iteration"]["compiled_bare_s"]) == 2
        assert len(r["per_iteration"]["rollout_s"]) == 2  # MuJoCo's C rollout, the same torques
        assert math.isfinite(r["ratio_to_rollout_median"])
        assert math.isfinite(r["ratio_median"]) and math.isfinite(r["ratio_total"])
        assert math.isfinite(r["ratio_to_compiled_bare_median"])
        # the filter is timed per step only on the Python loop
        fu = r["filter_us_per_step_median"]
        assert (fu is None) == (r["backend"] == "fused") and (fu is None or fu > 0.0)
    prov = data["provenance"]
    assert prov["command"].startswith("python -m scripts.bench_loop --iterations 2")
    assert prov["versions"]["numba"] and prov["versions"]["mujoco"]
    assert data["numba_load_s"] is not None and data["skipped"] == []
    # the result file the pages read: its name, the compiled loop's ratio and verdict, the table
    assert data["schema"] == 1 and data["name"] == "loop"
    fused = data["results"][2]["ratio_median"]
    assert data["summary"] == {"iterations": 2, "numba": prov["versions"]["numba"],
                               "ratio": {"paper": fused}}  # fmt: skip
    assert data["verdicts"]["paper"]["threshold"] == 2.0
    assert data["verdicts"]["paper"]["verdict"] == ("holds" if fused <= 2.0 else "fails")
    table = data["tables"]["main"].splitlines()
    assert table[0].startswith("| loop / bare `mj_step` | one joint (bare ")
    assert [row.split(" | ")[0] for row in table[2:]] == [
        "| Python step, Python loop", "| compiled step, Python loop", "| compiled loop"
    ]  # fmt: skip


def test_bench_loop_without_numba_skips_it_with_the_reason(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(bench_loop, "numba_available", lambda: False)
    data = _run(tmp_path)
    assert [r["backend"] for r in data["results"]] == ["python"]
    reason = "numba is not installed (extra panda-ilc[fast])"
    assert data["skipped"] == [
        {"backend": "numba", "reason": reason},
        {"backend": "fused", "reason": reason},
    ]
