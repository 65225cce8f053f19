"""The joint-tracking task: references, time-varying safety bounds and named scenarios.

A task is a reference trajectory ``y_d(t)`` (rad) for each controlled joint and, optionally, an
upper bound ``w_d(t)`` (the paper's eq. 5: safe when ``w_d(t) - y(t) >= 0``) and a lower bound
``w_l(t)`` (safe when ``y(t) - w_l(t) >= 0``). Every function of time takes an array of times in
seconds and returns the values in rad; a plain number (or one number per joint) is a constant.

:func:`build_profile` samples a task once per iteration grid, validates it and returns a
:class:`TaskProfile` of read-only arrays, so the environment never evaluates user code while it
steps.
"""

from __future__ import annotations

import reprlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from panda_ilc_env.errors import InvalidTaskError, unknown_name_message
from safety_filter.constraints import Constraint, HalfSpace

__all__ = [
    "JOINT_LIMITS",
    "SCENARIOS",
    "START_QPOS",
    "Scenario",
    "TaskProfile",
    "TimeFunction",
    "build_profile",
    "get_scenario",
]

TimeFunction = Callable[[NDArray[np.float64]], object] | float | Sequence[float]
"""A function of time (s) returning rad, vectorised over numpy arrays, or a constant."""

START_QPOS: NDArray[np.float64] = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
"""Start pose of all 7 joints (rad): Franka's "ready" pose with joint 1 at 0 (paper: q(0) = 0)."""

JOINT_LIMITS: NDArray[np.float64] = np.array(
    [
        [-2.8973, 2.8973],
        [-1.7628, 1.7628],
        [-2.8973, 2.8973],
        [-3.0718, -0.0698],
        [-2.8973, 2.8973],
        [-0.0175, 3.7525],
        [-2.8973, 2.8973],
    ]
)
"""Franka Emika Panda joint ranges (rad), from the robot's datasheet."""

START_TOLERANCE = 1e-3
"""How far (rad) the reference at t = 0 may sit from the start pose (ILC's identical initial
condition: an error at t = 0 can never be learned away)."""


@dataclass(frozen=True)
class Scenario:
    """A named task: reference, bounds, duration (s) and the controlled joints (1-based)."""

    name: str
    reference: TimeFunction
    upper_bound: TimeFunction | None
    lower_bound: TimeFunction | None
    duration: float
    joints: tuple[int, ...]
    description: str = ""
    constraints: tuple[Constraint, ...] = ()
    """Task-space constraints on sites of the arm (:mod:`safety_filter.constraints`), kept by
    ``DHICBFSafetyFilter`` beside the joint bounds."""


@dataclass(frozen=True)
class TaskProfile:
    """One iteration's task sampled on the control grid ``t_k = k * dt``, ``k = 0 .. T``.

    All arrays are read-only with shape ``(T + 1, n_joints)`` (``time`` is ``(T + 1,)``).
    Missing bounds are ``+inf`` (upper) and ``-inf`` (lower).
    """

    name: str
    dt: float
    horizon: int
    joints: tuple[int, ...]
    time: NDArray[np.float64]
    reference: NDArray[np.float64]
    upper: NDArray[np.float64]
    lower: NDArray[np.float64]
    conflict: NDArray[np.bool_] = field(repr=False)
    """True where the reference itself is outside the bounds (the paper's "conflict")."""
    constraints: tuple[Constraint, ...] = ()
    """The scenario's task-space constraints (:attr:`Scenario.constraints`)."""

    @property
    def n_joints(self) -> int:
        """Number of controlled joints."""
        return len(self.joints)

    def __setstate__(self, state: dict[str, object]) -> None:
        # Unpickled arrays come back writeable; the profile is read-only by contract.
        for value in state.values():
            if isinstance(value, np.ndarray):
                value.flags.writeable = False
        self.__dict__.update(state)

    @property
    def has_upper(self) -> NDArray[np.bool_]:
        """Per joint: whether an upper bound is given anywhere."""
        return np.asarray(np.isfinite(self.upper).any(axis=0))

    @property
    def has_lower(self) -> NDArray[np.bool_]:
        """Per joint: whether a lower bound is given anywhere."""
        return np.asarray(np.isfinite(self.lower).any(axis=0))

    def conflict_windows(self) -> list[tuple[float, float]]:
        """Time intervals (s) in which any joint's reference is outside its bounds."""
        mask = self.conflict.any(axis=1).astype(np.int8)
        edges = np.flatnonzero(np.diff(np.concatenate(([0], mask, [0]))))
        return [
            (float(self.time[a]), float(self.time[b - 1]))
            for a, b in zip(edges[::2], edges[1::2], strict=True)
        ]


