"""The DHI-CBF safety filter without gymnasium: one call per control step.

::

    f = DHICBFFilter(n_joints=1, dt=1e-3, u_min=-0.7, u_max=0.7)
    f.start_iteration(upper=w_d, lower=None, position=q0)      # (T+1, n) rad, or (n,) constants
    for k in range(T):
        u, rec = f.filter(k, nominal, position, velocity)      # N·m, FilterRecord
        robot.apply(u)
    f.end_iteration()

One step, built from named pieces (docs/method_filter.md):

1. **Sensing** -- the position noise σ from the third differences of the measurements, the
   encoder resolution from the smallest step seen, a measured velocity's noise from its second
   differences (:mod:`safety_filter.estimation`).
2. **State** -- a fixed-gain Kalman observer on (q, v, a) per joint, re-tuned when σ moves; its
   posterior standard deviations, times ``confidence``, are the margins: the barrier is
   evaluated at the worst state the data allow.
3. **Data model** -- the next acceleration is the observed one plus ``b·Δu`` with b in a
   confidence interval ``[b_lo, b_hi]`` (the incremental, model-free form of the paper's
   eq. 3 in time), and inputs still in the pipe when the plant applies them late (input delay).
   b and the residual acceleration are identified from the filter's own record by an
   output-error regression (:func:`~safety_filter.estimation.identify_gain`), starting from a
   wide documented prior and refitted every ``refit_interval`` steps.
4. **Capacity** -- the deceleration the joint can rely on, ``b_lo·|u_lim| − c_max`` per bound,
   a lower confidence bound; a fraction plans the braking curve α_1, another the envelope.
5. **Look-ahead** -- the bound replaced by the tightest envelope the joint can follow
   (:func:`~safety_filter.envelope.upper_envelope`), once per plan (reused while the bound and
   the deceleration are unchanged, :mod:`safety_filter.planning`).
6. **Barrier rows** -- eq. 26 with Δ a rate: ``Γ_1 = ḣ + α_1(h)`` (α_1 the braking curve),
   ``Γ_2(k) = (Γ_1(k+1) − Γ_1(k))/dt + α_2 Γ_1(k) ≥ 0``, monotone in the predicted ``h(k+1)``,
   so each row is a bound on u in closed form (:class:`~safety_filter.barrier.BrakingCurve`).
7. **QP** -- eq. 30 separates per joint: the nominal projected on an interval, with the max-min
   fallback when the rows and the box conflict (:func:`~safety_filter.qp.project_interval`).

Model-free: the filter sees only the measurements passed to :meth:`DHICBFFilter.filter`, the
bounds, time and what it sent itself. The paper-literal readings live in
:mod:`safety_filter.v1`.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from typing import Any, Literal, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from safety_filter.backends import Backend, resolve_backend
from safety_filter.barrier import BrakingCurve, LinearCurve
from safety_filter.envelope import StartCheck, check_start
from safety_filter.errors import (
    ConfigurationError,
    InvalidMeasurementError,
    InvalidNominalError,
    SafetyFilterWarning,
)
from safety_filter.model import DataDrivenModel, JointModel
from safety_filter.planning import EnvelopeCache
from safety_filter.qp import balance_rows, project_interval

__all__ = [
    "ALPHA1_CHOICES",
    "AXES",
    "ORDERS",
    "VELOCITY_SOURCES",
    "DHICBFFilter",
    "FilterFactory",
    "FilterRecord",
    "FilterStage",
    "PlantEstimate",
    "VelocitySource",
]

VelocitySource = Literal["auto", "measured", "estimated"]
VELOCITY_SOURCES: tuple[str, ...] = ("auto", "measured", "estimated")
AXES: tuple[str, ...] = ("time", "iteration")
"""Valid ``axis`` of :class:`DHICBFFilter`: the barrier's difference along time or iterations."""
ORDERS: tuple[int, ...] = (1, 2)
"""Valid ``order`` of :class:`DHICBFFilter`: 1 (first-order CBF) or 2 (the default)."""
ALPHA1_CHOICES = '"braking" (the default) or a constant gain > 0 in 1/s'
"""What ``alpha1`` of :class:`DHICBFFilter` accepts."""

_STATUS = ("unconstrained", "optimal", "infeasible")


class FilterStage(NamedTuple):
    """The hooks a compiled control loop needs from a filter on the numba backend (see
    :meth:`DHICBFFilter.fusion_stage`; the step itself is
    :func:`safety_filter.kernel.step_kernel`)."""

    n: int
    """Joints."""
    k: int
    """The next step the filter expects."""
    measured_velocity: bool
    """Whether the step reads the measured velocity (else it estimates it)."""
    prepare: Callable[[], tuple[Any, ...]]
    """Before a run of kernel steps: re-tune when due; the arrays (S, sent, tables, R, iv, C)."""
    absorb: Callable[[int], None]
    """After one: the refit / re-plan / re-tune its last step's code asks for (< 0: none ran)."""
    record: Callable[[Any, int], FilterRecord]
    """The :class:`FilterRecord` of a kernel step from its flat output and code."""
    resume: Callable[[int, int], None]
    """Hand back at step k with the count of infeasible steps the kernel ran."""


