"""When the compiled steps run (safety_filter.fastpath): no writable cache is the Python path with
one line; a read-only package caches in the user cache directory; a cold cache compiles in the
background while the Python path runs, and a filter built meanwhile takes the compiled step at an
iteration start, with the same numbers as the Python path throughout.

The processes run a copy of the package made read-only (permission bits, or, for root, whom they
do not stop, a read-only bind mount in a private mount namespace:
:func:`scripts.bench_paths.read_only_run`)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from safety_filter import ConfigurationError, DHICBFFilter, SafetyFilterWarning, fastpath
from safety_filter import core as core_module
from safety_filter.errors import CompilationWarning
from safety_filter.testing import JointPlant, SensorModel
from scripts.bench_paths import read_only_run

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("safety_filter", "agents", "panda_ilc_env")

numba = pytest.importorskip(
    "numba", reason="the compiled steps need the optional extra panda-ilc[fast] (numba)"
)


def _copy_package(dest: Path) -> Path:
    for pkg in PACKAGES:
        shutil.copytree(ROOT / pkg, dest / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    return dest


def _env(pkg: Path, home: Path) -> dict[str, str]:
    drop = ("NUMBA_CACHE_DIR", "XDG_CACHE_HOME", "PANDA_ILC_COMPILE", "PYTHONPATH")
    env = {k: v for k, v in os.environ.items() if k not in drop}
    env.update(HOME=str(home), PYTHONPATH=str(pkg), MUJOCO_GL="egl")
    return env


SCRIPT = """
import json, sys, time
import gymnasium as gym
import safety_filter, panda_ilc_env
from safety_filter import DHICBFSafetyFilter, fastpath
from safety_filter.cache import cache_root
from agents import MFIPCAgent, run_iteration
from agents.loop import loop_backend
out = {"package": safety_filter.__file__, "cache": cache_root()}
env = DHICBFSafetyFilter(gym.make("PandaILC-v0", duration=%(duration)s))
agent = MFIPCAgent(env)
out["filters"], out["loops"], out["rmse"] = [], [], []
t0 = time.monotonic()
for it in range(%(iterations)d):
    out["loops"].append(loop_backend(env, agent).backend)
    m = run_iteration(env, agent, seed=0 if it == 0 else None)
    out["filters"].append(env.filter_backend)
    out["rmse"].append(m["rmse"])
    if %(until_compiled)s and (env.filter_backend == "numba" and it >= 2
                               or time.monotonic() - t0 > 400):
        break
out["status"] = fastpath.status()
if env.filter_backend == "numba":
    from safety_filter.compilation import compiled
    from safety_filter.step import filter_step_arrays
    from agents.loop_kernel import run_steps
    out["cache_misses"] = sum(
        sum(compiled(f).stats.cache_misses.values()) for f in (filter_step_arrays, run_steps)
    )
