"""RL-facing wrappers for PandaILC-v0: a lower decision rate, [-1, 1] actions, error features.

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

from collections.abc import Mapping
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from panda_ilc_env.errors import InvalidOptionError

__all__ = [
    "FEATURE_SCALES",
    "DecisionRate",
    "FeatureMap",
    "NormalizedAction",
    "TrackingFeatures",
    "action_to_torque",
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
        total = 0.0
        r_track = r_effort = 0.0
        cost = 0.0
        violation = 0.0
        n = 0
        obs: Any = None
        terminated = truncated = False
        info: dict[str, Any] = {}
        while n < self.repeat:
            obs, reward, terminated, truncated, info = self.env.step(held)
            n += 1
            total += float(reward)
            r_track += float(info.get("reward_tracking", 0.0))
            r_effort += float(info.get("reward_effort", 0.0))
            cost += float(info.get("cost", 0.0))
            violation = max(violation, float(info.get("violation", 0.0)))
            if terminated or truncated:
                break
        info = dict(info)
        info.update(
            reward_tracking=r_track,
            reward_effort=r_effort,
            cost=cost,
            violation=violation,
            plant_steps=n,
        )
        return obs, total, terminated, truncated, info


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
    * ``phase`` k/T, ``prev_input`` / u_max, ``prev_error`` and its previews (rad / 0.05).

    Args:
        layout: ``env.unwrapped.observation_layout``.
        n_joints: number of controlled joints.
        torque_limit: |u| bound per joint (N·m).
        preview_steps: ``env.unwrapped.preview_steps`` (steps ahead of each preview).
        dt: control period (s).
    """

    def __init__(
        self,
        layout: Mapping[str, slice],
        n_joints: int,
        torque_limit: NDArray[np.floating[Any]] | float,
        preview_steps: tuple[int, ...],
        dt: float,
    ) -> None:
        self.layout = {k: slice(v.start, v.stop) for k, v in layout.items()}
        self.n = int(n_joints)
        self.torque_limit = np.broadcast_to(
            np.asarray(torque_limit, dtype=np.float64), (self.n,)
        ).copy()
        self.preview_steps = tuple(int(p) for p in preview_steps)
        self.dt = float(dt)
        n, p = self.n, len(self.preview_steps)
        # error, error_preview, qd, ref slope, up/low margin, up/low preview margins, phase,
        # prev_input, prev_error, prev_error_preview
        self.size = n + p * n + n + n + 2 * n + 2 * p * n + 1 + n + n + p * n

    @classmethod
    def from_env(cls, env: gym.Env[Any, Any]) -> FeatureMap:
        """The feature map of a (possibly wrapped) PandaILC env."""
        u: Any = env.unwrapped
        return cls(u.observation_layout, u.n_joints, u.torque_limit, tuple(u.preview_steps), u.dt)

    def __call__(self, obs: NDArray[np.floating[Any]]) -> NDArray[np.float32]:
        """Features (float32, shape ``(size,)``) of one observation."""
        o = np.asarray(obs, dtype=np.float64)
        lay, n = self.layout, self.n
        q = o[lay["q"]]
        qp = np.tile(q, len(self.preview_steps))  # previews are joint-major per preview step
        ref = o[lay["reference"]]
        ref_prev = o[lay["reference_preview"]]
        s_e, s_v, s_m = (
            FEATURE_SCALES["error"],
            FEATURE_SCALES["velocity"],
            FEATURE_SCALES["margin"],
        )
        slope = (ref_prev[:n] - ref) / (self.preview_steps[0] * self.dt)
        clip = _MARGIN_CLIP
        parts = [
            (ref - q) / s_e,
            (ref_prev - qp) / s_e,
            o[lay["qd"]] / s_v,
            slope / s_v,
            np.clip(o[lay["upper"]] - q, -clip, clip) / s_m,
            np.clip(q - o[lay["lower"]], -clip, clip) / s_m,
            np.clip(o[lay["upper_preview"]] - qp, -clip, clip) / s_m,
            np.clip(qp - o[lay["lower_preview"]], -clip, clip) / s_m,
            o[lay["phase"]],
            o[lay["prev_input"]] / self.torque_limit,
            o[lay["prev_error"]] / s_e,
            o[lay["prev_error_preview"]] / s_e,
        ]
        return np.concatenate(parts).astype(np.float32)


class TrackingFeatures(gym.ObservationWrapper[Any, Any, Any]):
    """Replace the raw observation by :class:`FeatureMap` features (float32 Box, unbounded)."""

    def __init__(self, env: gym.Env[Any, Any]) -> None:
        super().__init__(env)
        self.feature_map = FeatureMap.from_env(env)
        size = self.feature_map.size
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(size,), dtype=np.float32)

    def observation(self, observation: Any) -> NDArray[np.float32]:
        """Features of the inner observation."""
        return self.feature_map(observation)
