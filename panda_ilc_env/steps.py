"""The env's step arithmetic, written once: :meth:`PandaILCEnv.step` runs these functions as they
are, and a compiled control loop (:mod:`agents.loop`, the optional extra ``[fast]``) compiles the
same source with numba (:func:`safety_filter.compilation.compiled`), so both write the same
numbers.

:func:`apply_input` is the part of the step before ``mj_step`` (the box, ``ctrl``, the
disturbance, the record of the input), :func:`record_sample` the part after it (the sample's
true and measured values, its violation, the observation row). Both work on
:class:`~panda_ilc_env.stage.EnvArrays`, views of the env's own buffers. This module imports
neither numba nor MuJoCo: the functions are plain Python in numba's nopython subset.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from panda_ilc_env.stage import EnvArrays

__all__ = ["apply_input", "finite", "record_sample"]


def finite(u: NDArray[np.floating[Any]]) -> bool:
    """Whether every entry of ``u`` is finite."""
    for j in range(u.shape[0]):
        if not math.isfinite(u[j]):
            return False
    return True


def apply_input(env: EnvArrays, k: int, u: NDArray[np.floating[Any]]) -> float:
    """Clip ``u`` (N·m) into the box, write it to ``ctrl`` and ``applied[k]`` (and the step's
    disturbance to ``qfrc_applied``); return the largest excess over the box (N·m)."""
    excess = 0.0
    for j in range(u.shape[0]):
        x = u[j]
        hi = env.torque_limit[j]
        a = hi if x > hi else (-hi if x < -hi else x)
        e = abs(x - a)
        if e > excess:
            excess = e
        env.ctrl[env.joint_index[j]] = a
        env.applied[k, j] = a
    if env.disturbed:
        for j in range(u.shape[0]):
            env.qfrc_applied[env.joint_index[j]] = env.disturbance[k, j]
    return excess


def record_sample(env: EnvArrays, k1: int) -> None:
    """Sample ``k1`` after the physics step: true and measured position and velocity, the
    largest bound violation (rad) and q, qd of observation row ``k1`` (clipped into its box)."""
    n = env.joint_index.shape[0]
    viol_up = -np.inf
    viol_lo = -np.inf
    for j in range(n):
        q = env.qpos[env.joint_index[j]]
        v = env.qvel[env.joint_index[j]]
        env.position[k1, j] = q
        if env.noisy:
            ym = q + env.position_noise[k1, j]
            v = v + env.velocity_noise[k1, j]
        else:
            ym = q
        env.measured_position[k1, j] = ym
        env.measured_velocity[k1, j] = v
        d = q - env.upper[k1, j]
        if d > viol_up:
            viol_up = d
        d = env.lower[k1, j] - q
        if d > viol_lo:
            viol_lo = d
        o = np.float32(ym)
        lo = env.observation_low[j]
        hi = env.observation_high[j]
        env.observation[k1, env.q_columns[j]] = hi if o > hi else (lo if o < lo else o)
        o = np.float32(v)
        lo = env.observation_low[n + j]
        hi = env.observation_high[n + j]
        env.observation[k1, env.qd_columns[j]] = hi if o > hi else (lo if o < lo else o)
    viol = viol_up if viol_up > viol_lo else viol_lo
    env.violation[k1] = viol if viol > 0.0 else 0.0
