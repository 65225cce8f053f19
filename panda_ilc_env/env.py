"""PandaILC-v0: Franka Panda joint tracking in which each episode is one ILC iteration.

Physics lives in :class:`PandaILCEnv` (one MuJoCo model, 1 kHz); the task (reference, bounds)
comes from :mod:`panda_ilc_env.task`; the learning memory from :mod:`panda_ilc_env.memory`.

Episodes and trials
-------------------
* ``reset(seed=s)`` (or ``reset(options={"new_trial": True})``) starts a new learning **trial**:
  the memory is cleared and the episode is iteration 0. A seeded reset therefore repeats itself,
  as gymnasium's checker demands.
* ``reset()`` without a seed starts the **next iteration** of the current trial. An episode that
  was abandoned before it ended is discarded and its iteration index is run again.
* Every iteration starts from the identical initial state (ILC's identical initial condition):
  all joints at rest at :data:`~panda_ilc_env.task.START_QPOS` (joint 1 at 0 rad), unless
  ``initial_state_noise`` asks for a small iteration-varying error.
* An episode lasts ``T = duration / dt`` steps and ends with ``truncated=True`` at t = T; it is
  never terminated. If MuJoCo reports a numerical instability the episode is truncated at once
  with ``info["unstable"] = True`` and ``info["mujoco_warnings"]`` (MuJoCo's own silent
  auto-reset is never passed on as data; the last good observation is returned).
* Bad actions (NaN/inf, wrong size) raise :class:`~panda_ilc_env.errors.InvalidActionError`
  before anything reaches MuJoCo; the state is unchanged and the episode can go on.
* Finite actions outside the torque box ``action_space`` are clipped into it, without an error
  or a warning (a policy's exploration noise routinely leaves the box); each step's
  ``info["action_clipped"]`` says whether it happened and ``info["action_excess"]`` by how
  much (N·m). The memory and the reward use the applied (clipped) torque.

Plant
-----
Torque control (N·m) of the selected joints at 1 kHz, on top of gravity compensation, as on the
real robot (Franka's torque interface adds gravity compensation itself). Joints that are not
controlled are held at their start pose by a joint-space PD (Franka's default impedance gains,
:data:`HOLD_STIFFNESS`, :data:`HOLD_DAMPING`), implemented as MuJoCo joint springs and dampers so
that it runs inside ``mj_step`` and is integrated implicitly.

Observation (float32, flat; ``env.unwrapped.observation_layout`` maps names to slices)
----------------------------------------------------------------------------------------
The measured q and qd, the task around step k (reference, bounds, their previews, the phase)
and the previous iteration (output, input, error): :mod:`panda_ilc_env.observation`.

Reward: ``reward_tracking + reward_effort`` (both in ``info``), :mod:`panda_ilc_env.reward`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any, SupportsFloat

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from panda_ilc_env.errors import (
    InvalidActionError,
    InvalidOptionError,
    InvalidTaskError,
    IterationEndedError,
)
from panda_ilc_env.memory import IterationMemory, IterationRecord, make_record
from panda_ilc_env.metrics import (
    METRIC_KEYS,
    ConstraintRows,
    iteration_metrics,
    measured_violation,
)
from panda_ilc_env.observation import TaskRows, fill_task_rows, observation_layout
from panda_ilc_env.rendering import FrameRecorder
from panda_ilc_env.reward import RewardSpec, span_terms, step_rewards
from panda_ilc_env.stage import EnvArrays, EnvStage, SpanTerms
from panda_ilc_env.steps import apply_input, finite, record_sample
from panda_ilc_env.task import (
    JOINT_LIMITS,
    START_QPOS,
    TaskProfile,
    TimeFunction,
    build_profile,
    get_scenario,
)

__all__ = [
    "ACTUATOR_LIMITS",
    "DEFAULT_TORQUE_LIMIT",
    "HOLD_DAMPING",
    "HOLD_STIFFNESS",
    "METRIC_KEYS",
    "MODEL_PATH",
    "PandaILCEnv",
]

MODEL_PATH = Path(__file__).parent / "assets" / "panda.xml"
"""The shipped MJCF model of the Franka Emika Panda."""

ACTUATOR_LIMITS = np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0])
"""Franka's joint torque limits (N·m)."""

DEFAULT_TORQUE_LIMIT = 0.7
"""The paper's input bound |u| <= 0.7 N·m (Table I), used for every controlled joint."""

