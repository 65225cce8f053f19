"""The reward of PandaILC-v0 and the per-step terms a decision of several plant steps adds up.

``reward = reward_tracking + reward_effort`` with ``reward_tracking = −tracking_weight ·
‖y_d(k+1) − y(k+1)‖²`` (rad², true output) and ``reward_effort = −effort_weight ·
‖u(k)/u_max‖²``. :func:`step_rewards` is one step's, :func:`span_terms` the same terms of many
steps at once (vectorised; equal to the steps' own to rounding: ``tests/test_vec_env.py``).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from panda_ilc_env.stage import EnvArrays, SpanTerms

__all__ = ["RewardSpec", "span_terms", "step_rewards"]


class RewardSpec(NamedTuple):
    """The reward's constants."""

    tracking_weight: float
    effort_weight: float
    inverse_box2: NDArray[np.float64]
    """(n,) 1 / u_max² (1/(N·m)²)."""
    tolerance: float
    """A sample costs 1 when it passes a bound by more than this (rad)."""


def step_rewards(
    spec: RewardSpec, arrays: EnvArrays, reference: NDArray[np.float64], k1: int
) -> tuple[float, float]:
    """(tracking, effort) reward of the step to sample ``k1`` (recorded)."""
    e = reference[k1] - arrays.position[k1]
    u = arrays.applied[k1 - 1]
    return (
        -spec.tracking_weight * float(np.dot(e, e)),
        -spec.effort_weight * float(np.dot(u * u, spec.inverse_box2)),
    )


def span_terms(
    spec: RewardSpec, arrays: EnvArrays, reference: NDArray[np.float64], k_from: int, k_to: int
) -> SpanTerms:
    """The reward terms, costs and violations of the steps to samples ``k_from..k_to``
    (recorded) at once: :func:`step_rewards` and the cost of each, vectorised."""
    e = reference[k_from : k_to + 1] - arrays.position[k_from : k_to + 1]
    u = arrays.applied[k_from - 1 : k_to]
    viol = arrays.violation[k_from : k_to + 1].copy()
    return SpanTerms(
        -spec.tracking_weight * np.einsum("ij,ij->i", e, e),
        -spec.effort_weight * ((u * u) @ spec.inverse_box2),
        (viol > spec.tolerance).astype(np.float64),
        viol,
    )
