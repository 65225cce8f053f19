"""The privileged comparison for the task-space filter: MuJoCo's true M(q), as a model-based
filter (OSCBF-like) would use it.

:class:`MujocoOracleGain` has the interface of
:class:`~safety_filter.coupled_model.CoupledGainModel` (``row_interval``, ``residual_upper``,
``record``, ...) but reads the inertia matrix of the simulator's current state every step
(``mj_fullM`` on a private ``MjData``): ``G = M(q)⁻¹`` with a 1 % interval for the one-step
change of q, and the input-independent acceleration ``M⁻¹(qfrc_passive − qfrc_bias)`` ± the
dry friction ``M⁻¹·frictionloss`` as the residual. It is not a data model: it exists to show
what the identified model costs against the dynamics a user would take from a URDF.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from safety_filter.coupled_model import certain_deceleration

__all__ = ["MujocoOracleGain"]


class MujocoOracleGain:
    """G = M(q)⁻¹ read from a running MuJoCo simulation (privileged).

    Args:
        model, data: the simulator's ``MjModel`` and the ``MjData`` it steps (read only).
        dofs: the controlled joints' dof indices.
        relative: the interval's half-width relative to |G| per entry.
    """

    def __init__(
        self, model: Any, data: Any, dofs: NDArray[np.intp], relative: float = 0.01
    ) -> None:
        import mujoco

        self._mj = mujoco
        self.model, self.data = model, data
        self._own = mujoco.MjData(model)
        self.dofs = np.asarray(dofs, dtype=np.intp)
        self.n = int(self.dofs.size)
        self.relative = float(relative)
        self.identified = np.ones(self.n, dtype=bool)
        self.noise = np.zeros(self.n)
        self.version = 0
        self._m = np.zeros((model.nv, model.nv))
        self._stamp = -1.0

    def _update(self) -> None:
        d = self.data
        if d.time == self._stamp:
            return
        self._stamp = d.time
        own, mj = self._own, self._mj
        own.qpos[:], own.qvel[:] = d.qpos, d.qvel
        mj.mj_forward(self.model, own)
        mj.mj_fullM(self.model, own, self._m)
        sel = np.ix_(self.dofs, self.dofs)
        g = np.linalg.inv(self._m)[sel]
        self.g_mid = g
        self.g_rad = self.relative * np.abs(g) + 1e-9
        r = (np.linalg.inv(self._m) @ (own.qfrc_passive - own.qfrc_bias))[self.dofs]
        fric = np.abs(g) @ np.asarray(self.model.dof_frictionloss)[self.dofs]
        self.c_max, self.c_min = r + fric, r - fric

    def row_interval(
        self, c: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(g_lo, g_hi)`` of ``g = cᵀ M(q)⁻¹`` for rows c (R, n)."""
        self._update()
        mid, rad = c @ self.g_mid, np.abs(c) @ self.g_rad
        return mid - rad, mid + rad

    def row_model(
        self,
        c: NDArray[np.float64],
        u_min: NDArray[np.float64],
        u_max: NDArray[np.float64],
        critical: int | None = None,
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], None, NDArray[np.float64]]:
        """As :meth:`safety_filter.coupled_model.CoupledGainModel.row_model`, from M(q)."""
        g_lo, g_hi = self.row_interval(c)
        return g_lo, g_hi, None, certain_deceleration(g_lo, g_hi, u_min, u_max)

    def residual_upper(self, c: NDArray[np.float64]) -> NDArray[np.float64]:
        """Upper bound of ``c·r`` (R,)."""
        self._update()
        return np.maximum(c * self.c_max, c * self.c_min).sum(axis=1)

    # the data model's life cycle: nothing to learn
    def start_iteration(self) -> None:
        """Nothing to do (no record)."""

    def record(self, position: Any, u: Any) -> bool:
        """Nothing to learn; False."""
        return False

    def observe_next(self, position: Any) -> None:
        """Nothing to do."""

    def end_iteration(self) -> bool:
        """Nothing to learn; False."""
        return False
