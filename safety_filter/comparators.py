"""Comparators of the DHI-CBF filter: the paper's IL-CBF and a privileged model-based oracle.

* :class:`ILCBFFilter` -- the iteration-domain first-order CBF of Definition 3 / eq. 7, our
  reading of the paper's comparator (its ref. [17] could not be identified):
  ``Θ(y_i(k+1)) - Θ(y_{i-1}(k+1)) ≥ -α Θ(y_{i-1}(k+1))`` enforced at step k of iteration i, with
  ``y_i(k+1)`` predicted by eq. 3 / eq. 17. It is :class:`~safety_filter.core.DHICBFFilter` with
  ``reading="iteration"`` and ``order=1``.
* :class:`OracleModel` -- PRIVILEGED: the joint model of the default filter
  (:class:`~safety_filter.model.JointModel`) read from the simulator: the true state, the true
  acceleration under the last input, the true input gain (diagonal of M⁻¹) and no margins. The
  default filter's rows on it (``DHICBFFilter(..., model=OracleModel(...))``,
  :class:`OracleModelFactory`) are the yardstick of how much the data-driven model costs.
* :class:`OracleHOCBFFilter` -- PRIVILEGED, on the previous design: the same barrier as the
  "predictive" reading, but the one-step map from u(k) to y(k+1) is computed exactly from the
  true MuJoCo dynamics (it steps copies of the simulator's state), coupled rows through
  proxsuite. A real robot cannot run either oracle.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import mujoco
import numpy as np
from numpy.typing import ArrayLike, NDArray

from safety_filter.barrier import Alpha
from safety_filter.errors import ConfigurationError
from safety_filter.model import JointLists
from safety_filter.v1 import DHICBFFilterV1 as DHICBFFilter
from safety_filter.v1 import FilterFactoryV1 as FilterFactory

__all__ = [
    "ILCBFFactory",
    "ILCBFFilter",
    "OracleFactory",
    "OracleHOCBFFilter",
    "OracleModel",
    "OracleModelFactory",
]


class ILCBFFilter(DHICBFFilter):
    """IL-CBF (Definition 3, eq. 7): first-order CBF along the iteration axis, α = 0.4 default.

    Args:
        n_joints, dt, u_min, u_max: as :class:`~safety_filter.core.DHICBFFilter`.
        alpha: the class-K function of eq. 7 (constant or callable; α(r) < r needs α < 1).
        **kwargs: other :class:`~safety_filter.core.DHICBFFilter` options (ppd_options, solver).
    """

    def __init__(
        self,
        n_joints: int,
        dt: float,
        u_min: ArrayLike,
        u_max: ArrayLike,
        *,
        alpha: Alpha = 0.4,
        **kwargs: Any,
    ) -> None:
        super().__init__(
            n_joints, dt, u_min, u_max, order=1, alpha=alpha, reading="iteration", **kwargs
        )


class OracleHOCBFFilter(DHICBFFilter):
    """PRIVILEGED model-based discrete-time HOCBF: the "predictive" barrier with the exact
    one-step map ``y(k+1) = y0 + G u`` from MuJoCo (G by finite differences of copies of the
    live state, so inertial coupling between joints is included and the QP is coupled).

    Args:
        model, data: the simulator's MjModel and the *live* MjData (read, never written).
        joint_ids: controlled joints, 1-based.
        delta: finite-difference step (N·m); dry friction makes the map only piecewise affine,
            the difference is taken around the clipped nominal.
        **kwargs: :class:`~safety_filter.core.DHICBFFilter` options (n_joints, dt, box, order,
            alpha...).
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        data: mujoco.MjData,
        joint_ids: Sequence[int],
        *,
        delta: float = 0.05,
        **kwargs: Any,
    ) -> None:
        kwargs.setdefault("reading", "predictive")
        super().__init__(**kwargs)
        self._m, self._live = model, data
        self._scratch = mujoco.MjData(model)
        self._idx = np.asarray(joint_ids, dtype=np.intp) - 1
        self.delta = float(delta)
        self._u_lin = np.zeros(self.n)

    def filter(
        self, k: int, nominal: Any, position: Any, velocity: Any = None
    ) -> tuple[NDArray[np.float64], Any]:
        """As :meth:`DHICBFFilter.filter`; the nominal sets the linearisation point."""
        try:
            self._u_lin = np.clip(np.asarray(nominal, dtype=np.float64), self.u_min, self.u_max)
            self._u_lin = self._u_lin.reshape(self.n)
        except ValueError:
            self._u_lin = np.zeros(self.n)
        if not np.isfinite(self._u_lin).all():
            self._u_lin = np.zeros(self.n)
        return super().filter(k, nominal, position, velocity)

    def _step_with(self, u: NDArray[np.float64]) -> NDArray[np.float64]:
        m, s = self._m, self._scratch
        mujoco.mj_copyData(s, m, self._live)
        s.ctrl[self._idx] = u
        mujoco.mj_step(m, s)
        return s.qpos[self._idx].copy()

    def _predict_next(
        self, y: NDArray[np.float64], v: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        # Linearise at the previous applied input when there is one: riding a bound the safe
        # input changes little from step to step, the nominal may be far from it.
        u0 = self._u_lin if self._u_last is None or self._k_last < 0 else self._u_last
        y_base = self._step_with(u0)
        n = self.n
        g = np.empty((n, n))
        for j in range(n):
            du = self.delta if u0[j] + self.delta <= self.u_max[j] else -self.delta
            u1 = u0.copy()
            u1[j] += du
            g[:, j] = (self._step_with(u1) - y_base) / du
        # Predict from the measured y(k) (what the barrier history uses) plus the exact increment.
        y0 = y + (y_base - self._live.qpos[self._idx]) - g @ u0
        return y0, g


class ILCBFFactory(FilterFactory):
    """Picklable factory of :class:`ILCBFFilter` from an unwrapped PandaILC-v0 env (options
    validated at construction)."""

    core_class = ILCBFFilter


class OracleFactory(FilterFactory):
    """Picklable factory of :class:`OracleHOCBFFilter` (privileged) from an unwrapped env
    (options validated at construction)."""

    core_class = OracleHOCBFFilter

    def _probe(self) -> None:
        opts = dict(self.kwargs)
        delta = opts.pop("delta", 0.05)
        if not (isinstance(delta, int | float) and np.isfinite(delta) and delta > 0):
            raise ConfigurationError(f"delta must be a number > 0 N·m, got {delta!r}")
        opts.setdefault("reading", "predictive")
        DHICBFFilter(1, 1e-3, -1.0, 1.0, **opts)

    def __call__(self, base: Any) -> OracleHOCBFFilter:
        tl = np.asarray(base.torque_limit, dtype=np.float64)
        return OracleHOCBFFilter(
            base.model,
            base.data,
            base.joint_ids,
            n_joints=base.n_joints,
            dt=base.dt,
            u_min=-tl,
            u_max=tl,
            **self.kwargs,
        )


class OracleModel(JointLists):
    """PRIVILEGED joint model from the live MuJoCo state (a real robot cannot run it).

    Per step: q, v from ``data``; a, the acceleration under the input applied last, from a
    forward pass of a scratch copy at the current state; b = diag(M⁻¹) of the controlled joints
    (the instantaneous gain; coupling through the other joints' inputs is left out, as in the
    default filter's diagonal rows); no margins. The residual bounds of the plan are the largest
    residual accelerations seen so far (exact, not estimated).

    Args:
        model, data: the simulator's MjModel and the *live* MjData (read, never written).
        joint_ids: controlled joints, 1-based.
    """

    delay = 0

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, joint_ids: Sequence[int]):
        self._m, self._live = model, data
        self._scratch = mujoco.MjData(model)
        self._idx = np.asarray(joint_ids, dtype=np.intp) - 1
        n = int(self._idx.size)
        JointLists.__init__(self, n, 1.0, 1.0)  # the gain is read from the state below
        self._unit = np.zeros((n, model.nv))
        self._unit[np.arange(n), self._idx] = 1.0
        self._minv = np.zeros((n, model.nv))
        self._seen_max = [0.0] * n
        self._seen_min = [0.0] * n
        self._gain_from_state()

    def _gain_from_state(self) -> None:
        m, s = self._m, self._scratch
        mujoco.mj_copyData(s, m, self._live)
        mujoco.mj_forward(m, s)
        mujoco.mj_solveM(m, s, self._minv, self._unit)
        b = self._minv[np.arange(self.n), self._idx].tolist()
        self.b_low[:] = b
        self.b_high[:] = b

    def start_iteration(self, record_length: int) -> None:
        """Nothing to prepare (the state is read every step)."""

    def observe(self, ys: list[float], vs: list[float] | None, sent: list[list[float]]) -> None:
        """The true state and the acceleration under the last input, from the simulator."""
        m, s, live, idx = self._m, self._scratch, self._live, self._idx
        mujoco.mj_copyData(s, m, live)
        s.ctrl[idx] = [sj[0] for sj in sent]
        mujoco.mj_forward(m, s)
        mujoco.mj_solveM(m, s, self._minv, self._unit)
        b = self._minv[np.arange(self.n), idx]
        self.q[:] = live.qpos[idx].tolist()
        self.v[:] = live.qvel[idx].tolist()
        acc = s.qacc[idx]
        self.a[:] = acc.tolist()
        self.b_low[:] = b.tolist()
        self.b_high[:] = self.b_low
        for j in range(self.n):
            c = float(acc[j]) - float(b[j]) * sent[j][0]
            self._seen_max[j] = max(self._seen_max[j], c)
            self._seen_min[j] = min(self._seen_min[j], c)

    def record(self, ys: list[float], u: list[float]) -> bool:
        """Nothing to learn within an iteration."""
        return False

    def observe_next(self, ys: list[float]) -> None:
        """Not needed: the state is read from the simulator."""

    def end_iteration(self) -> bool:
        """The residual bounds of the next plan: the largest residuals seen."""
        self.c_max[:] = self._seen_max
        self.c_min[:] = self._seen_min
        # the residuals seen in either direction of motion bound both
        self.c_max_receding[:] = self._seen_max
        self.c_min_receding[:] = self._seen_min
        return True

    def abandon_iteration(self) -> None:
        """Nothing to drop."""

    def summary(self) -> dict[str, Any]:
        """b, and no noise (the state is exact)."""
        return {
            "b": np.array(self.b_low),
            "noise": np.zeros(self.n),
            "resolution": np.zeros(self.n),
            "identified": np.ones(self.n, dtype=bool),
        }


class OracleModelFactory:
    """Picklable factory of the default filter on :class:`OracleModel` (privileged) from an
    unwrapped PandaILC-v0 env; ``kwargs`` are :class:`~safety_filter.core.DHICBFFilter`
    options."""

    def __init__(self, **kwargs: Any) -> None:
        from safety_filter.core import DHICBFFilter as Core

        self.kwargs = kwargs
        Core(1, 1e-3, -1.0, 1.0, **kwargs)  # validates the options now

    def __call__(self, base: Any) -> Any:
        from safety_filter.core import DHICBFFilter as Core

        tl = np.asarray(base.torque_limit, dtype=np.float64)
        return Core(
            base.n_joints,
            base.dt,
            -tl,
            tl,
            model=OracleModel(base.model, base.data, base.joint_ids),
            **self.kwargs,
        )
