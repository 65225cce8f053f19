"""A plain joint-space PD tracker: no learning, the baseline that shows what learning buys."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from agents.errors import InvalidAgentConfigError
from agents.plant import base_env, joint_inertia, reference_velocity, tracking_target

__all__ = ["PDAgent", "PDFeedback", "pd_gains"]


def pd_gains(
    inertia: NDArray[np.float64], bandwidth: float, damping_ratio: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Gains placing the poles of ``J s² + kd s + kp`` at natural frequency ``bandwidth`` (rad/s)
    with ``damping_ratio``: ``kp = J ω²`` (N·m/rad), ``kd = 2 ζ J ω`` (N·m·s/rad)."""
    if not (math.isfinite(bandwidth) and bandwidth > 0):
        raise InvalidAgentConfigError(f"bandwidth must be a positive rad/s value, got {bandwidth}")
    if not (math.isfinite(damping_ratio) and damping_ratio > 0):
        raise InvalidAgentConfigError(f"damping_ratio must be positive, got {damping_ratio}")
    return inertia * bandwidth**2, 2.0 * damping_ratio * inertia * bandwidth


def _per_joint(value: float | Sequence[float], n: int, name: str) -> NDArray[np.float64]:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,) or not np.isfinite(arr).all() or (arr < 0).any():
        raise InvalidAgentConfigError(
            f"{name} must be one finite number >= 0 or {n} of them (one per joint), got {value!r}"
        )
    return arr


class PDFeedback:
    """The current-iteration PD law ``kp (y_d - y) + kd (ẏ_d - ẏ)`` (N·m, unclipped).

    Shared by :class:`PDAgent` and by the learning agents that run a stabilising feedback loop
    under their iteration-domain feedforward.
    """

    def __init__(
        self,
        env: gym.Env[Any, Any],
        kp: float | Sequence[float] | None = None,
        kd: float | Sequence[float] | None = None,
        *,
        bandwidth: float = 12.0,
        damping_ratio: float = 1.0,
        velocity_feedforward: bool = True,
        target: str = "desired",
    ) -> None:
        u: Any = env.unwrapped
        n = u.n_joints
        kp0, kd0 = pd_gains(joint_inertia(env), bandwidth, damping_ratio)
        self.kp = kp0 if kp is None else _per_joint(kp, n, "kp")
        self.kd = kd0 if kd is None else _per_joint(kd, n, "kd")
        self.bandwidth = float(bandwidth)
        self.damping_ratio = float(damping_ratio)
        self.velocity_feedforward = bool(velocity_feedforward)
        lay = u.observation_layout
        self._q, self._qd = lay["q"], lay["qd"]
        self.target = target
        self.reference = tracking_target(env, target)
        vref = reference_velocity(env, target)
        self.reference_velocity = vref if self.velocity_feedforward else np.zeros_like(vref)

    def __call__(self, observation: NDArray[np.float32], step: int) -> NDArray[np.float64]:
        """Feedback torque (N·m) at ``step`` from the measured q, qd in ``observation``."""
        q = observation[self._q]
        qd = observation[self._qd]
        return self.kp * (self.reference[step] - q) + self.kd * (self.reference_velocity[step] - qd)

    def on_record(
        self, output: NDArray[np.float64], velocity: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        """The feedback (N·m, shape ``(T, n)``) the law gave along a recorded iteration."""
        T = output.shape[0] - 1
        return self.kp * (self.reference[:T] - output[:T]) + self.kd * (
            self.reference_velocity[:T] - velocity[:T]
        )


class PDAgent:
    """``u = kp (y_d - y) + kd (ẏ_d - ẏ)``, clipped to the action space (N·m).

    Args:
        env: the (possibly wrapped) PandaILC env.
        kp: position gain (N·m/rad), one or one per joint; default from ``bandwidth``.
        kd: velocity gain (N·m·s/rad); default from ``bandwidth`` and ``damping_ratio``.
        bandwidth: closed-loop natural frequency (rad/s) used for default gains. 12 rad/s
            (about 2 Hz) puts the 0.7 N·m saturation at ~7 mrad of error on joint 1.
        damping_ratio: closed-loop damping ratio for default gains.
        velocity_feedforward: use the reference velocity ẏ_d in the D term (else ẏ_d = 0, which
            adds a lag error of about ``kd/kp · ẏ_d``).
        target: ``"desired"`` (track y_d) or ``"safe"`` (y_d clipped into the bounds).
    """

    def __init__(
        self,
        env: gym.Env[Any, Any],
        kp: float | Sequence[float] | None = None,
        kd: float | Sequence[float] | None = None,
        *,
        bandwidth: float = 12.0,
        damping_ratio: float = 1.0,
        velocity_feedforward: bool = True,
        target: str = "desired",
    ) -> None:
        self.feedback = PDFeedback(
            env,
            kp,
            kd,
            bandwidth=bandwidth,
            damping_ratio=damping_ratio,
            velocity_feedforward=velocity_feedforward,
            target=target,
        )
        self.kp, self.kd = self.feedback.kp, self.feedback.kd
        self._hi = np.asarray(base_env(env).torque_limit, dtype=np.float64)
        self._lo = -self._hi

    def start_iteration(self, env: gym.Env[Any, Any]) -> None:
        """Nothing to plan: PD has no memory."""

    def act(self, observation: NDArray[np.float32], step: int) -> NDArray[np.float64]:
        """PD torque (N·m) at step ``step`` from the measured q, qd in ``observation``."""
        return np.clip(self.feedback(observation, step), self._lo, self._hi)

    def end_iteration(self, env: gym.Env[Any, Any], metrics: Mapping[str, float]) -> None:
        """Nothing to learn."""
