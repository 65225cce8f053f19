"""The first design of the DHI-CBF filter (kept for the paper-literal readings and the ablation).

The default filter is :class:`safety_filter.core.DHICBFFilter`; this module holds the previous
design: the paper-literal readings "time" and "iteration" (and IL-CBF, built on them) and the
previous "predictive" default, which is safe only with noiseless sensing on the plants it was
tuned for (docs/method_filter.md, "Previous design").

::

    f = DHICBFFilterV1(n_joints=1, dt=1e-3, u_min=-0.7, u_max=0.7)   # safe default reading
    f.start_iteration(upper=w_d, lower=None)                       # (T+1, n) rad, or (n,) constants
    for k in range(T):
        u, rec = f.filter(k, nominal, position, velocity)          # N·m, FilterRecord
        robot.apply(u)
    f.end_iteration()

Readings (``reading=``), all built on eq. 26 and the QP of eq. 30:

``"predictive"`` (default; the reading that works on a torque-driven joint)
    eq. 26 along time with Δ a rate (α in 1/s), the lower orders as state-based backward
    differences (known from measured data), the enforced ``Γ_m(k)`` through the one-step
    prediction of y(k+1) by :class:`~safety_filter.data_model.AccelerationDataModel`.
``"time"`` (paper-literal)
    eq. 26 as printed: forward differences along the sample index, α per sample, ``y(k+1) …
    y(k+m)`` predicted by eq. 3 / eq. 17 (:class:`~safety_filter.data_model.IterationDataModel`)
    with the input held.
``"iteration"``
    Δ along iterations (Definition 3, eq. 7): ``Γ_{j,i}(k+1) = Γ_{j-1,i} - Γ_{j-1,i-1} +
    α_j Γ_{j-1,i-1}``, with ``h_i(k+1)`` predicted by eq. 3 and earlier iterations recorded.

Model-free: the filter sees only the measurements passed to :meth:`DHICBFFilterV1.filter`, the
bounds, time and what it recorded itself.
"""

from __future__ import annotations

import inspect
import math
from collections import deque
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from safety_filter.barrier import (
    Alpha,
    BrakingClassK,
    braking_alpha,
    braking_inverse,
    evaluate_affine,
    node_coefficients,
    normalize_alphas,
)
from safety_filter.core import FilterRecord, _active  # the same record as the default filter's
from safety_filter.data_model import AccelerationDataModel, IterationDataModel, PPDEstimator
from safety_filter.errors import ConfigurationError, InvalidMeasurementError, InvalidNominalError
from safety_filter.qp import ProxQPSolver, QPSolution, solve_separable

__all__ = [
    "CONSTANT_ALPHA",
    "DEFAULT_ALPHA",
    "PAPER_ALPHA",
    "READINGS",
    "SOLVERS",
    "DHICBFFilterV1",
    "FilterFactoryV1",
    "FilterRecord",
]

READINGS: tuple[str, ...] = ("predictive", "time", "iteration")
SOLVERS: tuple[str, ...] = ("auto", "exact", "proxsuite")

PAPER_ALPHA: tuple[float, float] = (0.4, 0.35)
"""Table I: α_1 = 0.4, α_2 = 0.35 (per sample in the literal reading)."""

CONSTANT_ALPHA: tuple[float, float] = (3.0, 3.0)
"""The largest constant gains (1/s) of the predictive reading that kept every tested nominal
safe; the predictive default for orders 1 and 3 (the braking curve is defined for order 2)."""

DEFAULT_ALPHA: dict[str, tuple[Any, ...]] = {
    "predictive": (BrakingClassK(), 30.0),
    "time": PAPER_ALPHA,
    "iteration": PAPER_ALPHA,
}
"""Default class-K functions per reading: for "predictive" (order 2) the data-driven braking
curve ``α_1(h) = sqrt(2 a h)`` and α_2 = 30/s; per sample / per iteration for the literal
readings (the paper's values). See docs/method_filter.md for the choice."""


# Direct ufunc reductions: ndarray.min()/.any() go through a Python wrapper that costs more
# than the reduction itself on (2, n) arrays.
_MIN = np.minimum.reduce
_ANY = np.logical_or.reduce

_FORM = {"predictive": "backward", "time": "forward", "iteration": "iteration"}


def _as_vector(value: Any, n: int, what: str, error: type[Exception]) -> NDArray[np.float64]:
    try:
        arr = np.array(value, dtype=np.float64)  # a copy: the caller may reuse its buffer
    except (TypeError, ValueError) as exc:
        raise error(f"{what} must be {n} numbers, got {value!r} ({exc})") from None
    if arr.shape != (n,):
        if arr.size == n and arr.ndim <= 2:
            arr = arr.reshape(n)
        else:
            raise error(f"{what} must have shape ({n},), got shape {arr.shape}")
    total = float(arr.sum())
    if total - total != 0.0 and not np.isfinite(arr).all():  # NaN/inf make the sum NaN/inf
        raise error(f"{what} must be finite, got {arr}")
    return arr


def _floats(value: Any, n: int, what: str, error: type[Exception]) -> list[float]:
    """n finite numbers as a list of floats (the list paths); raises ``error`` otherwise."""
    if type(value) is np.ndarray and value.shape == (n,) and value.dtype.kind == "f":
        x = value.tolist()
        total = sum(x)
        if total - total == 0:  # NaN/inf make the sum NaN/inf
            return x
    if type(value) is np.ndarray and value.shape == (n,) and value.dtype.kind in "fiu":
        x = value.astype(np.float64).tolist()
    elif (
        n == 1
        and isinstance(value, float | int | np.floating | np.integer)
        and not isinstance(value, bool | np.bool_)
    ):
        x = [float(value)]
    else:
        x = _as_vector(value, n, what, error).tolist()  # raises on a bad shape or type
    total = sum(x)
    if total - total != 0 and not all(map(math.isfinite, x)):  # NaN/inf make the sum NaN/inf
        raise error(f"{what} must be finite, got {value!r}")
    return x


def _bounds_array(
    value: Any, n: int, horizon: int | None, what: str, fill: float
) -> NDArray[np.float64]:
    if value is None:
        arr = np.full((1 if horizon is None else horizon + 1, n), fill)
    else:
        arr = np.array(value, dtype=np.float64)
        if arr.ndim == 0 or arr.shape == (n,):
            arr = np.broadcast_to(arr, (1 if horizon is None else horizon + 1, n)).copy()
        elif arr.ndim == 1 and n == 1:
            arr = arr[:, None]
        if (
            arr.ndim != 2
            or arr.shape[1] != n
            or (horizon is not None and arr.shape[0] != horizon + 1)
        ):
            expect = f"(T+1, {n})" if horizon is None else f"({horizon + 1}, {n})"
            raise ConfigurationError(
                f"{what} must be None, a number, ({n},) constants or an array {expect}; got "
                f"shape {arr.shape}"
            )
    if np.isnan(arr).any():
        raise ConfigurationError(f"{what} contains NaN (use +inf/-inf for 'no bound')")
    if (fill > 0 and np.isneginf(arr).any()) or (fill < 0 and np.isposinf(arr).any()):
        raise ConfigurationError(f"{what} has an infinity of the wrong sign")
    return arr


