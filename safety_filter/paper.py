"""The paper's method as printed, as a comparator: DHI-CBF (eq. 26) on the iteration-domain data
model (eqs. 3, 17, 22), in the two readings of Δ the paper allows, and IL-CBF (Definition 3,
eq. 7).

* ``reading="time"`` -- eq. 26 with forward differences along the sample index and α per
  sample (Table I: α_1 = 0.4, α_2 = 0.35): ``Γ_j(k) = Γ_{j-1}(k+1) − Γ_{j-1}(k) +
  α_j Γ_{j-1}(k)``, the future outputs ``y(k+1) … y(k+m)`` predicted by eq. 3 with the input
  held over the m steps (the only reading that makes an m-step prediction affine in u(k)).
* ``reading="iteration"`` -- Δ along iterations: ``Γ_{j,i}(k+1) = Γ_{j-1,i} − Γ_{j-1,i-1} +
  α_j Γ_{j-1,i-1}``, with ``y_i(k+1)`` predicted by eq. 3 and the earlier iterations recorded
  (before the first: the start pose at rest).
* IL-CBF (:func:`il_cbf`) -- the iteration reading of order 1 with α = 0.4: the paper's
  comparator ([17] in the paper could not be identified; this is our reading of it).

Eq. 3 is ``y_i(k+1) = y_{i-1}(k+1) + Ψ_i(k) (u_i(k) − u_{i-1}(k))`` with Ψ from eq. 17 / eq. 22
(:class:`~safety_filter.data_model.IterationDataModel`); with constant α, Γ_m is a fixed linear
combination of the m+1 node values (:func:`~safety_filter.barrier.node_coefficients`), affine in
u(k), so eq. 30 separates per joint (:func:`~safety_filter.qp.solve_separable`).

These readings do not keep a torque-driven joint inside its bound (docs/method.md gives the
numbers and why); the project's filter is :class:`~safety_filter.core.DHICBFFilter`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from safety_filter.backends import awaits_compiled, compiled_state, resolve_backend
from safety_filter.barrier import node_coefficients
from safety_filter.core import STATUSES, FilterRecord, as_vector
from safety_filter.data_model import IterationDataModel
from safety_filter.errors import ConfigurationError, InvalidMeasurementError, InvalidNominalError
from safety_filter.paper_step import (
    PAPER_STATE,
    READING_ITERATION,
    READING_TIME,
    PaperArrays,
    paper_step,
    record_size,
)
from safety_filter.state import StepResult

__all__ = [
    "PAPER_ALPHA",
    "READINGS",
    "PaperFilter",
    "PaperFilterFactory",
    "PaperStage",
    "il_cbf",
]

READINGS: tuple[str, ...] = ("time", "iteration")
"""The readings of Δ in eq. 26: along the sample index or along iterations."""

PAPER_ALPHA: tuple[float, float] = (0.4, 0.35)
"""Table I: α_1 = 0.4, α_2 = 0.35 (per sample in the time reading, per iteration in the other)."""

_FORM = {"time": "forward", "iteration": "iteration"}


def _bounds(value: Any, n: int, horizon: int, what: str, fill: float) -> NDArray[np.float64]:
    """A bound as a (T+1, n) array: None, a number, (n,) constants or (T+1, n) samples."""
    arr = np.full((horizon + 1, n), fill) if value is None else np.array(value, dtype=np.float64)
    if arr.ndim == 0 or arr.shape == (n,):
        arr = np.broadcast_to(arr, (horizon + 1, n)).copy()
    elif arr.ndim == 1 and n == 1:
        arr = arr[:, None]
    if arr.shape != (horizon + 1, n):
        raise ConfigurationError(
            f"{what} must be None, a number, ({n},) constants or an array ({horizon + 1}, {n}); "
            f"got shape {arr.shape}"
        )
    if np.isnan(arr).any():
        raise ConfigurationError(f"{what} contains NaN (use +inf/-inf for 'no bound')")
    if (fill > 0 and np.isneginf(arr).any()) or (fill < 0 and np.isposinf(arr).any()):
        raise ConfigurationError(f"{what} has an infinity of the wrong sign")
    return arr


class PaperFilter:
    """DHI-CBF as printed (eqs. 3, 17, 22, 26, 30), one call per control step.

    Args:
        n_joints, dt, u_min, u_max: joints, control period (s), the box (N·m).
        reading: "time" or "iteration" (:data:`READINGS`).
        order: m in 1…3 (the paper uses 2).
        alpha: α_1 … α_m, constants (one value for all orders, or one per order); the paper's
            :data:`PAPER_ALPHA` by default.
        ppd_options: keyword arguments of :class:`~safety_filter.data_model.PPDEstimator`
            (``psi_initial``, ``eta``, ``mu``, ``phi``; Table I by default).
        backend: "auto", "python" or "numba" (:mod:`safety_filter.backends`): the step
            (:func:`~safety_filter.paper_step.paper_step`) as written or compiled, the same
            numbers bit for bit; on "numba" the fused loop (:mod:`agents.loop`) runs it too.
    """

    def __init__(
        self,
        n_joints: int,
        dt: float,
        u_min: ArrayLike,
        u_max: ArrayLike,
        *,
        reading: str = "time",
        order: int = 2,
        alpha: float | Sequence[float] | None = None,
        ppd_options: dict[str, float] | None = None,
        backend: str = "auto",
    ) -> None:
        if reading not in READINGS:
            raise ConfigurationError(
                f"unknown reading {reading!r}; valid readings: {', '.join(READINGS)}"
            )
        if isinstance(n_joints, bool) or not (
            isinstance(n_joints, int | np.integer) and n_joints >= 1
        ):
            raise ConfigurationError(f"n_joints must be a positive integer, got {n_joints!r}")
        if isinstance(order, bool) or order not in (1, 2, 3):
            raise ConfigurationError(f"order must be 1, 2 or 3, got {order!r}")
        if not (np.isfinite(dt) and dt > 0):
            raise ConfigurationError(f"dt must be a positive number of seconds, got {dt!r}")
        n = int(n_joints)
        self.n, self.dt, self.reading, self.order = n, float(dt), reading, int(order)
        self.u_min = np.array(
            as_vector(np.broadcast_to(u_min, (n,)), n, "u_min", ConfigurationError)
        )
        self.u_max = np.array(
            as_vector(np.broadcast_to(u_max, (n,)), n, "u_max", ConfigurationError)
        )
        if not (self.u_min < self.u_max).all():
            raise ConfigurationError(
                f"need u_min < u_max per joint, got {self.u_min}, {self.u_max}"
            )
        if alpha is None:
            alpha = PAPER_ALPHA if order == 2 else PAPER_ALPHA[0]
        alphas: list[Any] = [alpha] * order if np.isscalar(alpha) else list(alpha)  # type: ignore[arg-type]
        if len(alphas) != order or not all(
            isinstance(a, int | float) and not isinstance(a, bool) and np.isfinite(a) and a > 0
            for a in alphas
        ):
            raise ConfigurationError(
                f"alpha must be one positive constant or {order} of them, got {alpha!r}"
            )
        self.alphas = tuple(float(a) for a in alphas)
        self.form = _FORM[reading]
        self._coef = node_coefficients(self.form, self.alphas)  # Δ per sample / iteration
        self.ppd_options = dict(ppd_options or {})
        unknown = set(self.ppd_options) - {"psi_initial", "eta", "mu", "phi"}
        if unknown:
            raise ConfigurationError(
                f"unknown ppd_options {sorted(unknown)}; valid: eta, mu, phi, psi_initial"
            )
        IterationDataModel(1, 1, **self.ppd_options)  # validates the values now
        self._backend = resolve_backend(backend)
        # fastpath hook: compiling in the background; the compiled step from the first
        # iteration start after it is ready
        self._awaits_compiled = self._backend == "python" and awaits_compiled(backend)
        self._step: Callable[[PaperArrays, int], int] = paper_step
        if self._backend == "numba":
            self._use_compiled_step()
        self.iteration_model: IterationDataModel | None = None
        self._state = np.zeros(len(PAPER_STATE), dtype=np.int64)
        self._state[PAPER_STATE.reading] = READING_TIME if reading == "time" else READING_ITERATION
        self._state[PAPER_STATE.order] = self.order
        self._past = np.zeros((3, 1, n))  # outputs of past iterations, newest first
        self._recorded = 0
        self._fresh: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None
        self.iteration = -1
        self.horizon: int | None = None
        self.infeasible_steps = 0
        self._running = False

    def start_iteration(self, upper: Any = None, lower: Any = None) -> None:
        """Begin an iteration with bounds ``(T+1, n)`` (rad; +inf / -inf where none): the
        iteration-domain model needs the same T in every iteration."""
        n = self.n
        shapes = [np.shape(b) for b in (upper, lower) if b is not None and np.ndim(b) == 2]
        if not shapes:
            raise ConfigurationError(
                "the paper's readings store whole iterations: give bound arrays (T+1, n)"
            )
        horizon = shapes[0][0] - 1
        if self.horizon is not None and horizon != self.horizon:
            raise ConfigurationError(
                f"horizon changed from {self.horizon} to {horizon}; the iteration-domain "
                "readings need the same T in every iteration"
            )
        self.horizon = horizon
        self.upper = _bounds(upper, n, horizon, "upper", np.inf)
        self.lower = _bounds(lower, n, horizon, "lower", -np.inf)
        if (self.lower > self.upper).any():
            raise ConfigurationError(
                "lower bound above upper bound somewhere: the safe set is empty"
            )
        if self._awaits_compiled:  # fastpath hook: the compiled step once it is ready
            state = compiled_state()
            if state != "pending":
                self._awaits_compiled = False
                if state == "ready":
                    self._use_compiled_step()
        self.iteration += 1
        self._running = True
        self._k_next = 0
        self._traj_y = np.full((horizon + 1, n), np.nan)
        self._traj_u = np.full((horizon, n), np.nan)
        if self.iteration_model is None:
            self.iteration_model = IterationDataModel(horizon, n, **self.ppd_options)
            self._past = np.zeros((3, horizon + 1, n))
            self._state[PAPER_STATE.horizon] = horizon
        self._start_arrays()

    def end_iteration(self) -> None:
        """Store what was measured and applied: the data of eq. 17 and of the iteration axis."""
        if not self._running:
            return
        self._running = False
        assert self.iteration_model is not None
        y = self._traj_y.copy()
        last = np.flatnonzero(np.isfinite(y).all(axis=1))
        if last.size:  # hold the last measurement to the end (an abandoned iteration)
            y[last[-1] + 1 :] = y[last[-1]]
        self._past[1:] = self._past[:-1].copy()
        self._past[0] = y
        self._recorded = min(self._recorded + 1, self._past.shape[0])
        model = self.iteration_model
        if model.y_prev is None and self._fresh is not None and not self._state[PAPER_STATE.fresh]:
            # the first step filled the start pose at rest into the step's own tables
            model.y_prev, model.u_prev = self._fresh[0].copy(), self._fresh[1].copy()
        model.end_iteration(y, np.nan_to_num(self._traj_u, nan=0.0))

    def abandon_iteration(self) -> None:
        """Drop the running iteration: nothing of it is stored, the counter rolls back."""
        if self._running:
            self._running = False
            self.iteration -= 1

    def _start_arrays(self) -> None:
        """The step's arrays for this iteration: eq. 3's tables (the model's, or before the first
        iteration a table the first step fills with the start pose), the recorded iterations."""
        model = self.iteration_model
        assert model is not None and self.horizon is not None
        n, m, horizon = self.n, self.order, self.horizon
        if self._fresh is None:
            self._fresh = (np.empty((horizon + 1, n)), np.zeros((horizon, n)))
            self._state[PAPER_STATE.fresh] = 1
        y_prev, u_prev = (model.y_prev, model.u_prev) if model.y_prev is not None else self._fresh
        assert u_prev is not None
        self._state[PAPER_STATE.recorded] = self._recorded
        c = np.ascontiguousarray
        self.arrays = PaperArrays(
            self._state, self._coef, self.u_min, self.u_max, c(self.upper), c(self.lower),
            c(y_prev), c(u_prev), c(model.ppd.psi), self._past, self._traj_y, self._traj_u,
            np.zeros(n), np.zeros(n), np.zeros((4, m + 1)), np.zeros(record_size(n, m)),
            np.zeros((2, n), dtype=np.bool_),
        )  # fmt: skip

    def _record(self, flat: NDArray[np.float64], active: NDArray[np.bool_], worst: int) -> Any:
        """The :class:`~safety_filter.core.FilterRecord` over a step's output arrays."""
        n = self.n
        return FilterRecord(
            flat[n : 2 * n], flat[:n], flat[2 * n : 3 * n],
            flat[3 * n :].reshape(self.order + 1, 2, n), active, STATUSES[worst], worst == 2,
            "exact",
        )  # fmt: skip

    def filter(
        self, k: int, nominal: ArrayLike, position: ArrayLike, velocity: ArrayLike | None = None
    ) -> tuple[NDArray[np.float64], FilterRecord]:
        """The input of step k (N·m) and its record; ``velocity`` is not used by eq. 3."""
        if not self._running:
            raise RuntimeError("call start_iteration() before filter()")
        if k != self._k_next:
            raise RuntimeError(f"steps must be consecutive: expected k={self._k_next}, got {k}")
        assert self.horizon is not None
        if k >= self.horizon:
            raise ConfigurationError(f"step k={k} is past the horizon T={self.horizon}")
        n = self.n
        u_nom = as_vector(nominal, n, "nominal action", InvalidNominalError)
        y = as_vector(position, n, "position", InvalidMeasurementError)
        if velocity is not None:
            as_vector(velocity, n, "velocity", InvalidMeasurementError)
        ar = self.arrays
        ar.nominal[:], ar.position[:] = u_nom, y
        worst = int(self._step(ar, k))
        self._k_next = k + 1
        if worst == 2:
            self.infeasible_steps += 1
        rec = self._record(ar.flat.copy(), ar.active.copy(), worst)
        return rec.applied, rec

    @property
    def recorded_iterations(self) -> int:
        """Earlier iterations whose outputs the iteration reading can use (0 … 3)."""
        return self._recorded

    @property
    def backend(self) -> str:
        """The implementation of the step in use: "python" or "numba" (a ``backend="auto"``
        filter built while the steps compiled in the background changes to "numba" at an
        iteration start once they are ready)."""
        return self._backend

    def _use_compiled_step(self) -> None:
        from safety_filter.compilation import compiled

        self._step = compiled(paper_step)
        self._backend = "numba"

    def fusion_stage(self) -> PaperStage | None:
        """The step's hooks for a compiled control loop (:mod:`agents.loop`) from the next step
        of the running iteration on, or None (backend "python", no iteration running, a
        subclass with its own ``filter``). The loop runs :func:`paper_step` itself on
        :attr:`arrays`."""
        if self._backend != "numba" or not self._running:
            return None
        if type(self).filter is not PaperFilter.filter:
            return None

        def resume(k: int, infeasible: int) -> None:
            self._k_next = k
            self.infeasible_steps += infeasible

        arrays = self.arrays
        return PaperStage(
            n=self.n,
            k=int(self._k_next),
            measured_velocity=False,
            prepare=lambda: arrays,
            absorb=lambda result: None,
            record=lambda flat, active, result: self._record(flat, active, int(result.worst)),
            resume=resume,
            arrays=arrays,
        )


