"""The filter's control step, written once (both backends run this source).

Everything :meth:`safety_filter.core.DHICBFFilter.filter` does at a step after checking its
inputs is :func:`filter_step`: the observer update (sensing statistics, the (q, v, a) Kalman
observer, the margins), the barrier rows, the separable QP of eq. 30 and the record. The
Python backend calls it on numpy arrays; the numba backend calls
:func:`safety_filter.compilation.compiled` of it. A change to the step is made here, once.

The state it reads and writes is named in :mod:`safety_filter.state` (the layout of each array
in one function there); the step splits into :func:`filter_rows` (observe, plan every row) and
:func:`filter_commit` (take the inputs, record), so that a coupled QP (task-space rows) can
choose the inputs between them.

Equations (docs/method_filter.md): the observer predicts ``a⁺ = a + b̂ Δu``, ``v⁺ = v + dt a⁺``,
``q⁺ = q + dt v⁺`` and corrects with the measurement; each row is eq. 26 with Δ a rate,
``Γ_1 = ḣ + α_1(h)``, ``Γ_2(k) = (Γ_1(k+1) − Γ_1(k))/dt + α_2 Γ_1(k) ≥ 0`` at the worst state the
data allow, solved for a bound on u in closed form (α_1 the braking curve, invertible).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from safety_filter.compilation import kernel
from safety_filter.qp import balance_rows, project_interval
from safety_filter.state import (
    AHEAD,
    COUNTERS,
    CURVE_LINEAR,
    PLAN_FIELDS,
    Curve,
    JointState,
    RowPlan,
    StepConfig,
    StepOutput,
    StepResult,
    StepTables,
    config_of,
    joint_views,
    output_views,
)

__all__ = [
    "alpha",
    "bound_ahead",
    "curve_of",
    "enforced",
    "explains",
    "filter_commit",
    "filter_rows",
    "filter_step",
    "filter_step_arrays",
    "held_room",
    "hold_gap",
    "inverse",
    "joint_interval",
    "observe",
    "plan_of",
    "row_plan",
    "uncertainty",
    "viability_speed",
]


@kernel
def curve_of(st: JointState, cfg: StepConfig, r: int, j: int) -> Curve:
    """Row r's α_1 of joint j."""
    return Curve(
        cfg.curve, st.curve_h0[r, j], st.curve_two_a[r, j], st.curve_c0[r, j],
        st.curve_s2a[r, j], cfg.return_factor,
    )  # fmt: skip


@kernel
def alpha(c: Curve, h: float) -> float:
    """α_1(h) (rad/s) for h in rad: the braking curve inside the safe set, the return curve
    (its deceleration times ``c.ret``, the same slope at h = 0) outside it, or ``c0·h``."""
    if c.kind == CURVE_LINEAR:
        return c.c0 * h
    if h >= 0.0:
        return math.sqrt(c.two_a * (h + c.h0)) - c.c0
    f = c.ret
    return c.c0 * f - math.sqrt(c.two_a * f * (c.h0 * f - h))


@kernel
def inverse(c: Curve, q: float, dt: float) -> float:
    """The h solving ``h/dt + α_1(h) = q`` (increasing in h and 0 at h = 0, so h is unique and
    has the sign of q)."""
    if c.kind == CURVE_LINEAR:
        return q / (1.0 / dt + c.c0)
    f = 1.0 if q >= 0.0 else c.ret
    h0, c0 = c.h0 * f, c.c0 * f
    qq = abs(q) + c0 + h0 / dt
    # s = sqrt(|h| + h_0) solves s²/dt + sqrt(2a)·s = qq: the cancellation-free root
    s = 2.0 * qq / (c.s2a * math.sqrt(f) + math.sqrt(c.two_a * f + 4.0 * qq / dt))
    return s * s - h0 if q >= 0.0 else h0 - s * s


@kernel
def hold_gap(
    st: JointState, counters: NDArray[np.int64], sent: NDArray[np.float64], dt: float
) -> None:
    """The control periods missed since the last step (``counters[elapsed] − 1``, a late or
    missed cycle): the plant held the last input, so the pipe advances with it held and the
    observer predicts through them without a measurement."""
    n = st.q.shape[0]
    d = counters[COUNTERS.delay]
    d_max = sent.shape[1]
    for _ in range(counters[COUNTERS.elapsed] - 1):
        for j in range(n):
            held = sent[j, 0]
            for i in range(d_max - 1, 0, -1):
                sent[j, i] = sent[j, i - 1]
            sent[j, 0] = held
            st.a[j] += st.b[j] * (sent[j, d] - sent[j, d + 1])
            st.v[j] += dt * st.a[j]
            st.q[j] += dt * st.v[j]


