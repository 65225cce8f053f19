"""The control step of the paper's readings as printed (:mod:`safety_filter.paper`), written once
for both backends: :class:`~safety_filter.paper.PaperFilter` runs :func:`paper_step` as written
("python") or compiled (:func:`safety_filter.compilation.compiled`, "numba"), and the fused loop
(:mod:`agents.loop_kernel`) runs it compiled inside its own call.

One step, per joint: the m+1 node outputs of eq. 26 (predicted by eq. 3, ``ŷ = y0 + Ψ u``, or
measured / recorded), the enforced Γ_m as a fixed linear combination of the node barriers
(:func:`~safety_filter.barrier.node_coefficients`), affine in u(k), and the separable QP of
eq. 30 in closed form with the max-min fallback (the joint's column of
:func:`~safety_filter.qp.solve_separable`). Sums over nodes run in node order (numpy's
``tensordot`` of the earlier implementation left them to BLAS, so the numbers agree with it to
rounding, not bit for bit; docs/method_filter.md).

The state is :class:`PaperArrays`: plain arrays the filter keeps (the eq.-3 tables of the
previous iteration, the recorded iterations, the bounds, this iteration's record) and the step's
inputs and outputs.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from safety_filter.compilation import kernel

__all__ = [
    "PAPER_STATE",
    "READING_ITERATION",
    "READING_TIME",
    "PaperArrays",
    "PaperStateIndex",
    "paper_step",
    "record_size",
]

READING_TIME = 0
"""Δ along the sample index (eq. 26 as printed)."""
READING_ITERATION = 1
"""Δ along iterations (Definition 3 / eq. 7)."""


class PaperStateIndex(NamedTuple):
    """Fields of :attr:`PaperArrays.state` (int64)."""

    reading: int
    """:data:`READING_TIME` or :data:`READING_ITERATION`."""
    order: int
    """m, 1 … 3."""
    horizon: int
    """T (steps per iteration)."""
    fresh: int
    """1 until the first step of the first iteration: the "previous iteration" of eq. 3 is
    then the start pose at rest (the step writes it into ``y_prev`` and ``u_prev``)."""
    recorded: int
    """Earlier iterations in :attr:`PaperArrays.past` (0 … 3)."""


PAPER_STATE = PaperStateIndex(0, 1, 2, 3, 4)
N_PAPER_STATE = len(PAPER_STATE)


class PaperArrays(NamedTuple):
    """What :func:`paper_step` reads and writes (float64 unless said; n joints, T steps)."""

    state: NDArray[np.int64]
    """Indexed by :data:`PAPER_STATE`."""
    coef: NDArray[np.float64]
    """(m+1, m+1): row j gives Γ_j at the step from the m+1 node barriers."""
    u_min: NDArray[np.float64]
    """(n,) the box (N·m)."""
    u_max: NDArray[np.float64]
    upper: NDArray[np.float64]
    """(T+1, n) upper bound (rad, +inf where none)."""
    lower: NDArray[np.float64]
    """(T+1, n) lower bound (rad, -inf where none)."""
    y_prev: NDArray[np.float64]
    """(T+1, n) eq. 3's previous iteration: outputs (rad)."""
    u_prev: NDArray[np.float64]
    """(T, n) its inputs (N·m)."""
    psi: NDArray[np.float64]
    """(T, n) Ψ(k) of eq. 17 / 22 (rad per N·m)."""
    past: NDArray[np.float64]
    """(3, T+1, n) the outputs of iterations i-1, i-2, i-3 (the first ``recorded`` rows)."""
    traj_y: NDArray[np.float64]
    """(T+1, n) this iteration's measured outputs (NaN until measured)."""
    traj_u: NDArray[np.float64]
    """(T, n) this iteration's applied inputs (NaN until applied)."""
    nominal: NDArray[np.float64]
    """(n,) the step's input Ξ (N·m)."""
    position: NDArray[np.float64]
    """(n,) the step's measurement y(k) (rad)."""
    work: NDArray[np.float64]
    """(4, m+1) scratch: the nodes' y0, gain, upper and lower bound of the joint in hand."""
    flat: NDArray[np.float64]
    """:func:`record_size` floats: u (n), Ξ (n), u − Ξ (n), Γ_0 … Γ_m ((m+1, 2, n), row 0 the
    upper bounds; NaN where there is no bound)."""
    active: NDArray[np.bool_]
    """(2, n) the rows that bind."""


def record_size(n: int, order: int) -> int:
    """Length of :attr:`PaperArrays.flat` for n joints and order m."""
    return (3 + 2 * (order + 1)) * n


@kernel
def _max(a: float, b: float) -> float:
    """numpy's ``maximum`` of two floats (NaN-propagating)."""
    return a if (a >= b or a != a) else b


@kernel
def _min(a: float, b: float) -> float:
    """numpy's ``minimum`` of two floats (NaN-propagating)."""
    return a if (a <= b or a != a) else b


@kernel
def _maxmin(a0: float, b0: float, a1: float, b1: float, u_min: float, u_max: float) -> float:
    """The u in [u_min, u_max] that maximises ``min(a0 u + b0, a1 u + b1)`` (a disabled row has
    b = +inf): a box end or the crossing of the lines (:func:`~safety_filter.qp.maxmin_separable`
    for one joint)."""
    d = a0 - a1
    x = (b1 - b0) / d if d != 0.0 else math.nan
    if not math.isfinite(x):
        x = u_min
    best, best_v = u_min, -math.inf
    for i in range(3):
        c = u_min if i == 0 else (u_max if i == 1 else _min(_max(x, u_min), u_max))
        v = _min(a0 * c + b0, a1 * c + b1)
        if v != v:
            v = math.inf
        if i == 0 or v > best_v:
            best, best_v = c, v
    return best


