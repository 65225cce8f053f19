"""The best safe trajectory under the torque box (PRIVILEGED: computed with the true model).

RMSE outside the conflict charges a learner for error that no safe controller can avoid: after
a conflict the joint has to brake onto the bound before the reference crosses it and catch up a
reference that moves away afterwards. This module computes, per task and plant, the trajectory
of each controlled joint that

* stays inside the task's bounds, ``lower(k) <= y(k) <= upper(k)`` at every sample ``k = 1..T``;
* is reachable under the torque box with the true joint dynamics (below), from the start pose at
  rest;
* is closest to the reference in least squares, ``min sum_k (y(k) - y_d(k))²``;

and :func:`tracking_metrics` measures an iteration against it (``rmse_to_best_safe``) next to the
usual ``rmse_outside_conflict``. It is an evaluation yardstick, not a controller: it reads the
MuJoCo model (inertia, damping, friction) that a real robot does not give, and every result
that uses it is labelled "privileged / true model".

Joint model (per controlled joint ``j``, decoupled)
---------------------------------------------------
The environment's plant is MuJoCo with gravity compensation, ``implicitfast`` integration at
``dt = 1 ms`` and ``u(k)`` acting on ``y(k+1)``. Each controlled joint is taken as

    J a(k) + d v(k+1) + f_c(k) + w(k) = u(k),   |u(k)| <= u_max,
    v(k+1) = v(k) + dt a(k),   y(k+1) = y(k) + dt v(k+1),   y(0) = q_0, v(0) = 0,

with ``J`` (kg·m²) the diagonal entry of the joint-space inertia (``mj_fullM``, armature
included) at the start pose, the other joints rigid (held joints sit on stiff springs; the
controlled joints' coupling terms ``M_jl a_l`` are left out: joints are **decoupled**), ``d``
(N·m·s/rad) the joint damping (implicit, as MuJoCo integrates it), ``f_c`` the dry friction of
magnitude at most ``f`` (N·m, ``dof_frictionloss``) and ``w`` the env's torque disturbance of
amplitude at most ``disturbance`` (N·m, 0 by default). Friction and disturbance are taken at
their worst, against the motion: the QP constrains the net torque ``|J a + d v| <= u_max - f -
disturbance``, so every trajectory it returns is reachable whatever the friction does (a slightly
cautious reading: where friction would help a braking joint, the yardstick does not use it).
With a payload (``payload_mass > 0``, drawn per iteration in ``[0, payload_mass]``), the row
holds for the inertia with no payload and with the heaviest, hence for every draw between
(the row is linear in ``J``).

The QP, per joint: wherever ``y = y_d`` is safe and reachable (the reference inside the bounds by
:data:`BOUND_MARGIN` and its own net torque inside the box) the best safe trajectory is the
reference; around the other samples, in windows padded by :data:`DEFAULT_PADDING` s on each side,
the variables are the positions ``y(k)`` (rad) at 1 kHz, with ``v(k+1) = (y(k+1) - y(k)) / dt``
and ``a(k) = (v(k+1) - v(k)) / dt``; the rows are the bounds (kept :data:`BOUND_MARGIN` inside)
and the net torque ``J a(k) + d v(k+1)`` (one row per step and inertia, three non-zeros each),
and the window starts and ends in the reference's state (two fixed samples at each end). The
objective is ``sum (y(k) - y_d(k))²``. It is solved by proxsuite's sparse ProxQP with the
duality-gap check on; its primal and dual residuals are then recomputed here, and the bounds and
the torque box are checked on the trajectory itself. The padding assumes the best safe
trajectory rejoins the reference within it (a test doubles it and finds the same answer).
"""

from __future__ import annotations

import copy
import hashlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from panda_ilc_env.errors import BestSafeSolverError, InvalidTaskError
from panda_ilc_env.memory import IterationRecord
from panda_ilc_env.task import TaskProfile

__all__ = [
    "BOUND_MARGIN",
    "BestSafeTrajectory",
    "JointDynamics",
    "best_safe_for_env",
    "clear_cache",
    "plants_from_env",
    "solve_best_safe",
    "tracking_metrics",
]