@kernel
def explains(st: JointState, j: int, u: float, em: float) -> bool:
    """Whether joint j's model explains its observed acceleration under the input ``u`` it
    applied (N·m): some gain in ``[b_low, b_high]`` and residual in the claimed band give it,
    within κσ_a and the observer's share of the unexplained innovation ``em`` (rad)."""
    lo = (st.b_low[j] * u if u >= 0.0 else st.b_high[j] * u) + st.residual_low[j]
    hi = (st.b_high[j] * u if u >= 0.0 else st.b_low[j] * u) + st.residual_high[j]
    tol = st.base_margin_a[j] + st.gain_a[j] * em
    return lo - tol <= st.a[j] <= hi + tol


@kernel
def uncertainty(st: JointState, j: int, u: float) -> float:
    """How far (rad/s²) the true acceleration may lie from the observer's prediction under
    the input ``u`` (N·m), when no measurement corrects it: the gain interval's width times
    the input, the residual band's width and κσ_a (the prior's whole range before
    identification)."""
    band = st.residual_high[j] - st.residual_low[j]
    if not band < math.inf:
        band = 0.0  # no residual claim: the prior's gain range already dwarfs it
    du = abs(u)
    return (st.b_high[j] - st.b_low[j]) * du + band + st.base_margin_a[j]


