"""A privileged comparator of the DHI-CBF filter: the same rows on the true MuJoCo state.

:class:`OracleModel` -- PRIVILEGED: the joint model of the default filter
(:class:`~safety_filter.model.JointModel`) read from the simulator before every step: the true
state, the true acceleration under the last input, the true input gain (diagonal of M⁻¹) and no
margins. The default filter's rows on it (``DHICBFFilter(..., model=OracleModel(...))``,
:class:`OracleModelFactory`) are the yardstick of how much the data-driven model costs. A real
robot cannot run it. The paper's own method and IL-CBF are :mod:`safety_filter.paper`.

On the fused loop (:mod:`agents.loop`) the oracle's read runs compiled before each filter step
(:func:`safety_filter.oracle_step.oracle_read`: MuJoCo's C functions on the same live state, then
:func:`oracle_update`, the part both backends share), bit for bit with the Python read
(``tests/test_oracle_fast.py``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import mujoco
import numpy as np
from numpy.typing import NDArray

from safety_filter.backends import resolve_backend
from safety_filter.compilation import kernel
from safety_filter.core import DHICBFFilter
from safety_filter.model import StepArrays
from safety_filter.options import options_from
from safety_filter.state import COUNTERS, JointState, StepResult

__all__ = ["OracleArrays", "OracleModel", "OracleModelFactory", "oracle_update"]


class OracleArrays(NamedTuple):
    """What the oracle's read works on (:meth:`OracleModel.loop_arrays`): MuJoCo's model, the
    live data and a scratch copy by address, and numpy views of their arrays (n controlled
    joints, nv degrees of freedom)."""

    model_address: int
    live_address: int
    scratch_address: int
    signature: int
    """``mjSTATE_INTEGRATION``: what copies the live state into the scratch data."""
    buffer: NDArray[np.float64]
    """The state of that signature (``mj_stateSize`` floats)."""
    dofs: NDArray[np.intp]
    """(n,) the joints' dof (and qpos, ctrl) indices, 0-based."""
    unit: NDArray[np.float64]
    """(n, nv) unit rows at the joints' dofs."""
    minv: NDArray[np.float64]
    """(n, nv) M⁻¹ applied to ``unit`` (the read's output)."""
    live_qpos: NDArray[np.float64]
    live_qvel: NDArray[np.float64]
    scratch_ctrl: NDArray[np.float64]
    scratch_qacc: NDArray[np.float64]
    seen_max: NDArray[np.float64]
    """(n,) the largest residual acceleration seen (rad/s²)."""
    seen_min: NDArray[np.float64]
    """(n,) the smallest."""


@kernel
def oracle_update(oa: OracleArrays, st: JointState, sent: NDArray[np.float64]) -> None:
    """After the scratch data's forward pass at the live state under the last input (``sent``
    column 0) and ``mj_solveM``: the true state, acceleration and gain into the step's joint
    state, no margins, and the residual's extremes."""
    for j in range(oa.dofs.shape[0]):
        i = oa.dofs[j]
        b = oa.minv[j, i]
        st.b[j], st.b_low[j], st.b_high[j] = b, b, b
        st.q[j], st.v[j] = oa.live_qpos[i], oa.live_qvel[i]
        acc = oa.scratch_qacc[i]
        st.a[j] = acc
        st.margin_q[j], st.margin_v[j], st.margin_y[j] = 0.0, 0.0, 0.0
        c = acc - b * sent[j, 0]
        hi, lo = oa.seen_max[j], oa.seen_min[j]  # numpy's maximum / minimum (NaN wins)
        oa.seen_max[j] = hi if (hi >= c or hi != hi) else c
        oa.seen_min[j] = lo if (lo <= c or lo != lo) else c


