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
   (:func:`~safety_filter.envelope.upper_envelope`), once per plan.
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
from typing import Any, Literal, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from safety_filter.barrier import BrakingCurve
from safety_filter.envelope import StartCheck, check_start, upper_envelope
from safety_filter.errors import (
    ConfigurationError,
    InvalidMeasurementError,
    InvalidNominalError,
    SafetyFilterWarning,
)
from safety_filter.estimation import (
    GainEstimate,
    identify_delay,
    identify_gain,
    noise_from_third_difference,
    observer_gains,
)
from safety_filter.qp import project_interval

__all__ = [
    "VELOCITY_SOURCES",
    "DHICBFFilter",
    "FilterFactory",
    "FilterRecord",
    "PlantEstimate",
    "VelocitySource",
]

VelocitySource = Literal["auto", "measured", "estimated"]
VELOCITY_SOURCES: tuple[str, ...] = ("auto", "measured", "estimated")

_STATUS = ("unconstrained", "optimal", "infeasible")


class FilterRecord(NamedTuple):
    """What the filter did at one step.

    Attributes:
        nominal: Ξ (N·m), the incoming action.
        applied: the safe input (N·m).
        correction: ``applied - nominal`` (N·m).
        gammas: ``(3, 2, n)``: Γ_0 = h (rad, to the envelope, at the worst-case state), Γ_1
            (rad/s) and the enforced Γ_2 at the applied input (rad/s²); row 0 the upper bounds,
            row 1 the lower ones (NaN where there is no bound).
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
        capacity: deceleration the joint can rely on (rad/s²), (2, n).
        braking: deceleration the braking curve plans with (rad/s²), (2, n).
        envelope: curvature the look-ahead envelope allows (rad/s²), (2, n).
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


_GAINS: dict[tuple[float, int, float, int | None], Any] = {}


def _gains(dt: float, sigma_bucket: int, jerk: float, vel_bucket: int | None) -> Any:
    # σ on a geometric grid (factor sqrt 2): gains change smoothly, the cache stays small
    key = (dt, sigma_bucket, jerk, vel_bucket)
    g = _GAINS.get(key)
    if g is None:
        sigma = 2.0 ** (sigma_bucket / 2.0)
        vstd = None if vel_bucket is None else 2.0 ** (vel_bucket / 2.0)
        g = observer_gains(dt, sigma, jerk, vstd)
        if len(_GAINS) < 20000:
            _GAINS[key] = g
    return g


def _jerk_bucket(x: float) -> float:
    """``x`` rounded down to the grid 2^k (rad/s² per step), at least 1e-6."""
    return 2.0 ** math.floor(math.log2(max(x, 1e-6)))


def _bucket(x: float) -> int:
    return math.ceil(2.0 * math.log2(x))  # rounds up: never a smaller σ than measured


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
        alpha2: α_2 (1/s), the constant class-K gain of the second order.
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

        # learned across iterations
        geo = math.sqrt(b_lo * b_hi)
        self._b = [geo] * n
        self._b_lo = [b_lo] * n
        self._b_hi = [b_hi] * n
        self._c_up = [0.0] * n  # residual acceleration bounds (rad/s²)
        self._c_dn = [0.0] * n
        self._identified = [False] * n
        self._delay = 0 if input_delay == "auto" else int(input_delay)
        self._ms = [20.0 * self.noise_prior**2] * n  # mean square of the third difference
        self._ms_n = [50.0] * n  # pseudo-count of the prior
        self._vs = [6.0 * (self.noise_prior * 10.0 / self.dt) ** 2] * n
        self._res = [0.0] * n
        self._em = [0.0] * n  # decaying maximum of the unexplained innovation (rad)
        self._segments: list[list[tuple[NDArray[np.float64], NDArray[np.float64]]]] = [
            [] for _ in range(n)
        ]
        self.last_fit: list[GainEstimate] = []
        self.iteration = -1
        self.start_checks: list[list[StartCheck]] = []
        self.infeasible_steps = 0
        self._running = False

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
        self._last = up.shape[0] - 1
        self.iteration += 1
        self._k_next = 0
        self._running = True
        t_cap = up.shape[0] + 1 if up.shape[0] > 1 else 20001
        # the record for identification: flat lists of floats, reused while the horizon is the
        # same (floats are not tracked by the garbage collector; a row per step would be)
        if getattr(self, "_rec_cap", 0) != t_cap:
            self._ry = [math.nan] * (t_cap * n)
            self._ru = [math.nan] * (t_cap * n)
            self._rec_cap = t_cap
        self._n_rec = 0
        self._has_next = False
        # within an iteration, refit only until every joint is identified (the first trial)
        self._refit_in_iteration = not all(self._identified)
        d_max = max(self.max_input_delay, self._delay) + 2
        self._sent = [[0.0] * d_max for _ in range(n)]  # newest first
        self._hist = [[0.0, 0.0, 0.0] for _ in range(n)]  # y(k-1), y(k-2), y(k-3)
        self._vhist = [[0.0, 0.0] for _ in range(n)]
        self._nobs = 0  # steps filtered in this iteration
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
        for j in range(n):
            blo, bhi = self._b_lo[j], self._b_hi[j]
            umin, umax = self.u_min[j], self.u_max[j]
            brake_up = -(blo * umin if umin < 0 else bhi * umin)  # decel from u_min
            brake_dn = blo * umax if umax > 0 else bhi * umax
            cap[0][j] = brake_up - max(self._c_up[j], 0.0)
            cap[1][j] = brake_dn + min(self._c_dn[j], 0.0)
        floor = self.deceleration_floor
        self._cap = cap
        self._curve = [
            [BrakingCurve.make(max(floor, self.braking_fraction * c), self.slope) for c in row]
            for row in cap
        ]
        self._a_env = [[max(floor, self.envelope_fraction * c) for c in row] for row in cap]
        up, lo = self._upper, self._lower
        e_up = np.empty_like(up)
        e_lo = np.empty_like(lo)
        for j in range(n):
            e_up[:, j] = upper_envelope(up[:, j], self._a_env[0][j], dt)
            e_lo[:, j] = -upper_envelope(-lo[:, j], self._a_env[1][j], dt)
        self.envelope_upper, self.envelope_lower = e_up, e_lo
        # per-step tables on Python floats: envelope and its backward slope
        self._eu = e_up.T.tolist()
        self._el = e_lo.T.tolist()

        def slope_table(e: NDArray[np.float64]) -> list[list[float]]:
            with np.errstate(invalid="ignore"):
                s = np.diff(e, axis=0, prepend=e[:1]) / dt
            s[~np.isfinite(s)] = 0.0
            return s.T.tolist()

        self._seu = slope_table(e_up)
        self._sel = slope_table(e_lo)

    def end_iteration(self) -> None:
        """Close the iteration: its record joins the identification data."""
        if not self._running:
            return
        self._running = False
        self._store_segment()
        self._refit()

    def abandon_iteration(self) -> None:
        """Drop a partial iteration (the env re-runs the same index)."""
        if self._running:
            self._running = False
            self.iteration -= 1

    def _record(self, m: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Outputs (m+1, n) and inputs (m, n) of the record's first m steps."""
        n = self.n
        y = np.array(self._ry[: (m + 1) * n]).reshape(m + 1, n)
        u = np.array(self._ru[: m * n]).reshape(m, n)
        return y, u

    def _store_segment(self) -> None:
        m = self._n_rec
        if m < 2:
            return
        if not self._has_next:  # no measurement after the last input: drop that input
            m -= 1
        y, u = self._record(m)
        ok = np.isfinite(y[:m]).all(axis=1) & np.isfinite(u).all(axis=1)
        if not ok.all():  # a record is contiguous from its start
            m = int(np.argmin(ok))
            y, u = y[: m + 1], u[:m]
        for j in range(self.n):
            seg = self._segments[j]
            seg.append((y[:, j], u[:, j]))
            del seg[:-2]  # the last two iterations are enough and keep the fit current

    def _refit(self, partial: bool = False) -> None:
        """Identify b, the residual and the delay from the record; re-plan."""
        if not self.identify:
            return
        n = self.n
        fits = []
        changed = False
        segs_all = []
        for j in range(n):
            segs = list(self._segments[j])
            segs_all.append(segs)
        if partial and self._n_rec > 2:
            # the current iteration so far (its last output is the measurement of this step)
            yc, uc = self._record(self._n_rec - 1)
            for j in range(n):
                segs_all[j].append((yc[:, j], uc[:, j]))
        # the delay is searched on whole iterations, in the first three (then kept)
        if (
            self.input_delay == "auto"
            and self.max_input_delay > 0
            and not partial
            and self.iteration < 3
        ):
            votes = []
            for j in range(n):
                if segs_all[j]:
                    d, _ = identify_delay(
                        segs_all[j][-1:],
                        self.dt,
                        self.max_input_delay,
                        min_motion=self._min_motion(j),
                        noise=self._sigma(j),
                    )
                    if d >= 0:
                        votes.append(d)
            if votes:
                d_new = max(set(votes), key=votes.count)
                if d_new != self._delay:
                    self._delay = d_new
                    changed = True
        for j in range(n):
            fit = identify_gain(
                segs_all[j],
                self.dt,
                # short windows while the first trial is still at the prior: an estimate after
                # one second instead of two (less precise; its wider interval says so)
                window=200 if partial else 400,
                delay=self._delay,
                min_motion=self._min_motion(j),
                noise=self._sigma(j),
                confidence=self.confidence,
            )
            fits.append(fit)
            if fit.windows < 4 or not math.isfinite(fit.b) or fit.b <= 0.0:
                continue
            lo_p, hi_p = self.gain_range
            k = self.confidence
            b = min(max(fit.b, lo_p), hi_p)
            b_lo = min(max(fit.b - k * fit.std, lo_p), b)
            b_hi = max(min(fit.b + k * fit.std, hi_p), b)
            self._b[j], self._b_lo[j], self._b_hi[j] = b, b_lo, b_hi
            self._c_up[j], self._c_dn[j] = fit.c_max, fit.c_min
            self._identified[j] = True
            changed = True
        self.last_fit = fits
        if changed and hasattr(self, "_upper"):
            self._plan()

    def _min_motion(self, j: int) -> float:
        return 10.0 * self._sigma(j) + 2.0 * self._res[j]

    def _sigma(self, j: int) -> float:
        s = noise_from_third_difference(self._ms[j])
        # a variance estimate from N samples is low by chance about 1/sqrt(N/2) of the time:
        # 25 % on top keeps it on the safe side after a few hundred samples
        return max(1.25 * s, self.noise_floor)

    @property
    def estimate(self) -> PlantEstimate:
        """What the filter currently relies on (see :class:`PlantEstimate`)."""
        n = self.n
        return PlantEstimate(
            np.array(self._b),
            np.array(self._b_lo),
            np.array(self._b_hi),
            np.array(self._cap) if hasattr(self, "_cap") else np.full((2, n), np.nan),
            np.array([[c.a for c in row] for row in self._curve])
            if hasattr(self, "_curve")
            else np.full((2, n), np.nan),
            np.array(self._a_env) if hasattr(self, "_a_env") else np.full((2, n), np.nan),
            np.array([self._sigma(j) for j in range(n)]),
            np.array(self._res),
            self._delay,
            np.array(self._identified),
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
        if self._nobs == 0:
            self._init_state(ys, vs)
        elif (self._nobs & 63) == 0 or self._gain_vel != (vs is not None):
            self._tune(vs is not None)
        dt, dt2, a2, alpha2 = self.dt, self.dt * self.dt, 1.0 - self.alpha2 * self.dt, self.alpha2
        d = self._delay
        last = self._last
        i0 = k + d if k + d < last else last
        i1 = i0 + 1 if i0 + 1 < last else last
        first = self._nobs == 0
        u_out = [0.0] * n
        g = [[math.nan] * n for _ in range(6)]
        act = [False] * (2 * n)
        worst = 0
        obq, obv, oba = self._obq, self._obv, self._oba
        # the per-joint state as locals: attribute look-ups cost more than the arithmetic
        (
            L_ms_n,
            L_ms,
            L_res,
            L_b_lo,
            L_b_hi,
            L_b,
            L_vhist,
            L_vs,
            L_em,
            L_eu,
            L_seu,
            L_curve,
            L_el,
            L_sel,
            L_hist,
            L_sent,
            L_gain,
        ) = (
            self._ms_n,
            self._ms,
            self._res,
            self._b_lo,
            self._b_hi,
            self._b,
            self._vhist,
            self._vs,
            self._em,
            self._eu,
            self._seu,
            self._curve,
            self._el,
            self._sel,
            self._hist,
            self._sent,
            self._gain,
        )
        Lumin, Lumax = self.u_min, self.u_max
        for j in range(n):
            y = ys[j]
            hist = L_hist[j]
            sent = L_sent[j]
            gn = L_gain[j]  # (lq, lv, la, mq, mv) or with velocity gains appended
            if not first:
                # 1. sensing: third difference (noise), smallest step (encoder resolution)
                d3 = y - 3.0 * hist[0] + 3.0 * hist[1] - hist[2]
                msn = L_ms_n[j]
                L_ms[j] += (d3 * d3 - L_ms[j]) / (msn + 1.0)
                if msn < 2000.0:
                    L_ms_n[j] = msn + 1.0
                st = y - hist[0]
                if st != 0.0:
                    st = -st if st < 0.0 else st
                    if L_res[j] == 0.0 or st < L_res[j]:
                        L_res[j] = st
                hist[2], hist[1], hist[0] = hist[1], hist[0], y
                # 2. state: predict with the input the plant applied, correct with y (and v)
                a_ = oba[j] + L_b[j] * (sent[d] - sent[d + 1])
                v_ = obv[j] + dt * a_
                q_ = obq[j] + dt * v_
                nu = y - q_
                # model error: the part of the innovation the noise does not explain, as a
                # decaying maximum (about 1 s of memory)
                ex = (nu if nu >= 0.0 else -nu) - gn[6]
                em = L_em[j] * 0.999
                L_em[j] = ex if ex > em else em
                q_ += gn[0] * nu
                v_ += gn[1] * nu
                a_ += gn[2] * nu
                if vs is not None:
                    vm = vs[j]
                    vh = L_vhist[j]
                    d2 = vm - 2.0 * vh[0] + vh[1]
                    L_vs[j] += (d2 * d2 - L_vs[j]) / (msn + 1.0)
                    vh[1], vh[0] = vh[0], vm
                    nv = vm - v_
                    q_ += gn[7] * nv
                    v_ += gn[8] * nv
                    a_ += gn[9] * nv
                obq[j], obv[j], oba[j] = q_, v_, a_
            em = L_em[j]
            # a position error e of the one-step prediction is a velocity error of about 2e/dt
            # for the observer's one-to-two-step lag, and e itself in position
            mq, mv, my = gn[3] + em, gn[4] + 2.0 * em / dt, gn[5] + em
            blo, bhi = L_b_lo[j], L_b_hi[j]
            lo_u, hi_u = -math.inf, math.inf
            pu = pl = None
            # 3-6. rows at the worst state the data allow, inputs still in the pipe first
            eu = L_eu[j]
            e0 = eu[i0]
            if e0 < math.inf:
                qh, vh_, ah, up = obq[j] + mq, obv[j] + mv, oba[j], sent[d]
                if y + my > qh:
                    qh = y + my
                for p in range(d - 1, -1, -1):
                    dd = sent[p] - up
                    ah += (bhi if dd > 0.0 else blo) * dd
                    vh_ += dt * ah
                    qh += dt * vh_
                    up = sent[p]
                cv = L_curve[0][j]
                h = e0 - qh
                g1 = L_seu[j][i0] - vh_ + cv.alpha(h)
                base = qh + dt * vh_ + dt2 * ah
                # outside the safe set (Γ_1 < 0) return to it at once: Γ_1(k+1) >= 0
                room = (
                    eu[i1] - cv.inverse((a2 * g1 if g1 > 0.0 else 0.0) + h / dt, dt) - base
                ) / dt2
                hi_u = up + (room / bhi if room >= 0.0 else room / blo)
                g[0][j], g[2][j] = h, g1
                pu = (base, up, eu[i1], cv)
            el = L_el[j]
            e0 = el[i0]
            if e0 > -math.inf:
                ql, vl, al, up = obq[j] - mq, obv[j] - mv, oba[j], sent[d]
                if y - my < ql:
                    ql = y - my
                for p in range(d - 1, -1, -1):
                    dd = sent[p] - up
                    al += (blo if dd > 0.0 else bhi) * dd
                    vl += dt * al
                    ql += dt * vl
                    up = sent[p]
                cv = L_curve[1][j]
                h = ql - e0
                g1 = vl - L_sel[j][i0] + cv.alpha(h)
                base = ql + dt * vl + dt2 * al
                room = (
                    base - el[i1] - cv.inverse((a2 * g1 if g1 > 0.0 else 0.0) + h / dt, dt)
                ) / dt2
                lo_u = up + (-room / blo if room <= 0.0 else -room / bhi)  # B(Δu) >= -room
                g[1][j], g[3][j] = h, g1
                pl = (base, up, el[i1], cv)
            # 7. QP: the nominal projected on the rows and the box
            u, code = project_interval(xi[j], lo_u, hi_u, Lumin[j], Lumax[j])
            u_out[j] = u
            if code:
                if code > worst:
                    worst = code
                act[j] = u >= hi_u - 1e-12 or (code == 2 and lo_u > hi_u)
                act[n + j] = u <= lo_u + 1e-12 or (code == 2 and lo_u > hi_u)
            # Γ_2 at the applied input (the record): exact on the same prediction
            if pu is not None:
                du = u - pu[1]
                hn = pu[2] - pu[0] - dt2 * (bhi if du > 0.0 else blo) * du
                hh, gg = g[0][j], g[2][j]
                g[4][j] = ((hn - hh) / dt + pu[3].alpha(hn) - gg) / dt + alpha2 * gg
            if pl is not None:
                du = u - pl[1]
                hn = pl[0] + dt2 * (blo if du > 0.0 else bhi) * du - pl[2]
                hh, gg = g[1][j], g[3][j]
                g[5][j] = ((hn - hh) / dt + pl[3].alpha(hn) - gg) / dt + alpha2 * gg
            sent.insert(0, u)
            sent.pop()
        # the record for identification
        i = self._n_rec
        if i + 1 < self._rec_cap:
            i0r = i * n
            self._ry[i0r : i0r + n] = ys
            self._ru[i0r : i0r + n] = u_out
            self._n_rec = i + 1
        self._nobs += 1
        if worst == 2:
            self.infeasible_steps += 1
        if self.identify and self._nobs % self.refit_interval == 0 and self._refit_in_iteration:
            self._refit(partial=True)
        flat = np.array([u_out, xi, *g])  # one allocation for the record's numbers
        applied = flat[0]
        nom = flat[1]
        rec = FilterRecord(
            nom,
            applied,
            applied - nom,
            flat[2:].reshape(3, 2, n),
            _active(act, n),
            _STATUS[worst],
            worst == 2,
            "exact",
        )
        return applied, rec

    def _init_state(self, ys: list[float], vs: list[float] | None) -> None:
        n = self.n
        self._obq = list(ys)
        self._obv = list(vs) if vs is not None else [0.0] * n
        self._oba = [0.0] * n
        for j in range(n):
            self._hist[j] = [ys[j]] * 3
            if vs is not None:
                self._vhist[j] = [vs[j]] * 2
        self._tune(vs is not None)

    def _tune(self, with_velocity: bool) -> None:
        """Observer gains and state margins from the current noise estimates (every 64 steps)."""
        changed_source = getattr(self, "_gain_vel", None) != with_velocity
        self._gain_vel = with_velocity
        kappa = self.confidence
        gains = []
        keys = getattr(self, "_gain_keys", None) or [None] * self.n
        solved = False
        for j in range(self.n):
            res = self._res[j]
            # quantisation shows as steps of the resolution: its error is uniform
            eff = max(self._sigma(j), res / math.sqrt(12.0))
            vb = None
            if with_velocity:
                vb = _bucket(max(1.25 * math.sqrt(self._vs[j] / 6.0), 1e-9))
            sb = _bucket(eff)
            # the observer's bandwidth: as fast as ``jerk`` allows, but slow enough that its
            # acceleration noise, seen through the rows as input noise (σ_a / b), stays below
            # ``input_noise``; σ_a grows as jerk^(5/6), so one probe solve gives the jerk
            jerk = self.jerk
            probe = _gains(self.dt, sb, jerk, vb)
            target = self.input_noise * self._b[j]
            # (until b is identified b̂ is a guess and the observer must correct it fast)
            if self._identified[j] and probe.std[2] > target:
                jerk = _jerk_bucket(jerk * (target / probe.std[2]) ** 1.2)
            key = (self.dt, sb, jerk, vb)
            old = keys[j]
            if (
                old is not None
                and not changed_source
                and key not in _GAINS
                and solved
                and key[1] <= old[1]
                and (vb is None or old[3] is None or vb <= old[3])
            ):
                # a smaller noise (less margin) can wait for the next retune: one Riccati solve
                # per step at most, so no step stalls for several joints at once
                gains.append(self._gain[j])
                continue
            solved = solved or key not in _GAINS
            keys[j] = key
            og = _gains(*key)
            sq, sv, _ = og.std
            # margins on the state only: an acceleration error moves the position by dt²·δa
            # in one step and is corrected the next; the braking capacity keeps a spare
            # the measurement bounds the position too, whatever the observer's model says
            row = [*og.position, kappa * sq + 0.5 * res, kappa * sv, kappa * eff + 0.5 * res]
            # innovations beyond what the noise explains are model error (index 6)
            row.append(kappa * eff / math.sqrt(max(1.0 - og.position[0], 1e-12)) + 0.5 * res)
            if og.velocity is not None:
                row += list(og.velocity)
            gains.append(tuple(row))
        self._gain = gains
        self._gain_keys = keys

    def observe_next(self, position: ArrayLike) -> None:
        """Optional: the measurement after the last step of an iteration (completes the record
        used for identification; the wrapper passes it)."""
        if self._n_rec < self._rec_cap:
            i0r = self._n_rec * self.n
            self._ry[i0r : i0r + self.n] = _as_vector(
                position, self.n, "position", InvalidMeasurementError
            )
            self._has_next = True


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
