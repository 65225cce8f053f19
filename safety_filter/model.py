"""The joint model the filter's rows are built on: a protocol and its data-driven implementation.

Per joint, the rows need the state the plant may be in (a point estimate and margins around it)
and the input gain's confidence interval. :class:`DataDrivenModel` gets them from the
measurements alone (sensing statistics, a Kalman observer, output-error identification, see
docs/method_filter.md); the privileged MuJoCo oracle
(:class:`safety_filter.comparators.OracleModel`) reads them from the simulator. Both fill the
same public lists, which the core reads every step.
"""

from __future__ import annotations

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

__all__ = ["DataDrivenModel", "JointLists", "JointModel"]


class JointModel(Protocol):
    """What :class:`~safety_filter.core.DHICBFFilter` needs from a model, per joint j.

    Attributes (lists of n floats, read by the core after :meth:`observe`):
        q, v, a: position (rad), velocity (rad/s) and acceleration under the input applied last
            (rad/s²), point estimates.
        margin_q, margin_v: how far the true position / velocity may lie from q, v (rad, rad/s).
        margin_y: how far the true position may lie from the measurement (rad).
        b_low, b_high: the input gain's interval (rad/s² per N·m).
        c_max, c_min: residual acceleration (rad/s²) toward the upper / lower bound the plan may
            face braking before it.
        c_max_receding, c_min_receding: the same while the joint moves away from that bound
            (following a bound that falls / rises); dry friction then points the other way.
            Optional: a model without them has its c_max / c_min used for both.
        delay: input delay assumed (steps).
    """

    n: int
    q: list[float]
    v: list[float]
    a: list[float]
    margin_q: list[float]
    margin_v: list[float]
    margin_y: list[float]
    b_low: list[float]
    b_high: list[float]
    c_max: list[float]
    c_min: list[float]
    delay: int

    def start_iteration(self, record_length: int) -> None:
        """Begin an iteration of at most ``record_length`` steps."""

    def observe(self, ys: list[float], vs: list[float] | None, sent: list[list[float]]) -> None:
        """Absorb the measurement of step k; ``sent[j]`` holds joint j's sent inputs, newest
        first (``sent[j][delay]`` is the input the plant applied last)."""

    def record(self, ys: list[float], u: list[float]) -> bool:
        """Remember step k's measurement and applied input; True when the estimates changed
        (the filter then re-plans)."""

    def observe_next(self, ys: list[float]) -> None:
        """The measurement after the last step of the iteration."""

    def end_iteration(self) -> bool:
        """Close the iteration; True when the estimates changed."""

    def abandon_iteration(self) -> None:
        """Drop a partial iteration."""

    def summary(self) -> dict[str, Any]:
        """Diagnostics: b, noise, resolution, identified (arrays of n)."""


class JointLists:
    """The public per-joint lists of :class:`JointModel`, for implementations to start from:
    state and margins at 0, the gain interval ``[b_low, b_high]``, no residual."""

    def __init__(self, n: int, b_low: float, b_high: float) -> None:
        self.n = n
        self.q, self.v, self.a = [0.0] * n, [0.0] * n, [0.0] * n
        self.margin_q, self.margin_v, self.margin_y = [0.0] * n, [0.0] * n, [0.0] * n
        self.b_low, self.b_high = [b_low] * n, [b_high] * n
        self.c_max, self.c_min = [0.0] * n, [0.0] * n
        self.c_max_receding, self.c_min_receding = [0.0] * n, [0.0] * n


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