@kernel
def observe(
    st: JointState,
    counters: NDArray[np.int64],
    sent: NDArray[np.float64],
    cfg: StepConfig,
    has_velocity: bool,
) -> bool:
    """Absorb the step's measurement: sensing statistics, observer update, margins; whether a
    joint's model stopped explaining its motion (``cfg.change_steps`` steps in a row).

    The observer predicts with the input the plant applied (``sent[j, delay]``), corrects with
    y (and the measured velocity); the margins are its posterior deviations plus κ times the
    RMS innovation the noise does not explain (model error), which moves the position by that
    error and the velocity by the observer's gain times it. A measurement that repeats exactly
    while the joint should have moved past its encoder step is *stale* (a frozen sensor): it is
    not used, the observer predicts, and the margins grow with what the model cannot predict
    over the time since the last fresh one."""
    n = st.q.shape[0]
    dt, confidence = cfg.dt, cfg.confidence
    d = counters[COUNTERS.delay]
    first = counters[COUNTERS.observed] == 0
    changed = False
    if first:
        for j in range(n):
            y = st.position[j]
            st.q[j] = y
            st.v[j] = st.velocity[j] if has_velocity else 0.0
            st.a[j] = 0.0
            st.y1[j] = y
            st.y2[j] = y
            st.y3[j] = y
            st.stale[j] = 0.0
            st.mismatch[j] = 0.0
            if has_velocity:
                st.vm1[j] = st.velocity[j]
                st.vm2[j] = st.velocity[j]
    elif counters[COUNTERS.elapsed] > 1:
        hold_gap(st, counters, sent, dt)
    for j in range(n):
        y = st.position[j]
        em = confidence * math.sqrt(st.innovation_ms[j])
        if not first:
            # state: predict with the input the plant applied
            a_ = st.a[j] + st.b[j] * (sent[j, d] - sent[j, d + 1])
            v_ = st.v[j] + dt * a_
            q_ = st.q[j] + dt * v_
            reach = st.resolution[j] + st.base_margin_y[j]
            if y == st.y1[j] and abs(q_ - y) > reach:  # stale: predict only
                st.stale[j] += 1.0
                st.q[j] = q_
                st.v[j] = v_
                st.a[j] = a_
            else:
                st.stale[j] = 0.0
                # sensing: the third difference (noise), the smallest step (resolution)
                d3 = y - 3.0 * st.y1[j] + 3.0 * st.y2[j] - st.y3[j]
                count = st.noise_count[j]
                st.noise_ms[j] += (d3 * d3 - st.noise_ms[j]) / (count + 1.0)
                if count < 2000.0:
                    st.noise_count[j] = count + 1.0
                step = y - st.y1[j]
                if step != 0.0:
                    step = -step if step < 0.0 else step
                    if st.resolution[j] == 0.0 or step < st.resolution[j]:
                        st.resolution[j] = step
                st.y3[j] = st.y2[j]
                st.y2[j] = st.y1[j]
                st.y1[j] = y
                # correct with y (and v)
                nu = y - q_
                # model error: the innovation beyond what the noise explains, as an
                # exponentially weighted mean square (0.2 s): a persistent error keeps its
                # size, one outlier (a late cycle of a robot loop) fades instead of holding
                # the margins up
                ex = (nu if nu >= 0.0 else -nu) - st.innovation_gate[j]
                st.innovation_ms[j] += (
                    (ex * ex if ex > 0.0 else 0.0) - st.innovation_ms[j]
                ) * 0.005
                q_ += st.gain_q[j] * nu
                v_ += st.gain_v[j] * nu
                a_ += st.gain_a[j] * nu
                if has_velocity:
                    vm = st.velocity[j]
                    d2 = vm - 2.0 * st.vm1[j] + st.vm2[j]
                    st.velocity_ms[j] += (d2 * d2 - st.velocity_ms[j]) / (count + 1.0)
                    # from the data alone: the count above starts at the prior's 50
                    seen = count - 49.0 if count > 50.0 else 1.0
                    st.velocity_ms_data[j] += (d2 * d2 - st.velocity_ms_data[j]) / seen
                    st.vm2[j] = st.vm1[j]
                    st.vm1[j] = vm
                    nv = vm - v_
                    q_ += st.vgain_q[j] * nv
                    v_ += st.vgain_v[j] * nv
                    a_ += st.vgain_a[j] * nv
                st.q[j] = q_
                st.v[j] = v_
                st.a[j] = a_
                em = confidence * math.sqrt(st.innovation_ms[j])
                # the plant against its model: only while moving one way (near rest, dry
                # friction takes any value in its band)
                if cfg.change_steps > 0 and st.residual_low[j] > -math.inf:
                    speed = abs(v_)
                    if speed > 0.02 and speed > 2.0 * st.margin_v[j]:
                        if explains(st, j, sent[j, d], em):
                            st.mismatch[j] = 0.0
                        else:
                            st.mismatch[j] += 1.0
                            if st.mismatch[j] >= cfg.change_steps:
                                changed = True
        st.margin_q[j] = st.base_margin_q[j] + em
        st.margin_v[j] = st.base_margin_v[j] + st.gain_v[j] * em
        st.margin_y[j] = st.base_margin_y[j] + em
        if st.stale[j] > 0.0:  # what the model cannot predict since the last fresh sample
            t = st.stale[j] * dt
            du = uncertainty(st, j, sent[j, d])
            st.margin_q[j] += 0.5 * du * t * t
            st.margin_v[j] += du * t
            st.margin_y[j] += 0.5 * du * t * t + abs(st.v[j]) * t
    return changed


@kernel
def bound_ahead(table: NDArray[np.float64], r: int, j: int, lo: int, hi: int) -> float:
    """The tightest of row r's bound samples ``lo … hi`` (clamped to the table): the bound
    when the time the input first acts is only known to lie in that range."""
    last = table.shape[1] - 1
    best = math.inf
    for i in range(lo, hi + 1):
        x = table[r, i if i < last else last, j]
        if x < best:
            best = x
    return best


@kernel
def held_room(
    q: float,
    v: float,
    a: float,
    e: NDArray[np.float64],
    s: NDArray[np.float64],
    c: Curve,
    g1: float,
    cfg: StepConfig,
    x_top: float,
    credit: float,
) -> float:
    """The largest acceleration change x (rad/s², up to ``x_top``) after which the barrier
    still holds while the input is held for up to ``cfg.max_hold`` periods:
    ``Γ_1(j) ≥ (1 − α_2 dt)^j Γ_1(0)`` at the held steps j checked, with the state (q, v, a)
    after the pipe, the bound ``e`` and its slope ``s`` at those steps (mirrored coordinates),
    Γ_1 counting the step's viability ``credit`` (rad/s) throughout.
    Γ_1(j) falls as x grows, so each j is a bisection; j runs over 1, 2, 3, 5, 8, … and the
    longest hold, where the held motion turns."""
    dt = cfg.dt
    rho = 1.0 - cfg.alpha2 * dt
    x_hi = x_top
    x_lo = -x_top - abs(a) - 1.0
    j = 1
    prev = 1
    while True:
        need = (g1 * rho**j if g1 > 0.0 else g1) - credit
        lo_x, hi_x = x_lo, x_hi
        for _ in range(48):
            x = 0.5 * (lo_x + hi_x)
            acc = a + x
            vj = v + j * dt * acc
            qj = q + j * dt * v + 0.5 * j * (j + 1) * dt * dt * acc
            hj = e[j - 1] - qj
            if s[j - 1] - vj + alpha(c, hj) >= need:
                lo_x = x
            else:
                hi_x = x
        if lo_x < x_hi:
            x_hi = lo_x
        if j >= cfg.max_hold:
            return x_hi
        j, prev = j + prev, j
        if j > cfg.max_hold:
            j = cfg.max_hold


