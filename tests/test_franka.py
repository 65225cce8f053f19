"""PandaILCFranka-v0 through franky against franky-sim on 127.0.0.1 (and its bad-input errors).

Every connection made here is to 127.0.0.1, served by franky-sim in this process. franky-sim
binds one fixed port there, so simulators are serialised across processes by a file lock.
"""

from __future__ import annotations

import fcntl
import importlib.util
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import panda_ilc_env
from panda_ilc_env import (
    FRANKA_ENV_ID,
    METRIC_KEYS,
    InvalidActionError,
    InvalidOptionError,
    IterationEndedError,
    PandaILCEnv,
    RobotError,
)

HAVE_ROBOT = all(importlib.util.find_spec(m) is not None for m in ("franky", "franky_sim"))
needs_robot = pytest.mark.skipif(
    not HAVE_ROBOT,
    reason="franky-control and franky-sim are not installed (pip install -e '.[robot]')",
)

LOOPBACK = "127.0.0.1"
SHORT = 0.3  # s: 300 cycles per iteration
BOX = 3.0  # N·m: above franky-sim's 1.137 N·m friction


@pytest.fixture
def sim() -> Iterator[Any]:
    """franky-sim's FR3 on 127.0.0.1 for one test (machine-wide lock on its port)."""
    from panda_ilc_env.franka_sim import FrankaSimulator

    lock_path = Path(tempfile.gettempdir()) / "panda_ilc_franky_sim_127.0.0.1.lock"
    with open(lock_path, "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        simulator = FrankaSimulator(host=LOOPBACK)
        simulator.start()
        try:
            yield simulator
        finally:
            simulator.stop()
            fcntl.flock(lock, fcntl.LOCK_UN)


def _make(**kwargs: Any) -> Any:
    kwargs.setdefault("duration", SHORT)
    kwargs.setdefault("torque_limit", BOX)
    kwargs.setdefault("relative_dynamics_factor", 0.5)
    return gym.make(FRANKA_ENV_ID, host=LOOPBACK, **kwargs)


# ---------------------------------------------------------------------------- no robot needed
def test_registered_and_importable_without_franky() -> None:
    code = (
        "import sys; sys.modules['franky'] = None; sys.modules['franky_sim'] = None\n"
        "import gymnasium as gym, panda_ilc_env\n"
        "assert 'PandaILCFranka-v0' in gym.registry\n"
        "try:\n"
        "    gym.make('PandaILCFranka-v0')\n"
        "except panda_ilc_env.RobotUnavailableError as exc:\n"
        "    print('unavailable:', exc)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True
    ).stdout
    assert "unavailable:" in out and "panda-ilc[robot]" in out


@pytest.mark.parametrize(
    "kwargs",
    [
        {"measurement_noise": 1e-3},
        {"disturbance": 0.1},
        {"payload_mass": 0.5},
        {"initial_state_noise": 1e-3},
        {"render_mode": "rgb_array"},
        {"realtime": "sometimes"},
        {"relative_dynamics_factor": 0.0},
        {"relative_dynamics_factor": 1.5},
        {"rest_cycles": 0},
        {"max_delta_tau": -1.0},
        {"signal_timeout": float("nan")},
        {"cutoff_frequency": 0.0},
        {"hold_stiffness": [1.0] * 6},
        {"host": ""},
    ],
)
def test_bad_options_raise_before_connecting(kwargs: dict[str, Any]) -> None:
    # Each is rejected before any connection (the host here would be 127.0.0.1 anyway).
    from panda_ilc_env.franka import PandaILCFrankaEnv

    kwargs.setdefault("host", LOOPBACK)
    with pytest.raises(InvalidOptionError):
        PandaILCFrankaEnv(**kwargs)


def test_simulator_refuses_a_non_loopback_address_and_a_bad_pose() -> None:
    from panda_ilc_env.franka_sim import FrankaSimulator

    with pytest.raises(InvalidOptionError, match="loopback"):
        FrankaSimulator(host="192.0.2.1")  # never bound: rejected in the constructor
    with pytest.raises(InvalidOptionError, match="loopback"):
        FrankaSimulator(host="localhost-but-not-an-ip")
    with pytest.raises(InvalidOptionError, match="7 finite"):
        FrankaSimulator(initial_qpos=[0.0] * 6)


def test_cli_robot_host_needs_ip_and_the_users_bound(capsys: pytest.CaptureFixture[str]) -> None:
    from scripts.cli import main

    assert (
        main(["robot", "--host", "not-an-ip", "--torque-limit", "1", "--upper-bound", "0.1"]) == 2
    )
    assert main(["robot", "--host", LOOPBACK]) == 2
    assert "--torque-limit" in capsys.readouterr().err


def test_cli_robot_host_asks_and_stops_when_not_confirmed(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    from scripts.cli import main

    monkeypatch.setattr("builtins.input", lambda prompt="": "no")
    argv = ["robot", "--host", LOOPBACK, "--torque-limit", "1", "--upper-bound", "0.1"]
    assert main([*argv, "--out", str(tmp_path)]) == 1
    out = capsys.readouterr().out
    assert "real robot" in out and "nothing was moved" in out
    assert not (tmp_path / "robot.json").exists()


# ---------------------------------------------------------------------------- franky-sim
@needs_robot
def test_two_filtered_iterations_through_franky(sim: Any) -> None:
    from agents import MFIPCAgent, run_iteration
    from safety_filter import DHICBFSafetyFilter

    env = DHICBFSafetyFilter(_make())
    base = env.unwrapped
    obs, info = env.reset(seed=0)
    # The same observation as PandaILC-v0 for the same task: identical task part and layout.
    twin = PandaILCEnv(duration=SHORT, torque_limit=BOX)
    twin_obs, _ = twin.reset(seed=0)
    assert base.observation_layout == twin.observation_layout
    np.testing.assert_array_equal(obs[2:], twin_obs[2:])
    # "At rest": within the position tolerance of the start pose and under the velocity one.
    assert info["start_error"] <= base.rest_position_tolerance
    assert abs(obs[base.observation_layout["qd"]][0]) <= base.rest_velocity_tolerance
    assert info["rest_wait"] >= base.rest_cycles * base.dt - 1e-9
    agent = MFIPCAgent(env)
    for i in range(2):
        sim.clear_record()
        metrics = run_iteration(env, agent)
        assert set(metrics) == set(METRIC_KEYS)
        traj = base.trajectory()
        rt = traj["robot_time"]
        assert len(rt) == base.horizon + 1 and base.robot_error is None
        # The counts in info are the robot clock's: every gap beyond one cycle is missed.
        steps = np.round(np.diff(rt[1:]) * 1e3).astype(int)
        assert steps.min() >= 1
        assert int((steps - 1).sum()) == base._missed
        assert int((steps > 1).sum()) == base._late
        # The true positions recorded from franky-sim's MuJoCo data at the same robot times
        # are the positions the env returned (the true-position check is aligned in time).
        t, q = sim.true_positions()
        j = base.joint_ids[0] - 1
        idx = np.searchsorted(t, rt[1:] - 1e-9)
        np.testing.assert_allclose(q[idx, j], traj["output"][1:, 0], atol=1e-6)
        assert base.memory.last().iteration == i
    assert len(base.memory) == 2
    env.close()


@needs_robot
def test_bad_action_is_rejected_before_the_robot(sim: Any) -> None:
    env = _make()
    env.reset(seed=0)
    with pytest.raises(InvalidActionError):
        env.step(np.array([np.nan]))
    with pytest.raises(InvalidActionError):
        env.step(np.zeros(3))
    assert env.unwrapped.step_index == 0
    _obs, _, _, truncated, info = env.step(np.zeros(1))
    assert not truncated and info["step"] == 1
    env.close()


@needs_robot
def test_watchdog_timeout_mid_iteration_ends_it_with_the_error(sim: Any) -> None:
    env = _make()
    base = env.unwrapped
    env.reset(seed=0)
    for _k in range(100):
        _, _, _, truncated, info = env.step(np.zeros(1))
        assert not truncated
    time.sleep(3 * base.signal_timeout)  # the agent stalls: franky's watchdog fires
    t0 = time.perf_counter()
    _obs, _reward, terminated, truncated, info = env.step(np.zeros(1))
    assert time.perf_counter() - t0 < base.state_timeout + 0.5  # no hang
    assert truncated and not terminated
    assert "TorqueSignalTimeout" in info["robot_error"]
    assert base.robot_error == info["robot_error"]
    assert set(info["episode_metrics"]) == set(METRIC_KEYS)
    assert base.memory.last(complete_only=False).status == "robot_error"
    assert base.memory.last(complete_only=False).length == 100
    with pytest.raises(IterationEndedError):
        env.step(np.zeros(1))
    # The next reset recovers and a full iteration runs.
    _, info = env.reset()
    assert info["iteration"] == 1 and base.robot_error is None
    while True:
        _, _, _, truncated, info = env.step(np.zeros(1))
        if truncated:
            break
    assert "robot_error" not in info and info["step"] == base.horizon
    env.close()


@needs_robot
def test_lost_connection_mid_iteration_ends_it_with_the_error(sim: Any) -> None:
    env = _make(state_timeout=0.2)
    env.reset(seed=0)
    for _ in range(50):
        env.step(np.zeros(1))
    sim.pause()  # the robot goes silent
    t0 = time.perf_counter()
    for _ in range(3):  # a state already on its way may still arrive
        _, _, _, truncated, info = env.step(np.zeros(1))
        if truncated:
            break
    assert time.perf_counter() - t0 < 3.0
    assert truncated and info["robot_error"]
    assert info["episode_metrics"]["max_abs_torque"] == 0.0
    t0 = time.perf_counter()
    with pytest.raises(RobotError):  # still silent: the reset says so instead of hanging
        env.reset()
    assert time.perf_counter() - t0 < 30.0
    env.close()


@needs_robot
def test_cli_robot_host_path_against_the_simulator(sim: Any, tmp_path: Path) -> None:
    import json

    from scripts.cli import main

    argv = ["robot", "--host", LOOPBACK, "--yes", "--torque-limit", str(BOX)]
    argv += ["--upper-bound", "0.01", "--duration", "0.5", "--iterations", "1"]
    argv += ["--push-iterations", "1", "--out", str(tmp_path)]
    assert main(argv) == 0
    record = json.loads((tmp_path / "robot.json").read_text())
    assert record["host"] == "real robot" and record["task"]["upper_bound"] == 0.01
    assert [r["phase"] for r in record["rows"]] == ["push", "mfipc"]
    assert all(r["steps"] == 500 and r["robot_error"] is None for r in record["rows"])
    assert (tmp_path / "robot.png").exists()
    for key in ("command", "commit", "clean_tree", "machine", "versions"):
        assert key in record["provenance"]
    assert "franky-control" in record["provenance"]["versions"]
    assert panda_ilc_env.FRANKA_ENV_ID == FRANKA_ENV_ID


@needs_robot
def test_input_delay_is_one_cycle(sim: Any) -> None:
    # A torque step at step 100 first changes the velocity at sample 102, not 101.
    env = _make(duration=0.15, max_delta_tau=100.0)
    env.reset(seed=0)
    for k in range(150):
        env.step(np.array([0.0 if k < 100 else BOX]))
    traj = env.unwrapped.trajectory()
    v, rt = traj["velocity"][:, 0], traj["robot_time"]
    assert env.unwrapped.input_delay == 1
    assert np.abs(v[:101]).max() < 1e-4  # at rest, held by friction, before the step
    first = 101 + int(np.argmax(v[101:] > 1e-4))
    assert v[first] > 1e-4
    # Robot time, not the step index: a missed cycle would shift the index, not the delay.
    assert round((rt[first] - rt[100]) * 1e3) >= 1 + env.unwrapped.input_delay
    env.close()


@needs_robot
def test_cli_robot_sim_runs_its_own_simulator(tmp_path: Path) -> None:
    import json

    from scripts.cli import main

    lock_path = Path(tempfile.gettempdir()) / "panda_ilc_franky_sim_127.0.0.1.lock"
    argv = ["robot", "--sim", "--iterations", "1", "--push-iterations", "0", "--duration", "0.3"]
    argv += ["--no-delay-check", "--out", str(tmp_path)]
    with open(lock_path, "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            assert main(argv) == 0
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
    record = json.loads((tmp_path / "robot.json").read_text())
    (row,) = record["rows"]
    assert row["steps"] == 300 and row["true_samples"] >= 300
    # One cycle, or two when this thread published late (jitter on a shared machine).
    assert all(r["input_delay_cycles"] in (1, 2) for r in record["step_response"])


@needs_robot
def test_cli_robot_sim_in_its_own_process_under_load_checks_the_true_position(
    tmp_path: Path,
) -> None:
    """The simulator served from a child process (its clock keeps the robot's time) with a busy
    process beside the controller: the true positions come back from the child and are
    checked; the record says how it ran."""
    import json

    from scripts.cli import main

    lock_path = Path(tempfile.gettempdir()) / "panda_ilc_franky_sim_127.0.0.1.lock"
    argv = ["robot", "--sim", "--sim-process", "--load", "1", "--iterations", "1"]
    argv += ["--push-iterations", "1", "--duration", "0.3", "--no-delay-check"]
    argv += ["--out", str(tmp_path)]
    with open(lock_path, "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            assert main(argv) == 0
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
    record = json.loads((tmp_path / "robot.json").read_text())
    assert record["sim_process"] is True and record["load_processes"] == 1
    assert [r["phase"] for r in record["rows"]] == ["push", "mfipc"]
    for row in record["rows"]:
        # robot time runs on while the controller is late: at least one true sample per cycle
        assert row["true_samples"] >= row["steps"] == 300


def test_cli_robot_refuses_a_negative_load_and_sim_process_without_sim(
    capsys: pytest.CaptureFixture[str],
) -> None:
    from scripts.cli import main

    assert main(["robot", "--sim", "--load", "-1"]) == 2
    assert "--load" in capsys.readouterr().err
    argv = ["robot", "--host", "172.16.0.2", "--sim-process", "--torque-limit", "1"]
    assert main([*argv, "--upper-bound", "0.1", "--yes"]) == 2
    assert "--sim-process is for --sim only" in capsys.readouterr().err


@needs_robot
def test_abandoned_iteration_stops_the_motion_and_reruns_its_index(sim: Any) -> None:
    env = _make(duration=0.2)
    base = env.unwrapped
    env.reset(seed=0)
    for _ in range(50):
        env.step(np.array([BOX]))  # moving when abandoned
    assert base.robot.is_in_control
    _, info = env.reset()  # ramps the torque motion down, back to the start pose, at rest
    assert info["iteration"] == 0 and "previous_motion_error" not in info
    assert not base.robot.is_in_control
    assert info["start_error"] <= base.rest_position_tolerance
    assert len(base.memory) == 0  # the abandoned iteration is not kept
    while not env.step(np.zeros(1))[3]:
        pass
    assert base.memory.last().iteration == 0 and base.memory.last().complete
    env.close()
