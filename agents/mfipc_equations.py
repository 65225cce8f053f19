"""The equations of the paper's MFIPC (section III.A, eqs. 8-24) as pure, vectorised functions.

Every function works on whole iterations at once: arrays have a leading time axis of length
``T`` (one entry per input sample ``u(k)``, ``k = 0 .. T-1``) and, where joints matter, a trailing
joint axis ``n``; PPDs are scalar per joint and sample (the paper's compact-form linearisation).
Iteration-domain histories carry the iteration on axis 0: ``history[0]`` is the newest.

Index reading (docs/method_mfipc.md): the input of iteration ``i`` is computed once iteration
``i-1`` has finished, from ``y_{i-1}``; the N-iteration-ahead prediction (10) therefore starts
from ``y_{i-1}``, as in (13)-(14), and uses ``Ψ̂_i`` from (17) plus ``N-1`` AR predictions (19).
``Ψ̂(k)`` relates ``Δu(k)`` to ``Δy(k + lead)`` (``lead = 1`` in the paper, eq. 3).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

# Eqs. (17) and (22) are shared with the safety filter's data model: one implementation, one
# NaN rule (safety_filter.ppd); re-exported here so the agent's equations stay in one place.
from safety_filter.ppd import ppd_reset, ppd_reset_mask, ppd_update

__all__ = [
    "ar_coefficient_update",
    "ar_predict",
    "control_increment",
    "control_increment_full",
    "ppd_reset",
    "ppd_reset_mask",
    "ppd_update",
    "prediction_matrix",
    "theta_reset",
]

Array = NDArray[np.float64]


def ar_predict(history: Array, theta: Array, steps: int) -> Array:
    """Eqs. (18)/(19): ``steps`` AR predictions ``Ψ̂_{i+j} = Σ_m θ_m Ψ̂_{i+j-m}``, ``j = 1..steps``.

    Args:
        history: the newest ``n_p`` estimates, newest first: ``history[m] = Ψ̂_{i-m}``
            (shape ``(n_p, ...)``).
        theta: AR coefficients ``θ_1..θ_{n_p}`` on axis 0 (shape ``(n_p, ...)``, broadcastable).
        steps: how many iterations ahead to predict.

    Returns:
        ``(steps, ...)``: ``out[j-1] = Ψ̂_{i+j}``; predictions are fed back as the newest
        history, the standard multi-step AR recursion (the paper's index ``i+j-n_p`` in the
        second term is read as ``i+j-2``).
    """
    n_p = history.shape[0]
    window = list(history)  # newest first
    out = []
    for _ in range(steps):
        nxt = sum(theta[m] * window[m] for m in range(n_p))
        out.append(nxt)
        window = [nxt, *window[:-1]]
    return np.stack(out) if out else np.empty((0, *history.shape[1:]))


def ar_coefficient_update(
    theta: Array, target: Array, regressor: Array, delta: float | Array
) -> Array:
    """Eqs. (20)/(23), read as the normalised-LMS update of the AR coefficients:

    ``θ_i = θ_{i-1} + Φ̂ / (δ + ||Φ̂||²) · (Ψ̂_i - θ_{i-1}ᵀ Φ̂)``, with the regressor
    ``Φ̂ = [Ψ̂_{i-1}, ..., Ψ̂_{i-n_p}]`` (axis 0) and target ``Ψ̂_i``.
    """
    err = target - np.sum(theta * regressor, axis=0)
    return theta + regressor / (delta + np.sum(regressor * regressor, axis=0)) * err


def theta_reset(theta: Array, theta_init: Array, bound: float) -> Array:
    """Eq. (24): ``θ_i = θ_1`` where ``||θ_i|| >= M`` (norm over the AR order, axis 0)."""
    too_big = np.linalg.norm(theta, axis=0) >= bound
    return np.where(too_big, theta_init, theta)


def prediction_matrix(psi: Array) -> Array:
    """Eq. (9): the lower-triangular ``A`` with ``A[j, m] = Ψ_{i+m}`` for ``m <= j``.

    ``psi`` has the N PPDs on axis 0 (``psi[m] = Ψ_{i+m}``) and any trailing axes;
    the result has shape ``(..., N, N)``.
    """
    n = psi.shape[0]
    p = np.moveaxis(psi, 0, -1)  # (..., N)
    a = np.broadcast_to(p[..., None, :], (*p.shape, n)).copy()
    a *= np.tril(np.ones((n, n)))
    return a


def control_increment(psi: Array, error: Array, rho: float, lam: float | Array) -> Array:
    """Eqs. (14)-(15): the first element of ``ΔU_N = ρ Aᵀ E e / (||A||² + λ)``.

    ``||A||²`` is read as the squared Frobenius norm (a scalar: the paper's ``+ λI`` cannot be
    added to a scalar denominator). With ``A`` from :func:`prediction_matrix`,
    ``(AᵀE)[0] = N Ψ_i`` and ``||A||² = Σ_m (N - m) Ψ_{i+m}²``;
    ``error = y_d(k+lead) - y_{i-1}(k+lead)`` (rad).
    Returns ``gᵀ ΔU_N`` (N·m), shape of ``error``.
    """
    n = psi.shape[0]
    weights = (n - np.arange(n, dtype=np.float64)).reshape((n,) + (1,) * (psi.ndim - 1))
    norm2 = np.sum(weights * psi * psi, axis=0)
    return rho * n * psi[0] * error / (norm2 + lam)


def control_increment_full(psi: Array, error: Array, lam: float | Array) -> Array:
    """Eq. (13): the first element of ``ΔU_N = (AᵀA + λI)⁻¹ Aᵀ E e`` at every sample.

    ``lam`` is a number or broadcasts against the trailing axes of ``psi`` (one per joint)."""
    a = prediction_matrix(psi)  # (..., N, N)
    n = a.shape[-1]
    ata = np.swapaxes(a, -1, -2) @ a + np.asarray(lam)[..., None, None] * np.eye(n)
    rhs = np.sum(a, axis=-2)  # Aᵀ E: column sums
    sol = np.linalg.solve(ata, rhs[..., None])[..., 0]
    return sol[..., 0] * error
