"""PandaILCFranka-v0: PandaILC-v0's task on a Franka reached through franky (libfranka).

The task (reference, bounds, scenarios, ``joints``, ``duration``, ``torque_limit``), the
observation, the reward, ``info``, ``episode_metrics`` and the iteration memory are those of
:class:`~panda_ilc_env.env.PandaILCEnv` (this class inherits them); only the plant differs: a
robot at ``host`` driven by ``franky.SimpleTorqueMotion`` (torques published from this thread,
picked up by libfranka's 1 kHz loop, under its watchdog and torque-rate limit). franky is
imported when the env is built, so ``import panda_ilc_env`` works without it.

Reset
-----
``reset()`` ends a torque motion left running (``franky.TorqueStopMotion``), recovers from
robot errors (``info["recovered"]``), moves all seven joints to ``initial_qpos`` with a
``franky.JointMotion`` and then waits until the arm is **at rest**: for ``rest_cycles``
consecutive robot cycles every joint is within ``rest_position_tolerance`` rad of the start pose
and moves slower than ``rest_velocity_tolerance`` rad/s. It raises
:class:`~panda_ilc_env.errors.RobotError` if that does not happen within ``rest_timeout`` s.
The reset blocks for the motion (about a second); ``info`` gives the start error and the wait.

Step
----
The first ``step`` of an iteration starts the torque motion; every ``step(action)`` publishes
the torques: ``action`` (clipped to the box) on the controlled joints and, on the other joints,
the joint impedance ``K (q_start - q) - D dq`` (:data:`~panda_ilc_env.env.HOLD_STIFFNESS`,
:data:`~panda_ilc_env.env.HOLD_DAMPING`, the simulated env's holding PD) from the last state;
the robot adds its own gravity compensation on all joints. The step then waits for the next
robot state (``robot.state.time`` past the last one) and returns it. libfranka picks a torque up
in the cycle after it is published, so the state a step returns was produced under the previous
step's torque: the loop has one cycle of input delay, which a filter in front of this env sees.

Timing and errors (in ``info`` of every step)
---------------------------------------------
* ``robot_time`` (s): the robot's clock at the returned state; ``cycle_gap``: robot cycles since
  the previous state (1 when on time); ``late_cycles``: steps of this iteration whose state came
  more than one cycle after the previous one; ``missed_cycles``: the cycles those skipped (the
  previous torque was then held that long). ``start_cycles`` (first step only): cycles from the
  reset's state to the first state under torque control.
* A robot error (a reflex, the torque watchdog, a lost connection, or no new state within
  ``state_timeout`` s of wall time) ends the iteration at once with ``truncated=True``,
  ``info["robot_error"]`` (the exception's type and message) and ``episode_metrics`` over the
  samples before it; the next ``reset`` recovers. Nothing is retried silently.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from panda_ilc_env.env import HOLD_DAMPING, HOLD_STIFFNESS, METRIC_KEYS, PandaILCEnv
from panda_ilc_env.errors import (
    InvalidActionError,
    InvalidOptionError,
    RobotError,
    RobotUnavailableError,
)
from panda_ilc_env.steps import apply_input, finite, record_sample

__all__ = ["DEFAULT_HOST", "FRANKA_ENV_ID", "PandaILCFrankaEnv"]

DEFAULT_HOST = "127.0.0.1"
"""Where the env looks for the robot by default: a simulator on this machine, never a robot."""

FRANKA_ENV_ID = "PandaILCFranka-v0"

_MAX_CUTOFF = 1000.0  # libfranka's kMaxCutoffFrequency (Hz): at or above it, no low-pass

_SIMULATION_ONLY = ("initial_state_noise", "measurement_noise", "disturbance", "payload_mass")

StepResult = tuple[NDArray[np.float32], float, bool, bool, dict[str, Any]]


def _import_franky() -> Any:
    try:
        import franky
    except ImportError as exc:
        raise RobotUnavailableError(
            f"{FRANKA_ENV_ID} needs franky (franky-control): pip install 'panda-ilc[robot]' ({exc})"
        ) from None
    return franky


def _positive(name: str, value: float) -> float:
    if not (math.isfinite(value) and value > 0.0):
        raise InvalidOptionError(f"{name} must be a finite number > 0, got {value!r}")
    return float(value)


class PandaILCFrankaEnv(PandaILCEnv):
    """PandaILC-v0's task on a Franka reached through franky at ``host``.

    Args:
        scenario: a named scenario (as PandaILC-v0); every task option of
            :class:`~panda_ilc_env.env.PandaILCEnv` (``reference``, ``upper_bound``,
            ``joints``, ``duration``, ``torque_limit``, ``initial_qpos`` ...) is accepted, except
            the simulation-only ones (noise, disturbance, payload) and rendering.
        host: the robot's address (default :data:`DEFAULT_HOST`, a simulator on this machine).
        relative_dynamics_factor: speed/acceleration/jerk scale (0, 1] of the reset motion.
        max_delta_tau: franky's torque-rate limit (N·m per 1 ms cycle).
        cutoff_frequency: cutoff (Hz) of libfranka's first-order low-pass filter on the
            commanded torque; ``None`` (default) turns it off (libfranka's default, 100 Hz, lags
            a step by several cycles, which a 1 kHz model of the plant does not expect).
        signal_timeout: franky's torque watchdog (s): the motion fails if no step publishes a
            torque for this long.
        state_timeout: longest wall-clock wait (s) for the next robot state before the
            iteration is ended as a robot error (in ``reset``: :class:`RobotError`).
        rest_position_tolerance: at rest: every joint within this of the start pose (rad).
        rest_velocity_tolerance: at rest: every joint slower than this (rad/s).
        rest_cycles: at rest: for this many consecutive robot cycles.
        rest_timeout: robot time (s) allowed to come to rest after the reset motion.
        hold_stiffness, hold_damping: joint impedance of the uncontrolled joints (N·m/rad,
            N·m·s/rad, 7 numbers); default the simulated env's holding PD.
        realtime: ``"ignore"`` (no real-time kernel needed) or ``"enforce"``.
    """

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012

    records_true_position: bool = False
    """The position this env records is the robot's own measurement: ``true_*`` metrics are NaN
    (franky-sim's true position is checked outside the env, by ``panda-ilc robot --sim``)."""

    input_delay: int = 1
    """u(k) first moves y(k+2): libfranka picks a torque published from this thread up in the
    cycle after (measured on franky-sim: tests/test_franka.py)."""

    max_hold: int = 50
    """Control periods a published torque may act: franky holds the last one until the next
    arrives, up to its 50 ms watchdog (a late cycle of a loop without a real-time kernel)."""

    def __init__(
        self,
        scenario: str = "paper",
        *,
        host: str = DEFAULT_HOST,
        relative_dynamics_factor: float = 0.1,
        max_delta_tau: float = 1.0,
        cutoff_frequency: float | None = None,
        signal_timeout: float = 0.05,
        state_timeout: float = 0.2,
        rest_position_tolerance: float = 1e-3,
        rest_velocity_tolerance: float = 2e-3,
        rest_cycles: int = 100,
        rest_timeout: float = 10.0,
        hold_stiffness: Sequence[float] | None = None,
        hold_damping: Sequence[float] | None = None,
        realtime: Literal["ignore", "enforce"] = "ignore",
        **task_options: Any,
    ) -> None:
        for name in _SIMULATION_ONLY:
            if task_options.get(name):
                raise InvalidOptionError(
                    f"{name} is a simulation option of PandaILC-v0; on a robot the noise, "
                    "disturbances and payload are the robot's own"
                )
        if task_options.get("render_mode") is not None:
            raise InvalidOptionError(f"{FRANKA_ENV_ID} does not render")
        if realtime not in ("ignore", "enforce"):
            raise InvalidOptionError(f"realtime must be 'ignore' or 'enforce', got {realtime!r}")
        if not isinstance(host, str) or not host:
            raise InvalidOptionError(f"host must be an address, got {host!r}")
        if not (0.0 < relative_dynamics_factor <= 1.0):
            raise InvalidOptionError(
                f"relative_dynamics_factor must be in (0, 1], got {relative_dynamics_factor!r}"
            )
        if int(rest_cycles) != rest_cycles or rest_cycles < 1:
            raise InvalidOptionError(f"rest_cycles must be an integer >= 1, got {rest_cycles!r}")
        super().__init__(scenario, **task_options)
        self.host = host
        self.max_delta_tau = _positive("max_delta_tau", max_delta_tau)
        self.cutoff_frequency = (
            _MAX_CUTOFF
            if cutoff_frequency is None
            else min(_positive("cutoff_frequency", cutoff_frequency), _MAX_CUTOFF)
        )
        self.signal_timeout = _positive("signal_timeout", signal_timeout)
        self.state_timeout = _positive("state_timeout", state_timeout)
        self.rest_position_tolerance = _positive("rest_position_tolerance", rest_position_tolerance)
        self.rest_velocity_tolerance = _positive("rest_velocity_tolerance", rest_velocity_tolerance)
        self.rest_cycles = int(rest_cycles)
        self.rest_timeout = _positive("rest_timeout", rest_timeout)
        held = np.setdiff1d(np.arange(7), self._idx)
        self._held = held
        kp = np.asarray(HOLD_STIFFNESS if hold_stiffness is None else hold_stiffness, float)
        kd = np.asarray(HOLD_DAMPING if hold_damping is None else hold_damping, float)
        for name, arr in (("hold_stiffness", kp), ("hold_damping", kd)):
            if arr.shape != (7,) or not np.isfinite(arr).all() or (arr < 0).any():
                raise InvalidOptionError(f"{name} must be 7 finite numbers >= 0, got {arr}")
        self._kp_hold, self._kd_hold = kp[held], kd[held]
        self._q_hold = self.initial_qpos[held].copy()
        self._robot_time = np.full(self.horizon + 1, np.nan)
        self._late = 0
        self._missed = 0
        self._motion: Any = None
        self.robot_error: str | None = None
        """The robot error that ended the current iteration (type: message), else None."""
        self._tau = np.zeros(7)
        # the env's step arithmetic on the robot's buffers: the torque goes to _tau, the state
        # read back lands in _q_read / _dq_read (panda_ilc_env.steps)
        self._q_read, self._dq_read = np.zeros(7), np.zeros(7)
        # the bound each sample is held to: the task's at the robot's clock (a late cycle moves
        # the robot on while the step index waits), filled as the samples come
        self._up_t, self._low_t = self._up.copy(), self._low.copy()
        self._t_index = 0
        # (the metrics read the same arrays: violations against the bound at the robot's time)
        self._arrays = self._robot_arrays = self._arrays._replace(
            qpos=self._q_read, qvel=self._dq_read, ctrl=self._tau, disturbed=False,
            upper=self._up_t, lower=self._low_t,
        )  # fmt: skip
        self._last_ms = 0
        self._franky = _import_franky()
        fr = self._franky
        config = fr.RealtimeConfig.Ignore if realtime == "ignore" else fr.RealtimeConfig.Enforce
        try:
            self.robot = fr.Robot(host, realtime_config=config)
            self.robot.relative_dynamics_factor = float(relative_dynamics_factor)
        except Exception as exc:  # franky raises its own (NetworkException, ...) classes
            raise RobotError(f"cannot connect to a robot at {host}: {_describe(exc)}") from None

    # ------------------------------------------------------------------ reset
    def _start_iteration(self) -> None:
        self._reset_extra: dict[str, Any] = {}
        self.robot_error = None
        self._up_t[:], self._low_t[:] = self._up, self._low
        self._t_index = 0
        self._end_motion()
        robot, fr = self.robot, self._franky
        try:
            if robot.has_errors:
                if not robot.recover_from_errors():
                    raise RobotError("the robot has errors and automatic recovery failed")
                self._reset_extra["recovered"] = True
            robot.move(fr.JointMotion(fr.JointState(self.initial_qpos.copy())))
            state, waited = self._wait_at_rest()
        except RobotError:
            raise
        except Exception as exc:
            raise RobotError(
                f"could not bring the robot to the start pose: {_describe(exc)}"
            ) from None
        q, dq = np.asarray(state.q, float), np.asarray(state.dq, float)
        self._state_q, self._state_dq = q, dq
        self._last_ms = int(state.time.to_msec())
        self._late = 0
        self._missed = 0
        self._robot_time[:] = np.nan
        self._robot_time[0] = self._last_ms * 1e-3
        self._reset_extra.update(
            robot_time=self._last_ms * 1e-3,
            start_error=float(np.abs(q - self.initial_qpos).max()),
            rest_wait=waited,
        )
        self._begin_samples(q[self._idx], dq[self._idx])

    def _wait_at_rest(self) -> tuple[Any, float]:
        """The first state after ``rest_cycles`` consecutive at-rest cycles, and the robot time
        (s) waited for it."""
        robot = self.robot
        state = robot.state
        start = last = int(state.time.to_msec())
        run = 0
        deadline = time.perf_counter() + self.state_timeout
        while True:
            state = robot.state
            now = int(state.time.to_msec())
            if now == last:
                if time.perf_counter() > deadline:
                    raise RobotError(
                        f"no new robot state within {self.state_timeout} s while waiting for rest"
                    )
                time.sleep(1e-4)
                continue
            last = now
            deadline = time.perf_counter() + self.state_timeout
            q, dq = np.asarray(state.q, float), np.asarray(state.dq, float)
            err = float(np.abs(q - self.initial_qpos).max())
            speed = float(np.abs(dq).max())
            at_rest = err <= self.rest_position_tolerance and speed <= self.rest_velocity_tolerance
            run = run + 1 if at_rest else 0
            if run >= self.rest_cycles:
                return state, (now - start) * 1e-3
            if (now - start) * 1e-3 > self.rest_timeout:
                raise RobotError(
                    f"the robot did not come to rest at the start pose within "
                    f"{self.rest_timeout} s: max |q - q_start| = {err:.3g} rad "
                    f"(tolerance {self.rest_position_tolerance}), max |dq| = {speed:.3g} rad/s "
                    f"(tolerance {self.rest_velocity_tolerance})"
                )

    def _reset_info(self) -> dict[str, Any]:
        info = super()._reset_info()
        info.update(self._reset_extra)
        return info

    # ------------------------------------------------------------------ step
    def _advance(self, a: NDArray[np.floating[Any]]) -> StepResult:
        """Publish the torques (the action on the controlled joints, the holding impedance on
        the others) and record the next robot state (:mod:`panda_ilc_env.steps`)."""
        if not finite(a):
            raise InvalidActionError(f"action must be finite, got {a}: it was not applied")
        k = self.step_index
        tau = self._tau
        held = self._held
        tau[held] = self._kp_hold * (self._q_hold - self._state_q[held]) - (
            self._kd_hold * self._state_dq[held]
        )
        clip = apply_input(self._robot_arrays, k, np.asarray(a, dtype=np.float64))
        extra: dict[str, Any] = {}
        first = self._motion is None
        before = self._last_ms
        try:
            if first:
                self._start_motion(tau)
            else:
                self._motion.set_torque(tau)
            state = self._next_state()
        except Exception as exc:
            return self._robot_failed(k, exc)
        now = int(state.time.to_msec())
        gap = now - self._last_ms
        self._last_ms = now
        if first:
            extra["start_cycles"] = now - before
        elif gap > 1:
            self._late += 1
            self._missed += gap - 1
        q, dq = np.asarray(state.q, float), np.asarray(state.dq, float)
        self._state_q, self._state_dq = q, dq
        self._q_read[:], self._dq_read[:] = q, dq
        k1 = k + 1
        self.step_index = k1
        self._robot_time[k1] = now * 1e-3
        self._t_index = 1 if first else self._t_index + gap
        t = min(self._t_index, self.horizon)
        self._up_t[k1], self._low_t[k1] = self._up[t], self._low[t]
        record_sample(self._robot_arrays, k1)
        obs, reward, terminated, truncated, info = self._finish_step(k1, clip)
        info.update(
            robot_time=now * 1e-3,
            cycle_gap=gap,
            late_cycles=self._late,
            missed_cycles=self._missed,
            **extra,
        )
        if truncated:
            self._request_stop()
        return obs, reward, terminated, truncated, info

    def _start_motion(self, tau: NDArray[np.float64]) -> None:
        """Start the torque motion with ``tau``; the step's state is the one after the first
        state seen under control."""
        fr = self._franky
        motion = fr.SimpleTorqueMotion(
            initial_torque=tau.copy(),
            signal_timeout=self.signal_timeout,
            max_delta_tau=self.max_delta_tau,
        )
        self.robot.move(motion, asynchronous=True, cutoff_frequency=self.cutoff_frequency)
        self._motion = motion
        deadline = time.perf_counter() + self.state_timeout
        while not self.robot.is_in_control:
            if time.perf_counter() > deadline:
                raise TimeoutError(f"the torque motion did not start within {self.state_timeout} s")
            time.sleep(1e-4)
        motion.set_torque(tau)
        self._last_ms = int(self.robot.state.time.to_msec())

    def _next_state(self) -> Any:
        """The first robot state newer than the last one; raises what the motion raised, or
        TimeoutError after ``state_timeout`` s of wall time."""
        robot = self.robot
        last = self._last_ms
        deadline = time.perf_counter() + self.state_timeout
        while True:
            # poll_motion raises the motion's exception, if any, and is True once it has ended.
            if robot.poll_motion():
                raise RuntimeError("the torque motion ended without an error")
            state = robot.state
            if int(state.time.to_msec()) > last:
                return state
            if time.perf_counter() > deadline:
                raise TimeoutError(f"no new robot state within {self.state_timeout} s")
            time.sleep(5e-5)

    def _robot_failed(self, k: int, exc: BaseException) -> StepResult:
        """End the iteration after sample ``k`` on a robot error."""
        message = _describe(exc)
        self.robot_error = message
        self._motion = None
        try:  # leave the robot holding still; the next reset recovers
            if self.robot.is_in_control:
                self.robot.stop()
            self.robot.join_motion(1.0)
        except Exception:  # the error being reported is the first one; this one follows from it
            pass
        if k >= 1:
            metrics = self._finish("robot_error", k)
        else:
            metrics = {key: float("nan") for key in METRIC_KEYS}
            for key in ("violation_count", "measured_violation_count"):
                metrics[key] = 0
            for key in ("max_violation", "measured_max_violation"):
                metrics[key] = 0.0
            self._finished = True
            self._metrics = metrics
        info: dict[str, Any] = {
            "iteration": self.iteration,
            "step": k,
            "cost": 0.0,
            "constraint_values": np.full(len(self.constraint_names), math.nan),
            "violation": 0.0,
            "true_violation": math.nan,
            "measured_violation": math.nan,
            "reward_tracking": 0.0,
            "reward_effort": 0.0,
            "robot_error": message,
            "robot_time": self._last_ms * 1e-3,
            "late_cycles": self._late,
            "missed_cycles": self._missed,
            "episode_metrics": metrics,
        }
        return self._obs_rows[k].copy(), 0.0, False, True, info

    # ------------------------------------------------------------------ motion ends
    def _request_stop(self) -> None:
        """Ask franky to ramp the torque motion down (does not wait: the next reset does)."""
        if self._motion is None:
            return
        try:
            self.robot.move(self._franky.TorqueStopMotion(), asynchronous=True)
        except Exception:  # the motion already failed: reset() recovers and reports it
            pass
        self._motion = None

    def _end_motion(self) -> None:
        """Stop a torque motion still running and wait for the robot to leave control."""
        self._request_stop()
        try:
            self.robot.join_motion(5.0)
        except Exception as exc:
            self._reset_extra["previous_motion_error"] = _describe(exc)

    def close(self) -> None:
        """Stop the torque motion, if one runs, and let go of the robot."""
        robot = getattr(self, "robot", None)
        if robot is not None:
            self._reset_extra = {}
            self._end_motion()
            self.robot = None
        super().close()

    # ------------------------------------------------------------------ conveniences
    def trajectory(self) -> dict[str, NDArray[np.float64]]:
        """As :meth:`PandaILCEnv.trajectory`, plus ``robot_time`` (s) of every sample."""
        out = super().trajectory()
        out["robot_time"] = self._robot_time[: self.step_index + 1].copy()
        return out

    def __getstate__(self) -> dict[str, Any]:
        raise TypeError(f"{FRANKA_ENV_ID} holds a robot connection and cannot be pickled")


def _describe(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"