class FilterRecord(NamedTuple):
    """What the filter did at one step.

    Attributes:
        nominal: Ξ (N·m), the incoming action.
        applied: the safe input (N·m).
        correction: ``applied - nominal`` (N·m).
        gammas: ``(m+1, 2, n)``: Γ_0 = h (rad; for the default filter to the envelope, at the
            worst-case state), Γ_1 … Γ_{m-1} and the enforced Γ_m at the applied input (Γ_j in
            rad/s^j; per sample in the literal readings of :mod:`safety_filter.v1`); row 0 the
            upper bounds, row 1 the lower ones (NaN where there is no bound). m = 2 here; with
            ``order=1`` the array keeps its shape (3, 2, n) and its last entry is the enforced
            first-order value Γ_1(k+1) (rad/s) at the applied input; with ``axis="iteration"``
            the enforced margin h(k+1) − (1 − α) h_{i−1}(k+1) (rad) there.
        active: ``(2, n)`` whether each row binds.
        status: "optimal" (a row binds), "unconstrained" or "infeasible" (fallback applied).
        fallback: True when the max-min fallback was applied (barrier and torque box conflict).
        solver: "exact" (the closed form; every row of this filter is separable).
    """

    nominal: NDArray[np.float64]
    applied: NDArray[np.float64]
    correction: NDArray[np.float64]
    gammas: NDArray[np.float64]
    active: NDArray[np.bool_]
    status: str
    fallback: bool
    solver: str

    def as_info(self) -> dict[str, Any]:
        """The record as the ``info["safety_filter"]`` dict of the wrapper."""
        return {
            "nominal": self.nominal,
            "applied": self.applied,
            "correction": self.correction,
            "gamma": self.gammas,
            "active": self.active,
            "status": self.status,
            "fallback": self.fallback,
            "solver": self.solver,
        }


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


def _recedes(bound: NDArray[np.float64] | None, sign: float, n: int) -> list[bool]:
    """Per joint: whether the bound table (T+1, n) moves in direction ``sign`` (-1: falls, for
    an upper bound; +1: rises, for a lower one) anywhere, so the joint must move away from it."""
    if bound is None:
        return [False] * n
    with np.errstate(invalid="ignore"):
        step = sign * np.diff(bound, axis=0)
    return np.any(step > 0.0, axis=0).tolist()


def _positive(name: str, value: Any, *, upper: float | None = None) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ConfigurationError(f"{name} must be a number, got {value!r}")
    v = float(value)
    if not (math.isfinite(v) and v > 0.0) or (upper is not None and v > upper):
        rng = f"(0, {upper}]" if upper is not None else "> 0"
        raise ConfigurationError(f"{name} must be a finite number {rng}, got {value!r}")
    return v


def _as_vector(value: Any, n: int, what: str, error: type[Exception]) -> list[float]:
    """n finite real numbers as floats; anything else raises ``error`` naming the problem."""
    tv = type(value)
    if tv is np.ndarray and value.shape == (n,) and value.dtype.kind == "f":
        x = value.tolist()
        total = sum(x)
        if total - total == 0:  # NaN/inf make the sum NaN/inf
            return x  # type: ignore[no-any-return]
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


def _bounds_array(value: Any, n: int, what: str, fill: float) -> NDArray[np.float64]:
    """A bound as a (T+1, n) array (or (1, n) for constants)."""
    if value is None:
        return np.full((1, n), fill)
    if isinstance(value, str | bytes | bool):
        raise ConfigurationError(f"{what} must be None, numbers or an array, got {value!r}")
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ConfigurationError(
            f"{what} must be None, a number, ({n},) constants or an array (T+1, {n}); got {value!r}"
        ) from None
    if arr.ndim == 0:
        arr = np.full((1, n), float(arr))
    elif arr.shape == (n,) and n > 1:
        arr = arr[None, :]
    elif arr.ndim == 1 and n == 1:
        arr = arr[:, None]
    if arr.ndim != 2 or arr.shape[1] != n or arr.shape[0] < 1:
        raise ConfigurationError(
            f"{what} must be None, a number, ({n},) constants or an array (T+1, {n}); got "
            f"shape {arr.shape}"
        )
    if np.isnan(arr).any():
        raise ConfigurationError(f"{what} contains NaN (use +inf/-inf for 'no bound')")
    if (fill > 0 and np.isneginf(arr).any()) or (fill < 0 and np.isposinf(arr).any()):
        raise ConfigurationError(f"{what} has an infinity of the wrong sign")
    return arr


_ACTIVE: dict[tuple[bool, ...], NDArray[np.bool_]] = {}


def _active(flags: list[bool], n: int) -> NDArray[np.bool_]:
    """The (2, n) read-only "active" array of a pattern, shared by the steps that have it."""
    key = tuple(flags)
    arr = _ACTIVE.get(key)
    if arr is None:
        arr = np.array(flags, dtype=bool).reshape(2, n)
        arr.flags.writeable = False
        if len(_ACTIVE) < 4096:
            _ACTIVE[key] = arr
    return arr


