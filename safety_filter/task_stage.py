"""The task-space stage of :class:`~safety_filter.core.DHICBFFilter`'s step (constraints on
sites of the arm: :class:`~safety_filter.constraints.HalfSpace`,
:class:`~safety_filter.constraints.Sphere`, :class:`~safety_filter.constraints.Box`).

A filter built with ``constraints=[...]`` and a ``kinematics`` runs its step in three parts:

1. :func:`~safety_filter.step.filter_rows`: the joint observer absorbs the measurement and
   every joint row is planned, as without constraints;
2. each joint's admissible interval (:func:`~safety_filter.step.joint_interval` within the
   torque box); a joint whose rows cross, or whose row leaves the box, keeps the joint filter's
   own fallback input u* (:func:`~safety_filter.qp.project_interval`) as the interval [u*, u*];
   the task-space rows (:class:`~safety_filter.task_rows.TaskSpaceRows`) are evaluated from the
   joint observer's state and margins, robust over the coupled data model
   (:class:`~safety_filter.coupled_model.CoupledGainModel`), and
   :class:`~safety_filter.coupled_qp.CoupledQP` projects the nominal on them within those
   intervals (the joint bounds stay enforced: the answer is inside every joint's interval);
3. :func:`~safety_filter.step.filter_commit` takes the chosen inputs and records the step.

The coupled model identifies from the filter's own record: every step's measured position and
the input sent, refits inside the first iteration until every row is identified and at the end
of every iteration. See docs/method_task_space.md.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from safety_filter.constraints import Constraint, validate_constraints
from safety_filter.coupled_model import CoupledGainModel
from safety_filter.coupled_qp import CoupledQP
from safety_filter.errors import ConfigurationError
from safety_filter.kinematics import Kinematics
from safety_filter.model import StepArrays
from safety_filter.options import FilterOptions
from safety_filter.qp import project_interval
from safety_filter.state import COUNTERS, StepResult, output_views
from safety_filter.step import filter_commit, filter_rows, joint_interval
from safety_filter.task_rows import TaskSpaceRows

__all__ = ["TaskSpaceInfo", "TaskSpaceStage", "joint_noise", "make_stage"]


class TaskSpaceInfo(NamedTuple):
    """What the task-space stage did at one step (``FilterRecord.task``).

    Attributes:
        margin: (C,) each constraint's distance β(t_k) − φ at the measured position (m; the
            smallest over a box's sides; negative: past it).
        acted: (C,) whether any row of the constraint (its barrier or its pull row) bound the
            input at this step (moved it off the nominal clipped to the joint intervals).
        row_margin: (R,) every row's margin (m), constraint-major.
        row_active: (R,) whether each row's barrier or pull row acted.
        status: the coupled QP's "unconstrained", "optimal" or "infeasible" (max-min fallback).
        solver: "exact" (closed forms), "proxsuite" or "maxmin".
        prior: whether the rows used the data model's prior (G not identified yet).
        max_violation: the QP's largest scaled violation (N·m; 0 when every row holds).
    """

    margin: NDArray[np.float64]
    acted: NDArray[np.bool_]
    row_margin: NDArray[np.float64]
    row_active: NDArray[np.bool_]
    status: str
    solver: str
    prior: bool
    max_violation: float

    def as_info(self) -> dict[str, Any]:
        """The record as the ``info["safety_filter"]["task_space"]`` dict of the wrapper."""
        return {
            "margin": self.margin,
            "acted": self.acted,
            "row_margin": self.row_margin,
            "row_active": self.row_active,
            "status": self.status,
            "solver": self.solver,
            "prior": self.prior,
            "max_violation": self.max_violation,
        }


def joint_noise(model: object) -> NDArray[np.float64] | None:
    """The joint model's position noise σ per joint (rad), when it estimates one
    (:meth:`safety_filter.model.DataDrivenModel.sigma`), else None."""
    sigma = getattr(model, "sigma", None)
    n = getattr(model, "n", None)
    if not callable(sigma) or not isinstance(n, int):
        return None
    return np.array([float(sigma(j)) for j in range(n)])


def make_stage(
    constraints: Sequence[Constraint] | None,
    kinematics: Kinematics | None,
    dt: float,
    u_min: Sequence[float],
    u_max: Sequence[float],
    options: FilterOptions,
) -> TaskSpaceStage | None:
    """The joint filter's task-space stage, or None without constraints (a kinematics without
    constraints raises :class:`~safety_filter.errors.ConfigurationError`)."""
    if constraints is None:
        if kinematics is not None:
            raise ConfigurationError("kinematics without constraints: give constraints=[...]")
        return None
    delay = options.input_delay if isinstance(options.input_delay, int) else 0
    return TaskSpaceStage(constraints, kinematics, dt, u_min, u_max, options, delay)


class TaskSpaceStage:
    """The task-space rows, their data model and the coupled QP of one joint filter.

    Args:
        constraints: the task-space constraints.
        kinematics: a :class:`~safety_filter.kinematics.Kinematics` serving their sites (for n
            controlled joints).
        dt: control period (s).
        u_min, u_max: the torque box (N·m), (n,).
        options: the joint filter's options (``gain_range``, ``confidence``,
            ``braking_fraction``, ``envelope_fraction``, ``slope``, ``alpha2``,
            ``deceleration_floor`` and ``refit_interval`` apply to the task rows in m, m/s,
            m/s²).
        delay: the input delay the coupled model identifies with (steps).

    Raises:
        ConfigurationError: a kinematics for another number of joints, a constraint whose site
            it does not serve (the message lists its sites), a bad constraint list.

    Attributes:
        gains: the data model the rows are robust over (a
            :class:`~safety_filter.coupled_model.CoupledGainModel`; a privileged comparison may
            replace it with one of the same interface, e.g.
            ``scripts.bench_task_space.MujocoOracleGain``).
    """

    def __init__(
        self,
        constraints: Sequence[Constraint],
        kinematics: Kinematics | None,
        dt: float,
        u_min: Sequence[float],
        u_max: Sequence[float],
        options: FilterOptions,
        delay: int = 0,
    ) -> None:
        self.constraints = validate_constraints(constraints)
        if not self.constraints:
            raise ConfigurationError("constraints is empty: give at least one, or None")
        n = len(u_min)
        if not isinstance(kinematics, Kinematics):
            raise ConfigurationError(
                "kinematics must be callable (q, v, sites) -> {site: SitePoint} with `sites`, "
                f"`n` and `reach(site)` (safety_filter.kinematics.Kinematics), got {kinematics!r}"
            )
        if int(kinematics.n) != n:
            raise ConfigurationError(
                f"the kinematics is for {kinematics.n} joints, the filter for {n}"
            )
        self.n = n
        self.u_min = np.asarray(u_min, dtype=np.float64)
        self.u_max = np.asarray(u_max, dtype=np.float64)
        o = options
        self.rows = TaskSpaceRows(
            self.constraints, kinematics, dt, self.u_min, self.u_max,
            braking_fraction=o.braking_fraction, envelope_fraction=o.envelope_fraction,
            slope=o.slope, alpha2=o.alpha2, deceleration_floor=o.deceleration_floor,
        )  # fmt: skip
        self.gains: Any = CoupledGainModel(
            n,
            float(dt),
            gain_range=o.gain_range,
            confidence=o.confidence,
            refit_interval=o.refit_interval,
            delay=int(delay),
        )
        self.refit_interval = int(o.refit_interval)
        self.qp = CoupledQP(n, 2 * self.rows.n_rows)
        counts = [c.n_rows for c in self.constraints]
        self._starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.intp)
        self._plan = True
        self._lo = np.empty(n)
        self._hi = np.empty(n)
        self._u = np.empty(n)
        self._codes = np.zeros(n, dtype=np.int64)

    @property
    def sites(self) -> tuple[str, ...]:
        """The sites the constraints name."""
        return self.rows.sites

    def start_iteration(self, horizon: int | None, samples: int = 1) -> None:
        """Sample the constraints' bounds on t_k = k·dt, k = 0…horizon (None: the joint bounds'
        ``samples - 1``, or 20000 steps for constant joint bounds; past the end the last sample
        is held); the moving ones' envelopes are planned at the iteration's first step."""
        if horizon is None:
            horizon = samples - 1 if samples > 1 else 20000
        self.rows.start_iteration(int(horizon))
        self.gains.start_iteration()
        self._plan = True

    def observe_next(self, position: Sequence[float]) -> None:
        """The measurement after the iteration's last step (completes the record)."""
        self.gains.observe_next(np.asarray(position, dtype=np.float64))

    def end_iteration(self, model: object) -> None:
        """Refit the coupled model on the last iterations' records (with the joint ``model``'s
        position noise, :func:`joint_noise`)."""
        noise = joint_noise(model)
        if noise is not None:
            self.gains.noise = noise
        self.gains.end_iteration()

    def step(
        self,
        arrays: StepArrays,
        flat: NDArray[np.float64],
        active: NDArray[np.bool_],
        model: object,
    ) -> tuple[StepResult, TaskSpaceInfo]:
        """One control step of the joint filter with the task-space rows (on checked inputs set
        in ``arrays`` as :meth:`~safety_filter.core.DHICBFFilter.filter` sets them); writes the
        step's outputs into ``flat`` / ``active`` as the joint step does. ``model``: the joint
        model (its noise estimate feeds the coupled model's window selection)."""
        ar = arrays
        st, counters, sent, tables = ar.joint, ar.counters, ar.sent, ar.tables
        cfg = ar.step_config
        changed = filter_rows(
            st, counters, sent, tables.envelope, tables.slope, tables.previous, cfg, tables.plans,
            tables.ahead,
        )  # fmt: skip
        lo, hi, codes = self._lo, self._hi, self._codes
        for j in range(self.n):
            lo_u, hi_u, split = joint_interval(st, sent, tables.plans, j)
            umin, umax = self.u_min[j], self.u_max[j]
            bot = lo_u if lo_u > umin else umin
            top = hi_u if hi_u < umax else umax
            if bot <= top:
                # the joint's answer without task rows (for the codes), its interval for the QP
                u_j, code = project_interval(st.nominal[j], lo_u, hi_u, umin, umax)
                lo[j], hi[j] = bot, top
            else:  # the joint filter's own fallback input, kept as it is
                if lo_u > hi_u:
                    u_j, code = project_interval(st.nominal[j], lo_u, hi_u, umin, umax, split)
                else:
                    u_j, code = project_interval(st.nominal[j], lo_u, hi_u, umin, umax)
                lo[j] = hi[j] = u_j
            self._u[j] = u_j
            codes[j] = code
        k = int(counters[COUNTERS.step])
        y = st.position.copy()
        state = (st.q, st.v, st.a, st.margin_q, st.margin_v, st.margin_y)
        if self._plan:  # the moving rows' envelopes with this state's capacities
            self._plan = False
            self.rows.plan(self.rows.evaluate(k, y, *state, self.gains).capacity)
        rs = self.rows.evaluate(k, y, *state, self.gains)
        u_ref = sent[:, 0].copy()
        # a row no input moves (zero coefficients: the site cannot move along it, e.g. a box's
        # vertical sides for a planar arm) is reported, not enforced
        live = np.abs(rs.g_lo).sum(axis=1) + np.abs(rs.g_hi).sum(axis=1) > 0.0
        sol = self.qp.solve(
            st.nominal.copy(), u_ref, lo, hi, rs.g_lo[live], rs.g_hi[live], rs.room[live],
            rs.basis,
        )  # fmt: skip
        binds = np.zeros(live.shape[0], dtype=bool)
        binds[live] = sol.active
        out = output_views(flat, active)
        out.applied[:] = sol.u
        moved = sol.u != self._u
        codes[moved & (codes < 1)] = 1  # a task row decided the joint's input
        if sol.status == "infeasible":
            codes[codes < 2] = 2
        elif sol.status == "optimal":
            codes[codes < 1] = 1
        result = filter_commit(
            st, counters, sent, ar.record, cfg, tables.plans, codes, changed, out
        )
        if (k + 1) % self.refit_interval == 0:
            noise = joint_noise(model)
            if noise is not None:
                self.gains.noise = noise
        if self.gains.record(y, sol.u):
            self._plan = True
        r = self.rows.n_rows
        # a row acted where it binds at an answer it moved off the nominal
        if sol.status == "unconstrained":
            binds[:] = False
        row_active = binds[:r] | binds[r:]
        info = TaskSpaceInfo(
            np.minimum.reduceat(rs.margin, self._starts),
            np.logical_or.reduceat(row_active, self._starts),
            rs.margin,
            row_active,
            sol.status,
            sol.solver,
            rs.basis is not None,
            float(sol.max_violation),
        )
        return result, info