BOUND_MARGIN = 1e-7
"""How far (rad) inside the bounds the QP keeps the trajectory, so that the roll-out of its
accelerations stays inside them despite the solver's residuals."""

_EPS_ABS = 1e-9
DEFAULT_PADDING = 1.0
"""Seconds of free trajectory before and after each stretch where y = y_d will not do."""
_TORQUE_TOL = 1e-9  # N·m: the verified torque rows hold to this


@dataclass(frozen=True)
class JointDynamics:
    """The true dynamics of one controlled joint (privileged: read from the MuJoCo model; the
    simulated plant of the filter's tests is :class:`safety_filter.testing.JointPlant`).

    Attributes:
        inertia_min: smallest joint inertia J in kg·m² (no payload).
        inertia_max: largest joint inertia J in kg·m² (the heaviest payload; = inertia_min
            without one).
        damping: viscous damping d in N·m·s/rad.
        friction: dry friction magnitude f in N·m.
        torque_limit: the torque box |u| <= torque_limit in N·m.
        disturbance: largest torque disturbance amplitude in N·m (0 without one).
    """

    inertia_min: float
    inertia_max: float
    damping: float
    friction: float
    torque_limit: float
    disturbance: float = 0.0

    @property
    def net_limit(self) -> float:
        """The net torque bound |J a + d v| <= u_max - f - disturbance (N·m)."""
        return self.torque_limit - self.friction - self.disturbance

    def inertias(self) -> tuple[float, ...]:
        """The inertias (kg·m²) at which the torque rows are imposed (one or two)."""
        if self.inertia_max > self.inertia_min:
            return (self.inertia_min, self.inertia_max)
        return (self.inertia_min,)


@dataclass(frozen=True)
class BestSafeTrajectory:
    """The best safe trajectory of a task (privileged / true model).

    Attributes:
        position: y(k) in rad, shape ``(T + 1, n)``, ``y(0)`` the start pose.
        velocity: v(k) in rad/s, shape ``(T + 1, n)``.
        acceleration: a(k) in rad/s², shape ``(T, n)`` (``a(k)`` moves ``y(k+1)``).
        net_torque: ``J a(k) + d v(k+1)`` in N·m at the nominal (smallest) inertia, shape
            ``(T, n)``; within ``± net_limit`` of each joint.
        reference: y_d(k) in rad, shape ``(T + 1, n)``.
        conflict: the task's conflict mask, shape ``(T + 1, n)``.
        plants: the joint models used, one per controlled joint.
        max_bound_violation: largest excess (rad) of the roll-out over a bound (<= 0 when inside).
        max_torque_excess: largest excess (N·m) of a torque row over the net limit (<= 0).
        max_primal_residual: largest residual of the QP's rows at the solver's answer.
        max_dual_residual: largest stationarity residual ``|H x + g + A'λ + C'μ|`` there.
        iterations: the solver's iterations, per joint.
    """

    position: NDArray[np.float64]
    velocity: NDArray[np.float64]
    acceleration: NDArray[np.float64]
    net_torque: NDArray[np.float64]
    reference: NDArray[np.float64]
    conflict: NDArray[np.bool_]
    plants: tuple[JointDynamics, ...]
    max_bound_violation: float
    max_torque_excess: float
    max_primal_residual: float
    max_dual_residual: float
    iterations: tuple[int, ...]

    @property
    def rmse_to_reference(self) -> float:
        """RMSE (rad) of the best safe trajectory to the reference over samples 1..T: the error
        that no controller under the torque box can avoid."""
        e = self.reference[1:] - self.position[1:]
        return float(np.sqrt(np.mean(e**2)))

    @property
    def rmse_outside_conflict(self) -> float:
        """RMSE (rad) of the best safe trajectory to the reference outside the conflict, over
        samples 1..T: the part of ``rmse_outside_conflict`` no safe controller can avoid."""
        e = self.reference[1:] - self.position[1:]
        out = ~self.conflict[1:]
        return float(np.sqrt(np.mean(e[out] ** 2))) if out.any() else float("nan")


