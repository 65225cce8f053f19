"""The coupled QP of the task-space filter, every answer verified, with a max-min fallback.

The decision is the input change ``Δu = u − u_ref`` from the input sent last (N·m). Each row r
asks ``g·Δu ≤ room_r`` for every coefficient vector g in its interval ``[g_lo, g_hi]`` (the
data model's confidence bounds). The worst case over an interval vector is

    max_g g·Δu = Σ_j (g_hi,j Δu⁺_j − g_lo,j Δu⁻_j),   Δu = Δu⁺ − Δu⁻,  Δu⁺, Δu⁻ ≥ 0,

which is linear in the split variables and exact: at a point with both parts of a joint
positive, taking the same amount off both keeps Δu and does not raise the left side (g_hi ≥
g_lo). So the robust projection of the nominal Ξ is the QP

    min ½‖Δu⁺ − Δu⁻ − (Ξ − u_ref)‖² + ε/2 ‖(Δu⁺, Δu⁻)‖²
    s.t. Σ_j (g_hi,j Δu⁺_j − g_lo,j Δu⁻_j) ≤ room_r         (each coupled row)
         lo_j ≤ u_ref,j + Δu⁺_j − Δu⁻_j ≤ hi_j              (the joint rows' intervals ∩ box)
         Δu⁺, Δu⁻ ≥ 0,

(ε = 1e-6 makes it strictly convex and picks the split with one part zero), solved by
proxsuite's dense backend (:class:`CoupledQP`). Separable rows stay in the closed form: they
are the intervals ``[lo_j, hi_j]`` (:func:`safety_filter.qp.project_interval` per joint), and
when the nominal projected on them already satisfies every coupled row (the usual step), no QP
is solved at all. When exactly one coupled row is violated there, the projection on that row
alone is exact in closed form (:func:`project_one_row`: for a multiplier λ each joint's answer
is a clipped soft threshold, and the row's worst case falls piecewise linearly in λ, so λ is
found among the breakpoints); if it satisfies the other rows too it is the answer of the whole
QP (its feasible set is a subset of the one-row set), and proxsuite is called only where two or
more rows bind (about 250 µs per solve on this machine, where the closed forms take tens).

proxsuite 0.8 on tiny QPs returns wrong "solved" points without the duality-gap check, never
reports infeasibility (it runs to ``max_iter``), and its warm starts have crashed the process;
so the gap check is on, the iterations are capped (a bounded solve time), every solve starts
cold (``NO_INITIAL_GUESS``, the problem is updated in place), and every returned point is
verified exactly on the robust rows (in floating point, not by the solver's residuals).

When the rows conflict (no input in the intervals satisfies every row), or the answer cannot be
verified, the fallback minimises the largest violation, each row scaled by the norm of its
worst-case coefficients so that violations compare in N·m: the LP ``min t`` s.t. ``(row_r −
room_r)/s_r ≤ t`` over the same intervals (proxsuite, a small regularisation), compared with
full braking against each violated row and with holding the last input; the candidate with the
smallest verified largest violation is sent.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from safety_filter.errors import ConfigurationError

__all__ = [
    "SOLUTION_SOLVERS",
    "SOLUTION_STATUSES",
    "CoupledQP",
    "CoupledSolution",
    "project_one_row",
    "worst_case",
]

SolutionStatus = Literal["unconstrained", "optimal", "infeasible"]
SOLUTION_STATUSES: tuple[str, ...] = ("unconstrained", "optimal", "infeasible")
SolutionSolver = Literal["exact", "proxsuite", "maxmin"]
SOLUTION_SOLVERS: tuple[str, ...] = ("exact", "proxsuite", "maxmin")

_EPS_REG = 1e-6
_BIG = 1e20
ROW_TOL = 1e-9
"""Tolerance of the exact check of a robust row, relative to the row's scale (the sum of its
largest coefficients' magnitudes, so in N·m of input)."""
_TIGHTEN = 1e-7  # the solver sees each room tightened by this (× scale): its answer, accurate
# to eps_abs, then passes the exact check


def worst_case(
    g_lo: NDArray[np.float64], g_hi: NDArray[np.float64], du: NDArray[np.float64]
) -> NDArray[np.float64]:
    """``max over g in [g_lo, g_hi]`` of ``g·Δu`` per row: (R,) for g (R, n) and Δu (n,)."""
    return np.maximum(g_lo * du, g_hi * du).sum(axis=1)


