"""The resumable cell runner: atomic per-cell files, resume, distrust of bad files, workers."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from scripts import sweep
from scripts.cell import build_configs, run_cell


class Counter:
    """A cell function that records which cells it ran (in-process runs only)."""

    def __init__(self) -> None:
        self.ran: list[int] = []

    def __call__(self, config: dict[str, Any]) -> dict[str, Any]:
        self.ran.append(config["seed"])
        if config.get("fail"):
            raise RuntimeError("boom")
        if config.get("missing"):
            raise sweep.CellUnavailable("agent x not available: not built yet")
        return {
            "value": config["seed"] * 10,
            sweep.ARRAYS_KEY: {"trace": np.arange(config["seed"] + 3)},
        }


def _configs(n: int = 3) -> list[dict[str, Any]]:
    return [{"agent": "a", "filter": "f", "scenario": "s", "seed": s} for s in range(n)]


def test_rerun_skips_finished_cells_and_recomputes_only_the_deleted_one(tmp_path: Path) -> None:
    fn = Counter()
    first = sweep.run_sweep(fn, _configs(), tmp_path, show_progress=False)
    assert fn.ran == [0, 1, 2] and first.count("ok") == 3
    assert [o.result["value"] for o in first.outcomes] == [0, 10, 20]

    fn.ran.clear()
    again = sweep.run_sweep(fn, _configs(), tmp_path, show_progress=False)
    assert fn.ran == [] and again.count("cached") == 3
    assert [o.result["value"] for o in again.outcomes] == [0, 10, 20]

    json_path, _ = sweep.cell_paths(tmp_path, _configs()[1])
    json_path.unlink()
    third = sweep.run_sweep(fn, _configs(), tmp_path, show_progress=False)
    assert fn.ran == [1]
    assert [o.status for o in third.outcomes] == ["cached", "ok", "cached"]


@pytest.mark.parametrize(
    "damage",
    [
        lambda p: p.write_text(p.read_text()[: len(p.read_text()) // 2]),  # partial write
        lambda p: p.write_bytes(b"\x00garbage"),
        lambda p: p.write_text(json.dumps({**json.loads(p.read_text()), "key": "0" * 16})),
        lambda p: p.write_text(json.dumps({**json.loads(p.read_text()), "config": {"seed": 99}})),
        lambda p: p.write_text("[]"),
    ],
    ids=["truncated", "garbage", "wrong-key", "wrong-config", "not-a-record"],
)
def test_a_damaged_cell_file_is_recomputed_not_trusted(tmp_path: Path, damage: Any) -> None:
    fn = Counter()
    sweep.run_sweep(fn, _configs(), tmp_path, show_progress=False)
    json_path, _ = sweep.cell_paths(tmp_path, _configs()[2])
    damage(json_path)
    fn.ran.clear()
    out = sweep.run_sweep(fn, _configs(), tmp_path, show_progress=False)
    assert fn.ran == [2]
    assert out.outcomes[2].status == "ok" and out.outcomes[2].result["value"] == 20
    assert sweep.load_cell(tmp_path, _configs()[2])["value"] == 20  # repaired on disk


def test_missing_or_partial_arrays_make_the_cell_unfinished_when_arrays_are_needed(
    tmp_path: Path,
) -> None:
    fn = Counter()
    sweep.run_sweep(fn, _configs(), tmp_path, need_arrays=True, show_progress=False)
    _, npz0 = sweep.cell_paths(tmp_path, _configs()[0])
    _, npz1 = sweep.cell_paths(tmp_path, _configs()[1])
    npz0.unlink()
    npz1.write_bytes(npz1.read_bytes()[:20])
    fn.ran.clear()
    out = sweep.run_sweep(fn, _configs(), tmp_path, need_arrays=True, show_progress=False)
    assert sorted(fn.ran) == [0, 1]
    arrays = out.outcomes[1].result[sweep.ARRAYS_KEY]
    np.testing.assert_array_equal(arrays["trace"], np.arange(4))
    cached = sweep.load_cell(tmp_path, _configs()[2], need_arrays=True)
    np.testing.assert_array_equal(cached[sweep.ARRAYS_KEY]["trace"], np.arange(5))


def test_failed_and_unavailable_cells_are_reported_not_stored_and_do_not_stop_the_sweep(
    tmp_path: Path,
) -> None:
    configs = _configs()
    configs[0]["fail"] = True
    configs[1]["missing"] = True
    fn = Counter()
    out = sweep.run_sweep(fn, configs, tmp_path, show_progress=False)
    assert [o.status for o in out.outcomes] == ["error", "unavailable", "ok"]
    assert "RuntimeError: boom" in out.outcomes[0].message
    assert "not available" in out.outcomes[1].message
    assert sweep.load_cell(tmp_path, configs[0]) is None
    assert sweep.load_cell(tmp_path, configs[1]) is None
    fn.ran.clear()
    sweep.run_sweep(fn, configs, tmp_path, show_progress=False)
    assert fn.ran == [0, 1]  # retried next time, the finished one is not


def test_writes_leave_no_temporary_files_and_force_recomputes(tmp_path: Path) -> None:
    fn = Counter()
    sweep.run_sweep(fn, _configs(), tmp_path, show_progress=False)
    names = sorted(p.name for p in tmp_path.iterdir())
    assert len(names) == 6 and not [n for n in names if n.endswith(".tmp")]
    fn.ran.clear()
    sweep.run_sweep(fn, _configs(), tmp_path, force=True, show_progress=False)
    assert fn.ran == [0, 1, 2]


def test_cell_key_depends_on_every_config_value_not_on_key_order() -> None:
    a = {"agent": "pd", "seed": 0, "env": {"x": 1.0}}
    b = {"env": {"x": 1.0}, "seed": 0, "agent": "pd"}
    assert sweep.cell_key(a) == sweep.cell_key(b)
    assert sweep.cell_key(a) != sweep.cell_key({**a, "seed": 1})
    assert sweep.cell_key(a) != sweep.cell_key({**a, "env": {"x": 2.0}})


def test_worker_processes_give_the_same_results_as_one_process(tmp_path: Path) -> None:
    configs = build_configs(["zero"], ["none"], ["paper", "two_sided"], [0], 2, duration=0.05)
    one = sweep.run_sweep(run_cell, configs, tmp_path / "one", show_progress=False)
    two = sweep.run_sweep(run_cell, configs, tmp_path / "two", workers=2, show_progress=False)
    assert [o.status for o in two.outcomes] == ["ok", "ok"]
    for a, b in zip(one.outcomes, two.outcomes, strict=True):
        assert a.config == b.config
        assert a.result["iterations"] == b.result["iterations"]
    assert len(list((tmp_path / "two").glob("*.json"))) == 2


@pytest.mark.skipif(importlib.util.find_spec("ray") is not None, reason="ray is installed")
def test_ray_without_ray_installed_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(sweep.SweepError, match=r"pip install 'panda-ilc\[sweep\]'"):
        sweep.run_sweep(Counter(), _configs(), tmp_path, use_ray=True, show_progress=False)


def test_workers_must_be_positive(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="workers must be >= 1"):
        sweep.run_sweep(Counter(), _configs(), tmp_path, workers=0)


@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="needs the [sweep] extra")
def test_ray_gives_the_same_results_as_one_process(tmp_path: Path) -> None:
    import ray

    configs = build_configs(["zero"], ["none"], ["paper", "two_sided"], [0], 2, duration=0.05)
    one = sweep.run_sweep(run_cell, configs, tmp_path / "one", show_progress=False)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        on_ray = sweep.run_sweep(
            run_cell, configs, tmp_path / "ray", use_ray=True, show_progress=False
        )
    finally:
        ray.shutdown()
    assert [o.status for o in on_ray.outcomes] == ["ok", "ok"]
    for a, b in zip(one.outcomes, on_ray.outcomes, strict=True):
        assert a.result["iterations"] == b.result["iterations"]
    assert sweep.load_cell(tmp_path / "ray", configs[1]) is not None


def test_compute_false_tabulates_stored_cells_and_runs_nothing(tmp_path: Path) -> None:
    fn = Counter()
    sweep.run_sweep(fn, _configs()[:2], tmp_path, show_progress=False)
    fn.ran.clear()
    out = sweep.run_sweep(fn, _configs(), tmp_path, compute=False, show_progress=False)
    assert fn.ran == []
    assert [o.status for o in out.outcomes] == ["cached", "cached", "missing"]
    assert "1 not computed yet" in out.describe()