HOLD_STIFFNESS = np.array([600.0, 600.0, 600.0, 600.0, 250.0, 150.0, 50.0])
"""Stiffness (N·m/rad) of the PD that holds uncontrolled joints (libfranka's example gains)."""

HOLD_DAMPING = np.array([50.0, 50.0, 50.0, 50.0, 30.0, 25.0, 15.0])
"""Damping (N·m·s/rad) of the PD that holds uncontrolled joints (libfranka's example gains)."""

# MuJoCo resets mjData on these warnings (mj_checkPos/Vel/Acc): treat them as divergence.
_DIVERGENCE_WARNINGS = (
    mujoco.mjtWarning.mjWARN_BADQPOS,
    mujoco.mjtWarning.mjWARN_BADQVEL,
    mujoco.mjtWarning.mjWARN_BADQACC,
)


def _as_joint_array(value: float | Sequence[float], n: int, what: str) -> NDArray[np.float64]:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,):
        raise InvalidOptionError(
            f"{what} must be a number or {n} numbers (one per joint), got shape {arr.shape}"
        )
    if not np.isfinite(arr).all():
        raise InvalidOptionError(f"{what} must be finite, got {arr}")
    return arr


class PandaILCEnv(gym.Env[NDArray[np.float32], NDArray[np.float32]]):
    """Franka Panda joint-tracking task in which each episode is one ILC iteration.

    Args:
        scenario: a named scenario of :data:`panda_ilc_env.task.SCENARIOS` ("paper" default).
        reference: ``y_d(t)`` (rad, t in s), overriding the scenario's.
        upper_bound: upper bound ``w_d(t)`` (rad) overriding the scenario's; ``None`` keeps it.
        lower_bound: lower bound (rad) overriding the scenario's; ``None`` keeps it.
        duration: iteration length (s), overriding the scenario's.
        joints: controlled joints, 1-based (1..7), overriding the scenario's.
        no_upper_bound / no_lower_bound: drop the scenario's bound.
        torque_limit: |u| bound in N·m, one number or one per joint (default 0.7, the paper's);
            at most the actuator limit. The action space is ``[-torque_limit, torque_limit]``.
        initial_qpos: start pose of all 7 joints (rad), default :data:`START_QPOS`.
        preview_steps: steps ahead (each >= 1) of the reference/bound/error previews.
        tracking_weight: weight of the squared tracking error in the reward (1/rad²).
        effort_weight: weight of the squared normalised torque in the reward.
        violation_tolerance: a sample counts as a violation (``cost = 1``) when it is past a bound
            by more than this (rad).
        initial_state_noise: std (rad) of an iteration-varying error of the controlled joints'
            start position; 0 (off) by default.
        measurement_noise: std (rad) of white noise on measured positions; measured velocities
            get ten times that (rad/s); 0 by default.
        disturbance: amplitude (N·m) of an iteration-varying torque disturbance
            ``d_i(t) = a_i sin(2 pi f_i t + phi_i)`` on each controlled joint, ``a_i`` uniform
            in ``[0, disturbance]``, ``f_i`` in [0.1, 0.5] Hz; 0 by default.
        payload_mass: largest extra mass (kg) at the hand's centre of mass, drawn uniformly per
            iteration from the nominal mass (never cumulative; :attr:`payload` holds the draw);
            gravity-compensated like the arm, so it changes the inertia only; 0 by default.
        memory_capacity: how many finished iterations the memory keeps.
        render_mode: ``None`` or ``"rgb_array"``.
        width, height: rendered frame size in pixels.
    """

    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "render_fps": 50}  # noqa: RUF012

    records_true_position: bool = True
    """Whether the position this env records as its output (``trajectory()["output_true"]``,
    ``info["violation"]``, ``cost``) is the plant's true state (MuJoCo here) or a measurement
    (the robot env: its joint sensors are all it has), which decides what ``true_*`` says."""

    input_delay: int = 0
    """Control cycles between a step's action and the first sample it moves: u(k) acts on
    y(k+1) here (the robot env, :class:`~panda_ilc_env.franka.PandaILCFrankaEnv`, has 1)."""

    max_hold: int = 1
    """Control periods an action may act before the next one replaces it: one here; the robot
    env's loop may be late (franky holds the last torque up to its 50 ms watchdog)."""

    def __init__(
        self,
        scenario: str = "paper",
        *,
        reference: TimeFunction | None = None,
        upper_bound: TimeFunction | None = None,
        lower_bound: TimeFunction | None = None,
        duration: float | None = None,
        joints: Sequence[int] | int | None = None,
        no_upper_bound: bool = False,
        no_lower_bound: bool = False,
        torque_limit: float | Sequence[float] = DEFAULT_TORQUE_LIMIT,
        initial_qpos: Sequence[float] | None = None,
        preview_steps: Sequence[int] = (10, 50, 100),
        tracking_weight: float = 100.0,
        effort_weight: float = 0.01,
        violation_tolerance: float = 1e-6,
        initial_state_noise: float = 0.0,
        measurement_noise: float = 0.0,
        disturbance: float = 0.0,
        payload_mass: float = 0.0,
        memory_capacity: int = 64,
        render_mode: str | None = None,
        width: int = 480,
        height: int = 360,
    ) -> None:
        base = get_scenario(scenario)
        if joints is None:
            joint_ids: tuple[int, ...] = base.joints
        else:
            joint_ids = (joints,) if isinstance(joints, int) else tuple(int(j) for j in joints)
        if (
            not joint_ids
            or len(set(joint_ids)) != len(joint_ids)
            or any(j not in range(1, 8) for j in joint_ids)
        ):
            raise InvalidTaskError(
                f"joints must be distinct joint numbers from 1 to 7, got {joints!r}"
            )
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise InvalidOptionError(
                f"render_mode must be one of {[None, *self.metadata['render_modes']]}, "
                f"got {render_mode!r}"
            )
        for name, value in (
            ("initial_state_noise", initial_state_noise),
            ("measurement_noise", measurement_noise),
            ("disturbance", disturbance),
            ("payload_mass", payload_mass),
            ("violation_tolerance", violation_tolerance),
            ("tracking_weight", tracking_weight),
            ("effort_weight", effort_weight),
        ):
            if not (math.isfinite(value) and value >= 0.0):
                raise InvalidOptionError(f"{name} must be a finite number >= 0, got {value!r}")
        previews = tuple(int(p) for p in preview_steps)
        if any(p < 1 for p in previews):
            raise InvalidOptionError(
                f"preview_steps must be positive step counts, got {preview_steps!r}"
            )

        self.render_mode = render_mode
        self.width, self.height = int(width), int(height)
        self.joint_ids = joint_ids
        self._idx = np.asarray(joint_ids, dtype=np.intp) - 1
        n = len(joint_ids)
        self.n_joints = n

        self.model = mujoco.MjModel.from_xml_path(str(MODEL_PATH))
        self.data = mujoco.MjData(self.model)
        self.dt = float(self.model.opt.timestep)
        self._check_model()

        self.initial_qpos = (
            START_QPOS.copy()
            if initial_qpos is None
            else _as_joint_array(initial_qpos, 7, "initial_qpos")
        )
        lim = self.model.jnt_range
        if ((self.initial_qpos < lim[:, 0]) | (self.initial_qpos > lim[:, 1])).any():
            raise InvalidTaskError(f"initial_qpos {self.initial_qpos} is outside the joint ranges")
        self._configure_holding()

        self.torque_limit = _as_joint_array(torque_limit, n, "torque_limit")
        if (self.torque_limit <= 0).any() or (self.torque_limit > ACTUATOR_LIMITS[self._idx]).any():
            raise InvalidOptionError(
                f"torque_limit must be in (0, actuator limit] N·m per joint; actuator limits of "
                f"joints {joint_ids} are {ACTUATOR_LIMITS[self._idx]}, got {self.torque_limit}"
            )

        bounds_changed = (
            upper_bound is not None or lower_bound is not None or no_upper_bound or no_lower_bound
        )
        self.task: TaskProfile = build_profile(
            # The label must not claim a named scenario whose task was changed.
            name="custom"
            if reference is not None
            else (f"{scenario} (custom bounds)" if bounds_changed else scenario),
            reference=base.reference if reference is None else reference,
            upper_bound=None
            if no_upper_bound
            else (base.upper_bound if upper_bound is None else upper_bound),
            lower_bound=None
            if no_lower_bound
            else (base.lower_bound if lower_bound is None else lower_bound),
            duration=base.duration if duration is None else float(duration),
            joints=joint_ids,
            dt=self.dt,
            start_position=self.initial_qpos[self._idx],
            constraints=base.constraints,
        )
        self.horizon = self.task.horizon
        self.preview_steps = previews
        self.tracking_weight = float(tracking_weight)
        self.effort_weight = float(effort_weight)
        self.violation_tolerance = float(violation_tolerance)
        self.initial_state_noise = float(initial_state_noise)
        self.measurement_noise = float(measurement_noise)
        self.disturbance = float(disturbance)
        self.payload_mass = float(payload_mass)

        self.action_space = spaces.Box(
            low=(-self.torque_limit).astype(np.float32),
            high=self.torque_limit.astype(np.float32),
            dtype=np.float32,
        )
        self._build_observation_space()

        self.memory = IterationMemory(memory_capacity)
        self.iteration = 0
        self.step_index = 0
        self._finished = True  # no episode running: the first reset starts a new trial
        self._trial_started = False
        self._renderer: FrameRecorder | None = None  # created by the first render()
        self._hand_body = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, "hand")
        self._hand_mass = float(self.model.body_mass[self._hand_body])
        self._const_scratch = mujoco.MjData(self.model)  # mj_setConst's workspace
        self.payload = 0.0
        """The extra mass (kg) at the hand in the current iteration (0 unless ``payload_mass``)."""
        self._allocate_buffers()
        self._bind_views()
        self._constraints = ConstraintRows.of(self.task.upper, self.task.lower, self.joint_ids)
        self.constraint_names: tuple[str, ...] = self._constraints.names
        """What each entry of ``info["constraint_values"]`` is (rad; ``<= 0`` inside)."""

    # ------------------------------------------------------------------ set-up helpers
    def _check_model(self) -> None:
        names = [self.model.joint(i).name for i in range(self.model.njnt)]
        if names != [f"joint{i}" for i in range(1, 8)] or self.model.nu != 7:
            raise RuntimeError(f"unexpected Panda model: joints {names}, {self.model.nu} actuators")
        if abs(self.model.opt.timestep - 1e-3) > 1e-12:
            raise RuntimeError("the Panda model must run at 1 kHz (timestep 0.001 s)")

    def _configure_holding(self) -> None:
        """Turn uncontrolled joints into the holding PD (joint springs at the start pose)."""
        held = np.setdiff1d(np.arange(7), self._idx)
        self.held_joints = tuple(int(j) + 1 for j in held)
        self.model.jnt_stiffness[held] = HOLD_STIFFNESS[held]
        self.model.qpos_spring[held] = self.initial_qpos[held]
        self.model.dof_damping[held] = HOLD_DAMPING[held]

    def _build_observation_space(self) -> None:
        lay, low, high = observation_layout(self.n_joints, self.preview_steps, self.torque_limit)
        self.observation_layout = lay
        self._obs_box = spaces.Box(low=low, high=high, dtype=np.float32)
        self.observation_space = self._obs_box
        # Bounds in the observation: where a bound is absent, the joint's range limit.
        lim = JOINT_LIMITS[self._idx]
        self._obs_upper = np.minimum(self.task.upper, lim[:, 1])
        self._obs_lower = np.maximum(self.task.lower, lim[:, 0])

    def _allocate_buffers(self) -> None:
        T, n = self.horizon, self.n_joints
        self._y = np.zeros((T + 1, n))  # true positions
        self._y_meas = np.zeros((T + 1, n))
        self._v_meas = np.zeros((T + 1, n))
        self._u = np.zeros((T, n))
        self._violation = np.zeros(T + 1)
        self._pos_noise = np.zeros((T + 1, n))
        self._vel_noise = np.zeros((T + 1, n))
        self._dist = np.zeros((T, n))
        # Every observation of the iteration, precomputed at reset except q and qd: a step only
        # writes y(k+1) and its velocity into row k+1 and returns a copy of that row.
        self._obs_rows = np.zeros((T + 1, self._obs_box.shape[0]), dtype=np.float32)
        self._u_buf = np.zeros(n)
        # Box of the measured part (q, qd) of an observation row (float32, as the rows).
        self._head_lo = self._obs_box.low[: 2 * n].copy()
        self._head_hi = self._obs_box.high[: 2 * n].copy()
        # observation columns of q and qd (a compiled loop's stage hands them over)
        lay = self.observation_layout
        self._q_cols = np.arange(lay["q"].start, lay["q"].stop, dtype=np.intp)
        self._qd_cols = np.arange(lay["qd"].start, lay["qd"].stop, dtype=np.intp)
        self._lo = -self.torque_limit
        self._hi = self.torque_limit.copy()
        self._ref = np.asarray(self.task.reference)
        self._up = np.asarray(self.task.upper)
        self._low = np.asarray(self.task.lower)
        self._reward = RewardSpec(
            self.tracking_weight, self.effort_weight, 1.0 / self.torque_limit**2,
            self.violation_tolerance,
        )  # fmt: skip
        self._metrics: dict[str, float] | None = None
        self._unstable = False

    def _bind_views(self) -> None:
        """Cache views of the MuJoCo buffers used every step (they survive ``mj_resetData``)."""
        d = self.data
        self._qpos, self._qvel = d.qpos, d.qvel
        self._ctrl, self._qfrc = d.ctrl, d.qfrc_applied
        self._arrays = self._env_arrays()

    # ------------------------------------------------------------------ gymnasium API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        """Start iteration 0 of a new trial (seeded, or ``options={"new_trial": True}``) or the
        next iteration of the current trial (unseeded)."""
        options = dict(options or {})
        new_trial = bool(options.pop("new_trial", False))
        if options:
            raise InvalidOptionError(
                f"unknown reset options {sorted(options)}; valid: ['new_trial']"
            )
        super().reset(seed=seed)
        if seed is not None or new_trial or not self._trial_started:
            self.memory.clear()
            self.iteration = 0
            self._trial_started = True
        elif self._finished:
            self.iteration += 1
        # else: the previous episode was abandoned mid-way; run the same iteration index again.
        self._start_iteration()
        return self._observation(), self._reset_info()

    def step(
        self, action: NDArray[np.float32] | Sequence[float]
    ) -> tuple[NDArray[np.float32], SupportsFloat, bool, bool, dict[str, Any]]:
        """Apply torque ``action`` (N·m) for one control period (1 ms).

        A finite action outside ``action_space`` (``|u| <= torque_limit``) is clipped into it
        silently: no error, no warning. ``info["action_clipped"]`` (bool) says whether this step
        clipped, ``info["action_excess"]`` (float, N·m) is the largest ``|action - applied|``
        over the joints (0.0 when the action was inside the box). The memory, the reward and
        ``episode_metrics["max_abs_torque"]`` all see the applied, clipped torque.

        Raises:
            InvalidActionError: (a ValueError) the action does not hold ``n_joints`` finite
                numbers; nothing is applied and the state is unchanged.
            IterationEndedError: the iteration has ended (or ``reset`` was never called).
        """
        if self._finished:
            raise IterationEndedError(
                "this iteration has ended (or reset() was never called): call reset() to start "
                "the next iteration"
            )
        if (
            type(action) is np.ndarray
            and action.shape == self._u_buf.shape
            and action.dtype.kind == "f"
        ):
            a = action  # what policies hand over: no conversion needed (saves ~1 µs)
        else:
            try:
                a = np.asarray(action, dtype=np.float64)
            except (TypeError, ValueError) as exc:
                raise InvalidActionError(
                    f"action must be {self.n_joints} torques in N·m, got {action!r} ({exc})"
                ) from None
            if a.size != self.n_joints:
                raise InvalidActionError(
                    f"action must have shape ({self.n_joints},) (torques in N·m for joints "
                    f"{self.joint_ids}), got shape {a.shape}"
                )
            a = a.reshape(self._u_buf.shape)
        return self._advance(a.reshape(self._u_buf.shape))

    def _advance(
        self, a: NDArray[np.floating[Any]]
    ) -> tuple[NDArray[np.float32], float, bool, bool, dict[str, Any]]:
        """The step of ``n_joints`` torques (N·m): :func:`~panda_ilc_env.steps.apply_input`,
        ``mj_step``, :func:`~panda_ilc_env.steps.record_sample` (the arithmetic a compiled loop
        runs too), then the reward and ``info`` from the recorded sample."""
        if not finite(a):
            raise InvalidActionError(f"action must be finite, got {a}: it was not applied")
        arrays = self._arrays
        k = self.step_index
        clip = apply_input(arrays, k, a)
        mujoco.mj_step(self.model, self.data)
        k1 = k + 1
        self.step_index = k1
        if self._did_diverge(k1):
            return self._diverged(k1, clip)
        record_sample(arrays, k1)
        return self._finish_step(k1, clip)

    def _finish_step(
        self, k1: int, clip: float
    ) -> tuple[NDArray[np.float32], float, bool, bool, dict[str, Any]]:
        """The step's result from sample ``k1`` (recorded) and its excess over the box (N·m)."""
        reward, _, _, info = self._step_info(k1, clip)
        truncated = k1 >= self.horizon
        if truncated:
            info["episode_metrics"] = self._finish("complete", k1)
        return self._obs_rows[k1].copy(), reward, False, truncated, info

    def _env_arrays(self) -> EnvArrays:
        """This iteration's :class:`~panda_ilc_env.stage.EnvArrays` (views of the buffers)."""
        return EnvArrays(
            joint_index=self._idx,
            torque_limit=self._hi,
            qpos=self._qpos,
            qvel=self._qvel,
            ctrl=self._ctrl,
            qfrc_applied=self._qfrc,
            disturbance=self._dist,
            disturbed=self.disturbance > 0.0,
            position=self._y,
            measured_position=self._y_meas,
            measured_velocity=self._v_meas,
            position_noise=self._pos_noise,
            velocity_noise=self._vel_noise,
            noisy=self.measurement_noise > 0.0,
            upper=self._up,
            lower=self._low,
            violation=self._violation,
            applied=self._u,
            observation=self._obs_rows,
            observation_low=self._head_lo,
            observation_high=self._head_hi,
            q_columns=self._q_cols,
            qd_columns=self._qd_cols,
        )

    def fusion_stage(self) -> EnvStage | None:
        """This iteration's buffers and hooks for a compiled control loop (:mod:`agents.loop`),
        or None when the step is not this class's MuJoCo step (a subclass that overrides it,
        such as the robot env) or no iteration is running."""
        if self._finished or {"step", "_advance"} & vars(self).keys():
            return None
        if (
            type(self)._advance is not PandaILCEnv._advance
            or type(self).step is not PandaILCEnv.step
        ):
            return None
        return EnvStage(
            arrays=self._arrays,
            model_address=int(self.model._address),
            data_address=int(self.data._address),
            dt=self.dt,
            horizon=self.horizon,
            resume=self._resume_at,
            did_diverge=self._did_diverge,
            diverged=self._diverged_at,
            step_info=self._step_info,
            span_terms=self._span_terms,
            step_index=self.step_index,
        )

    def _resume_at(self, k: int) -> None:
        self.step_index = k

    def _step_info(self, k1: int, clip: float) -> tuple[float, float, float, dict[str, Any]]:
        """Reward, its two terms and ``info`` of the step that led to sample ``k1`` (already
        recorded; not the last of the iteration), as :meth:`step` computes them."""
        r_track, r_effort = step_rewards(self._reward, self._arrays, self._ref, k1)
        info = self._step_info_dict(k1, float(self._violation[k1]), r_track, r_effort, clip)
        return r_track + r_effort, r_track, r_effort, info

    def _span_terms(self, k_from: int, k_to: int) -> SpanTerms:
        """The reward terms, costs and violations of the steps to samples ``k_from..k_to`` at
        once (:func:`~panda_ilc_env.reward.span_terms`)."""
        return span_terms(self._reward, self._arrays, self._ref, k_from, k_to)

    def _diverged_at(
        self, k1: int, clip: float
    ) -> tuple[NDArray[np.float32], float, bool, bool, dict[str, Any]]:
        self.step_index = k1
        return self._diverged(k1, clip)

    def _step_info_dict(
        self, k1: int, viol: float, r_track: float, r_effort: float, clip: float
    ) -> dict[str, Any]:
        """A step's ``info`` (docs/method_env.md, "Words"): ``viol`` (rad) is sample ``k1``'s
        distance past a bound of the recorded position (0 inside)."""
        true = self.records_true_position
        return {
            "iteration": self.iteration,
            "step": k1,
            "cost": 1.0 if viol > self.violation_tolerance else 0.0,
            "constraint_values": self._constraints.values(self._y[k1], k1),
            "violation": viol,
            "true_violation": viol if true else math.nan,
            "measured_violation": (
                measured_violation(self._arrays, k1) if true and self.measurement_noise else viol
            ),
            "reward_tracking": r_track,
            "reward_effort": r_effort,
            "action_clipped": bool(clip > 0.0),
            "action_excess": float(clip),
        }

    def _did_diverge(self, k1: int) -> bool:
        """Whether MuJoCo flagged this step as unstable (it then resets mjData itself)."""
        # A reset sets the time back to 0 before the step advances it by dt, so a time jump is the
        # cheap test; in the first step that jump is invisible, so read the warning counters.
        if abs(self.data.time - k1 * self.dt) >= 0.5 * self.dt:
            return True
        return k1 == 1 and self._divergence_warnings() > 0

    def _divergence_warnings(self) -> int:
        w = self.data.warning
        return sum(int(w[i].number) for i in _DIVERGENCE_WARNINGS)

    def render(self) -> NDArray[np.uint8] | None:
        """An RGB frame (uint8, ``height x width x 3``) from the "overview" camera.

        Raises:
            RenderingUnavailableError: no OpenGL context (the message gives the fix).
        """
        if self.render_mode is None:
            gym.logger.warn("render() called without render_mode; use render_mode='rgb_array'")
            return None
        if self._renderer is None:
            self._renderer = FrameRecorder(self.model, width=self.width, height=self.height)
        return self._renderer.frame(self.data)

    def close(self) -> None:
        """Free the renderer (if one was created) and restore the nominal hand mass."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        if self.payload_mass > 0.0:
            self._set_payload(0.0)

    # ------------------------------------------------------------------ internals
    def _start_iteration(self) -> None:
        m, d, rng = self.model, self.data, self.np_random
        T, n = self.horizon, self.n_joints
        mujoco.mj_resetData(m, d)
        qpos0 = self.initial_qpos.copy()
        if self.initial_state_noise > 0.0:
            qpos0[self._idx] += rng.normal(0.0, self.initial_state_noise, n)
        d.qpos[:] = qpos0
        if self.payload_mass > 0.0:
            self._set_payload(float(rng.uniform(0.0, self.payload_mass)))
        if self.measurement_noise > 0.0:
            self._pos_noise[:] = rng.normal(0.0, self.measurement_noise, (T + 1, n))
            self._vel_noise[:] = rng.normal(0.0, self.measurement_noise * 10.0, (T + 1, n))
        if self.disturbance > 0.0:
            amp = rng.uniform(0.0, self.disturbance, n)
            freq = rng.uniform(0.1, 0.5, n)
            phase = rng.uniform(0.0, 2 * np.pi, n)
            t = self.task.time[:T, None]
            self._dist[:] = amp * np.sin(2 * np.pi * freq * t + phase)
        mujoco.mj_forward(m, d)
        self._begin_samples(d.qpos[self._idx], d.qvel[self._idx])

    def _begin_samples(self, q: NDArray[np.float64], v: NDArray[np.float64]) -> None:
        """Clear the iteration's buffers and put sample 0 (position q in rad, velocity v in
        rad/s of the controlled joints) in them and in the first observation."""
        n = self.n_joints
        self._y[:] = np.nan
        self._y_meas[:] = np.nan
        self._v_meas[:] = np.nan
        self._u[:] = np.nan
        self._violation[:] = 0.0
        self._y[0] = q
        self._y_meas[0] = q + self._pos_noise[0]
        self._v_meas[0] = v + self._vel_noise[0]
        self.step_index = 0
        self._finished = False
        self._unstable = False
        self._metrics = None
        self._fill_task_observation(self.memory.last())
        self._obs_rows[0, :n] = self._y_meas[0]
        self._obs_rows[0, n : 2 * n] = self._v_meas[0]
        head = self._obs_rows[0, : 2 * n]
        np.clip(head, self._head_lo, self._head_hi, out=head)

    def _set_payload(self, mass: float) -> None:
        """Put ``mass`` kg at the hand's centre of mass, on top of the nominal hand mass.

        The point mass adds no rotational inertia about the hand's centre of mass. MuJoCo's
        dynamics (inertia, Coriolis, gravity compensation: the payload is compensated too, as
        when it is entered in Franka's controller) read ``body_mass`` at every step;
        ``mj_setConst`` (~15 µs) recomputes the constants derived from it (``body_subtreemass``,
        ``dof_invweight0``) as the compiler would. It leaves ``qpos_spring`` (the holding
        controller's set-point) alone and works on a scratch ``mjData``.
        """
        m = self.model
        m.body_mass[self._hand_body] = self._hand_mass + mass
        mujoco.mj_setConst(m, self._const_scratch)
        self.payload = mass

    def _fill_task_observation(self, prev: IterationRecord | None) -> None:
        """Precompute the task part of every observation of this iteration."""
        start = self.initial_qpos[self._idx]
        y_prev = u_prev = None
        if prev is not None:
            y_prev = np.where(np.isfinite(prev.output), prev.output, start)
            u_prev = prev.input
        fill_task_rows(
            self._obs_rows, self.observation_layout, self._obs_box, self.preview_steps,
            TaskRows(self.task.reference, self._obs_upper, self._obs_lower, start),
            y_prev, u_prev,
        )  # fmt: skip

    def _observation(self) -> NDArray[np.float32]:
        """A copy of the observation at the current step (rows are filled as the steps run)."""
        return self._obs_rows[self.step_index].copy()

    def _reset_info(self) -> dict[str, Any]:
        # the start pose is inside the bounds (build_profile checks it): no cost, no violation
        return {
            "iteration": self.iteration,
            "step": 0,
            "cost": 0.0,
            "constraint_values": self._constraints.values(self._y[0], 0),
            "violation": 0.0,
            "true_violation": 0.0 if self.records_true_position else math.nan,
            "measured_violation": 0.0,
        }

    def _diverged(
        self, k1: int, clip: float
    ) -> tuple[NDArray[np.float32], float, bool, bool, dict[str, Any]]:
        """MuJoCo diverged (and may have reset itself): end the iteration, flag it, keep no data.

        ``clip`` is the step's action excess over the torque box (N·m), reported as in a normal
        step."""
        warnings = {
            mujoco.mjtWarning(w).name: int(self.data.warning[w].number)
            for w in _DIVERGENCE_WARNINGS
        }
        self._unstable = True
        self._y[k1:] = np.nan
        self._y_meas[k1:] = np.nan
        self._v_meas[k1:] = np.nan
        metrics = self._finish("unstable", k1)
        # Hold the last good observation rather than MuJoCo's reset state.
        obs = self._obs_rows[k1 - 1].copy()
        info = {
            "iteration": self.iteration,
            "step": k1,
            "cost": 0.0,
            # no sample: the state MuJoCo reset itself to is not the plant's
            "constraint_values": np.full(len(self.constraint_names), math.nan),
            "violation": 0.0,
            "true_violation": math.nan,
            "measured_violation": math.nan,
            "reward_tracking": 0.0,
            "reward_effort": 0.0,
            "action_clipped": bool(clip > 0.0),
            "action_excess": float(clip),
            "unstable": True,
            "mujoco_warnings": warnings,
            "episode_metrics": metrics,
        }
        return obs, 0.0, False, True, info

    def _finish(self, status: str, length: int) -> dict[str, float]:
        """Compute the iteration's metrics and store it in the memory."""
        metrics = self.compute_metrics(length)
        self.memory.append(
            make_record(
                iteration=self.iteration,
                status=status,
                length=length,
                output=self._y_meas,
                velocity=self._v_meas,
                input=self._u,
                reference=self.task.reference,
                upper=self.task.upper,
                lower=self.task.lower,
                metrics=metrics,
            )
        )
        self._finished = True
        self._metrics = metrics
        return metrics

    def compute_metrics(self, length: int | None = None) -> dict[str, float]:
        """Metrics of the current iteration over samples 1..length (:data:`METRIC_KEYS`, on the
        recorded and the measured position: :func:`~panda_ilc_env.metrics.iteration_metrics`)."""
        L = self.step_index if length is None else length
        if L < 1:
            raise RuntimeError("no step has been taken in this iteration")
        return iteration_metrics(
            self._arrays, self._ref, self.task.conflict, L, self.violation_tolerance,
            self.records_true_position,
        )  # fmt: skip

    # ------------------------------------------------------------------ conveniences
    @property
    def time(self) -> float:
        """Time (s) since the start of the iteration."""
        return self.step_index * self.dt

    def trajectory(self) -> dict[str, NDArray[np.float64]]:
        """Copies of the current iteration's buffers so far (true output, measured, input)."""
        k = self.step_index
        return {
            "time": self.task.time[: k + 1].copy(),
            "output_true": self._y[: k + 1].copy(),
            "output": self._y_meas[: k + 1].copy(),
            "velocity": self._v_meas[: k + 1].copy(),
            "input": self._u[:k].copy(),
            "reference": self.task.reference[: k + 1].copy(),
            "upper": self.task.upper[: k + 1].copy(),
            "lower": self.task.lower[: k + 1].copy(),
        }

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_renderer"] = None
        for name in ("_qpos", "_qvel", "_ctrl", "_qfrc", "_arrays"):
            del state[name]  # views: rebound to the unpickled arrays in __setstate__
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._bind_views()