@kernel
def _nodes(ar: PaperArrays, k: int, j: int) -> int:
    """Joint j's m+1 nodes into ``ar.work``: y0 and gain (ŷ = y0 + gain·u), the bounds at the
    node's sample; returns the nodes' enabled rows (bit 0: upper, bit 1: lower)."""
    st, w = ar.state, ar.work
    m, horizon = st[PAPER_STATE.order], st[PAPER_STATE.horizon]
    on_up, on_lo = True, True
    for p in range(m + 1):
        if st[PAPER_STATE.reading] == READING_TIME:
            i = k + p if k + p < horizon else horizon
            if p == 0:
                y0, g = ar.position[j], 0.0
            else:  # eq. 3, the input held over the p steps
                ku = k + p - 1 if k + p - 1 < horizon - 1 else horizon - 1
                g = ar.psi[ku, j]
                y0 = ar.y_prev[i, j] - g * ar.u_prev[ku, j]
        else:
            i = k + 1 if k + 1 < horizon else horizon
            if p == 0:  # y_i(k+1) by eq. 3
                ku = k if k < horizon - 1 else horizon - 1
                g = ar.psi[ku, j]
                y0 = ar.y_prev[i, j] - g * ar.u_prev[ku, j]
            elif p - 1 < st[PAPER_STATE.recorded]:  # iteration i-p at k+1
                y0, g = ar.past[p - 1, k + 1, j], 0.0
            else:  # before the first iteration: the start pose at rest
                y0, g = ar.traj_y[0, j], 0.0
        up, lo = ar.upper[i, j], ar.lower[i, j]
        if not math.isfinite(up):
            on_up, up = False, 0.0
        if not math.isfinite(lo):
            on_lo, lo = False, 0.0
        w[0, p], w[1, p], w[2, p], w[3, p] = y0, g, up, lo
    return (1 if on_up else 0) + (2 if on_lo else 0)


@kernel
def paper_step(ar: PaperArrays, k: int) -> int:
    """Step k: the safe input into ``ar.flat`` (and ``ar.traj_u``), the measurement into
    ``ar.traj_y``; returns the worst QP code (0 unconstrained, 1 a row binds, 2 the max-min
    fallback somewhere). The caller checks k (consecutive, below T) and the inputs."""
    st, w, flat = ar.state, ar.work, ar.flat
    n = ar.nominal.shape[0]
    m = st[PAPER_STATE.order]
    for j in range(n):
        ar.traj_y[k, j] = ar.position[j]
    if st[PAPER_STATE.fresh] != 0:
        for r in range(ar.y_prev.shape[0]):
            for j in range(n):
                ar.y_prev[r, j] = ar.position[j]
        for r in range(ar.u_prev.shape[0]):
            for j in range(n):
                ar.u_prev[r, j] = 0.0
        st[PAPER_STATE.fresh] = 0
    c = ar.coef
    fallback, binds = False, False
    for j in range(n):
        on = _nodes(ar, k, j)
        en0, en1 = (on & 1) != 0, (on & 2) != 0
        # node barriers h_up = up − ŷ, h_lo = ŷ − lo; Γ_m = Σ_p c[m, p] h_p = a u + b
        b0, b1, gsum = 0.0, 0.0, 0.0
        for p in range(m + 1):
            b0 += c[m, p] * (w[2, p] - w[0, p])
            b1 += c[m, p] * (w[0, p] - w[3, p])
            gsum += c[m, p] * w[1, p]
        a0, a1 = -gsum, gsum
        lo_r, hi_r = -math.inf, math.inf
        if en0 and a0 > 0.0:
            lo_r = -b0 / a0
        elif en0 and a0 < 0.0:
            hi_r = -b0 / a0
        if en1 and a1 > 0.0:
            lo_r = _max(lo_r, -b1 / a1)
        elif en1 and a1 < 0.0:
            hi_r = _min(hi_r, -b1 / a1)
        u_min, u_max, nom = ar.u_min[j], ar.u_max[j], ar.nominal[j]
        lo, hi = _max(u_min, lo_r), _min(u_max, hi_r)
        bad = (en0 and a0 == 0.0 and b0 < 0.0) or (en1 and a1 == 0.0 and b1 < 0.0)
        u = _min(_max(nom, lo), hi)
        if lo > hi or bad:
            fallback = True
            u = _maxmin(a0, b0 if en0 else math.inf, a1, b1 if en1 else math.inf, u_min, u_max)
        u = _min(_max(u, u_min), u_max)
        res0 = a0 * u + b0 if en0 else math.inf
        res1 = a1 * u + b1 if en1 else math.inf
        act0 = en0 and res0 <= 1e-9 * _max(abs(a0), 1e-300) + 1e-12 * abs(b0)
        act1 = en1 and res1 <= 1e-9 * _max(abs(a1), 1e-300) + 1e-12 * abs(b1)
        ar.active[0, j], ar.active[1, j] = act0, act1
        binds = binds or act0 or act1
        flat[j], flat[n + j], flat[2 * n + j] = u, nom, u - nom
        ar.traj_u[k, j] = u
        # Γ_0 … Γ_{m-1} at the step, the enforced Γ_m at the applied input
        for q in range(m + 1):
            g0, g1 = 0.0, 0.0
            if q < m:
                for p in range(m + 1):
                    gu = w[1, p] * u
                    g0 += c[q, p] * (w[2, p] - w[0, p] - gu)
                    g1 += c[q, p] * (w[0, p] + gu - w[3, p])
            else:
                g0, g1 = res0, res1
            base = 3 * n + 2 * q * n
            flat[base + j] = g0 if en0 else math.nan
            flat[base + n + j] = g1 if en1 else math.nan
    return 2 if fallback else (1 if binds else 0)
