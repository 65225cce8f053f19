"""Wrappers for PandaILC-v0: a lower decision rate, [-1, 1] actions, error features (RL-facing),
and a step timer (benchmarks).

The plant runs at 1 kHz (one env step = 1 ms). An RL agent that decides every millisecond sees
10,000 decisions per iteration and a credit-assignment horizon it cannot learn in minutes on a CPU.
:class:`DecisionRate` makes one agent decision hold for ``repeat`` plant steps; anything that acts
per plant step (the safety filter) sits *underneath* it and still runs at 1 kHz::

    env = TrackingFeatures(NormalizedAction(DecisionRate(DHICBFSafetyFilter(base), repeat=20)))

Every transformation is also available as a plain function of one observation or action
(:class:`FeatureMap`, :func:`action_to_torque`), so that an agent running directly on the 1 kHz
env (``agents.SB3Agent``) reproduces exactly what the policy saw and did during training.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, Literal, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from panda_ilc_env.errors import InvalidOptionError
from panda_ilc_env.stage import SpanTerms

__all__ = [
    "FEATURE_SCALES",
    "LOG_ERROR_SCALE",
    "REWARDS",
    "BoundFunction",
    "CosineReference",
    "DecisionRate",
    "DecisionTotals",
    "FeatureMap",
    "NormalizedAction",
    "RewardName",
    "SafetyGymnasiumStep",
    "StepTimer",
    "TaskSampler",
    "TrackingFeatures",
    "TrackingReward",
    "action_to_torque",
    "random_task",
]

FEATURE_SCALES: Mapping[str, float] = {
    "error": 0.05,  # rad: a few times the error of a crude tracker
    "velocity": 0.2,  # rad/s: the default reference peaks at 0.157 rad/s
    "margin": 0.1,  # rad: bound margins are clipped to +-0.5 rad before scaling
}
"""Fixed divisors that bring each feature group to order one (units in the comments)."""

_MARGIN_CLIP = 0.5


class DecisionRate(gym.Wrapper[Any, Any, Any, Any]):
    """Hold each action for ``repeat`` plant steps and return the summed reward.

    One wrapper step runs up to ``repeat`` steps of the inner env with the same action and stops
    early when the inner episode ends (the env truncates at t = T, so the last decision of an
    iteration may be shorter when ``T % repeat != 0``).

    ``info`` is the last inner step's info (``episode_metrics`` included) with these fields
    aggregated over the held steps: ``reward_tracking`` and ``reward_effort`` (sums), ``cost``
    (number of violating samples), ``violation`` (max, rad), and ``plant_steps`` (how many inner
    steps ran).

    Args:
        env: the 1 kHz env, possibly wrapped by a per-step safety filter.
        repeat: plant steps per decision (>= 1); 20 means 50 Hz decisions at dt = 1 ms.
    """

    def __init__(self, env: gym.Env[Any, Any], repeat: int = 20) -> None:
        if isinstance(repeat, bool) or not isinstance(repeat, int | np.integer) or repeat < 1:
            raise InvalidOptionError(
                f"repeat must be an integer >= 1 (plant steps), got {repeat!r}"
            )
        super().__init__(env)
        self.repeat = int(repeat)

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """Apply ``action`` for up to ``repeat`` plant steps (each 1 ms)."""
        held = np.array(action, copy=True)  # inner wrappers must not see a mutated action
        return self.hold(held, DecisionTotals())

    def hold(
        self, held: Any, totals: DecisionTotals, obs: Any = None, info: dict[str, Any] | None = None
    ) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """Step the inner env with ``held`` until ``repeat`` steps are in ``totals`` (or the
        episode ends); the decision's result. ``obs``, ``info``: of the last step already in
        ``totals`` (returned as they are if no step is left)."""
        terminated = truncated = False
        info = info if info is not None else {}
        while totals.steps < self.repeat:
            obs, reward, terminated, truncated, info = self.env.step(held)
            totals.add(reward, info)
            if terminated or truncated:
                break
        return obs, totals.total, terminated, truncated, totals.info(info)


class DecisionTotals:
    """What :class:`DecisionRate` adds up over the held plant steps of one decision: the
    reward, its tracking and effort terms and the cost (sums), the largest violation (rad)
    and the number of steps."""

    def __init__(self) -> None:
        self.total = 0.0
        self.r_track = 0.0
        self.r_effort = 0.0
        self.cost = 0.0
        self.violation = 0.0
        self.steps = 0

    def add(self, reward: SupportsFloat, info: Mapping[str, Any]) -> None:
        """One plant step's reward and ``info``."""
        self.steps += 1
        self.total += float(reward)
        self.r_track += float(info.get("reward_tracking", 0.0))
        self.r_effort += float(info.get("reward_effort", 0.0))
        self.cost += float(info.get("cost", 0.0))
        self.violation = max(self.violation, float(info.get("violation", 0.0)))

    def add_span(self, rewards: NDArray[np.float64], terms: SpanTerms) -> None:
        """Several plant steps at once (their rewards and :class:`~panda_ilc_env.stage.SpanTerms`),
        adding in step order as :meth:`add` does one step at a time (the same sums)."""
        m = rewards.shape[0]
        if m == 0:
            return
        rows = np.empty((4, m + 1))
        rows[:, 0] = (self.total, self.r_track, self.r_effort, self.cost)
        rows[0, 1:], rows[1, 1:], rows[2, 1:], rows[3, 1:] = (
            rewards, terms.reward_tracking, terms.reward_effort, terms.cost
        )  # fmt: skip
        self.total, self.r_track, self.r_effort, self.cost = np.cumsum(rows, axis=1)[:, -1].tolist()
        self.violation = max(self.violation, float(np.max(terms.violation)))
        self.steps += m

    def info(self, last: Mapping[str, Any]) -> dict[str, Any]:
        """The decision's ``info``: the last step's, with the aggregates."""
        info = dict(last)
        info.update(
            reward_tracking=self.r_track,
            reward_effort=self.r_effort,
            cost=self.cost,
            violation=self.violation,
            plant_steps=self.steps,
        )
        return info


