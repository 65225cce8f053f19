"""Data-driven identification of each joint's inertia (and damping, friction) from one iteration.

The agents are model-free: they never read the simulator's model. The one plant number their
gains need is the joint inertia J (kg·m²). :class:`InertiaSource` gives it either as a number the
user knows, or (default) as a conservative prior for iteration 0 followed by a least-squares
estimate from the measured velocities and applied torques of that iteration
(:func:`identify_joint_dynamics`).

Per joint the model is ``J v̇ + b v + c sgn(v) = u`` (gravity is compensated by the env).
Accelerations are never formed sample by sample: differencing a noisy 1 kHz velocity and
regressing it on a torque that contains feedback of the same noise biases J by an order of
magnitude (0.10 instead of 0.63 kg·m² at 1 mrad/s velocity noise). The model is integrated
over windows of ``window`` s instead (the velocity difference over the window against the torque
impulse, the velocity integral and the friction impulse), which averages the noise out; the
regression is ``Δv = (1/J) ∫u − (b/J) ∫v − (c/J) ∫sgn v``, with the measured quantity on the
left so its noise does not bias the coefficients.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agents.config import per_joint
from agents.errors import InvalidAgentConfigError

__all__ = [
    "IDENTIFICATION_WINDOW",
    "INERTIA_PRIOR",
    "MAX_RELATIVE_ERROR",
    "InertiaFollower",
    "InertiaSource",
    "JointDynamicsEstimate",
    "check_inertia_choice",
    "identify_joint_dynamics",
]

INERTIA_PRIOR = 1.0
"""Default prior joint inertia (kg·m²) for iteration 0: a datasheet-level guess for a 7-DoF arm
of the Panda's size (joint 1 of the shipped model has 0.63 kg·m² with armature; joints 5-7 about
0.11-0.15). Gains from a prior above the truth are stiffer than designed: ω_n grows as
sqrt(J_prior/J) and ζ as sqrt(J_prior/J), i.e. better damped, and at 1 kHz even 9× stiffer
(joint 7) keeps ``kd·dt/J`` at 0.2, far from the sampling limit."""

IDENTIFICATION_WINDOW = 0.05
"""Integration window (s) of the identification regression."""

MAX_RELATIVE_ERROR = 0.2
"""An estimate is accepted only if the standard error of 1/J is below this fraction of it."""


@dataclass(frozen=True)
class JointDynamicsEstimate:
    """Result of :func:`identify_joint_dynamics`, one entry per controlled joint.

    Attributes:
        inertia: J to use (kg·m²): the estimate where ``accepted``, else the fallback.
        estimate: the least-squares J (kg·m²) whether accepted or not (NaN if not computable).
        damping: viscous term b (N·m·s/rad) of the fit.
        friction: Coulomb term c (N·m) of the fit.
        relative_error: standard error of 1/J divided by 1/J.
        accepted: whether the estimate replaced the fallback.
        reasons: ``"ok"`` or why the estimate was rejected.
        windows: number of integration windows used.
    """

    inertia: NDArray[np.float64]
    estimate: NDArray[np.float64]
    damping: NDArray[np.float64]
    friction: NDArray[np.float64]
    relative_error: NDArray[np.float64]
    accepted: NDArray[np.bool_]
    reasons: tuple[str, ...]
    windows: int


def identify_joint_dynamics(
    velocity: NDArray[np.float64],
    torque: NDArray[np.float64],
    dt: float,
    fallback: NDArray[np.float64],
    *,
    window: float = IDENTIFICATION_WINDOW,
    max_relative_error: float = MAX_RELATIVE_ERROR,
) -> JointDynamicsEstimate:
    """Least-squares J, b, c per joint from measured velocities ``(T + 1, n)`` (rad/s) and
    applied torques ``(T, n)`` (N·m) sampled every ``dt`` s.

    A joint's estimate is rejected (``fallback`` kept) when it is not positive and finite, when
    its relative standard error exceeds ``max_relative_error`` (too little excitation, e.g. an
    iteration with zero torque), or when there are fewer than 10 windows.
    """
    v = np.asarray(velocity, dtype=np.float64)
    u = np.asarray(torque, dtype=np.float64)
    fb = np.asarray(fallback, dtype=np.float64)
    T, n = u.shape
    if v.shape != (T + 1, n):
        raise InvalidAgentConfigError(
            f"velocity must have shape (T + 1, n) = {(T + 1, n)} for torque {u.shape}, "
            f"got {v.shape}"
        )
    W = max(1, round(window / dt))
    nw = T // W
    est = np.full(n, np.nan)
    damping = np.full(n, np.nan)
    friction = np.full(n, np.nan)
    rel = np.full(n, np.inf)
    reasons: list[str] = []
    if nw < 10:
        reasons = [f"only {nw} windows of {W} steps (need >= 10)"] * n
    else:
        starts = np.arange(nw) * W
        dv = v[starts + W] - v[starts]
        impulse = np.add.reduceat(u[: nw * W], starts, axis=0) * dt
        v_int = np.add.reduceat(v[: nw * W], starts, axis=0) * dt
        s_int = np.add.reduceat(np.sign(v[: nw * W]), starts, axis=0) * dt
        for j in range(n):
            X = np.column_stack([impulse[:, j], -v_int[:, j], -s_int[:, j]])
            beta, _, rank, _ = np.linalg.lstsq(X, dv[:, j], rcond=None)
            if rank < X.shape[1]:
                reasons.append("no excitation (rank-deficient regression)")
                continue
            resid = dv[:, j] - X @ beta
            s2 = float(resid @ resid) / max(1, nw - X.shape[1])
            cov = s2 * np.linalg.inv(X.T @ X)
            inv_j = float(beta[0])
            if not (np.isfinite(inv_j) and inv_j > 0):
                reasons.append(f"1/J estimate {inv_j:.3g} is not positive")
                est[j] = 1.0 / inv_j if inv_j != 0 else np.nan
                continue
            est[j] = 1.0 / inv_j
            damping[j] = float(beta[1]) / inv_j
            friction[j] = float(beta[2]) / inv_j
            rel[j] = float(np.sqrt(max(cov[0, 0], 0.0))) / inv_j
            if rel[j] > max_relative_error:
                reasons.append(
                    f"relative standard error {rel[j]:.3g} > {max_relative_error:g} "
                    "(too little excitation)"
                )
                continue
            reasons.append("ok")
    accepted = np.array([r == "ok" for r in reasons], dtype=bool)
    inertia = np.where(accepted, est, fb)
    return JointDynamicsEstimate(
        inertia=inertia,
        estimate=est,
        damping=damping,
        friction=friction,
        relative_error=rel,
        accepted=accepted,
        reasons=tuple(reasons),
        windows=int(nw),
    )


def check_inertia_choice(inertia: object) -> None:
    """Raise :class:`InvalidAgentConfigError` if ``inertia`` is a string other than
    ``"identify"`` (numbers are checked per joint by :class:`InertiaSource`)."""
    if isinstance(inertia, str) and inertia != "identify":
        raise InvalidAgentConfigError(
            "inertia must be 'identify' or a joint inertia in kg·m² (one number or one "
            f"per joint), got {inertia!r}"
        )


class InertiaSource:
    """The joint inertia an agent designs its gains from.

    Args:
        inertia: ``"identify"`` (default in the agents): ``prior`` for iteration 0, then the
            estimate from iteration 0's data for the rest of the trial; or a known J (kg·m²),
            one number or one per joint, used throughout.
        prior: the iteration-0 guess (kg·m², one or one per joint) for ``"identify"``.
        n: number of controlled joints.
    """

    def __init__(
        self, inertia: float | Sequence[float] | str, prior: float | Sequence[float], n: int
    ) -> None:
        check_inertia_choice(inertia)
        if isinstance(inertia, str):
            self.identify = True
            self.initial = per_joint(prior, n, "inertia_prior", positive=True)
        else:
            self.identify = False
            self.initial = per_joint(inertia, n, "inertia", positive=True)
        self.current = self.initial.copy()
        self.estimate: JointDynamicsEstimate | None = None

    def reset(self) -> NDArray[np.float64]:
        """Back to the initial value (a new trial starts from the prior again)."""
        self.current = self.initial.copy()
        self.estimate = None
        return self.current

    @property
    def pending(self) -> bool:
        """Whether an identification is still to be done in this trial."""
        return self.identify and self.estimate is None

    def update(self, record: Any, dt: float) -> bool:
        """Identify from ``record`` (an :class:`IterationRecord`) if still pending; returns
        whether :attr:`current` changed."""
        if not self.pending or record is None:
            return False
        self.estimate = identify_joint_dynamics(
            np.asarray(record.velocity), np.asarray(record.input), dt, self.current
        )
        changed = not np.array_equal(self.estimate.inertia, self.current)
        self.current = self.estimate.inertia.copy()
        return changed


class InertiaFollower:
    """Mixin of the agents whose gains follow an :class:`InertiaSource` (``self.inertia_source``):
    the J in use and the estimate behind it, read-only."""

    inertia_source: InertiaSource

    @property
    def inertia(self) -> NDArray[np.float64]:
        """The joint inertia (kg·m², per joint) the current gains and derived constants use."""
        return self.inertia_source.current

    @property
    def identification(self) -> JointDynamicsEstimate | None:
        """The estimate from iteration 0 of this trial (``None`` before it, or if J was given)."""
        return self.inertia_source.estimate
