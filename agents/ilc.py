"""Classical iterative learning control: P-/PD-type update with phase lead and a Q-filter.

``u_ff,{i+1}(k) = Q[ u_ff,i(k) + γ_p e_i(k+L) + γ_d ė_i(k+L) ]``

with ``u_ff,i`` the feedforward realised in iteration ``i`` (applied torque minus the agent's own
PD feedback; :class:`agents.iterative.IterativeFeedforwardAgent`), ``Q`` a zero-phase low-pass
(:class:`agents.qfilter.ZeroPhaseLowPass`) and ``L`` the phase lead (steps). By default the
current-iteration PD loop runs underneath, and ``γ_p = 0.5 kp``: half the inverse static gain
``1/kp`` of that loop, i.e. the low-frequency error halves every iteration.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from agents.errors import InvalidAgentConfigError
from agents.iterative import IterativeFeedforwardAgent

__all__ = ["ILCAgent"]


def _gain(value: float | Sequence[float], n: int, name: str) -> NDArray[np.float64]:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,) or not np.isfinite(arr).all() or (arr < 0).any():
        raise InvalidAgentConfigError(
            f"{name} must be one finite number >= 0 or {n} of them (one per joint), got {value!r}"
        )
    return arr


class ILCAgent(IterativeFeedforwardAgent):
    """P-type (``gain_d = 0``, default) or PD-type ILC with phase lead and zero-phase Q-filter.

    Args:
        env: the (possibly filtered) PandaILC env.
        gain_p: ``γ_p`` in N·m/rad (one or one per joint); default ``learning_rate · kp``.
        gain_d: ``γ_d`` in N·m·s/rad; default 0 (P-type).
        learning_rate: fraction of the PD loop's inverse static gain used for the default
            ``γ_p``, in (0, 2).
        lead: ``L`` (steps); default ``round(2ζ/(ω_n dt))`` (the PD loop's delay).
        feedback: run the current-iteration PD loop (default True).
        bandwidth, damping_ratio: ``ω_n`` (rad/s), ``ζ`` of that loop.
        q_cutoff: Q-filter cutoff (Hz); ``"auto"``: :func:`agents.iterative.monotone_band_hz`.
        target: ``"desired"`` (y_d, default) or ``"safe"`` (y_d clipped into the bounds).
    """

    def __init__(
        self,
        env: gym.Env[Any, Any],
        gain_p: float | Sequence[float] | None = None,
        gain_d: float | Sequence[float] = 0.0,
        *,
        learning_rate: float = 0.5,
        lead: int | None = None,
        feedback: bool = True,
        bandwidth: float = 12.0,
        damping_ratio: float = 1.0,
        q_cutoff: float | str | None = "auto",
        target: str = "desired",
    ) -> None:
        if not (math.isfinite(learning_rate) and 0.0 < learning_rate < 2.0):
            raise InvalidAgentConfigError(f"learning_rate must be in (0, 2), got {learning_rate!r}")
        super().__init__(
            env,
            lead=lead,
            feedback=feedback,
            bandwidth=bandwidth,
            damping_ratio=damping_ratio,
            q_cutoff=q_cutoff,
            target=target,
        )
        n = self.n_joints
        self.gain_p = learning_rate * self.pd.kp if gain_p is None else _gain(gain_p, n, "gain_p")
        self.gain_d = _gain(gain_d, n, "gain_d")

    def plan_next(self, rec: Any, base: NDArray[np.float64]) -> NDArray[np.float64]:
        """``u_ff + γ_p e(k+L) + γ_d ė(k+L)`` from the finished iteration (before Q)."""
        e = self.target_output - np.asarray(rec.output, dtype=np.float64)
        step = self.gain_p * e[self.ahead]
        if self.gain_d.any():
            e_dot = np.gradient(e, self.dt, axis=0)
            step = step + self.gain_d * e_dot[self.ahead]
        return base + step
