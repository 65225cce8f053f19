"""What the filter learns from its own data: sensor noise, joint state, input gain, residual.

Three pieces, each usable alone, none needing gymnasium or MuJoCo:

* :func:`observer_gains` -- the steady-state Kalman gain and posterior standard deviations of a
  per-joint observer on ``x = (q, v, a)`` (position rad, velocity rad/s, acceleration rad/s²)
  whose acceleration is a random walk driven by jerk noise. The filter runs it on floats with
  the gain fixed between noise re-estimates (:meth:`safety_filter.model.DataDrivenModel.observe`).
* :func:`noise_from_third_difference` -- the noise level behind the running statistics of
  :class:`~safety_filter.model.DataDrivenModel`: the third difference of white position noise of
  standard deviation σ has variance 20 σ², while a trajectory whose acceleration changes
  smoothly contributes only ``dt³·jerk``.
* :func:`identify_gain` -- the input gain ``b`` (rad/s² per N·m, i.e. 1/inertia) of each joint
  from one recorded iteration, by an *output-error* regression on windows: the measured
  position over a window is fitted by a cubic in time (initial position, velocity, a slowly
  varying residual acceleration) plus ``b`` times the double integral of the applied input.
  The regressors are built from the applied inputs only, never from the noisy outputs, so the
  filter's own corrections (which depend on past noise) do not bias ``b̂`` the way a
  least-squares fit of differenced accelerations does (closed-loop identification). The
  confidence interval is cluster-robust: the spread of per-window estimates, not the residual
  of one fit, so correlated model error widens it honestly. The same fit run at several input
  delays gives a delay estimate (:func:`identify_delay`).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "GainEstimate",
    "ObserverGains",
    "identify_delay",
    "identify_gain",
    "noise_from_third_difference",
    "observer_gains",
]


class ObserverGains(NamedTuple):
    """Fixed gains of the (q, v, a) observer and its posterior standard deviations.

    Attributes:
        position: gains (l_q, l_v, l_a) applied to the position innovation (1, 1/s, 1/s²).
        velocity: gains applied to the velocity innovation (None when no velocity is measured).
        std: posterior standard deviations (σ_q rad, σ_v rad/s, σ_a rad/s²).
    """

    position: tuple[float, float, float]
    velocity: tuple[float, float, float] | None
    std: tuple[float, float, float]


def observer_gains(
    dt: float, position_std: float, jerk_std: float, velocity_std: float | None = None
) -> ObserverGains:
    """Steady-state Kalman gains for ``q+ = q + dt v+``, ``v+ = v + dt a``, ``a+ = a + w``.

    The a-priori covariance solves the filtering Riccati equation, computed by the
    structure-preserving doubling algorithm (quadratic convergence, a few dozen 3x3 steps).

    Args:
        dt: control period (s).
        position_std: measurement noise of the position (rad), > 0.
        jerk_std: standard deviation of the acceleration change per step (rad/s² per step).
        velocity_std: measurement noise of a measured velocity (rad/s), or None.

    Returns:
        The gains of a sequential update (position first, then velocity) and the posterior
        standard deviations after both updates.
    """
    f = np.array([[1.0, dt, dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
    # scale the state so the three entries are of similar size (σ from 1e-9 to 1e-3 rad)
    s = np.diag([position_std, position_std / dt, position_std / dt**2])
    si = np.linalg.inv(s)
    fs = si @ f @ s
    qn = si @ np.diag([0.0, 0.0, jerk_std * jerk_std]) @ si
    hm = [np.array([1.0, 0.0, 0.0]) * position_std]
    rv = [position_std**2]
    if velocity_std is not None:
        hm.append(np.array([0.0, 1.0, 0.0]) * position_std / dt)
        rv.append(velocity_std**2)
    hmat = np.array(hm)
    gmat = hmat.T @ np.diag(1.0 / np.array(rv)) @ hmat
    a_k, g_k, h_k = fs.T.copy(), gmat.copy(), qn.copy()
    eye = np.eye(3)
    solve, concatenate, absolute = np.linalg.solve, np.concatenate, np.abs
    for _ in range(60):
        w = solve(eye + g_k @ h_k, concatenate((a_k, g_k), axis=1))
        wa, wg = w[:, :3], w[:, 3:]
        h_new = h_k + a_k.T @ h_k @ wa
        g_k = g_k + a_k @ wg @ a_k.T
        a_k = a_k @ wa
        # np.allclose(h_new, h_k, rtol=1e-12, atol=1e-14) on finite entries, without its
        # Python overhead (a re-tune's solve runs inside a control step)
        done = bool((absolute(h_new - h_k) <= 1e-14 + 1e-12 * absolute(h_k)).all())
        h_k = h_new
        if done:
            break
    p = s @ h_k @ s  # a-priori covariance in the original units
    p = 0.5 * (p + p.T)
    k_pos = p[:, 0] / (p[0, 0] + position_std**2)
    pu = p - np.outer(k_pos, p[0, :])
    k_vel = None
    if velocity_std is not None:
        k_vel = pu[:, 1] / (pu[1, 1] + velocity_std**2)
        pu = pu - np.outer(k_vel, pu[1, :])
    std = np.sqrt(np.maximum(np.diag(pu), 0.0))
    return ObserverGains(
        (float(k_pos[0]), float(k_pos[1]), float(k_pos[2])),
        None if k_vel is None else (float(k_vel[0]), float(k_vel[1]), float(k_vel[2])),
        (float(std[0]), float(std[1]), float(std[2])),
    )


def noise_from_third_difference(mean_square: float) -> float:
    """σ (rad) of white position noise whose third difference has mean square ``mean_square``."""
    return math.sqrt(max(mean_square, 0.0) / 20.0)


class GainEstimate(NamedTuple):
    """One joint's input gain and residual acceleration from recorded data.

    Attributes:
        b: pooled estimate of b (rad/s² per N·m), NaN when too few windows inform it.
        std: its cluster-robust standard error.
        windows: number of informative windows.
        residual_rms: RMS of the fit residual (rad) over the informative windows.
        c_max: upper confidence bound of the residual acceleration (rad/s², input-independent
            part: gravity error, friction, coupling, disturbance) over the windows, with
            ``confidence`` standard errors of the fit and of b̂ (what braking toward an upper
            bound plans with).
        c_min: the matching lower confidence bound.
        c_max_receding: the upper bound over the windows that move down, away from an upper
            bound (what following a falling upper bound faces).
        c_min_receding: the lower bound over the windows that move up, away from a lower bound.
        c_lowest, c_highest: the lowest and highest residual over every window (with the same
            spread), each direction of motion, an unseen direction the seen one's mirrored: the
            band the data put the residual in, which the change monitor holds the observed
            acceleration to.

    Dry friction turns with the motion: a direction of motion without informative windows gets
    the other direction's interval mirrored (its residual taken as friction, the worst case the
    data allow).
    """

    b: float
    std: float
    windows: int
    residual_rms: float
    c_max: float
    c_min: float
    c_max_receding: float
    c_min_receding: float
    c_lowest: float
    c_highest: float


_NO_ESTIMATE = GainEstimate(*(math.nan, math.nan, 0), *(math.nan,) * 7)


def _windows(
    y: NDArray[np.float64], u: NDArray[np.float64], delay: int, window: int, dt: float
) -> tuple[NDArray[np.float64], ...] | None:
    """Per window: position change, applied input, measured velocity (smoothed) and |u| max."""
    t_len = u.shape[0]
    if t_len <= delay + window:
        return None
    applied = np.empty(t_len)
    applied[:delay] = u[0]
    applied[delay:] = u[: t_len - delay]
    nw = (t_len - delay) // window
    s0 = t_len - nw * window
    ua = applied[s0:].reshape(nw, window)
    ys = y[s0 : s0 + nw * window + 1]
    yy = ys[1:].reshape(nw, window) - ys[:-1:window][:nw, None]
    # velocity for the friction/damping regressors: a centred difference over ±5 samples (the
    # noise is averaged, and only its sign and integral enter)
    h = 5
    yp = np.concatenate([np.full(h, y[0]), y, np.full(h, y[-1])])
    vel = (yp[2 * h :] - yp[: -2 * h]) / (2 * h * dt)
    va = vel[s0 + 1 : s0 + nw * window + 1].reshape(nw, window)
    return yy, ua, va, np.abs(ua).max(axis=1)


def identify_gain(
    segments: list[tuple[NDArray[np.float64], NDArray[np.float64]]],
    dt: float,
    *,
    delay: int = 0,
    window: int = 400,
    min_motion: float = 0.0,
    noise: float = 0.0,
    min_speed: float = 0.02,
    confidence: float = 3.0,
) -> GainEstimate:
    """Estimate b of one joint from recorded segments ``(y, u)``.

    Each segment holds measured positions ``y`` (T+1,) and the inputs ``u`` (T,) the filter
    sent; with an input delay d the plant applied ``u[k - d]`` between samples k and k+1.
    Windows never straddle two segments (an iteration's reset). Per window the position change
    is regressed on the input's double integral (b), a cubic in time (start position and
    velocity, a residual acceleration drifting linearly), and the double integrals of the
    velocity's sign and of the velocity (dry friction and damping, which would otherwise bias b
    because they follow the motion the input causes).

    Args:
        segments: the recorded data, oldest first.
        dt: control period (s).
        delay: input delay d (steps) assumed by the fit.
        window: samples per window.
        min_motion: windows whose position range is below this (rad) are skipped.
        noise: position noise σ (rad).
        min_speed: windows in which the (smoothed) velocity comes within this (rad/s), or 5
            noise levels, of zero are skipped: near rest, dry friction (and a regularised or
            Stribeck friction model on a real joint) acts like a large damping and hides the
            input's effect.
        confidence: number of standard errors in ``c_max``/``c_min``.

    Returns:
        The pooled estimate; NaN entries with fewer than 3 informative windows.
    """
    parts = [
        p
        for p in (
            _windows(np.asarray(yv, float), np.asarray(uv, float), delay, window, dt)
            for yv, uv in segments
        )
        if p is not None
    ]
    if not parts:
        return _NO_ESTIMATE
    yy = np.concatenate([p[0] for p in parts])
    ua = np.concatenate([p[1] for p in parts])
    va = np.concatenate([p[2] for p in parts])
    umax = np.concatenate([p[3] for p in parts])
    # windows in which the joint keeps moving one way: dry friction is then a constant the cubic
    # absorbs; where the joint stops or turns, stiction hides the input's effect (b_w -> 0)
    v_noise = math.sqrt(2.0) * noise / (10.0 * dt)
    v_min = max(min_speed, 5.0 * v_noise)
    vmin_w = va.min(axis=1)
    vmax_w = va.max(axis=1)
    one_way = (vmin_w > v_min) | (vmax_w < -v_min)
    good = (np.ptp(yy, axis=1) > min_motion) & one_way
    if good.sum() < 3:
        return _NO_ESTIMATE._replace(windows=int(good.sum()))
    yy, ua, umax = yy[good], ua[good], umax[good]
    moving_up = (vmin_w > v_min)[good]
    w = yy.shape[1]
    # position response to the applied input from rest: semi-implicit Euler, v += dt·u, q += dt·v
    pos = np.cumsum(np.cumsum(ua, axis=1), axis=1) * (dt * dt)
    tau = np.arange(1, w + 1, dtype=np.float64) / w
    basis = np.stack([np.ones(w), tau, tau**2, tau**3], axis=1)
    pinv = np.linalg.pinv(basis)
    # Frisch-Waugh: b from what the input explains beyond the cubic (a constant input is a
    # parabola, indistinguishable from a residual acceleration: weight ~0, not a false b)
    ry = yy - (yy @ pinv.T) @ basis.T
    ru = pos - (pos @ pinv.T) @ basis.T
    weight = np.einsum("ij,ij->i", ru, ru)
    cross = np.einsum("ij,ij->i", ru, ry)
    with np.errstate(divide="ignore", invalid="ignore"):
        b_w = cross / weight
        res_w = ry - b_w[:, None] * ru
        s2 = np.einsum("ij,ij->i", res_w, res_w) / max(w - 5, 1)
        var_w = s2 / weight
    # excitation beyond the cubic must be more than rounding of the input's own response
    excited = weight > 1e-12 * np.einsum("ij,ij->i", pos, pos)
    ok = np.isfinite(b_w) & np.isfinite(var_w) & (var_w > 0) & excited
    # only windows the input excited beyond a cubic inform b: elsewhere the model error, not
    # the noise, decides b_w
    ok &= np.sqrt(np.where(ok, var_w, np.inf)) < 0.25 * np.abs(np.where(ok, b_w, 0.0))
    if ok.sum() < 4:
        return _NO_ESTIMATE._replace(windows=int(ok.sum()))
    # inverse-variance pooling around the weighted median; windows further than 4 robust
    # standard deviations from it are dropped (a friction change or a contact spoils one window)
    wt_all = np.where(ok, 1.0 / np.where(ok, var_w, 1.0), 0.0)
    order = np.argsort(np.where(ok, b_w, np.inf))
    cum = np.cumsum(wt_all[order])
    med = float(b_w[order][np.searchsorted(cum, 0.5 * cum[-1])])
    mad = float(np.median(np.abs(b_w[ok] - med))) * 1.4826
    ok &= np.abs(np.where(ok, b_w, np.inf) - med) <= 4.0 * (mad + np.sqrt(np.where(ok, var_w, 0)))
    mm = int(ok.sum())
    if mm < 4:
        return _NO_ESTIMATE._replace(windows=mm)
    wt, bw = wt_all[ok], b_w[ok]
    b = float((wt * bw).sum() / wt.sum())
    # cluster-robust: the spread of the window estimates, never less than their own precision
    var = float((wt * wt * (bw - b) ** 2).sum() / wt.sum() ** 2) * mm / (mm - 1)
    # ... and never below 2 % of b: the window model (cubic residual, rigid joint) has a few
    # per cent of systematic error that no spread shows (e.g. the held joints' coupling)
    se_b = max(math.sqrt(max(var, 1.0 / wt.sum())), 0.02 * abs(b))
    # the residual acceleration of each window: the second derivative of the cubic fitted to
    # y - b̂·response, at either end, with its precision
    coef = (yy[ok] - b * pos[ok]) @ pinv.T  # (mm, 4): 1, τ, τ², τ³
    acc_scale = 1.0 / (w * dt) ** 2
    c0 = 2.0 * coef[:, 2] * acc_scale
    c1 = (2.0 * coef[:, 2] + 6.0 * coef[:, 3]) * acc_scale
    res = ry[ok] - b * ru[ok]
    sig = np.sqrt(np.einsum("ij,ij->i", res, res) / max(w - 5, 1))
    cov = np.linalg.inv(basis.T @ basis)
    g_end = np.array([0.0, 0.0, 2.0, 6.0])
    g_start = np.array([0.0, 0.0, 2.0, 0.0])
    se_c = sig * acc_scale * math.sqrt(max(g_start @ cov @ g_start, g_end @ cov @ g_end))
    spread = confidence * se_c
    # toward each bound: a high quantile over the windows, not their maximum (the maximum of
    # many noisy estimates is mostly noise; the braking curve plans with a fraction of the
    # capacity, and the rows use the observed acceleration at every step)
    hi, lo = np.maximum(c0, c1) + spread, np.minimum(c0, c1) - spread
    up = moving_up[ok]
    # per direction of motion: (upper, lower) end of the residual while moving up / down
    ranges: dict[bool, tuple[float, float]] = {
        d: (float(np.percentile(hi[m], 90)), float(np.percentile(lo[m], 10)))
        for d, m in ((True, up), (False, ~up))
        if m.any()
    }
    for d in (True, False):
        if d not in ranges:  # unseen: the seen direction's residual as friction, mirrored
            seen_hi, seen_lo = ranges[not d]
            ranges[d] = (-seen_lo, -seen_hi)
    # toward a bound: all windows, as braking has always planned (the motion's own friction
    # helps braking, and the capacity never counts a helping residual); away from it: the
    # direction that moves away, whose friction points the other way
    c_max = float(np.percentile(hi, 90))
    c_min = float(np.percentile(lo, 10))
    rms = float(np.sqrt(np.mean(res * res)))
    # the band the residual may take: every window's extremes, each direction of motion, an
    # unseen direction the seen one's mirrored (friction turns with the motion)
    extremes = {
        d: (float(hi[m].max()), float(lo[m].min()))
        for d, m in ((True, up), (False, ~up))
        if m.any()
    }
    for d in (True, False):
        if d not in extremes:
            seen_hi, seen_lo = extremes[not d]
            extremes[d] = (-seen_lo, -seen_hi)
    band_lo = min(extremes[True][1], extremes[False][1])
    band_hi = max(extremes[True][0], extremes[False][0])
    return GainEstimate(
        b, se_b, mm, rms, c_max, c_min, ranges[False][0], ranges[True][1], band_lo, band_hi
    )


def identify_delay(
    segments: list[tuple[NDArray[np.float64], NDArray[np.float64]]],
    dt: float,
    max_delay: int,
    *,
    window: int = 400,
    min_motion: float = 0.0,
    noise: float = 0.0,
    margin: float = 0.1,
) -> tuple[int, list[float]]:
    """The input delay (steps) in ``0 … max_delay`` whose gain fit leaves the smallest residual.

    A delay d > 0 is accepted only when its residual is below ``1 - margin`` times the residual
    without delay: under smooth inputs every candidate fits about equally well, and a delay
    that is wrong is worse for the filter than none (it replays inputs that already acted).

    Returns:
        ``(delay, residual_rms_per_delay)``; delay -1 when no candidate could be fitted.
    """
    rms = [
        identify_gain(
            segments, dt, delay=d, window=window, min_motion=min_motion, noise=noise
        ).residual_rms
        for d in range(max_delay + 1)
    ]
    finite = [(r, d) for d, r in enumerate(rms) if math.isfinite(r)]
    if not finite or not math.isfinite(rms[0]):
        return -1, rms
    best_r, best_d = min(finite)
    if best_d > 0 and best_r < (1.0 - margin) * rms[0]:
        return best_d, rms
    return 0, rms
