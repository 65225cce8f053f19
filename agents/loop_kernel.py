"""The compiled control loop (:mod:`agents.loop`): agent law, filter step, env step and
``mj_step`` for many control steps in one call (the optional extra ``[fast]``).

Each part is its component's own compiled arithmetic: the law of :mod:`agents.law`, the
filter's :func:`safety_filter.kernel.step_kernel`, the env's
:func:`panda_ilc_env.kernel.apply_input`
and :func:`~panda_ilc_env.kernel.record_sample`; this module only sequences them, with the env's
:func:`~panda_ilc_env.kernel.physics_step` (MuJoCo's C ``mj_step``) between the input and the
sample.

:func:`run_steps` returns to Python when the loop reaches ``stop`` or a component needs Python:
the filter asks for a refit or an observer re-tune, the first step (MuJoCo's warning counters are
read in Python), a divergence (MuJoCo reset its time), or a non-finite input without a filter.

Importing this module imports numba (and :mod:`panda_ilc_env.kernel`).
"""

from __future__ import annotations

import numba
import numpy as np

from agents.law import FEEDBACK_ONLY, PLAN_ONLY
from panda_ilc_env.kernel import apply_input, physics_step, record_sample
from safety_filter.kernel import I_K, N_INTS, VM, XI, Y, step_kernel

__all__ = ["EXIT_DIVERGED", "EXIT_FILTER", "EXIT_FIRST", "EXIT_NONFINITE", "EXIT_STOP", "run_steps"]

EXIT_STOP = 0
"""Reached ``stop`` (sample ``stop`` recorded)."""
EXIT_FILTER = 1
"""The filter asks for Python (refit / re-tune) after the returned step; its sample is not
recorded yet."""
EXIT_FIRST = 2
"""After the first step, before its sample (the caller reads MuJoCo's warning counters)."""
EXIT_DIVERGED = 3
"""MuJoCo reset itself in the step (its time jumped); the sample is not recorded."""
EXIT_NONFINITE = 4
"""The step's input is not finite (no filter); nothing was applied."""


@numba.njit(cache=True, nogil=True)
def run_steps(
    k, stop, pending, m, d, dt, scratch, u_nom,
    joint_index, torque_limit, qpos, qvel, ctrl, qfrc, disturbance, disturbed,
    position, measured_position, measured_velocity, position_noise, velocity_noise, noisy,
    upper, lower, violation, applied, obs, obs_low, obs_high, q_cols, qd_cols,
    mode, plan, reference, reference_velocity, kp, kd, law_limit, log, law_q, law_qd,
    has_filter, has_vs, filter_q, filter_qd, S, sent, tables, R, iv, C, flat,
    tr_nominal, tr_correction, tr_active, tr_fallback,
):  # fmt: skip  # pragma: no cover - jitted
    """Control steps ``k, k+1, ...`` up to ``stop``; returns ``(k, exit, code, infeasible,
    excess)``: the next step, why it returned (``EXIT_*``), the filter's code of the last step
    (-1: none ran), the infeasible filter steps and the last step's excess over the box (N·m).
    ``pending``: sample k is not recorded yet (the physics of step k - 1 ran). ``tr_*``: the
    trace of :class:`agents.loop.IterationTrace` (rows of shape (1, ...) when none is kept)."""
    trace = tr_nominal.shape[0] > 1
    n = joint_index.shape[0]
    infeasible = 0
    code = -1
    excess = 0.0
    while True:
        if pending:
            record_sample(
                k, qpos, qvel, joint_index, position, measured_position, measured_velocity,
                position_noise, velocity_noise, noisy, upper, lower, violation, obs, obs_low,
                obs_high, q_cols, qd_cols,
            )  # fmt: skip
            pending = False
        if k >= stop:
            return k, EXIT_STOP, code, infeasible, excess
        row = obs[k]
        for j in range(n):  # the agent's law (agents.law)
            if mode == PLAN_ONLY:
                u_nom[j] = plan[k, j]
                continue
            fb = kp[j] * (reference[k, j] - np.float64(row[law_q[j]])) + kd[j] * (
                reference_velocity[k, j] - np.float64(row[law_qd[j]])
            )
            if mode == FEEDBACK_ONLY:
                x = fb
            else:
                log[k, j] = fb
                x = plan[k, j] + fb
            h = law_limit[j]
            u_nom[j] = h if x > h else (-h if x < -h else x)
        if has_filter:
            for j in range(n):
                S[XI, j] = u_nom[j]
                S[Y, j] = np.float64(row[filter_q[j]])
                if has_vs:
                    S[VM, j] = np.float64(row[filter_qd[j]])
            iv[I_K] = k
            code = step_kernel(S, sent, tables, R, iv, C, flat)
            worst = (code >> 2) % 3
            if worst == 2:
                infeasible += 1
            u = flat[:n]
            if trace:
                on = False
                for j in range(2 * n):
                    if iv[N_INTS + j] != 0:
                        on = True
                tr_active[k] = on
                tr_fallback[k] = worst == 2
                for j in range(n):
                    tr_correction[k, j] = flat[2 * n + j]
        else:
            for j in range(n):
                if not np.isfinite(u_nom[j]):
                    return k, EXIT_NONFINITE, code, infeasible, excess
            u = u_nom
        if trace:
            for j in range(n):
                tr_nominal[k, j] = u_nom[j]
        excess = apply_input(
            k, u, torque_limit, joint_index, ctrl, qfrc, disturbance, disturbed, applied
        )
        k += 1
        if physics_step(m, d, k, dt, scratch):
            return k, EXIT_DIVERGED, code, infeasible, excess
        pending = True
        if k == 1:
            return k, EXIT_FIRST, code, infeasible, excess
        if has_filter and (code & 3) != 0:
            return k, EXIT_FILTER, code, infeasible, excess
