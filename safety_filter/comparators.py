"""A privileged comparator of the DHI-CBF filter: the same rows on the true MuJoCo state.

:class:`OracleModel` -- PRIVILEGED: the joint model of the default filter
(:class:`~safety_filter.model.JointModel`) read from the simulator before every step: the true
state, the true acceleration under the last input, the true input gain (diagonal of M⁻¹) and no
margins. The default filter's rows on it (``DHICBFFilter(..., model=OracleModel(...))``,
:class:`OracleModelFactory`) are the yardstick of how much the data-driven model costs. A real
robot cannot run it. The paper's own method and IL-CBF are :mod:`safety_filter.paper`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import mujoco
import numpy as np

from safety_filter.core import DHICBFFilter
from safety_filter.model import StepArrays
from safety_filter.options import options_from
from safety_filter.state import COUNTERS, StepResult

__all__ = ["OracleModel", "OracleModelFactory"]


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
        b = self._minv[np.arange(self.n), idx]
        st.b[:], st.b_low[:], st.b_high[:] = b, b, b
        if gain_only:
            return
        st.q[:], st.v[:] = live.qpos[idx], live.qvel[idx]
        acc = s.qacc[idx]
        st.a[:] = acc
        for row in (st.margin_q, st.margin_v, st.margin_y):
            row[:] = 0.0
        c = acc - b * self.arrays.sent[:, 0]
        np.maximum(self._seen_max, c, out=self._seen_max)
        np.minimum(self._seen_min, c, out=self._seen_min)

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
