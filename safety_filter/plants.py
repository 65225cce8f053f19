"""Simulated plants for testing safety filters off the MuJoCo model (the zoo of
:mod:`safety_filter.testing`, which re-exports every name here).

* :class:`JointPlant` -- n independent rigid joints: ``J q̈ = g·u(t − delay) + d(t) + loads
  − β q̇ − friction`` with dry friction and stiction.
* :class:`CoupledPlant` -- n joints with a configuration-dependent inertia matrix M(q), the
  Coriolis and centrifugal torques that follow from it, gravity terms of which the controller
  below the filter compensates a fraction, viscous and smoothed dry friction.

Both step with semi-implicit Euler and share :class:`PlantBase`: the clock, the input pipe,
held commands (:class:`CommandHolds`), parameter changes between iterations
(:meth:`PlantBase.set`) or at a time inside one (:meth:`PlantBase.change_at`), and the sensor
(:class:`SensorModel`: noise, encoder, velocity, a sensing delay, :class:`SensorFreezes`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from safety_filter.errors import ConfigurationError

__all__ = [
    "HOLD_READINGS",
    "CommandHolds",
    "CoupledPlant",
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
    "random_inertia_matrix",
]

VelocityReport = Literal["none", "difference", "measured"]
HoldReading = Literal["dropped", "late"]
HOLD_READINGS: tuple[HoldReading, ...] = ("dropped", "late")
""":attr:`CommandHolds.reading`: "dropped" (the controller is called every step; its inputs
during a hold are lost) or "late" (a late cycle: the controller is not called during the hold
and its input, computed from the measurement before it, is applied when the hold ends)."""

Array = NDArray[np.float64]


class Load(Protocol):
    """A torque on the joints (N·m, shape (n,)) as a function of time (s), position (rad) and
    velocity (rad/s)."""

    def __call__(self, t: float, q: Array, v: Array) -> Array | float: ...


@dataclass(frozen=True)
class Pull:
    """A torque that does not depend on the state: ``torque + amplitude·sin(2π·frequency·t)``
    (N·m, Hz; a number or one per joint). Positive pulls toward +q (an upper bound): a cable,
    a leaning operator, a gravity error that changes slowly."""

    torque: float | Sequence[float] = 0.0
    amplitude: float | Sequence[float] = 0.0
    frequency: float = 0.0

    def __call__(self, t: float, q: Array, v: Array) -> Array:
        s = math.sin(2.0 * math.pi * self.frequency * t) if self.frequency else 0.0
        return np.asarray(self.torque, dtype=np.float64) + np.asarray(self.amplitude) * s


@dataclass(frozen=True)
class GravityLoad:
    """An uncompensated gravity-like load on each joint: ``−weight·sin(q + angle)`` (N·m), a link
    of weight·g·length ``weight`` (N·m) whose angle from hanging straight down is ``q + angle``
    (rad). With ``angle`` in (−π, 0) it pulls toward +q near q = 0 (−π/2: horizontal, the full
    ``weight``)."""

    weight: float | Sequence[float] = 0.0
    angle: float | Sequence[float] = -math.pi / 2

    def __call__(self, t: float, q: Array, v: Array) -> Array:
        return -np.asarray(self.weight, dtype=np.float64) * np.sin(q + np.asarray(self.angle))


@dataclass(frozen=True)
class SensorFreezes:
    """The sensor repeats its last reading for a while (a stalled bus, a missed packet burst).

    Attributes:
        rate: freezes started per second on average at random times (1/s).
        steps: (shortest, longest) freeze in steps (measurements), drawn uniformly.
        approach: when given (rad), a freeze also starts the first time in an iteration the
            true position rises past it (e.g. while approaching an upper bound).
        seed: seed of the freezes' own generator (it runs on across iterations).
    """

    rate: float = 0.0
    steps: tuple[int, int] = (10, 100)
    approach: float | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        if not (self.rate >= 0.0 and 1 <= self.steps[0] <= self.steps[1]):
            raise ConfigurationError(
                f"need rate >= 0 (1/s) and 1 <= steps[0] <= steps[1], got {self.rate}, {self.steps}"
            )


@dataclass(frozen=True)
class CommandHolds:
    """Held commands: the plant keeps applying its previous input for a few steps (a late control
    cycle; franky holds the last torque up to its 50 ms watchdog).

    Attributes:
        rate: holds (or bursts of holds) started per second on average (1/s).
        steps: (shortest, longest) hold in steps, drawn uniformly.
        burst: (fewest, most) holds in a burst; between two holds of a burst ``gap`` fresh
            inputs are applied.
        gap: fresh inputs between the holds of a burst (≥ 1).
        threshold: a burst starts only while the input applied last has |u| ≥ threshold on
            some joint (N·m; 0: any input). With the box it puts the holds on full-box outputs.
        reading: one of :data:`HOLD_READINGS` (what the controller sees; :func:`run_filtered`).
        seed: seed of the holds' own generator (it runs on across iterations).
    """

    rate: float = 0.0
    steps: tuple[int, int] = (1, 50)
    burst: tuple[int, int] = (1, 1)
    gap: int = 1
    threshold: float = 0.0
    reading: HoldReading = "dropped"
    seed: int = 0

    def __post_init__(self) -> None:
        ok = self.rate >= 0.0 and 1 <= self.steps[0] <= self.steps[1]
        ok = ok and 1 <= self.burst[0] <= self.burst[1] and self.gap >= 1
        if not ok:
            raise ConfigurationError(
                "need rate >= 0, 1 <= steps[0] <= steps[1], 1 <= burst[0] <= burst[1], gap >= 1; "
                f"got {self.rate}, {self.steps}, {self.burst}, {self.gap}"
            )
        if self.reading not in HOLD_READINGS:
            raise ConfigurationError(
                f"reading must be one of {HOLD_READINGS}, got {self.reading!r}"
            )


@dataclass
class SensorModel:
    """What the filter is told about a joint.

    Attributes:
        noise: standard deviation of white position noise (rad).
        resolution: encoder step (rad), 0 for none.
        velocity: "none" (positions only), "difference" (backward difference of the reported
            positions) or "measured" (true velocity plus white noise ``velocity_noise``).
        velocity_noise: standard deviation of the measured velocity's noise (rad/s).
        delay: sensing delay (steps): each measurement is of the state ``delay`` steps ago.
        freezes: the reading held for a while at times (:class:`SensorFreezes`), or None.
    """

    noise: float = 0.0
    resolution: float = 0.0
    velocity: VelocityReport = "measured"
    velocity_noise: float = 0.0
    delay: int = 0
    freezes: SensorFreezes | None = None


class PlantBase:
    """What every plant of the zoo shares: the clock, the input pipe (delay), held commands,
    timed parameter changes and the sensor (noise, encoder, velocity, delay, freezes).

    A subclass is a dataclass with fields ``n``-shaped or scalar, ``delay``, ``sensor``, ``dt``,
    ``seed``, ``holds``, and implements ``_advance(u)`` (one step of its dynamics under the
    applied input, N·m), ``mass(q)`` and ``other_torque(t, q, v)`` (what :func:`oracle_run`
    needs), and lists the parameters :meth:`set` may change in ``CHANGEABLE``."""

    CHANGEABLE: tuple[str, ...] = ()
    n: int
    delay: int
    sensor: SensorModel
    dt: float
    seed: int
    holds: CommandHolds | None
    gain: float | Array

    def _setup(self, n: int) -> None:
        self.n = n
        if not (isinstance(self.delay, int | np.integer) and self.delay >= 0):
            raise ConfigurationError(f"delay must be an integer >= 0 (steps), got {self.delay!r}")
        if not (isinstance(self.sensor.delay, int | np.integer) and self.sensor.delay >= 0):
            raise ConfigurationError(
                f"sensor delay must be an integer >= 0, got {self.sensor.delay}"
            )
        self._events: list[tuple[float, dict[str, Any]]] = []
        h, fz = self.holds, self.sensor.freezes
        self._hold_rng = np.random.default_rng([self.seed, 1, 0 if h is None else h.seed])
        self._freeze_rng = np.random.default_rng([self.seed, 2, 0 if fz is None else fz.seed])
        self.reset(np.zeros(n))

    def set(self, **values: Any) -> None:
        """Change parameters now (N·m, kg·m², … as the fields say), e.g. between iterations.

        Raises:
            ConfigurationError: a name that is not in ``CHANGEABLE``.
        """
        bad = [k for k in values if k not in self.CHANGEABLE]
        if bad:
            raise ConfigurationError(f"cannot change {bad}; changeable: {list(self.CHANGEABLE)}")
        for k, x in values.items():
            setattr(self, k, x)
        self._normalise()

    def change_at(self, time: float, **values: Any) -> None:
        """Change parameters when the plant's clock (s since :meth:`reset`) next reaches
        ``time``: the step from ``time`` on runs with the new values. Pending changes survive
        a reset; each happens once."""
        bad = [k for k in values if k not in self.CHANGEABLE]
        if bad:
            raise ConfigurationError(f"cannot change {bad}; changeable: {list(self.CHANGEABLE)}")
        self._events.append((float(time), dict(values)))
        self._events.sort(key=lambda e: e[0])

    def make_pending_changes(self) -> None:
        """Make every pending timed change now (a copy of the plant after its changes)."""
        while self._events:
            self.set(**self._events.pop(0)[1])

    @property
    def pending_changes(self) -> list[tuple[float, dict[str, Any]]]:
        """The timed changes not yet made: (time in s, values)."""
        return list(self._events)

    def _normalise(self) -> None:
        """Broadcast the parameters to their shapes after a change."""

    def reset(self, q0: Array, v0: Array | None = None) -> None:
        """Start at ``q0`` (rad) with velocity ``v0`` (rad/s, default rest); the clock at 0."""
        self.q = np.array(q0, dtype=np.float64).reshape(self.n)
        self.v = np.zeros(self.n) if v0 is None else np.array(v0, dtype=np.float64).reshape(self.n)
        self.t = 0.0
        self._pipe = [np.zeros(self.n) for _ in range(self.delay)]
        self._rng = np.random.default_rng(self.seed)
        self._y_prev: Array | None = None
        self._since = 1
        d = int(self.sensor.delay)
        self._history = [(self.q.copy(), self.v.copy()) for _ in range(d + 1)]
        self.applied = np.zeros(self.n)
        self.held = False
        self.hold_left = 0
        self._burst_left = self._gap_left = 0
        self._frozen_left = 0
        self._frozen: tuple[Array, Array | None] | None = None
        self._approach_armed = True
        self.frozen = False

    # ------------------------------------------------------------------ sensing
    def measure(self) -> tuple[Array, Array | None]:
        """The sensor's position (rad) and velocity (rad/s, or None): of the state
        ``sensor.delay`` steps ago, or the last reading again while frozen."""
        s, fz = self.sensor, self.sensor.freezes
        if fz is not None:
            if self._frozen_left == 0 and self._frozen is not None:
                start = fz.rate > 0 and self._freeze_rng.random() < fz.rate * self.dt
                if fz.approach is not None and self._approach_armed and self.q.max() >= fz.approach:
                    self._approach_armed, start = False, True
                if start:
                    lo, hi = fz.steps
                    self._frozen_left = int(self._freeze_rng.integers(lo, hi + 1))
            if self._frozen_left > 0:
                self._frozen_left -= 1
                self._since += 1
                self.frozen = True
                y_f, v_f = self._frozen  # type: ignore[misc]
                return y_f.copy(), None if v_f is None else v_f.copy()
        self.frozen = False
        q, v = self._history[0]
        y = q + (self._rng.normal(0.0, s.noise, self.n) if s.noise > 0 else 0.0)
        if s.resolution > 0:
            y = np.round(y / s.resolution) * s.resolution
        if s.velocity == "none":
            vm = None
        elif s.velocity == "difference":
            # over the time since the last fresh reading (one step, or the freeze)
            vm = (
                np.zeros(self.n)
                if self._y_prev is None
                else (y - self._y_prev) / (self.dt * self._since)
            )
        else:
            vm = v + (
                self._rng.normal(0.0, s.velocity_noise, self.n) if s.velocity_noise > 0 else 0.0
            )
        self._y_prev, self._since = y, 1
        self._frozen = (y.copy(), None if vm is None else vm.copy())
        return y, vm

    # ------------------------------------------------------------------ actuation
    def _actuate(self, u: Array) -> Array:
        """The input the plant applies this step: ``u`` or, during a hold, the previous one."""
        h = self.holds
        if h is not None and self.hold_left == 0:
            rng = self._hold_rng
            if self._gap_left > 0:  # fresh inputs after every hold, within a burst or not
                self._gap_left -= 1
            elif self._burst_left > 0:
                self._start_hold(h)
            elif h.rate > 0 and float(np.abs(self.applied).max()) >= h.threshold:
                if rng.random() < h.rate * self.dt:
                    self._burst_left = int(rng.integers(h.burst[0], h.burst[1] + 1))
                    self._start_hold(h)
        if self.hold_left > 0:
            self.hold_left -= 1
            if self.hold_left == 0:
                self._gap_left = h.gap if h is not None else 0
            self.held = True
            return self.applied
        self.held = False
        return u

    def _start_hold(self, h: CommandHolds) -> None:
        self.hold_left = int(self._hold_rng.integers(h.steps[0], h.steps[1] + 1))
        self._burst_left -= 1

    def step(self, u: Array) -> None:
        """Apply ``u`` (N·m; the plant uses it ``delay`` steps later, or keeps its previous input
        during a hold) for one step."""
        while self._events and self.t >= self._events[0][0] - 0.5 * self.dt:
            self.set(**self._events.pop(0)[1])
        self._pipe.append(np.asarray(u, dtype=np.float64).reshape(self.n).copy())
        ua = self._actuate(self._pipe.pop(0))
        self.applied = ua
        self._advance(ua)
        self.t += self.dt
        self._history.append((self.q.copy(), self.v.copy()))
        self._history.pop(0)

    def _advance(self, u: Array) -> None:  # pragma: no cover - every plant implements it
        raise NotImplementedError

    def mass(self, q: Array) -> Array:  # pragma: no cover - every plant implements it
        """The inertia matrix at ``q`` (kg·m², (n, n))."""
        raise NotImplementedError

    def other_torque(self, t: float, q: Array, v: Array) -> Array:  # pragma: no cover
        """Every torque but the input's (N·m, (n,)): ``M q̈ = gain·u + other_torque``."""
        raise NotImplementedError