def action_to_torque(
    action: NDArray[np.floating[Any]],
    low: NDArray[np.floating[Any]],
    high: NDArray[np.floating[Any]],
) -> NDArray[np.float64]:
    """Map a normalised action in [-1, 1] (clipped) affinely onto torques in ``[low, high]`` N·m."""
    a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
    lo = np.asarray(low, dtype=np.float64)
    hi = np.asarray(high, dtype=np.float64)
    return lo + 0.5 * (a + 1.0) * (hi - lo)


class NormalizedAction(gym.ActionWrapper[Any, Any, Any]):
    """Actions in [-1, 1] per joint, mapped onto the inner env's torque box (N·m).

    Equivalent to ``gymnasium.wrappers.RescaleAction(env, -1, 1)`` but with the mapping exposed
    as :func:`action_to_torque`, so an agent can apply the identical arithmetic outside the
    wrapper chain.
    """

    def __init__(self, env: gym.Env[Any, Any]) -> None:
        super().__init__(env)
        box = env.action_space
        if not isinstance(box, spaces.Box):
            raise TypeError(f"NormalizedAction needs a Box action space, got {type(box).__name__}")
        self.torque_low = np.asarray(box.low, dtype=np.float64).copy()
        self.torque_high = np.asarray(box.high, dtype=np.float64).copy()
        self.action_space = spaces.Box(-1.0, 1.0, shape=box.shape, dtype=np.float32)

    def action(self, action: Any) -> NDArray[np.float64]:
        """Torque (N·m) for a normalised action."""
        return action_to_torque(action, self.torque_low, self.torque_high)


