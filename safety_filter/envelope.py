"""Look-ahead on the bound: the tightest envelope a joint with limited deceleration can follow.

Given an upper bound ``w(t_k)`` over a whole iteration and a deceleration ``a`` (rad/s²) the
joint may rely on, the envelope ``e`` is the largest sampled function with ``e ≤ w`` and second
difference ``(e(k+1) - 2e(k) + e(k-1))/dt² ≥ -a``: a joint on ``e`` moving with ``e``'s slope can
stay on it, because ``e`` never curves down faster than the joint can brake. ``e + a t²/2`` is
then the largest convex function below ``w + a t²/2``, i.e. its lower convex hull, computed once
per iteration in O(T) (monotone chain). Where ``w`` itself curves down faster than ``a`` (a bound
that falls faster than the joint can follow) ``e`` lies below ``w`` *before* that moment: the
filter stays inside early instead of being caught. A lower bound is the mirror image.

After the last sample the bound is taken as constant, so the envelope ends at rest.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

__all__ = ["StartCheck", "check_start", "upper_envelope"]


def upper_envelope(w: NDArray[np.float64], a: float, dt: float) -> NDArray[np.float64]:
    """The envelope of the upper bound ``w`` (rad, shape (T+1,)) for deceleration ``a`` (rad/s²).

    Non-finite samples (no bound) are kept as they are and split the hull.
    """
    w = np.asarray(w, dtype=np.float64)
    out = w.copy()
    if w.size < 3 or not (a > 0.0):
        return out
    t = np.arange(w.size, dtype=np.float64) * dt
    g = w + 0.5 * a * t * t
    finite = np.isfinite(w)
    # a bound that never curves down faster than a is its own envelope (the common case)
    if finite.all():
        d2 = g[2:] - 2.0 * g[1:-1] + g[:-2]
        if (d2 >= -1e-15 * np.maximum(1.0, np.abs(g[1:-1]))).all():
            return out
    # extend with the bound held constant for the time the joint needs to stop from the
    # envelope's end slope (a generous second: beyond it the constant bound is followable)
    idx = np.flatnonzero(finite)
    if idx.size == 0:
        return out
    # split into runs of finite samples
    breaks = np.flatnonzero(np.diff(idx) > 1)
    starts = np.concatenate([[0], breaks + 1])
    ends = np.concatenate([breaks, [idx.size - 1]])
    for s, e in zip(starts, ends, strict=True):
        seg = idx[s : e + 1]
        out[seg] = _hull_segment(t[seg], g[seg]) - 0.5 * a * t[seg] * t[seg]
    return np.minimum(out, w)


def _hull_segment(t: NDArray[np.float64], g: NDArray[np.float64]) -> NDArray[np.float64]:
    """Lower convex hull of the points (t, g), evaluated at every t (linear between vertices)."""
    tl, gl = t.tolist(), g.tolist()
    hull: list[int] = []
    for i in range(len(tl)):
        ti, gi = tl[i], gl[i]
        while len(hull) >= 2:
            i1, i2 = hull[-2], hull[-1]
            # drop i2 if it lies on or above the chord i1 -> i
            if (gl[i2] - gl[i1]) * (ti - tl[i1]) >= (gi - gl[i1]) * (tl[i2] - tl[i1]):
                hull.pop()
            else:
                break
        hull.append(i)
    hv = np.asarray(hull)
    return np.interp(t, t[hv], g[hv])


class StartCheck(NamedTuple):
    """Whether a safe path exists from the start state, per joint and bound.

    Attributes:
        safe: True when braking at the planned deceleration keeps the joint under the bound.
        time: time (s) of the largest predicted violation (NaN when safe).
        violation: the largest predicted violation (rad, 0 when safe).
    """

    safe: bool
    time: float
    violation: float


def check_start(w: NDArray[np.float64], q0: float, v0: float, a: float, dt: float) -> StartCheck:
    """Brake at ``a`` (rad/s²) from ``(q0, v0)`` toward an upper bound ``w`` (T+1,) and report the
    largest excess over ``w`` along the way (the joint moves away at ``a`` once stopped, as the
    envelope allows; with ``a <= 0`` no input decelerates it: it keeps its speed, or speeds up
    toward the bound)."""
    w = np.asarray(w, dtype=np.float64)
    t = np.arange(w.size, dtype=np.float64) * dt
    q = q0 + v0 * t - 0.5 * a * t * t
    excess = np.where(np.isfinite(w), q - w, -np.inf)
    k = int(np.argmax(excess))
    worst = float(excess[k])
    if worst <= 0.0:
        return StartCheck(True, float("nan"), 0.0)
    return StartCheck(False, float(t[k]), worst)
