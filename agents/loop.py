"""The compiled path of :func:`agents.base.run_iteration`: one compiled call for many control
steps when every component of the chain provides its compiled part.

A chain is fusable when the env is a :class:`~panda_ilc_env.env.PandaILCEnv` (its own step),
every wrapper between the caller and it is step-transparent (gymnasium's ``OrderEnforcing`` and
``PassiveEnvChecker``) or is the safety filter on the numba backend
(:meth:`~safety_filter.wrapper.SafetyFilterWrapper.fusion_stage`), and the agent acts by a
:class:`~agents.law.FeedbackLaw` (the iterative agents and :class:`~agents.pd.PDAgent`).
Otherwise the Python path runs, unchanged. :func:`loop_backend` says which path a pair takes and
why.

The compiled path writes the same numbers into the same buffers as the Python path (the env's
memory and metrics, the filter's model, the agent's feedback log; ``tests/test_loop_fused.py``
compares whole iterations exactly). It does not build the per-step ``info`` dicts or rewards (no
caller of :func:`~agents.base.run_iteration` sees them), does not time the filter per step
(:meth:`~safety_filter.wrapper.SafetyFilterWrapper.timing_stats` counts only the steps the
wrapper ran), and runs the iteration's last step through the components' own ``step`` so that
the end of an iteration is theirs. MuJoCo is stepped from compiled code (its C ``mj_step``), so
a MuJoCo *fatal* error there is not turned into a Python exception as the bindings do; the
Panda model raises none in normal use (instabilities are warnings and auto-resets, handled).
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from typing import Any, Literal, NamedTuple

import gymnasium as gym
import numpy as np

from agents.errors import AgentError

__all__ = [
    "LOOP_BACKENDS",
    "IterationTrace",
    "LoopBackend",
    "LoopChoice",
    "loop_backend",
    "run_fused",
]

LoopBackend = Literal["auto", "python", "numba"]
LOOP_BACKENDS: tuple[str, ...] = ("auto", "python", "numba")

_TRANSPARENT = ("OrderEnforcing", "PassiveEnvChecker")
_kernel: Any = None
_kernel_error: str | None = None


class IterationTrace:
    """Per-step quantities of one iteration that the env's memory does not keep, filled by
    :func:`~agents.base.run_iteration` (``trace=``) on either path, for benchmarks that report
    what the filter did without a per-step callback (which would force the Python loop).

    Arrays (T steps, n joints; step k's row; rows after an early end keep their defaults):
    ``nominal`` (T, n) the agent's action (N·m, NaN until set); ``correction`` (T, n) the
    filter's ``u - Ξ`` (N·m, 0 without a filter); ``active`` (T,) a barrier row was active;
    ``fallback`` (T,) the filter's fallback (infeasible rows); ``violation`` (T,) the env's
    violation of sample k + 1 (rad); ``steps`` the steps taken.
    """

    def __init__(self, horizon: int, n_joints: int) -> None:
        self.nominal = np.full((horizon, n_joints), np.nan)
        self.correction = np.zeros((horizon, n_joints))
        self.active = np.zeros(horizon, dtype=np.bool_)
        self.fallback = np.zeros(horizon, dtype=np.bool_)
        self.violation = np.zeros(horizon)
        self.steps = 0

    def clear(self) -> None:
        """Back to the defaults (done by run_iteration before each iteration)."""
        self.nominal[:] = np.nan
        self.correction[:] = 0.0
        self.active[:] = False
        self.fallback[:] = False
        self.violation[:] = 0.0
        self.steps = 0

    def record(self, step: int, action: Any, info: Mapping[str, Any]) -> None:
        """The Python path's entry for one step (its action and the env's info)."""
        if step >= self.nominal.shape[0]:
            return
        self.nominal[step] = action
        self.violation[step] = info["violation"]
        sf = info.get("safety_filter")
        if sf is not None:
            self.correction[step] = sf["correction"]
            self.active[step] = bool(np.any(sf["active"]))
            self.fallback[step] = bool(np.any(sf["fallback"]))
        self.steps = step + 1


class LoopChoice(NamedTuple):
    """Which path :func:`~agents.base.run_iteration` takes for an env and an agent."""

    backend: str
    """"numba" (compiled) or "python"."""
    reason: str
    """Why (for "python": the first component that has no compiled part)."""


def _load_kernel() -> str | None:
    global _kernel, _kernel_error
    if _kernel is None and _kernel_error is None:
        if importlib.util.find_spec("numba") is None:
            _kernel_error = "numba is not installed (the optional extra panda-ilc[fast])"
        else:
            try:
                _kernel = importlib.import_module("agents.loop_kernel")
            except ImportError as exc:
                _kernel_error = f"the compiled loop fails to load: {type(exc).__name__}: {exc}"
    return _kernel_error


def _chain(env: gym.Env[Any, Any]) -> tuple[list[Any], Any, str | None]:
    """The filter wrappers of ``env`` (outermost first), its base env, or why it is not fusable."""
    from panda_ilc_env.env import PandaILCEnv
    from safety_filter.wrapper import SafetyFilterWrapper

    filters: list[Any] = []
    e: Any = env
    while isinstance(e, gym.Wrapper):
        if isinstance(e, SafetyFilterWrapper):
            filters.append(e)
        elif (
            type(e).__name__ not in _TRANSPARENT or type(e).__module__.split(".")[0] != "gymnasium"
        ):
            return filters, None, f"wrapper {type(e).__name__} has no compiled step"
        e = e.env
    if type(e) is not PandaILCEnv:
        return filters, None, f"env {type(e).__name__} has no compiled step"
    if len(filters) > 1:
        return filters, None, "more than one safety filter in the chain"
    return filters, e, None


def loop_backend(env: gym.Env[Any, Any], agent: Any, backend: LoopBackend = "auto") -> LoopChoice:
    """The path :func:`~agents.base.run_iteration` takes for ``env`` and ``agent`` with
    ``backend`` ("auto": compiled when it can be; "python": never; "numba": compiled or
    :class:`~agents.errors.AgentError`). Decided from the components' types and options; the
    per-iteration stages are checked again at each iteration's start."""
    if backend not in LOOP_BACKENDS:
        raise AgentError(f"unknown loop backend {backend!r}; valid: {', '.join(LOOP_BACKENDS)}")
    if backend == "python":
        return LoopChoice("python", 'backend="python" was asked for')
    reason = _load_kernel()
    if reason is None:
        filters, _, reason = _chain(env)
        if reason is None and not callable(getattr(agent, "feedback_law", None)):
            reason = f"agent {type(agent).__name__} has no feedback_law()"
        if reason is None and filters and filters[0].filter_backend != "numba":
            fb = filters[0].filter_backend
            reason = (
                "the safety filter's core has no compiled step"
                if fb is None
                else f"the safety filter runs on its {fb} backend"
            )
    if reason is None:
        return LoopChoice("numba", "every component has a compiled part")
    if backend == "numba":
        raise AgentError(f'loop backend "numba" is not possible here: {reason}')
    return LoopChoice("python", reason)


