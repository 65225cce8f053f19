"""RL formulations: what a policy's action means at the 1 kHz plant.

* ``"torque"``: the action is the full torque (N·m), held for ``repeat`` plant steps; the policy
  has to learn tracking from scratch (kept as an ablation).
* ``"residual_pd"``: a fixed PD tracker runs at 1 kHz and the action is a held correction
  ``r ∈ [-s, s]`` N·m added to it: ``u(k) = clip(PD(k) + r)``. The recommended baseline.
* ``"iteration_residual"``: the previous iteration's realised torque plus the PD plus a learned
  multiple of the previous error ahead, ``u_i(k) = clip(u_{i-1}(k) + PD(k) + a · kp ·
  e_{i-1}(k + p))`` with ``a ∈ [-s, s]`` (dimensionless) and ``p`` the env's longest preview;
  with a constant ``a`` this is a P-type ILC update with phase lead on top of the PD loop. In
  iteration 0 of a trial there is no previous iteration to learn from (the env's stand-in is
  the start pose held, whose "error" is the whole reference), so the learned term is off and
  the torque is the PD's.

:class:`ResidualLaw` is the per-step arithmetic; :class:`ResidualAction` puts it in the training
chain (under :class:`~panda_ilc_env.wrappers.DecisionRate`, above the safety filter) and
:class:`agents.sb3.PolicyAgent` calls the same object at 1 kHz, so the torques are identical.
The PD's gains come from a fixed inertia (:data:`agents.identification.INERTIA_PRIOR`), not
from identification, so that the law is the same in every trial and in training.
"""

from __future__ import annotations

from typing import Any, Literal, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from agents.errors import InvalidAgentConfigError
from agents.identification import INERTIA_PRIOR
from agents.law import PLAN_AND_FEEDBACK, FeedbackLaw
from agents.pd import PDFeedback
from agents.plant import base_env

__all__ = [
    "DEFAULT_RESIDUAL_SCALE",
    "FORMULATIONS",
    "Formulation",
    "ResidualAction",
    "ResidualLaw",
]

Formulation = Literal["torque", "residual_pd", "iteration_residual"]
FORMULATIONS: tuple[Formulation, ...] = ("torque", "residual_pd", "iteration_residual")
"""What a policy's action is: full torque, a correction on PD, or an ILC-like correction."""

DEFAULT_RESIDUAL_SCALE: dict[str, float] = {"residual_pd": 0.1, "iteration_residual": 1.0}
"""s: the residual box (N·m for ``residual_pd``; multiples of kp for ``iteration_residual``)."""


