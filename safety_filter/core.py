"""The DHI-CBF safety filter without gymnasium: one call per control step.

::

    f = DHICBFFilter(n_joints=1, dt=1e-3, u_min=-0.7, u_max=0.7)
    f.start_iteration(upper=w_d, lower=None, position=q0)      # (T+1, n) rad, or (n,) constants
    for k in range(T):
        u, rec = f.filter(k, nominal, position, velocity)      # N·m, FilterRecord
        robot.apply(u)
    f.end_iteration()

The step itself (observer, rows, QP, record) is :func:`safety_filter.step.filter_step`, one
source that the Python backend runs as written and the numba backend compiles. This module
checks the inputs, keeps the iteration's life cycle and makes the *plan* the rows read
(docs/method_filter.md):

* **Capacity** -- the deceleration each joint can rely on, ``b_lo·|u_lim| − c_max`` per bound,
  a lower confidence bound; a fraction plans the braking curve α_1, another the envelope.
* **Look-ahead** -- the bound replaced by the tightest envelope the joint can follow
  (:func:`~safety_filter.envelope.upper_envelope`), once per plan (reused while the bound and
  the deceleration are unchanged, :mod:`safety_filter.planning`).
* **Identification** -- the model's (:mod:`safety_filter.model`), between steps.

Model-free: the filter sees only the measurements passed to :meth:`DHICBFFilter.filter`, the
bounds, time and what it sent itself. The paper's method as printed is
:mod:`safety_filter.paper`.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from safety_filter.backends import awaits_compiled, compiled_state, resolve_backend
from safety_filter.barrier import BrakingCurve
from safety_filter.constraints import Constraint
from safety_filter.envelope import StartCheck, check_start
from safety_filter.errors import (
    ConfigurationError,
    InvalidMeasurementError,
    InvalidNominalError,
    SafetyFilterWarning,
)
from safety_filter.kinematics import Kinematics
from safety_filter.model import DataDrivenModel, JointModel, StepArrays
from safety_filter.options import (
    ALPHA1_CHOICES,
    AXES,
    ORDERS,
    VELOCITY_SOURCES,
    FilterOptions,
    VelocitySource,
    options_from,
)
from safety_filter.planning import EnvelopeCache, bounds_array, recedes, slope_table
from safety_filter.state import (
    COUNTERS,
    CURVE_BRAKING,
    CURVE_LINEAR,
    StepConfig,
    StepResult,
    output_views,
)
from safety_filter.step import filter_step, filter_step_arrays
from safety_filter.task_stage import TaskSpaceInfo, make_stage

__all__ = [
    "ALPHA1_CHOICES",
    "AXES",
    "ORDERS",
    "STATUSES",
    "VELOCITY_SOURCES",
    "DHICBFFilter",
    "FilterFactory",
    "FilterRecord",
    "FilterStage",
    "PlantEstimate",
    "VelocitySource",
    "as_vector",
]

_RESULT = tuple.__new__  # names a plain result tuple without NamedTuple.__new__'s frame

STATUSES = ("unconstrained", "optimal", "infeasible")
""":attr:`FilterRecord.status` by the step's worst QP code (0, 1, 2)."""


class FilterStage(NamedTuple):
    """What a compiled control loop needs from a filter on the numba backend
    (:meth:`DHICBFFilter.fusion_stage`): the step's arrays and the Python work between runs
    of compiled steps."""

    n: int
    """Joints."""
    k: int
    """The next step the filter expects."""
    measured_velocity: bool
    """Whether the step reads the measured velocity (else it estimates it)."""
    prepare: Callable[[], tuple[Any, ...]]
    """Before a run of compiled steps: re-tune when due; the step's arrays
    (:meth:`safety_filter.model.StepArrays.arrays`)."""
    absorb: Callable[[StepResult], None]
    """After one: the refit / re-plan / re-tune the last step asks for."""
    record: Callable[[Any, Any, StepResult], FilterRecord]
    """The :class:`FilterRecord` of a compiled step from its output arrays and result."""
    resume: Callable[[int, int], None]
    """Hand back at step k with the count of infeasible steps the compiled run took."""
    model_arrays: Any = None
    """A model that reads its state before each step (``observes`` False) and can do so in
    compiled code: its ``loop_arrays()`` (the oracle, :mod:`safety_filter.comparators`)."""


