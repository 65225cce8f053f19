"""The paper's pseudo-partial-derivative (PPD) estimator: eq. (17) and its reset, eq. (22).

One implementation, used by the filter's iteration-domain data model
(:class:`safety_filter.data_model.PPDEstimator`) and by the MFIPC agent
(:mod:`agents.mfipc_equations` re-exports it). It lives here because the layering is
agents → safety_filter: the filter must not import the agents.

Arrays are vectorised over any shape (in practice ``(T, n)``: one PPD per input sample and
joint). ``Δu`` in N·m, ``Δy`` in rad, PPDs in rad/(N·m).

Non-finite values: a ``Ψ̂`` that comes out of (17) as NaN or ±inf (a NaN or an infinity in
``Δu``, ``Δy`` or the previous estimate) is reset to ``Ψ̂_1`` by :func:`ppd_reset`, exactly like
a degenerate one (``|Ψ̂| <= φ`` or ``|Δu| <= φ``). A NaN PPD would otherwise poison the AR
coefficients (23), the predictions (19) and every later control increment at that sample; the
reset makes one bad sample cost one iteration of learning at that sample, nothing more.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

__all__ = ["ppd_reset", "ppd_reset_mask", "ppd_update"]

Array = NDArray[np.float64]


def ppd_update(psi_prev: Array, du: Array, dy: Array, eta: float, mu: float) -> Array:
    """Eq. (17): ``Ψ̂_i = Ψ̂_{i-1} + η Δu / (μ + Δu²) · (Δy - Ψ̂_{i-1} Δu)``.

    ``du = u_{i-1}(k) - u_{i-2}(k)`` (N·m, the applied inputs) and
    ``dy = y_{i-1}(k + lead) - y_{i-2}(k + lead)`` (rad, ``lead = 1`` in the paper's eq. 3);
    PPDs in rad/(N·m). Non-finite inputs give a non-finite result (no masking here: that is
    the reset's job, :func:`ppd_reset`).
    """
    # An infinite Δu gives inf/inf = NaN here; that is expected (the reset handles it), so
    # numpy's warning about it would only be noise.
    with np.errstate(invalid="ignore", over="ignore"):
        return psi_prev + eta * du / (mu + du * du) * (dy - psi_prev * du)


def ppd_reset_mask(psi: Array, du: Array, phi: float) -> NDArray[np.bool_]:
    """Where reset (22) applies: ``|Ψ̂_i| <= φ`` or ``|Δu| <= φ``, or ``Ψ̂_i`` is not finite."""
    return (np.abs(psi) <= phi) | (np.abs(du) <= phi) | ~np.isfinite(psi)


def ppd_reset(psi: Array, du: Array, psi_init: Array | float, phi: float) -> Array:
    """Eq. (22): ``Ψ̂_i = Ψ̂_1`` where :func:`ppd_reset_mask` holds, else unchanged (a new array).

    ``psi_init`` is ``Ψ̂_1`` (rad/(N·m)), a number or broadcastable against ``psi``.
    """
    return np.where(ppd_reset_mask(psi, du, phi), psi_init, psi)
