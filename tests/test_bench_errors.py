"""``panda-ilc compare``: errors fail the cell loudly; only explicit incompatibility skips it."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import agents
from agents import registry
from scripts import cell
from scripts.cli import main
from scripts.sweep import run_sweep

REPO = Path(__file__).resolve().parent.parent


class _Agent(agents.ZeroAgent):
    """Zero torque, except for one injected misbehaviour."""

    def __init__(self, env: Any, *, nan_at: int | None = None, fail_start: bool = False) -> None:
        super().__init__(env)
        self.nan_at, self.fail_start = nan_at, fail_start

    def start_iteration(self, env: Any) -> None:
        """Raises a ValueError when asked to (a bug in the agent)."""
        if self.fail_start:
            raise ValueError("bug in start_iteration")

    def act(self, observation: Any, step: int) -> Any:
        """Zero torque (N·m), NaN at step ``nan_at``."""
        return np.full_like(self._u, np.nan) if step == self.nan_at else self._u


def _register(
    monkeypatch: pytest.MonkeyPatch, table: dict[str, Any], name: str, build: Callable[..., Any]
) -> None:
    monkeypatch.setitem(table, name, registry.ComponentSpec(name, "test", build, lambda: None))


def _one(agent: str, filt: str = "none", scenario: str = "paper", duration: float = 0.05) -> Any:
    return cell.build_configs([agent], [filt], [scenario], [0], 2, duration=duration)


@pytest.mark.parametrize(
    ("agent", "kwargs", "error"),
    [
        ("nan0", {"nan_at": 0}, "InvalidActionError"),  # NaN at the very first step
        ("nan7", {"nan_at": 7}, "InvalidActionError"),
        ("badstart", {"fail_start": True}, "bug in start_iteration"),
    ],
)
def test_errors_while_stepping_fail_the_cell_with_a_traceback(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, agent: str, kwargs: Any, error: str
) -> None:
    _register(monkeypatch, registry.AGENTS, agent, lambda env, seed: _Agent(env, **kwargs))
    (out,) = run_sweep(cell.run_cell, _one(agent), tmp_path, show_progress=False).outcomes
    assert out.status == "error", out.message
    assert error in out.message and error in out.traceback
    assert "run_cell" in out.traceback  # the traceback of the cell, from where it raised
    assert not list(tmp_path.glob("*.json"))  # not stored: retried on the next run


def test_a_filter_rejecting_a_nan_nominal_fails_the_cell(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    if not registry.available(registry.FILTERS["dhi-cbf"])[0]:
        pytest.skip("needs the DHI-CBF filter")
    _register(monkeypatch, registry.AGENTS, "nan0", lambda env, seed: _Agent(env, nan_at=0))
    configs = _one("nan0", "dhi-cbf")
    (out,) = run_sweep(cell.run_cell, configs, tmp_path, show_progress=False).outcomes
    assert out.status == "error", out.message
    assert "InvalidNominalError" in out.message and "InvalidNominalError" in out.traceback


def test_a_build_error_that_is_not_an_incompatibility_fails_the_cell(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def build(env: Any, seed: int) -> Any:
        raise ValueError("bad gain")  # a bug, not "this component cannot serve this env"

    _register(monkeypatch, registry.AGENTS, "broken", build)
    (out,) = run_sweep(cell.run_cell, _one("broken"), tmp_path, show_progress=False).outcomes
    assert out.status == "error" and "bad gain" in out.traceback


def test_explicit_incompatibility_at_build_time_is_not_available(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def build(env: Any, seed: int) -> Any:
        raise cell.ComponentIncompatible("trained for 1 joint, this env has 2")

    _register(monkeypatch, registry.AGENTS, "other-joints", build)
    configs = _one("other-joints", scenario="multi_joint")
    (out,) = run_sweep(cell.run_cell, configs, tmp_path, show_progress=False).outcomes
    assert out.status == "unavailable"
    assert "trained for 1 joint" in out.message and "multi_joint" in out.message


def test_a_checkpoint_for_another_joint_count_is_not_available(tmp_path: Path) -> None:
    names = [n for n in registry.AGENTS if n.startswith("rl-")]
    if not names or not registry.available(registry.AGENTS[names[0]])[0]:
        pytest.skip("needs an SB3 checkpoint and stable-baselines3")
    configs = _one(names[0], scenario="multi_joint")  # the checkpoints control joint 1 only
    (out,) = run_sweep(cell.run_cell, configs, tmp_path, show_progress=False).outcomes
    assert out.status == "unavailable", out.message
    assert "joint" in out.message


def test_cli_reports_failed_cells_and_exits_non_zero(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    _register(monkeypatch, registry.AGENTS, "nan0", lambda env, seed: _Agent(env, nan_at=0))
    args = ["compare", "--agents", "nan0", "zero", "--filters", "none", "--scenarios", "paper"]
    args += ["--iterations", "1", "--duration", "0.05", "--out", str(tmp_path / "o")]
    status = main([*args, "--no-progress"])
    assert status == 1
    printed = capsys.readouterr().out
    assert "FAILED: nan0/none/paper/s0: InvalidActionError" in printed
    assert "Traceback" in printed and "1 failed" in printed
    md = (tmp_path / "o" / "comparison.md").read_text()
    assert "| zero | none | paper | 0 |" in md and "nan0" in md and "FAILED" in md
    (err,) = json.loads((tmp_path / "o" / "run.json").read_text())["errors"]
    assert err["agent"] == "nan0" and "InvalidActionError" in err["traceback"]


class _ConstantCorrection(gym.Wrapper[Any, Any, Any, Any]):
    """Applies nominal - c and reports |correction| = c per joint, like the safety filters."""

    def __init__(self, env: Any, c: Any) -> None:
        super().__init__(env)
        self.c = np.asarray(c, dtype=np.float64)

    def step(self, action: Any) -> Any:
        """One env step with the constant correction."""
        obs, r, term, trunc, info = self.env.step(np.asarray(action) - self.c)
        info["safety_filter"] = {
            "correction": -self.c,
            "active": np.ones_like(self.c, dtype=bool),
            "fallback": np.zeros_like(self.c, dtype=bool),
        }
        return obs, r, term, trunc, info


def test_outside_conflict_is_per_sample_and_joint_like_the_env(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    c = np.array([1e-3, 2e-3])
    _register(monkeypatch, registry.FILTERS, "const", lambda env, seed: _ConstantCorrection(env, c))
    # multi_joint up to 3.5 s: joint 4 is in conflict from 3.334 s, joint 1 not yet.
    (cfg,) = cell.build_configs(
        ["zero"], ["const"], ["multi_joint"], [0], 1, duration=3.5, trajectory=True
    )
    (out,) = run_sweep(
        cell.run_cell, [cfg], tmp_path, need_arrays=True, show_progress=False
    ).outcomes
    assert out.status == "ok", out.message
    conflict = out.result["_arrays"]["conflict"][1:]
    assert conflict[:, 1].any() and not conflict[:, 0].any()
    outside = ~conflict
    expected = float((outside * c).sum() / outside.sum())  # mean over (sample, joint) entries
    per_sample = float(c.max())  # what a per-sample "outside" with max over joints gave
    (m,) = out.result["iterations"]
    assert m["filter_mean_correction_outside_conflict"] == pytest.approx(expected, rel=1e-12)
    assert expected != pytest.approx(per_sample)
    assert m["filter_max_correction"] == pytest.approx(c.max())