class FilterRecord(NamedTuple):
    """What the filter did at one step.

    Attributes:
        nominal: Ξ (N·m), the incoming action.
        applied: the safe input (N·m).
        correction: ``applied - nominal`` (N·m).
        gammas: ``(3, 2, n)``: Γ_0 = h (rad; to the envelope, at the worst-case state), Γ_1
            (rad/s) and the enforced value at the applied input: Γ_2 (rad/s²); with
            ``order=1`` Γ_1(k+1) (rad/s); with ``axis="iteration"`` the margin
            h(k+1) − (1 − α) h_{i−1}(k+1) (rad). Row 0 the upper bounds, row 1 the lower ones
            (NaN where there is no bound).
        active: ``(2, n)`` whether each row binds.
        status: "optimal" (a row binds), "unconstrained" or "infeasible" (fallback applied).
        fallback: True when the max-min fallback was applied (barrier and torque box conflict).
        solver: "exact" (the closed form; every row of this filter is separable).
        task: what the task-space stage did (:class:`~safety_filter.task_stage.TaskSpaceInfo`:
            each constraint's margin in m, the rows that acted), None without constraints.
    """

    nominal: NDArray[np.float64]
    applied: NDArray[np.float64]
    correction: NDArray[np.float64]
    gammas: NDArray[np.float64]
    active: NDArray[np.bool_]
    status: str
    fallback: bool
    solver: str
    task: TaskSpaceInfo | None = None

    def as_info(self) -> dict[str, Any]:
        """The record as the ``info["safety_filter"]`` dict of the wrapper (with
        ``"task_space"`` when the filter has constraints)."""
        info = {
            "nominal": self.nominal,
            "applied": self.applied,
            "correction": self.correction,
            "gamma": self.gammas,
            "active": self.active,
            "status": self.status,
            "fallback": self.fallback,
            "solver": self.solver,
        }
        if self.task is not None:
            info["task_space"] = self.task.as_info()
        return info


def make_record(flat: NDArray[np.float64], active: NDArray[np.bool_], worst: int) -> FilterRecord:
    """The :class:`FilterRecord` over a step's output arrays (``9n`` floats, ``(2, n)`` flags)."""
    n = active.shape[1]
    return FilterRecord(
        flat[n : 2 * n],
        flat[:n],
        flat[2 * n : 3 * n],
        flat[3 * n :].reshape(3, 2, n),
        active,
        STATUSES[worst],
        worst == 2,
        "exact",
    )


class PlantEstimate(NamedTuple):
    """What the filter currently relies on, per joint (arrays of shape (n,), or (2, n) per bound:
    row 0 braking away from the upper bound, row 1 from the lower one).

    Attributes:
        b: point estimate of the input gain (rad/s² per N·m).
        b_low, b_high: its confidence interval (the prior range until identified).
        capacity: deceleration the joint can rely on braking toward each bound (rad/s²), (2, n).
        braking: deceleration the braking curve plans with (rad/s²), (2, n).
        envelope: curvature the look-ahead envelope allows (rad/s²), (2, n); its capacity also
            counts the residual met moving away from the bound (following a falling one).
        noise: position noise σ used (rad).
        resolution: encoder resolution seen (rad; 0 for a continuous sensor).
        delay: input delay assumed (steps).
        identified: whether b comes from data (False: the prior).
    """

    b: NDArray[np.float64]
    b_low: NDArray[np.float64]
    b_high: NDArray[np.float64]
    capacity: NDArray[np.float64]
    braking: NDArray[np.float64]
    envelope: NDArray[np.float64]
    noise: NDArray[np.float64]
    resolution: NDArray[np.float64]
    delay: int
    identified: NDArray[np.bool_]