# ------------------------------------------------------------------------------- plant
def plants_from_env(env: Any) -> tuple[JointDynamics, ...]:
    """The true joint models of a PandaILC-v0 env (privileged): inertia from ``mj_fullM`` at the
    start pose (and with the heaviest payload if ``payload_mass > 0``), damping and friction from
    the model's ``dof_damping`` / ``dof_frictionloss`` as they are now, torque box and
    disturbance from the env's options. Does not change the env (works on copies).

    Raises:
        InvalidTaskError: the env has no MuJoCo model (e.g. the robot env).
    """
    import mujoco

    base = getattr(env, "unwrapped", env)
    model = getattr(base, "model", None)
    if not isinstance(model, mujoco.MjModel):
        raise InvalidTaskError(
            "the best safe trajectory needs the true model: a PandaILC-v0 env with a MuJoCo model"
        )
    idx = np.asarray(base.joint_ids, dtype=np.intp) - 1
    qpos = np.asarray(base.initial_qpos, dtype=np.float64)
    payload = float(getattr(base, "payload_mass", 0.0))
    hand = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "hand")
    nominal_hand = float(getattr(base, "_hand_mass", model.body_mass[hand]))

    def inertia(extra: float) -> NDArray[np.float64]:
        m = copy.copy(model)
        d = mujoco.MjData(m)
        m.body_mass[hand] = nominal_hand + extra
        mujoco.mj_setConst(m, d)
        d.qpos[:] = qpos
        mujoco.mj_forward(m, d)
        full = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, full)
        return np.diag(full)[idx].copy()

    j_min = inertia(0.0)
    j_max = inertia(payload) if payload > 0.0 else j_min
    tl = np.broadcast_to(np.asarray(base.torque_limit, dtype=np.float64), idx.shape)
    dist = float(getattr(base, "disturbance", 0.0))
    return tuple(
        JointDynamics(
            inertia_min=float(min(j_min[j], j_max[j])),
            inertia_max=float(max(j_min[j], j_max[j])),
            damping=float(model.dof_damping[idx[j]]),
            friction=float(model.dof_frictionloss[idx[j]]),
            torque_limit=float(tl[j]),
            disturbance=dist,
        )
        for j in range(idx.size)
    )


# ------------------------------------------------------------------------------- the QP
_CACHE: dict[str, BestSafeTrajectory] = {}


def clear_cache() -> None:
    """Forget every cached best safe trajectory."""
    _CACHE.clear()


def _key(task: TaskProfile, plants: Sequence[JointDynamics], start: NDArray[np.float64]) -> str:
    h = hashlib.sha256()
    for a in (task.reference, task.upper, task.lower, start):
        h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
    h.update(repr((task.dt, task.horizon, tuple(plants))).encode())
    return h.hexdigest()


