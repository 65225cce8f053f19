"""scripts/task_space_run.py: agents behind the wired task-space filter, a small run."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from scripts import task_space_run


def test_a_small_run_writes_its_result_and_figure(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    out, fig = tmp_path / "wired.json", tmp_path / "wired.png"
    code = task_space_run.main(
        ["--scenarios", "wall", "--agents", "pd", "--variants", "data", "none",
         "--iterations", "1", "--duration", "0.3", "--out", str(out), "--figure", str(fig)]
    )  # fmt: skip
    assert code == 0 and fig.stat().st_size > 0
    doc = json.loads(out.read_text())
    assert doc["provenance"]["command"].startswith("python -m scripts.task_space_run")
    runs = doc["runs"]
    assert [r["variant"] for r in runs] == ["data", "none"]
    it = runs[0]["iterations"][0]
    # 0.3 s from rest: the tool is still 0.2 m from the wall, nothing past
    assert it["past_1e-4_m"] == 0 and 0.15 < -it["worst_m"] < 0.26
    assert len(it["phi"]) == 30
    assert doc["name"] == "task_space_wired"
    assert doc["summary"]["data_samples_past"] == 0 and doc["summary"]["data_iterations"] == 1
    assert doc["summary"]["none_max_excursion_m"] == pytest.approx(it["worst_m"], abs=0.01)