@kernel
def viability_speed(
    ahead: NDArray[np.float64],
    envelope: NDArray[np.float64],
    r: int,
    j: int,
    i0: int,
    q: float,
    decel: float,
    dt: float,
) -> float:
    """The largest speed (rad/s, mirrored: toward the bound) from which braking at ``decel``
    (rad/s²) keeps the position ``q`` (rad) below row r's bound at every later sample:
    ``min over τ > 0 of (e(i0 + τ) − q)/τ + ½·decel·τ``, a lower bound of it over the look-ahead
    intervals (:data:`~safety_filter.state.AHEAD`, each interval's smallest bound sample from
    ``ahead``; the first step from the samples i0 and i0 + 1). For a bound that moves in a
    straight line it is ``ė + sqrt(2·decel·h)``; a bound whose known future turns away from
    the joint (a tube's bound that stops closing in) gives more."""
    last = envelope.shape[1] - 1
    i = i0 if i0 < last else last
    i1 = i0 + 1 if i0 + 1 < last else last
    e0 = envelope[r, i, j]
    e1 = envelope[r, i1, j]
    dd = (e0 if e0 < e1 else e1) - q
    if not dd > 0.0:
        return -math.inf
    t = math.sqrt(2.0 * dd / decel)
    if t > dt:
        t = dt
    best = dd / t + 0.5 * decel * t
    ng = len(AHEAD)
    for g in range(ng):
        dd = ahead[r, g, i, j] - q
        if not dd < math.inf:
            continue
        t_lo = AHEAD[g] * dt
        if dd > 0.0:
            t = math.sqrt(2.0 * dd / decel)
            if t < t_lo:
                t = t_lo
            elif g + 1 < ng and t > AHEAD[g + 1] * dt:
                t = AHEAD[g + 1] * dt
        else:  # increasing in τ: its smallest value at the interval's start
            t = t_lo
        f = dd / t + 0.5 * decel * t
        if f < best:
            best = f
    return best