class FeatureMap:
    """Turn one flat PandaILC observation into tracking-error features for a policy network.

    The raw observation holds positions (rad) next to references (rad), so the tracking error,
    which is what a tracker needs, is a small difference of two large numbers. This map feeds the
    network, per controlled joint and scaled by :data:`FEATURE_SCALES`:

    * ``error`` y_d(k) - y(k) and ``error_preview`` y_d(k+p) - y(k) (rad / 0.05),
    * ``qd`` (rad/s / 0.2) and the reference's slope over the first preview (rad/s / 0.2),
    * bound margins ``upper - y`` and ``y - lower`` now and at the previews (rad, clipped to
      +-0.5 rad since an absent bound reads as the joint's range limit, then / 0.1),
    * ``phase`` k/T, and, with ``memory`` (default), the iteration memory: ``prev_input`` /
      u_max, ``prev_error`` and its previews (rad / 0.05).

    A policy trained on first iterations only (one iteration per task) sees constant memory
    inputs, which leave its training distribution on later iterations of a trial:
    ``memory=False`` drops them, so the policy acts the same in every iteration.

    Args:
        layout: ``env.unwrapped.observation_layout``.
        n_joints: number of controlled joints.
        torque_limit: |u| bound per joint (N·m).
        preview_steps: ``env.unwrapped.preview_steps`` (steps ahead of each preview).
        dt: control period (s).
        memory: include the iteration-memory features.
    """

    def __init__(
        self,
        layout: Mapping[str, slice],
        n_joints: int,
        torque_limit: NDArray[np.floating[Any]] | float,
        preview_steps: tuple[int, ...],
        dt: float,
        memory: bool = True,
    ) -> None:
        self.layout = {k: slice(v.start, v.stop) for k, v in layout.items()}
        self.n = int(n_joints)
        self.torque_limit = np.broadcast_to(
            np.asarray(torque_limit, dtype=np.float64), (self.n,)
        ).copy()
        self.preview_steps = tuple(int(p) for p in preview_steps)
        self.dt = float(dt)
        self.memory = bool(memory)
        n, p = self.n, len(self.preview_steps)
        # error, error_preview, qd, ref slope, up/low margin, up/low preview margins, phase,
        # prev_input, prev_error, prev_error_preview
        self.size = n + p * n + n + n + 2 * n + 2 * p * n + 1
        if self.memory:
            self.size += n + n + p * n

    @classmethod
    def from_env(cls, env: gym.Env[Any, Any], memory: bool = True) -> FeatureMap:
        """The feature map of a (possibly wrapped) PandaILC env."""
        u: Any = env.unwrapped
        return cls(
            u.observation_layout, u.n_joints, u.torque_limit, tuple(u.preview_steps), u.dt, memory
        )

    def __call__(self, obs: NDArray[np.floating[Any]]) -> NDArray[np.float32]:
        """Features (float32, shape ``(size,)``) of one observation, or ``(N, size)`` of N
        stacked ones (``obs`` of shape ``(N, m)``: a vector env's, in one call)."""
        o = np.asarray(obs, dtype=np.float64)
        lay, n = self.layout, self.n
        q = o[..., lay["q"]]
        # previews are joint-major per preview step
        qp = np.tile(q, (1,) * (q.ndim - 1) + (len(self.preview_steps),))
        ref = o[..., lay["reference"]]
        ref_prev = o[..., lay["reference_preview"]]
        s_e, s_v, s_m = (
            FEATURE_SCALES["error"],
            FEATURE_SCALES["velocity"],
            FEATURE_SCALES["margin"],
        )
        slope = (ref_prev[..., :n] - ref) / (self.preview_steps[0] * self.dt)
        clip = _MARGIN_CLIP
        parts = [
            (ref - q) / s_e,
            (ref_prev - qp) / s_e,
            o[..., lay["qd"]] / s_v,
            slope / s_v,
            np.clip(o[..., lay["upper"]] - q, -clip, clip) / s_m,
            np.clip(q - o[..., lay["lower"]], -clip, clip) / s_m,
            np.clip(o[..., lay["upper_preview"]] - qp, -clip, clip) / s_m,
            np.clip(qp - o[..., lay["lower_preview"]], -clip, clip) / s_m,
            o[..., lay["phase"]],
        ]
        if self.memory:
            parts += [
                o[..., lay["prev_input"]] / self.torque_limit,
                o[..., lay["prev_error"]] / s_e,
                o[..., lay["prev_error_preview"]] / s_e,
            ]
        return np.concatenate(parts, axis=-1).astype(np.float32)


class TrackingFeatures(gym.ObservationWrapper[Any, Any, Any]):
    """Replace the raw observation by :class:`FeatureMap` features (float32 Box, unbounded).

    ``memory`` is :class:`FeatureMap`'s (include the iteration-memory features)."""

    def __init__(self, env: gym.Env[Any, Any], memory: bool = True) -> None:
        super().__init__(env)
        self.feature_map = FeatureMap.from_env(env, memory)
        size = self.feature_map.size
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(size,), dtype=np.float32)

    def observation(self, observation: Any) -> NDArray[np.float32]:
        """Features of the inner observation."""
        return self.feature_map(observation)


# --------------------------------------------------------------------------- reward
RewardName = Literal["env", "log_error"]
REWARDS: tuple[RewardName, ...] = ("env", "log_error")
"""Rewards an RL policy can be trained on: the env's own, or :class:`TrackingReward`'s."""

