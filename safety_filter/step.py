"""The filter's control step, written once (both backends run this source).

Everything :meth:`safety_filter.core.DHICBFFilter.filter` does at a step after checking its
inputs is :func:`filter_step`: the observer update (sensing statistics, the (q, v, a) Kalman
observer, the margins), the barrier rows, the separable QP of eq. 30 and the record. The
Python backend calls it on numpy arrays; the numba backend calls
:func:`safety_filter.compilation.compiled` of it. A change to the step is made here, once.

State (all arrays, so that one compiled call reads and writes them in place):

* :class:`JointState` -- named views of one ``(N_JOINT_ROWS, n)`` float64 block: per joint the
  step's inputs, the observer, its gains, the sensing statistics, the gain interval, the box
  and each row's braking-curve constants (``(2, n)``: row 0 the upper bound, row 1 the lower).
* ``counters`` -- int64, indexed by :data:`COUNTERS` (step, delay, record length, ...).
* ``sent`` ``(n, d_max)`` -- the inputs sent, newest first.
* ``envelope``, ``slope`` ``(2, T+1, n)`` -- each row's bound (its look-ahead envelope) and
  backward slope, the lower row *mirrored* (negated), so that both rows read as an upper
  bound: a row is written once, with a sign ``s = +1`` (upper) or ``-1`` (lower).
* ``previous`` ``(T+1, n)`` -- the positions measured in the previous iteration (the
  iteration-axis barrier).
* ``record`` ``(2, cap·n)`` -- the measured outputs and applied inputs, for identification.
* :class:`StepConfig` -- the scalar options, from a float64 array (:func:`config_of`).
* :class:`StepOutput` -- named views of the step's output: u, Ξ, u − Ξ, Γ_0…Γ_2 per row,
  and the active rows.

Equations (docs/method_filter.md): the observer predicts ``a⁺ = a + b̂ Δu``, ``v⁺ = v + dt a⁺``,
``q⁺ = q + dt v⁺`` and corrects with the measurement; each row is eq. 26 with Δ a rate,
``Γ_1 = ḣ + α_1(h)``, ``Γ_2(k) = (Γ_1(k+1) − Γ_1(k))/dt + α_2 Γ_1(k) ≥ 0`` at the worst state the
data allow, solved for a bound on u in closed form (α_1 the braking curve, invertible).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from safety_filter.compilation import kernel
from safety_filter.qp import balance_rows, project_interval

__all__ = [
    "COUNTERS",
    "CURVE_BRAKING",
    "CURVE_LINEAR",
    "N_CONFIG",
    "N_JOINT_ROWS",
    "CounterIndex",
    "Curve",
    "JointState",
    "RowPlan",
    "StepConfig",
    "StepOutput",
    "StepResult",
    "alpha",
    "config_of",
    "curve_of",
    "filter_step",
    "filter_step_arrays",
    "inverse",
    "joint_views",
    "observe",
    "output_views",
    "row_plan",
]

CURVE_BRAKING = 0
"""α_1 is the braking curve ``sqrt(2a(h + h_0)) − sqrt(2a h_0)``."""
CURVE_LINEAR = 1
"""α_1 is a constant gain: ``α_1(h) = c·h`` (c stored as the curve's ``c0``)."""


class JointState(NamedTuple):
    """Per-joint state of the step: named views of one ``(N_JOINT_ROWS, n)`` float64 block
    (:func:`joint_views`). Rows of shape ``(n,)`` unless said."""

    nominal: NDArray[np.float64]
    """The step's input Ξ (N·m)."""
    position: NDArray[np.float64]
    """The step's measured position y (rad)."""
    velocity: NDArray[np.float64]
    """The step's measured velocity (rad/s; read only when one is given)."""
    q: NDArray[np.float64]
    """Observer: position estimate (rad)."""
    v: NDArray[np.float64]
    """Observer: velocity estimate (rad/s)."""
    a: NDArray[np.float64]
    """Observer: acceleration under the input applied last (rad/s²)."""
    margin_q: NDArray[np.float64]
    """How far the true position may lie from q (rad)."""
    margin_v: NDArray[np.float64]
    """How far the true velocity may lie from v (rad/s)."""
    margin_y: NDArray[np.float64]
    """How far the true position may lie from the measurement (rad)."""
    noise_ms: NDArray[np.float64]
    """Running mean square of the third difference of y (rad²)."""
    noise_count: NDArray[np.float64]
    """Its pseudo-count."""
    resolution: NDArray[np.float64]
    """Smallest nonzero position step seen (rad; 0: none yet)."""
    innovation_ms: NDArray[np.float64]
    """Mean square of the innovation the noise does not explain (rad², 0.2 s average)."""
    velocity_ms: NDArray[np.float64]
    """Running mean square of the second difference of the measured velocity."""
    y1: NDArray[np.float64]
    """y(k−1) (rad)."""
    y2: NDArray[np.float64]
    """y(k−2)."""
    y3: NDArray[np.float64]
    """y(k−3)."""
    vm1: NDArray[np.float64]
    """Measured velocity at k−1 (rad/s)."""
    vm2: NDArray[np.float64]
    """... at k−2."""
    b: NDArray[np.float64]
    """Point estimate of the input gain (rad/s² per N·m)."""
    b_low: NDArray[np.float64]
    """Its confidence interval's lower end."""
    b_high: NDArray[np.float64]
    """... upper end."""
    gain_q: NDArray[np.float64]
    """Observer gain of the position innovation on q."""
    gain_v: NDArray[np.float64]
    """... on v (1/s)."""
    gain_a: NDArray[np.float64]
    """... on a (1/s²)."""
    base_margin_q: NDArray[np.float64]
    """κ σ_q + half the resolution (rad): the position margin without model error."""
    base_margin_v: NDArray[np.float64]
    """κ σ_v (rad/s)."""
    base_margin_y: NDArray[np.float64]
    """κ σ_y + half the resolution (rad)."""
    innovation_gate: NDArray[np.float64]
    """The innovation the noise explains (rad); beyond it: model error."""
    vgain_q: NDArray[np.float64]
    """Observer gain of the velocity innovation on q (s)."""
    vgain_v: NDArray[np.float64]
    """... on v."""
    vgain_a: NDArray[np.float64]
    """... on a (1/s)."""
    base_margin_a: NDArray[np.float64]
    """κ σ_a (rad/s²): how far the observer's acceleration may lie from the true one."""
    residual_low: NDArray[np.float64]
    """The residual acceleration the identified model claims, lowest (rad/s²; −inf: no
    claim, as before identification)."""
    residual_high: NDArray[np.float64]
    """... highest (rad/s²; +inf: no claim)."""
    mismatch: NDArray[np.float64]
    """Consecutive moving steps whose observed acceleration the model cannot explain."""
    stale: NDArray[np.float64]
    """Steps since the measurement last changed while the joint should have moved (a frozen
    or late sensor)."""
    u_min: NDArray[np.float64]
    """The box (N·m)."""
    u_max: NDArray[np.float64]
    """The box (N·m)."""
    curve_h0: NDArray[np.float64]
    """(2, n) braking curve offset h_0 (rad) of each row."""
    curve_two_a: NDArray[np.float64]
    """(2, n) 2a (rad/s²)."""
    curve_c0: NDArray[np.float64]
    """(2, n) sqrt(2a h_0) (rad/s); the gain c (1/s) of a linear α_1."""
    curve_s2a: NDArray[np.float64]
    """(2, n) sqrt(2a)."""


N_JOINT_ROWS = len(JointState._fields) + 4  # the four curve fields hold two rows each
"""Rows of the float64 block behind :class:`JointState`."""


class CounterIndex(NamedTuple):
    """Entries of the int64 ``counters`` array."""

    step: int
    """k of the step being taken."""
    observed: int
    """Measurements absorbed in this iteration."""
    recorded: int
    """Steps in the record."""
    capacity: int
    """Steps the record holds."""
    delay: int
    """Input delay (steps) the rows replay."""
    refit_every: int
    """Steps between refits in this iteration (0: none)."""
    has_velocity: int
    """1 when the step reads the measured velocity."""
    previous: int
    """Samples of the previous iteration's positions (0: none)."""
    elapsed: int
    """Control periods since the last step (1; more after a late or missed cycle, during
    which the plant held the last input)."""
    bound_lead: int
    """The smallest lead (steps) of the bound sample the new input first acts at: the
    actuation delay when the split of the delay into actuation and sensing is known (then it
    equals ``delay`` minus the sensing delay), else 0, and the rows use the tightest bound over
    the leads ``bound_lead … delay``."""


COUNTERS = CounterIndex(0, 1, 2, 3, 4, 5, 6, 7, 8, 9)
N_COUNTERS = len(COUNTERS)


class StepConfig(NamedTuple):
    """The step's scalar options (:func:`config_of` reads them from a float64 array)."""

    dt: float
    """Control period (s)."""
    alpha2: float
    """α_2 (1/s)."""
    confidence: float
    """κ (standard deviations in every margin)."""
    order: int
    """1: Γ_1(k+1) ≥ 0; 2: Γ_2(k) ≥ 0."""
    curve: int
    """:data:`CURVE_BRAKING` or :data:`CURVE_LINEAR`."""
    along_iterations: bool
    """The barrier differences along iterations: h_i(k+1) ≥ keep · h_{i−1}(k+1)."""
    keep: float
    """1 − α of the iteration-axis barrier."""
    observes: bool
    """Run the observer (False: the model wrote q, v, a and the margins before the step)."""
    return_factor: float
    """Outside the safe set (h < 0) α_1 asks for a return planned with this times the braking
    curve's deceleration: 1 / ``braking_fraction``, the whole capacity (the box's rate)."""
    max_hold: int
    """Control periods an input may be held (a late cycle of the robot loop): the rows keep
    the barrier for that long under the held input (1: the next step only)."""
    change_steps: int
    """Consecutive moving steps of an acceleration the model cannot explain that mean the
    plant changed (0: no change detection)."""


N_CONFIG = len(StepConfig._fields)


class StepOutput(NamedTuple):
    """What the step writes (views of a ``9n`` float64 array and a ``(2, n)`` bool array)."""

    applied: NDArray[np.float64]
    """u (N·m)."""
    nominal: NDArray[np.float64]
    """Ξ (N·m)."""
    correction: NDArray[np.float64]
    """u − Ξ (N·m)."""
    gammas: NDArray[np.float64]
    """(3, 2, n): Γ_0 = h (rad), Γ_1 (rad/s), the enforced Γ_2 (rad/s²) at u; NaN: no bound."""
    active: NDArray[np.bool_]
    """(2, n) whether each row binds."""


class StepResult(NamedTuple):
    """What the step asks of the Python side."""

    worst: int
    """0 unconstrained, 1 a row binds, 2 infeasible (the max-min fallback ran)."""
    tune_due: bool
    """The observer is re-tuned before the next step (every 64 steps)."""
    refit_due: bool
    """The model's identification is due after this step."""
    changed: bool
    """A joint's observed acceleration has left what its model explains for
    ``change_steps`` moving steps: the plant changed (the model widens and re-identifies)."""


class RowPlan(NamedTuple):
    """One barrier row at one step, in the row's own (mirrored) coordinates."""

    h: float
    """Γ_0: the distance to the bound at the worst state (rad)."""
    g1: float
    """Γ_1 (rad/s)."""
    base: float
    """The predicted position at k+1 with the input unchanged (rad)."""
    next_bound: float
    """The bound at k+1 (rad)."""
    need: float
    """The iteration-axis requirement on h(k+1) (rad; 0 otherwise)."""
    room: float
    """The acceleration change the row allows (rad/s²)."""
    limit: float
    """The bound on ``s·u`` (N·m) the row leaves (+inf: none)."""


@kernel
def joint_views(block: NDArray[np.float64]) -> JointState:
    """The named views of the ``(N_JOINT_ROWS, n)`` block (the layout is this function)."""
    b = block
    return JointState(
        b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7], b[8], b[9], b[10], b[11], b[12], b[13],
        b[14], b[15], b[16], b[17], b[18], b[19], b[20], b[21], b[22], b[23], b[24], b[25],
        b[26], b[27], b[28], b[29], b[30], b[31], b[32], b[33], b[34], b[35], b[36], b[37],
        b[38], b[39:41], b[41:43], b[43:45], b[45:47],
    )  # fmt: skip