@kernel
def row_plan(
    st: JointState,
    cfg: StepConfig,
    sent: NDArray[np.float64],
    envelope: NDArray[np.float64],
    slope: NDArray[np.float64],
    previous: NDArray[np.float64],
    counters: NDArray[np.int64],
    j: int,
    r: int,
    ahead: NDArray[np.float64],
    credit_on: bool,
) -> RowPlan:
    """Row r (0 upper, 1 lower) of joint j at the worst state the data allow, in the row's
    mirrored coordinates (``s·q ≤ e``, s = +1 or −1).

    The inputs still in the pipe are replayed first, each change with the gain that is worst
    for the row (under dry friction the response to an input change is not one linear gain: a
    stuck joint gives none). The bound is taken where the new input first acts, or the tightest
    over the leads that may be (``counters[bound_lead] … delay``). Outside the safe set
    (Γ_1 < 0) the row asks for Γ_1(k+1) ≥ 0 at once when the input acts within a step; with
    an input delay of two steps or more that is a deadbeat loop through the pipe, so there it
    asks for the exponential return ``Γ_1(k+1) ≥ (1 − α_2 dt) Γ_1(k)``. With
    ``cfg.max_hold > 1`` the input must also keep the barrier while it is held that long
    (:func:`held_room`).

    Viability credit: the braking curve extrapolates the bound in a straight line. Where the
    bound's known future turns away from the joint (the bound of a narrowing tube that stops
    closing in), braking at the curve's deceleration keeps the joint inside from a higher speed
    (:func:`viability_speed`); with ``credit_on`` Γ_1 counts the difference β ≥ 0 (held over
    the step), and h(k+1) ≥ 0 is kept whatever the credit. Only inside the safe set, with the
    braking curve, along time, and where the time the input acts is known."""
    inf = math.inf
    d = counters[COUNTERS.delay]
    k = counters[COUNTERS.step]
    lead = counters[COUNTERS.bound_lead]
    e0 = bound_ahead(envelope, r, j, k + lead, k + d)
    if not e0 < inf:
        return RowPlan(math.nan, math.nan, 0.0, 0.0, 0.0, 0.0, inf, 0.0)
    e1 = bound_ahead(envelope, r, j, k + lead + 1, k + d + 1)
    sl = bound_ahead(slope, r, j, k + lead, k + d)
    s = 1.0 - 2.0 * r
    dt = cfg.dt
    dt2 = dt * dt
    blo = st.b_low[j]
    bhi = st.b_high[j]
    q = s * st.q[j] + st.margin_q[j]
    v = s * st.v[j] + st.margin_v[j]
    a = s * st.a[j]
    y = s * st.position[j] + st.margin_y[j]
    if y > q:
        q = y
    if counters[COUNTERS.has_velocity] != 0 and st.stale[j] == 0.0:
        # the true velocity is at least the measured one less its noise: an observer that
        # lags a sudden change of the plant (friction that lets go) cannot hide it
        vm = s * st.velocity[j] - st.margin_vm[j]
        if vm > v:
            v = vm
    applied = s * sent[j, d]
    for p in range(d - 1, -1, -1):
        x = s * sent[j, p]
        dd = x - applied
        a += (bhi if dd > 0.0 else blo) * dd
        v += dt * a
        q += dt * v
        applied = x
    c = curve_of(st, cfg, r, j)
    h = e0 - q
    g1 = sl - v + alpha(c, h)
    base = q + dt * v + dt2 * a
    need = 0.0
    credit = 0.0
    if (
        credit_on and h >= 0.0 and lead == d and c.kind != CURVE_LINEAR
        and not cfg.along_iterations and envelope.shape[1] > 1 and c.two_a > 0.0
    ):  # fmt: skip
        decel = 0.5 * c.two_a
        vs = viability_speed(ahead, envelope, r, j, k + d, q, decel, dt)
        extra = vs - (sl + math.sqrt(c.two_a * h))
        if extra > 0.0:
            credit = extra
            g1 += credit
    if cfg.along_iterations:  # h(k+1) ≥ keep · h_{i−1}(k+1) (≥ 0 without a previous one)
        n_prev = counters[COUNTERS.previous]
        if n_prev > 0:
            last = envelope.shape[1] - 1
            i1 = k + d + 1 if k + d + 1 < last else last
            ip = i1 if i1 < n_prev - 1 else n_prev - 1
            need = cfg.keep * (e1 - s * previous[ip, j])
        room = (e1 - base - need) / dt2
    else:
        target = h / dt - credit
        if cfg.order == 2:
            a2 = 1.0 - cfg.alpha2 * dt
            target += a2 * g1 if (g1 > 0.0 or d > 1) else 0.0
        room = (e1 - inverse(c, target, dt) - base) / dt2
        if credit > 0.0:  # h(k+1) ≥ 0 whatever the credit
            floor = (e1 - base) / dt2
            if floor < room:
                room = floor
        if cfg.max_hold > 1:
            hold = cfg.max_hold
            eh = np.empty(hold)
            sh = np.empty(hold)
            for i in range(hold):
                eh[i] = bound_ahead(envelope, r, j, k + lead + 1 + i, k + d + 1 + i)
                sh[i] = bound_ahead(slope, r, j, k + lead + 1 + i, k + d + 1 + i)
            top = bhi * (st.u_max[j] - st.u_min[j]) + abs(a)
            x = held_room(q, v, a, eh, sh, c, g1, cfg, top, credit)
            if x < room:
                room = x
    limit = s * sent[j, 0] + (room / bhi if room >= 0.0 else room / blo)
    return RowPlan(h, g1, base, e1, need, room, limit, credit)


