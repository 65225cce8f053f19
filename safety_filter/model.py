"""What the filter's rows rely on: the step's arrays and the models that fill them.

:class:`StepArrays` holds the arrays :func:`safety_filter.step.filter_step` reads and writes
(named views, docs in :mod:`safety_filter.step`). A *joint model* fills what the rows need per
joint: the state and its margins, the input gain's interval and, for the plan, the residual
acceleration. :class:`DataDrivenModel` gets them from the measurements alone: the step's own
observer (``observes = True``), its re-tuning when the noise moves, and output-error
identification from the filter's record (docs/method_filter.md). The privileged MuJoCo oracle
(:class:`safety_filter.comparators.OracleModel`) writes the true state before each step instead
(``observes = False``). Both implement :class:`JointModel`.
"""

from __future__ import annotations

import itertools
import math
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from safety_filter.estimation import (
    GainEstimate,
    identify_delay,
    identify_gain,
    noise_from_third_difference,
    observer_gains,
)
from safety_filter.options import FilterOptions
from safety_filter.state import (
    AHEAD,
    COUNTERS,
    N_CONFIG,
    N_COUNTERS,
    N_JOINT_ROWS,
    PLAN_FIELDS,
    JointState,
    StepConfig,
    StepResult,
    StepTables,
    joint_views,
)

__all__ = ["DataDrivenModel", "JointModel", "StepArrays", "ahead_minima"]


