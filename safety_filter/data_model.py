"""The paper's data model (eqs. 3, 17, 22) for its literal readings (:mod:`safety_filter.paper`),
built only from data the filter records itself: measured positions (rad), the torques it applied
(N·m) and what it recorded in earlier iterations.

:class:`PPDEstimator` and :class:`IterationDataModel`: eq. 3,
``y_i(k+1) = y_{i-1}(k+1) + Ψ_i(k) Δu_i(k)`` along the iteration axis, with Ψ estimated by
eq. 17 (and the reset of eq. 22) from the two previous iterations.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from safety_filter.errors import ConfigurationError
from safety_filter.ppd import ppd_reset, ppd_update

__all__ = ["IterationDataModel", "PPDEstimator"]


class PPDEstimator:
    """Pseudo-partial-derivative estimate Ψ(k) per time index and joint (paper eq. 17, eq. 22).

    ``Ψ_i(k) = Ψ_{i-1}(k) + η Δu/(μ + Δu²) · (Δy(k+1) - Ψ_{i-1}(k) Δu)``, Δ between the two
    previous iterations; reset to ``psi_initial`` where ``|Ψ| ≤ φ`` or ``|Δu| ≤ φ`` or Ψ is not
    finite (:mod:`safety_filter.ppd`, the implementation the MFIPC agent shares).

    Args:
        horizon: T (steps per iteration).
        n_joints: n.
        psi_initial: Ψ_1 (rad per N·m); the paper's Table I: 0.1.
        eta, mu: step size and regulariser of eq. 17 (paper: 0.65, 0.1).
        phi: reset threshold φ of eq. 22 (the paper gives no value).
    """

    def __init__(
        self,
        horizon: int,
        n_joints: int,
        *,
        psi_initial: float = 0.1,
        eta: float = 0.65,
        mu: float = 0.1,
        phi: float = 1e-5,
    ) -> None:
        if not (psi_initial > 0 and eta > 0 and mu > 0 and phi >= 0):
            raise ConfigurationError(
                "PPD settings must satisfy psi_initial > 0, eta > 0, mu > 0, phi >= 0; got "
                f"{psi_initial}, {eta}, {mu}, {phi}"
            )
        self.psi_initial = float(psi_initial)
        self.eta, self.mu, self.phi = float(eta), float(mu), float(phi)
        self.psi = np.full((horizon, n_joints), self.psi_initial)

    def update(
        self,
        y_prev: NDArray[np.float64],
        u_prev: NDArray[np.float64],
        y_prev2: NDArray[np.float64],
        u_prev2: NDArray[np.float64],
    ) -> None:
        """One iteration of eq. 17 from iterations i-1 (``*_prev``) and i-2 (``*_prev2``);
        outputs ``(T+1, n)`` rad, inputs ``(T, n)`` N·m."""
        du = u_prev - u_prev2
        dy = y_prev[1:] - y_prev2[1:]
        psi = ppd_update(self.psi, du, dy, self.eta, self.mu)
        self.psi = ppd_reset(psi, du, self.psi_initial, self.phi)


class IterationDataModel:
    """Eq. 3: predicts ``y_i(k+j)`` from iteration i-1 with ``Ψ`` from :class:`PPDEstimator`.

    ``y_i(k+j) = y_{i-1}(k+j) + Ψ(k+j-1)·(u - u_{i-1}(k+j-1))``, the current input u held over
    the j steps (the only reading of eq. 3 that makes a j-step prediction affine in u(k)).
    """

    def __init__(self, horizon: int, n_joints: int, **ppd: float) -> None:
        self.horizon, self.n = int(horizon), int(n_joints)
        self.ppd = PPDEstimator(horizon, n_joints, **ppd)
        self.y_prev: NDArray[np.float64] | None = None
        self.u_prev: NDArray[np.float64] | None = None
        self._older: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None

    def start_iteration(self, y0: NDArray[np.float64]) -> None:
        """Before the first iteration the "previous iteration" is the start pose held at rest."""
        if self.y_prev is None:
            self.y_prev = np.broadcast_to(y0, (self.horizon + 1, self.n)).copy()
            self.u_prev = np.zeros((self.horizon, self.n))

    def end_iteration(self, y: NDArray[np.float64], u: NDArray[np.float64]) -> None:
        """Store the finished iteration (measured outputs, applied inputs) and run eq. 17."""
        if self.y_prev is None or self.u_prev is None:
            raise RuntimeError("IterationDataModel.end_iteration() before start_iteration()")
        y = np.where(np.isfinite(y), y, self.y_prev)
        u = np.where(np.isfinite(u), u, self.u_prev)
        self.ppd.update(y, u, self.y_prev, self.u_prev)
        self._older = (self.y_prev, self.u_prev)
        self.y_prev, self.u_prev = y.copy(), u.copy()

    def predict(self, k: int, j: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(y0, g)`` with ``ŷ_i(k+j) = y0 + g·u`` (rad, rad per N·m), shape ``(n,)`` each."""
        if self.y_prev is None or self.u_prev is None:
            raise RuntimeError("IterationDataModel.predict() before start_iteration()")
        kk = min(k + j, self.horizon)
        ku = min(k + j - 1, self.horizon - 1)
        g = self.ppd.psi[ku]
        return self.y_prev[kk] - g * self.u_prev[ku], g
