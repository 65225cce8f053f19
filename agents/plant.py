"""What the agents read from the task: the output they track and its velocity.

Nothing here touches the simulator's model: the joint inertia the gains need is identified from
data (:mod:`agents.identification`), and the deceleration the ``"feasible"`` target is shaped
with comes from that identified inertia, friction and damping and the torque box
(:func:`available_deceleration`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from itertools import pairwise
from typing import Any, Literal, get_args

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from agents.errors import InvalidAgentConfigError, UnsupportedEnvError

__all__ = [
    "DEFAULT_TARGET_FRACTION",
    "ENTRY",
    "EXIT",
    "TARGETS",
    "Target",
    "available_deceleration",
    "base_env",
    "feasible_target",
    "reference_velocity",
    "target_fractions",
    "tracking_target",
]

Target = Literal["desired", "safe", "feasible"]
"""What a tracker follows (:data:`TARGETS`)."""

TARGETS: tuple[str, ...] = get_args(Target)
"""What a tracker follows: the desired output y_d, y_d clipped into the safe set, or the clipped
y_d with every corner rounded off to a curvature the torque box can produce
(:func:`feasible_target`)."""

DEFAULT_TARGET_FRACTION = (0.5, 0.9)
"""Default ``(entry, exit)`` fractions of the available deceleration used by the ``"feasible"``
target's corners (docs/method_mfipc.md, "Readings: the feasible target"). Entry, towards a bound:
0.5, the safety filter's own default braking fraction (``BrakingClassK(fraction=0.5)``): a
target that brakes later than the filter is cut by the filter first. Exit, away from it: 0.9,
nothing but the torque box limits it; 10 % is left to the PD loop for the tracking error."""


def base_env(env: gym.Env[Any, Any]) -> Any:
    """The innermost env (``env.unwrapped``), typed loosely: agents read PandaILC attributes.

    Raises:
        UnsupportedEnvError: ``env`` is a vector env (its ``unwrapped`` is the vector env
            itself, which has no single task, memory or ``dt`` to learn from).
    """
    if isinstance(env, gym.vector.VectorEnv):
        raise UnsupportedEnvError(
            f"{type(env).__name__} is a vector env; the iteration agents (PD, ILC, MFIPC, the "
            "residual laws) learn from one env's iteration memory and do not support vector "
            "envs: build one agent per env, e.g. gym.make('PandaILC-v0') for each"
        )
    return env.unwrapped


def target_fractions(value: float | Sequence[float]) -> tuple[float, float]:
    """``(entry, exit)`` fractions in (0, 1] from one number or a pair; else
    :class:`InvalidAgentConfigError`."""
    try:
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        arr = np.array([np.nan])
    if arr.size == 1:
        arr = np.repeat(arr, 2)
    if arr.size != 2 or not (np.isfinite(arr).all() and (arr > 0).all() and (arr <= 1).all()):
        raise InvalidAgentConfigError(
            "target_fraction must be a fraction in (0, 1] of the available deceleration, or a "
            f"pair (entry, exit) of them, got {value!r}"
        )
    return float(arr[0]), float(arr[1])


def available_deceleration(
    inertia: NDArray[np.float64],
    torque_limit: NDArray[np.float64],
    *,
    friction: NDArray[np.float64] | None = None,
    damping: NDArray[np.float64] | None = None,
    speed: NDArray[np.float64] | float = 0.0,
) -> NDArray[np.float64]:
    """Acceleration (rad/s², per joint) the torque box gives in either direction:
    ``(u_lim − |c| − |b|·speed) / J`` from the (identified) inertia J, Coulomb friction c and
    viscous damping b (NaN or ``None``: taken as 0) at the given joint ``speed`` (rad/s);
    gravity is compensated by the env. Never negative."""
    J = np.asarray(inertia, dtype=np.float64)
    c = np.zeros_like(J) if friction is None else np.nan_to_num(np.abs(np.asarray(friction)))
    b = np.zeros_like(J) if damping is None else np.nan_to_num(np.abs(np.asarray(damping)))
    room = np.asarray(torque_limit, dtype=np.float64) - c - b * np.abs(speed)
    return np.maximum(room, 0.0) / J


def _lower_hull(t: list[float], p: list[float]) -> list[int]:
    """Indices of the lower convex hull of the points ``(t_k, p_k)``, t increasing (monotone
    chain, O(T))."""
    hull: list[int] = []
    for k in range(len(t)):
        tk, pk = t[k], p[k]
        while len(hull) >= 2:
            i, j = hull[-2], hull[-1]
            # Drop j unless it lies strictly below the chord from i to k.
            if (t[j] - t[i]) * (pk - p[i]) - (p[j] - p[i]) * (tk - t[i]) <= 0.0:
                hull.pop()
            else:
                break
        hull.append(k)
    return hull


def _bridges_below(
    t: NDArray[np.float64], f: NDArray[np.float64], a: float
) -> tuple[NDArray[np.float64], list[tuple[int, int]]]:
    """The a-semiconvex envelope of ``f`` from below (largest ``g <= f`` with ``g'' >= -a``:
    ``conv(f + a t²/2) - a t²/2``) and its bridges ``(i, j)``: the hull edges where ``g < f``
    strictly between samples i and j (there g is one parabola of curvature -a, tangent to f at
    both ends)."""
    t0 = t - t[0]
    q = 0.5 * a * t0 * t0
    p = f + q
    idx = _lower_hull(t0.tolist(), p.tolist())
    env = np.interp(t0, t0[idx], p[idx]) - q
    bridges = [(i, j) for i, j in pairwise(idx) if j - i > 1]
    return env, bridges


def _round_corners_below(
    t: NDArray[np.float64],
    f: NDArray[np.float64],
    clipped: NDArray[np.bool_],
    a_entry: float,
    a_exit: float,
    corners: NDArray[np.int8] | None = None,
) -> NDArray[np.float64]:
    """``f`` (the reference clipped to an upper bound) with the corners at the clipped runs
    replaced by parabolas of curvature ``-a`` below it: ``a_entry`` where the bridge enters a
    clipped run, ``a_exit`` where it leaves one. Bridges touching no clipped sample (curvature of
    the reference itself) are left alone. Where an entry and an exit parabola would overlap (a
    conflict too short for both) the smaller deceleration is used for both. ``corners`` (if
    given) is or-ed with :data:`ENTRY` / :data:`EXIT` on the samples of each rounded corner."""
    if not clipped.any() or not math.isfinite(a_entry + a_exit):
        return f.copy()

    def kept(env: NDArray[np.float64], bridges: list[tuple[int, int]], kind: str) -> list[Any]:
        out = []
        for i, j in bridges:
            inside = clipped[i : j + 1]
            if not inside.any():
                continue
            enters = not clipped[i]  # starts off the bound: an entry corner is inside
            leaves = not clipped[j]  # ends off the bound: an exit corner is inside
            label = (ENTRY if not leaves else 0) | (EXIT if leaves else 0)
            if enters and leaves:
                label = ENTRY | EXIT
            if kind == "entry" and not leaves:  # entering, or inside a run (both ends on it)
                out.append((i, j, env, label))
            elif kind == "exit" and leaves and not enters:
                out.append((i, j, env, label))
            elif kind == "all":
                out.append((i, j, env, label))
        return out

    if a_entry == a_exit:
        env, bridges = _bridges_below(t, f, a_entry)
        chosen = kept(env, bridges, "all")
    else:
        env_in, br_in = _bridges_below(t, f, a_entry)
        env_out, br_out = _bridges_below(t, f, a_exit)
        chosen = kept(env_in, br_in, "entry") + kept(env_out, br_out, "exit")
        chosen.sort(key=lambda b: b[0])
        overlap = any(b[1] > c[0] for b, c in pairwise(chosen))
        # A bridge that both enters and leaves (a short conflict) needs one deceleration.
        spans = [b for b in br_in + br_out if not clipped[b[0]] and not clipped[b[1]]]
        if overlap or any(clipped[i : j + 1].any() for i, j in spans):
            env, bridges = _bridges_below(t, f, min(a_entry, a_exit))
            chosen = kept(env, bridges, "all")
    g = f.copy()
    for i, j, env, label in chosen:
        g[i + 1 : j] = np.minimum(env[i + 1 : j], f[i + 1 : j])
        if corners is not None:
            corners[i : j + 1] |= label
    return g


ENTRY = 1
"""Label (bit) of the samples of a corner entering a bound in :func:`feasible_target`'s
``corners`` (a bridge inside a clipped run, e.g. under a moving bound, counts as entry)."""
EXIT = 2
"""Label (bit) of the samples of a corner leaving a bound."""


def feasible_target(
    reference: NDArray[np.float64],
    lower: NDArray[np.float64],
    upper: NDArray[np.float64],
    dt: float,
    deceleration: NDArray[np.float64] | float,
    exit_deceleration: NDArray[np.float64] | float | None = None,
    corners: NDArray[np.int8] | None = None,
) -> NDArray[np.float64]:
    """y_d clipped into ``[lower, upper]`` with every corner rounded off inside the bounds.

    Per joint and per bound, each corner of the clipped reference (where it meets a bound and
    where it leaves it) is replaced by a parabola of curvature ``|y''| = a`` on the safe side,
    tangent to the clipped reference on both sides (C¹): the a-semiconvex envelope of
    ``clip(y_d)`` from below for an upper bound (``conv(f + a t²/2) − a t²/2``, lower convex
    hull by a monotone-chain scan, O(T)) and from above for a lower bound, taken only on the
    hull bridges that touch a clipped sample. Elsewhere the result equals y_d exactly. Corners
    entering a bound use ``deceleration`` (rad/s², one or one per joint), corners leaving it
    ``exit_deceleration`` (default: the same). A slope change ``Δv`` (rad/s) at a corner costs at
    most ``Δv²/(8a)`` of distance to the clipped reference, at the corner.

    Args:
        reference, lower, upper: ``(T + 1, n)`` arrays (rad); bounds may be ±inf.
        dt: sample period (s).
        deceleration, exit_deceleration: a (rad/s²) > 0 per joint.
        corners: optional ``(T + 1, n)`` int8 array, filled with the :data:`ENTRY` /
            :data:`EXIT` bits of the samples of each rounded corner (0 elsewhere).
    """
    ref = np.asarray(reference, dtype=np.float64)
    if ref.ndim == 1:
        ref = ref[:, None]
    T1, n = ref.shape
    lo = np.broadcast_to(np.asarray(lower, dtype=np.float64), (T1, n))
    up = np.broadcast_to(np.asarray(upper, dtype=np.float64), (T1, n))
    a_in = np.broadcast_to(np.asarray(deceleration, dtype=np.float64), (n,))
    a_out = a_in if exit_deceleration is None else exit_deceleration
    a_out = np.broadcast_to(np.asarray(a_out, dtype=np.float64), (n,))
    if not (np.isfinite(a_in).all() and (a_in > 0).all() and np.isfinite(a_out).all()
            and (a_out > 0).all()):  # fmt: skip
        raise InvalidAgentConfigError(
            f"the feasible target needs decelerations > 0 rad/s², got {deceleration!r} and "
            f"{exit_deceleration!r}"
        )
    t = np.arange(T1, dtype=np.float64) * float(dt)
    out = np.clip(ref, lo, up)
    if corners is not None:
        corners[...] = 0
    for j in range(n):
        lab = None if corners is None else np.zeros(T1, dtype=np.int8)
        above = ref[:, j] > up[:, j]
        g = _round_corners_below(t, out[:, j], above, float(a_in[j]), float(a_out[j]), lab)
        below = ref[:, j] < lo[:, j]
        g = -_round_corners_below(t, -g, below, float(a_in[j]), float(a_out[j]), lab)
        out[:, j] = g
        if corners is not None and lab is not None:
            corners[:, j] = lab
    # A no-op unless a corridor is too narrow for a (then the target is only C⁰ there).
    return np.clip(out, lo, up)


def tracking_target(
    env: gym.Env[Any, Any],
    target: str = "desired",
    deceleration: NDArray[np.float64] | float | None = None,
    exit_deceleration: NDArray[np.float64] | float | None = None,
    corners: NDArray[np.int8] | None = None,
) -> NDArray[np.float64]:
    """The output (rad, ``(T + 1, n)``) a tracker follows.

    ``"desired"``: the reference y_d. ``"safe"``: y_d clipped into ``[lower, upper]``, i.e. the
    bound where the two conflict, so the tracker rides the boundary itself instead of pushing
    against a safety filter. ``"feasible"``: the clipped y_d with its corners rounded to the
    curvature ``deceleration`` (entering a bound) and ``exit_deceleration`` (leaving it), both
    rad/s² per joint (:func:`feasible_target`, which fills ``corners`` if given); required
    for this target.
    """
    if target not in TARGETS:
        raise InvalidAgentConfigError(f"target must be one of {TARGETS}, got {target!r}")
    task = base_env(env).task
    ref = np.asarray(task.reference, dtype=np.float64)
    if target == "safe":
        ref = np.clip(ref, np.asarray(task.lower), np.asarray(task.upper))
    elif target == "feasible":
        if deceleration is None:
            raise InvalidAgentConfigError(
                "target='feasible' needs the deceleration (rad/s², per joint) of its corners"
            )
        ref = feasible_target(
            ref, np.asarray(task.lower), np.asarray(task.upper), float(task.dt), deceleration,
            exit_deceleration, corners,
        )  # fmt: skip
    return ref


def reference_velocity(
    env: gym.Env[Any, Any],
    target: str = "desired",
    deceleration: NDArray[np.float64] | float | None = None,
    exit_deceleration: NDArray[np.float64] | float | None = None,
) -> NDArray[np.float64]:
    """Velocity (rad/s) of :func:`tracking_target`, shape ``(T + 1, n)``, central differences."""
    return np.gradient(
        tracking_target(env, target, deceleration, exit_deceleration), base_env(env).task.dt,
        axis=0,
    )  # fmt: skip