LOG_ERROR_SCALE = 1e-4
"""e_0 (rad) of the log-error reward: errors well below it cost almost nothing."""


class TrackingReward(gym.Wrapper[Any, Any, Any, Any]):
    """Replace the env's reward by ``-log(1 + ||y_d(k+1) - y(k+1)||² / e_0²)`` per plant step.

    The env's quadratic reward spans seven decades between a 0.5 rad miss and a 1e-4 rad
    tracker, so once a policy tracks to a few mrad its return barely moves. The log keeps
    equal reward steps per decade of error. The error comes from the env's own
    ``info["reward_tracking"] = -tracking_weight ||e||²``; the env's reward stays in
    ``info["reward_env"]``. Sits at the plant rate, under :class:`DecisionRate`.

    Args:
        env: the 1 kHz env (possibly filtered or with a residual law on top).
        scale: e_0 in rad (default :data:`LOG_ERROR_SCALE`).
    """

    def __init__(self, env: gym.Env[Any, Any], scale: float = LOG_ERROR_SCALE) -> None:
        if not (math.isfinite(scale) and scale > 0):
            raise InvalidOptionError(f"scale must be a positive error in rad, got {scale!r}")
        w = float(env.unwrapped.tracking_weight)  # type: ignore[attr-defined]
        if w <= 0:
            raise InvalidOptionError(
                "TrackingReward reads the error from the env's tracking reward: "
                f"tracking_weight must be > 0, got {w}"
            )
        super().__init__(env)
        self.scale = float(scale)

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """One plant step with the log-error reward."""
        obs, reward, terminated, truncated, info = self.env.step(action)
        info = dict(info)
        return obs, self.rewrite(reward, info), terminated, truncated, info

    def rewrite(self, reward: SupportsFloat, info: dict[str, Any]) -> float:
        """The log-error reward of a plant step from the env's ``reward`` and ``info`` (its
        ``reward_tracking``); puts the env's reward in ``info["reward_env"]``."""
        self.annotate(reward, info)
        w = float(self.env.unwrapped.tracking_weight)  # type: ignore[attr-defined]
        return _log_error(float(info.get("reward_tracking", 0.0)), w, self.scale**2)

    def annotate(self, reward: SupportsFloat, info: dict[str, Any]) -> None:
        """Put the env's reward of a plant step in its ``info["reward_env"]``."""
        info["reward_env"] = float(reward)

    def rewards(self, reward_tracking: NDArray[np.float64]) -> NDArray[np.float64]:
        """The log-error rewards of several plant steps from the env's tracking terms (the
        same numbers as :meth:`rewrite` one step at a time)."""
        w, s2 = float(self.env.unwrapped.tracking_weight), self.scale**2  # type: ignore[attr-defined]
        one = np.frompyfunc(lambda r: _log_error(r, w, s2), 1, 1)
        return np.asarray(one(reward_tracking), dtype=np.float64)


def _log_error(reward_tracking: float, tracking_weight: float, scale2: float) -> float:
    """``-log(1 + e²/e_0²)`` from the env's tracking term ``-w e²`` (e_0² = ``scale2``)."""
    return -math.log1p(max(0.0, -reward_tracking / tracking_weight) / scale2)


# --------------------------------------------------------------------------- task distribution
@dataclass(frozen=True)
class CosineReference:
    """``y_d(t) = Σ_j c_j (1 - cos(2 π j t / period))`` (rad): starts and ends at rest at 0.

    Attributes:
        coefficients: ``c_j`` in rad for harmonics j = 1, 2, ...
        period: s (the iteration length for a reference that returns to the start).
    """

    coefficients: tuple[float, ...]
    period: float

    def __call__(self, t: NDArray[np.float64]) -> NDArray[np.float64]:
        """Reference (rad) at times ``t`` (s)."""
        w = 2.0 * np.pi / self.period
        y = np.zeros_like(np.asarray(t, dtype=np.float64))
        for j, c in enumerate(self.coefficients, start=1):
            y = y + c * (1.0 - np.cos(j * w * t))
        return y