def solve_best_safe(
    task: TaskProfile,
    plants: Sequence[JointDynamics],
    start_position: Sequence[float] | NDArray[np.float64],
    *,
    padding: float = DEFAULT_PADDING,
    use_cache: bool = True,
) -> BestSafeTrajectory:
    """The best safe trajectory of ``task`` for ``plants`` (one per controlled joint), from
    ``start_position`` (rad) at rest. Cached per task, plant and start (``use_cache=False``
    recomputes).

    Raises:
        InvalidTaskError: wrong number of plants, a non-positive net torque limit, or no
            trajectory under the torque box stays inside the bounds.
        BestSafeSolverError: the solver's answer did not pass the residual checks.
    """
    start = np.asarray(start_position, dtype=np.float64).reshape(-1)
    plants = tuple(plants)
    if len(plants) != task.n_joints or start.size != task.n_joints:
        raise InvalidTaskError(
            f"{task.n_joints} controlled joints need as many plants and start positions, got "
            f"{len(plants)} and {start.size}"
        )
    for j, p in enumerate(plants):
        if not (p.net_limit > 0 and p.inertia_min > 0 and p.damping >= 0):
            raise InvalidTaskError(
                f"joint{task.joints[j]}: the net torque limit u_max - friction - disturbance is "
                f"{p.net_limit:.4g} N·m and the inertia {p.inertia_min:.4g} kg·m²; both must be > 0"
            )
    key = _key(task, plants, start) + f"/{float(padding)}"
    if use_cache and key in _CACHE:
        return _CACHE[key]
    T = task.horizon
    cols = [
        _solve_joint(task, j, plants[j], float(start[j]), padding) for j in range(task.n_joints)
    ]
    pos = np.stack([c["y"] for c in cols], axis=1)
    result = BestSafeTrajectory(
        position=pos,
        velocity=np.stack([c["v"] for c in cols], axis=1),
        acceleration=np.stack([c["a"] for c in cols], axis=1),
        net_torque=np.stack([c["tau"] for c in cols], axis=1),
        reference=np.asarray(task.reference, dtype=np.float64).copy(),
        conflict=np.asarray(task.conflict, dtype=bool).copy(),
        plants=plants,
        max_bound_violation=max(c["bound_excess"] for c in cols),
        max_torque_excess=max(c["torque_excess"] for c in cols),
        max_primal_residual=max(c["pri"] for c in cols),
        max_dual_residual=max(c["dua"] for c in cols),
        iterations=tuple(int(c["iter"]) for c in cols),
    )
    for a in (result.position, result.velocity, result.acceleration, result.net_torque):
        a.flags.writeable = False
    assert result.position.shape == (T + 1, task.n_joints)
    if use_cache:
        _CACHE[key] = result
    return result


def _windows(need: NDArray[np.bool_], pad: int, T: int) -> list[tuple[int, int]]:
    """Merged windows ``(k0, k1)`` of samples (``0 <= k0 < k1 <= T``) around the samples in
    ``need`` (indices 1..T), dilated by ``pad`` samples."""
    out: list[tuple[int, int]] = []
    for k in np.flatnonzero(need) + 1:
        k0, k1 = max(0, int(k) - pad), min(T, int(k) + pad)
        if out and k0 <= out[-1][1]:
            out[-1] = (out[-1][0], max(out[-1][1], k1))
        else:
            out.append((k0, k1))
    return out


def _solve_joint(
    task: TaskProfile, j: int, p: JointDynamics, y0: float, padding: float
) -> dict[str, Any]:
    T, dt = task.horizon, task.dt
    r = np.asarray(task.reference[:, j], dtype=np.float64).copy()
    up = np.asarray(task.upper[:, j], dtype=np.float64)
    lo = np.asarray(task.lower[:, j], dtype=np.float64)
    r[0] = y0  # the trajectory starts at the start pose (the task allows 1e-3 rad off it)
    # The net torque y = y_d needs at step k (a(k) moves y(k+1); at rest before t = 0).
    y_ext = np.concatenate(([r[0]], r))
    acc = np.diff(y_ext, 2) / dt**2
    vel = np.diff(r) / dt
    need_torque = np.zeros(T, dtype=bool)
    for J in p.inertias():
        need_torque |= np.abs(J * acc + p.damping * vel) > p.net_limit * (1.0 - 1e-8)
    # Samples where y = y_d will not do: y_d past (or within BOUND_MARGIN of) a bound, or the
    # torque box too small for y_d's own motion.
    need = (r[1:] > up[1:] - BOUND_MARGIN) | (r[1:] < lo[1:] + BOUND_MARGIN) | need_torque
    windows = _windows(need, max(2, round(padding / dt)), T)
    y = r.copy()
    pri = dua = 0.0
    iters = 0
    for k0, k1 in windows:
        y_win, info = _solve_window(r, up, lo, p, dt, k0, k1, task.joints[j])
        y[k0 + 1 : k1 + 1] = y_win
        pri, dua, iters = max(pri, info["pri"]), max(dua, info["dua"]), iters + info["iter"]
    # The dynamics read back from the trajectory itself (v(0) = 0).
    v = np.concatenate(([0.0], np.diff(y) / dt))
    a = np.diff(v) / dt
    tau = p.inertia_min * a + p.damping * v[1:]
    torque_excess = max(
        float((np.abs(Jx * a + p.damping * v[1:]) - p.net_limit).max()) for Jx in p.inertias()
    )
    bound_excess = float(max(np.max(y[1:] - up[1:]), np.max(lo[1:] - y[1:])))
    if bound_excess > 0.0 or torque_excess > _TORQUE_TOL:
        raise BestSafeSolverError(
            f"joint{task.joints[j]}: the answer leaves the bounds by {bound_excess:.2e} rad or "
            f"the torque box by {torque_excess:.2e} N·m"
        )
    return {
        "y": y,
        "v": v,
        "a": a,
        "tau": tau,
        "bound_excess": bound_excess,
        "torque_excess": torque_excess,
        "pri": pri,
        "dua": dua,
        "iter": iters,
        "windows": tuple((k0 * dt, k1 * dt) for k0, k1 in windows),
    }