class PaperStage(NamedTuple):
    """What a compiled control loop needs from a :class:`PaperFilter` on the numba backend
    (:meth:`PaperFilter.fusion_stage`; the fields of :class:`~safety_filter.core.FilterStage`
    and the step's arrays)."""

    n: int
    """Joints."""
    k: int
    """The next step the filter expects."""
    measured_velocity: bool
    """False: eq. 3 reads positions only."""
    prepare: Callable[[], PaperArrays]
    """Before a run of compiled steps: the step's arrays."""
    absorb: Callable[[StepResult], None]
    """After one: nothing (the readings learn between iterations only)."""
    record: Callable[[Any, Any, StepResult], FilterRecord]
    """The :class:`FilterRecord` of a compiled step from its output arrays and result."""
    resume: Callable[[int, int], None]
    """Hand back at step k with the count of infeasible steps the compiled run took."""
    arrays: PaperArrays
    """:func:`~safety_filter.paper_step.paper_step`'s state (its ``flat`` and ``active`` are
    the step's outputs)."""


def il_cbf(
    n_joints: int, dt: float, u_min: ArrayLike, u_max: ArrayLike, *, alpha: float = 0.4, **kw: Any
) -> PaperFilter:
    """IL-CBF as printed (Definition 3, eq. 7): the first-order barrier along iterations,
    ``Θ(y_i(k+1)) − Θ(y_{i-1}(k+1)) ≥ −α Θ(y_{i-1}(k+1))``, ``y_i(k+1)`` by eq. 3."""
    return PaperFilter(n_joints, dt, u_min, u_max, reading="iteration", order=1, alpha=alpha, **kw)


class PaperFilterFactory:
    """Picklable factory of the paper's filter (or IL-CBF, ``il_cbf=True``) from an unwrapped
    PandaILC-v0 env; the options are validated at construction."""

    def __init__(self, *, il_cbf: bool = False, **kwargs: Any) -> None:
        self.il_cbf, self.kwargs = il_cbf, kwargs
        self.backend: str = self(_Probe()).backend
        """The backend of the filters it builds (read by the wrapper before its first reset);
        validates the options now."""

    def __call__(self, base: Any) -> PaperFilter:
        tl = np.asarray(base.torque_limit, dtype=np.float64)
        make = il_cbf if self.il_cbf else PaperFilter
        return make(base.n_joints, base.dt, -tl, tl, **self.kwargs)


class _Probe:
    n_joints, dt, torque_limit = 1, 1e-3, 1.0