@dataclass(frozen=True)
class BoundFunction:
    """``level + amplitude · sin(2 π t / period + phase)`` (rad, t in s): a bound that may move."""

    level: float
    amplitude: float = 0.0
    period: float = 10.0
    phase: float = 0.0

    def __call__(self, t: NDArray[np.float64]) -> NDArray[np.float64]:
        """Bound (rad) at times ``t`` (s)."""
        tt = np.asarray(t, dtype=np.float64)
        return self.level + self.amplitude * np.sin(2.0 * np.pi * tt / self.period + self.phase)


_RANDOM_PEAK = (0.15, 0.5)  # rad: peak |y_d|
_RANDOM_MAX_SPEED = 0.3  # rad/s
_RANDOM_MAX_ACCEL = 0.15  # rad/s²: under a third of what 0.7 N·m gives joint 1


def random_task(rng: np.random.Generator, duration: float = 10.0) -> dict[str, Any]:
    """Keyword arguments of ``PandaILCEnv`` for a random smooth single-joint task.

    The reference is a :class:`CosineReference` of 1-3 harmonics over ``duration`` (rest at 0
    at both ends), peak |y_d| uniform in [0.15, 0.5] rad, scaled down if needed to at most
    0.3 rad/s and 0.15 rad/s². Each side the reference reaches (beyond 0.05 rad) gets, with
    probability 0.75, a bound at 70-95 % of the peak on that side, constant or moving by up to
    0.03 rad, so that the reference crosses it; otherwise that side has no bound.
    """
    if not (math.isfinite(duration) and duration > 0):
        raise InvalidOptionError(f"duration must be positive seconds, got {duration!r}")
    m = int(rng.integers(1, 4))
    c = rng.normal(size=m) / np.arange(1, m + 1)
    ref = CosineReference(tuple(float(x) for x in c), float(duration))
    t = np.linspace(0.0, duration, 2001)
    y = ref(t)
    peak = float(np.abs(y).max())
    if peak < 1e-9:  # pragma: no cover - a zero draw of every coefficient
        c, peak = np.array([1.0]), float(np.abs(ref(t)).max() or 1.0)
    scale = rng.uniform(*_RANDOM_PEAK) / peak
    v = np.gradient(y, t)
    a = np.gradient(v, t)
    scale = min(
        scale,
        _RANDOM_MAX_SPEED / max(float(np.abs(v).max()), 1e-12),
        _RANDOM_MAX_ACCEL / max(float(np.abs(a).max()), 1e-12),
    )
    ref = CosineReference(tuple(float(x * scale) for x in c), float(duration))
    y = ref(t)
    out: dict[str, Any] = {"reference": ref, "duration": float(duration), "no_upper_bound": True,
                           "no_lower_bound": True}  # fmt: skip
    for side, extreme in (("upper", float(y.max())), ("lower", float(y.min()))):
        if abs(extreme) < 0.05 or rng.random() >= 0.75:
            continue
        level = rng.uniform(0.7, 0.95) * extreme
        # Below the peak at every time (the reference crosses it) and away from the start pose.
        room = min(0.03, 0.5 * (abs(extreme) - abs(level)), 0.5 * abs(level))
        amp = float(rng.uniform(0.0, room)) if rng.random() < 0.5 else 0.0
        bound = BoundFunction(
            float(level), amp, float(rng.uniform(2.0, 10.0)), float(rng.uniform(0, 2 * np.pi))
        )
        out[f"{side}_bound"] = bound
        out[f"no_{side}_bound"] = False
    return out