def _is_text(raw: object) -> bool:
    """Whether ``raw`` is a string or holds one (numpy would parse it as a number)."""
    if isinstance(raw, str | bytes):
        return True
    try:
        arr = np.asarray(raw)
    except (TypeError, ValueError):  # ragged: the conversion below reports it
        return False
    if arr.dtype.kind in "US":
        return True
    return arr.dtype.kind == "O" and any(isinstance(x, str | bytes) for x in arr.flat)


def _evaluate(
    fn: TimeFunction | None, t: NDArray[np.float64], n_joints: int, what: str, fill: float
) -> NDArray[np.float64]:
    """Sample ``fn`` on ``t`` and return a float64 array of shape ``(len(t), n_joints)``."""
    if fn is None:
        return np.full((t.size, n_joints), fill)
    if callable(fn):
        try:
            raw = fn(t.copy())
        except Exception as exc:  # user code: report which function failed and how
            raise InvalidTaskError(
                f"{what}: calling it on an array of {t.size} times (s) raised "
                f"{type(exc).__name__}: {exc}. Functions of time must be vectorised over numpy "
                "arrays (e.g. use np.sin, not math.sin)."
            ) from exc
    else:
        raw = fn
    # numpy turns "0.3" into 0.3 without a word: a string here is a mistake (a value read from a
    # config file or a command line and never converted), so it is refused, not parsed.
    if _is_text(raw):
        raise InvalidTaskError(
            f"{what}: got {reprlib.repr(raw)}; give a number (rad), one number per joint, an "
            "array over time, or a function of time (s) returning those, not text"
        )
    try:
        values = np.asarray(raw, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidTaskError(f"{what}: values are not numbers ({exc})") from exc
    shape = values.shape
    if values.ndim == 0:
        values = np.full((t.size, n_joints), float(values))
    elif values.ndim == 1 and values.size == t.size:  # t.size >= 11 > 7 >= n_joints: unambiguous
        values = np.repeat(values[:, None], n_joints, axis=1)
    elif values.ndim == 1 and values.size == n_joints:
        values = np.broadcast_to(values, (t.size, n_joints)).copy()
    elif values.shape == (t.size, n_joints):
        values = values.copy()
    else:
        raise InvalidTaskError(
            f"{what}: got shape {shape}; expected a scalar, ({n_joints},) (one constant per "
            f"joint), ({t.size},) (one value per time sample) or ({t.size}, {n_joints})."
        )
    if np.isnan(values).any():
        raise InvalidTaskError(f"{what}: contains NaN values")
    if fill == 0.0 and not np.isfinite(values).all():
        raise InvalidTaskError(f"{what}: contains inf values")
    return values


def build_profile(
    *,
    name: str,
    reference: TimeFunction,
    upper_bound: TimeFunction | None,
    lower_bound: TimeFunction | None,
    duration: float,
    joints: Sequence[int],
    dt: float,
    start_position: NDArray[np.float64],
    constraints: Sequence[Constraint] = (),
) -> TaskProfile:
    """Sample and validate a task on the grid ``k * dt`` for ``k = 0 .. round(duration / dt)``.

    Args:
        name: label stored in the profile.
        reference: ``y_d(t)`` in rad.
        upper_bound: ``w_d(t)`` in rad, or None (no upper bound).
        lower_bound: ``w_l(t)`` in rad, or None (no lower bound).
        duration: iteration length in s (at least 10 control steps).
        joints: controlled joints, 1-based.
        dt: control period in s.
        start_position: start position of the controlled joints in rad, shape ``(n_joints,)``.
        constraints: task-space constraints carried with the task (checked by the filter).

    Raises:
        InvalidTaskError: non-finite values, wrong shapes, ``lower > upper``, a reference that does
            not start at the start pose, or a start pose outside the safe set.
    """
    if not np.isfinite(duration) or duration <= 0:
        raise InvalidTaskError(f"duration must be a positive number of seconds, got {duration!r}")
    horizon = round(duration / dt)
    if horizon < 10:
        raise InvalidTaskError(
            f"duration={duration} s gives {horizon} control steps of {dt} s; at least 10 are needed"
        )
    if abs(horizon * dt - duration) > 1e-9 * max(1.0, duration):
        raise InvalidTaskError(f"duration={duration} s is not a whole number of {dt} s steps")
    nj = len(joints)
    t = np.arange(horizon + 1, dtype=np.float64) * dt
    ref = _evaluate(reference, t, nj, "reference", 0.0)
    up = _evaluate(upper_bound, t, nj, "upper_bound", np.inf)
    low = _evaluate(lower_bound, t, nj, "lower_bound", -np.inf)
    if np.isneginf(up).any():
        raise InvalidTaskError("upper_bound: contains -inf values")
    if np.isposinf(low).any():
        raise InvalidTaskError("lower_bound: contains +inf values")
    limits = JOINT_LIMITS[np.asarray(joints) - 1]
    outside = (ref < limits[:, 0]) | (ref > limits[:, 1])
    if outside.any():
        k, j = np.argwhere(outside)[0]
        raise InvalidTaskError(
            f"reference: joint{joints[j]} at t={t[k]:.3f} s is {ref[k, j]:.4f} rad, outside the "
            f"joint range [{limits[j, 0]}, {limits[j, 1]}] rad"
        )
    crossed = low > up
    if crossed.any():
        k, j = np.argwhere(crossed)[0]
        raise InvalidTaskError(
            f"lower_bound > upper_bound for joint{joints[j]} at t={t[k]:.3f} s "
            f"({low[k, j]:.4f} > {up[k, j]:.4f} rad): the safe set is empty"
        )
    start = np.asarray(start_position, dtype=np.float64)
    gap = np.abs(ref[0] - start)
    if (gap > START_TOLERANCE).any():
        j = int(np.argmax(gap))
        raise InvalidTaskError(
            f"reference: joint{joints[j]} starts at {ref[0, j]:.4f} rad but every iteration starts "
            f"at {start[j]:.4f} rad (identical initial condition); make y_d(0) equal the start "
            f"pose within {START_TOLERANCE} rad or change initial_qpos"
        )
    if (start > up[0]).any() or (start < low[0]).any():
        j = int(np.argmax((start > up[0]) | (start < low[0])))
        raise InvalidTaskError(
            f"the start position of joint{joints[j]} ({start[j]:.4f} rad) is outside the safe set "
            f"[{low[0, j]:.4f}, {up[0, j]:.4f}] rad at t=0"
        )
    conflict = (ref > up) | (ref < low)
    arrays = [t, ref, up, low, conflict]
    for a in arrays:
        a.flags.writeable = False
    return TaskProfile(
        name=name,
        dt=dt,
        horizon=horizon,
        joints=tuple(int(j) for j in joints),
        time=t,
        reference=ref,
        upper=up,
        lower=low,
        conflict=conflict,
        constraints=tuple(constraints),
    )


# --------------------------------------------------------------------------------------------
# Named scenarios. Module-level functions (not lambdas) so that environments pickle.
# The default reference 0.25 (1 - cos(2 pi t / 10)) rad peaks at 0.5 rad with at most
# 0.157 rad/s and 0.099 rad/s^2: about 0.062 N·m of inertial torque on joint 1 (0.63 kg·m²
# with armature, measured with mj_fullM at the start pose) plus at most 0.016 N·m of damping and
# 0.05 N·m of friction, i.e. <= 0.13 N·m, well inside the paper's 0.7 N·m (0.19 N·m even with
# the 1.27 kg·m²). A PD tracker needs 0.127 N·m (tests/test_env_physics.py).
# --------------------------------------------------------------------------------------------

_OMEGA = 2.0 * np.pi / 10.0


def paper_reference(t: NDArray[np.float64]) -> NDArray[np.float64]:
    """0.25 (1 - cos(2 pi t / 10 s)) rad: rest to 0.5 rad and back in 10 s."""
    return 0.25 * (1.0 - np.cos(_OMEGA * t))


def paper_upper_bound(t: NDArray[np.float64]) -> NDArray[np.float64]:
    """0.44 - 0.02 cos(2 pi t / 10 s) rad: a slowly moving bound the reference crosses."""
    return 0.44 - 0.02 * np.cos(_OMEGA * t)


def moving_upper_bound(t: NDArray[np.float64]) -> NDArray[np.float64]:
    """0.38 + 0.04 sin(2 pi t / 2.5 s) rad: a bound that oscillates during the conflict."""
    return 0.38 + 0.04 * np.sin(2.0 * np.pi * t / 2.5)


def start_conflict_upper_bound(t: NDArray[np.float64]) -> NDArray[np.float64]:
    """0.001 + 0.1 (1 - cos(2 pi t / 10 s)) rad: 1 mrad above the start, below y_d from 0.18 s."""
    return 0.001 + 0.1 * (1.0 - np.cos(_OMEGA * t))


def two_sided_reference(t: NDArray[np.float64]) -> NDArray[np.float64]:
    """0.3 sin(w t) (1 - cos(w t)) rad with w = 2 pi / 10 s: swings to about +-0.39 rad."""
    return 0.3 * np.sin(_OMEGA * t) * (1.0 - np.cos(_OMEGA * t))


def no_conflict_upper_bound(t: NDArray[np.float64]) -> NDArray[np.float64]:
    """A constant 0.6 rad bound the default reference never reaches."""
    return np.full_like(t, 0.6)


def _pose_offsets(
    joints: Sequence[int], amplitudes: Sequence[float]
) -> Callable[[NDArray[np.float64]], NDArray[np.float64]]:
    return _PoseReference(tuple(joints), tuple(amplitudes))


@dataclass(frozen=True)
class _PoseReference:
    """Start pose plus a (1 - cos) excursion per joint; a picklable callable."""

    joints: tuple[int, ...]
    amplitudes: tuple[float, ...]

    def __call__(self, t: NDArray[np.float64]) -> NDArray[np.float64]:
        base = START_QPOS[np.asarray(self.joints) - 1]
        shape = 0.5 * (1.0 - np.cos(_OMEGA * np.asarray(t)))[:, None]
        return base + np.asarray(self.amplitudes) * shape


@dataclass(frozen=True)
class _PoseBound:
    """Start pose plus a constant offset per joint (rad); a picklable callable."""

    joints: tuple[int, ...]
    offsets: tuple[float, ...]

    def __call__(self, t: NDArray[np.float64]) -> NDArray[np.float64]:
        base = START_QPOS[np.asarray(self.joints) - 1] + np.asarray(self.offsets)
        return np.broadcast_to(base, (np.asarray(t).size, len(self.joints))).copy()


_MULTI = (1, 4)
_SEVEN = (1, 2, 3, 4, 5, 6, 7)
_SEVEN_SWING = (0.5, 0.15, 0.3, 0.3, 0.4, 0.3, 0.5)
"""The seven-joint swing (rad): its tool path (tcp) runs from (0.307, 0, 0.487) m at rest to
(0.230, 0.373, 0.612) m at t = 5 s and back."""
_SEVEN_WIDE_UP = _PoseBound(_SEVEN, tuple(a + 0.1 for a in _SEVEN_SWING))
_SEVEN_WIDE_LOW = _PoseBound(_SEVEN, (-0.05,) * 7)

SCENARIOS: dict[str, Scenario] = {
    s.name: s
    for s in [
        Scenario(
            name="paper",
            reference=paper_reference,
            upper_bound=paper_upper_bound,
            lower_bound=None,
            duration=10.0,
            joints=(1,),
            description="Paper-like default (Fig. 3a): joint 1 tracks a 0.5 rad swing; a slowly "
            "moving upper bound cuts it off between about 4.0 s and 6.0 s.",
        ),
        Scenario(
            name="moving_boundary",
            reference=paper_reference,
            upper_bound=moving_upper_bound,
            lower_bound=None,
            duration=10.0,
            joints=(1,),
            description="The bound oscillates (0.04 rad, 2.5 s period) as it cuts the reference.",
        ),
        Scenario(
            name="conflict_at_start",
            reference=paper_reference,
            upper_bound=start_conflict_upper_bound,
            lower_bound=None,
            duration=10.0,
            joints=(1,),
            description="The bound starts 1 mrad above the start pose and is below the reference "
            "from 0.18 s to 9.8 s.",
        ),
        Scenario(
            name="two_sided",
            reference=two_sided_reference,
            upper_bound=0.3,
            lower_bound=-0.3,
            duration=10.0,
            joints=(1,),
            description="The reference swings to about +-0.39 rad; bounds at +-0.3 rad clip both.",
        ),
        Scenario(
            name="no_conflict",
            reference=paper_reference,
            upper_bound=no_conflict_upper_bound,
            lower_bound=None,
            duration=10.0,
            joints=(1,),
            description="The default reference under a bound it never reaches: pure tracking.",
        ),
        Scenario(
            name="multi_joint",
            reference=_pose_offsets(_MULTI, (0.5, 0.4)),
            upper_bound=_PoseBound(_MULTI, (0.42, 0.3)),
            lower_bound=_PoseBound(_MULTI, (-0.05, -0.05)),
            duration=10.0,
            joints=_MULTI,
            description="Joints 1 and 4 each swing up and back; an upper bound cuts both swings, "
            "a lower bound sits 0.05 rad below the start.",
        ),
        Scenario(
            name="seven_joints",
            reference=_pose_offsets(_SEVEN, _SEVEN_SWING),
            upper_bound=_PoseBound(_SEVEN, (0.42, 0.12, 0.25, 0.25, 0.33, 0.25, 0.42)),
            lower_bound=_PoseBound(_SEVEN, (-0.05,) * 7),
            duration=10.0,
            joints=_SEVEN,
            description="All seven joints under torque control, each with an upper bound that cuts "
            "its swing and a lower bound 0.05 rad below the start.",
        ),
        Scenario(
            name="wall",
            reference=_pose_offsets(_SEVEN, _SEVEN_SWING),
            upper_bound=_SEVEN_WIDE_UP,
            lower_bound=_SEVEN_WIDE_LOW,
            duration=10.0,
            joints=_SEVEN,
            description="The seven-joint swing with a wall at y = 0.25 m: the tool's path "
            "passes it by up to 0.12 m from about 3.0 s to 7.0 s; the joint bounds (0.1 rad "
            "beyond the swing, 0.05 rad below the start) do not cut the reference.",
            constraints=(HalfSpace(normal=(0.0, 1.0, 0.0), offset=0.25, site="tcp"),),
        ),
        Scenario(
            name="shelf",
            reference=_pose_offsets(_SEVEN, _SEVEN_SWING),
            upper_bound=_SEVEN_WIDE_UP,
            lower_bound=_SEVEN_WIDE_LOW,
            duration=10.0,
            joints=_SEVEN,
            description="The seven-joint swing under a shelf board at z = 0.56 m: the tool's "
            "path rises past it by up to 0.05 m from about 2.8 s to 7.2 s; joint bounds as in "
            '"wall".',
            constraints=(HalfSpace(normal=(0.0, 0.0, 1.0), offset=0.56, site="tcp"),),
        ),
    ]
}
"""The library of named scenarios; ``gym.make("PandaILC-v0", scenario=name)``."""


def get_scenario(name: str) -> Scenario:
    """Return the named scenario, or raise :class:`InvalidTaskError` listing the valid names."""
    try:
        return SCENARIOS[name]
    except KeyError:
        raise InvalidTaskError(unknown_name_message("scenario", name, sorted(SCENARIOS))) from None
