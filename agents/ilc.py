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

from agents.config import per_joint
from agents.errors import InvalidAgentConfigError
from agents.iterative import IterativeFeedforwardAgent
from agents.options import IterativeOptions

__all__ = ["ILCAgent"]


class ILCAgent(IterativeFeedforwardAgent):
    """P-type (``gain_d = 0``, default) or PD-type ILC with phase lead and zero-phase Q-filter.

    Args:
        env: the (possibly filtered) PandaILC env.
        gain_p: ``γ_p`` in N·m/rad (one or one per joint); default ``learning_rate · kp``.
        gain_d: ``γ_d`` in N·m·s/rad; default 0 (P-type).
        learning_rate: fraction of the PD loop's inverse static gain used for the default
            ``γ_p``, in (0, 2).
        options: the shared iterative-agent options (:class:`agents.options.IterativeOptions`:
            PD loop, target, inertia, lead, Q-filter, inertial feedforward); ``None``: defaults.
            The default ``γ_p`` follows the loop's ``kp`` (and so the inertia).
        **overrides: any field of :class:`agents.options.IterativeOptions` by name
            (``feedback``, ``bandwidth``, ``target``, ...), replacing that field of ``options``.
    """

    def __init__(
        self,
        env: gym.Env[Any, Any],
        gain_p: float | Sequence[float] | None = None,
        gain_d: float | Sequence[float] = 0.0,
        *,
        learning_rate: float = 0.5,
        options: IterativeOptions | None = None,
        **overrides: Any,
    ) -> None:
        if not (math.isfinite(learning_rate) and 0.0 < learning_rate < 2.0):
            raise InvalidAgentConfigError(f"learning_rate must be in (0, 2), got {learning_rate!r}")
        super().__init__(env, options, **overrides)
        n = self.n_joints
        self.learning_rate = float(learning_rate)
        self._gain_p_given = None if gain_p is None else per_joint(gain_p, n, "gain_p")
        self.gain_d = per_joint(gain_d, n, "gain_d")
        self.on_inertia_changed()

    def on_inertia_changed(self) -> None:
        """The default ``γ_p = learning_rate · kp`` follows the PD gains (and so the inertia)."""
        given = self._gain_p_given
        self.gain_p = self.learning_rate * self.pd.kp if given is None else given

    def plan_next(self, rec: Any, base: NDArray[np.float64]) -> NDArray[np.float64]:
        """``u_ff + γ_p e(k+L) + γ_d ė(k+L)`` from the finished iteration (before Q)."""
        e = self.target_output - np.asarray(rec.output, dtype=np.float64)
        step = self.gain_p * e[self.ahead]
        if self.gain_d.any():
            e_dot = np.gradient(e, self.dt, axis=0)
            step = step + self.gain_d * e_dot[self.ahead]
        return base + step
