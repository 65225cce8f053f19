"""A standalone task-space safety filter: the pieces of :mod:`safety_filter.constraints`,
:mod:`safety_filter.coupled_model`, :mod:`safety_filter.task_rows` and
:mod:`safety_filter.coupled_qp` in one control step, without gymnasium and without MuJoCo
(the kinematics is a callable).

::

    f = TaskSpaceFilter(7, 1e-3, -0.7, 0.7, [HalfSpace((1, 0, 0), 0.45)], kinematics)
    f.start_iteration(horizon=T, position=q0)
    for k in range(T):
        u, rec = f.filter(k, nominal, position, velocity)     # N·m, TaskSpaceRecord
        robot.apply(u)
    f.observe_next(position)
    f.end_iteration()

Per step: the joint filter's observer (:class:`~safety_filter.model.DataDrivenModel`: state
and margins per joint) gives the state; the rows of every constraint
(:class:`~safety_filter.task_rows.TaskSpaceRows`) are robust over the data model
(:class:`~safety_filter.coupled_model.CoupledGainModel`: its spectral prior, then G identified
from this filter's own record); :class:`~safety_filter.coupled_qp.CoupledQP` projects the
nominal on them and on the per-joint intervals (the torque box, or the joint filter's rows'
intervals when given). See docs/method_task_space.md.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from safety_filter.constraints import Constraint, validate_constraints
from safety_filter.coupled_model import CoupledGainModel
from safety_filter.coupled_qp import CoupledQP
from safety_filter.errors import ConfigurationError, InvalidMeasurementError, InvalidNominalError
from safety_filter.kinematics import Kinematics
from safety_filter.model import DataDrivenModel, StepArrays
from safety_filter.options import FilterOptions
from safety_filter.state import COUNTERS, CURVE_BRAKING, StepConfig, StepResult
from safety_filter.step import observe
from safety_filter.task_rows import RowSet, TaskSpaceRows

__all__ = ["TaskSpaceFilter", "TaskSpaceRecord"]


class TaskSpaceRecord(NamedTuple):
    """What the task-space filter did at one step.

    Attributes:
        nominal, applied, correction: Ξ, u and u − Ξ (N·m), (n,).
        status: "unconstrained", "optimal" or "infeasible" (the max-min fallback).
        solver: "exact" (closed forms), "proxsuite" or "maxmin".
        margin: (R,) each task row's β(t_k) − φ at the measured position (m; < 0: past it).
        gamma1: (R,) Γ_1 of each task row (m/s).
        slack: (2R,) room − worst case at u of each barrier row, then each pull row (m/s²,
            m/s³; ≥ 0: it holds).
        capacity: (R,) the deceleration each row relies on (m/s²).
        active: (2R,) whether each barrier row, then each pull row, binds.
        prior: whether the rows used the data model's prior (G not identified yet).
        solve_time: the QP's wall time (s; 0 when no QP ran).
    """

    nominal: NDArray[np.float64]
    applied: NDArray[np.float64]
    correction: NDArray[np.float64]
    status: str
    solver: str
    margin: NDArray[np.float64]
    gamma1: NDArray[np.float64]
    slack: NDArray[np.float64]
    capacity: NDArray[np.float64]
    active: NDArray[np.bool_]
    prior: bool
    solve_time: float


def _vector(value: Any, n: int, what: str, error: type[Exception]) -> NDArray[np.float64]:
    if isinstance(value, str | bytes | bool):
        raise error(f"{what} must be {n} finite real numbers, got {value!r}")
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError):
        raise error(f"{what} must be {n} finite real numbers, got {value!r}") from None
    if arr.dtype.kind not in "fiu" or arr.shape != (n,):
        raise error(f"{what} must be {n} finite real numbers (shape ({n},)), got {value!r}")
    arr = arr.astype(np.float64)
    if not np.isfinite(arr).all():
        raise error(f"{what} must be finite, got {value!r}")
    return arr


class TaskSpaceFilter:
    """Keep sites of a torque-controlled arm inside task-space constraints, from data.

    Args:
        n_joints: controlled joints n.
        dt: control period (s).
        u_min, u_max: the torque box (N·m), a number or (n,).
        constraints: :class:`~safety_filter.constraints.HalfSpace`,
            :class:`~safety_filter.constraints.Sphere`, :class:`~safety_filter.constraints.Box`.
        kinematics: a :class:`~safety_filter.kinematics.Kinematics` for their sites.
        gain_range: the prior interval of G_ii (rad/s² per N·m), as the joint filter's.
        confidence: standard deviations in every margin and interval.
        braking_fraction, envelope_fraction, slope, alpha2, deceleration_floor: as in
            :class:`~safety_filter.core.DHICBFFilter` (the task rows in m, m/s, m/s²).
        noise_prior: position noise (rad) assumed before the data tell.
        refit_interval: steps between refits in the first iteration.
        gain_model: the data model (None: a :class:`~safety_filter.coupled_model.CoupledGainModel`
            from the options above; the MuJoCo oracle gives M(q)⁻¹ itself).

    Raises:
        ConfigurationError: bad options, unknown sites (the message lists the kinematics'
            sites).
    """

    def __init__(
        self,
        n_joints: int,
        dt: float,
        u_min: ArrayLike,
        u_max: ArrayLike,
        constraints: Sequence[Constraint],
        kinematics: Kinematics,
        *,
        gain_range: tuple[float, float] = (0.1, 100.0),
        confidence: float = 3.0,
        braking_fraction: float = 0.5,
        envelope_fraction: float = 0.3,
        slope: float = 30.0,
        alpha2: float = 30.0,
        deceleration_floor: float = 1e-3,
        noise_prior: float = 1e-4,
        refit_interval: int = 500,
        gain_model: Any = None,
    ) -> None:
        if isinstance(n_joints, bool) or not (
            isinstance(n_joints, int | np.integer) and n_joints >= 1
        ):
            raise ConfigurationError(f"n_joints must be a positive integer, got {n_joints!r}")
        n = int(n_joints)
        if not (isinstance(dt, int | float) and math.isfinite(dt) and dt > 0):
            raise ConfigurationError(f"dt must be a number > 0 (s), got {dt!r}")
        self.n, self.dt = n, float(dt)
        self.u_min = np.broadcast_to(np.asarray(u_min, dtype=np.float64), (n,)).copy()
        self.u_max = np.broadcast_to(np.asarray(u_max, dtype=np.float64), (n,)).copy()
        if (
            not (np.isfinite(self.u_min).all() and np.isfinite(self.u_max).all())
            or (self.u_min >= self.u_max).any()
        ):
            raise ConfigurationError(
                f"need finite u_min < u_max per joint, got {self.u_min}, {self.u_max}"
            )
        if getattr(kinematics, "n", n) != n:
            raise ConfigurationError(
                f"the kinematics is for {kinematics.n} joints, the filter for {n}"
            )
        self.constraints = validate_constraints(constraints)
        self.confidence = float(confidence)
        self.alpha2, self.slope = float(alpha2), float(slope)
        self.braking_fraction, self.envelope_fraction = (
            float(braking_fraction),
            float(envelope_fraction),
        )
        self.floor = float(deceleration_floor)
        self.refit_interval = int(refit_interval)
        self.rows = TaskSpaceRows(
            self.constraints, kinematics, self.dt, self.u_min, self.u_max,
            braking_fraction=braking_fraction, envelope_fraction=envelope_fraction, slope=slope,
            alpha2=alpha2, deceleration_floor=deceleration_floor,
        )  # fmt: skip
        # the joint filter's observer (its state, margins, re-tuning and per-joint gains) on
        # arrays of its own; the rows read its state after each observe()
        opts = FilterOptions(
            gain_range=gain_range, confidence=self.confidence, input_delay=0, max_input_delay=0,
            noise_prior=noise_prior, refit_interval=self.refit_interval, alpha2=self.alpha2,
        )  # fmt: skip
        config = StepConfig(
            dt=self.dt, alpha2=self.alpha2, confidence=self.confidence, order=2,
            curve=CURVE_BRAKING, along_iterations=False, keep=0.0, observes=True,
            return_factor=1.0 / self.braking_fraction, max_hold=opts.max_hold,
            change_steps=opts.change_steps,
        )  # fmt: skip
        self._arrays = StepArrays(n, config)
        self._arrays.joint.u_min[:], self._arrays.joint.u_max[:] = self.u_min, self.u_max
        self.observer = DataDrivenModel(n, self.dt, opts)
        self.observer.bind(self._arrays)
        self.gains: Any = (
            CoupledGainModel(
                n,
                self.dt,
                gain_range=gain_range,
                confidence=self.confidence,
                refit_interval=self.refit_interval,
            )
            if gain_model is None
            else gain_model
        )
        self.qp = CoupledQP(n, max(2 * self.rows.n_rows, 1))
        self.iteration = -1
        self.infeasible_steps = 0
        self._running = False

    # ------------------------------------------------------------------ iteration life cycle
    def start_iteration(
        self, horizon: int, position: ArrayLike, velocity: ArrayLike | None = None
    ) -> None:
        """Begin an iteration of ``horizon`` steps from the start state (rad, rad/s): the
        bounds are sampled on t_k = k·dt and their envelopes planned."""
        if isinstance(horizon, bool) or not (
            isinstance(horizon, int | np.integer) and horizon >= 1
        ):
            raise ConfigurationError(f"horizon must be a positive number of steps, got {horizon!r}")
        _vector(position, self.n, "start position", InvalidMeasurementError)
        self.iteration += 1
        self.rows.start_iteration(int(horizon))
        self._last = int(horizon)
        self.observer.start_iteration(int(horizon))
        self._arrays.new_pipe(2)
        self.gains.start_iteration()
        self._u_last = np.zeros(self.n)
        self._k_next = 0
        self._plan = True  # the envelopes are planned at step 0 with the capacities then
        self._running = True

    def end_iteration(self) -> None:
        """Close the iteration: its record joins the identification data."""
        if not self._running:
            return
        self._running = False
        self.observer.end_iteration()
        self.gains.noise = np.array([self.observer.sigma(j) for j in range(self.n)])
        self.gains.end_iteration()

    def observe_next(self, position: ArrayLike) -> None:
        """The measurement after the last step (completes the identification record)."""
        y = _vector(position, self.n, "position", InvalidMeasurementError)
        self.observer.observe_next(y.tolist())
        self.gains.observe_next(y)

    # ------------------------------------------------------------------ one step
    def filter(
        self,
        k: int,
        nominal: ArrayLike,
        position: ArrayLike,
        velocity: ArrayLike | None = None,
        lower: ArrayLike | None = None,
        upper: ArrayLike | None = None,
    ) -> tuple[NDArray[np.float64], TaskSpaceRecord]:
        """The safe input for step k (N·m), never the unchecked nominal.

        Args:
            k: step index (consecutive from 0).
            nominal: Ξ (N·m), (n,).
            position: measured joint positions (rad), (n,).
            velocity: measured joint velocities (rad/s), or None (estimated).
            lower, upper: per-joint intervals (N·m) the joint filter's separable rows leave
                (None: the torque box); intersected with the box.

        Raises:
            InvalidNominalError, InvalidMeasurementError: bad inputs (nothing is absorbed).
            RuntimeError: outside an iteration, or k out of order.
        """
        if not self._running:
            raise RuntimeError("call start_iteration() before filter()")
        if k != self._k_next:
            raise RuntimeError(f"steps must be consecutive: expected k={self._k_next}, got {k}")
        n = self.n
        xi = _vector(nominal, n, "nominal", InvalidNominalError)
        y = _vector(position, n, "position", InvalidMeasurementError)
        vs = None if velocity is None else _vector(velocity, n, "velocity", InvalidMeasurementError)
        lo = (
            self.u_min
            if lower is None
            else np.maximum(self.u_min, _vector(lower, n, "lower", ConfigurationError))
        )
        hi = (
            self.u_max
            if upper is None
            else np.minimum(self.u_max, _vector(upper, n, "upper", ConfigurationError))
        )
        if (lo > hi).any():
            raise ConfigurationError(f"the joint intervals are empty: lower {lo} > upper {hi}")
        self._k_next = k + 1
        ob, ar = self.observer, self._arrays
        st, counters = ar.joint, ar.counters
        st.position[:] = y
        if vs is not None:
            st.velocity[:] = vs
        counters[COUNTERS.step] = k
        counters[COUNTERS.elapsed] = 1  # one control period per step (no late cycles here)
        counters[COUNTERS.has_velocity] = vs is not None
        ob.before_step(vs is not None)
        changed = observe(st, counters, ar.sent, ar.step_config, vs is not None)
        state = (
            st.q.copy(), st.v.copy(), st.a.copy(), st.margin_q.copy(), st.margin_v.copy(),
            st.margin_y.copy(),
        )  # fmt: skip
        if self._plan:  # the moving rows' envelopes with the capacities of this state
            self._plan = False
            self.rows.plan(self.rows.evaluate(k, y, *state, self.gains).capacity)
        rs: RowSet = self.rows.evaluate(k, y, *state, self.gains)
        sol = self.qp.solve(xi, self._u_last, lo, hi, rs.g_lo, rs.g_hi, rs.room, rs.basis)
        u = sol.u
        if sol.status == "infeasible":
            self.infeasible_steps += 1
        self._u_last = u
        ar.sent[:, 1:] = ar.sent[:, :-1]
        ar.sent[:, 0] = u
        # the observer's record and counters, as the joint filter's step keeps them
        i = int(counters[COUNTERS.recorded])
        if i + 1 < counters[COUNTERS.capacity]:
            ar.record[0, i * n : (i + 1) * n] = y
            ar.record[1, i * n : (i + 1) * n] = u
            counters[COUNTERS.recorded] = i + 1
        observed = int(counters[COUNTERS.observed]) + 1
        counters[COUNTERS.observed] = observed
        every = int(counters[COUNTERS.refit_every])
        ob.after_step(
            StepResult(
                2 if sol.status == "infeasible" else 0,
                (observed & 63) == 0,
                every > 0 and observed % every == 0,
                changed,
            )
        )
        if (k + 1) % self.refit_interval == 0:
            self.gains.noise = np.array([ob.sigma(j) for j in range(n)])
        if self.gains.record(y, u):
            self._plan = True
        rec = TaskSpaceRecord(
            xi, u, u - xi, sol.status, sol.solver, rs.margin, rs.gamma1, sol.slack,
            rs.capacity, sol.active, rs.basis is not None, sol.solve_time,
        )  # fmt: skip
        return u, rec

    def margins(self, position: ArrayLike, t: float) -> NDArray[np.float64]:
        """Every row's β(t) − φ(p) at joint positions ``position`` (m): the distance to each
        constraint (negative: past it)."""
        q = _vector(position, self.n, "position", InvalidMeasurementError)
        pts = self.rows.kinematics(q, np.zeros(self.n), self.rows.sites)
        out = []
        for c in self.constraints:
            geo = c.geometry(np.asarray(pts[c.site].p), np.zeros(3), 0.0)
            out.append(c.bound(np.array([t]))[:, 0] - geo.phi)
        return np.concatenate(out)
