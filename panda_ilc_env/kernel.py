"""The env's step arithmetic as compiled functions over :class:`~panda_ilc_env.stage.EnvStage`
arrays, for a compiled control loop (:mod:`agents.loop`; the optional extra ``[fast]``).

:func:`apply_input` is the part of :meth:`~panda_ilc_env.env.PandaILCEnv.step` before
``mj_step`` (the box, ``ctrl``, the disturbance, the record of the input), :func:`record_sample`
the part after it (the sample's true and measured values, its violation, the observation row).
:func:`physics_step` is ``mj_step`` itself, called as MuJoCo's C
function (a MuJoCo *fatal* error there is not turned into a Python exception, as the bindings
do). The operations are the env's, in its order and without fast-math, so the loop writes the same
numbers (``tests/test_loop_fused.py`` compares whole iterations). Rewards and per-step ``info``
are not computed: a loop that needs them runs the env's own step.

Importing this module imports numba and loads MuJoCo's library into LLVM's symbol table.
"""

from __future__ import annotations

import glob
import os

import llvmlite.binding as llvm
import mujoco
import numba
import numpy as np
from numba import types
from numpy.typing import NDArray

__all__ = ["apply_input", "physics_step", "record_sample"]


def _library() -> str:
    """The MuJoCo library the ``mujoco`` package ships (and its bindings have loaded)."""
    here = os.path.dirname(mujoco.__file__)
    for pattern in ("libmujoco.so*", "libmujoco*.dylib", "mujoco*.dll"):
        found = sorted(glob.glob(os.path.join(here, pattern)))
        if found:
            return found[-1]
    raise ImportError(f"the mujoco package at {here} ships no libmujoco to call from compiled code")


# By symbol name (not a ctypes pointer): the compiled code then caches across processes
llvm.load_library_permanently(_library())
if not llvm.address_of_symbol("mj_step") or not llvm.address_of_symbol("mj_getState"):
    raise ImportError("libmujoco does not export mj_step / mj_getState")
_mj_step = types.ExternalFunction("mj_step", types.void(types.uintp, types.uintp))
_mj_get_state = types.ExternalFunction(
    "mj_getState", types.void(types.uintp, types.uintp, types.voidptr, types.intc)
)
_STATE_TIME = int(mujoco.mjtState.mjSTATE_TIME)


@numba.njit(cache=True, nogil=True)
def physics_step(
    model_address: int, data_address: int, k1: int, dt: float, scratch: NDArray[np.float64]
) -> bool:  # pragma: no cover - jitted
    """``mj_step`` of the env's model and data; whether MuJoCo reset itself in it (its time is
    not ``k1 dt`` after step ``k1 - 1``: the env's own divergence test, less the warning counters,
    which the caller reads after the first step). ``scratch``: one float64."""
    _mj_step(model_address, data_address)
    _mj_get_state(model_address, data_address, scratch.ctypes, _STATE_TIME)
    return abs(scratch[0] - k1 * dt) >= 0.5 * dt


@numba.njit(cache=True, nogil=True)
def apply_input(
    k: int,
    u: NDArray[np.float64],
    torque_limit: NDArray[np.float64],
    joint_index: NDArray[np.intp],
    ctrl: NDArray[np.float64],
    qfrc_applied: NDArray[np.float64],
    disturbance: NDArray[np.float64],
    disturbed: bool,
    applied: NDArray[np.float64],
) -> float:  # pragma: no cover - jitted
    """Clip ``u`` (N·m) into the box, write it to ``ctrl`` and ``applied[k]`` (and the step's
    disturbance to ``qfrc_applied``); return the largest excess over the box (N·m)."""
    excess = 0.0
    for j in range(u.shape[0]):
        x = u[j]
        hi = torque_limit[j]
        a = hi if x > hi else (-hi if x < -hi else x)
        e = abs(x - a)
        if e > excess:
            excess = e
        ctrl[joint_index[j]] = a
        applied[k, j] = a
    if disturbed:
        for j in range(u.shape[0]):
            qfrc_applied[joint_index[j]] = disturbance[k, j]
    return excess


@numba.njit(cache=True, nogil=True)
def record_sample(
    k1: int,
    qpos: NDArray[np.float64],
    qvel: NDArray[np.float64],
    joint_index: NDArray[np.intp],
    position: NDArray[np.float64],
    measured_position: NDArray[np.float64],
    measured_velocity: NDArray[np.float64],
    position_noise: NDArray[np.float64],
    velocity_noise: NDArray[np.float64],
    noisy: bool,
    upper: NDArray[np.float64],
    lower: NDArray[np.float64],
    violation: NDArray[np.float64],
    observation: NDArray[np.float32],
    observation_low: NDArray[np.float32],
    observation_high: NDArray[np.float32],
    q_columns: NDArray[np.intp],
    qd_columns: NDArray[np.intp],
) -> None:  # pragma: no cover - jitted
    """Sample ``k1`` after ``mj_step``: true and measured position and velocity, the largest
    bound violation (rad) and q, qd of observation row ``k1`` (clipped into its box)."""
    n = joint_index.shape[0]
    viol_up = -np.inf
    viol_lo = -np.inf
    for j in range(n):
        q = qpos[joint_index[j]]
        v = qvel[joint_index[j]]
        position[k1, j] = q
        if noisy:
            ym = q + position_noise[k1, j]
            v = v + velocity_noise[k1, j]
        else:
            ym = q
        measured_position[k1, j] = ym
        measured_velocity[k1, j] = v
        d = q - upper[k1, j]
        if d > viol_up:
            viol_up = d
        d = lower[k1, j] - q
        if d > viol_lo:
            viol_lo = d
        o = np.float32(ym)
        lo, hi = observation_low[j], observation_high[j]
        observation[k1, q_columns[j]] = hi if o > hi else (lo if o < lo else o)
        o = np.float32(v)
        lo, hi = observation_low[n + j], observation_high[n + j]
        observation[k1, qd_columns[j]] = hi if o > hi else (lo if o < lo else o)
    viol = viol_up if viol_up > viol_lo else viol_lo
    violation[k1] = viol if viol > 0.0 else 0.0
