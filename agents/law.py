"""An agent's control law as arrays, for a compiled control loop (:mod:`agents.loop`).

The iterative agents and the PD agent act by one law, per joint j at step k::

    u_j = clip(plan[k, j] + kp_j (r[k, j] - q_j) + kd_j (ṙ[k, j] - q̇_j), ±torque_limit_j)

with q, q̇ read from the observation (the measured position and velocity, float32) and the
feedback term written to a log (the learners subtract it from the applied torque). A law with
no feedback is ``plan[k]`` as it stands; a PD law has no plan. An agent that acts by this law
says so with ``feedback_law()``, called after its ``start_iteration``; a loop that uses it
writes into the agent's own log. The law is written once (:func:`law_input`): the agents' ``act``
run it as written, the compiled loop compiles it (:func:`safety_filter.compilation.compiled`).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "FEEDBACK_ONLY",
    "PLAN_AND_FEEDBACK",
    "PLAN_ONLY",
    "FeedbackLaw",
    "feedback",
    "law_input",
]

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


def feedback(law: FeedbackLaw, row: NDArray[np.float32], k: int, j: int) -> float:
    """Joint j's PD term at step k (N·m, unclipped): ``kp (r − q) + kd (ṙ − q̇)`` with q, q̇ read
    from the observation ``row`` (float32, as measured)."""
    return law.kp[j] * (law.reference[k, j] - np.float64(row[law.q_columns[j]])) + law.kd[j] * (
        law.reference_velocity[k, j] - np.float64(row[law.qd_columns[j]])
    )


def law_input(law: FeedbackLaw, row: NDArray[np.float32], k: int, out: NDArray[np.float64]) -> None:
    """The law's input at step k (N·m) into ``out`` (n,), from the observation ``row``: the plan,
    the plan plus the logged feedback, or the feedback alone (:data:`PLAN_ONLY`,
    :data:`PLAN_AND_FEEDBACK`, :data:`FEEDBACK_ONLY`), clipped into the box. The agents' ``act``
    and the compiled loop both run this function."""
    for j in range(out.shape[0]):
        if law.mode == PLAN_ONLY:
            out[j] = law.plan[k, j]
            continue
        fb = feedback(law, row, k, j)
        if law.mode == FEEDBACK_ONLY:
            x = fb
        else:
            law.log[k, j] = fb
            x = law.plan[k, j] + fb
        h = law.torque_limit[j]
        out[j] = h if x > h else (-h if x < -h else x)