@kernel
def enforced(p: RowPlan, cfg: StepConfig, st: JointState, j: int, r: int, du: float) -> float:
    """The enforced barrier value of row plan ``p`` at the applied input change ``du`` (N·m):
    Γ_2(k) (rad/s²); Γ_1(k+1) (rad/s) with ``order=1``; the margin h(k+1) − keep·h_{i−1}(k+1)
    (rad) along iterations. Exact on the row's own prediction."""
    s = 1.0 - 2.0 * r
    x = s * du
    dt = cfg.dt
    hn = p.next_bound - p.base - dt * dt * (st.b_high[j] if x > 0.0 else st.b_low[j]) * x
    if cfg.along_iterations:
        return hn - p.need
    g1n = (hn - p.h) / dt + alpha(curve_of(st, cfg, r, j), hn) + p.credit
    if cfg.order == 1:
        return g1n
    return (g1n - p.g1) / dt + cfg.alpha2 * p.g1


@kernel
def plan_of(plans: NDArray[np.float64], r: int, j: int) -> RowPlan:
    """Row r's plan of joint j, as :func:`filter_rows` stored it."""
    p = plans
    return RowPlan(
        p[r, 0, j], p[r, 1, j], p[r, 2, j], p[r, 3, j], p[r, 4, j], p[r, 5, j], p[r, 6, j],
        p[r, 7, j],
    )  # fmt: skip


@kernel
def filter_rows(
    st: JointState,
    counters: NDArray[np.int64],
    sent: NDArray[np.float64],
    envelope: NDArray[np.float64],
    slope: NDArray[np.float64],
    previous: NDArray[np.float64],
    cfg: StepConfig,
    plans: NDArray[np.float64],
    ahead: NDArray[np.float64],
) -> bool:
    """The first half of a step: absorb the measurement (:func:`observe`) and plan every row
    into ``plans`` (``(2, PLAN_FIELDS, n)``, a :class:`RowPlan` per row and joint); whether the
    plant changed. Where a joint's two rows cross while both bounds close in on it, both are
    planned again with the viability credit of the bounds' known future (:func:`row_plan`):
    it is spent only there, so the braking curve's margins stay whole everywhere else. Each
    joint's rows leave it an interval of inputs (:func:`joint_interval`); a coupled QP
    (task-space rows) may intersect them further before :func:`filter_commit` takes the
    input."""
    n = st.q.shape[0]
    changed = False
    if cfg.observes:
        changed = observe(st, counters, sent, cfg, counters[COUNTERS.has_velocity] != 0)
    for j in range(n):
        for r in range(2):
            p = row_plan(st, cfg, sent, envelope, slope, previous, counters, j, r, ahead, False)
            for f in range(PLAN_FIELDS):
                plans[r, f, j] = p[f]
        lo_u, hi_u, _ = joint_interval(st, sent, plans, j)
        k = counters[COUNTERS.step]
        d = counters[COUNTERS.delay]
        closing = True  # both bounds move toward the joint (mirrored: both slopes negative)
        for r in range(2):
            if not bound_ahead(slope, r, j, k + d, k + d) < 0.0:
                closing = False
        if lo_u > hi_u and closing:  # the rows cross: plan both with the bounds' future
            for r in range(2):
                p = row_plan(st, cfg, sent, envelope, slope, previous, counters, j, r, ahead, True)
                for f in range(PLAN_FIELDS):
                    plans[r, f, j] = p[f]
    return changed


@kernel
def joint_interval(
    st: JointState, sent: NDArray[np.float64], plans: NDArray[np.float64], j: int
) -> tuple[float, float, float]:
    """Joint j's inputs the rows allow, ``(lo, hi, split)`` (N·m; ±inf where a row is absent);
    when the two rows cross (lo > hi), ``split`` is their max-min input in rad/s²
    (:func:`~safety_filter.qp.balance_rows`), else NaN."""
    up = plan_of(plans, 0, j)
    lo = plan_of(plans, 1, j)
    hi_u = up.limit
    lo_u = -lo.limit
    split = math.nan
    if lo_u > hi_u:
        split = balance_rows(sent[j, 0], up.room, lo.room, st.b_low[j], st.b_high[j])
    return lo_u, hi_u, split