def _solve_window(
    r: NDArray[np.float64],
    up: NDArray[np.float64],
    lo: NDArray[np.float64],
    p: JointDynamics,
    dt: float,
    k0: int,
    k1: int,
    joint: int,
) -> tuple[NDArray[np.float64], dict[str, Any]]:
    """The positions y(k0+1..k1) (rad) of the best safe trajectory in one window: y(k0-1) and
    y(k0) are the reference's (the start at rest when k0 = 0) and, if k1 < T, so are y(k1-1)
    and y(k1)."""
    import proxsuite
    import scipy.sparse as sp

    T = r.size - 1
    W = k1 - k0
    y_prev = r[k0 - 1] if k0 > 0 else r[0]
    y_now = r[k0]
    target = r[k0 + 1 : k1 + 1]
    ones = np.ones(W)
    eye = sp.identity(W, format="csc")
    # Row i (step k = k0 + i): J (y(k+1) - 2 y(k) + y(k-1)) / dt² + d (y(k+1) - y(k)) / dt,
    # divided by the net limit; the fixed samples y(k0-1), y(k0) go to the right-hand side.
    D2 = sp.diags([ones, -2.0 * ones[:-1], ones[:-2]], [0, -1, -2], shape=(W, W), format="csc")
    D1 = sp.diags([ones, -ones[:-1]], [0, -1], shape=(W, W), format="csc")
    f2 = np.zeros(W)
    f1 = np.zeros(W)
    f2[0] = -2.0 * y_now + y_prev
    if W > 1:
        f2[1] = y_now
    f1[0] = -y_now
    C_rows = [eye]
    u_b = np.where(np.isfinite(up[k0 + 1 : k1 + 1]), up[k0 + 1 : k1 + 1] - BOUND_MARGIN, 1e20)
    l_b = np.where(np.isfinite(lo[k0 + 1 : k1 + 1]), lo[k0 + 1 : k1 + 1] + BOUND_MARGIN, -1e20)
    l_rows, u_rows = [l_b], [u_b]
    lim = 1.0 - 1e-8
    for J in p.inertias():
        cj = J / (dt * dt * p.net_limit)
        cd = p.damping / (dt * p.net_limit)
        C_rows.append((cj * D2 + cd * D1).tocsc())
        off = cj * f2 + cd * f1
        l_rows.append(-lim * ones - off)
        u_rows.append(lim * ones - off)
    C = sp.vstack(C_rows, format="csc")
    lw = np.concatenate(l_rows)
    uw = np.concatenate(u_rows)
    if k1 < T:  # end in the reference's state: y(k1-1), y(k1) are the reference's
        A = sp.csc_matrix(([1.0, 1.0], ([0, 1], [W - 1, W - 2])), shape=(2, W))
        b = np.array([r[k1], r[k1 - 1]])
    else:
        A, b = None, None
    H = 2.0 * eye
    g = -2.0 * target
    qp = proxsuite.proxqp.sparse.QP(W, 0 if A is None else 2, C.shape[0])
    st = qp.settings
    st.eps_abs = _EPS_ABS
    st.eps_rel = 0.0
    st.check_duality_gap = True
    st.eps_duality_gap_abs = 1e-9
    st.eps_duality_gap_rel = 0.0
    st.max_iter = 200_000
    st.eps_primal_inf = 1e-14  # its infeasibility test misfires on these rows (feasible QPs)
    st.eps_dual_inf = 1e-14
    st.verbose = False
    qp.init(H, g, A, b, C, lw, uw)
    qp.solve()
    res = qp.results
    x = np.asarray(res.x, dtype=np.float64).copy()
    status = res.info.status
    if status == proxsuite.proxqp.PROXQP_PRIMAL_INFEASIBLE:
        raise InvalidTaskError(
            f"joint{joint}: no trajectory under the torque box (net {p.net_limit:.3f} N·m) stays "
            f"inside the bounds between t={k0 * dt:.3f} s and t={k1 * dt:.3f} s"
        )
    if status != proxsuite.proxqp.PROXQP_SOLVED or not np.isfinite(x).all():
        raise BestSafeSolverError(
            f"joint{joint}: proxsuite returned {status} after {res.info.iter} iterations"
        )
    # Our own residual checks at the solver's answer (not the solver's word for it).
    mu = np.asarray(res.z, dtype=np.float64)
    cx = C @ x
    pri = float(np.maximum(np.maximum(cx - uw, lw - cx), 0.0).max())
    grad = H @ x + g + C.T @ mu
    if A is not None:
        pri = max(pri, float(np.abs(A @ x - b).max()))
        grad = grad + A.T @ np.asarray(res.y, dtype=np.float64)
    dua = float(np.abs(grad).max())
    if pri > 1e-7 or dua > 1e-6:
        raise BestSafeSolverError(
            f"joint{joint}: residuals of the QP's answer too large (primal {pri:.2e}, dual "
            f"{dua:.2e})"
        )
    return x, {"pri": pri, "dua": dua, "iter": int(res.info.iter)}