class OracleModel:
    """PRIVILEGED joint model from the live MuJoCo state (a real robot cannot run it).

    Before each step: q, v from ``data``; a, the acceleration under the input applied last,
    from a forward pass of a scratch copy at the current state; b = diag(M⁻¹) of the controlled
    joints (the instantaneous gain; coupling through the other joints' inputs is left out, as
    in the default filter's diagonal rows); no margins. The residual bounds of the plan are the
    largest residual accelerations seen so far (exact, not estimated).

    Args:
        model, data: the simulator's MjModel and the *live* MjData (read, never written).
        joint_ids: controlled joints, 1-based.
    """

    observes = False
    delay = 0

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, joint_ids: Sequence[int]):
        self._m, self._live = model, data
        self._scratch = mujoco.MjData(model)
        self._idx = np.asarray(joint_ids, dtype=np.intp) - 1
        n = int(self._idx.size)
        self.n = n
        self._unit = np.zeros((n, model.nv))
        self._unit[np.arange(n), self._idx] = 1.0
        self._minv = np.zeros((n, model.nv))
        self._seen_max, self._seen_min = np.zeros(n), np.zeros(n)
        self.c_max, self.c_min = np.zeros(n), np.zeros(n)
        self.c_max_receding, self.c_min_receding = np.zeros(n), np.zeros(n)
        self.arrays: StepArrays | None = None
        self._oa: OracleArrays | None = None

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_oa"] = None  # addresses and views of this process's MuJoCo data
        return state

    def bind(self, arrays: StepArrays) -> None:
        """Take the step's state; the gain interval is the true gain at the live state."""
        self.arrays = arrays
        self._read(gain_only=True)

    def _read(self, gain_only: bool = False) -> None:
        assert self.arrays is not None
        st, m, s, live, idx = self.arrays.joint, self._m, self._scratch, self._live, self._idx
        mujoco.mj_copyData(s, m, live)
        if not gain_only:
            s.ctrl[idx] = self.arrays.sent[:, 0]
        mujoco.mj_forward(m, s)
        mujoco.mj_solveM(m, s, self._minv, self._unit)
        if gain_only:
            b = self._minv[np.arange(self.n), idx]
            st.b[:], st.b_low[:], st.b_high[:] = b, b, b
            return
        oracle_update(self.loop_arrays(), st, self.arrays.sent)

    def loop_arrays(self) -> OracleArrays:
        """The read's arrays for compiled code (:func:`safety_filter.oracle_step.oracle_read`;
        views of the live and scratch data, which the read writes through); built once."""
        if self._oa is not None:
            return self._oa
        m, s, live = self._m, self._scratch, self._live
        sig = int(mujoco.mjtState.mjSTATE_INTEGRATION)
        self._oa = OracleArrays(
            int(m._address), int(live._address), int(s._address), sig,
            np.zeros(mujoco.mj_stateSize(m, sig)), self._idx,
            self._unit, self._minv, live.qpos, live.qvel, s.ctrl, s.qacc, self._seen_max,
            self._seen_min,
        )  # fmt: skip
        return self._oa

    def start_iteration(self, record_length: int) -> None:
        """Nothing to record (the state is read every step)."""
        assert self.arrays is not None
        c = self.arrays.counters
        c[COUNTERS.capacity] = 0
        c[COUNTERS.recorded] = 0
        c[COUNTERS.observed] = 0
        c[COUNTERS.refit_every] = 0
        c[COUNTERS.delay] = 0

    def before_step(self, has_velocity: bool) -> None:
        """The true state and the acceleration under the last input, from the simulator."""
        self._read()

    def after_step(self, result: StepResult) -> bool:
        """Nothing to learn within an iteration."""
        return False

    def observe_next(self, ys: list[float]) -> None:
        """Not needed: the state is read from the simulator."""

    def end_iteration(self) -> bool:
        """The residual bounds of the next plan: the largest residuals seen (in either direction
        of motion, so they bound both)."""
        self.c_max[:], self.c_min[:] = self._seen_max, self._seen_min
        self.c_max_receding[:], self.c_min_receding[:] = self._seen_max, self._seen_min
        return True

    def abandon_iteration(self) -> None:
        """Nothing to drop."""

    def summary(self) -> dict[str, Any]:
        """b, and no noise (the state is exact)."""
        assert self.arrays is not None
        return {
            "b": self.arrays.joint.b.copy(),
            "noise": np.zeros(self.n),
            "resolution": np.zeros(self.n),
            "identified": np.ones(self.n, dtype=bool),
        }


class OracleModelFactory:
    """Picklable factory of the default filter on :class:`OracleModel` (privileged) from an
    unwrapped PandaILC-v0 env; ``kwargs`` are :class:`~safety_filter.core.DHICBFFilter`
    options (validated now)."""

    def __init__(self, **kwargs: Any) -> None:
        self.options = options_from(kwargs)
        self.backend: str = resolve_backend(self.options.backend)
        """The backend of the filters it builds (read by the wrapper before its first reset)."""

    def __call__(self, base: Any) -> DHICBFFilter:
        tl = np.asarray(base.torque_limit, dtype=np.float64)
        return DHICBFFilter(
            base.n_joints,
            base.dt,
            -tl,
            tl,
            options=self.options,
            model=OracleModel(base.model, base.data, base.joint_ids),
        )
