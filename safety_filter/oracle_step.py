"""The privileged oracle's read (:class:`~safety_filter.comparators.OracleModel`) for compiled
code: the fused loop (:mod:`agents.loop_kernel`) calls :func:`oracle_read` before each filter
step, as the Python model calls its read.

It calls MuJoCo's C functions by symbol name (as :mod:`panda_ilc_env.physics` does, which loads
the library): the live state is copied into the scratch data with ``mj_getState`` /
``mj_setState`` (``mjSTATE_INTEGRATION``: every input of a forward pass, where the Python read
copies the whole data with ``mj_copyData``: the same forward pass, bit for bit,
``tests/test_oracle_fast.py``), the last input written into its controls, ``mj_forward`` and
``mj_solveM``; then :func:`~safety_filter.comparators.oracle_update`, which both backends run.

Importing this module imports numba.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numba import types
from numpy.typing import NDArray

import panda_ilc_env.physics  # noqa: F401  (loads libmujoco into LLVM's symbol table)
from safety_filter.comparators import OracleArrays, oracle_update
from safety_filter.state import JointState

__all__ = ["oracle_read"]

_mj_get_state: Any = types.ExternalFunction(
    "mj_getState", types.void(types.uintp, types.uintp, types.voidptr, types.intc)
)
_mj_set_state: Any = types.ExternalFunction(
    "mj_setState", types.void(types.uintp, types.uintp, types.voidptr, types.intc)
)
_mj_forward: Any = types.ExternalFunction("mj_forward", types.void(types.uintp, types.uintp))
_mj_solve_m: Any = types.ExternalFunction(
    "mj_solveM",
    types.void(types.uintp, types.uintp, types.voidptr, types.voidptr, types.intc),
)


def oracle_read(
    oa: OracleArrays, st: JointState, sent: NDArray[np.float64]
) -> None:  # pragma: no cover - compiled only
    """The true state, the acceleration under the last input and the gain into ``st`` (the
    Python read of :class:`~safety_filter.comparators.OracleModel` before a step)."""
    m, scratch = oa.model_address, oa.scratch_address
    _mj_get_state(m, oa.live_address, oa.buffer.ctypes, oa.signature)
    _mj_set_state(m, scratch, oa.buffer.ctypes, oa.signature)
    for j in range(oa.dofs.shape[0]):
        oa.scratch_ctrl[oa.dofs[j]] = sent[j, 0]
    _mj_forward(m, scratch)
    _mj_solve_m(m, scratch, oa.minv.ctypes, oa.unit.ctypes, oa.dofs.shape[0])
    oracle_update(oa, st, sent)
