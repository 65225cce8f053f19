"""An agent's control law as arrays, for a compiled control loop (:mod:`agents.loop`).

The iterative agents and the PD agent act by one law, per joint j at step k::

    u_j = clip(plan[k, j] + kp_j (r[k, j] - q_j) + kd_j (ṙ[k, j] - q̇_j), ±torque_limit_j)

with q, q̇ read from the observation (the measured position and velocity, float32) and the
feedback term written to a log (the learners subtract it from the applied torque). A law with
no feedback is ``plan[k]`` as it stands; a PD law has no plan. An agent that acts by this law
says so with ``feedback_law()``, called after its ``start_iteration``; a loop that uses it
writes into the agent's own log.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

__all__ = ["FEEDBACK_ONLY", "PLAN_AND_FEEDBACK", "PLAN_ONLY", "FeedbackLaw"]

PLAN_ONLY = 0
"""u = plan[k] (already inside the box)."""
PLAN_AND_FEEDBACK = 1
"""u = clip(plan[k] + feedback), the feedback logged."""
FEEDBACK_ONLY = 2
"""u = clip(feedback), not logged."""


class FeedbackLaw(NamedTuple):
    """One iteration of an agent's law (shapes: T steps, n joints)."""

    mode: int
    """:data:`PLAN_ONLY`, :data:`PLAN_AND_FEEDBACK` or :data:`FEEDBACK_ONLY`."""
    plan: NDArray[np.float64]
    """(T, n) feedforward (N·m); unused by FEEDBACK_ONLY."""
    reference: NDArray[np.float64]
    """(>= T, n) position target (rad)."""
    reference_velocity: NDArray[np.float64]
    """(>= T, n) velocity target (rad/s)."""
    kp: NDArray[np.float64]
    """(n,) N·m/rad."""
    kd: NDArray[np.float64]
    """(n,) N·m·s/rad."""
    torque_limit: NDArray[np.float64]
    """(n,) the box (N·m)."""
    log: NDArray[np.float64]
    """(T, n) where the feedback of each step is written (PLAN_AND_FEEDBACK)."""
    q_columns: NDArray[np.intp]
    """(n,) observation columns of q."""
    qd_columns: NDArray[np.intp]
    """(n,) observation columns of q̇."""