def project_one_row(
    d: NDArray[np.float64],
    dlo: NDArray[np.float64],
    dhi: NDArray[np.float64],
    g_lo: NDArray[np.float64],
    g_hi: NDArray[np.float64],
    room: float,
) -> NDArray[np.float64] | None:
    """The exact ``argmin ½‖x − d‖²`` s.t. ``Σ_j max(g_lo,j x_j, g_hi,j x_j) ≤ room`` and
    ``dlo ≤ x ≤ dhi`` (all (n,); ``dlo ≤ 0 ≤ dhi``), or None when no x in the box satisfies the row.

    KKT: for a multiplier λ ≥ 0 each x_j is the clipped proximal point of λ·max(g_lo x, g_hi x)
    at d_j: ``d_j − λ g_hi,j`` if positive, ``d_j − λ g_lo,j`` if negative, else 0. The row's
    worst case F(λ) is non-increasing and piecewise linear in λ; the answer is at the smallest λ
    with F(λ) ≤ room, found between two of its breakpoints.
    """

    def at(lam: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        lam = lam[:, None]
        xp = d - lam * g_hi
        xn = d - lam * g_lo
        x = np.where(xp > 0.0, xp, np.where(xn < 0.0, xn, 0.0))
        x = np.minimum(np.maximum(x, dlo), dhi)
        return x, np.maximum(g_lo * x, g_hi * x).sum(axis=1)

    zero = np.zeros(1)
    x0, f0 = at(zero)
    if f0[0] <= room:
        return x0[0]
    with np.errstate(divide="ignore", invalid="ignore"):
        cand = np.concatenate(
            [
                d / g_hi,
                d / g_lo,
                (d - dlo) / g_hi,
                (d - dlo) / g_lo,
                (d - dhi) / g_hi,
                (d - dhi) / g_lo,
            ]
        )
    cand = np.unique(cand[np.isfinite(cand) & (cand > 0.0)])
    if cand.size == 0:
        return None
    xs, fs = at(cand)
    ok = np.flatnonzero(fs <= room)
    if ok.size == 0:
        return None  # even at the last breakpoint (F constant beyond it) the row fails
    i = int(ok[0])
    lam_lo, f_lo = (0.0, float(f0[0])) if i == 0 else (float(cand[i - 1]), float(fs[i - 1]))
    lam_hi, f_hi = float(cand[i]), float(fs[i])
    # F is linear between consecutive breakpoints
    lam = lam_hi if f_lo == f_hi else lam_lo + (f_lo - room) / (f_lo - f_hi) * (lam_hi - lam_lo)
    x, f = at(np.array([min(lam, lam_hi)]))
    # the interpolated λ meets the row up to rounding; the caller's exact check has the same
    # relative tolerance
    tol = 1e-12 * (abs(room) + float(np.abs(g_hi).sum() + np.abs(g_lo).sum()))
    return x[0] if f[0] <= room + tol else xs[i]


@dataclass(frozen=True)
class CoupledSolution:
    """The answer of one coupled projection (like qpsolvers' ``Solution``, with what was checked).

    Attributes:
        u: the input to send (N·m), finite, inside ``[lo, hi]``.
        status: "unconstrained" (the nominal in the intervals satisfies every row), "optimal"
            (the QP's verified projection) or "infeasible" (the rows conflict: the max-min
            fallback).
        solver: "exact" (no QP needed), "proxsuite" or "maxmin" (the fallback's candidate).
        slack: per row, ``room − worst case of g·Δu`` at u (≥ 0: the row holds), row units.
        active: per row, whether it binds (slack within 1e-7 of its scale).
        max_violation: the largest scaled violation (N·m; 0 when every row holds).
        primal_residual, dual_residual, duality_gap: proxsuite's (NaN without a solve).
        iterations: proxsuite iterations (0 without a solve).
        solve_time: wall time of the solver calls (s).
        fallback: whether the max-min fallback decided u.
    """

    u: NDArray[np.float64]
    status: SolutionStatus
    solver: SolutionSolver
    slack: NDArray[np.float64]
    active: NDArray[np.bool_]
    max_violation: float
    primal_residual: float
    dual_residual: float
    duality_gap: float
    iterations: int
    solve_time: float
    fallback: bool


class CoupledQP:
    """proxsuite projection of the nominal on coupled robust rows and per-joint intervals.

    Args:
        n: number of inputs.
        max_rows: the most coupled rows one step can have (unused rows are relaxed).
        max_iter: proxsuite's iteration cap (bounds the solve time).
        eps_abs: proxsuite's absolute tolerance.
    """

    def __init__(
        self, n: int, max_rows: int, *, max_iter: int = 200, eps_abs: float = 1e-9
    ) -> None:
        if isinstance(n, bool) or not (isinstance(n, int | np.integer) and n >= 1):
            raise ConfigurationError(f"n must be a positive integer, got {n!r}")
        if isinstance(max_rows, bool) or not (
            isinstance(max_rows, int | np.integer) and max_rows >= 1
        ):
            raise ConfigurationError(f"max_rows must be a positive integer, got {max_rows!r}")
        import proxsuite  # the coupled rows need it; the separable core does not

        self._px = proxsuite
        self.n, self.max_rows = int(n), int(max_rows)
        self.max_iter, self.eps_abs = int(max_iter), float(eps_abs)
        n2 = 2 * self.n
        eye = np.eye(self.n)
        self._h = np.block([[eye, -eye], [-eye, eye]]) + _EPS_REG * np.eye(n2)
        self._split = np.hstack([eye, -eye])  # Δu = [I, −I] x
        self._qp = self._make(n2, self.max_rows + self.n)
        self._lp = self._make(n2 + 1, self.max_rows + self.n)
        self._h_lp = _EPS_REG * np.eye(n2 + 1)
        self._init = [False, False]
        self._eye = eye
        self.solves = 0
        """proxsuite calls so far (for tests and benchmarks)."""

    def _make(self, nv: int, n_in: int) -> object:
        qp = self._px.proxqp.dense.QP(nv, 0, n_in, True)
        s = qp.settings
        s.eps_abs, s.eps_rel = self.eps_abs, 0.0
        s.max_iter, s.max_iter_in = self.max_iter, 30
        s.check_duality_gap = True
        s.eps_duality_gap_abs, s.eps_duality_gap_rel = 1e-9, 0.0
        s.verbose = False
        s.compute_timings = False
        s.initial_guess = self._px.proxqp.InitialGuess.NO_INITIAL_GUESS
        return qp

    def solve(
        self,
        nominal: NDArray[np.float64],
        u_ref: NDArray[np.float64],
        lo: NDArray[np.float64],
        hi: NDArray[np.float64],
        g_lo: NDArray[np.float64],
        g_hi: NDArray[np.float64],
        room: NDArray[np.float64],
        basis: NDArray[np.float64] | None = None,
    ) -> CoupledSolution:
        """The robust projection of ``nominal`` (N·m, (n,)).

        Args:
            nominal: Ξ (N·m).
            u_ref: the input sent last (N·m); the rows are in Δu = u − u_ref.
            lo, hi: the per-joint intervals (N·m), the joint rows' answer intersected with the
                box, ``lo ≤ hi``.
            g_lo, g_hi: (R, n) coefficient intervals of the coupled rows, R ≤ ``max_rows``.
            room: (R,) the rows' right-hand sides (row units).
            basis: an orthonormal Q (n, n) when the intervals are on ``z = Qᵀ Δu`` instead of
                Δu (the data model's prior is an interval vector only in a basis aligned with
                a row); None: the joint axes.
        """
        r = room.shape[0]
        if r > self.max_rows:
            raise ConfigurationError(f"{r} coupled rows, the QP was built for {self.max_rows}")
        q = self._eye if basis is None else basis
        u0 = np.minimum(np.maximum(nominal, lo), hi)
        slack0 = room - worst_case(g_lo, g_hi, (u0 - u_ref) @ q)
        scale = np.maximum(np.abs(g_lo), np.abs(g_hi)).sum(axis=1) + 1e-12
        tol = ROW_TOL * scale
        if (slack0 >= -tol).all():
            return CoupledSolution(
                u0, "unconstrained", "exact", slack0, slack0 <= 1e-7 * scale, 0.0,
                math.nan, math.nan, math.nan, 0, 0.0, False,
            )  # fmt: skip
        t0 = time.perf_counter()
        violated = np.flatnonzero(slack0 < -tol)
        if violated.size == 1 and basis is None:
            k = int(violated[0])
            x1 = project_one_row(
                nominal - u_ref, lo - u_ref, hi - u_ref, g_lo[k], g_hi[k], float(room[k])
            )
            if x1 is not None:
                u = np.minimum(np.maximum(u_ref + x1, lo), hi)
                slack = room - worst_case(g_lo, g_hi, u - u_ref)
                if (slack >= -tol).all():
                    return CoupledSolution(
                        u, "optimal", "exact", slack, slack <= 1e-7 * scale, 0.0,
                        math.nan, math.nan, math.nan, 0, time.perf_counter() - t0, False,
                    )  # fmt: skip
        # a row that no input in the intervals can satisfy: infeasible, no QP needed
        if basis is None:
            best = self._best_rows(g_lo, g_hi, u_ref, lo, hi)
            if (best - room > tol).any():
                return self._fallback(nominal, u_ref, lo, hi, g_lo, g_hi, room, scale, t0, 0, q)
        x, info, iters = self._solve_qp(
            nominal, u_ref, lo, hi, g_lo, g_hi, room - _TIGHTEN * scale, q
        )
        if x is not None:
            u = np.minimum(np.maximum(u_ref + q @ (self._split @ x), lo), hi)
            slack = room - worst_case(g_lo, g_hi, (u - u_ref) @ q)
            if (slack >= -tol).all():
                return CoupledSolution(
                    u, "optimal", "proxsuite", slack, slack <= 1e-7 * scale, 0.0, *info,
                    iters, time.perf_counter() - t0, False,
                )  # fmt: skip
        return self._fallback(nominal, u_ref, lo, hi, g_lo, g_hi, room, scale, t0, iters, q)

    @staticmethod
    def _best_rows(
        g_lo: NDArray[np.float64],
        g_hi: NDArray[np.float64],
        u_ref: NDArray[np.float64],
        lo: NDArray[np.float64],
        hi: NDArray[np.float64],
    ) -> NDArray[np.float64]:
        """Per row, the smallest worst case of g·Δu over the intervals (each row alone)."""
        dlo, dhi = lo - u_ref, hi - u_ref
        # per joint the worst case is convex piecewise linear in Δu_j: its minimum is at 0 when
        # 0 is in [dlo, dhi], else at the nearer end
        zero_in = (dlo <= 0.0) & (dhi >= 0.0)
        at_lo = np.maximum(g_lo * dlo, g_hi * dlo)
        at_hi = np.maximum(g_lo * dhi, g_hi * dhi)
        per = np.where(
            zero_in[None, :], np.minimum(0.0, np.minimum(at_lo, at_hi)), np.minimum(at_lo, at_hi)
        )
        return per.sum(axis=1)

    def _constraints(
        self,
        u_ref: NDArray[np.float64],
        lo: NDArray[np.float64],
        hi: NDArray[np.float64],
        g_lo: NDArray[np.float64],
        g_hi: NDArray[np.float64],
        room: NDArray[np.float64],
        extra: int,
        scale: NDArray[np.float64] | None,
        q: NDArray[np.float64],
    ) -> tuple[NDArray[np.float64], ...]:
        n, r, m = self.n, room.shape[0], self.max_rows
        nv = 2 * n + extra
        c = np.zeros((m + n, nv))
        low = np.full(m + n, -_BIG)
        up = np.full(m + n, _BIG)
        c[:r, :n], c[:r, n : 2 * n] = g_hi, -g_lo
        up[:r] = room
        if scale is not None:  # the max-min LP: (row − room)/s ≤ t
            c[:r] /= scale[:, None]
            up[:r] = room / scale
            c[:r, 2 * n] = -1.0
        c[m:, : 2 * n] = q @ self._split  # Δu = Q (z⁺ − z⁻)
        low[m:], up[m:] = lo - u_ref, hi - u_ref
        bl = np.zeros(nv)
        if q is self._eye:
            bu = np.concatenate([np.maximum(hi - u_ref, 0.0), np.maximum(u_ref - lo, 0.0)])
        else:  # |z_i| ≤ ‖Δu‖₂ ≤ ‖hi − lo‖₂
            bu = np.full(2 * n, float(np.linalg.norm(hi - lo)) + 1e-9)
        if extra:
            bl = np.concatenate([bl[: 2 * n], [-_BIG]])
            bu = np.concatenate([bu, [_BIG]])
        return c, low, up, bl, bu

    def _run(
        self,
        which: int,
        h: NDArray[np.float64],
        g: NDArray[np.float64],
        cons: tuple[NDArray[np.float64], ...],
    ) -> tuple[NDArray[np.float64] | None, tuple[float, float, float], int]:
        qp = self._qp if which == 0 else self._lp
        c, low, up, bl, bu = cons
        if not self._init[which]:
            qp.init(h, g, None, None, c, low, up, bl, bu)  # type: ignore[attr-defined]
            self._init[which] = True
        else:
            qp.update(g=g, C=c, l=low, u=up, l_box=bl, u_box=bu)  # type: ignore[attr-defined]
        qp.solve()  # type: ignore[attr-defined]
        self.solves += 1
        res = qp.results  # type: ignore[attr-defined]
        x = np.array(res.x, dtype=np.float64)
        info = (float(res.info.pri_res), float(res.info.dua_res), float(res.info.duality_gap))
        iters = int(res.info.iter)
        solved = res.info.status == self._px.proxqp.PROXQP_SOLVED and np.isfinite(x).all()
        return (x if solved else None), info, iters

    def _solve_qp(
        self,
        nominal: NDArray[np.float64],
        u_ref: NDArray[np.float64],
        lo: NDArray[np.float64],
        hi: NDArray[np.float64],
        g_lo: NDArray[np.float64],
        g_hi: NDArray[np.float64],
        room: NDArray[np.float64],
        q: NDArray[np.float64],
    ) -> tuple[NDArray[np.float64] | None, tuple[float, float, float], int]:
        d = (nominal - u_ref) @ q  # ‖Q z − Δξ‖ = ‖z − QᵀΔξ‖
        g = np.concatenate([-d, d])
        cons = self._constraints(u_ref, lo, hi, g_lo, g_hi, room, 0, None, q)
        return self._run(0, self._h, g, cons)

    def _fallback(
        self,
        nominal: NDArray[np.float64],
        u_ref: NDArray[np.float64],
        lo: NDArray[np.float64],
        hi: NDArray[np.float64],
        g_lo: NDArray[np.float64],
        g_hi: NDArray[np.float64],
        room: NDArray[np.float64],
        scale: NDArray[np.float64],
        t0: float,
        iters: int,
        q: NDArray[np.float64],
    ) -> CoupledSolution:
        """The candidate with the smallest verified largest scaled violation."""
        n = self.n
        cands = [np.minimum(np.maximum(u_ref, lo), hi)]  # hold the last input
        dlo, dhi = lo - u_ref, hi - u_ref
        for r in range(room.shape[0]):
            if q is self._eye:  # full braking against row r: each joint's best end
                at_lo = np.maximum(g_lo[r] * dlo, g_hi[r] * dlo)
                at_hi = np.maximum(g_lo[r] * dhi, g_hi[r] * dhi)
                du = np.where(at_lo < at_hi, dlo, dhi)
                du = np.where(np.minimum(at_lo, at_hi) < 0.0, du, 0.0)
            else:  # along the basis axis whose coefficient is sign-definite for row r
                axis = int(
                    np.argmax(np.where(g_lo[r] > 0, g_lo[r], np.where(g_hi[r] < 0, -g_hi[r], 0.0)))
                )
                sign = -1.0 if g_lo[r, axis] > 0 else 1.0
                step = sign * q[:, axis]
                with np.errstate(divide="ignore", invalid="ignore"):
                    t = np.where(step > 0, dhi / step, np.where(step < 0, dlo / step, np.inf))
                du = max(float(t.min()), 0.0) * step
            cands.append(np.minimum(np.maximum(u_ref + du, lo), hi))
        g = np.zeros(2 * n + 1)
        g[-1] = 1.0
        cons = self._constraints(u_ref, lo, hi, g_lo, g_hi, room - _TIGHTEN * scale, 1, scale, q)
        x, info, it = self._run(1, self._h_lp, g, cons)
        iters += it
        if x is not None:
            cands.append(np.minimum(np.maximum(u_ref + q @ (self._split @ x[: 2 * n]), lo), hi))
        best_u, best_v = cands[0], math.inf
        for u in cands:
            v = float(np.max((worst_case(g_lo, g_hi, (u - u_ref) @ q) - room) / scale))
            if v < best_v - 1e-12:
                best_u, best_v = u, v
        slack = room - worst_case(g_lo, g_hi, (best_u - u_ref) @ q)
        # a feasible candidate (the QP's answer could not be verified) is not "infeasible"
        status: SolutionStatus = "infeasible" if best_v > ROW_TOL else "optimal"
        return CoupledSolution(
            best_u, status, "maxmin", slack, slack <= 1e-7 * scale, max(best_v, 0.0),
            *info, iters, time.perf_counter() - t0, True,
        )  # fmt: skip
