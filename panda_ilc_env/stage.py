"""The env's step state as named arrays, and what it hands a compiled control loop (no numba).

:class:`EnvArrays` are views of the env's own buffers: the step's arithmetic
(:mod:`panda_ilc_env.steps`) reads and writes them, both in :meth:`PandaILCEnv.step` and in a
compiled loop (:mod:`agents.loop`), which also gets, per iteration, :class:`EnvStage`: the arrays,
the MuJoCo pointers and the hooks that keep the iteration's life cycle in the env's own code (the
end of an iteration, a divergence); ``tests/test_loop_fused.py`` compares whole iterations.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

__all__ = ["EnvArrays", "EnvStage", "SpanTerms"]


class SpanTerms(NamedTuple):
    """Per-step terms of consecutive steps (arrays of one entry per step), as the env's
    ``info`` gives them one step at a time."""

    reward_tracking: NDArray[np.float64]
    reward_effort: NDArray[np.float64]
    cost: NDArray[np.float64]
    """1.0 where the sample violates a bound by more than the env's tolerance."""
    violation: NDArray[np.float64]
    """Largest bound violation of each sample (rad)."""


class EnvArrays(NamedTuple):
    """One iteration of the env's step state (views of its buffers and of MuJoCo's).

    Shapes: ``T`` the horizon, ``n`` controlled joints, ``m`` the observation size.
    """

    joint_index: NDArray[np.intp]
    """(n,) qpos/qvel/ctrl index of each controlled joint."""
    torque_limit: NDArray[np.float64]
    """(n,) the box ``|u| <= torque_limit`` (N·m)."""
    qpos: NDArray[np.float64]
    qvel: NDArray[np.float64]
    ctrl: NDArray[np.float64]
    qfrc_applied: NDArray[np.float64]
    disturbance: NDArray[np.float64]
    """(T, n) generalised force added per step (N·m); used when ``disturbed``."""
    disturbed: bool
    position: NDArray[np.float64]
    """(T+1, n) true positions (rad)."""
    measured_position: NDArray[np.float64]
    measured_velocity: NDArray[np.float64]
    position_noise: NDArray[np.float64]
    velocity_noise: NDArray[np.float64]
    noisy: bool
    """Whether the noise rows are added to the measurement."""
    upper: NDArray[np.float64]
    """(T+1, n) upper bound (rad; +inf where none)."""
    lower: NDArray[np.float64]
    violation: NDArray[np.float64]
    """(T+1,) largest bound violation of each sample (rad)."""
    applied: NDArray[np.float64]
    """(T, n) applied torque (N·m)."""
    observation: NDArray[np.float32]
    """(T+1, m) every observation of the iteration; a step writes q and qd of row k+1."""
    observation_low: NDArray[np.float32]
    """(2n,) box of the measured part (q, qd) of a row."""
    observation_high: NDArray[np.float32]
    q_columns: NDArray[np.intp]
    """(n,) columns of q in an observation row."""
    qd_columns: NDArray[np.intp]
    """(n,) columns of qd."""


class EnvStage(NamedTuple):
    """One iteration of one env for a compiled loop: its :class:`EnvArrays`, the MuJoCo pointers
    and the hooks that keep the life cycle in the env's code."""

    arrays: EnvArrays
    """The step's arrays."""
    model_address: int
    """``mjModel*`` of the env (``MjModel._address``)."""
    data_address: int
    """``mjData*`` of the env."""
    dt: float
    """Control period (s); MuJoCo's time must be ``k dt`` after step k (else it reset itself)."""
    horizon: int
    """T: steps in the iteration."""
    resume: Callable[[int], None]
    """Hand the iteration back at step k (samples 0..k written): the env's step goes on from k."""
    did_diverge: Callable[[int], bool]
    """The env's own divergence test after step k-1 (time jump or MuJoCo's warning counters)."""
    diverged: Callable[[int, float], tuple[Any, float, bool, bool, dict[str, Any]]]
    """End the iteration as diverged after step k-1 (the env's step result for it)."""
    step_info: Callable[[int, float], tuple[float, float, float, dict[str, Any]]]
    """(reward, tracking term, effort term, info) of the step to sample k from its recorded
    sample and the step's excess over the box, as ``step`` returns them."""
    span_terms: Callable[[int, int], SpanTerms]
    """:class:`SpanTerms` of the steps to samples ``k_from..k_to`` (recorded), at once."""
    step_index: int
    """The next step of the iteration (samples 0..step_index are written)."""
