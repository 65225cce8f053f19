"""MuJoCo's ``mj_step`` for compiled code (the optional extra ``[fast]``): the physics between a
compiled loop's input and its sample (:mod:`agents.loop_kernel`).

:func:`physics_step` calls MuJoCo's C ``mj_step`` by symbol name (LLVM resolves it in the library
the ``mujoco`` package ships), so compiled code that calls it caches across processes. A MuJoCo
*fatal* error there is not turned into a Python exception (the bindings do that around their own
calls); instabilities are warnings and auto-resets, which the caller detects from MuJoCo's time.

Importing this module imports numba and loads MuJoCo's library into LLVM's symbol table.
"""

from __future__ import annotations

import glob
import os
from typing import Any, NamedTuple

import llvmlite.binding as llvm
import mujoco
import numpy as np
from numba import types
from numpy.typing import NDArray

__all__ = ["Physics", "physics_step"]


class Physics(NamedTuple):
    """The MuJoCo model and data of the env, by address, and its control period."""

    model_address: int
    data_address: int
    dt: float
    """s; MuJoCo's time must be ``k dt`` after step k (else it reset itself)."""
    scratch: NDArray[np.float64]
    """One float64 for MuJoCo's time."""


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
_mj_step: Any = types.ExternalFunction("mj_step", types.void(types.uintp, types.uintp))
_mj_get_state: Any = types.ExternalFunction(
    "mj_getState", types.void(types.uintp, types.uintp, types.voidptr, types.intc)
)
_STATE_TIME = int(mujoco.mjtState.mjSTATE_TIME)


def physics_step(sim: Physics, k1: int) -> bool:  # pragma: no cover - compiled only
    """``mj_step`` of the env's model and data; whether MuJoCo reset itself in it (its time is
    not ``k1 dt`` after step ``k1 - 1``: the env's own divergence test, less the warning
    counters, which the caller reads after the first step)."""
    _mj_step(sim.model_address, sim.data_address)
    _mj_get_state(sim.model_address, sim.data_address, sim.scratch.ctypes, _STATE_TIME)
    return abs(sim.scratch[0] - k1 * sim.dt) >= 0.5 * sim.dt