def _vector(x: Any, n: int) -> Array:
    return np.broadcast_to(np.asarray(x, dtype=np.float64), (n,)).copy()


def _loads(loads: Sequence[Load], t: float, q: Array, v: Array) -> Array | float:
    total: Array | float = 0.0
    for load in loads:
        total = total + load(t, q, v)
    return total


@dataclass
class JointPlant(PlantBase):
    """n independent joints: ``J·q̈ = g·u(t − delay) + d(t) + loads − β q̇ − friction``,
    semi-implicit Euler.

    Attributes:
        inertia: J per joint (kg·m²).
        damping: β (N·m·s/rad).
        friction: Coulomb friction (N·m); a joint at rest stays at rest while the net torque is
            below it (stiction).
        delay: input delay (steps).
        disturbance: a torque ``d(t)`` (N·m), a function of time (s) returning (n,).
        sensor: the sensor model.
        dt: step (s).
        seed: noise seed (the noise repeats in each iteration; holds and freezes run on).
        gain: actuator gain g (dimensionless): the joint receives g·u of the commanded u.
        loads: further torques (N·m) of time and state (:class:`Pull`, :class:`GravityLoad`).
        holds: held commands (:class:`CommandHolds`), or None.
    """

    inertia: Array
    damping: float | Array = field(default_factory=lambda: np.zeros(1))
    friction: float | Array = field(default_factory=lambda: np.zeros(1))
    delay: int = 0
    disturbance: Callable[[float], Array] | None = None
    sensor: SensorModel = field(default_factory=SensorModel)
    dt: float = 1e-3
    seed: int = 0
    gain: float | Array = field(default_factory=lambda: np.ones(1))
    loads: tuple[Load, ...] = ()
    holds: CommandHolds | None = None

    CHANGEABLE = ("inertia", "gain", "damping", "friction", "loads", "disturbance")

    def __post_init__(self) -> None:
        self.inertia = np.atleast_1d(np.asarray(self.inertia, dtype=np.float64))
        self._normalise()
        self._setup(self.inertia.size)

    def _normalise(self) -> None:
        self.inertia = np.atleast_1d(np.asarray(self.inertia, dtype=np.float64))
        n = self.inertia.size
        self.damping, self.friction = _vector(self.damping, n), _vector(self.friction, n)
        self.gain = _vector(self.gain, n)
        self.loads = tuple(self.loads)

    def _advance(self, ua: Array) -> None:
        tau = self.gain * ua + (self.disturbance(self.t) if self.disturbance is not None else 0.0)
        if self.loads:
            tau = tau + _loads(self.loads, self.t, self.q, self.v)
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

    def mass(self, q: Array) -> Array:
        """diag(J) (kg·m²)."""
        return np.diag(self.inertia)

    def other_torque(self, t: float, q: Array, v: Array) -> Array:
        """d(t) + loads − β q̇ − friction·sign(q̇) (N·m; no friction at rest)."""
        tau = np.zeros(self.n) + (self.disturbance(t) if self.disturbance is not None else 0.0)
        tau = tau + _loads(self.loads, t, q, v)
        return tau - self.damping * v - self.friction * np.sign(v)