class DHICBFFilter:
    """Model-free DHI-CBF safety filter (paper eqs. 26-30), safe under noisy, quantised and
    delayed sensing on plants it was not tuned for; gymnasium-free.

    Args:
        n_joints: number of controlled joints n.
        dt: control period (s).
        u_min, u_max: input box (N·m), a number or one per joint.
        gain_range: prior range of the input gain b = 1/inertia (rad/s² per N·m) before any
            data; the default covers inertias from 0.01 to 10 kg·m² (0.1x to 10x the 1 kg·m²
            this filter used to assume, and the light wrist joints).
        braking_fraction: share of the capacity the braking curve α_1 plans with.
        envelope_fraction: share of the capacity the look-ahead envelope may use to follow a
            moving bound (braking + envelope ≤ 1 leaves the rest for model error).
        slope: κ, the slope of α_1 at the bound (1/s).
        alpha2: α_2 (1/s), the constant class-K gain of the second order (unused with
            ``order=1``).
        order: 2 (the default) enforces ``Γ_2(k) = (Γ_1(k+1) − Γ_1(k))/dt + α_2 Γ_1(k) ≥ 0``;
            1 enforces the first-order CBF ``Γ_1(k+1) = (h(k+1) − h(k))/dt + α_1(h(k+1)) ≥ 0``
            on the same data model, i.e. with a constant α_1 = c,
            ``h(k+1) ≥ h(k)/(1 + c·dt)``.
        alpha1: the class-K function α_1: "braking" (the default, the braking curve planned
            with ``braking_fraction`` of the capacity and slope κ = ``slope`` at the bound) or a
            constant gain c > 0 (1/s), ``α_1(h) = c·h`` (no braking curve; ``slope`` and
            ``braking_fraction`` unused).
        axis: "time" (the default): the barrier's difference is along time, as above;
            "iteration" (``order=1`` with a constant ``alpha1`` only): the iteration-domain
            first-order CBF of the paper's Definition 3 / eq. 7 on this data model,
            ``h_i(k+1) ≥ (1 − α) h_{i−1}(k+1)`` with ``α = alpha1`` dimensionless in (0, 1] and
            ``h_{i−1}`` from the positions this filter measured in the previous iteration
            (``h(k+1) ≥ 0`` in a trial's first iteration).
        look_ahead: True (the default) replaces each bound by its envelope
            (:func:`~safety_filter.envelope.upper_envelope`, curvature ``envelope_fraction`` of
            the capacity), which anticipates a bound that falls faster than the joint can brake;
            False puts the rows on the bound itself (``envelope_fraction`` unused).
        confidence: standard deviations in every margin and confidence bound.
        input_delay: steps between sending an input and the plant applying it, or "auto"
            (estimated from the record in ``0 … max_input_delay``; 0 until estimated).
        max_input_delay: largest delay "auto" considers (steps).
        velocity: "measured" (fuse the velocity passed to :meth:`filter`), "estimated" (ignore
            it: positions only) or "auto" (fuse it when given).
        noise_prior: position noise (rad) assumed before the data tell (it fades over the first
            few thousand samples).
        noise_floor: smallest position noise (rad) ever assumed (float rounding).
        jerk: standard deviation of the acceleration change per step the observer expects
            (rad/s² per step) at most; larger tracks faster, smaller filters more.
        input_noise: largest input noise (N·m) the sensor noise may cause through the rows: the
            observer is slowed (smaller jerk) until its acceleration noise over b̂ is below it.
        identify: identify b and the residual from data (False: the prior range throughout).
        refit_interval: steps between two identifications.
        deceleration_floor: smallest planned deceleration (rad/s²): a joint believed unable to
            brake is held to creeping speeds, not made a numerical problem.
        model: the joint model the rows are built on (:class:`~safety_filter.model.JointModel`);
            None builds the data-driven one from the options above (the privileged MuJoCo
            oracle is :class:`~safety_filter.comparators.OracleModel`).
        backend: "python" (the reference, on Python floats), "numba" (one compiled call per
            step, :mod:`safety_filter.kernel`; needs the extra ``panda-ilc[fast]``,
            ``model=None`` and the default ``order``, ``alpha1`` and ``look_ahead``) or "auto"
            (numba when installed, ``model`` is None and those three are their defaults, else
            python); the one in use is :attr:`backend` (:mod:`safety_filter.backends`).
    """

    def __init__(
        self,
        n_joints: int,
        dt: float,
        u_min: ArrayLike,
        u_max: ArrayLike,
        *,
        gain_range: tuple[float, float] = (0.1, 100.0),
        braking_fraction: float = 0.5,
        envelope_fraction: float = 0.3,
        slope: float = 30.0,
        alpha2: float = 30.0,
        order: Literal[1, 2] = 2,
        alpha1: Literal["braking"] | float = "braking",
        axis: Literal["time", "iteration"] = "time",
        look_ahead: bool = True,
        confidence: float = 3.0,
        input_delay: int | Literal["auto"] = "auto",
        max_input_delay: int = 5,
        velocity: VelocitySource = "auto",
        noise_prior: float = 1e-4,
        noise_floor: float = 1e-9,
        jerk: float = 0.5,
        input_noise: float = 0.02,
        identify: bool = True,
        refit_interval: int = 500,
        deceleration_floor: float = 1e-3,
        model: JointModel | None = None,
        backend: Backend = "auto",
    ) -> None:
        if isinstance(n_joints, bool) or not (
            isinstance(n_joints, int | np.integer) and n_joints >= 1
        ):
            raise ConfigurationError(f"n_joints must be a positive integer, got {n_joints!r}")
        n = int(n_joints)
        self.n = n
        self.dt = _positive("dt", dt)
        self.u_min = _as_vector(np.broadcast_to(u_min, (n,)), n, "u_min", ConfigurationError)
        self.u_max = _as_vector(np.broadcast_to(u_max, (n,)), n, "u_max", ConfigurationError)
        if not all(lo < hi for lo, hi in zip(self.u_min, self.u_max, strict=True)):
            raise ConfigurationError(
                f"need u_min < u_max per joint, got {self.u_min}, {self.u_max}"
            )
        try:
            b_lo, b_hi = (float(x) for x in gain_range)
        except (TypeError, ValueError):
            raise ConfigurationError(
                f"gain_range must be (low, high) in rad/s² per N·m, got {gain_range!r}"
            ) from None
        if not (0.0 < b_lo < b_hi < math.inf):
            raise ConfigurationError(f"gain_range needs 0 < low < high < inf, got {gain_range!r}")
        self.gain_range = (b_lo, b_hi)
        self.braking_fraction = _positive("braking_fraction", braking_fraction, upper=1.0)
        self.envelope_fraction = _positive("envelope_fraction", envelope_fraction, upper=1.0)
        if self.braking_fraction + self.envelope_fraction > 1.0:
            raise ConfigurationError(
                "braking_fraction + envelope_fraction must be <= 1 (the capacity is shared), "
                f"got {braking_fraction} + {envelope_fraction}"
            )
        self.slope = _positive("slope", slope)
        self.alpha2 = _positive("alpha2", alpha2, upper=1.0 / self.dt)
        if isinstance(order, bool) or order not in ORDERS:
            raise ConfigurationError(
                f"order must be one of {', '.join(map(str, ORDERS))}, got {order!r}"
            )
        self.order = int(order)
        if axis not in AXES:
            raise ConfigurationError(f"axis must be one of {', '.join(AXES)}, got {axis!r}")
        self.axis = axis
        if axis == "iteration":
            ok = self.order == 1 and not isinstance(alpha1, (str, bool))
            try:
                a_it = float(alpha1) if ok else math.nan
            except (TypeError, ValueError):
                a_it = math.nan
            if not (0.0 < a_it <= 1.0):
                raise ConfigurationError(
                    'axis="iteration" needs order=1 and alpha1 a number in (0, 1] (α per '
                    f"iteration, dimensionless), got order={order!r}, alpha1={alpha1!r}"
                )
            self.alpha1: str | float = a_it
        elif isinstance(alpha1, str):
            if alpha1 != "braking":
                raise ConfigurationError(f"alpha1 must be {ALPHA1_CHOICES}, got {alpha1!r}")
            self.alpha1 = "braking"
        else:
            try:
                self.alpha1 = _positive("alpha1", alpha1, upper=1.0 / self.dt)
            except ConfigurationError:
                raise ConfigurationError(
                    f"alpha1 must be {ALPHA1_CHOICES} (at most 1/dt = {1.0 / self.dt:g}), "
                    f"got {alpha1!r}"
                ) from None
        if not isinstance(look_ahead, bool):
            raise ConfigurationError(f"look_ahead must be True or False, got {look_ahead!r}")
        self.look_ahead = look_ahead
        self.confidence = _positive("confidence", confidence)
        if not (
            input_delay == "auto"
            or (
                isinstance(input_delay, int | np.integer)
                and not isinstance(input_delay, bool)
                and 0 <= input_delay <= 100
            )
        ):
            raise ConfigurationError(
                f'input_delay must be "auto" or an integer number of steps in 0…100, got '
                f"{input_delay!r}"
            )
        if not (
            isinstance(max_input_delay, int | np.integer)
            and not isinstance(max_input_delay, bool)
            and 0 <= max_input_delay <= 100
        ):
            raise ConfigurationError(
                f"max_input_delay must be an integer in 0…100, got {max_input_delay!r}"
            )
        self.input_delay = input_delay
        self.max_input_delay = int(max_input_delay)
        if velocity not in VELOCITY_SOURCES:
            raise ConfigurationError(
                f"unknown velocity source {velocity!r}; valid: {', '.join(VELOCITY_SOURCES)}"
            )
        self.velocity = velocity
        self.noise_prior = _positive("noise_prior", noise_prior)
        self.noise_floor = _positive("noise_floor", noise_floor)
        self.jerk = _positive("jerk", jerk)
        self.input_noise = _positive("input_noise", input_noise)
        if not isinstance(identify, bool):
            raise ConfigurationError(f"identify must be True or False, got {identify!r}")
        self.identify = identify
        if isinstance(refit_interval, bool) or not (
            isinstance(refit_interval, int | np.integer) and refit_interval >= 50
        ):
            raise ConfigurationError(
                f"refit_interval must be an integer >= 50 steps, got {refit_interval!r}"
            )
        self.refit_interval = int(refit_interval)
        self.deceleration_floor = _positive("deceleration_floor", deceleration_floor)
        python_only = [
            text
            for text, default in (
                (f"order={self.order}", self.order == 2),
                (f"alpha1={self.alpha1!r}", self.alpha1 == "braking"),
                (f"axis={self.axis!r}", self.axis == "time"),
                ("look_ahead=False", self.look_ahead),
            )
            if not default
        ]
        self._backend = resolve_backend(
            backend, model is None, ", ".join(python_only) if python_only else None
        )
        model_class: type[DataDrivenModel] = DataDrivenModel
        if self._backend == "numba":
            from safety_filter.kernel import CompiledModel

            model_class = CompiledModel

        self.model: JointModel = (
            model
            if model is not None
            else model_class(
                n,
                self.dt,
                gain_range=self.gain_range,
                confidence=self.confidence,
                input_delay=input_delay,
                max_input_delay=self.max_input_delay,
                noise_prior=self.noise_prior,
                noise_floor=self.noise_floor,
                jerk=self.jerk,
                input_noise=self.input_noise,
                identify=self.identify,
                refit_interval=self.refit_interval,
            )
        )
        if getattr(self.model, "n", n) != n:
            raise ConfigurationError(f"model is for {self.model.n} joints, the filter for {n}")
        self.iteration = -1
        self.start_checks: list[list[StartCheck]] = []
        self.infeasible_steps = 0
        self._running = False
        self._y_prev: list[list[float]] = []  # positions measured, per step (axis="iteration")
        self._y_this: list[list[float]] = []
        self._envelopes = EnvelopeCache()  # re-plans reuse what did not change
        self._compiled: Any = None
        if self._backend == "numba":
            from safety_filter.kernel import CompiledStep

            self._compiled = CompiledStep(self)

    @property
    def backend(self) -> str:
        """The implementation of :meth:`filter` in use: "python" or "numba" (read-only)."""
        return self._backend

    # ------------------------------------------------------------------ iteration life cycle
    def start_iteration(
        self,
        upper: Any = None,
        lower: Any = None,
        position: ArrayLike | None = None,
        velocity: ArrayLike | None = None,
    ) -> None:
        """Begin an iteration.

        Args:
            upper: upper bound w_d (rad): None, a number, ``(n,)`` constants, or ``(T+1, n)``
                samples at t_k = k·dt (+inf where none).
            lower: lower bound w_l (rad), same forms (-inf where none).
            position, velocity: the start state (rad, rad/s), when known: the filter then
                checks that a safe path exists and warns (:class:`SafetyFilterWarning`) with
                when and by how much it expects the bound to be passed if not
                (:attr:`start_checks`).
        """
        n = self.n
        up = _bounds_array(upper, n, "upper", math.inf)
        lo = _bounds_array(lower, n, "lower", -math.inf)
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
        q0 = (
            None
            if position is None
            else _as_vector(position, n, "start position", InvalidMeasurementError)
        )
        v0 = (
            None
            if velocity is None
            else _as_vector(velocity, n, "start velocity", InvalidMeasurementError)
        )
        self._upper, self._lower = up, lo
        # fixed for the iteration: not recomputed by the re-plans after refits
        self._recedes = (_recedes(up, -1.0, n), _recedes(lo, 1.0, n))
        self._last = up.shape[0] - 1
        self.iteration += 1
        self._k_next = 0
        self._y_this = []
        self._running = True
        self.model.start_iteration(up.shape[0] if up.shape[0] > 1 else 20000)
        d_max = max(self.max_input_delay, self.model.delay) + 2
        self._sent = [[0.0] * d_max for _ in range(n)]  # newest first
        if self._compiled is not None:
            self._compiled.start(d_max)
        self._plan()
        self.start_checks = []
        if q0 is not None:
            vv = v0 if v0 is not None else [0.0] * n
            msgs = []
            for j in range(n):
                checks = []
                for row, sign, bound in ((0, 1.0, up[:, j]), (1, -1.0, -lo[:, j])):
                    c = check_start(bound, sign * q0[j], sign * vv[j], self._cap[row][j], self.dt)
                    checks.append(c)
                    if not c.safe:
                        side = "upper" if row == 0 else "lower"
                        msgs.append(
                            f"joint {j}: no safe path under the {side} bound from the start "
                            f"state with the deceleration relied on "
                            f"({self._cap[row][j]:.3g} rad/s²): passed by {c.violation:.3g} rad "
                            f"at t = {c.time:.3f} s; the filter brakes fully to minimise it"
                        )
                self.start_checks.append(checks)
            if msgs:
                warnings.warn("; ".join(msgs), SafetyFilterWarning, stacklevel=2)

    def _plan(self) -> None:
        """Capacity, braking curves and envelopes for the current estimates."""
        n, dt = self.n, self.dt
        cap = [[0.0] * n, [0.0] * n]
        m = self.model
        # a model without receding intervals (a custom JointModel) gives one interval for both
        rec_max = getattr(m, "c_max_receding", m.c_max)
        rec_min = getattr(m, "c_min_receding", m.c_min)
        falls, rises = self._recedes
        for j in range(n):
            blo, bhi = m.b_low[j], m.b_high[j]
            umin, umax = self.u_min[j], self.u_max[j]
            brake_up = -(blo * umin if umin < 0 else bhi * umin)  # decel from u_min
            brake_dn = blo * umax if umax > 0 else bhi * umax
            # Braking toward a bound meets the motion's own friction, which helps; following a
            # bound that falls (rises) moves the joint away from it, against friction that
            # points the other way: where the bound recedes, the plan relies on the worse.
            c_up = max(m.c_max[j], rec_max[j]) if falls[j] else m.c_max[j]
            c_lo = min(m.c_min[j], rec_min[j]) if rises[j] else m.c_min[j]
            cap[0][j] = brake_up - max(c_up, 0.0)
            cap[1][j] = brake_dn + min(c_lo, 0.0)
        floor = self.deceleration_floor
        self._cap = cap
        alpha1 = self.alpha1
        self._curve: list[list[BrakingCurve]] | list[list[LinearCurve]]
        if isinstance(alpha1, float):
            self._curve = [[LinearCurve.make(alpha1) for _ in row] for row in cap]
        else:
            self._curve = [
                [BrakingCurve.make(max(floor, self.braking_fraction * c), self.slope) for c in row]
                for row in cap
            ]
        self._a_env = [[max(floor, self.envelope_fraction * c) for c in row] for row in cap]
        if self.look_ahead:
            e_up, e_lo, changed = self._envelopes.envelopes(
                self._upper, self._lower, self._a_env, dt
            )
        else:  # the rows on the bounds themselves
            e_up, e_lo = self._upper, self._lower
            changed = e_up is not getattr(self, "envelope_upper", None) or e_lo is not getattr(
                self, "envelope_lower", None
            )
        self.envelope_upper, self.envelope_lower = e_up, e_lo
        if not changed:  # the cache's first answer is always "changed": these tables exist
            if self._compiled is not None:  # the curves and gains may have moved
                self._compiled.plan(None, None, None, None, self._curve)
            return

        def slope_table(e: NDArray[np.float64]) -> NDArray[np.float64]:
            with np.errstate(invalid="ignore"):
                s = np.diff(e, axis=0, prepend=e[:1]) / dt
            s[~np.isfinite(s)] = 0.0
            return s

        s_up, s_lo = slope_table(e_up), slope_table(e_lo)
        if self._compiled is not None:  # the kernel reads the arrays
            self._compiled.plan(e_up, s_up, e_lo, s_lo, self._curve)
            return
        # per-step tables on Python floats: envelope and its backward slope
        self._eu = e_up.T.tolist()
        self._el = e_lo.T.tolist()
        self._seu = s_up.T.tolist()
        self._sel = s_lo.T.tolist()

    def end_iteration(self) -> None:
        """Close the iteration: its record joins the identification data."""
        if not self._running:
            return
        self._running = False
        if self._y_this:  # the previous iteration of an iteration-domain barrier
            self._y_prev, self._y_this = self._y_this, []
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
        n, m = self.n, self.model
        info = m.summary()
        nan = np.full((2, n), np.nan)
        return PlantEstimate(
            np.asarray(info.get("b", np.sqrt(np.array(m.b_low) * np.array(m.b_high)))),
            np.array(m.b_low),
            np.array(m.b_high),
            np.array(self._cap) if hasattr(self, "_cap") else nan,
            np.array([[c.a for c in row] for row in self._curve])
            if hasattr(self, "_curve")
            else nan,
            np.array(self._a_env) if hasattr(self, "_a_env") else nan,
            np.asarray(info.get("noise", np.zeros(n))),
            np.asarray(info.get("resolution", np.zeros(n))),
            m.delay,
            np.asarray(info.get("identified", np.ones(n, dtype=bool))),
        )

    # ------------------------------------------------------------------ one control step
    def filter(
        self,
        k: int,
        nominal: ArrayLike,
        position: ArrayLike,
        velocity: ArrayLike | None = None,
    ) -> tuple[NDArray[np.float64], FilterRecord]:
        """The safe input for step k.

        Args:
            k: step index in the iteration (0, 1, …, consecutive).
            nominal: Ξ (N·m), the action of any policy, shape (n,).
            position: measured joint positions y(k) (rad), shape (n,).
            velocity: measured joint velocities (rad/s), or None (estimated from positions).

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
        # every input is checked before anything is absorbed: a bad call changes nothing
        xi = _as_vector(nominal, n, "nominal", InvalidNominalError)
        ys = _as_vector(position, n, "position", InvalidMeasurementError)
        if velocity is not None and self.velocity != "estimated":
            vs: list[float] | None = _as_vector(velocity, n, "velocity", InvalidMeasurementError)
        elif velocity is None and self.velocity == "measured":
            raise InvalidMeasurementError('velocity="measured" needs a velocity every step')
        else:
            vs = None
        self._k_next = k + 1
        if self._compiled is not None:
            return self._compiled.step(self, k, xi, ys, vs)
        model = self.model
        model.observe(ys, vs, self._sent)
        dt, dt2, a2, alpha2 = self.dt, self.dt * self.dt, 1.0 - self.alpha2 * self.dt, self.alpha2
        first = self.order == 1  # Γ_1(k+1) >= 0 instead of Γ_2(k) >= 0
        # along iterations: h_i(k+1) >= keep · h_{i-1}(k+1), keep = 1 - α (h >= 0 without one)
        along_it = self.axis == "iteration"
        if along_it:
            self._y_this.append(ys)
            keep = 1.0 - float(self.alpha1)
            prev = self._y_prev
        d = model.delay
        last = self._last
        i0 = k + d if k + d < last else last
        i1 = i0 + 1 if i0 + 1 < last else last
        u_out = [0.0] * n
        # the record's numbers in one flat list: u, Ξ, u - Ξ, then Γ_0, Γ_1, Γ_2 (upper row,
        # lower row)
        rv = [math.nan] * (9 * n)
        rv[n : 2 * n] = xi
        act = [False] * (2 * n)
        worst = 0
        # the model's lists and the plan's tables as locals (look-ups cost more than arithmetic)
        obq, obv, oba = model.q, model.v, model.a
        mqs, mvs, mys = model.margin_q, model.margin_v, model.margin_y
        L_b_lo, L_b_hi = model.b_low, model.b_high
        L_eu, L_seu, L_el, L_sel, L_sent = self._eu, self._seu, self._el, self._sel, self._sent
        curves_up, curves_lo = self._curve
        Lumin, Lumax = self.u_min, self.u_max
        n2 = 2 * n
        n3 = 3 * n
        for j in range(n):
            y = ys[j]
            sent = L_sent[j]
            mq, mv, my = mqs[j], mvs[j], mys[j]
            blo, bhi = L_b_lo[j], L_b_hi[j]
            lo_u, hi_u = -math.inf, math.inf
            o = n3 + j  # Γ_0 of the upper row; +n lower, +2n Γ_1, +4n Γ_2
            u_last = sent[0]  # the new input's change is from the last one sent
            # 3-6. each row at the worst state the data allow: the inputs still in the pipe are
            # replayed first, each change with the gain that is worst for this row (the response
            # to an input change is not one linear gain under dry friction: a stuck joint gives
            # none, a moving one b). Outside the safe set (Γ_1 < 0) the row asks for Γ_1(k+1) >= 0
            # at once when the input acts within a step; with an input delay of two steps or more
            # that is a deadbeat loop through the pipe (it chases the worst case of its own last
            # inputs and grows), so there it asks for the exponential return
            # Γ_1(k+1) >= (1 - α_2 dt) Γ_1(k)
            eu = L_eu[j]
            e0 = eu[i0]
            has_up = e0 < math.inf
            if has_up:
                qh, vh_, ah, upu = obq[j] + mq, obv[j] + mv, oba[j], sent[d]
                if y + my > qh:
                    qh = y + my
                for p in range(d - 1, -1, -1):
                    dd = sent[p] - upu
                    ah += (bhi if dd > 0.0 else blo) * dd
                    vh_ += dt * ah
                    qh += dt * vh_
                    upu = sent[p]
                cvu = curves_up[j]
                hu = e0 - qh
                g1u = L_seu[j][i0] - vh_ + cvu.alpha(hu)
                baseu = qh + dt * vh_ + dt2 * ah
                e1u = eu[i1]
                if along_it:  # h(k+1) >= need_u = keep · h_{i-1}(k+1) (0 without one)
                    need_u = keep * (e1u - prev[min(i1, len(prev) - 1)][j]) if prev else 0.0
                    room_u = (e1u - baseu - need_u) / dt2
                elif first:
                    room_u = (e1u - cvu.inverse(hu / dt, dt) - baseu) / dt2
                else:
                    room_u = (
                        e1u
                        - cvu.inverse((a2 * g1u if g1u > 0.0 or d > 1 else 0.0) + hu / dt, dt)
                        - baseu
                    ) / dt2
                hi_u = u_last + (room_u / bhi if room_u >= 0.0 else room_u / blo)
                rv[o] = hu
                rv[o + n2] = g1u
            el = L_el[j]
            e0 = el[i0]
            has_lo = e0 > -math.inf
            if has_lo:
                ql, vl, al, upl = obq[j] - mq, obv[j] - mv, oba[j], sent[d]
                if y - my < ql:
                    ql = y - my
                for p in range(d - 1, -1, -1):
                    dd = sent[p] - upl
                    al += (blo if dd > 0.0 else bhi) * dd
                    vl += dt * al
                    ql += dt * vl
                    upl = sent[p]
                cvl = curves_lo[j]
                hl = ql - e0
                g1l = vl - L_sel[j][i0] + cvl.alpha(hl)
                basel = ql + dt * vl + dt2 * al
                e1l = el[i1]
                if along_it:
                    need_l = keep * (prev[min(i1, len(prev) - 1)][j] - e1l) if prev else 0.0
                    room_l = (basel - e1l - need_l) / dt2
                elif first:
                    room_l = (basel - e1l - cvl.inverse(hl / dt, dt)) / dt2
                else:
                    room_l = (
                        basel
                        - e1l
                        - cvl.inverse((a2 * g1l if g1l > 0.0 or d > 1 else 0.0) + hl / dt, dt)
                    ) / dt2
                # B(Δu) >= -room
                lo_u = u_last + (-room_l / blo if room_l <= 0.0 else -room_l / bhi)
                rv[o + n] = hl
                rv[o + n2 + n] = g1l
            # 7. QP: the nominal projected on the rows and the box
            if lo_u > hi_u:  # only with both rows: their max-min point in rad/s²
                split = balance_rows(u_last, room_u, room_l, blo, bhi)
                u, code = project_interval(xi[j], lo_u, hi_u, Lumin[j], Lumax[j], split)
            else:
                u, code = project_interval(xi[j], lo_u, hi_u, Lumin[j], Lumax[j])
            u_out[j] = u
            rv[j] = u
            rv[n2 + j] = u - xi[j]
            if code:
                if code > worst:
                    worst = code
                act[j] = u >= hi_u - 1e-12 or (code == 2 and lo_u > hi_u)
                act[n + j] = u <= lo_u + 1e-12 or (code == 2 and lo_u > hi_u)
            # Γ_2 at the applied input (the record): exact on the same prediction (order 1: the
            # enforced Γ_1(k+1))
            du = u - u_last
            if has_up:
                hn = e1u - baseu - dt2 * (bhi if du > 0.0 else blo) * du
                if along_it:  # the enforced margin h(k+1) - keep · h_{i-1}(k+1) (rad)
                    rv[o + 2 * n2] = hn - need_u
                elif first:
                    rv[o + 2 * n2] = (hn - hu) / dt + cvu.alpha(hn)
                else:
                    rv[o + 2 * n2] = ((hn - hu) / dt + cvu.alpha(hn) - g1u) / dt + alpha2 * g1u
            if has_lo:
                hn = basel + dt2 * (blo if du > 0.0 else bhi) * du - e1l
                if along_it:
                    rv[o + 2 * n2 + n] = hn - need_l
                elif first:
                    rv[o + 2 * n2 + n] = (hn - hl) / dt + cvl.alpha(hn)
                else:
                    rv[o + 2 * n2 + n] = ((hn - hl) / dt + cvl.alpha(hn) - g1l) / dt + alpha2 * g1l
            sent.insert(0, u)
            sent.pop()
        if worst == 2:
            self.infeasible_steps += 1
        if model.record(ys, u_out):
            self._plan()
        flat = np.array(rv)  # one allocation for the record's numbers
        applied = flat[:n]
        rec = FilterRecord(
            flat[n:n2],
            applied,
            flat[n2:n3],
            flat[n3:].reshape(3, 2, n),
            _active(act, n),
            _STATUS[worst],
            worst == 2,
            "exact",
        )
        return applied, rec

    def fusion_stage(self) -> FilterStage | None:
        """The compiled step's hooks for a compiled control loop (:mod:`agents.loop`) from the
        next step of the running iteration on (``FilterStage.k``), or None (backend "python",
        no iteration running, a subclass with its own step).

        The loop calls the kernel's step itself with the velocity as the wrapper passes it
        (``velocity != "estimated"``: measured, else estimated from positions)."""
        if self._compiled is None or not self._running:
            return None
        if type(self).filter is not DHICBFFilter.filter:  # a subclass with its own step
            return None
        compiled = self._compiled
        has_vs = self.velocity != "estimated"

        def resume(k: int, infeasible: int) -> None:
            self._k_next = k
            self.infeasible_steps += infeasible

        return FilterStage(
            n=self.n,
            k=int(self._k_next),
            measured_velocity=has_vs,
            prepare=lambda: compiled.prepare(has_vs),
            absorb=lambda code: compiled.absorb(self, code),
            record=compiled.record,
            resume=resume,
        )

    def observe_next(self, position: ArrayLike) -> None:
        """Optional: the measurement after the last step of an iteration (completes the record
        used for identification; the wrapper passes it)."""
        self.model.observe_next(_as_vector(position, self.n, "position", InvalidMeasurementError))


class FilterFactory:
    """Picklable factory of a filter core from an unwrapped PandaILC-v0 env (n joints, dt, the
    box ``±torque_limit``, and the env's ``input_delay`` when it has one and none is given);
    options are validated at construction (a probe core is built).

    Args:
        core_class: the core to build (:class:`DHICBFFilter` or a class with its signature).
        **kwargs: options of the core.
    """

    def __init__(self, core_class: type = DHICBFFilter, **kwargs: Any) -> None:
        self.core_class = core_class
        self.kwargs = kwargs
        self.core_class(1, 1e-3, -1.0, 1.0, **self.kwargs)

    def __call__(self, base: Any) -> Any:
        tl = np.asarray(base.torque_limit, dtype=np.float64)
        kwargs = dict(self.kwargs)
        # an env that knows its input delay (a robot through libfranka: one cycle) says so
        delay = getattr(base, "input_delay", None)
        if (
            self.core_class is DHICBFFilter
            and "input_delay" not in kwargs
            and isinstance(delay, int | np.integer)
            and not isinstance(delay, bool)
            and delay > 0
        ):
            kwargs["input_delay"] = int(delay)
        return self.core_class(base.n_joints, base.dt, -tl, tl, **kwargs)