class ResidualLaw:
    """The torque (N·m) a residual formulation applies at one plant step.

    Args:
        formulation: ``"residual_pd"`` or ``"iteration_residual"``.
        scale: s, the half-width of the action box (see :data:`DEFAULT_RESIDUAL_SCALE`).
        bandwidth: the PD's closed-loop natural frequency (rad/s).
        inertia: kg·m² the PD gains are designed for (fixed, one or per joint).
    """

    def __init__(
        self,
        formulation: str,
        scale: float | None = None,
        *,
        bandwidth: float = 12.0,
        inertia: float = INERTIA_PRIOR,
    ) -> None:
        if formulation not in DEFAULT_RESIDUAL_SCALE:
            raise InvalidAgentConfigError(
                f"residual formulation must be one of {sorted(DEFAULT_RESIDUAL_SCALE)}, "
                f"got {formulation!r}"
            )
        s = DEFAULT_RESIDUAL_SCALE[formulation] if scale is None else float(scale)
        if not (np.isfinite(s) and s > 0):
            raise InvalidAgentConfigError(f"residual scale must be positive, got {scale!r}")
        self.formulation = formulation
        self.scale = s
        self.bandwidth = float(bandwidth)
        self.inertia = float(inertia)
        self.pd: PDFeedback | None = None
        self._learn = False

    def action_box(self, n_joints: int) -> spaces.Box:
        """The box [-s, s] per joint that a normalised action in [-1, 1] maps onto."""
        return spaces.Box(-self.scale, self.scale, shape=(n_joints,), dtype=np.float32)

    def start(self, env: gym.Env[Any, Any]) -> None:
        """Build the PD on the current task of ``env`` (call after every reset)."""
        u: Any = base_env(env)
        self.pd = PDFeedback(env, inertia=self.inertia, bandwidth=self.bandwidth)
        lay = u.observation_layout
        self._prev_input = lay["prev_input"]
        n = int(u.n_joints)
        pe = lay["prev_error_preview"]
        last = pe.start + (len(u.preview_steps) - 1) * n  # joint-major per preview
        self._prev_error_ahead = slice(last, last + n)
        self._limit = np.asarray(u.torque_limit, dtype=np.float64)
        self._learn = int(u.iteration) > 0

    def __call__(
        self, observation: NDArray[Any], step: int, action: NDArray[np.floating[Any]]
    ) -> NDArray[np.float64]:
        """Torque (N·m) at ``step`` for the held ``action`` (already in [-s, s])."""
        if self.pd is None:
            raise InvalidAgentConfigError("ResidualLaw.start(env) must be called after reset")
        a = np.asarray(action, dtype=np.float64)
        u = self.pd(observation, step)
        if self.formulation == "residual_pd":
            u = u + a
        elif self._learn:
            obs = np.asarray(observation, dtype=np.float64)
            u = obs[self._prev_input] + u + a * self.pd.kp * obs[self._prev_error_ahead]
        return np.clip(u, -self._limit, self._limit)

    def feedback_law(self, action: NDArray[np.floating[Any]], k: int, m: int) -> FeedbackLaw | None:
        """This law at steps k .. k+m-1 with ``action`` held, as a :class:`~agents.law.FeedbackLaw`
        (``"residual_pd"``: the PD plus the held residual; None for ``"iteration_residual"``)."""
        if self.pd is None or self.formulation != "residual_pd":
            return None
        if type(self).__call__ is not ResidualLaw.__call__:
            return None  # a law of its own
        T, n = self.pd.reference.shape[0], int(np.size(self._limit))
        plan: NDArray[np.float64] | None = getattr(self, "_plan", None)
        if plan is None or plan.shape != (T, n):
            self._plan = np.zeros((T, n))
            self._log = np.zeros((T, n))
        self._plan[k : k + m] = np.asarray(action, dtype=np.float64)
        return self.pd.law(PLAN_AND_FEEDBACK, self._plan, self._log, self._limit)


class ResidualAction(gym.Wrapper[Any, Any, Any, Any]):
    """Apply a :class:`ResidualLaw` at the plant rate: the action is the residual, not a torque.

    The action space is the law's box [-s, s]; every step the law turns the current
    observation, the step index and the action into the torque passed to the inner env.
    """

    def __init__(self, env: gym.Env[Any, Any], law: ResidualLaw) -> None:
        super().__init__(env)
        self.law = law
        self.action_space = law.action_box(int(base_env(env).n_joints))
        self._obs: NDArray[Any] | None = None
        self._k = 0

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        """Reset the inner env and rebuild the law on its (possibly new) task."""
        obs, info = self.env.reset(seed=seed, options=options)
        self.law.start(self.env)
        self._obs, self._k = obs, 0
        return obs, info

    def resume(self, k: int, obs: Any) -> None:
        """Continue at step ``k`` with observation ``obs`` (after a compiled run of steps)."""
        self._obs, self._k = obs, k

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """One plant step with torque ``law(obs, k, action)``."""
        if self._obs is None:
            raise InvalidAgentConfigError("ResidualAction: call reset() before step()")
        u = self.law(self._obs, self._k, action)
        obs, reward, terminated, truncated, info = self.env.step(u)
        self._obs = obs
        self._k += 1
        return obs, reward, terminated, truncated, info