def run_fused(
    env: gym.Env[Any, Any], agent: Any, trace: IterationTrace | None = None
) -> dict[str, float] | None:
    """Run the current iteration (``env`` just reset, ``agent.start_iteration`` done) on the
    compiled path, filling ``trace`` if given; None, with nothing run, when a component
    declines this iteration."""
    filters, base, reason = _chain(env)
    if reason is not None or _load_kernel() is not None:
        return None
    es = base.fusion_stage()
    law = agent.feedback_law()
    fs = filters[0].fusion_stage() if filters else None
    if es is None or law is None or (filters and fs is None):
        return None
    K = _kernel
    T = es.horizon
    n = es.joint_index.shape[0]
    scratch = np.zeros(1)
    u_nom = np.zeros(n)
    if fs is None:
        dummy2, dummy1, dummy_i = np.zeros((1, 1)), np.zeros(1), np.zeros(1, dtype=np.int64)
        farr: tuple[Any, ...] = (
            dummy2,
            dummy2,
            np.zeros((1, 1, 1)),
            dummy2,
            dummy_i,
            dummy1,
            np.zeros(9 * n),
        )
        fq = fqd = es.q_columns
        has_vs = False
    else:
        fq, fqd, has_vs = fs.q_columns, fs.qd_columns, fs.core.measured_velocity
        flat = np.zeros(9 * n)
    if trace is None:
        tr: tuple[Any, ...] = (
            np.zeros((1, n)),
            np.zeros((1, n)),
            np.zeros(1, np.bool_),
            np.zeros(1, np.bool_),
        )
    else:
        tr = (trace.nominal, trace.correction, trace.active, trace.fallback)
    k, pending, infeasible = 0, False, 0
    while True:
        if fs is not None:
            farr = (*fs.core.prepare(), flat)
        k, why, code, bad, excess = K.run_steps(
            k, T - 1, pending, es.model_address, es.data_address, es.dt, scratch, u_nom,
            es.joint_index, es.torque_limit, es.qpos, es.qvel, es.ctrl, es.qfrc_applied,
            es.disturbance, es.disturbed, es.position, es.measured_position,
            es.measured_velocity, es.position_noise, es.velocity_noise, es.noisy, es.upper,
            es.lower, es.violation, es.applied, es.observation, es.observation_low,
            es.observation_high, es.q_columns, es.qd_columns,
            law.mode, law.plan, law.reference, law.reference_velocity, law.kp, law.kd,
            law.torque_limit, law.log, law.q_columns, law.qd_columns,
            fs is not None, has_vs, fq, fqd, *farr, *tr,
        )  # fmt: skip
        infeasible += bad
        if fs is not None:
            fs.core.absorb(code)
        if why == K.EXIT_FIRST:
            if es.did_diverge(k):
                why = K.EXIT_DIVERGED
            else:
                pending = True
                continue
        if why == K.EXIT_DIVERGED:
            obs, _, terminated, truncated, info = es.diverged(k, excess)
            if fs is not None:
                fs.resume(k, obs, infeasible)
                fs.stepped(k, obs, terminated or truncated)
            if trace is not None:  # the diverged step's sample is not kept: violation 0
                trace.violation[: k - 1] = es.violation[1:k]
                trace.steps = k
            return _end(env, agent, info)
        if why == K.EXIT_FILTER:
            pending = False
            continue
        break  # EXIT_STOP at T - 1, or EXIT_NONFINITE at k: the components' own step takes over
    es.resume(k)
    obs = es.observation[k].copy()
    if fs is not None:
        fs.resume(k, obs.copy(), infeasible)
    if trace is not None:
        trace.violation[:k] = es.violation[1 : k + 1]
    while True:  # the last step (or the non-finite one, which raises in the env's step)
        action = agent.act(obs, k)
        obs, _, terminated, truncated, info = env.step(action)
        if trace is not None:
            trace.record(k, action, info)
        k += 1
        if terminated or truncated:
            return _end(env, agent, info)


def _end(env: gym.Env[Any, Any], agent: Any, info: Mapping[str, Any]) -> dict[str, float]:
    metrics: dict[str, float] = dict(info["episode_metrics"])
    agent.end_iteration(env, metrics)
    return metrics