def _window_min(x: NDArray[np.float64], width: int) -> NDArray[np.float64]:
    """``out[i] = min(x[i : i + width])`` along axis 0 for every i with a full window (van Herk /
    Gil-Werman: prefix and suffix minima in blocks of ``width``, O(len) for any width)."""
    m = x.shape[0]
    blocks = -(-m // width)
    pad = np.full((blocks * width - m, *x.shape[1:]), np.inf)
    b = np.concatenate([x, pad]).reshape(blocks, width, *x.shape[1:])
    pre = np.minimum.accumulate(b, axis=1).reshape(blocks * width, *x.shape[1:])
    suf = np.minimum.accumulate(b[:, ::-1], axis=1)[:, ::-1].reshape(blocks * width, *x.shape[1:])
    count = m - width + 1
    return np.minimum(suf[:count], pre[width - 1 : width - 1 + count])


def ahead_minima(bound: NDArray[np.float64]) -> NDArray[np.float64]:
    """The look-ahead table of one row's bound ``(T+1, n)`` (rad): ``(len(AHEAD), T+1, n)``, at
    interval g and sample i the smallest bound sample over ``i + AHEAD[g] … i + AHEAD[g+1]``
    (the last interval: from ``i + AHEAD[-1]`` on), the last sample held beyond the table."""
    rows = bound.shape[0]
    ext = np.concatenate([bound, np.repeat(bound[-1:], AHEAD[-1] + 1, axis=0)])
    out = np.empty((len(AHEAD), rows, bound.shape[1]))
    for g in range(len(AHEAD) - 1):
        lo, hi = AHEAD[g], AHEAD[g + 1]
        out[g] = _window_min(ext[lo : lo + rows + hi - lo], hi - lo + 1)[:rows]
    tail = np.minimum.accumulate(ext[::-1], axis=0)[::-1]
    out[-1] = tail[AHEAD[-1] : AHEAD[-1] + rows]
    return out


class StepArrays:
    """The arrays of one filter's step (:mod:`safety_filter.step`), with their named views.

    Attributes:
        n: joints.
        block: ``(N_JOINT_ROWS, n)`` float64 behind :attr:`joint`.
        joint: the :class:`~safety_filter.step.JointState` views of :attr:`block`.
        counters: int64 (:data:`~safety_filter.step.COUNTERS`).
        sent: ``(n, d_max)`` inputs sent (N·m), newest first.
        envelope, slope: ``(2, T+1, n)`` each row's bound (rad) and its backward slope (rad/s),
            the lower row mirrored.
        previous: ``(T+1, n)`` the positions measured in the previous iteration (rad).
        record: ``(2, cap·n)`` measured outputs and applied inputs of this iteration.
        config: the :class:`~safety_filter.step.StepConfig` as float64 (:attr:`step_config`
            as a tuple).
    """

    def __init__(self, n: int, config: StepConfig) -> None:
        self.n = n
        self.block = np.zeros((N_JOINT_ROWS, n))
        self.joint: JointState = joint_views(self.block)
        self.joint.margin_vm[:] = np.inf  # no measured velocity bounds the rows' until told
        self.counters = np.zeros(N_COUNTERS, dtype=np.int64)
        self.sent = np.zeros((n, 2))
        self.envelope = np.zeros((2, 1, n))
        self.slope = np.zeros((2, 1, n))
        self.previous = np.zeros((1, n))
        self.plans = np.zeros((2, PLAN_FIELDS, n))
        self.codes = np.zeros(n, dtype=np.int64)
        self.ahead = np.zeros((2, len(AHEAD), 1, n))
        self.record = np.zeros((2, 0))
        self.step_config = config
        self.config = np.array([float(x) for x in config], dtype=np.float64)
        assert self.config.shape == (N_CONFIG,)  # the layout is StepConfig's fields

    @property
    def tables(self) -> StepTables:
        """The step's tables and scratch as they are now (a re-plan may replace them)."""
        return StepTables(
            self.envelope, self.slope, self.previous, self.plans, self.codes, self.ahead
        )

    def arrays(self) -> tuple[Any, ...]:
        """``(block, counters, sent, tables, record, config)``: the compiled step's arguments
        as they are now."""
        return self.block, self.counters, self.sent, self.tables, self.record, self.config

    def snapshot(self) -> dict[str, NDArray[Any]]:
        """Copies of every array of the step's state, by name (to compare or keep)."""
        names = (
            "block", "counters", "sent", "envelope", "slope", "previous", "plans", "codes",
            "ahead",
        )  # fmt: skip
        out = {name: getattr(self, name).copy() for name in names}
        out["record"], out["config"] = self.record.copy(), self.config.copy()
        return out

    def new_pipe(self, depth: int) -> None:
        """An empty pipe of ``depth`` sent inputs per joint (a new iteration)."""
        self.sent = np.zeros((self.n, depth))

    def set_tables(
        self,
        upper: NDArray[np.float64],
        upper_slope: NDArray[np.float64],
        lower: NDArray[np.float64],
        lower_slope: NDArray[np.float64],
    ) -> None:
        """The rows' bounds ``(T+1, n)`` (rad) and backward slopes (rad/s); the lower row is
        stored mirrored (negated), as the step reads it."""
        shape = (2, upper.shape[0], self.n)
        if self.envelope.shape != shape:  # else the buffers are reused
            self.envelope = np.empty(shape)
            self.slope = np.empty(shape)
        self.envelope[0], self.slope[0] = upper, upper_slope
        np.negative(lower, out=self.envelope[1])
        np.negative(lower_slope, out=self.slope[1])
        ahead = (len(AHEAD), *shape[1:])
        if self.ahead.shape[1:] != ahead:
            self.ahead = np.empty((2, *ahead))
        for r in range(2):
            self.ahead[r] = ahead_minima(self.envelope[r])

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        del state["joint"]  # views: rebuilt on the copy's own block
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self.joint = joint_views(self.block)


class JointModel(Protocol):
    """What :class:`~safety_filter.core.DHICBFFilter` needs from a model.

    A model is bound once to the filter's :class:`StepArrays`. Before each step it makes the
    state the rows read current (:meth:`before_step`: the data-driven model re-tunes its
    observer when due, the oracle writes the true state); after it, :meth:`after_step` may
    identify (True: the estimates changed, the filter re-plans). Attributes read by the plan
    (arrays of n, rad/s²): ``c_max``, ``c_min`` the residual acceleration toward the upper /
    lower bound, ``c_max_receding``, ``c_min_receding`` the same moving away from it; ``delay``
    the input delay (steps); ``observes`` whether the step's observer runs.
    """

    n: int
    observes: bool
    delay: int
    c_max: NDArray[np.float64]
    c_min: NDArray[np.float64]
    c_max_receding: NDArray[np.float64]
    c_min_receding: NDArray[np.float64]

    def bind(self, arrays: StepArrays) -> None:
        """Take ``arrays`` as the state to fill (once, before the first iteration)."""

    def start_iteration(self, record_length: int) -> None:
        """Begin an iteration of at most ``record_length`` steps."""

    def before_step(self, has_velocity: bool) -> None:
        """Make the state the rows read current for the next step."""

    def after_step(self, result: StepResult) -> bool:
        """After a step; True when the estimates changed."""

    def observe_next(self, ys: list[float]) -> None:
        """The measurement after the last step of the iteration (rad)."""

    def end_iteration(self) -> bool:
        """Close the iteration; True when the estimates changed."""

    def abandon_iteration(self) -> None:
        """Drop a partial iteration."""

    def summary(self) -> dict[str, Any]:
        """Diagnostics: b, noise, resolution, identified (arrays of n)."""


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


class DataDrivenModel:
    """The model from the filter's own data: the step's observer, its re-tuning, and the
    identification of b, the residual and the delay from the record.

    Args:
        n: joints.
        dt: control period (s).
        options: the filter's options (gain_range, confidence, input_delay, max_input_delay,
            noise_prior, noise_floor, jerk, input_noise, identify, refit_interval are used).
    """

    observes = True

    def __init__(self, n: int, dt: float, options: FilterOptions) -> None:
        self.n, self.dt = n, dt
        self.options = options
        self.gain_range = options.gain_range
        self.confidence = options.confidence
        # the rows replay the whole loop's delay; the bound is read where the input first acts
        sensing = options.sensing_delay
        self._sensing = 0 if sensing == "unknown" else int(sensing)
        self._split_known = sensing != "unknown"
        self.delay = 0 if options.input_delay == "auto" else int(options.input_delay)
        if options.input_delay != "auto":
            self.delay += self._sensing  # given apart: the loop's delay is their sum
        self.changes: list[tuple[int, int, int]] = []
        """(iteration, step, joint) of every change of the plant seen (the model widened)."""
        self._fresh_from = [0] * n  # record index from which each joint's data are current
        self._gaps: list[int] = []  # record indices after which a cycle was missed
        self.identified = np.zeros(n, dtype=bool)
        self.c_max, self.c_min = np.zeros(n), np.zeros(n)
        self.c_max_receding, self.c_min_receding = np.zeros(n), np.zeros(n)
        self._segments: list[list[tuple[NDArray[np.float64], NDArray[np.float64]]]] = [
            [] for _ in range(n)
        ]
        self.last_fit: list[GainEstimate] = []
        self.iteration = -1
        self._gain: list[tuple[float, ...]] = [()] * n
        self._gain_keys: list[Any] = [None] * n
        self._gain_vel: bool | None = None
        self._tune_next = True
        self._refit_in_iteration = True
        self._has_next = False
        self.arrays: StepArrays | None = None

    # ------------------------------------------------------------------ binding
    def bind(self, arrays: StepArrays) -> None:
        """Put the prior into the step's state: noise ``noise_prior``, b in ``gain_range``."""
        self.arrays = arrays
        st, o = arrays.joint, self.options
        b_lo, b_hi = self.gain_range
        st.noise_ms[:] = 20.0 * o.noise_prior**2  # the third difference's mean square
        st.noise_count[:] = 50.0  # pseudo-count of the prior
        st.velocity_ms[:] = 6.0 * (o.noise_prior * 10.0 / self.dt) ** 2
        st.b[:] = math.sqrt(b_lo * b_hi)
        st.b_low[:] = b_lo
        st.b_high[:] = b_hi
        st.residual_low[:] = -math.inf  # no claim on the residual until identified
        st.residual_high[:] = math.inf

    @property
    def state(self) -> JointState:
        """The step's per-joint state this model fills."""
        assert self.arrays is not None, "bind() first"
        return self.arrays.joint

    # ------------------------------------------------------------------ life cycle
    def start_iteration(self, record_length: int) -> None:
        """Begin an iteration of at most ``record_length`` steps."""
        ar = self.arrays
        assert ar is not None, "bind() first"
        self.iteration += 1
        cap = record_length + 1
        if ar.record.shape[1] != cap * self.n:  # else reused while the horizon is the same
            ar.record = np.full((2, cap * self.n), math.nan)
        c = ar.counters
        c[COUNTERS.capacity] = cap
        c[COUNTERS.recorded] = 0
        c[COUNTERS.observed] = 0
        st = ar.joint
        for row in (st.y1, st.y2, st.y3, st.vm1, st.vm2):
            row[:] = 0.0  # the histories restart with the iteration
        self._has_next = False
        self._tune_next = True
        self._fresh_from = [0] * self.n
        self._gaps = []
        # within an iteration, refit only until every joint is identified (the first trial)
        self._refit_in_iteration = not bool(self.identified.all())
        self._set_delay(self.delay)
        o = self.options
        c[COUNTERS.refit_every] = o.refit_interval if o.identify and self._refit_in_iteration else 0

    def before_step(self, has_velocity: bool) -> None:
        """Re-tune the observer when the step asked for it (every 64 steps) or the velocity
        source changed."""
        if self._tune_next or self._gain_vel != has_velocity:
            self._tune(has_velocity)
            self._tune_next = False

    def after_step(self, result: StepResult) -> bool:
        """The widening after a change of the plant and the refit the step asks for (inside the
        first trial, and after a change, every ``refit_interval`` steps); True when the
        estimates changed."""
        self._tune_next = bool(result.tune_due)
        changed = False
        if result.changed:
            changed = self._widen_changed()
        if result.refit_due:
            changed = self._refit(partial=True) or changed
        return changed

    def note_gap(self) -> None:
        """The next step follows missed control periods: identification windows must not
        straddle it."""
        assert self.arrays is not None
        self._gaps.append(int(self.arrays.counters[COUNTERS.recorded]))

    def _set_delay(self, delay: int) -> None:
        assert self.arrays is not None
        c = self.arrays.counters
        c[COUNTERS.delay] = delay
        c[COUNTERS.bound_lead] = max(delay - self._sensing, 0) if self._split_known else 0

    def _widen_changed(self) -> bool:
        """The joints whose motion the model stopped explaining go back to the prior (gain range,
        no residual claim) and are identified afresh from now on: nothing from before the
        change is used again."""
        assert self.arrays is not None
        st, c = self.state, self.arrays.counters
        steps = self.options.change_steps
        b_lo, b_hi = self.gain_range
        now = int(c[COUNTERS.recorded])
        any_joint = False
        for j in range(self.n):
            if st.mismatch[j] < steps:
                continue
            any_joint = True
            st.mismatch[j] = 0.0
            st.b[j] = math.sqrt(b_lo * b_hi)
            st.b_low[j], st.b_high[j] = b_lo, b_hi
            st.residual_low[j], st.residual_high[j] = -math.inf, math.inf
            self.c_max[j] = self.c_min[j] = 0.0
            self.c_max_receding[j] = self.c_min_receding[j] = 0.0
            self.identified[j] = False
            self._segments[j] = []
            self._fresh_from[j] = now
            self._gain_keys[j] = None  # the observer follows the prior's gain
            self.changes.append((self.iteration, int(c[COUNTERS.step]), j))
        if any_joint:
            self._tune_next = True
            self._refit_in_iteration = True
            c[COUNTERS.refit_every] = self.options.refit_interval if self.options.identify else 0
        return any_joint

    def end_iteration(self) -> bool:
        """Store the iteration's record and identify from it."""
        self._store_segment()
        return self._refit()

    def abandon_iteration(self) -> None:
        """Drop a partial iteration: its record is not used."""
        self.iteration -= 1

    def observe_next(self, ys: list[float]) -> None:
        """The measurement after the last step (completes the record)."""
        ar = self.arrays
        assert ar is not None
        m, n = int(ar.counters[COUNTERS.recorded]), self.n
        if (m + 1) * n <= ar.record.shape[1]:
            ar.record[0, m * n : (m + 1) * n] = ys
            self._has_next = True

    # ------------------------------------------------------------------ estimates
    def sigma(self, j: int) -> float:
        """Position noise σ (rad) of joint j used by the margins."""
        s = noise_from_third_difference(float(self.state.noise_ms[j]))
        # a variance estimate from N samples is low by chance about 1/sqrt(N/2) of the time:
        # 25 % on top keeps it on the safe side after a few hundred samples
        return max(1.25 * s, self.options.noise_floor)

    def summary(self) -> dict[str, Any]:
        """b, noise, resolution, identified per joint."""
        st = self.state
        return {
            "b": st.b.copy(),
            "noise": np.array([self.sigma(j) for j in range(self.n)]),
            "resolution": st.resolution.copy(),
            "identified": self.identified.copy(),
        }

    def _tune(self, with_velocity: bool) -> None:
        """Observer gains and state margins from the current noise estimates."""
        changed_source = self._gain_vel != with_velocity
        self._gain_vel = with_velocity
        st, kappa, o = self.state, self.confidence, self.options
        keys = self._gain_keys
        solved = False
        for j in range(self.n):
            res = float(st.resolution[j])
            # quantisation shows as steps of the resolution: its error is uniform
            eff = max(self.sigma(j), res / math.sqrt(12.0))
            vb = None
            if with_velocity:
                vb = _bucket(max(1.25 * math.sqrt(float(st.velocity_ms[j]) / 6.0), 1e-9))
            sb = _bucket(eff)
            # the observer's bandwidth: as fast as ``jerk`` allows, but slow enough that its
            # acceleration noise, seen through the rows as input noise (σ_a / b), stays below
            # ``input_noise``; σ_a grows as jerk^(5/6), so one probe solve gives the jerk
            # (until b is identified b̂ is a guess and the observer must correct it fast)
            jerk = o.jerk
            probe = _gains(self.dt, sb, jerk, vb)
            target = o.input_noise * float(st.b[j])
            if self.identified[j] and probe.std[2] > target:
                jerk = _jerk_bucket(jerk * (target / probe.std[2]) ** 1.2)
            key = (self.dt, sb, jerk, vb)
            old = keys[j]
            if (
                old is not None
                and not changed_source
                and key != old
                and solved
                and key[1] <= old[1]
                and (vb is None or old[3] is None or vb <= old[3])
            ):
                # a smaller noise (less margin) can wait for the next retune: one new gain per
                # retune at most, so no step stalls for several joints' Riccati solves at once.
                # Decided on the keys, not on what the process-wide gain cache holds: that would
                # make a seeded run depend on what ran before it in the same process
                continue
            solved = solved or key != old
            keys[j] = key
            og = _gains(*key)
            sq, sv, _ = og.std
            # margins on the state only (an acceleration error moves the position by dt²·δa in
            # one step and is corrected the next; the braking capacity keeps a spare); the
            # measurement bounds the position too, whatever the observer's model says
            st.gain_q[j], st.gain_v[j], st.gain_a[j] = og.position
            st.base_margin_q[j] = kappa * sq + 0.5 * res
            st.base_margin_v[j] = kappa * sv
            st.base_margin_y[j] = kappa * eff + 0.5 * res
            # innovations beyond what the noise explains are model error
            st.innovation_gate[j] = (
                kappa * eff / math.sqrt(max(1.0 - og.position[0], 1e-12)) + 0.5 * res
            )
            st.base_margin_a[j] = kappa * og.std[2]
            if og.velocity is not None:
                st.vgain_q[j], st.vgain_v[j], st.vgain_a[j] = og.velocity
            # the measured velocity bounds the true one too, whatever the observer's model
            # says (its noise from the second differences, 25 % on top, as the position's)
            # (after 100 samples of it, so that its mean square is within ~15 %)
            st.margin_vm[j] = (
                kappa * 1.25 * math.sqrt(float(st.velocity_ms_data[j]) / 6.0)
                if with_velocity and st.noise_count[j] >= 150.0
                else math.inf
            )

    def _record(self, m: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Outputs (m+1, n) and inputs (m, n) of the record's first m steps."""
        ar = self.arrays
        assert ar is not None
        n = self.n
        y = ar.record[0, : (m + 1) * n].reshape(m + 1, n).copy()
        u = ar.record[1, : m * n].reshape(m, n).copy()
        return y, u

    def _pieces(self, m: int, j: int) -> list[tuple[NDArray[np.float64], NDArray[np.float64]]]:
        """Joint j's current data in the record's first m steps: from its last change on, cut
        at missed cycles (a window never straddles one)."""
        y, u = self._record(m)
        cuts = [self._fresh_from[j], *[g for g in self._gaps if g > self._fresh_from[j]], m]
        out = []
        for a, b in itertools.pairwise(cuts):
            if b - a >= 2:
                out.append((y[a : b + 1, j].copy(), u[a:b, j].copy()))
        return out

    def _store_segment(self) -> None:
        assert self.arrays is not None
        m = int(self.arrays.counters[COUNTERS.recorded])
        if m < 2:
            return
        if not self._has_next:  # no measurement after the last input: drop that input
            m -= 1
        for j in range(self.n):
            seg = self._segments[j]
            seg.extend(self._pieces(m, j))
            del seg[:-2]  # the last two pieces are enough and keep the fit current

    def _min_motion(self, j: int) -> float:
        return 10.0 * self.sigma(j) + 2.0 * float(self.state.resolution[j])

    def _refit(self, partial: bool = False) -> bool:
        """Identify b, the residual and the delay from the record; True when anything changed."""
        o = self.options
        if not o.identify:
            return False
        assert self.arrays is not None
        n = self.n
        segs_all = [list(self._segments[j]) for j in range(n)]
        m = int(self.arrays.counters[COUNTERS.recorded])
        if partial and m > 2:
            # the current iteration so far (its last output is the measurement of this step)
            for j in range(n):
                segs_all[j].extend(self._pieces(m - 1, j))
        changed = False
        # the delay is searched on whole iterations, in the first three (then kept)
        if o.input_delay == "auto" and o.max_input_delay > 0 and not partial and self.iteration < 3:
            votes = []
            for j in range(n):
                if segs_all[j]:
                    d, _ = identify_delay(
                        segs_all[j][-1:],
                        self.dt,
                        o.max_input_delay,
                        min_motion=self._min_motion(j),
                        noise=self.sigma(j),
                    )
                    if d >= 0:
                        votes.append(d)
            if votes:
                d_new = max(set(votes), key=votes.count)
                if d_new != self.delay:
                    self.delay = d_new
                    self._set_delay(d_new)
                    changed = True
        fits = []
        lo_p, hi_p = self.gain_range
        k = self.confidence
        st = self.state
        for j in range(n):
            fit = identify_gain(
                segs_all[j],
                self.dt,
                # short windows while the first trial is still at the prior: an estimate after
                # one second instead of two (less precise; its wider interval says so)
                window=200 if partial else 400,
                delay=self.delay,
                min_motion=self._min_motion(j),
                noise=self.sigma(j),
                confidence=k,
            )
            fits.append(fit)
            # an estimate whose confidence interval reaches zero says nothing about b: its upper
            # end would replace the prior's with a number the data do not support
            if fit.windows < 4 or not math.isfinite(fit.b) or fit.b <= k * fit.std:
                continue
            b = min(max(fit.b, lo_p), hi_p)
            st.b[j] = b
            st.b_low[j] = min(max(fit.b - k * fit.std, lo_p), b)
            st.b_high[j] = max(min(fit.b + k * fit.std, hi_p), b)
            self.c_max[j], self.c_min[j] = fit.c_max, fit.c_min
            self.c_max_receding[j], self.c_min_receding[j] = fit.c_max_receding, fit.c_min_receding
            # the band the change monitor holds the observed acceleration to
            st.residual_low[j], st.residual_high[j] = fit.c_lowest, fit.c_highest
            self.identified[j] = True
            changed = True
        self.last_fit = fits
        return changed