@kernel
def filter_commit(
    st: JointState,
    counters: NDArray[np.int64],
    sent: NDArray[np.float64],
    record: NDArray[np.float64],
    cfg: StepConfig,
    plans: NDArray[np.float64],
    codes: NDArray[np.int64],
    changed: bool,
    out: StepOutput,
) -> StepResult:
    """The second half of a step: the inputs ``out.applied`` (N·m, chosen from the rows'
    intervals; ``codes`` per joint: 0 unconstrained, 1 a row binds, 2 the fallback) are the
    step's. The record (Γ at the applied input, active rows), the pipe, the model's record and
    the counters."""
    n = st.q.shape[0]
    worst = 0
    d_max = sent.shape[1]
    for j in range(n):
        u = out.applied[j]
        x = st.nominal[j]
        code = codes[j]
        lo_u, hi_u, _split = joint_interval(st, sent, plans, j)
        crossed = code == 2 and lo_u > hi_u
        out.nominal[j] = x
        out.correction[j] = u - x
        out.active[0, j] = code != 0 and (u >= hi_u - 1e-12 or crossed)
        out.active[1, j] = code != 0 and (u <= lo_u + 1e-12 or crossed)
        if code > worst:
            worst = code
        du = u - sent[j, 0]
        for r in range(2):
            p = plan_of(plans, r, j)
            out.gammas[0, r, j] = p.h
            out.gammas[1, r, j] = p.g1
            out.gammas[2, r, j] = enforced(p, cfg, st, j, r, du) if p.h == p.h else math.nan
        for i in range(d_max - 1, 0, -1):
            sent[j, i] = sent[j, i - 1]
        sent[j, 0] = u
    # the model's record of the step, for identification
    i = counters[COUNTERS.recorded]
    if i + 1 < counters[COUNTERS.capacity]:
        for j in range(n):
            record[0, i * n + j] = st.position[j]
            record[1, i * n + j] = out.applied[j]
        counters[COUNTERS.recorded] = i + 1
    observed = counters[COUNTERS.observed] + 1
    counters[COUNTERS.observed] = observed
    every = counters[COUNTERS.refit_every]
    return StepResult(worst, (observed & 63) == 0, every > 0 and observed % every == 0, changed)


@kernel
def filter_step(
    st: JointState,
    counters: NDArray[np.int64],
    sent: NDArray[np.float64],
    tables: StepTables,
    record: NDArray[np.float64],
    cfg: StepConfig,
    out: StepOutput,
) -> StepResult:
    """One control step on checked inputs (``st.nominal``, ``st.position``, ``st.velocity``
    and ``counters[step]`` set by the caller): observe and plan the rows
    (:func:`filter_rows`), the QP, the record (:func:`filter_commit`).

    The QP of eq. 30 separates per joint: Ξ projected on the interval the rows and the box
    leave (:func:`~safety_filter.qp.project_interval`); when the two rows of a joint cross,
    their max-min input (:func:`~safety_filter.qp.balance_rows`), in rad/s²."""
    n = st.q.shape[0]
    changed = filter_rows(
        st, counters, sent, tables.envelope, tables.slope, tables.previous, cfg, tables.plans,
        tables.ahead,
    )  # fmt: skip
    for j in range(n):
        lo_u, hi_u, split = joint_interval(st, sent, tables.plans, j)
        x = st.nominal[j]
        if lo_u > hi_u:  # only with both rows: their max-min point in rad/s²
            u, code = project_interval(x, lo_u, hi_u, st.u_min[j], st.u_max[j], split)
        else:
            u, code = project_interval(x, lo_u, hi_u, st.u_min[j], st.u_max[j])
        out.applied[j] = u
        tables.codes[j] = code
    return filter_commit(st, counters, sent, record, cfg, tables.plans, tables.codes, changed, out)


@kernel
def filter_step_arrays(
    block: NDArray[np.float64],
    counters: NDArray[np.int64],
    sent: NDArray[np.float64],
    tables: StepTables,
    record: NDArray[np.float64],
    config: NDArray[np.float64],
    flat: NDArray[np.float64],
    active: NDArray[np.bool_],
) -> tuple[int, bool, bool, bool]:
    """:func:`filter_step` on the plain arrays behind its named state, its
    :class:`StepResult` as a plain tuple (the entry a Python caller of the compiled step uses:
    arrays and plain tuples cross the boundary in about a microsecond, named tuples of forty
    arrays in several; ``StepResult(*t)`` names it again)."""
    r = filter_step(
        joint_views(block), counters, sent, tables, record, config_of(config),
        output_views(flat, active),
    )  # fmt: skip
    return r.worst, r.tune_due, r.refit_due, r.changed