def _alpha1(h: float, p: tuple[float, ...]) -> float:
    """The braking α_1(h) on floats; ``p = (2a, h_0, c0, sqrt(2a), c0 + h_0/dt)``."""
    if h >= 0:
        return math.sqrt(p[0] * (h + p[1])) - p[2]
    return p[2] - math.sqrt(p[0] * (p[1] - h))


def _inverse1(q: float, p: tuple[float, ...], dt: float) -> float:
    """:func:`~safety_filter.barrier.braking_inverse` on floats."""
    qq = abs(q) + p[4]
    s = 2.0 * qq / (p[3] + math.sqrt(p[0] + 4.0 * qq / dt))
    return s * s - p[1] if q >= 0 else p[1] - s * s


def _checked_options(options: Any, cls: type, what: str) -> dict[str, Any]:
    """A copy of the keyword options of ``cls``; unknown keys raise, listing the valid ones."""
    if options is None:
        return {}
    if not isinstance(options, dict):
        raise ConfigurationError(f"{what} must be a dict or None, got {options!r}")
    params = inspect.signature(cls.__init__).parameters
    valid = [p.name for p in params.values() if p.kind is inspect.Parameter.KEYWORD_ONLY]
    bad = sorted(set(options) - set(valid))
    if bad:
        raise ConfigurationError(
            f"unknown {what} key(s) {', '.join(map(repr, bad))}; valid keys: {', '.join(valid)}"
        )
    return dict(options)


