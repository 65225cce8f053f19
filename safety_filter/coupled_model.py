"""The coupled data model: all joints' accelerations under all joints' torques, from data.

On an arm the joint accelerations are ``a = G u + r`` with ``G = M(q)⁻¹`` (n×n, symmetric,
positive definite, not diagonal, slowly varying with q) and r the input-independent residual
(Coriolis, gravity error, friction, damping). A constrained point's coordinate φ has
``φ̈ = c·a + (velocity terms)`` with ``c = ∇φ·J`` (for a joint bound ``c = ±e_j``), so an input
change Δu moves φ̈ by ``g·Δu``, ``g = cᵀG``: the row's coefficient vector. This module
identifies G with confidence bounds from the filter's own record and gives each row an interval
vector ``g ∈ [g_lo, g_hi]``.

Identification (:func:`identify_coupled_gain`) extends the joint filter's output-error window
regression (:func:`safety_filter.estimation.identify_gain`) to all joints' inputs: per output
joint i and window, the measured position of joint i is regressed on the double integrals of
*every* joint's applied input and a cubic in time (start position, velocity, a linearly
drifting residual acceleration) and the double integral of sign(v_i) (joint i's dry friction,
which turns with the motion). The inputs are the regressors whose coefficients are kept, so the
filter's corrections, which depend on past noise, do not bias them (closed-loop
identification); the input effect is measured beyond the cubic (Frisch–Waugh), and windows are
used only where joint i moves (beyond ``min_speed``) in at least 80 % of the samples: a stuck
joint hides the inputs' effect behind stiction.

Confidence, honestly:

* the windows are pooled by their information ``A = Σ_w R_wᵀR_w / s_w²``. Where the data cannot
  separate two joints' inputs (a PD tracker makes them correlated; a joint whose input stays
  constant gives no information), A is singular along that direction and the entries it
  touches get an infinite variance: they stay at the prior;
* the covariance is cluster-robust (the windows' score spread, a sandwich), never below the
  model-based ``A⁻¹``;
* G varies with q along the motion: the between-window variance beyond the noise,
  ``m·(V_robust − A⁻¹)``, is added, so the interval covers a new window's G, not only the
  mean's; never below 2 % of ``sqrt(|G_ii G_jj|)`` (the window model's systematic error);
* G is symmetric: the intervals of G_ij (from joint i's regression) and G_ji (from joint j's)
  are intersected (their hull when they do not overlap: the data then contradict the model).

Prior (until every output row is identified): G is symmetric positive definite with its
eigenvalues in ``gain_range`` = [γ_lo, γ_hi] (the joint filter's prior on 1/inertia, for every
direction: inertias from 0.01 to 10 kg·m²), no residual. Elementwise, that set says only
``|G_ij| ≤ sqrt(G_ii G_jj)``: every entry of a task row's ``cᵀG`` may then have either sign and
no input change brakes the row for certain. The spectral set says more: ``G = γ_mid I + D`` with
``‖D‖₂ ≤ ρ = (γ_hi − γ_lo)/2``, so ``max_G g·Δu = γ_mid c·Δu + ρ‖c‖‖Δu‖₂`` (exact: the nuclear
norm of the symmetric part of ``cΔuᵀ``), and braking along −c is certain at ``γ_lo‖c‖`` per N·m.
In an orthonormal basis Q whose first axis is ĉ (``z = QᵀΔu``) it is contained in the interval
vector ``γ_mid Qᵀc ± ρ‖c‖`` (ℓ∞ ≤ ℓ2): exact along ĉ, conservative across it. That is the prior
row (:meth:`CoupledGainModel.row_model` with the basis of the most critical row).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from safety_filter.errors import ConfigurationError

__all__ = [
    "CoupledGainEstimate",
    "CoupledGainModel",
    "certain_deceleration",
    "identify_coupled_gain",
]

_NO_INFO = 1e30  # variance of a direction the data do not inform


class CoupledGainEstimate(NamedTuple):
    """G = M⁻¹ from recorded data, per output row i (n×n arrays, row i from joint i's fit).

    Attributes:
        g: point estimate (rad/s² per N·m), NaN in rows without enough windows.
        se: standard error per entry (prediction: a new window's G), inf where uninformed.
        windows: informative windows per output row.
        c_max, c_min: (n,) upper / lower confidence bound of the residual acceleration r_i
            (rad/s²) over the windows (90 % / 10 % quantiles ± ``confidence`` precisions).
        residual_rms: (n,) RMS of the fit residual (rad).
    """

    g: NDArray[np.float64]
    se: NDArray[np.float64]
    windows: NDArray[np.int64]
    c_max: NDArray[np.float64]
    c_min: NDArray[np.float64]
    residual_rms: NDArray[np.float64]


def certain_deceleration(
    g_lo: NDArray[np.float64],
    g_hi: NDArray[np.float64],
    u_min: NDArray[np.float64],
    u_max: NDArray[np.float64],
) -> NDArray[np.float64]:
    """Per row, the deceleration (row units/s²) the box [u_min, u_max] gives for every g in
    the interval vector [g_lo, g_hi] (R, n): ``Σ_j max(0, g_lo,j·|u_min,j|, −g_hi,j·u_max,j)``
    (each joint at the box end whose worst-case effect lowers the row; for a joint row c = e_j
    the joint filter's ``b_lo·|u_min|``)."""
    per = np.maximum(np.maximum(g_lo * (-u_min), -g_hi * u_max), 0.0)
    return per.sum(axis=1)


def _segment_windows(
    y: NDArray[np.float64], u: NDArray[np.float64], delay: int, window: int, dt: float
) -> tuple[NDArray[np.float64], ...] | None:
    """Per window: position change (nw, w, n), input double integral (nw, w, n), smoothed
    velocity (nw, w, n)."""
    t_len = u.shape[0]
    if t_len <= delay + window:
        return None
    applied = np.empty_like(u)
    applied[:delay] = u[0]
    applied[delay:] = u[: t_len - delay]
    nw = (t_len - delay) // window
    s0 = t_len - nw * window
    n = u.shape[1]
    ua = applied[s0:].reshape(nw, window, n)
    ys = y[s0 : s0 + nw * window + 1]
    yy = ys[1:].reshape(nw, window, n) - ys[:-1:window][:nw, None, :]
    h = 5
    yp = np.concatenate([np.repeat(y[:1], h, axis=0), y, np.repeat(y[-1:], h, axis=0)])
    vel = (yp[2 * h :] - yp[: -2 * h]) / (2 * h * dt)
    va = vel[s0 + 1 : s0 + nw * window + 1].reshape(nw, window, n)
    # response of each input from rest: semi-implicit Euler, v += dt·u, q += dt·v
    pos = np.cumsum(np.cumsum(ua, axis=1), axis=1) * (dt * dt)
    return yy, pos, va


def _inverse_information(a: NDArray[np.float64]) -> NDArray[np.float64]:
    """A⁻¹ with the directions A does not inform (eigenvalues below 1e-9 of the largest) given
    a variance of _NO_INFO."""
    a = 0.5 * (a + a.T)
    lam, vec = np.linalg.eigh(a)
    top = float(lam.max()) if lam.size else 0.0
    inv = np.where(lam > 1e-9 * max(top, 1e-300), 1.0 / np.where(lam > 0, lam, 1.0), _NO_INFO)
    return (vec * inv) @ vec.T


def identify_coupled_gain(
    segments: list[tuple[NDArray[np.float64], NDArray[np.float64]]],
    dt: float,
    *,
    delay: int = 0,
    window: int = 400,
    noise: NDArray[np.float64] | float = 0.0,
    min_speed: float = 0.02,
    confidence: float = 3.0,
    min_windows: int = 4,
) -> CoupledGainEstimate:
    """Estimate G (n×n) and the residual bounds from segments ``(y (T+1, n), u (T, n))``: the
    measured positions and the inputs the filter sent (with an input delay d the plant applied
    ``u[k - d]`` between samples k and k+1). Windows never straddle two segments.

    Args:
        segments: the recorded data, oldest first.
        dt: control period (s).
        delay: input delay d (steps).
        window: samples per window.
        noise: position noise σ (rad), one number or one per joint.
        min_speed: a window informs row i only where joint i's smoothed velocity stays beyond
            this (rad/s, or 5 noise levels) with one sign.
        confidence: standard errors in the residual bounds.
        min_windows: fewer informative windows leave the row unidentified (NaN).
    """
    parts = [
        p
        for p in (
            _segment_windows(np.asarray(yv, float), np.asarray(uv, float), delay, window, dt)
            for yv, uv in segments
        )
        if p is not None
    ]
    n = int(np.asarray(segments[0][1]).shape[1]) if segments else 0
    nan = np.full((n, n), np.nan)
    empty = CoupledGainEstimate(
        nan, np.full((n, n), np.inf), np.zeros(n, np.int64), np.full(n, np.nan),
        np.full(n, np.nan), np.full(n, np.nan),
    )  # fmt: skip
    if not parts:
        return empty
    yy = np.concatenate([p[0] for p in parts])  # (W, w, n)
    pos = np.concatenate([p[1] for p in parts])
    va = np.concatenate([p[2] for p in parts])
    w = yy.shape[1]
    sig = np.broadcast_to(np.asarray(noise, dtype=np.float64), (n,))
    tau = np.arange(1, w + 1, dtype=np.float64) / w
    basis = np.stack([np.ones(w), tau, tau**2, tau**3], axis=1)
    pinv = np.linalg.pinv(basis)
    proj = basis @ pinv  # (w, w) projection on the cubic
    ru = pos - np.einsum("st,wtj->wsj", proj, pos)  # inputs' responses beyond the cubic
    ry = yy - np.einsum("st,wtj->wsj", proj, yy)
    nmat = np.einsum("wti,wtj->wij", ru, ru)  # (W, n, n), the same for every output row
    scale = np.einsum("wti,wti->wi", pos, pos)  # excitation must beat rounding
    g = nan.copy()
    se = np.full((n, n), np.inf)
    wins = np.zeros(n, np.int64)
    c_max, c_min, rms = (np.full(n, np.nan) for _ in range(3))
    cov_c = np.linalg.inv(basis.T @ basis)
    g_end, g_start = np.array([0.0, 0.0, 2.0, 6.0]), np.array([0.0, 0.0, 2.0, 0.0])
    acc_scale = 1.0 / (w * dt) ** 2
    c_prec = acc_scale * math.sqrt(max(g_start @ cov_c @ g_start, g_end @ cov_c @ g_end))
    for i in range(n):
        v_min = max(min_speed, 5.0 * math.sqrt(2.0) * sig[i] / (10.0 * dt))
        vi = va[:, :, i]
        # joint i moving (beyond v_min) in at least 80 % of the window: a reversal is allowed,
        # its dry friction is a regressor (the double integral of sign(v_i)); a joint stuck for
        # longer hides the inputs' effect behind stiction
        slow = (np.abs(vi) <= v_min).mean(axis=1)
        sel = np.flatnonzero(slow <= 0.2)
        if sel.size < min_windows:
            wins[i] = sel.size
            continue
        fr = np.cumsum(np.cumsum(np.sign(vi[sel]), axis=1), axis=1) * (dt * dt)
        rf = fr - np.einsum("st,wt->ws", proj, fr)
        # the friction column informs only where the sign changes (else it is in the cubic)
        f_live = np.einsum("wt,wt->w", rf, rf) > 1e-12 * np.einsum("wt,wt->w", fr, fr)
        rf = rf * f_live[:, None]
        x = np.concatenate([ru[sel], rf[:, :, None]], axis=2)  # (m, w, n + 1)
        nm = np.einsum("wti,wtj->wij", x, x)
        # an input whose response is rounding beyond the cubic informs nothing in this window
        live = np.concatenate(
            [np.einsum("wii->wi", nmat[sel]) > 1e-12 * scale[sel], f_live[:, None]], axis=1
        )
        nm = nm * live[:, :, None] * live[:, None, :]
        x = x * live[:, None, :]
        rhs = np.einsum("wti,wt->wi", x, ry[sel, :, i])
        # two passes: unweighted, then weighted by each window's residual variance
        s2 = np.ones(sel.size)
        for _ in range(2):
            a_inf = np.einsum("w,wij->ij", 1.0 / s2, nm)
            a_inv = _inverse_information(a_inf)
            theta = a_inv @ np.einsum("w,wi->i", 1.0 / s2, rhs)
            res = ry[sel, :, i] - np.einsum("wtj,j->wt", x, theta)
            s2 = np.maximum(np.einsum("wt,wt->w", res, res) / max(w - 5 - n, 1), 1e-300)
        m = sel.size
        score = (rhs - np.einsum("wij,j->wi", nm, theta)) / s2[:, None]
        meat = score.T @ score * (m / (m - 1))
        v_rob = a_inv @ meat @ a_inv
        d_model = np.diag(a_inv)[:n]
        d_rob = np.maximum(np.diag(v_rob)[:n], d_model)
        # G varies with q: the between-window variance beyond the noise, so the interval
        # covers the G of a new window, not only the mean's
        d_pred = d_rob + m * np.maximum(d_rob - d_model, 0.0)
        uninformed = d_model >= 0.1 * _NO_INFO
        gi = theta[:n]
        g[i] = gi
        se[i] = np.where(uninformed, np.inf, np.sqrt(d_pred))
        wins[i] = m
        # the residual acceleration of each window: the cubic of y - ĝ·response, at either end
        coef = (yy[sel, :, i] - np.einsum("wtj,j->wt", pos[sel] * live[:, None, :n], gi)) @ pinv.T
        c0 = 2.0 * coef[:, 2] * acc_scale
        c1 = (2.0 * coef[:, 2] + 6.0 * coef[:, 3]) * acc_scale
        spread = confidence * c_prec * np.sqrt(s2)
        c_max[i] = float(np.percentile(np.maximum(c0, c1) + spread, 90))
        c_min[i] = float(np.percentile(np.minimum(c0, c1) - spread, 10))
        rms[i] = float(np.sqrt(np.mean(res * res)))
    # the window model's systematic error: at least 2 % of the matrix's scale per entry
    diag = np.abs(np.diag(g))
    floor = 0.02 * np.sqrt(np.outer(diag, diag))
    se = np.where(np.isfinite(se), np.maximum(se, np.nan_to_num(floor, nan=0.0)), se)
    return CoupledGainEstimate(g, se, wins, c_max, c_min, rms)


class CoupledGainModel:
    """G with confidence bounds, identified from the filter's record, and the rows' intervals.

    Per step the filter calls :meth:`record` with the measured positions and the input it sent;
    :meth:`row_interval` gives the interval vector of a row's coefficients ``g = cᵀG``.
    Refits run every ``refit_interval`` steps until every joint's row is identified (the first
    iteration), and at :meth:`end_iteration` on the last two iterations.

    Attributes (read after :meth:`record` / :meth:`end_iteration`):
        g_mid, g_rad: (n, n) centre and half-width of G's elementwise interval (rad/s² per N·m).
        identified: (n,) whether output row i comes from data (False: the prior).
        c_max, c_min: (n,) the residual acceleration's bounds (rad/s²; 0 at the prior).
        version: incremented every time the estimates change.
        noise: (n,) position noise σ (rad) the windows are selected with; the filter sets it
            from its observer (0 until then).

    Args:
        n: number of joints.
        dt: control period (s).
        gain_range: prior interval of the diagonal G_ii (rad/s² per N·m).
        confidence: standard errors in every interval.
        refit_interval: steps between refits in the first iteration.
        window: samples per window (``window // 2`` for the refits inside an iteration).
        delay: input delay (steps).
        min_speed: see :func:`identify_coupled_gain` (rad/s).
        history: how many past iterations the refits pool.
    """

    def __init__(
        self,
        n: int,
        dt: float,
        *,
        gain_range: tuple[float, float] = (0.1, 100.0),
        confidence: float = 3.0,
        refit_interval: int = 500,
        window: int = 400,
        delay: int = 0,
        min_speed: float = 0.02,
        history: int = 2,
    ) -> None:
        lo, hi = (float(x) for x in gain_range)
        if not 0.0 < lo < hi < math.inf:
            raise ConfigurationError(f"gain_range needs 0 < low < high < inf, got {gain_range!r}")
        if isinstance(refit_interval, bool) or not (
            isinstance(refit_interval, int | np.integer) and refit_interval >= 50
        ):
            raise ConfigurationError(
                f"refit_interval must be an integer >= 50, got {refit_interval!r}"
            )
        if isinstance(window, bool) or not (isinstance(window, int | np.integer) and window >= 20):
            raise ConfigurationError(f"window must be an integer >= 20 samples, got {window!r}")
        self.n, self.dt = int(n), float(dt)
        self.gain_range = (lo, hi)
        self.confidence = float(confidence)
        self.refit_interval, self.window, self.delay = int(refit_interval), int(window), int(delay)
        self.min_speed, self.history = float(min_speed), int(history)
        self.identified = np.zeros(self.n, dtype=bool)
        self.c_max, self.c_min = np.zeros(self.n), np.zeros(self.n)
        self._g_lo = np.full((self.n, self.n), -np.inf)
        self._g_hi = np.full((self.n, self.n), np.inf)
        self.last_fit: CoupledGainEstimate | None = None
        self._segments: list[tuple[NDArray[np.float64], NDArray[np.float64]]] = []
        self.version = 0
        self.noise = np.zeros(self.n)
        self._set_bounds(self._g_lo, self._g_hi)
        self._rec_y: list[list[float]] = []
        self._rec_u: list[list[float]] = []
        self._has_next = False
        self._steps = 0

    # ------------------------------------------------------------------ bounds
    def _set_bounds(self, lo_in: NDArray[np.float64], hi_in: NDArray[np.float64]) -> None:
        """G's interval from the identified rows, the prior elsewhere, symmetry intersected."""
        n = self.n
        b_lo, b_hi = self.gain_range
        lo, hi = lo_in.copy(), hi_in.copy()
        eye = np.eye(n, dtype=bool)
        prior_rows = ~self.identified
        lo[prior_rows] = np.where(eye[prior_rows], b_lo, -np.inf)
        hi[prior_rows] = np.where(eye[prior_rows], b_hi, np.inf)
        # a diagonal entry of a positive definite matrix is positive; keep it in the prior range
        d_lo = np.clip(np.diag(lo), b_lo, b_hi)
        d_hi = np.clip(np.diag(hi), d_lo, b_hi)
        lo[eye], hi[eye] = d_lo, d_hi
        # |G_ij| ≤ sqrt(G_ii G_jj) for every positive definite G
        cap = np.sqrt(np.outer(d_hi, d_hi))
        lo, hi = np.maximum(lo, -cap), np.minimum(hi, cap)
        # symmetry: G_ij = G_ji, so both rows' intervals hold for it
        lo_s, hi_s = np.maximum(lo, lo.T), np.minimum(hi, hi.T)
        crossed = lo_s > hi_s  # the rows disagree: the data contradict the model, take the hull
        lo = np.where(crossed, np.minimum(lo, lo.T), lo_s)
        hi = np.where(crossed, np.maximum(hi, hi.T), hi_s)
        self.g_mid = 0.5 * (lo + hi)
        self.g_rad = 0.5 * (hi - lo)
        self.version += 1

    @property
    def at_prior(self) -> bool:
        """True until every output row of G is identified (the rows then use the spectral
        prior)."""
        return not bool(self.identified.all())

    def row_model(
        self,
        c: NDArray[np.float64],
        u_min: NDArray[np.float64],
        u_max: NDArray[np.float64],
        critical: int | None = None,
    ) -> tuple[
        NDArray[np.float64], NDArray[np.float64], NDArray[np.float64] | None, NDArray[np.float64]
    ]:
        """What the rows c (R, n) can rely on.

        G lies both in its elementwise interval (identified rows, the prior's PD bound
        elsewhere) and in the spectral prior; either set gives sound rows, and the one whose
        rows can brake harder for certain (the larger total certain deceleration) is used.

        Returns:
            ``(g_lo, g_hi, basis, decel)``: the interval vector of the rows' coefficients on
            ``z = basisᵀΔu`` (basis None: on Δu itself, the elementwise model; the spectral
            prior: the Householder basis whose first axis is the ``critical`` row's ĉ), and
            per row the deceleration (row units/s²) the box [u_min, u_max] gives for certain.
        """
        g_lo, g_hi = self.row_interval(c)
        d_elem = certain_deceleration(g_lo, g_hi, u_min, u_max)
        lo, hi = self.gain_range
        mid, rho = 0.5 * (lo + hi), 0.5 * (hi - lo)
        norm = np.linalg.norm(c, axis=1)
        unit = c / np.maximum(norm, 1e-300)[:, None]
        # braking along −ĉ within the box: t ≤ −u_min_j/ĉ_j (ĉ_j > 0), u_max_j/(−ĉ_j) (ĉ_j < 0)
        with np.errstate(divide="ignore"):
            t = np.where(unit > 0, -u_min / unit, np.where(unit < 0, u_max / -unit, np.inf))
        decel = lo * norm * np.where(norm > 0, t.min(axis=1), 0.0)
        if d_elem.sum() >= decel.sum():
            return g_lo, g_hi, None, d_elem
        k = 0 if critical is None else int(critical)
        w = unit[k].copy()
        w[0] -= 1.0
        ww = float(w @ w)
        basis = np.eye(self.n) if ww < 1e-24 else np.eye(self.n) - 2.0 * np.outer(w, w) / ww
        g_mid = mid * (c @ basis)
        rad = (rho * norm)[:, None]
        return g_mid - rad, g_mid + rad, basis, decel

    def row_interval(
        self, c: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The interval vector of ``g = cᵀG`` for rows c (R, n): ``(g_lo, g_hi)``, each (R, n),
        in (row units)/s² per N·m; exact for G in its elementwise interval."""
        mid = c @ self.g_mid
        rad = np.abs(c) @ self.g_rad
        return mid - rad, mid + rad

    def residual_upper(self, c: NDArray[np.float64]) -> NDArray[np.float64]:
        """Upper bound of ``c·r`` (row units/s²) for rows c (R, n) over the residual intervals."""
        return np.maximum(c * self.c_max, c * self.c_min).sum(axis=1)

    # ------------------------------------------------------------------ record and refits
    def start_iteration(self) -> None:
        """Begin an iteration's record."""
        self._rec_y, self._rec_u = [], []
        self._has_next = False
        self._steps = 0

    def record(
        self, position: list[float] | NDArray[np.float64], u: list[float] | NDArray[np.float64]
    ) -> bool:
        """Step k's measured positions (rad) and the input sent (N·m); True when a refit changed
        the estimates."""
        self._rec_y.append(list(position))
        self._rec_u.append(list(u))
        self._steps += 1
        if not self.identified.all() and self._steps % self.refit_interval == 0:
            return self._refit(partial=True)
        return False

    def observe_next(self, position: list[float] | NDArray[np.float64]) -> None:
        """The measurement after the last step of the iteration (completes the record)."""
        self._rec_y.append(list(position))
        self._has_next = True

    def end_iteration(self) -> bool:
        """Store the iteration's record and refit on the last two; True when anything changed."""
        seg = self._current_segment()
        if seg is not None:
            self._segments.append(seg)
            del self._segments[: -self.history]
        self._rec_y, self._rec_u = [], []
        return self._refit(partial=False)

    def _current_segment(self) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
        m = len(self._rec_u) if self._has_next else len(self._rec_u) - 1
        if m < 2:
            return None
        y = np.array(self._rec_y[: m + 1])
        u = np.array(self._rec_u[:m])
        return y, u

    def _refit(self, partial: bool) -> bool:
        segs = list(self._segments)
        if partial:
            cur = self._current_segment()
            if cur is not None:
                segs.append(cur)
        if not segs:
            return False
        fit = identify_coupled_gain(
            segs,
            self.dt,
            delay=self.delay,
            window=self.window // 2 if partial else self.window,
            noise=self.noise,
            confidence=self.confidence,
            min_speed=self.min_speed,
        )
        self.last_fit = fit
        k = self.confidence
        ok = np.isfinite(fit.g).all(axis=1) & (np.diag(fit.g) > k * np.diag(fit.se))
        if not ok.any():
            return False
        lo = np.where(ok[:, None], fit.g - k * fit.se, -np.inf)
        hi = np.where(ok[:, None], fit.g + k * fit.se, np.inf)
        self.identified = ok | self.identified if partial else ok
        keep = self.identified & ~ok  # identified before, not refitted now: keep their bounds
        lo[keep], hi[keep] = (self.g_mid - self.g_rad)[keep], (self.g_mid + self.g_rad)[keep]
        self.c_max = np.where(ok, fit.c_max, np.where(keep, self.c_max, 0.0))
        self.c_min = np.where(ok, fit.c_min, np.where(keep, self.c_min, 0.0))
        self._set_bounds(lo, hi)
        return True
