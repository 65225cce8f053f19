"""The QP of eq. 30: ``min ½‖u - Ξ‖²`` s.t. ``A u + b ≥ 0`` (one Γ_m row per bound per joint) and
``u_min ≤ u ≤ u_max``.

Two solvers, and a fallback when the rows and the box cannot both hold:

* :func:`solve_separable` -- exact closed form when every row involves one joint only (the
  data-driven models are diagonal): per joint the feasible set is an interval, the answer is
  the nominal clipped to it. Infeasible joints get the input in the box that maximises their
  worst row (a 1-D max-min of lines: a box end or the crossing of the upper and lower rows).
* :func:`project_interval` / :func:`balance_rows` -- one joint of the same QP on floats, for the
  filter's step (:mod:`safety_filter.step`), with the max-min fallback when the rows cross.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from safety_filter.compilation import kernel

__all__ = [
    "FEAS_TOL",
    "QPSolution",
    "balance_rows",
    "maxmin_separable",
    "project_interval",
    "solve_separable",
]

FEAS_TOL = 1e-9
"""Tolerance of the constraint check on normalised rows (|a| = 1, so in N·m)."""


@dataclass(frozen=True)
class QPSolution:
    """Result of one filter QP.

    Attributes:
        u: the input to apply (N·m), finite and inside the box.
        status: "optimal" (all constraints hold), "infeasible" (max-min fallback applied) or
            "unconstrained" (no active row).
        active: per row, whether the constraint is binding at ``u``.
        residual: per row, ``A u + b`` (≥ 0 means satisfied), in the rows' own units.
        solver: "exact" (closed form), "proxsuite" or "exact-diag" (fallback after proxsuite).
        fallback: True when the rows could not all be satisfied inside the box.
        iterations: proxsuite iterations (0 for the closed form).
    """

    u: NDArray[np.float64]
    status: str
    active: NDArray[np.bool_]
    residual: NDArray[np.float64]
    solver: str
    fallback: bool
    iterations: int = 0


def maxmin_separable(
    a: NDArray[np.float64],
    b: NDArray[np.float64],
    u_min: NDArray[np.float64],
    u_max: NDArray[np.float64],
) -> NDArray[np.float64]:
    """Per joint, the u in ``[u_min, u_max]`` that maximises ``min(a[0]u + b[0], a[1]u + b[1])``.

    ``a``, ``b``: ``(2, n)`` (row 0 the upper-bound row, row 1 the lower-bound row of each joint;
    a disabled row has ``b = +inf``). The maximiser of a concave piecewise-linear function on an
    interval is a box end or the crossing of the two lines.
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        x = (b[1] - b[0]) / (a[0] - a[1])
    x = np.where(np.isfinite(x), x, u_min)
    cands = np.stack([u_min, u_max, np.minimum(np.maximum(x, u_min), u_max)])  # (3, n)
    with np.errstate(invalid="ignore"):
        vals = np.minimum(a[0] * cands + b[0], a[1] * cands + b[1])
    vals = np.where(np.isnan(vals), np.inf, vals)
    best = np.argmax(vals, axis=0)
    return cands[best, np.arange(cands.shape[1])]


def solve_separable(
    nominal: NDArray[np.float64],
    a: NDArray[np.float64],
    b: NDArray[np.float64],
    u_min: NDArray[np.float64],
    u_max: NDArray[np.float64],
    enabled: NDArray[np.bool_],
) -> QPSolution:
    """Exact solution of the QP when each row involves one joint: ``a[r, j]·u[j] + b[r, j] ≥ 0``.

    Args:
        nominal: Ξ (N·m), shape (n,).
        a, b: row coefficients, shape (2, n): row 0 the upper-bound rows, row 1 the lower ones.
        u_min, u_max: the box (N·m), shape (n,).
        enabled: (2, n) rows to enforce (a missing bound disables its row).
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        x = -b / a
    pos = enabled & (a > 0)
    neg = enabled & (a < 0)
    lo = np.maximum(u_min, np.where(pos, x, -np.inf).max(axis=0))
    hi = np.minimum(u_max, np.where(neg, x, np.inf).min(axis=0))
    flat_bad = (enabled & (a == 0) & (b < 0)).any(axis=0)  # violated whatever u is
    infeasible = (lo > hi) | flat_bad
    u = np.minimum(np.maximum(nominal, lo), hi)
    fallback = bool(infeasible.any())
    if fallback:
        mm = maxmin_separable(a, np.where(enabled, b, np.inf), u_min, u_max)
        u = np.where(infeasible, mm, u)
    u = np.minimum(np.maximum(u, u_min), u_max)
    residual = np.where(enabled, a * u + b, np.inf)
    scale = np.maximum(np.abs(a), 1e-300)
    active = enabled & (residual <= 1e-9 * scale + 1e-12 * np.abs(b))
    status = "infeasible" if fallback else ("optimal" if active.any() else "unconstrained")
    return QPSolution(u, status, active, residual, "exact", fallback)


@kernel
def project_interval(
    nominal: float,
    lo: float,
    hi: float,
    u_min: float,
    u_max: float,
    split: float | None = None,
) -> tuple[float, int]:
    """One joint of the separable QP on floats: Ξ projected on ``[lo, hi] ∩ [u_min, u_max]``.

    ``lo``/``hi`` are the rows' bounds on u (−inf/+inf for a missing row). When the rows and the
    box leave nothing, the max-min fallback: the box end the violated row asks for (full
    braking), or, when the two rows cross, ``split`` (the input that balances their violations,
    see :func:`balance_rows`; the middle of the pair when None), clipped to the box.

    Returns:
        ``(u, code)``: code 0 unconstrained, 1 a row binds, 2 infeasible (fallback applied).
    """
    top = hi if hi < u_max else u_max
    bot = lo if lo > u_min else u_min
    if bot <= top:
        if nominal > top:
            return top, 1 if hi < u_max or nominal > u_max else 0
        if nominal < bot:
            return bot, 1 if lo > u_min or nominal < u_min else 0
        return nominal, 0
    if lo > hi:  # both rows bind and cross
        mid = 0.5 * (lo + hi) if split is None else split
        return (u_max if mid > u_max else u_min if mid < u_min else mid), 2
    return (u_min if hi < u_min else u_max), 2


@kernel
def balance_rows(
    u_ref: float, room_up: float, room_low: float, b_low: float, b_high: float
) -> float:
    """The max-min input of two crossed rows under a gain known to lie in [b_low, b_high].

    The upper row asks ``B⁺(u − u_ref) ≤ room_up`` and the lower one ``B⁻(u − u_ref) ≥
    −room_low`` (rad/s²), where B⁺ takes ``b_high`` for an increase and ``b_low`` for a decrease
    (the worst case toward the upper bound) and B⁻ the other way round. The upper slack falls
    and the lower one rises with u, and ``B⁺(Δu) + B⁻(Δu) = (b_low + b_high)·Δu`` on either
    side of zero, so they are equal, and the smaller of them is largest, at
    ``u_ref + (room_up − room_low) / (b_low + b_high)``. The middle of the two rows' bounds on u
    is not that point: with a wide gain interval it lies far out, and the large input step it
    sends becomes the next step's worst case on the other side.
    """
    return u_ref + (room_up - room_low) / (b_low + b_high)