def as_vector(value: Any, n: int, what: str, error: type[Exception]) -> list[float]:
    """n finite real numbers as floats; anything else raises ``error`` naming the problem."""
    tv = type(value)
    if tv is np.ndarray and value.shape == (n,) and value.dtype.kind == "f":
        x = value.tolist()
        total = sum(x)
        if total - total == 0:  # NaN/inf make the sum NaN/inf
            return list(x)
        raise error(f"{what} must be finite, got {value!r}")
    if n == 1 and tv is float:
        if value - value == 0:
            return [value]
        raise error(f"{what} must be finite, got {value!r}")
    if isinstance(value, bool | np.bool_ | str | bytes):
        raise error(f"{what} must be {n} real numbers, got {value!r}")
    if tv is np.ndarray and value.shape == (n,) and value.dtype.kind in "iu":
        x = value.tolist()
    else:
        arr = np.asarray(value)
        if arr.dtype.kind not in "fiu" or arr.dtype == np.bool_:
            raise error(f"{what} must be {n} real numbers, got {value!r} (dtype {arr.dtype})")
        if arr.shape != (n,) and not (n == 1 and arr.shape == ()):
            raise error(f"{what} must have shape ({n},), got shape {arr.shape}")
        x = arr.reshape(n).tolist()
    total = sum(x)
    if total - total != 0:  # NaN/inf make the sum NaN/inf
        raise error(f"{what} must be finite, got {value!r}")
    return [float(v) for v in x]