class TaskSampler(gym.Wrapper[Any, Any, Any, Any]):
    """Train on a distribution of tasks: a fresh env every ``iterations_per_task`` iterations.

    ``make_env(rng)`` returns a new (possibly filtered) 1 kHz env for a task drawn with ``rng``;
    all draws must share the observation and action layout (single-joint tasks of one length
    do). A seeded ``reset`` re-seeds the draws; every unseeded ``reset`` after
    ``iterations_per_task`` finished iterations swaps in a new env and starts its first trial
    (seeded from the same stream), otherwise it starts the next iteration of the current trial.
    Wrappers above see the current env through ``self.env`` / ``unwrapped``.

    Args:
        make_env: factory of one task's env from a numpy Generator.
        iterations_per_task: ILC iterations per drawn task (>= 1).
        seed: seed of the draws until the first seeded reset.
    """

    def __init__(
        self,
        make_env: Callable[[np.random.Generator], gym.Env[Any, Any]],
        iterations_per_task: int = 1,
        seed: int = 0,
    ) -> None:
        if (
            isinstance(iterations_per_task, bool)
            or not isinstance(iterations_per_task, int | np.integer)
            or iterations_per_task < 1
        ):
            raise InvalidOptionError(
                f"iterations_per_task must be an integer >= 1, got {iterations_per_task!r}"
            )
        self.make_env = make_env
        self.iterations_per_task = int(iterations_per_task)
        self._rng = np.random.default_rng(seed)
        super().__init__(make_env(self._rng))
        self._done_on_task = 0
        self.tasks_drawn = 1

    def _swap(self) -> None:
        self.env.close()
        self.env = self.make_env(self._rng)
        self._done_on_task = 0
        self.tasks_drawn += 1

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        """A seeded reset re-seeds the task draws; see the class docstring for the rest."""
        if seed is not None:
            self._rng = np.random.default_rng(seed)
            self._swap()
            return self.env.reset(seed=int(self._rng.integers(2**31)), options=options)
        if self._done_on_task >= self.iterations_per_task:
            self._swap()
            return self.env.reset(seed=int(self._rng.integers(2**31)), options=options)
        return self.env.reset(options=options)

    step_transparent: ClassVar[bool] = True
    """Its step returns the inner step's values unchanged and only counts episode ends: a
    compiled loop may step the env under it directly, calling :meth:`episode_ended` when an
    episode ends inside compiled code (:mod:`agents.loop`)."""

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """One step of the current task's env; counts finished iterations."""
        obs, reward, terminated, truncated, info = self.env.step(action)
        if terminated or truncated:
            self.episode_ended()
        return obs, reward, terminated, truncated, info

    def episode_ended(self) -> None:
        """Count one finished iteration of the current task."""
        self._done_on_task += 1


class StepTimer(gym.Wrapper[Any, Any, Any, Any], gym.utils.RecordConstructorArgs):
    """Time every ``step`` of the wrapped env (wall clock, :func:`time.perf_counter_ns`).

    Put it directly on the bare env to time the plant step alone, under any other wrapper (a
    safety filter): what the outer wrappers add is their step time minus :attr:`last_ns`.
    Nothing else changes: observations, rewards and infos pass through.

    Attributes:
        last_ns: duration of the latest ``step`` in ns (0 before the first one).
    """

    def __init__(self, env: gym.Env[Any, Any]) -> None:
        gym.utils.RecordConstructorArgs.__init__(self)
        super().__init__(env)
        self.last_ns = 0

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """The inner env's step, timed into :attr:`last_ns`."""
        t0 = time.perf_counter_ns()
        out = self.env.step(action)
        self.last_ns = time.perf_counter_ns() - t0
        return out


class SafetyGymnasiumStep(gym.Wrapper[Any, Any, Any, Any]):
    """The safety-gymnasium step convention on any PandaILC env (or a wrapper of one):
    ``step`` returns ``(obs, reward, cost, terminated, truncated, info)``.

    The cost is ``info["cost"]`` as the env gives it on every step (1.0 when the step's sample is
    past a bound by more than ``violation_tolerance``, else 0.0; behind a safety filter that
    holds, 0.0 throughout), which is where safety-gymnasium's own bridge from a gymnasium env
    (``safety_gymnasium.wrappers.Gymnasium2SafetyGymnasium``) reads it, so either works. This
    class is for constrained-RL code that expects the 6-tuple and does not install
    safety-gymnasium; ``info["constraint_values"]`` (``g <= 0`` inside, one entry per bound,
    ``env.unwrapped.constraint_names``) is the safe-control-gym view of the same bounds.

    Raises:
        InvalidOptionError: ``env`` is not a PandaILC env (nothing else promises the cost).
    """

    def __init__(self, env: gym.Env[Any, Any]) -> None:
        if not hasattr(env.unwrapped, "constraint_names"):
            raise InvalidOptionError(
                f"SafetyGymnasiumStep needs a PandaILC-v0 or PandaILCFranka-v0 env (their info "
                f"holds the cost), got {env.unwrapped!r}"
            )
        super().__init__(env)

    def step(  # type: ignore[override]
        self, action: Any
    ) -> tuple[Any, SupportsFloat, float, bool, bool, dict[str, Any]]:
        """One step of the wrapped env with its cost pulled out of ``info``."""
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, float(info["cost"]), terminated, truncated, info