class DHICBFFilterV1:
    """Discrete high-order iterative CBF safety filter (paper eqs. 26-30), gymnasium-free.

    Args:
        n_joints: number of controlled joints n.
        dt: control period (s).
        u_min, u_max: input box (N·m), a number or one per joint.
        order: m in {1, 2, 3} (relative degree of the barrier; the paper uses 2).
        alpha: class-K functions α_1 … α_m: constants or vectorised callables; one value is used
            for every order. ``None`` takes :data:`DEFAULT_ALPHA` of the reading.
        reading: "predictive" (default, safe), "time" (paper-literal) or "iteration".
        solver: "auto" (closed form for separable rows, proxsuite for coupled ones), "exact" or
            "proxsuite" (forces the QP solver, for comparison).
        model_options: keyword arguments of
            :class:`~safety_filter.data_model.AccelerationDataModel` ("predictive").
        ppd_options: keyword arguments of :class:`~safety_filter.data_model.PPDEstimator`
            (literal readings).
        proxsuite_max_iter: iteration cap of proxsuite.
        margin_cap: largest robustness margin (rad) by which the bounds are tightened
            ("predictive"; see :meth:`bound_margin`).
    """

    def __init__(
        self,
        n_joints: int,
        dt: float,
        u_min: ArrayLike,
        u_max: ArrayLike,
        *,
        order: int = 2,
        alpha: Alpha | Sequence[Alpha] | None = None,
        reading: str = "predictive",
        solver: str = "auto",
        model_options: dict[str, Any] | None = None,
        ppd_options: dict[str, float] | None = None,
        proxsuite_max_iter: int = 50,
        margin_cap: float = 2e-3,
    ) -> None:
        if reading not in READINGS:
            raise ConfigurationError(
                f"unknown reading {reading!r}; valid readings: {', '.join(READINGS)}"
            )
        if solver not in SOLVERS:
            raise ConfigurationError(
                f"unknown solver {solver!r}; valid solvers: {', '.join(SOLVERS)}"
            )
        if not (isinstance(n_joints, int | np.integer) and n_joints >= 1):
            raise ConfigurationError(f"n_joints must be a positive integer, got {n_joints!r}")
        if not (np.isfinite(dt) and dt > 0):
            raise ConfigurationError(f"dt must be a positive number of seconds, got {dt!r}")
        n = int(n_joints)
        self.n, self.dt, self.reading, self.solver_choice = n, float(dt), reading, solver
        self.u_min = _as_vector(np.broadcast_to(u_min, (n,)), n, "u_min", ConfigurationError)
        self.u_max = _as_vector(np.broadcast_to(u_max, (n,)), n, "u_max", ConfigurationError)
        if not (self.u_min < self.u_max).all():
            raise ConfigurationError(
                f"need u_min < u_max per joint, got {self.u_min}, {self.u_max}"
            )
        if alpha is None:
            if order == 2:
                alpha = DEFAULT_ALPHA[reading]
            else:
                alpha = CONSTANT_ALPHA[0] if reading == "predictive" else DEFAULT_ALPHA[reading][0]
        self.order = int(order) if isinstance(order, int | np.integer) else order
        self.alphas = normalize_alphas(alpha, order)  # validates the order too
        self.form = _FORM[reading]
        self.tau = self.dt if reading == "predictive" else 1.0
        self._braking = isinstance(self.alphas[0], BrakingClassK)
        if self._braking and reading != "predictive":
            raise ConfigurationError(
                f"the braking class-K function needs reading='predictive' (Δ as a rate), got "
                f"{reading!r}"
            )
        self._decel = np.full((2, n), np.nan)  # braking deceleration a (rad/s²), per iteration
        self._constant = not self._braking and not any(callable(a) for a in self.alphas)
        self._coef = (
            node_coefficients(self.form, self.alphas, self.tau)  # type: ignore[arg-type]
            if self._constant
            else None
        )
        self.model_options = _checked_options(model_options, AccelerationDataModel, "model_options")
        self.ppd_options = _checked_options(ppd_options, PPDEstimator, "ppd_options")
        PPDEstimator(1, 1, **self.ppd_options)  # validates the values now, not at the first reset
        if not (
            isinstance(proxsuite_max_iter, int | np.integer)
            and not isinstance(proxsuite_max_iter, bool)
            and proxsuite_max_iter >= 1
        ):
            raise ConfigurationError(
                f"proxsuite_max_iter must be an integer >= 1, got {proxsuite_max_iter!r}"
            )
        self.proxsuite_max_iter = int(proxsuite_max_iter)
        if not (np.isfinite(margin_cap) and margin_cap >= 0):
            raise ConfigurationError(
                f"margin_cap must be a finite number >= 0 rad, got {margin_cap}"
            )
        self.margin_cap = float(margin_cap)
        self.model = AccelerationDataModel(n, self.dt, **self.model_options)
        self.iteration_model: IterationDataModel | None = None
        self._prox: ProxQPSolver | None = None
        self._iter_y: deque[NDArray[np.float64]] = deque(maxlen=3)  # outputs of past iterations
        self.iteration = -1
        self.horizon: int | None = None
        self._running = False
        self._fast = self._brake_list = False

    # ------------------------------------------------------------------ iteration life cycle
    def start_iteration(
        self, upper: Any = None, lower: Any = None, horizon: int | None = None
    ) -> None:
        """Begin an iteration with bounds over it.

        Args:
            upper: upper bound w_d (rad): None, a number, ``(n,)`` constants, or ``(T+1, n)``
                samples at t_k = k·dt (+inf where none).
            lower: lower bound w_l (rad), same forms (-inf where none).
            horizon: T; needed with constant bounds for the "time"/"iteration" readings (they
                store whole iterations), otherwise taken from the bound arrays.
        """
        n = self.n
        shapes = [np.shape(b) for b in (upper, lower) if b is not None and np.ndim(b) == 2]
        if horizon is None and shapes:
            horizon = shapes[0][0] - 1
        if horizon is None and self.reading != "predictive":
            raise ConfigurationError(
                f"reading {self.reading!r} stores whole iterations: give bound arrays (T+1, n) "
                "or horizon=T"
            )
        if self.horizon is not None and horizon is not None and horizon != self.horizon:
            if self.reading != "predictive":
                raise ConfigurationError(
                    f"horizon changed from {self.horizon} to {horizon}; the iteration-domain "
                    "readings need the same T in every iteration"
                )
        self.horizon = horizon
        self.upper = _bounds_array(upper, n, horizon, "upper", np.inf)
        self.lower = _bounds_array(lower, n, horizon, "lower", -np.inf)
        if (self.lower > self.upper).any():
            raise ConfigurationError(
                "lower bound above upper bound somewhere: the safe set is empty"
            )
        self._nb = self.upper.shape[0]
        self.iteration += 1
        self._running = True
        self._k_last = -1
        self._u_last: NDArray[np.float64] | None = None
        self._u_last1 = 0.0
        self._y_hist: deque[NDArray[np.float64]] = deque(maxlen=max(self.order, 1))
        self._v_hist: deque[NDArray[np.float64]] = deque(maxlen=max(self.order, 1))
        self.model.start_iteration()
        if horizon is not None:
            self._traj_y = np.full((horizon + 1, n), np.nan)
            self._traj_u = np.full((horizon, n), np.nan)
        if self.reading != "predictive" and self.iteration_model is None:
            self.iteration_model = IterationDataModel(horizon, n, **self.ppd_options)  # type: ignore[arg-type]
        self._fast = self._fast_eligible()
        if self._fast:
            self._prepare_fast()
        if self._braking:
            self._prepare_braking()

    def bound_margin(self) -> float:
        """Robustness margin (rad) by which both bounds are tightened.

        A one-step prediction error ε of y(k+1) is a velocity error ε/dt the next step corrects;
        through ``Γ_1 = ḣ + α_1 h`` it moves h by about ε/(dt·α_1). The margin is that, from the
        data model's recent largest error (times its ``margin_gain``), capped at
        ``margin_cap``."""
        a1 = self.alphas[0]
        if isinstance(a1, BrakingClassK):
            # the error acts near the bound, where α_1 ≈ κ h
            return min(self.margin_cap, self.model.margin / (self.dt * a1.slope))
        slope = float(a1(np.array(1.0))) if callable(a1) else float(a1)
        return min(self.margin_cap, self.model.margin / (self.dt * max(slope, 1e-12)))

    def braking_deceleration(self) -> NDArray[np.float64]:
        """The braking barrier's deceleration a (rad/s²) of this iteration, ``(2, n)``: row 0 away
        from the upper bounds, row 1 away from the lower ones (NaN before the first
        iteration or without the braking class-K function)."""
        return self._decel.copy()

    def _prepare_braking(self) -> None:
        """Per iteration: the braking deceleration from the identified model, and the bounds as
        ``bw = [w_d, -w_l]`` so that ``h = bw - sgn·y`` for both rows."""
        br = self.alphas[0]
        assert isinstance(br, BrakingClassK)
        # a_avail = b̂·|u_lim| - |ĉ|_max per bound direction: the torque that brakes away from
        # the upper bound is u_min, from the lower one u_max.
        self._ulim = np.stack([-self.u_min, self.u_max])
        self._brk = br
        a2 = self.alphas[1]
        self._a2_const = None if callable(a2) else float(a2)  # type: ignore[arg-type]
        up, lo = self.upper, self.lower
        nb = self._nb
        ks = np.arange(nb)
        en = np.ones((nb, 2, self.n), dtype=bool)
        for d in (-1, 0, 1):
            i = np.clip(ks + d, 0, nb - 1)
            en[:, 0] &= np.isfinite(up[i])
            en[:, 1] &= np.isfinite(lo[i])
        self._ben = en
        self._bw = np.stack(
            [np.where(np.isfinite(up), up, 0.0), np.where(np.isfinite(lo), -lo, 0.0)], axis=1
        )
        self._sgn = np.array([[1.0], [-1.0]])
        # List path (diagonal data model with float state, constant α_2, closed form).
        self._brake_list = (
            self.model._lists
            and self._a2_const is not None
            and self.solver_choice != "proxsuite"
            and type(self)._predict_next is DHICBFFilterV1._predict_next
        )
        self._imargin = 1.0 / (self.dt * br.slope)
        if self._brake_list:
            # per k, lists over the joints: w_d, w_l, their rates (rad/s) and which rows exist
            # (h(k) - h(k-1) = bw(k) - bw(k-1) - sgn·dt·v: the margin cancels)
            kp = np.clip(ks - 1, 0, nb - 1)
            dw = np.where(en, (self._bw - self._bw[kp]) / self.dt, 0.0)
            wu, wl = self._bw[:, 0].tolist(), (-self._bw[:, 1]).tolist()
            dwu, dwl = dw[:, 0].tolist(), (-dw[:, 1]).tolist()
            enu, enl = en[:, 0].tolist(), en[:, 1].tolist()
            # one tuple per k: (w_d(k), w_d(k+1), ẇ_d(k), upper rows, the same for w_l)
            self._rowsL = [
                (wu[k], wu[kn], dwu[k], enu[k], wl[k], wl[kn], dwl[k], enl[k])
                for k, kn in zip(range(nb), [*range(1, nb), nb - 1], strict=True)
            ]
            n = self.n
            self._offsL = (n, 2 * n, 3 * n, 4 * n, 5 * n, 6 * n, 7 * n, 8 * n)
            self._ulimL = self._ulim.tolist()
            self._uminL, self._umaxL = self.u_min.tolist(), self.u_max.tolist()
            self._y_prevL = [0.0] * self.n
            self._u_lastL: list[float] = [0.0] * self.n
            self._c2f = 1.0 - self._a2_const * self.dt  # type: ignore[operator]
        if br.deceleration is not None:
            self._set_decel(np.full((2, self.n), br.deceleration))
        else:
            self._set_decel(self._decel_estimate())

    def _decel_estimate(self) -> NDArray[np.float64]:
        br = self._brk
        m = self.model
        return np.maximum(br.fraction * (self._ulim * m.b - m.residual_signed_max), br.floor)

    def _shrink_decel(self) -> None:
        """Within an iteration a may only decrease: when the data show less authority than at
        the start (|ĉ| grows, e.g. coupling from other joints in iteration 0), the barrier
        tightens at once; it is relaxed only at the next iteration's start."""
        new = self._decel_estimate()
        if _ANY(new < self._decel, axis=None):
            self._set_decel(np.minimum(new, self._decel))

    def _set_decel(self, dec: NDArray[np.float64]) -> None:
        self._decel = dec
        h0 = self._brk.offset(dec)
        self._h0 = h0
        if self._brake_list:
            # per row and joint: (2a, h_0, c0, sqrt(2a), c0 + h_0/dt) of the braking
            # α_1(h) = sqrt(2a(h + h_0)) - c0
            c0 = np.sqrt(2.0 * dec * h0)
            terms = (2.0 * dec, h0, c0, np.sqrt(2.0 * dec), c0 + h0 / self.dt)
            flat = list(zip(*(x.ravel().tolist() for x in terms), strict=True))
            self._pL = [flat[: self.n], flat[self.n :]]
            self._decL = dec.tolist()

    def _fast_eligible(self) -> bool:
        """The predictive reading with constant α and a diagonal data model has a closed form
        that needs no QP assembly at all (the common case; several times faster)."""
        return (
            self.reading == "predictive"
            and self._constant
            and self.solver_choice != "proxsuite"
            and type(self)._predict_next is DHICBFFilterV1._predict_next
        )

    def _prepare_fast(self) -> None:
        """Per iteration: the bound part of every Γ_j row, ``Σ_p C[j, p] w(k+1-p)``, for all k."""
        coef = self._coef
        assert coef is not None
        m, nb = self.order, self._nb
        ks = np.arange(nb)
        wu = np.zeros((m + 1, nb, self.n))
        wl = np.zeros((m + 1, nb, self.n))
        en_u = np.ones((nb, self.n), dtype=bool)
        en_l = np.ones((nb, self.n), dtype=bool)
        for p in range(m + 1):
            up, lo = self._bound_at(ks + 1 - p)
            en_u &= np.isfinite(up)
            en_l &= np.isfinite(lo)
            wu += coef[:, p, None, None] * np.where(np.isfinite(up), up, 0.0)[None]
            wl += coef[:, p, None, None] * np.where(np.isfinite(lo), lo, 0.0)[None]
        self._wu = np.where(en_u[None], wu, np.inf)
        self._wl = np.where(en_l[None], wl, -np.inf)
        self._c0 = float(coef[-1, 0])
        self._csum = float(coef[-1].sum())  # = α_1 ⋯ α_m: Γ_m of a constant shift of h
        self._cpast = coef[:, 1:]  # (m+1, m): weights of y(k), ..., y(k+1-m)
        self._yh = np.zeros((m, self.n))
        self._vh = np.zeros((m, self.n))
        self._enabled_fast = np.stack([en_u, en_l], axis=1)  # (nb, 2, n)
        self._nan_fast = np.where(self._enabled_fast, 0.0, np.nan)
        self._k2: NDArray[np.float64] | None = None
        if m == 2 and self.n > 1:
            # Order 2: past positions y(k), y(k) - dt v(k), the prediction y0 and the row sum s
            # are all linear in (y, v, ĉ): one matrix product per step.
            c0, dt, pc = self._c0, self.dt, self._cpast
            rows = [[pc[j, 0] + pc[j, 1], -dt * pc[j, 1], 0.0] for j in range(m + 1)]
            rows.append([c0 + pc[m, 0] + pc[m, 1], c0 * dt - dt * pc[m, 1], c0 * dt * dt])
            rows.append([1.0, dt, dt * dt])
            self._k2 = np.array(rows)
            self._z = np.zeros((3, self.n))
        if self.n == 1:
            self._wu1 = [row[:, 0].tolist() for row in self._wu]
            self._wl1 = [row[:, 0].tolist() for row in self._wl]
            self._cp1 = self._cpast.tolist()
            self._yh1 = [0.0] * m
            self._vh1 = [0.0] * m
            self._y_prev1 = 0.0
            self._umin1, self._umax1 = float(self.u_min[0]), float(self.u_max[0])
            a1 = self.alphas[0]
            self._imargin = 1.0 / (self.dt * max(float(a1), 1e-12))  # type: ignore[arg-type]

    def end_iteration(self) -> None:
        """Finish the iteration: store what was measured and applied (for the iteration-domain
        data model and barrier)."""
        if not self._running:
            raise RuntimeError("end_iteration() without start_iteration()")
        self._running = False
        if self.horizon is None:
            return
        y = self._traj_y.copy()
        last = np.flatnonzero(np.isfinite(y).all(axis=1))
        if last.size:  # hold the last measurement to the end (an abandoned iteration)
            y[last[-1] + 1 :] = y[last[-1]]
        self._iter_y.appendleft(y)
        if self.model.iteration_fit and last.size and last[-1] == self.horizon - 1:
            # the filter saw y(0) … y(T-1); u(T-1) moved only the unseen y(T)
            self.last_fit = self.model.refit(self._traj_y[:-1], self._traj_u[:-1])
        if self.iteration_model is not None:
            u = np.nan_to_num(self._traj_u, nan=0.0)
            self.iteration_model.end_iteration(y, u)

    def abandon_iteration(self) -> None:
        """Drop the running iteration (e.g. the env was reset mid-episode and will run the same
        iteration index again): nothing of it is stored for the iteration-domain data model or
        barrier, and the iteration counter is rolled back. What the time-domain data model
        identified (b̂, error statistics) is kept: it is measured data, not an iteration."""
        if not self._running:
            raise RuntimeError("abandon_iteration() without start_iteration()")
        self._running = False
        self.iteration -= 1

    # ------------------------------------------------------------------ helpers
    def _bound_at(self, idx: NDArray[np.intp]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        i = np.clip(idx, 0, self._nb - 1)
        return self.upper[i], self.lower[i]

    def _check(
        self, k: int, nominal: Any, position: Any, velocity: Any
    ) -> tuple[NDArray[np.float64], ...]:
        if not self._running:
            raise RuntimeError("call start_iteration() before filter()")
        if k != self._k_last + 1:
            raise ConfigurationError(
                f"steps must be consecutive: expected k={self._k_last + 1}, got {k}"
            )
        if self.horizon is not None and k >= self.horizon:
            raise ConfigurationError(f"step k={k} is past the horizon T={self.horizon}")
        n = self.n
        shape = (n,)
        if (
            velocity is not None
            and type(nominal) is np.ndarray
            and type(position) is np.ndarray
            and type(velocity) is np.ndarray
            and nominal.shape == shape
            and position.shape == shape
            and velocity.shape == shape
        ):
            # The common case in one conversion and one finiteness test (a fresh copy each).
            try:
                both = np.array((nominal, position, velocity), dtype=np.float64)
            except (TypeError, ValueError):
                both = None  # the per-argument checks below name the bad one
            if both is not None:
                total = float(both.sum())
                if total - total == 0.0:
                    return both[0], both[1], both[2]
        u_nom = _as_vector(nominal, n, "nominal action", InvalidNominalError)
        y = _as_vector(position, n, "position", InvalidMeasurementError)
        if velocity is None:
            v = (y - self._y_hist[0]) / self.dt if self._y_hist else np.zeros(n)
        else:
            v = _as_vector(velocity, n, "velocity", InvalidMeasurementError)
        return u_nom, y, v

    # ------------------------------------------------------------------ the control step
    def filter(
        self, k: int, nominal: Any, position: Any, velocity: Any = None
    ) -> tuple[NDArray[np.float64], FilterRecord]:
        """Filter the nominal input of control step k.

        Args:
            k: step index in the iteration (0, 1, … consecutively).
            nominal: Ξ(k) (N·m), shape (n,).
            position: measured y(k) (rad), shape (n,).
            velocity: measured joint velocity (rad/s), or None (then the backward difference of
                positions; at k = 0 the joint is taken at rest).

        Returns:
            ``(u, record)``: the safe input (N·m, finite, inside the box) and the record.

        Raises:
            InvalidNominalError: nominal with the wrong shape or NaN/inf.
            InvalidMeasurementError: position/velocity with the wrong shape or NaN/inf.
        """
        if self._braking and self._brake_list:
            return self._filter_brake_list(k, nominal, position, velocity)
        if self._fast and self.n == 1:
            return self._filter_fast1(k, nominal, position, velocity)
        u_nom, y, v = self._check(k, nominal, position, velocity)
        self.model.observe(y, v, self._u_last)
        if self._fast:
            return self._filter_fast(k, u_nom, y, v)
        if self._braking:
            return self._filter_brake(k, u_nom, y, v)
        if self.horizon is not None:
            self._traj_y[k] = y
        if self.reading == "predictive":
            node_y0, node_g, measured = self._nodes_predictive(k, y, v)
        elif self.reading == "time":
            node_y0, node_g, measured = self._nodes_time(k, y)
        else:
            node_y0, node_g, measured = self._nodes_iteration(k, y)
        sol, gammas = self._solve(k, u_nom, node_y0, node_g, measured)
        u = sol.u
        if self.reading == "predictive":
            g = node_g[0]
            self.model.remember(node_y0[0] + (g @ u if g.ndim == 2 else g * u))
        self._y_hist.appendleft(y)
        self._u_last = u
        self._k_last = k
        if self.horizon is not None:
            self._traj_u[k] = u
        rec = FilterRecord(
            nominal=u_nom,
            applied=u,
            correction=u - u_nom,
            gammas=gammas,
            active=sol.active,
            status=sol.status,
            fallback=sol.fallback,
            solver=sol.solver,
        )
        return u, rec

    def _brake_rhs(
        self, h_k: NDArray[np.float64], h_p: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(Γ_1(k), h*)``: Γ_2(k) ≥ 0 ⟺ h(k+1) ≥ h*, because
        ``Γ_2 = (Γ_1(k+1) - Γ_1(k))/dt + α_2 Γ_1(k)`` with ``Γ_1(k+1) = (h(k+1) - h(k))/dt +
        α_1(h(k+1))`` is strictly increasing in h(k+1): the nonlinear α_1 is enforced exactly."""
        dt, dec = self.dt, self._decel
        g1 = (h_k - h_p) / dt + braking_alpha(h_k, dec, self._h0)
        if self._a2_const is not None:
            rhs = g1 * (1.0 - self._a2_const * dt)
        else:
            rhs = g1 - dt * np.asarray(self.alphas[1](g1), dtype=np.float64)  # type: ignore[operator]
        with np.errstate(invalid="ignore"):
            return g1, braking_inverse(rhs + h_k / dt, dec, self._h0, dt)

    def _filter_brake(
        self, k: int, u_nom: NDArray[np.float64], y: NDArray[np.float64], v: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], FilterRecord]:
        """The predictive reading with the braking α_1: one row ``h(k+1) ≥ h*`` per bound,
        affine in u through the one-step prediction (diagonal, or coupled for the oracle)."""
        dt, nb, sg, bw = self.dt, self._nb, self._sgn, self._bw
        if self._brk.deceleration is None:
            self._shrink_decel()
        y0, g = self._predict_next(y, v)
        coupled = g.ndim == 2
        ki = k if k < nb else nb - 1
        kn = k + 1 if k + 1 < nb else nb - 1
        kp = min(max(k - 1, 0), nb - 1)
        mg = self.bound_margin()
        # y(k-1) = y(k) - dt v(k): exact for the semi-implicit Euler step (see _filter_fast)
        h_k = bw[ki] - sg * y - mg
        h_p = bw[kp] - sg * (y - dt * v) - mg
        g1, hstar = self._brake_rhs(h_k, h_p)
        en = self._ben[ki]
        b = np.where(en, bw[kn] - mg - sg * y0 - hstar, np.inf)
        a = -sg[:, :, None] * g[None] if coupled else -sg * g
        use_prox = self.solver_choice == "proxsuite" or (
            coupled and self.solver_choice == "auto" and self.n > 1
        )
        if use_prox:
            if self._prox is None:
                self._prox = ProxQPSolver(self.n, max_iter=self.proxsuite_max_iter)
            a3 = a if coupled else a[:, :, None] * np.eye(self.n)[None]
            sol = self._prox.solve(u_nom, a3, np.where(en, b, 0.0), self.u_min, self.u_max, en)
        else:
            ad = a[:, np.arange(self.n), np.arange(self.n)] if coupled else a
            sol = solve_separable(u_nom, ad, b, self.u_min, self.u_max, en)
        u = sol.u
        pred = y0 + (g @ u if coupled else g * u)
        h1 = bw[kn] - sg * pred - mg
        g1n = (h1 - h_k) / dt + braking_alpha(h1, self._decel, self._h0)
        a2g1 = (
            self._a2_const * g1
            if self._a2_const is not None
            else np.asarray(self.alphas[1](g1), dtype=np.float64)  # type: ignore[operator]
        )
        gam = np.stack([h_k + mg, g1, (g1n - g1) / dt + a2g1])
        gam = np.where(en[None], gam, np.nan)
        self.model.remember(pred)
        self._remember(k, y, u)
        rec = FilterRecord(
            u_nom, u, u - u_nom, gam, sol.active, sol.status, sol.fallback, sol.solver
        )
        return u, rec

    def _filter_brake_list(
        self, k: int, nominal: Any, position: Any, velocity: Any
    ) -> tuple[NDArray[np.float64], FilterRecord]:
        """:meth:`_filter_brake` for the diagonal data model and constant α_2 on Python floats,
        joint by joint (up to :data:`~safety_filter.data_model.LIST_JOINTS` joints): the same
        equations and closed form. On arrays this small each numpy call costs more than its
        arithmetic (the array version of this step made ~80 calls), hence floats, and the upper
        and lower rows written out rather than looped over."""
        if not self._running:
            raise RuntimeError("call start_iteration() before filter()")
        if k != self._k_last + 1 or (self.horizon is not None and k >= self.horizon):
            self._check(k, nominal, position, velocity)  # raises the detailed error
        n, dt = self.n, self.dt
        un = _floats(nominal, n, "nominal action", InvalidNominalError)
        y = _floats(position, n, "position", InvalidMeasurementError)
        if velocity is None and k > 0:
            v = [(a - b) / dt for a, b in zip(y, self._y_prevL, strict=True)]
        elif velocity is None:
            v = [0.0] * n
        else:
            v = _floats(velocity, n, "velocity", InvalidMeasurementError)
        self._y_prevL = y
        model = self.model
        model.observe_list(y, v, None if k == 0 else self._u_lastL)
        bm = model._bL
        br = self._brk
        if br.deceleration is None:
            fr, fl = br.fraction, br.floor
            dec_u, dec_l = self._decL
            lim_u, lim_l = self._ulimL
            cup, clo = model._cupL, model._cloL
            for j in range(n):  # the available deceleration fell below a: tighten now
                x = fr * (bm[j] * lim_u[j] - cup[j])
                z = fr * (bm[j] * lim_l[j] - clo[j])
                if (x if x > fl else fl) < dec_u[j] or (z if z > fl else fl) < dec_l[j]:
                    self._shrink_decel()
                    break
        nb = self._nb
        # (the tuple of k holds k + 1's bounds: past the end, k = nb - 1 is held as before)
        wu, wun, dwu, enu, wl, wln, dwl, enl = self._rowsL[k if k < nb else nb - 1]
        mg = min(self.margin_cap, model.margin_gain * model.max_error * self._imargin)
        idt = 1.0 / dt
        c2, a2 = self._c2f, self._a2_const
        dt2, sqrt, inf = model._dt2, math.sqrt, math.inf
        cm = model._cL
        umin, umax = self._uminL, self._umaxL
        pu, pl = self._pL
        # The whole record in one flat list: nominal, applied, correction, then Γ_0, Γ_1, Γ_2 as
        # (3, 2, n) (row 0 upper, 1 lower; NaN where no bound); "active" as (2, n).
        rec_l = un + [math.nan] * (8 * n)
        o_u, o_c, o_g0u, o_g0l, o_g1u, o_g1l, o_g2u, o_g2l = self._offsL
        u_out = [0.0] * n
        act = [False] * (2 * n)
        pred = [0.0] * n
        fallback = False
        for j in range(n):
            yj, vj = y[j], v[j]
            g = dt2 * bm[j]
            y0 = yj + dt * vj + dt2 * cm[j]
            hi, lo = umax[j], umin[j]
            b_u = b_l = inf
            if enu[j]:
                p0, p1, p2, p3, p4 = pu[j]
                hu = wu[j] - yj - mg  # h(k), tightened by the margin
                al = sqrt(p0 * (hu + p1)) - p2 if hu >= 0 else p2 - sqrt(p0 * (p1 - hu))
                gu = dwu[j] - vj + al  # Γ_1(k)
                # Γ_2(k) ≥ 0 ⟺ h(k+1) ≥ h* (the braking inverse, see _brake_rhs)
                q = gu * c2 + hu * idt
                qq = (q if q >= 0 else -q) + p4
                sq = (qq + qq) / (p3 + sqrt(p0 + 4.0 * qq * idt))
                hs_u = sq * sq - p1 if q >= 0 else p1 - sq * sq
                b_u = wun[j] - mg - y0 - hs_u  # row: b_u - g·u ≥ 0
                x = b_u / g
                if x < hi:
                    hi = x
            if enl[j]:
                p0, p1, p2, p3, p4 = pl[j]
                hl = yj - wl[j] - mg
                al = sqrt(p0 * (hl + p1)) - p2 if hl >= 0 else p2 - sqrt(p0 * (p1 - hl))
                gl = vj - dwl[j] + al
                q = gl * c2 + hl * idt
                qq = (q if q >= 0 else -q) + p4
                sq = (qq + qq) / (p3 + sqrt(p0 + 4.0 * qq * idt))
                hs_l = sq * sq - p1 if q >= 0 else p1 - sq * sq
                b_l = y0 - wln[j] - mg - hs_l  # row: b_l + g·u ≥ 0
                x = -b_l / g
                if x > lo:
                    lo = x
            if lo > hi:
                # max-min of the two rows over the box (a missing row never makes it infeasible)
                if b_u != inf and b_l != inf:
                    cross = (b_u - b_l) / (2.0 * g)
                else:
                    cross = umin[j] if b_u != inf else umax[j]
                u = umin[j] if cross < umin[j] else (umax[j] if cross > umax[j] else cross)
                fallback = True
            else:
                x = un[j]
                u = lo if x < lo else (hi if x > hi else x)
            u_out[j] = rec_l[o_u + j] = u
            rec_l[o_c + j] = u - un[j]
            gu_ = g * u
            pred[j] = y0 + gu_
            if b_u != inf:
                p0, p1, p2 = pu[j][:3]
                h1 = hs_u + (b_u - gu_)  # h(k+1) at the applied input
                al = sqrt(p0 * (h1 + p1)) - p2 if h1 >= 0 else p2 - sqrt(p0 * (p1 - h1))
                rec_l[o_g0u + j] = hu + mg
                rec_l[o_g1u + j] = gu
                g2 = ((h1 - hu) * idt + al - gu) * idt + a2 * gu
                rec_l[o_g2u + j] = g2
                act[j] = b_u - gu_ <= 1e-9 * g + 1e-12 * abs(b_u)
            if b_l != inf:
                p0, p1, p2 = pl[j][:3]
                h1 = hs_l + (b_l + gu_)
                al = sqrt(p0 * (h1 + p1)) - p2 if h1 >= 0 else p2 - sqrt(p0 * (p1 - h1))
                rec_l[o_g0l + j] = hl + mg
                rec_l[o_g1l + j] = gl
                g2 = ((h1 - hl) * idt + al - gl) * idt + a2 * gl
                rec_l[o_g2l + j] = g2
                act[n + j] = b_l + gu_ <= 1e-9 * g + 1e-12 * abs(b_l)
        if fallback:
            status = "infeasible"
        else:
            status = "optimal" if True in act else "unconstrained"
        buf = np.array(rec_l)
        model._predL = pred
        self._u_lastL = u_out
        self._k_last = k
        ua = buf[n : 2 * n]
        self._u_last = ua
        if self.horizon is not None:
            self._traj_y[k] = y
            self._traj_u[k] = u_out
        rec = FilterRecord(
            buf[:n],
            ua,
            buf[2 * n : 3 * n],
            buf[3 * n :].reshape(3, 2, n),
            _active(act, n),
            status,
            fallback,
            "exact",
        )
        return ua, rec

    def _remember(self, k: int, y: NDArray[np.float64], u: NDArray[np.float64]) -> None:
        """Record step k's measured position and applied input: the filter's own data."""
        self._y_hist.appendleft(y)
        self._u_last = u
        self._k_last = k
        if self.horizon is not None:
            self._traj_y[k] = y
            self._traj_u[k] = u

    def _fallback(
        self,
        u_nom: NDArray[np.float64],
        lo: NDArray[np.float64],
        hi: NDArray[np.float64],
        infeasible: NDArray[np.bool_],
        cross: NDArray[np.float64],
    ) -> tuple[NDArray[np.float64], bool, str]:
        """Infeasible joints take the max-min input ``cross`` (clipped to the box), the others
        the clamped nominal (the closed forms' shared infeasible branch)."""
        best = np.minimum(np.maximum(cross, self.u_min), self.u_max)
        u = np.where(infeasible, best, np.minimum(np.maximum(u_nom, lo), hi))
        return u, True, "infeasible"

    def _filter_fast(
        self, k: int, u_nom: NDArray[np.float64], y: NDArray[np.float64], v: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], FilterRecord]:
        """Closed form of the predictive reading: per joint ``-c0·g·u + b_U ≥ 0`` and
        ``c0·g·u + b_L ≥ 0`` with ``b = ±(Σ_p C_p w - Σ_p C_p y) - (Π α)·margin``."""
        if self._k2 is not None:
            return self._filter_fast2(k, u_nom, y, v)
        yh, vh = self._yh, self._vh
        m = yh.shape[0]
        if m > 2:
            if k == 0:
                vh[:] = v  # before the first sample: at the first velocity
            else:
                vh[1:] = vh[:-1].copy()
                vh[0] = v
        else:
            vh[0] = v
        # Past positions from measured velocities, y(k-j) = y(k-j+1) - dt v(k-j+1): exact for the
        # semi-implicit Euler step and far less noisy than differences of quantised positions.
        yh[0] = y
        for j in range(1, m):
            yh[j] = yh[j - 1] - self.dt * vh[j - 1]
        y0, g = self.model.predict()
        past = self._cpast @ yh  # (m+1, n)
        s = self._c0 * y0 + past[-1]
        return self._fast_rows(k, u_nom, y, y0, g, past, s)

    def _fast_rows(
        self,
        k: int,
        u_nom: NDArray[np.float64],
        y: NDArray[np.float64],
        y0: NDArray[np.float64],
        g: NDArray[np.float64],
        past: NDArray[np.float64],
        s: NDArray[np.float64],
    ) -> tuple[NDArray[np.float64], FilterRecord]:
        """The closed form shared by :meth:`_filter_fast` and :meth:`_filter_fast2`: the rows
        from the past-position sums ``past`` (m+1, n), their last row's total ``s`` and the
        prediction ``ŷ(k+1) = y0 + g·u``; the clamp or the max-min fallback; the record."""
        ki = k if k < self._nb else self._nb - 1
        cm = self._csum * self.bound_margin()
        b_u = self._wu[-1, ki] - (s + cm)
        b_l = s - (self._wl[-1, ki] + cm)
        cg = self._c0 * g
        icg = 1.0 / cg
        hi = np.minimum(self.u_max, b_u * icg)
        lo = np.maximum(self.u_min, b_l * -icg)
        infeasible = lo > hi
        if infeasible.any():
            cross = (b_u - b_l) * (0.5 * icg)  # the max-min of the two rows
            if np.isnan(cross).any():  # inf - inf: both rows absent (then never infeasible)
                cross = np.where(np.isnan(cross), self.u_min, cross)
            u, fallback, status = self._fallback(u_nom, lo, hi, infeasible, cross)
        else:
            u = np.minimum(np.maximum(u_nom, lo), hi)
            fallback, status = False, ""
        gam = np.empty((self.order + 1, 2, self.n))
        np.subtract(self._wu[:, ki], past, out=gam[:, 0])
        np.subtract(past, self._wl[:, ki], out=gam[:, 1])
        cgu = cg * u
        r = gam[-1]
        np.subtract(b_u, cgu, out=r[0])
        np.add(b_l, cgu, out=r[1])
        active = (r <= 1e-9 * cg) & self._enabled_fast[ki]
        gam += self._nan_fast[ki]  # NaN where a bound is absent
        if not status:
            status = "optimal" if active.any() else "unconstrained"
        self.model.remember(y0 + g * u)
        self._remember(k, y, u)
        rec = FilterRecord(u_nom, u, u - u_nom, gam, active, status, fallback, "exact")
        return u, rec

    def _filter_fast2(
        self, k: int, u_nom: NDArray[np.float64], y: NDArray[np.float64], v: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], FilterRecord]:
        """:meth:`_filter_fast` for order 2 and several joints with one matrix product (the
        same equations; fewer numpy calls)."""
        z = self._z
        z[0] = y
        z[1] = v
        z[2] = self.model._cL if self.model._lists else self.model._c
        k2 = self._k2
        assert k2 is not None  # set by _prepare_fast for order 2 and n > 1
        res = k2 @ z  # rows: past_0, past_1, past_2, s, y0
        g = self.model._dt2 * self.model.b
        return self._fast_rows(k, u_nom, y, res[4], g, res[:3], res[3])

    def _filter_fast1(
        self, k: int, nominal: Any, position: Any, velocity: Any
    ) -> tuple[NDArray[np.float64], FilterRecord]:
        """:meth:`_filter_fast` for one joint on Python floats (same equations)."""
        if not self._running:
            raise RuntimeError("call start_iteration() before filter()")
        if k != self._k_last + 1 or (self.horizon is not None and k >= self.horizon):
            self._check(k, nominal, position, velocity)  # raises the detailed error
        un = _floats(nominal, 1, "nominal action", InvalidNominalError)[0]
        y = _floats(position, 1, "position", InvalidMeasurementError)[0]
        yh, vh = self._yh1, self._vh1
        if velocity is None:
            v = (y - self._y_prev1) / self.dt if k > 0 else 0.0
        else:
            v = _floats(velocity, 1, "velocity", InvalidMeasurementError)[0]
        self._y_prev1 = y
        model = self.model
        model.observe_list([y], [v], None if k == 0 else [self._u_last1])
        m = len(yh)
        if k == 0:
            for j in range(m):
                vh[j] = v
        else:
            vh.insert(0, v)
            vh.pop()
        yh[0] = y
        for j in range(1, m):
            yh[j] = yh[j - 1] - self.dt * vh[j - 1]
        y0, g = model.predict1()
        c0 = self._c0
        ki = k if k < self._nb else self._nb - 1
        cp = self._cp1
        if m == 2:
            y_0, y_1 = yh
            past = [r[0] * y_0 + r[1] * y_1 for r in cp]
        else:
            past = [sum(c * yy for c, yy in zip(row, yh, strict=True)) for row in cp]
        s = c0 * y0 + past[-1]
        cm = self._csum * min(self.margin_cap, model.margin_gain * model.max_error * self._imargin)
        wu, wl = self._wu1, self._wl1
        b_u = wu[-1][ki] - s - cm
        b_l = s - wl[-1][ki] - cm
        cg = c0 * g
        hi = min(self._umax1, b_u / cg)
        lo = max(self._umin1, -b_l / cg)
        if lo > hi:
            cross = (b_u - b_l) / (2.0 * cg)  # the max-min of the two rows
            if cross != cross:
                cross = self._umin1
            u = min(max(cross, self._umin1), self._umax1)
            fallback, status = True, "infeasible"
        else:
            u = min(max(un, lo), hi)
            fallback, status = False, ""
        r_u = b_u - cg * u
        r_l = b_l + cg * u
        en_u = b_u != math.inf
        en_l = b_l != math.inf
        act_u = en_u and r_u <= 1e-9 * cg
        act_l = en_l and r_l <= 1e-9 * cg
        if not status:
            status = "optimal" if (act_u or act_l) else "unconstrained"
        # One buffer for every array of the record (array construction dominates at n = 1).
        nan = math.nan
        buf = np.empty(3 + 2 * (m + 1))
        buf[0] = un
        buf[1] = u
        buf[2] = u - un
        i = 3
        for j in range(m):
            buf[i] = wu[j][ki] - past[j] if en_u else nan
            buf[i + 1] = past[j] - wl[j][ki] if en_l else nan
            i += 2
        buf[i] = r_u if en_u else nan
        buf[i + 1] = r_l if en_l else nan
        gam = buf[3:].reshape(m + 1, 2, 1)
        model._predL = [y0 + g * u]
        self._u_last1 = u
        self._k_last = k
        ua = buf[1:2]
        self._u_last = ua
        if self.horizon is not None:
            self._traj_y[k, 0] = y
            self._traj_u[k, 0] = u
        act = _active([act_u, act_l], 1)
        rec = FilterRecord(buf[0:1], ua, buf[2:3], gam, act, status, fallback, "exact")
        return ua, rec

    # Each _nodes_* returns, for the m+1 nodes of the barrier form: y0 (N, n) and g (N, n) or
    # (N, n, n) so that the predicted output at node p is y0[p] + g[p]·u (g = 0 for measured
    # nodes), plus h of measured nodes (N, 2, n) (NaN at predicted nodes) and the node time
    # indices used for the bounds.
    def _predict_next(
        self, y: NDArray[np.float64], v: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """ŷ(k+1) = y0 + g·u with the data model (the oracle overrides this)."""
        return self.model.predict()

    def _nodes_predictive(
        self, k: int, y: NDArray[np.float64], v: NDArray[np.float64]
    ) -> tuple[Any, ...]:
        m, _n = self.order, self.n
        y0, g = self._predict_next(y, v)
        self._v_hist.appendleft(v)
        past = [y]
        for j in range(1, m):
            # y(k-j) from measured velocities (see _filter_fast); before the first sample: at
            # the first velocity
            vj = self._v_hist[j - 1] if j - 1 < len(self._v_hist) else self._v_hist[-1]
            past.append(past[-1] - self.dt * vj)
        ys = np.vstack([y0[None], np.array(past)])  # (m+1, n): k+1, k, ..., k+1-m
        gs = np.zeros((m + 1, *g.shape))
        gs[0] = g
        idx = k + 1 - np.arange(m + 1)
        return ys, gs, idx

    def _nodes_time(self, k: int, y: NDArray[np.float64]) -> tuple[Any, ...]:
        assert self.iteration_model is not None
        self.iteration_model.start_iteration(y if k == 0 else self._traj_y[0])
        m = self.order
        ys = np.empty((m + 1, self.n))
        gs = np.zeros((m + 1, self.n))
        ys[0] = y
        for p in range(1, m + 1):
            ys[p], gs[p] = self.iteration_model.predict(k, p)
        idx = k + np.arange(m + 1)
        return ys, gs, idx

    def _nodes_iteration(self, k: int, y: NDArray[np.float64]) -> tuple[Any, ...]:
        assert self.iteration_model is not None
        self.iteration_model.start_iteration(y if k == 0 else self._traj_y[0])
        m = self.order
        ys = np.empty((m + 1, self.n))
        gs = np.zeros((m + 1, self.n))
        ys[0], gs[0] = self.iteration_model.predict(k, 1)
        for p in range(1, m + 1):
            # iteration i-p at k+1; before the first iteration: the start pose at rest
            ys[p] = self._iter_y[p - 1][k + 1] if p - 1 < len(self._iter_y) else self._traj_y[0]
        idx = np.full(m + 1, k + 1)
        return ys, gs, idx

    def _solve(
        self,
        k: int,
        u_nom: NDArray[np.float64],
        ys: NDArray[np.float64],
        gs: NDArray[np.float64],
        idx: NDArray[np.intp],
    ) -> tuple[QPSolution, NDArray[np.float64]]:
        n, m = self.n, self.order
        up, lo = self._bound_at(idx)  # (m+1, n)
        enabled = np.stack([np.isfinite(up).all(axis=0), np.isfinite(lo).all(axis=0)])
        upf = np.where(np.isfinite(up), up, 0.0)
        lof = np.where(np.isfinite(lo), lo, 0.0)
        margin = self.bound_margin() if self.reading == "predictive" else 0.0
        # Node h as affine in u: h_up = upf - (ys + gs u) - margin, h_lo = ys + gs u - lof - margin
        hb = np.stack([upf - ys, ys - lof], axis=1) - margin  # (m+1, 2, n)
        coupled = gs.ndim == 3
        if self._constant:
            coef = self._coef  # (m+1, m+1)
            assert coef is not None
            b = np.tensordot(coef[-1], hb, axes=1)  # (2, n)
            gsum = np.tensordot(coef[-1], gs, axes=1)  # (n,) or (n, n)
            a = np.stack([-gsum, gsum])  # (2, n) or (2, n, n)
        else:
            a, b = self._affine_callable(u_nom, hb, gs, coupled)
        use_prox = self.solver_choice == "proxsuite" or (
            coupled and self.solver_choice == "auto" and n > 1
        )
        if use_prox:
            if self._prox is None:
                self._prox = ProxQPSolver(n, max_iter=self.proxsuite_max_iter)
            a3 = a if coupled else a[:, :, None] * np.eye(n)[None]
            sol = self._prox.solve(u_nom, a3, b, self.u_min, self.u_max, enabled)
        else:
            # coupled with n == 1 (or solver="exact"): the diagonal is the row (approximation
            # for n > 1, reported by the solver name)
            ad = a[:, np.arange(n), np.arange(n)] if coupled else a
            sol = solve_separable(u_nom, ad, b, self.u_min, self.u_max, enabled)
        u = sol.u
        # Record Γ_0..Γ_{m-1} at step k and Γ_m at the applied input.
        gu = gs @ u if coupled else gs * u
        h = np.stack([upf - ys - gu, ys + gu - lof], axis=1)
        if self._constant:
            assert self._coef is not None
            gam = np.tensordot(self._coef, h, axes=1)
        else:
            hf = h.reshape(m + 1, 2 * n)
            _, _, levels = evaluate_affine(
                self.form, self.alphas, self.tau, np.zeros((*hf.shape, 1)), hf, np.zeros(1)
            )
            gam = np.array([lv[1].reshape(2, n) for lv in levels] + [h[0]])
        gam[-1] = sol.residual  # Γ_m at the applied input, robustness margin included
        gam = np.where(enabled[None], gam, np.nan)
        return sol, gam

    def _affine_callable(
        self,
        u_nom: NDArray[np.float64],
        hb: NDArray[np.float64],
        gs: NDArray[np.float64],
        coupled: bool,
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Γ_m affine in u for callable α (linearised at the clipped nominal)."""
        n, m = self.n, self.order
        g3 = gs if coupled else gs[:, :, None] * np.eye(n)[None]  # (N, n, n)
        node_a = np.concatenate([-g3, g3], axis=1)  # (N, 2n, n)
        node_b = hb.reshape(m + 1, 2 * n)
        u_lin = np.clip(u_nom, self.u_min, self.u_max)
        a, b, _ = evaluate_affine(self.form, self.alphas, self.tau, node_a, node_b, u_lin)
        a = a.reshape(2, n, n)
        if not coupled:
            a = a[:, np.arange(n), np.arange(n)]
        return a, b.reshape(2, n)


class FilterFactoryV1:
    """Picklable factory of a filter core from an unwrapped PandaILC-v0 env (n joints, dt, the
    box ``±torque_limit``); the options are validated at construction (a probe core is built),
    not at the first reset.

    Args:
        **kwargs: options of :attr:`core_class`.
    """

    core_class: type[DHICBFFilterV1] = DHICBFFilterV1

    def __init__(self, **kwargs: Any) -> None:
        self.kwargs = kwargs
        self._probe()

    def _probe(self) -> None:
        self.core_class(1, 1e-3, -1.0, 1.0, **self.kwargs)

    def __call__(self, base: Any) -> DHICBFFilterV1:
        tl = np.asarray(base.torque_limit, dtype=np.float64)
        return self.core_class(base.n_joints, base.dt, -tl, tl, **self.kwargs)