# ------------------------------------------------------------------------------- env, metric
def best_safe_for_env(env: Any) -> BestSafeTrajectory:
    """The best safe trajectory of a PandaILC-v0 env's task and true plant (privileged), cached
    per task and plant (it does not depend on the agent)."""
    base = getattr(env, "unwrapped", env)
    idx = np.asarray(base.joint_ids, dtype=np.intp) - 1
    return solve_best_safe(base.task, plants_from_env(base), np.asarray(base.initial_qpos)[idx])


def tracking_metrics(record: IterationRecord, best: BestSafeTrajectory) -> Mapping[str, float]:
    """Both tracking readings of one iteration (rad), over its samples ``1..length``.

    * ``rmse_outside_conflict``: RMSE of ``y_d - y`` over the samples where the reference is
      inside the bounds, as the env computes it (``info["episode_metrics"]``);
    * ``rmse_to_best_safe``: RMSE of ``y* - y`` over all samples, ``y*`` the best safe
      trajectory (privileged / true model): what a learner could still gain under the box;
    * ``best_safe_rmse_outside_conflict``: the same reading as the first for ``y*`` itself,
      the floor of ``rmse_outside_conflict`` under the torque box.

    ``y`` is the record's ``output`` (measured; the true output when the env has no measurement
    noise). Samples that are NaN (an unstable iteration) are left out.

    Raises:
        InvalidTaskError: the record and the trajectory are of different tasks.
    """
    ref = np.asarray(record.reference, dtype=np.float64)
    if ref.shape != best.reference.shape or not np.array_equal(ref, best.reference):
        raise InvalidTaskError("the record's reference is not the best safe trajectory's task")
    L = int(record.length)
    y = np.asarray(record.output, dtype=np.float64)[1 : L + 1]
    ok = np.isfinite(y).all(axis=1)
    y = y[ok]
    e = ref[1 : L + 1][ok] - y
    out = ~((ref > record.upper) | (ref < record.lower))[1 : L + 1][ok]
    gap = best.position[1 : L + 1][ok] - y
    nan = float("nan")
    return {
        "rmse_outside_conflict": float(np.sqrt(np.mean(e[out] ** 2))) if out.any() else nan,
        "rmse_to_best_safe": float(np.sqrt(np.mean(gap**2))) if gap.size else nan,
        "best_safe_rmse_outside_conflict": best.rmse_outside_conflict,
    }