class DHICBFFilter:
    """Model-free DHI-CBF safety filter (paper eqs. 26-30), safe under noisy, quantised and
    delayed sensing on plants it was not tuned for; gymnasium-free.

    Args:
        n_joints: number of controlled joints n.
        dt: control period (s).
        u_min, u_max: input box (N·m), a number or one per joint.
        options: a :class:`~safety_filter.options.FilterOptions`; or give its fields as
            keyword arguments (unknown ones raise
            :class:`~safety_filter.errors.ConfigurationError` listing the valid ones). The
            options and their meaning: docs/method_filter.md, "Options".
        model: the joint model the rows are built on (:class:`~safety_filter.model.JointModel`);
            None builds the data-driven one from the options (the privileged MuJoCo oracle is
            :class:`~safety_filter.comparators.OracleModel`).
        constraints: task-space constraints (:class:`~safety_filter.constraints.HalfSpace`,
            ``Sphere``, ``Box``) kept beside the joint bounds (:mod:`safety_filter.task_stage`).
        kinematics: with constraints, a :class:`~safety_filter.kinematics.Kinematics` (q, v ->
            each site's p, J, J̇v, J̇) serving their sites.
    """

    def __init__(
        self,
        n_joints: int,
        dt: float,
        u_min: ArrayLike,
        u_max: ArrayLike,
        *,
        options: FilterOptions | None = None,
        model: JointModel | None = None,
        constraints: Sequence[Constraint] | None = None,
        kinematics: Kinematics | None = None,
        **kwargs: Any,
    ) -> None:
        if isinstance(n_joints, bool) or not (
            isinstance(n_joints, int | np.integer) and n_joints >= 1
        ):
            raise ConfigurationError(f"n_joints must be a positive integer, got {n_joints!r}")
        if options is not None and kwargs:
            raise ConfigurationError("give options= or keyword options, not both")
        if options is not None and not isinstance(options, FilterOptions):
            raise ConfigurationError(f"options must be a FilterOptions, got {options!r}")
        opts = options if options is not None else options_from(kwargs)
        n = int(n_joints)
        if isinstance(dt, bool) or not isinstance(dt, int | float | np.integer | np.floating):
            raise ConfigurationError(f"dt must be a number of seconds, got {dt!r}")
        if not (math.isfinite(dt) and dt > 0):
            raise ConfigurationError(f"dt must be a finite number > 0 (s), got {dt!r}")
        opts.check_period(float(dt))
        self.n, self.dt, self.options = n, float(dt), opts
        self.u_min = as_vector(np.broadcast_to(u_min, (n,)), n, "u_min", ConfigurationError)
        self.u_max = as_vector(np.broadcast_to(u_max, (n,)), n, "u_max", ConfigurationError)
        if not all(lo < hi for lo, hi in zip(self.u_min, self.u_max, strict=True)):
            raise ConfigurationError(
                f"need u_min < u_max per joint, got {self.u_min}, {self.u_max}"
            )
        self._backend = resolve_backend(opts.backend)
        # fastpath hook: compiling in the background; the compiled step from the first
        # iteration start after it is ready (_take_compiled_step)
        self._awaits_compiled = self._backend == "python" and awaits_compiled(opts.backend)
        along = opts.axis == "iteration"
        config = StepConfig(
            dt=self.dt,
            alpha2=opts.alpha2,
            confidence=opts.confidence,
            order=opts.order,
            curve=CURVE_BRAKING if opts.alpha1 == "braking" else CURVE_LINEAR,
            along_iterations=along,
            keep=1.0 - float(opts.alpha1) if along else 0.0,
            observes=True if model is None else bool(model.observes),
            return_factor=1.0 / opts.braking_fraction,
            max_hold=opts.max_hold,
            change_steps=opts.change_steps if model is None or model.observes else 0,
        )
        self.arrays = StepArrays(n, config)
        st = self.arrays.joint
        st.u_min[:], st.u_max[:] = self.u_min, self.u_max
        self.model: JointModel = model if model is not None else DataDrivenModel(n, self.dt, opts)
        if getattr(self.model, "n", n) != n:
            raise ConfigurationError(f"model is for {self.model.n} joints, the filter for {n}")
        self.model.bind(self.arrays)
        self.task_space = make_stage(constraints, kinematics, self.dt, self.u_min, self.u_max, opts)
        self._step: Callable[..., StepResult] = self._python_step
        if self._backend == "numba":
            self._use_compiled_step()
        self.iteration = -1
        self.start_checks: list[list[StartCheck]] = []
        self.infeasible_steps = 0
        self._running = False
        self._k_next = 0
        self._time = 0  # control periods from the iteration's start to the last step
        self._held_past = False  # said that the bound table ran out in this iteration
        self._y_this: list[list[float]] = []  # positions measured, per step (axis="iteration")
        self._envelopes = EnvelopeCache()  # re-plans reuse what did not change
        self._upper = self._lower = np.zeros((1, n))
        self._recedes = (np.zeros(n, dtype=bool), np.zeros(n, dtype=bool))
        nan = np.full((2, n), np.nan)
        self._cap, self._braking, self._a_env = nan, nan.copy(), nan.copy()
        self.envelope_upper = self.envelope_lower = np.zeros((1, n))

    @property
    def backend(self) -> str:
        """The implementation of :meth:`filter` in use: "python" or "numba" (read-only; a
        ``backend="auto"`` filter built while the steps compiled in the background changes from
        "python" to "numba" at an iteration start once they are ready)."""
        return self._backend

    def _use_compiled_step(self) -> None:
        from safety_filter.compilation import compiled

        self._compiled_step = compiled(filter_step_arrays)
        self._step = self._numba_step
        self._backend = "numba"

    def _take_compiled_step(self) -> None:
        """fastpath hook: the compiled step from now on if the background compilation is done
        (the same arrays, the same numbers)."""
        state = compiled_state()
        if state == "pending":
            return
        self._awaits_compiled = False
        if state == "ready":
            self._use_compiled_step()

    @property
    def velocity(self) -> VelocitySource:
        """The velocity source option ("auto", "measured" or "estimated")."""
        return self.options.velocity

    # ------------------------------------------------------------------ iteration life cycle
    def start_iteration(
        self,
        upper: Any = None,
        lower: Any = None,
        position: ArrayLike | None = None,
        velocity: ArrayLike | None = None,
        *,
        horizon: int | None = None,
    ) -> None:
        """Begin an iteration.

        Args:
            upper: upper bound w_d (rad): None, a number, ``(n,)`` constants, or ``(T+1, n)``
                samples at t_k = k·dt (+inf where none).
            lower: lower bound w_l (rad), same forms (-inf where none).
            position, velocity: the start state (rad, rad/s), when known: the filter then
                checks that a safe path exists and warns (:class:`SafetyFilterWarning`) with
                when and by how much it expects the bound to be passed if not
                (:attr:`start_checks`); without them the first measurement is checked.
            horizon: T, the iteration's steps, when known: bound samples that end before it
                are refused (without it, a table that runs out has its last sample held, and
                the filter says so once).

        Raises:
            ConfigurationError: bad bounds (shapes, NaN, lower above upper, shorter than
                ``horizon``).
        """
        n = self.n
        up = bounds_array(upper, n, "upper", math.inf)
        lo = bounds_array(lower, n, "lower", -math.inf)
        if up.shape[0] != lo.shape[0]:
            if up.shape[0] == 1:
                up = np.broadcast_to(up, lo.shape).copy()
            elif lo.shape[0] == 1:
                lo = np.broadcast_to(lo, up.shape).copy()
            else:
                raise ConfigurationError(
                    f"upper and lower bounds cover different horizons: {up.shape[0]} and "
                    f"{lo.shape[0]} samples"
                )
        if (lo > up).any():
            raise ConfigurationError(
                "lower bound above upper bound somewhere: the safe set is empty"
            )
        if horizon is not None and 1 < up.shape[0] < int(horizon) + 1:
            raise ConfigurationError(
                f"the bounds have {up.shape[0]} samples, the iteration {int(horizon) + 1} "
                f"(T = {int(horizon)} steps): give the bound at every sample"
            )
        self._held_past = False
        q0 = (
            None
            if position is None
            else as_vector(position, n, "start position", InvalidMeasurementError)
        )
        v0 = (
            None
            if velocity is None
            else as_vector(velocity, n, "start velocity", InvalidMeasurementError)
        )
        if self._awaits_compiled:  # fastpath hook: between iterations, never within one
            self._take_compiled_step()
        self._upper, self._lower = up, lo
        # fixed for the iteration: not recomputed by the re-plans after refits
        self._recedes = (recedes(up, -1.0), recedes(lo, 1.0))
        self.iteration += 1
        self._k_next = 0
        self._time = 0
        self._y_this = []
        self._running = True
        self.model.start_iteration(up.shape[0] if up.shape[0] > 1 else 20000)
        if self.task_space is not None:  # the constraints sampled on the iteration's steps
            self.task_space.start_iteration(horizon, up.shape[0])
        ar = self.arrays
        ar.new_pipe(max(self.options.max_input_delay, self.model.delay) + 2)
        self._plan()
        self._warn_about_capacity()
        self.start_checks = []
        if q0 is not None:
            self._check_start(q0, v0 if v0 is not None else [0.0] * n)

    def _warn_about_capacity(self) -> None:
        """Say when a bound cannot be held: the box leaves no deceleration toward it, or the
        deceleration floor plans with more than the joint can give."""
        msgs = []
        floor = self.options.deceleration_floor
        for r, side, bound in ((0, "upper", self._upper), (1, "lower", self._lower)):
            for j in range(self.n):
                if not np.isfinite(bound[:, j]).any():
                    continue
                cap = float(self._cap[r, j])
                if cap <= 0.0:
                    msgs.append(
                        f"joint {j}: the box [{self.u_min[j]:g}, {self.u_max[j]:g}] N·m leaves no "
                        f"deceleration toward the {side} bound ({cap:.3g} rad/s² at the gain "
                        "and residual relied on): no input can hold it there"
                    )
                elif floor > cap:
                    msgs.append(
                        f"joint {j}: deceleration_floor={floor:g} rad/s² is above the "
                        f"{cap:.3g} rad/s² the joint can rely on toward the {side} bound: the "
                        "braking curve plans with more than it can give"
                    )
        if msgs:
            warnings.warn("; ".join(msgs), SafetyFilterWarning, stacklevel=3)

    def _check_start(self, q0: list[float], v0: list[float]) -> None:
        msgs = []
        for j in range(self.n):
            checks = []
            for row, sign, bound in ((0, 1.0, self._upper[:, j]), (1, -1.0, -self._lower[:, j])):
                cap = float(self._cap[row, j])
                c = check_start(bound, sign * q0[j], sign * v0[j], cap, self.dt)
                checks.append(c)
                if not c.safe:
                    side = "upper" if row == 0 else "lower"
                    msgs.append(
                        f"joint {j}: no safe path under the {side} bound from the start state "
                        f"with the deceleration relied on ({cap:.3g} rad/s²): passed by "
                        f"{c.violation:.3g} rad at t = {c.time:.3f} s; the filter brakes fully "
                        "to minimise it"
                    )
            self.start_checks.append(checks)
        if msgs:
            warnings.warn("; ".join(msgs), SafetyFilterWarning, stacklevel=3)

    def _capacity(self) -> NDArray[np.float64]:
        """(2, n): the deceleration each joint can rely on braking toward each bound (rad/s²)."""
        m, st = self.model, self.arrays.joint
        blo, bhi = st.b_low, st.b_high
        umin, umax = np.array(self.u_min), np.array(self.u_max)
        brake_up = -np.where(umin < 0, blo * umin, bhi * umin)  # decel from u_min
        brake_dn = np.where(umax > 0, blo * umax, bhi * umax)
        # Braking toward a bound meets the motion's own friction, which helps; following a
        # bound that falls (rises) moves the joint away from it, against friction that points
        # the other way: where the bound recedes, the plan relies on the worse.
        falls, rises = self._recedes
        c_up = np.where(falls, np.maximum(m.c_max, m.c_max_receding), m.c_max)
        c_lo = np.where(rises, np.minimum(m.c_min, m.c_min_receding), m.c_min)
        return np.stack([brake_up - np.maximum(c_up, 0.0), brake_dn + np.minimum(c_lo, 0.0)])

    def _plan(self) -> None:
        """Capacity, braking curves and envelopes for the current estimates."""
        o, st = self.options, self.arrays.joint
        cap = self._capacity()
        floor = o.deceleration_floor
        self._cap = cap
        if o.alpha1 == "braking":
            self._braking = np.maximum(floor, o.braking_fraction * cap)
            for r in range(2):
                for j in range(self.n):
                    c = BrakingCurve.make(float(self._braking[r, j]), o.slope)
                    st.curve_h0[r, j], st.curve_two_a[r, j] = c.h0, c.two_a
                    st.curve_c0[r, j], st.curve_s2a[r, j] = c.c0, c.sqrt_two_a
        else:  # a constant gain: no braking curve
            self._braking = np.full((2, self.n), np.nan)
            st.curve_c0[:] = float(o.alpha1)
        self._a_env = np.maximum(floor, o.envelope_fraction * cap)
        if o.look_ahead:
            e_up, e_lo, changed = self._envelopes.envelopes(
                self._upper, self._lower, self._a_env.tolist(), self.dt
            )
        else:  # the rows on the bounds themselves
            e_up, e_lo = self._upper, self._lower
            changed = e_up is not self.envelope_upper or e_lo is not self.envelope_lower
        self.envelope_upper, self.envelope_lower = e_up, e_lo
        if changed or self.arrays.envelope.shape[1] != e_up.shape[0]:
            self.arrays.set_tables(
                e_up, slope_table(e_up, self.dt), e_lo, slope_table(e_lo, self.dt)
            )

    def end_iteration(self) -> None:
        """Close the iteration: its record joins the identification data."""
        if not self._running:
            return
        self._running = False
        if self._y_this:  # the previous iteration of an iteration-domain barrier
            prev = np.array(self._y_this)
            self.arrays.previous = prev
            self.arrays.counters[COUNTERS.previous] = prev.shape[0]
            self._y_this = []
        if self.task_space is not None:
            self.task_space.end_iteration(self.model)
        if self.model.end_iteration():
            self._plan()

    def abandon_iteration(self) -> None:
        """Drop a partial iteration (the env re-runs the same index)."""
        if self._running:
            self._running = False
            self.iteration -= 1
            self._y_this = []
            self.model.abandon_iteration()

    @property
    def estimate(self) -> PlantEstimate:
        """What the filter currently relies on (see :class:`PlantEstimate`)."""
        n, st = self.n, self.arrays.joint
        info = self.model.summary()
        return PlantEstimate(
            np.asarray(info.get("b", np.sqrt(st.b_low * st.b_high))),
            st.b_low.copy(),
            st.b_high.copy(),
            self._cap.copy(),
            self._braking.copy(),
            self._a_env.copy(),
            np.asarray(info.get("noise", np.zeros(n))),
            np.asarray(info.get("resolution", np.zeros(n))),
            int(self.model.delay),
            np.asarray(info.get("identified", np.ones(n, dtype=bool))),
        )

    # ------------------------------------------------------------------ one control step
    def filter(
        self,
        k: int,
        nominal: ArrayLike,
        position: ArrayLike,
        velocity: ArrayLike | None = None,
        *,
        elapsed: int = 1,
    ) -> tuple[NDArray[np.float64], FilterRecord]:
        """The safe input for step k.

        Args:
            k: step index in the iteration (0, 1, …, consecutive).
            nominal: Ξ (N·m), the action of any policy, shape (n,).
            position: measured joint positions y(k) (rad), shape (n,).
            velocity: measured joint velocities (rad/s), or None (estimated from positions).
            elapsed: control periods since the previous step (1; more after late or missed
                cycles of a robot loop, during which the plant held the last input). The
                bound is read at the time since the iteration began, and the observer
                predicts through the missed periods.

        Returns:
            ``(u, record)``: u finite and inside the box, never the unchecked nominal.

        Raises:
            InvalidNominalError: nominal of the wrong shape/type or not finite.
            InvalidMeasurementError: measurement of the wrong shape/type or not finite.
            ConfigurationError: k not an integer.
            RuntimeError: outside an iteration, or k out of order.
        """
        if not self._running:
            raise RuntimeError("call start_iteration() before filter()")
        if k != self._k_next or isinstance(k, bool) or not isinstance(k, int | np.integer):
            if isinstance(k, bool) or not isinstance(k, int | np.integer):
                raise ConfigurationError(f"k must be an integer step index, got {k!r}")
            raise RuntimeError(f"steps must be consecutive: expected k={self._k_next}, got {k}")
        n = self.n
        if isinstance(elapsed, bool) or not isinstance(elapsed, int | np.integer) or elapsed < 1:
            raise ConfigurationError(f"elapsed must be an integer >= 1 (periods), got {elapsed!r}")
        if k == 0 and elapsed != 1:
            raise ConfigurationError("the first step of an iteration has elapsed=1")
        # every input is checked before anything is absorbed: a bad call changes nothing
        xi = as_vector(nominal, n, "nominal", InvalidNominalError)
        ys = as_vector(position, n, "position", InvalidMeasurementError)
        source = self.options.velocity
        if velocity is not None and source != "estimated":
            vs: list[float] | None = as_vector(velocity, n, "velocity", InvalidMeasurementError)
        elif velocity is None and source == "measured":
            raise InvalidMeasurementError('velocity="measured" needs a velocity every step')
        else:
            vs = None
        self._k_next = k + 1
        self._time = 0 if k == 0 else self._time + int(elapsed)
        st, counters = self.arrays.joint, self.arrays.counters
        st.nominal[:], st.position[:] = xi, ys
        if vs is not None:
            st.velocity[:] = vs
        counters[COUNTERS.step] = self._time
        counters[COUNTERS.elapsed] = int(elapsed)
        if k == 0 and not self.start_checks:  # no start state was given: the first measurement
            self._check_start(ys, vs if vs is not None else [0.0] * n)
        last = self._upper.shape[0] - 1
        if 0 < last < self._time + 1 and not self._held_past:
            self._held_past = True
            warnings.warn(
                f"the bounds cover {last + 1} samples and step {k} reaches past them: their last "
                "sample is held (give the bound at every sample of the iteration)",
                SafetyFilterWarning,
                stacklevel=2,
            )
        counters[COUNTERS.has_velocity] = vs is not None
        if elapsed > 1 and hasattr(self.model, "note_gap"):
            self.model.note_gap()
        if self.options.axis == "iteration":
            self._y_this.append(ys)
        self.model.before_step(vs is not None)
        flat = np.empty(9 * n)
        active = np.empty((2, n), dtype=np.bool_)
        if self.task_space is None:
            result, task = self._step(flat, active), None
        else:  # the joint rows' intervals, the task rows, one coupled QP
            result, task = self.task_space.step(self.arrays, flat, active, self.model)
        self._absorb(result)
        rec = make_record(flat, active, int(result.worst))
        return rec.applied, rec if task is None else rec._replace(task=task)

    def _python_step(self, flat: NDArray[np.float64], active: NDArray[np.bool_]) -> StepResult:
        ar = self.arrays
        return filter_step(
            ar.joint, ar.counters, ar.sent, ar.tables, ar.record, ar.step_config,
            output_views(flat, active),
        )  # fmt: skip

    def _numba_step(self, flat: NDArray[np.float64], active: NDArray[np.bool_]) -> StepResult:
        # the compiled entry returns the result's fields as a plain tuple
        step: Any = self._compiled_step
        return _RESULT(StepResult, step(*self.arrays.arrays(), flat, active))

    def _absorb(self, result: StepResult) -> None:
        """After a step (run here or in a compiled loop): count it, refit and re-plan when
        due."""
        if result.worst == 2:
            self.infeasible_steps += 1
        if self.model.after_step(result):
            self._plan()

    def fusion_stage(self) -> FilterStage | None:
        """The compiled step's hooks for a compiled control loop (:mod:`agents.loop`) from the
        next step of the running iteration on (``FilterStage.k``), or None (backend "python",
        no iteration running, a model that must run Python before every step, the
        iteration-axis barrier, a subclass with its own step).

        The loop runs :func:`safety_filter.step.filter_step` itself, with the velocity as the
        wrapper passes it (``velocity != "estimated"``: measured, else estimated)."""
        if self._backend != "numba" or not self._running:
            return None
        if type(self).filter is not DHICBFFilter.filter:
            return None
        loop_arrays = getattr(self.model, "loop_arrays", None)  # a model read compiled
        if not self.model.observes and not callable(loop_arrays):
            return None
        if self.task_space is not None:  # the task-space stage runs in Python
            return None
        if self.options.axis == "iteration":  # the step's positions are kept in Python
            return None
        has_vs = self.options.velocity != "estimated"

        def prepare() -> tuple[Any, ...]:
            self.model.before_step(has_vs)
            c = self.arrays.counters
            c[COUNTERS.has_velocity] = has_vs
            c[COUNTERS.elapsed] = 1  # a simulated loop never misses a cycle
            return self.arrays.arrays()

        def absorb(result: StepResult) -> None:
            # the infeasible steps of a compiled run are counted by resume()
            if self.model.after_step(result):
                self._plan()

        def resume(k: int, infeasible: int) -> None:
            self._k_next = k
            self._time = k - 1  # the time of the last step taken (a simulated loop: k steps)
            self.infeasible_steps += infeasible

        return FilterStage(
            n=self.n,
            k=int(self._k_next),
            measured_velocity=has_vs,
            prepare=prepare,
            absorb=absorb,
            record=lambda flat, active, result: make_record(flat, active, int(result.worst)),
            resume=resume,
            model_arrays=None if self.model.observes or loop_arrays is None else loop_arrays(),
        )

    def observe_next(self, position: ArrayLike) -> None:
        """Optional: the measurement after the last step of an iteration (completes the record
        used for identification; the wrapper passes it)."""
        y = as_vector(position, self.n, "position", InvalidMeasurementError)
        self.model.observe_next(y)
        if self.task_space is not None:
            self.task_space.observe_next(y)


