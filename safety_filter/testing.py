"""A zoo of joint plants, sensors, timing faults and bounds for testing safety filters off MuJoCo.

The filter under test sees only the sensor; the true state stays here, so violations are
measured on the true position. Used by the property tests, ``scripts/robustness.py``,
``scripts/fuzz_filter.py`` and ``scripts/stress_filter.py``.

Plants (both step with semi-implicit Euler at ``dt``):

* :class:`JointPlant` -- n independent rigid joints: ``J q̈ = g·u(t − delay) + d(t) + loads
  − β q̇ − friction`` with dry friction and stiction.
* :class:`CoupledPlant` -- n joints with a configuration-dependent inertia matrix M(q), the
  Coriolis and centrifugal torques that follow from it, gravity terms of which the controller
  below the filter compensates a fraction, viscous and smoothed dry friction.

What can change under the filter (each part is a parameter, never a fixed example):

* the plant's parameters between iterations (:meth:`PlantBase.set`, from a
  ``before_iteration`` hook) or at a time inside one (:meth:`PlantBase.change_at`): gain,
  inertia, friction, damping, loads (:class:`Pull`, :class:`GravityLoad`);
* the sensor (:class:`SensorModel`): white noise, encoder steps, a measured, differenced or
  absent velocity, a sensing delay (the measurement is d steps old) and freezes
  (:class:`SensorFreezes`: the reading held for a while);
* the actuator: an input delay and held commands (:class:`CommandHolds`: the plant keeps
  applying its previous input, as franky does on late cycles up to its 50 ms watchdog);
* the bounds: :func:`narrowing_tube` (two bounds closing in) and :func:`falling_bound` (a bound
  that starts below the joint or drops faster than it can brake).

:func:`run_filtered` runs a filter on a plant; :func:`oracle_run` runs a privileged controller
with the true state and model on the same plant: whether it stays inside tells whether a safe
path exists.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from safety_filter.envelope import upper_envelope
from safety_filter.errors import ConfigurationError
from safety_filter.plants import (
    HOLD_READINGS,
    CommandHolds,
    CoupledPlant,
    GravityLoad,
    GravityTerm,
    HoldReading,
    JointPlant,
    Load,
    PlantBase,
    Pull,
    SensorFreezes,
    SensorModel,
    VelocityReport,
    random_inertia_matrix,
)

__all__ = [
    "HOLD_READINGS",
    "CommandHolds",
    "CoupledPlant",
    "DrivenJoints",
    "GravityLoad",
    "GravityTerm",
    "HoldReading",
    "JointPlant",
    "Load",
    "PlantBase",
    "Pull",
    "SensorFreezes",
    "SensorModel",
    "VelocityReport",
    "falling_bound",
    "narrowing_tube",
    "oracle_run",
    "random_inertia_matrix",
    "run_filtered",
]

Array = NDArray[np.float64]


def narrowing_tube(
    steps: int,
    dt: float,
    centre: float,
    half_width: float,
    amplitude: float,
    frequency: float,
    centre_amplitude: float = 0.0,
    centre_frequency: float = 0.0,
) -> tuple[Array, Array]:
    """Two bounds closing in and opening again: ``w(t) ± (half_width + amplitude·sin(2π f t))``
    around ``w(t) = centre + centre_amplitude·sin(2π f_c t)`` (rad, Hz), as (upper, lower),
    each shape (steps+1,). The gap stays at least ``2(half_width − amplitude)`` > 0; a joint
    can stay inside when it can follow the centre, i.e. ``centre_amplitude·(2π f_c)²`` is
    below its braking capacity (rad/s²).

    Raises:
        ConfigurationError: ``amplitude ≥ half_width`` (the tube closes).
    """
    if not 0.0 <= amplitude < half_width:
        raise ConfigurationError(f"need 0 <= amplitude < half_width, got {amplitude}, {half_width}")
    t = np.arange(steps + 1) * dt
    w = centre + centre_amplitude * np.sin(2.0 * math.pi * centre_frequency * t)
    h = half_width + amplitude * np.sin(2.0 * math.pi * frequency * t)
    return w + h, w - h


def falling_bound(
    steps: int, dt: float, start: float, drop: float = 0.0, at: float = 0.0, duration: float = 0.0
) -> Array:
    """An upper bound (rad, shape (steps+1,)) at ``start`` that falls by ``drop`` (rad) linearly
    over ``duration`` (s; 0: a step) from time ``at`` (s). A start below the joint, or a fall
    faster than the joint can brake, leaves no safe path: what a filter does then is recovery."""
    t = np.arange(steps + 1) * dt
    if duration <= 0.0:
        frac = (t >= at).astype(np.float64)
    else:
        frac = np.clip((t - at) / duration, 0.0, 1.0)
    return start - drop * frac


class DrivenJoints(NamedTuple):
    """Joints of the plant that the filter does not see: the policy drives them directly.

    Attributes:
        filtered: the plant's joints (0-based) the filter controls, in the filter's order.
        policy: ``policy(k, y, v)`` -> the other joints' inputs (N·m, in the plant's order of the
            joints not in ``filtered``) from the full measurement.
    """

    filtered: tuple[int, ...]
    policy: Callable[[int, Array, Array | None], Array]


def _split(
    plant: PlantBase, driven: DrivenJoints | None
) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    if driven is None:
        return np.arange(plant.n), np.zeros(0, dtype=np.intp)
    f = np.asarray(driven.filtered, dtype=np.intp)
    return f, np.setdiff1d(np.arange(plant.n), f)


def run_filtered(
    plant: PlantBase,
    core: object,
    nominal: Callable[[int, Array, Array | None], Array],
    upper: Array | None,
    lower: Array | None,
    steps: int,
    q0: Array,
    iterations: int = 1,
    before_iteration: Callable[[int], None] | None = None,
    after_iteration: Callable[[int, Array, Array], None] | None = None,
    driven: DrivenJoints | None = None,
) -> dict[str, NDArray[Any]]:
    """Run ``iterations`` iterations of ``steps`` plant steps of ``core`` (a DHICBFFilter-like
    object) on ``plant``.

    Returns true positions ``q`` and velocities ``v`` (iterations, steps+1, n), the filter's
    outputs ``u`` and the plant's ``applied`` inputs (iterations, steps, n), the nominals
    ``nominal``, whether each step was left ``unconstrained`` and was ``held``
    (iterations, steps), the per-iteration count of infeasible steps and of filter ``calls``
    (fewer than ``steps`` with late cycles, :class:`CommandHolds` ``reading="late"``: the
    filter's step index then falls behind the plant's clock, which indexes the arrays; a filter
    whose ``filter`` takes ``elapsed`` is told the periods since its previous call, as a robot
    loop reads them from the robot's clock).
    ``before_iteration(i)`` may change the plant (a payload), ``after_iteration(i, q, u)``
    lets a learning nominal learn. With ``driven``, the filter sees only the joints
    ``driven.filtered`` and the policy drives the others."""
    import inspect

    n = plant.n
    fj, dj = _split(plant, driven)
    late = plant.holds is not None and plant.holds.reading == "late"
    takes_state = "position" in inspect.signature(core.start_iteration).parameters  # type: ignore[attr-defined]
    # a loop with a clock tells the filter how many periods passed (a late cycle)
    tells_time = "elapsed" in inspect.signature(core.filter).parameters  # type: ignore[attr-defined]
    qs, vs = np.zeros((iterations, steps + 1, n)), np.zeros((iterations, steps + 1, n))
    us, applied = np.zeros((iterations, steps, n)), np.zeros((iterations, steps, n))
    noms = np.zeros((iterations, steps, fj.size))
    unconstrained = np.zeros((iterations, steps), dtype=bool)
    held = np.zeros((iterations, steps), dtype=bool)
    infeasible, calls = np.zeros(iterations), np.zeros(iterations)

    def seen(y: Array, v: Array | None) -> tuple[Array, Array | None]:
        if driven is None:
            return y, v
        return y[fj], None if v is None else v[fj]

    for it in range(iterations):
        if before_iteration is not None:
            before_iteration(it)
        plant.reset(q0)
        y, v = plant.measure()
        yf, vf = seen(y, v)
        if takes_state:
            core.start_iteration(upper, lower, position=yf, velocity=vf)  # type: ignore[attr-defined]
        else:  # a core of the previous design
            core.start_iteration(upper, lower)  # type: ignore[attr-defined]
        qs[it, 0], vs[it, 0] = plant.q, plant.v
        bad = k = p = last_call = 0
        while p < steps:
            xi = nominal(k, yf, vf)
            gap = p - last_call if k > 0 else 1
            last_call = p
            if tells_time and gap > 1:
                uf, rec = core.filter(k, xi, yf, vf, elapsed=gap)  # type: ignore[attr-defined]
            else:
                uf, rec = core.filter(k, xi, yf, vf)  # type: ignore[attr-defined]
            bad += rec.fallback
            u = np.zeros(n)
            u[fj] = uf
            if dj.size:
                u[dj] = driven.policy(k, y, v)  # type: ignore[union-attr]
            first = True
            # a late cycle: no call while the plant holds; the late input acts after the hold
            while p < steps and (first or (late and held[it, p - 1])):
                first = False
                plant.step(u)
                us[it, p], applied[it, p], noms[it, p] = u, plant.applied, xi
                unconstrained[it, p], held[it, p] = rec.status == "unconstrained", plant.held
                qs[it, p + 1], vs[it, p + 1] = plant.q, plant.v
                p += 1
                y, v = plant.measure()
            yf, vf = seen(y, v)
            k += 1
        if hasattr(core, "observe_next"):
            core.observe_next(yf)
        core.end_iteration()  # type: ignore[attr-defined]
        infeasible[it], calls[it] = bad, k
        if after_iteration is not None:
            after_iteration(it, qs[it], us[it])
    return {
        "q": qs,
        "v": vs,
        "u": us,
        "applied": applied,
        "nominal": noms,
        "unconstrained": unconstrained,
        "held": held,
        "infeasible": infeasible,
        "calls": calls,
    }


def oracle_run(
    plant: PlantBase,
    upper: Array | None,
    lower: Array | None,
    steps: int,
    q0: Array,
    box: tuple[Array, Array],
    deceleration: Array,
    v0: Array | None = None,
    driven: DrivenJoints | None = None,
    bandwidth: float = 40.0,
) -> dict[str, Array]:
    """PRIVILEGED: one iteration of a saturated computed-torque controller on the TRUE state and
    model of ``plant`` (its mass matrix, every torque but the input's, its changes as they
    happen; command holds and the input delay act on it as on any controller). It tracks a
    target inside the bounds: the start position clipped into the bounds' envelopes at
    ``deceleration`` (rad/s², per filtered joint), 2 mm (or a quarter of the gap) inside, the
    tube's middle where the envelopes cross; PD of ``bandwidth`` (rad/s) on top of the target's
    own acceleration, clipped into ``box`` (N·m, (lower, upper) per filtered joint).

    When it stays inside, a safe path exists (it is a witness; when it does not, a cleverer
    controller might still). Returns ``q``, ``v`` (steps+1, n) and ``u`` (steps, n)."""
    fj, dj = _split(plant, driven)
    nf = fj.size
    dt = plant.dt
    rows = []
    for bound, sign in ((upper, 1.0), (lower, -1.0)):
        if bound is None:
            rows.append(np.full((steps + 1, nf), sign * math.inf))
            continue
        b = np.broadcast_to(np.asarray(bound, dtype=np.float64).reshape(-1, nf), (steps + 1, nf))
        env = np.stack(
            [sign * upper_envelope(sign * b[:, j], float(deceleration[j]), dt) for j in range(nf)],
            axis=1,
        )
        rows.append(env)
    e_up, e_lo = rows
    gap = e_up - e_lo
    margin = np.minimum(2e-3, 0.25 * np.where(np.isfinite(gap), np.abs(gap), math.inf))
    q_start = np.asarray(q0, dtype=np.float64).reshape(plant.n)[fj]
    with np.errstate(invalid="ignore"):
        r = np.clip(np.broadcast_to(q_start, e_up.shape), e_lo + margin, e_up - margin)
        r = np.where(gap < 2 * margin, 0.5 * (e_up + e_lo), r)
    r = np.where(np.isfinite(r), r, q_start)
    rd = np.gradient(r, dt, axis=0)
    rdd = np.gradient(rd, dt, axis=0)
    kp, kd = bandwidth**2, 2.0 * bandwidth
    lo_box, hi_box = (np.broadcast_to(np.asarray(x, dtype=np.float64), (nf,)) for x in box)
    plant.reset(q0, v0)
    qs, vs = np.zeros((steps + 1, plant.n)), np.zeros((steps + 1, plant.n))
    us = np.zeros((steps, plant.n))
    qs[0], vs[0] = plant.q, plant.v
    for k in range(steps):
        q, v = plant.q, plant.v
        y, vm = plant.measure()  # keeps the sensor's clock; the controller reads the true state
        m = plant.mass(q)
        tau = plant.other_torque(plant.t, q, v)
        a_f = rdd[k] + kp * (r[k] - q[fj]) + kd * (rd[k] - v[fj])
        u = np.zeros(plant.n)
        if dj.size:
            u[dj] = driven.policy(k, y, vm)  # type: ignore[union-attr]
            gain = np.broadcast_to(plant.gain, (plant.n,))
            rhs = tau[dj] + gain[dj] * u[dj] - m[np.ix_(dj, fj)] @ a_f
            a_d = np.linalg.solve(m[np.ix_(dj, dj)], rhs)
            need = m[np.ix_(fj, fj)] @ a_f + m[np.ix_(fj, dj)] @ a_d - tau[fj]
        else:
            need = m @ a_f - tau
        u[fj] = np.clip(need / np.broadcast_to(plant.gain, (plant.n,))[fj], lo_box, hi_box)
        plant.step(u)
        us[k] = u
        qs[k + 1], vs[k + 1] = plant.q, plant.v
    return {"q": qs, "v": vs, "u": us}
