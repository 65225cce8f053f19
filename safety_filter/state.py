"""The named state of the filter's control step (:mod:`safety_filter.step`): what it reads and
writes, as plain arrays with named views, and the small named tuples it passes and returns.

* :class:`JointState` -- named views of one ``(N_JOINT_ROWS, n)`` float64 block: per joint the
  step's inputs, the observer, its gains, the sensing statistics, the gain interval, the
  change monitor, the box and each row's braking-curve constants (``(2, n)``: row 0 the upper
  bound, row 1 the lower).
* ``counters`` -- int64, indexed by :data:`COUNTERS` (step, delay, record length, ...).
* :class:`StepTables` -- the bound tables ``(2, T+1, n)`` (each row's bound and backward
  slope, the lower row *mirrored*, so both rows read as an upper bound), the previous
  iteration's positions, and the rows' plans and QP codes of the step.
* :class:`StepConfig` -- the scalar options, from a float64 array (:func:`config_of`).
* :class:`StepOutput` -- named views of the step's output: u, Ξ, u − Ξ, Γ_0…Γ_2 per row and
  the active rows; :class:`StepResult` what the step asks of the Python side.

The layout of each array is written once, in :func:`joint_views`, :func:`output_views`,
:func:`config_of` (a test holds every row of the block to exactly one view).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from safety_filter.compilation import kernel

__all__ = [
    "AHEAD",
    "COUNTERS",
    "CURVE_BRAKING",
    "CURVE_LINEAR",
    "N_CONFIG",
    "N_COUNTERS",
    "N_JOINT_ROWS",
    "PLAN_FIELDS",
    "CounterIndex",
    "Curve",
    "JointState",
    "RowPlan",
    "StepConfig",
    "StepOutput",
    "StepResult",
    "StepTables",
    "config_of",
    "joint_views",
    "output_views",
]


AHEAD = (1, 2, 3, 5, 8, 13, 21, 34, 55, 89, 144, 233, 377, 610, 987, 1597, 2584)
"""The look-ahead grid (steps) of the viability credit (:func:`safety_filter.step.viable_room`):
interval g covers the leads ``AHEAD[g] … AHEAD[g+1]`` from the sample after the input acts, the
last one every lead from ``AHEAD[-1]`` on; ``StepTables.ahead`` holds each row's smallest bound
sample over each interval."""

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
    velocity_ms_data: NDArray[np.float64]
    """The same mean square from the data alone (no prior; rad²/s²): the measured velocity's
    own noise, for :attr:`margin_vm`."""
    margin_vm: NDArray[np.float64]
    """How far the true velocity may lie from the measured one (rad/s: κ times its noise,
    +inf when no velocity is measured): the rows' velocity is never below the measured one
    less it."""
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
    credit: float
    """The viability credit β (rad/s) in Γ_1: what the bound's known future adds to the
    braking curve's straight-line extrapolation of it (0: none)."""


@kernel
def joint_views(block: NDArray[np.float64]) -> JointState:
    """The named views of the ``(N_JOINT_ROWS, n)`` block (the layout is this function)."""
    b = block
    return JointState(
        b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7], b[8], b[9], b[10], b[11], b[12], b[13],
        b[14], b[15], b[16], b[17], b[18], b[19], b[20], b[21], b[22], b[23], b[24], b[25],
        b[26], b[27], b[28], b[29], b[30], b[31], b[32], b[33], b[34], b[35], b[36], b[37],
        b[38], b[39], b[40], b[41:43], b[43:45], b[45:47], b[47:49],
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


class StepTables(NamedTuple):
    """The step's per-iteration tables and scratch (see the module docstring)."""

    envelope: NDArray[np.float64]
    slope: NDArray[np.float64]
    previous: NDArray[np.float64]
    plans: NDArray[np.float64]
    """(2, PLAN_FIELDS, n) the rows' plans of the step."""
    codes: NDArray[np.int64]
    """(n,) each joint's QP code of the step."""
    ahead: NDArray[np.float64]
    """(2, len(AHEAD), T+1, n): per row (mirrored like ``envelope``) and look-ahead interval g,
    the smallest bound sample over the leads ``AHEAD[g] … AHEAD[g+1]`` from each sample (the
    last interval: every lead from ``AHEAD[-1]`` on; the last sample held beyond the table)."""


PLAN_FIELDS = len(RowPlan._fields)
"""Entries of a row's plan in the ``plans`` array ``(2, PLAN_FIELDS, n)``."""