@kernel
def output_views(flat: NDArray[np.float64], active: NDArray[np.bool_]) -> StepOutput:
    """The named views of the step's ``9n`` output array and ``(2, n)`` active flags."""
    n = active.shape[1]
    return StepOutput(
        flat[:n], flat[n : 2 * n], flat[2 * n : 3 * n], flat[3 * n :].reshape((3, 2, n)), active
    )


@kernel
def config_of(c: NDArray[np.float64]) -> StepConfig:
    """The :class:`StepConfig` stored in the float64 array ``c`` (in field order)."""
    return StepConfig(
        c[0], c[1], c[2], int(c[3]), int(c[4]), c[5] != 0.0, c[6], c[7] != 0.0, c[8],
        int(c[9]), int(c[10]),
    )  # fmt: skip


class Curve(NamedTuple):
    """α_1 of one row: its kind and constants (:data:`CURVE_BRAKING`: ``α_1(h) = sqrt(2a(h +
    h_0)) − c_0`` for h ≥ 0; for h < 0 the same curve for the deceleration ``ret·a``, the
    return from outside the safe set; :data:`CURVE_LINEAR`: ``c_0·h``)."""

    kind: int
    h0: float
    """h_0 (rad)."""
    two_a: float
    """2a (rad/s²)."""
    c0: float
    """sqrt(2a h_0) (rad/s); the gain (1/s) of a linear α_1."""
    s2a: float
    """sqrt(2a)."""
    ret: float
    """The return branch's deceleration over the braking one (≥ 1)."""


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
) -> float:
    """The largest acceleration change x (rad/s², up to ``x_top``) after which the barrier
    still holds while the input is held for up to ``cfg.max_hold`` periods:
    ``Γ_1(j) ≥ (1 − α_2 dt)^j Γ_1(0)`` at the held steps j checked, with the state (q, v, a)
    after the pipe, the bound ``e`` and its slope ``s`` at those steps (mirrored coordinates).
    Γ_1(j) falls as x grows, so each j is a bisection; j runs over 1, 2, 3, 5, 8, … and the
    longest hold, where the held motion turns."""
    dt = cfg.dt
    rho = 1.0 - cfg.alpha2 * dt
    x_hi = x_top
    x_lo = -x_top - abs(a) - 1.0
    j = 1
    prev = 1
    while True:
        need = g1 * rho**j if g1 > 0.0 else g1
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
    (:func:`held_room`)."""
    inf = math.inf
    d = counters[COUNTERS.delay]
    k = counters[COUNTERS.step]
    lead = counters[COUNTERS.bound_lead]
    e0 = bound_ahead(envelope, r, j, k + lead, k + d)
    if not e0 < inf:
        return RowPlan(math.nan, math.nan, 0.0, 0.0, 0.0, 0.0, inf)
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
    if cfg.along_iterations:  # h(k+1) ≥ keep · h_{i−1}(k+1) (≥ 0 without a previous one)
        n_prev = counters[COUNTERS.previous]
        if n_prev > 0:
            last = envelope.shape[1] - 1
            i1 = k + d + 1 if k + d + 1 < last else last
            ip = i1 if i1 < n_prev - 1 else n_prev - 1
            need = cfg.keep * (e1 - s * previous[ip, j])
        room = (e1 - base - need) / dt2
    else:
        target = h / dt
        if cfg.order == 2:
            a2 = 1.0 - cfg.alpha2 * dt
            target += a2 * g1 if (g1 > 0.0 or d > 1) else 0.0
        room = (e1 - inverse(c, target, dt) - base) / dt2
        if cfg.max_hold > 1:
            hold = cfg.max_hold
            eh = np.empty(hold)
            sh = np.empty(hold)
            for i in range(hold):
                eh[i] = bound_ahead(envelope, r, j, k + lead + 1 + i, k + d + 1 + i)
                sh[i] = bound_ahead(slope, r, j, k + lead + 1 + i, k + d + 1 + i)
            top = bhi * (st.u_max[j] - st.u_min[j]) + abs(a)
            x = held_room(q, v, a, eh, sh, c, g1, cfg, top)
            if x < room:
                room = x
    limit = s * sent[j, 0] + (room / bhi if room >= 0.0 else room / blo)
    return RowPlan(h, g1, base, e1, need, room, limit)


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
    g1n = (hn - p.h) / dt + alpha(curve_of(st, cfg, r, j), hn)
    if cfg.order == 1:
        return g1n
    return (g1n - p.g1) / dt + cfg.alpha2 * p.g1


@kernel
def filter_step(
    st: JointState,
    counters: NDArray[np.int64],
    sent: NDArray[np.float64],
    envelope: NDArray[np.float64],
    slope: NDArray[np.float64],
    previous: NDArray[np.float64],
    record: NDArray[np.float64],
    cfg: StepConfig,
    out: StepOutput,
) -> StepResult:
    """One control step on checked inputs (``st.nominal``, ``st.position``, ``st.velocity``
    and ``counters[step]`` set by the caller): observe, the rows, the QP, the record.

    The QP of eq. 30 separates per joint: Ξ projected on the interval the rows and the box
    leave (:func:`~safety_filter.qp.project_interval`); when the two rows of a joint cross,
    their max-min input (:func:`~safety_filter.qp.balance_rows`), in rad/s²."""
    n = st.q.shape[0]
    has_v = counters[COUNTERS.has_velocity] != 0
    changed = False
    if cfg.observes:
        changed = observe(st, counters, sent, cfg, has_v)
    worst = 0
    d_max = sent.shape[1]
    for j in range(n):
        x = st.nominal[j]
        u_last = sent[j, 0]
        up = row_plan(st, cfg, sent, envelope, slope, previous, counters, j, 0)
        lo = row_plan(st, cfg, sent, envelope, slope, previous, counters, j, 1)
        hi_u = up.limit
        lo_u = -lo.limit
        if lo_u > hi_u:  # only with both rows: their max-min point in rad/s²
            split = balance_rows(u_last, up.room, lo.room, st.b_low[j], st.b_high[j])
            u, code = project_interval(x, lo_u, hi_u, st.u_min[j], st.u_max[j], split)
        else:
            u, code = project_interval(x, lo_u, hi_u, st.u_min[j], st.u_max[j])
        crossed = code == 2 and lo_u > hi_u
        out.applied[j] = u
        out.nominal[j] = x
        out.correction[j] = u - x
        out.active[0, j] = code != 0 and (u >= hi_u - 1e-12 or crossed)
        out.active[1, j] = code != 0 and (u <= lo_u + 1e-12 or crossed)
        if code > worst:
            worst = code
        du = u - u_last
        for r, p in ((0, up), (1, lo)):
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
def filter_step_arrays(
    block: NDArray[np.float64],
    counters: NDArray[np.int64],
    sent: NDArray[np.float64],
    envelope: NDArray[np.float64],
    slope: NDArray[np.float64],
    previous: NDArray[np.float64],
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
        joint_views(block), counters, sent, envelope, slope, previous, record,
        config_of(config), output_views(flat, active),
    )  # fmt: skip
    return r.worst, r.tune_due, r.refit_due, r.changed
