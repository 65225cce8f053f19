"""A small family of joint plants and sensors for testing safety filters off the MuJoCo model.

Each joint is a rigid body with its own inertia, viscous damping, dry (Coulomb) friction with
stiction, an input delay and an additive torque disturbance; the sensor adds white noise and
encoder quantisation, and can report a velocity by differencing, a noisy measured velocity or
none. The filter under test sees only the sensor; the true state stays here, so violations are
measured on the true position. Used by the property tests and ``scripts/robustness.py``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray

__all__ = ["JointPlant", "SensorModel", "run_filtered"]

VelocityReport = Literal["none", "difference", "measured"]


@dataclass
class SensorModel:
    """What the filter is told about a joint.

    Attributes:
        noise: standard deviation of white position noise (rad).
        resolution: encoder step (rad), 0 for none.
        velocity: "none" (positions only), "difference" (backward difference of the reported
            positions) or "measured" (true velocity plus white noise ``velocity_noise``).
        velocity_noise: standard deviation of the measured velocity's noise (rad/s).
    """

    noise: float = 0.0
    resolution: float = 0.0
    velocity: VelocityReport = "measured"
    velocity_noise: float = 0.0


@dataclass
class JointPlant:
    """n independent joints: ``J·q̈ = u(t - delay) + d(t) - β q̇ - friction``, semi-implicit Euler.

    Attributes:
        inertia: J per joint (kg·m²).
        damping: β (N·m·s/rad).
        friction: Coulomb friction (N·m); a joint at rest stays at rest while the net torque is
            below it (stiction).
        delay: input delay (steps).
        disturbance: a torque ``d(t)`` (N·m), a function of time (s) returning (n,).
        sensor: the sensor model.
        dt: step (s).
        seed: noise seed.
    """

    inertia: NDArray[np.float64]
    damping: NDArray[np.float64] = field(default_factory=lambda: np.zeros(1))
    friction: NDArray[np.float64] = field(default_factory=lambda: np.zeros(1))
    delay: int = 0
    disturbance: Callable[[float], NDArray[np.float64]] | None = None
    sensor: SensorModel = field(default_factory=SensorModel)
    dt: float = 1e-3
    seed: int = 0

    def __post_init__(self) -> None:
        self.inertia = np.atleast_1d(np.asarray(self.inertia, dtype=np.float64))
        n = self.inertia.size
        self.damping = np.broadcast_to(np.asarray(self.damping, dtype=np.float64), (n,)).copy()
        self.friction = np.broadcast_to(np.asarray(self.friction, dtype=np.float64), (n,)).copy()
        self.n = n
        self.reset(np.zeros(n))

    def reset(self, q0: NDArray[np.float64], v0: NDArray[np.float64] | None = None) -> None:
        """Start at ``q0`` (rad) with velocity ``v0`` (rad/s, default rest)."""
        self.q = np.array(q0, dtype=np.float64).reshape(self.n)
        self.v = np.zeros(self.n) if v0 is None else np.array(v0, dtype=np.float64)
        self.t = 0.0
        self._pipe = [np.zeros(self.n) for _ in range(self.delay)]
        self._rng = np.random.default_rng(self.seed)
        self._y_prev: NDArray[np.float64] | None = None

    def measure(self) -> tuple[NDArray[np.float64], NDArray[np.float64] | None]:
        """The sensor's position (rad) and velocity (rad/s, or None)."""
        s = self.sensor
        y = self.q + (self._rng.normal(0.0, s.noise, self.n) if s.noise > 0 else 0.0)
        if s.resolution > 0:
            y = np.round(y / s.resolution) * s.resolution
        if s.velocity == "none":
            v = None
        elif s.velocity == "difference":
            v = np.zeros(self.n) if self._y_prev is None else (y - self._y_prev) / self.dt
        else:
            v = self.v + (
                self._rng.normal(0.0, s.velocity_noise, self.n) if s.velocity_noise > 0 else 0.0
            )
        self._y_prev = y
        return y, v

    def step(self, u: NDArray[np.float64]) -> None:
        """Apply ``u`` (N·m; the plant uses it ``delay`` steps later) for one step."""
        self._pipe.append(np.asarray(u, dtype=np.float64).copy())
        ua = self._pipe.pop(0)
        tau = ua + (self.disturbance(self.t) if self.disturbance is not None else 0.0)
        net = tau - self.damping * self.v
        fr = self.friction
        moving = np.abs(self.v) > 1e-12
        stuck = ~moving & (np.abs(net) <= fr)
        f_dir = np.where(moving, np.sign(self.v), np.sign(net))
        acc = (net - fr * f_dir) / self.inertia
        v_new = self.v + self.dt * acc
        # friction cannot reverse the motion within a step: it stops the joint instead
        crossed = moving & (np.sign(v_new) != np.sign(self.v)) & (np.abs(net) <= fr)
        v_new = np.where(stuck | crossed, 0.0, v_new)
        self.v = v_new
        self.q = self.q + self.dt * v_new
        self.t += self.dt


def run_filtered(
    plant: JointPlant,
    core: object,
    nominal: Callable[[int, NDArray[np.float64], NDArray[np.float64] | None], NDArray[np.float64]],
    upper: NDArray[np.float64] | None,
    lower: NDArray[np.float64] | None,
    steps: int,
    q0: NDArray[np.float64],
    iterations: int = 1,
    before_iteration: Callable[[int], None] | None = None,
    after_iteration: Callable[[int, NDArray[np.float64], NDArray[np.float64]], None] | None = None,
) -> dict[str, NDArray[np.float64]]:
    """Run ``iterations`` iterations of ``steps`` steps of ``core`` (a DHICBFFilter-like object)
    on ``plant`` and return true positions ``q`` (iterations, steps+1, n), applied inputs ``u``,
    the nominals ``nominal``, whether each step was left ``unconstrained`` (iterations, steps)
    and the per-iteration count of infeasible steps. ``before_iteration(i)`` may change the
    plant (a payload), ``after_iteration(i, q, u)`` lets a learning nominal learn."""
    import inspect

    n = plant.n
    takes_state = "position" in inspect.signature(core.start_iteration).parameters  # type: ignore[attr-defined]
    qs = np.zeros((iterations, steps + 1, n))
    us = np.zeros((iterations, steps, n))
    noms = np.zeros((iterations, steps, n))
    unconstrained = np.zeros((iterations, steps), dtype=bool)
    infeasible = np.zeros(iterations)
    for it in range(iterations):
        if before_iteration is not None:
            before_iteration(it)
        plant.reset(q0)
        y, v = plant.measure()
        if takes_state:
            core.start_iteration(upper, lower, position=y, velocity=v)  # type: ignore[attr-defined]
        else:  # a core of the previous design
            core.start_iteration(upper, lower)  # type: ignore[attr-defined]
        qs[it, 0] = plant.q
        bad = 0
        for k in range(steps):
            xi = nominal(k, y, v)
            u, rec = core.filter(k, xi, y, v)  # type: ignore[attr-defined]
            bad += rec.fallback
            plant.step(u)
            us[it, k] = u
            noms[it, k] = xi
            unconstrained[it, k] = rec.status == "unconstrained"
            qs[it, k + 1] = plant.q
            y, v = plant.measure()
        if hasattr(core, "observe_next"):
            core.observe_next(y)
        core.end_iteration()  # type: ignore[attr-defined]
        infeasible[it] = bad
        if after_iteration is not None:
            after_iteration(it, qs[it], us[it])
    return {
        "q": qs,
        "u": us,
        "nominal": noms,
        "unconstrained": unconstrained,
        "infeasible": infeasible,
    }
