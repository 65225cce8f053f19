"""``panda-ilc demo`` (= ``python -m scripts.demo``): the main job, its table and its figure."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from scripts import demo, plotting
from scripts.cli import main

REPO = Path(__file__).resolve().parent.parent


def _rows(text: str) -> list[list[str]]:
    """The table rows of the demo's output: filter label, iteration, then the columns."""
    out = []
    for line in text.splitlines():
        parts = line.split()
        for label in ("no filter", "DHI-CBF filter"):
            if line.strip().startswith(label) and len(parts) > 2 and parts[2].isdigit():
                out.append([label, *parts[2:]])
    return out


def test_demo_runs_with_and_without_the_filter_into_one_figure(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "fig" / "demo.png"
    assert main(["demo", "--agent", "pd", "--iterations", "2", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    rows = _rows(text)
    assert [(r[0], r[1]) for r in rows] == [
        ("no filter", "0"), ("no filter", "1"), ("DHI-CBF filter", "0"), ("DHI-CBF filter", "1")
    ]  # fmt: skip
    plain = [r for r in rows if r[0] == "no filter"]
    behind = [r for r in rows if r[0] == "DHI-CBF filter"]
    # PD tracks y_d through the paper's bound; behind the filter no true sample is past it
    assert all(int(r[3]) > 100 for r in plain) and all(int(r[3]) == 0 for r in behind)
    assert all(r[3] == r[4] for r in rows)  # no sensor noise: measured = true
    assert all(r[6] == "-" for r in plain) and all(int(r[6]) > 0 for r in behind)
    assert f"figure saved to {out}" in text
    assert out.stat().st_size > 20_000
    # every row of the table, with how it was made, next to the figure
    record = json.loads(out.with_suffix(".json").read_text())
    assert record["command"].startswith("panda-ilc demo") and "commit" in record
    assert [(r["filter"], r["iteration"]) for r in record["rows"]] == [
        ("none", 0), ("none", 1), ("dhi-cbf", 0), ("dhi-cbf", 1)
    ]  # fmt: skip
    assert [str(r["true_violation_count"]) for r in record["rows"]] == [r[3] for r in rows]


def test_python_m_scripts_demo_takes_the_same_arguments(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "d.png"
    args = ["--agent", "pd", "--filter", "dhi-cbf", "--iterations", "1", "--out", str(out)]
    assert demo.main(args) == 0
    rows = _rows(capsys.readouterr().out)
    assert [r[0] for r in rows] == ["DHI-CBF filter"]
    assert out.exists()


def test_demo_without_matplotlib_prints_the_table_and_the_pip_command(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    # A core-only install: None in sys.modules makes `import matplotlib` raise ImportError.
    for name in ("matplotlib", "matplotlib.pyplot"):
        monkeypatch.setitem(sys.modules, name, None)
    out = tmp_path / "demo.png"
    args = ["demo", "--agent", "pd", "--filter", "none", "--iterations", "2", "--out", str(out)]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert [r[1] for r in _rows(text)] == ["0", "1"]
    assert "pip install -e '.[plot]'" in text
    assert not out.exists()


def test_the_main_job_runs_without_torch_sb3_or_tensorboard(tmp_path: Path) -> None:
    """The README's main job installs the core and ``plot`` only: nothing on the demo's path may
    import torch, stable-baselines3 or tensorboard (they are made unimportable here)."""
    out = tmp_path / "demo.png"
    code = textwrap.dedent(
        f"""
        import importlib.abc, sys

        BLOCKED = ("torch", "stable_baselines3", "tensorboard", "tqdm", "rich")

        class Block(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in BLOCKED:
                    raise ImportError(f"{{name}} is blocked: not in a core + plot install")
                return None

        sys.meta_path.insert(0, Block())
        from scripts.cli import main

        status = main(["demo", "--agent", "pd", "--iterations", "1", "--out", {str(out)!r}])
        loaded = sorted({{m.split(".")[0] for m in sys.modules}} & set(BLOCKED))
        print("LOADED", loaded)
        # an rl-* agent needs the rl extra: one line, exit 2
        status_rl = main(["demo", "--agent", "rl-residual_pd_sac_s0", "--iterations", "1"])
        print("STATUS", status, status_rl)
        """
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=600
    )
    assert proc.returncode == 0, proc.stderr
    assert "LOADED []" in proc.stdout
    assert "STATUS 0 2" in proc.stdout
    assert out.stat().st_size > 20_000
    err = proc.stderr.strip().splitlines()
    assert len(err) == 1 and "not available here" in err[0] and ".[rl]" in err[0], err
    assert "Traceback" not in proc.stderr


def _runs(n: int, iterations: int) -> tuple[Any, ...]:
    t = np.arange(101) * 0.01
    ref = np.repeat((0.3 * np.sin(np.pi * t / t[-1]))[:, None], n, axis=1)
    up = np.full_like(ref, 0.2)
    low = np.full_like(ref, -np.inf)
    conflict = ref > up
    hist = [
        {"rmse_outside_conflict": 1e-3 / (i + 1), "true_violation_count": 40 - i,
         "measured_violation_count": 41 - i}
        for i in range(iterations)
    ]  # fmt: skip
    runs = [
        plotting.DemoRun("no filter", hist, ref.copy(), ref > up + 1e-6),
        plotting.DemoRun("DHI-CBF filter", hist, np.minimum(ref, up), np.zeros_like(conflict)),
    ]
    return t, ref, up, low, conflict, runs


@pytest.mark.parametrize("n", [1, 7])
def test_the_figure_has_a_panel_per_joint_and_integer_iteration_ticks(n: int) -> None:
    pytest.importorskip("matplotlib")
    import matplotlib.pyplot as plt

    t, ref, up, low, conflict, runs = _runs(n, iterations=3)
    fig = plotting.demo_figure(t, ref, up, low, conflict, list(range(1, n + 1)), runs)
    try:
        titles = [ax.get_title() for ax in fig.axes]
        assert sum(title.startswith("joint ") for title in titles) == n
        curve = [ax for ax in fig.axes if ax.get_xlabel() == "iteration"]
        assert len(curve) == 2  # error and violations per iteration
        for ax in curve:
            lo, hi = ax.get_xlim()
            ticks = [x for x in ax.get_xticks() if lo <= x <= hi]
            assert ticks and all(float(x).is_integer() for x in ticks), ticks
        # measured differs from true here: both are drawn, each run's
        (viol,) = [ax for ax in curve if "past a bound" in ax.get_title()]
        labels = [line.get_label() for line in viol.get_lines()]
        assert "no filter: measured position" in labels and "no filter: true position" in labels
    finally:
        plt.close(fig)


def test_the_learning_curve_of_reproduce_has_integer_ticks(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    import matplotlib.pyplot as plt

    saved: list[Any] = []
    curves = {"a": [{"rmse": 1e-3, "rmse_outside_conflict": 1e-3, "violation_count": 1}] * 3}
    real_close = plt.close
    try:
        plt.close = lambda fig=None: saved.append(fig)  # keep the figure to look at it
        plotting.plot_learning_curve(tmp_path / "c.png", curves)
    finally:
        plt.close = real_close
    (fig,) = saved
    for ax in fig.axes:
        lo, hi = ax.get_xlim()
        assert all(float(x).is_integer() for x in ax.get_xticks() if lo <= x <= hi)
    plt.close(fig)


def test_the_figure_marks_exactly_the_samples_the_env_counts(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    pytest.importorskip("matplotlib")
    seen: dict[str, Any] = {}

    def capture(path: Path, *args: Any, **kwargs: Any) -> None:
        seen["runs"], seen["caption"] = args[6], kwargs["caption"]

    monkeypatch.setattr(plotting, "plot_demo", capture)
    args = ["demo", "--agent", "pd", "--iterations", "2", "--out", str(tmp_path / "x.png")]
    assert main(args) == 0
    plain, behind = seen["runs"]
    assert plain.label == "no filter" and behind.label == "DHI-CBF filter"
    assert int(plain.past_bound.any(axis=1).sum()) == plain.history[-1]["violation_count"] > 0
    assert not behind.past_bound.any() and behind.history[-1]["true_violation_count"] == 0
    # PD's error rises from iteration 0 to 1 on the paper task (prior gains, then identified):
    # the caption says why, with the identified inertia
    assert plain.history[1]["rmse_outside_conflict"] > plain.history[0]["rmse_outside_conflict"]
    assert "prior inertia" in seen["caption"] and "joint 1 0.6" in seen["caption"]


def test_the_readmes_python_snippets_compile_and_the_first_runs() -> None:
    text = (REPO / "README.md").read_text()
    blocks = [b.split("```", 1)[0] for b in text.split("```python\n")[1:]]
    assert len(blocks) >= 2
    for b in blocks:
        compile(b, "README.md", "exec")
    first = blocks[0].replace("range(50)", "range(2)")
    assert first != blocks[0]  # the snippet still has its 50 iterations to shorten
    scope: dict[str, Any] = {}
    exec(first, scope)
    assert scope["metrics"]["true_violation_count"] == 0  # the filter is in front