class DataDrivenModel(JointLists):
    """The model from the filter's own data (sensing, observer, identification).

    Args are those of :class:`~safety_filter.core.DHICBFFilter` of the same names (validated
    there): n, dt, gain_range, confidence, input_delay, max_input_delay, noise_prior,
    noise_floor, jerk, input_noise, identify, refit_interval.
    """

    def __init__(
        self,
        n: int,
        dt: float,
        *,
        gain_range: tuple[float, float],
        confidence: float,
        input_delay: int | str,
        max_input_delay: int,
        noise_prior: float,
        noise_floor: float,
        jerk: float,
        input_noise: float,
        identify: bool,
        refit_interval: int,
    ) -> None:
        self.dt = dt
        self.gain_range = gain_range
        self.confidence = confidence
        self.input_delay = input_delay
        self.max_input_delay = max_input_delay
        self.noise_floor = noise_floor
        self.jerk, self.input_noise = jerk, input_noise
        self.identify, self.refit_interval = identify, refit_interval
        b_lo, b_hi = gain_range
        JointLists.__init__(self, n, b_lo, b_hi)
        self.b = [math.sqrt(b_lo * b_hi)] * n
        self.identified = [False] * n
        self.delay = 0 if input_delay == "auto" else int(input_delay)
        self._ms = [20.0 * noise_prior**2] * n  # mean square of the third difference
        self._ms_n = [50.0] * n  # pseudo-count of the prior
        self._vs = [6.0 * (noise_prior * 10.0 / dt) ** 2] * n
        self._res = [0.0] * n
        self._em = [0.0] * n  # mean square of the unexplained innovation (rad²)
        self._segments: list[list[tuple[NDArray[np.float64], NDArray[np.float64]]]] = [
            [] for _ in range(n)
        ]
        self.last_fit: list[GainEstimate] = []
        self.iteration = -1
        self._gain: list[tuple[float, ...]] = []
        self._gain_keys: list[Any] = [None] * n
        self._gain_vel: bool | None = None
        self._rec_cap = 0

    # ------------------------------------------------------------------ life cycle
    def start_iteration(self, record_length: int) -> None:
        """Begin an iteration of at most ``record_length`` steps."""
        n = self.n
        self.iteration += 1
        t_cap = record_length + 1
        # the record for identification: flat lists of floats, reused while the horizon is the
        # same (floats are not tracked by the garbage collector; a row per step would be)
        if self._rec_cap != t_cap:
            self._ry = [math.nan] * (t_cap * n)
            self._ru = [math.nan] * (t_cap * n)
            self._rec_cap = t_cap
        self._n_rec = 0
        self._has_next = False
        # within an iteration, refit only until every joint is identified (the first trial)
        self._refit_in_iteration = not all(self.identified)
        self._hist = [[0.0, 0.0, 0.0] for _ in range(n)]  # y(k-1), y(k-2), y(k-3)
        self._vhist = [[0.0, 0.0] for _ in range(n)]
        self._nobs = 0

    def end_iteration(self) -> bool:
        """Store the iteration's record and identify from it."""
        self._store_segment()
        return self._refit()

    def abandon_iteration(self) -> None:
        """Drop a partial iteration: its record is not used."""
        self.iteration -= 1

    def observe_next(self, ys: list[float]) -> None:
        """The measurement after the last step (completes the record)."""
        if self._n_rec < self._rec_cap:
            i0r = self._n_rec * self.n
            self._ry[i0r : i0r + self.n] = ys
            self._has_next = True

    # ------------------------------------------------------------------ per step
    def observe(self, ys: list[float], vs: list[float] | None, sent: list[list[float]]) -> None:
        """Sensing statistics, observer update and margins for step k."""
        n, dt, d = self.n, self.dt, self.delay
        first = self._nobs == 0
        if first:
            self.q[:] = ys
            self.v[:] = vs if vs is not None else [0.0] * n
            self.a[:] = [0.0] * n
            for j in range(n):
                self._hist[j] = [ys[j]] * 3
                if vs is not None:
                    self._vhist[j] = [vs[j]] * 2
            self._tune(vs is not None)
        elif (self._nobs & 63) == 0 or self._gain_vel != (vs is not None):
            self._tune(vs is not None)
        # locals: attribute look-ups cost more than the arithmetic
        obq, obv, oba = self.q, self.v, self.a
        mqs, mvs, mys = self.margin_q, self.margin_v, self.margin_y
        ms, ms_n, res_l, em_l, vs_l = self._ms, self._ms_n, self._res, self._em, self._vs
        hists, vhists, gains, bs = self._hist, self._vhist, self._gain, self.b
        for j in range(n):
            y = ys[j]
            gn = gains[j]
            if not first:
                hist = hists[j]
                # sensing: third difference (noise), smallest step (encoder resolution)
                d3 = y - 3.0 * hist[0] + 3.0 * hist[1] - hist[2]
                msn = ms_n[j]
                ms[j] += (d3 * d3 - ms[j]) / (msn + 1.0)
                if msn < 2000.0:
                    ms_n[j] = msn + 1.0
                st = y - hist[0]
                if st != 0.0:
                    st = -st if st < 0.0 else st
                    if res_l[j] == 0.0 or st < res_l[j]:
                        res_l[j] = st
                hist[2], hist[1], hist[0] = hist[1], hist[0], y
                # state: predict with the input the plant applied, correct with y (and v)
                sj = sent[j]
                a_ = oba[j] + bs[j] * (sj[d] - sj[d + 1])
                v_ = obv[j] + dt * a_
                q_ = obq[j] + dt * v_
                nu = y - q_
                # model error: the part of the innovation the noise does not explain, as an
                # exponentially weighted mean square (0.2 s): a persistent error keeps its size,
                # a single outlier (a late or missed cycle of a robot loop) fades instead of
                # holding the margins up for a second
                ex = (nu if nu >= 0.0 else -nu) - gn[6]
                em_l[j] += ((ex * ex if ex > 0.0 else 0.0) - em_l[j]) * 0.005
                q_ += gn[0] * nu
                v_ += gn[1] * nu
                a_ += gn[2] * nu
                if vs is not None:
                    vm = vs[j]
                    vh = vhists[j]
                    d2 = vm - 2.0 * vh[0] + vh[1]
                    vs_l[j] += (d2 * d2 - vs_l[j]) / (msn + 1.0)
                    vh[1], vh[0] = vh[0], vm
                    nv = vm - v_
                    q_ += gn[7] * nv
                    v_ += gn[8] * nv
                    a_ += gn[9] * nv
                obq[j], obv[j], oba[j] = q_, v_, a_
            em = self.confidence * math.sqrt(em_l[j])
            # an unexplained position error e moves the observer's velocity by its gain times e,
            # and the position by e
            mqs[j] = gn[3] + em
            mvs[j] = gn[4] + gn[1] * em
            mys[j] = gn[5] + em

    def record(self, ys: list[float], u: list[float]) -> bool:
        """Remember step k; refit inside the first trial every ``refit_interval`` steps."""
        n = self.n
        i = self._n_rec
        if i + 1 < self._rec_cap:
            i0r = i * n
            self._ry[i0r : i0r + n] = ys
            self._ru[i0r : i0r + n] = u
            self._n_rec = i + 1
        self._nobs += 1
        if self.identify and self._refit_in_iteration and self._nobs % self.refit_interval == 0:
            return self._refit(partial=True)
        return False

    # ------------------------------------------------------------------ estimates
    def sigma(self, j: int) -> float:
        """Position noise σ (rad) of joint j used by the margins."""
        s = noise_from_third_difference(self._ms[j])
        # a variance estimate from N samples is low by chance about 1/sqrt(N/2) of the time:
        # 25 % on top keeps it on the safe side after a few hundred samples
        return max(1.25 * s, self.noise_floor)

    def summary(self) -> dict[str, Any]:
        """b, noise, resolution, identified per joint."""
        return {
            "b": np.array(self.b),
            "noise": np.array([self.sigma(j) for j in range(self.n)]),
            "resolution": np.array(self._res),
            "identified": np.array(self.identified),
        }

    def _tune(self, with_velocity: bool) -> None:
        """Observer gains and state margins from the current noise estimates (every 64 steps)."""
        changed_source = self._gain_vel != with_velocity
        self._gain_vel = with_velocity
        kappa = self.confidence
        gains = []
        keys = self._gain_keys
        solved = False
        for j in range(self.n):
            res = self._res[j]
            # quantisation shows as steps of the resolution: its error is uniform
            eff = max(self.sigma(j), res / math.sqrt(12.0))
            vb = None
            if with_velocity:
                vb = _bucket(max(1.25 * math.sqrt(self._vs[j] / 6.0), 1e-9))
            sb = _bucket(eff)
            # the observer's bandwidth: as fast as ``jerk`` allows, but slow enough that its
            # acceleration noise, seen through the rows as input noise (σ_a / b), stays below
            # ``input_noise``; σ_a grows as jerk^(5/6), so one probe solve gives the jerk
            # (until b is identified b̂ is a guess and the observer must correct it fast)
            jerk = self.jerk
            probe = _gains(self.dt, sb, jerk, vb)
            target = self.input_noise * self.b[j]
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
                gains.append(self._gain[j])
                continue
            solved = solved or key != old
            keys[j] = key
            og = _gains(*key)
            sq, sv, _ = og.std
            # margins on the state only (an acceleration error moves the position by dt²·δa in
            # one step and is corrected the next; the braking capacity keeps a spare); the
            # measurement bounds the position too, whatever the observer's model says
            row = [*og.position, kappa * sq + 0.5 * res, kappa * sv, kappa * eff + 0.5 * res]
            # innovations beyond what the noise explains are model error (index 6)
            row.append(kappa * eff / math.sqrt(max(1.0 - og.position[0], 1e-12)) + 0.5 * res)
            if og.velocity is not None:
                row += list(og.velocity)
            gains.append(tuple(row))
        self._gain = gains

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
        for j in range(self.n):
            seg = self._segments[j]
            seg.append((y[:, j], u[:, j]))
            del seg[:-2]  # the last two iterations are enough and keep the fit current

    def _min_motion(self, j: int) -> float:
        return 10.0 * self.sigma(j) + 2.0 * self._res[j]

    def _refit(self, partial: bool = False) -> bool:
        """Identify b, the residual and the delay from the record; True when anything changed."""
        if not self.identify:
            return False
        n = self.n
        segs_all = [list(self._segments[j]) for j in range(n)]
        if partial and self._n_rec > 2:
            # the current iteration so far (its last output is the measurement of this step)
            yc, uc = self._record(self._n_rec - 1)
            for j in range(n):
                segs_all[j].append((yc[:, j], uc[:, j]))
        changed = False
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
                        noise=self.sigma(j),
                    )
                    if d >= 0:
                        votes.append(d)
            if votes:
                d_new = max(set(votes), key=votes.count)
                if d_new != self.delay:
                    self.delay = d_new
                    changed = True
        fits = []
        lo_p, hi_p = self.gain_range
        k = self.confidence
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
            self.b[j] = b
            self.b_low[j] = min(max(fit.b - k * fit.std, lo_p), b)
            self.b_high[j] = max(min(fit.b + k * fit.std, hi_p), b)
            self.c_max[j], self.c_min[j] = fit.c_max, fit.c_min
            self.c_max_receding[j], self.c_min_receding[j] = fit.c_max_receding, fit.c_min_receding
            self.identified[j] = True
            changed = True
        self.last_fit = fits
        return changed