class FilterFactory:
    """Picklable factory of a filter core from an unwrapped PandaILC-v0 env (n joints, dt, the
    box ``±torque_limit``, and the env's ``input_delay`` and ``max_hold`` when it has them and
    they are not given); options are validated at construction.

    Args:
        core_class: the core to build (:class:`DHICBFFilter` or a class with its signature).
        **kwargs: options of the core.
    """

    def __init__(self, core_class: type = DHICBFFilter, **kwargs: Any) -> None:
        self.core_class = core_class
        self.kwargs = kwargs
        if core_class is DHICBFFilter:
            self.options: FilterOptions | None = options_from(kwargs)
        else:
            self.options = None
            core_class(1, 1e-3, -1.0, 1.0, **kwargs)  # validates the options now

    def __call__(self, base: Any) -> Any:
        tl = np.asarray(base.torque_limit, dtype=np.float64)
        if self.options is None:
            return self.core_class(base.n_joints, base.dt, -tl, tl, **self.kwargs)
        opts = self.options
        # an env that knows its loop says so: its input delay (a robot through libfranka: one
        # cycle) and how long an action may be held (franky's watchdog: 50 cycles)
        for name in ("input_delay", "max_hold"):
            value = getattr(base, name, None)
            if (
                name not in self.kwargs
                and isinstance(value, int | np.integer)
                and not isinstance(value, bool)
                and value > (0 if name == "input_delay" else 1)
            ):
                opts = opts.replace(**{name: int(value)})
        return DHICBFFilter(base.n_joints, base.dt, -tl, tl, options=opts, **self.extra(base))

    def extra(self, base: Any) -> dict[str, Any]:
        """More arguments of the core built for ``base`` (a subclass: constraints and their
        kinematics); none here."""
        return {}