print("RESULT " + json.dumps(out))
"""


def _script(iterations: int, until_compiled: bool = False, duration: float = 0.3) -> str:
    return SCRIPT % {
        "iterations": iterations,
        "until_compiled": until_compiled,
        "duration": duration,
    }


def _run(code: str, env: dict[str, str], read_only: list[Path]) -> Any:
    proc = read_only_run([sys.executable, "-c", code], env, read_only, read_only[0].parent, 600)
    if proc is None:
        pytest.skip("no way to make a read-only directory here")
    return proc


def _result(proc: Any) -> dict[str, Any]:
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = [x for x in proc.stdout.splitlines() if x.startswith("RESULT ")]
    assert line, proc.stdout[-2000:] + proc.stderr[-2000:]
    return json.loads(line[-1][len("RESULT ") :])


def test_no_writable_cache_runs_the_python_path_and_says_so_once(tmp_path):
    """Read-only package, read-only home, no NUMBA_CACHE_DIR: the filter and the loop run the
    Python path, and one line says why and what to set."""
    pkg = _copy_package(tmp_path / "pkg")
    home = tmp_path / "home"
    home.mkdir()
    proc = _run(_script(2), _env(pkg, home), [pkg, home])
    out = _result(proc)
    assert out["package"].startswith(str(pkg))  # the read-only copy ran
    assert out["cache"] is None
    assert out["filters"] == ["python", "python"] and out["loops"] == ["python", "python"]
    assert "Traceback" not in proc.stderr
    said = [x for x in proc.stderr.splitlines() if "no writable cache" in x]
    assert len(said) == 1, proc.stderr
    assert "NUMBA_CACHE_DIR" in said[0] and "the Python path runs" in said[0]
    assert not any(home.iterdir())  # nothing written


def test_explicit_numba_without_a_cache_compiles_in_memory_and_says_so(monkeypatch):
    monkeypatch.setattr(fastpath, "_dir", lambda: None)
    monkeypatch.setattr(fastpath, "_warned", set())
    monkeypatch.delenv("PANDA_ILC_WARMING", raising=False)
    with pytest.warns(CompilationWarning, match="in memory for this process"):
        assert fastpath.gate(explicit=True).ok
    with pytest.warns(CompilationWarning, match="the Python path runs"):
        ready = fastpath.gate(explicit=False)
    assert not ready.ok and ready.lasting and not ready.broken
    with pytest.raises(ConfigurationError, match="nothing to compile ahead of time"):
        fastpath.compile_now()


def test_a_read_only_package_compiles_in_the_background_into_the_user_cache(tmp_path):
    """Read-only package, writable home, the default mode: the first filtered iteration runs
    the Python path at once (one line says the compilation runs in the background, and where);
    the same filter takes the compiled step at an iteration start once the cache is ready, and
    a fresh process then loads everything from ~/.cache/panda-ilc/numba without compiling; the
    two paths give the same iterations, bit for bit."""
    pkg = _copy_package(tmp_path / "pkg")
    home = tmp_path / "home"
    home.mkdir()
    env = _env(pkg, home)
    first = _run(_script(10**6, until_compiled=True), env, [pkg])
    out = _result(first)
    user_dir = home / ".cache" / "panda-ilc" / "numba"
    assert out["cache"] == str(user_dir)
    assert out["filters"][0] == "python" and out["loops"][0] == "python"
    assert out["filters"][-1] == "numba", (out, first.stderr[-2000:])
    switched = out["filters"].index("numba")
    assert set(out["filters"][switched:]) == {"numba"}  # it does not switch back
    said = [x for x in first.stderr.splitlines() if "compiling the fast path" in x]
    assert len(said) == 1 and "background" in said[0] and str(user_dir) in said[0], first.stderr
    assert "Traceback" not in first.stderr
    assert list(user_dir.rglob("*.nbi")) and list(user_dir.glob("panda-ilc-compiled-*.json"))
    assert not list(pkg.rglob("*.nbi"))
    # a fresh process: compiled from the start, nothing compiled again, nothing said
    second = _run(_script(3), env, [pkg])
    out2 = _result(second)
    assert out2["filters"] == ["numba"] * 3 and out2["loops"] == ["numba"] * 3
    assert out2["cache_misses"] == 0
    assert "compiling" not in second.stderr, second.stderr
    assert out2["rmse"] == out["rmse"][:3]  # the Python path's iterations, bit for bit


def test_an_unknown_compile_mode_is_a_configuration_error(monkeypatch):
    monkeypatch.setenv(fastpath.ENV_VAR, "sometimes")
    with pytest.raises(ConfigurationError, match="valid: background, inline, off"):
        fastpath.compile_mode()
    monkeypatch.delenv("PANDA_ILC_WARMING", raising=False)
    with pytest.raises(ConfigurationError, match="PANDA_ILC_COMPILE"):
        DHICBFFilter(1, 1e-3, -1.0, 1.0)


def test_mode_off_keeps_auto_on_python(monkeypatch):
    monkeypatch.setenv(fastpath.ENV_VAR, "off")
    monkeypatch.delenv("PANDA_ILC_WARMING", raising=False)
    ready = fastpath.gate()
    assert not ready.ok and ready.lasting and not ready.broken and "off" in str(ready.reason)
    assert DHICBFFilter(1, 1e-3, -1.0, 1.0).backend == "python"


def _plant(seed: int) -> JointPlant:
    return JointPlant(
        np.array([1.3, 0.6]),
        damping=np.array([0.05, 0.1]),
        friction=np.array([0.05, 0.0]),
        delay=1,
        sensor=SensorModel(2e-5, 1e-6, "difference", velocity_noise=2e-4),  # type: ignore[arg-type]
        seed=seed,
    )


def _records(f: DHICBFFilter, iterations: int, steps: int) -> tuple[list[Any], list[str]]:
    """Run ``f`` on a two-joint plant pushed at the bounds; every record and the backend of
    every iteration."""
    plant = _plant(3)
    records, backends = [], []
    for _ in range(iterations):
        plant.reset(np.zeros(2))
        y, v = plant.measure()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", SafetyFilterWarning)
            f.start_iteration(0.4, -0.4, position=y, velocity=v)
        backends.append(f.backend)
        for k in range(steps):
            nominal = 3.0 * np.sin(np.array([2.0, 3.0]) * k * 1e-3 * np.pi)
            u, rec = f.filter(k, nominal, y, v)
            records.append(rec)
            plant.step(u)
            y, v = plant.measure()
        f.observe_next(y)
        f.end_iteration()
    return records, backends


def test_a_filter_built_while_compiling_switches_at_an_iteration_start_with_the_same_numbers(
    monkeypatch,
):
    """The Python filter that the background compilation left behind takes the compiled step
    at the iteration start after the steps are ready: every record equals the Python path's
    throughout, bit for bit, refits included."""
    ref, ref_backends = _records(DHICBFFilter(2, 1e-3, -5.0, 5.0, backend="python"), 4, 1500)
    assert set(ref_backends) == {"python"}
    states = iter(["pending", "pending", "ready"])
    monkeypatch.setattr(core_module, "resolve_backend", lambda *a: "python")
    monkeypatch.setattr(core_module, "awaits_compiled", lambda *a: True)
    monkeypatch.setattr(core_module, "compiled_state", lambda: next(states))
    f = DHICBFFilter(2, 1e-3, -5.0, 5.0)
    got, backends = _records(f, 4, 1500)
    assert backends == ["python", "python", "numba", "numba"]
    assert any(np.any(r.active) for r in ref)  # the bounds are met: the rows matter
    for field in ("applied", "correction", "gammas"):
        a = np.stack([getattr(r, field) for r in ref])
        b = np.stack([getattr(r, field) for r in got])
        np.testing.assert_array_equal(b, a, err_msg=field)
    assert [r.status for r in ref] == [r.status for r in got]


def test_a_filter_whose_compilation_failed_stays_on_python_and_stops_asking(monkeypatch):
    asked = []
    monkeypatch.setattr(core_module, "resolve_backend", lambda *a: "python")
    monkeypatch.setattr(core_module, "awaits_compiled", lambda *a: True)
    monkeypatch.setattr(core_module, "compiled_state", lambda: asked.append(1) or "never")
    f = DHICBFFilter(1, 1e-3, -1.0, 1.0)
    for _ in range(3):
        f.start_iteration(1.0, -1.0)
        f.filter(0, np.zeros(1), np.zeros(1), np.zeros(1))
        f.end_iteration()
    assert f.backend == "python" and len(asked) == 1


def test_a_background_compilation_that_dies_is_reported_not_awaited(tmp_path, monkeypatch):
    """The background process ends without a cache (killed, crashed) and nobody else compiles:
    "auto" stops waiting for it and says why, with the log's path."""
    monkeypatch.setattr(fastpath, "_dir", lambda: tmp_path)
    monkeypatch.setenv(fastpath.ENV_VAR, "background")
    monkeypatch.delenv("PANDA_ILC_WARMING", raising=False)
    dead = subprocess.Popen([sys.executable, "-c", "raise SystemExit(3)"])
    dead.wait()
    monkeypatch.setattr(fastpath, "_background", dead)  # as if this process had spawned it
    monkeypatch.setattr(fastpath, "_warned", {"background"})
    ready = fastpath.gate()
    assert not ready.ok and ready.lasting and ready.broken
    assert "exited (3)" in str(ready.reason) and "panda-ilc-compile.log" in str(ready.reason)


def test_a_failure_kept_for_this_source_is_lasting_and_names_its_file(tmp_path, monkeypatch):
    monkeypatch.setattr(fastpath, "_dir", lambda: tmp_path)
    monkeypatch.delenv("PANDA_ILC_WARMING", raising=False)
    (tmp_path / f"panda-ilc-failed-{fastpath._key()}.txt").write_text("TypingError: boom\n")
    ready = fastpath.gate()
    assert not ready.ok and ready.lasting and ready.broken
    assert "TypingError: boom" in str(ready.reason) and "delete it" in str(ready.reason)
    assert fastpath.status() == "failed"