@dataclass(frozen=True)
class GravityTerm:
    """One gravity term of a coupled arm: potential ``weight·(1 − cos(Σ_{j∈joints} q_j +
    angle))`` (J), i.e. the torque ``−weight·sin(Σ q_j + angle)`` (N·m) on each joint in
    ``joints`` (0-based): a link whose absolute angle from hanging down is the sum of the joint
    angles below it plus ``angle`` (rad)."""

    weight: float
    joints: tuple[int, ...]
    angle: float = -math.pi / 2


@dataclass
class CoupledPlant(PlantBase):
    """n coupled joints: ``M(q) q̈ + C(q, q̇) q̇ + (1 − c)·∇V(q) = g·u(t − delay) + d(t) + loads
    − β q̇ − f·tanh(q̇ / friction_speed)``, semi-implicit Euler.

    ``M(q) = inertia + Σ_k cos(q_k)·variation[k]`` (kg·m²; checked positive definite for every
    q); C q̇ the Coriolis and centrifugal torques of that M (Christoffel symbols), so the
    mechanical energy :meth:`energy` changes only by the work of the input, loads, disturbance
    and friction (:meth:`power`).

    Attributes:
        inertia: M₀, symmetric positive definite (kg·m², (n, n)); :func:`random_inertia_matrix`
            draws one, ``scripts.stress_filter.panda_inertia`` reads the Panda's.
        variation: (n, n, n) symmetric matrices S_k (kg·m²), or None (M constant).
        damping: β (N·m·s/rad).
        friction: f, dry friction smoothed over ``friction_speed`` (N·m, rad/s).
        gravity: the gravity terms (:class:`GravityTerm`).
        compensation: c, the share of gravity the controller below the filter cancels (0…1).
        delay, disturbance, sensor, dt, seed, gain, loads, holds: as :class:`JointPlant`.
    """

    inertia: Array
    variation: Array | None = None
    damping: float | Array = field(default_factory=lambda: np.zeros(1))
    friction: float | Array = field(default_factory=lambda: np.zeros(1))
    friction_speed: float = 0.01
    gravity: tuple[GravityTerm, ...] = ()
    compensation: float = 0.0
    delay: int = 0
    disturbance: Callable[[float], Array] | None = None
    sensor: SensorModel = field(default_factory=SensorModel)
    dt: float = 1e-3
    seed: int = 0
    gain: float | Array = field(default_factory=lambda: np.ones(1))
    loads: tuple[Load, ...] = ()
    holds: CommandHolds | None = None

    CHANGEABLE = (
        "inertia", "variation", "gain", "damping", "friction", "gravity", "compensation",
        "loads", "disturbance",
    )  # fmt: skip

    def __post_init__(self) -> None:
        self._normalise()
        self._setup(self.inertia.shape[0])

    def _normalise(self) -> None:
        m0 = np.atleast_2d(np.asarray(self.inertia, dtype=np.float64))
        n = m0.shape[0]
        if m0.shape != (n, n) or not np.allclose(m0, m0.T):
            raise ConfigurationError(f"inertia must be a symmetric (n, n) matrix, got {m0}")
        s = np.zeros((n, n, n)) if self.variation is None else np.asarray(self.variation, float)
        if s.shape != (n, n, n) or not np.allclose(s, np.swapaxes(s, 1, 2)):
            raise ConfigurationError(
                f"variation must be (n, n, n) symmetric matrices, got {s.shape}"
            )
        spread = sum(float(np.abs(np.linalg.eigvalsh(s[k])).max()) for k in range(n))
        if float(np.linalg.eigvalsh(m0).min()) <= spread:
            raise ConfigurationError(
                "M(q) = inertia + Σ cos(q_k) variation[k] must be positive definite for every q: "
                f"the smallest eigenvalue of inertia must exceed {spread:.3g} kg·m²"
            )
        if not 0.0 <= self.compensation <= 1.0:
            raise ConfigurationError(f"compensation must be in [0, 1], got {self.compensation}")
        self.inertia, self.variation, self._s = m0, s, s
        self.damping, self.friction = _vector(self.damping, n), _vector(self.friction, n)
        self.gain = _vector(self.gain, n)
        self.gravity, self.loads = tuple(self.gravity), tuple(self.loads)
        self._has_variation = bool(np.any(s))
        # the gravity terms as arrays: which joints each link's angle sums, weight, offset
        self._links = np.zeros((len(self.gravity), n))
        for i, g in enumerate(self.gravity):
            self._links[i, list(g.joints)] = 1.0
        self._weights = np.array([g.weight for g in self.gravity], dtype=np.float64)
        self._angles = np.array([g.angle for g in self.gravity], dtype=np.float64)

    def mass(self, q: Array) -> Array:
        """M(q) (kg·m², (n, n))."""
        if not self._has_variation:
            return self.inertia
        n = self.n
        return self.inertia + (np.cos(q) @ self._s.reshape(n, n * n)).reshape(n, n)

    def coriolis(self, q: Array, v: Array) -> Array:
        """C(q, q̇) q̇ (N·m): ``Σ_k (∂M/∂q_k q̇) q̇_k − ½ (q̇ᵀ ∂M/∂q_i q̇)_i`` with
        ``∂M/∂q_k = −sin(q_k) S_k``."""
        if not self._has_variation:
            return np.zeros(self.n)
        ds = -np.sin(q)
        sv = self._s @ v  # (k, i): (S_k q̇)_i
        return (ds * v) @ sv - 0.5 * ds * (sv @ v)

    def _gravity_angles(self, q: Array) -> Array:
        """The gravity terms' link angles from hanging down (rad)."""
        return self._links @ q + self._angles

    def gravity_torque(self, q: Array) -> Array:
        """−∇V(q), before compensation (N·m)."""
        if not self.gravity:
            return np.zeros(self.n)
        return -(self._weights * np.sin(self._gravity_angles(q))) @ self._links

    def potential(self, q: Array) -> float:
        """(1 − c)·V(q) (J): the gravity the compensation leaves."""
        if not self.gravity:
            return 0.0
        v = float(self._weights @ (1.0 - np.cos(self._gravity_angles(q))))
        return (1.0 - self.compensation) * v

    def energy(self) -> float:
        """½ q̇ᵀ M(q) q̇ + (1 − c)·V(q) (J)."""
        return 0.5 * float(self.v @ self.mass(self.q) @ self.v) + self.potential(self.q)

    def power(self, u: Array) -> float:
        """The rate of work (W) on the arm at the current state under the applied input ``u``:
        ``q̇ᵀ (g·u + d + loads − β q̇ − friction)``."""
        return float(self.v @ (self.gain * u + self._external(self.t, self.q, self.v)))

    def _external(self, t: float, q: Array, v: Array) -> Array:
        tau = np.zeros(self.n) + (self.disturbance(t) if self.disturbance is not None else 0.0)
        tau = tau + _loads(self.loads, t, q, v)
        return tau - self.damping * v - self.friction * np.tanh(v / self.friction_speed)

    def other_torque(self, t: float, q: Array, v: Array) -> Array:
        """Every torque but the input's (N·m): external − C q̇ − (1 − c)·∇V."""
        return (
            self._external(t, q, v)
            - self.coriolis(q, v)
            + (1.0 - self.compensation) * self.gravity_torque(q)
        )

    def _advance(self, ua: Array) -> None:
        tau = self.gain * ua + self.other_torque(self.t, self.q, self.v)
        acc = np.linalg.solve(self.mass(self.q), tau)
        self.v = self.v + self.dt * acc
        self.q = self.q + self.dt * self.v


def random_inertia_matrix(
    rng: np.random.Generator, diagonal: ArrayLike, max_correlation: float = 0.9
) -> Array:
    """A symmetric positive-definite inertia matrix (kg·m²) with the given diagonal and
    off-diagonal correlations ``M_ij / √(M_ii M_jj)`` drawn uniformly in ±``max_correlation``
    (real arms reach about 0.9: the Panda's joints 2 and 4 at a stretched pose 0.86), redrawn
    until the smallest eigenvalue of the correlation matrix is at least 0.05."""
    d = np.sqrt(np.asarray(diagonal, dtype=np.float64))
    n = d.size
    if not 0.0 <= max_correlation < 1.0:
        raise ConfigurationError(f"max_correlation must be in [0, 1), got {max_correlation}")
    for _ in range(1000):
        c = np.eye(n)
        iu = np.triu_indices(n, 1)
        c[iu] = rng.uniform(-max_correlation, max_correlation, len(iu[0]))
        c = np.triu(c) + np.triu(c, 1).T
        if float(np.linalg.eigvalsh(c).min()) >= 0.05:
            return c * np.outer(d, d)
    raise ConfigurationError(f"no positive-definite draw with max_correlation {max_correlation}")
