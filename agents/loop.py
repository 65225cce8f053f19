"""The compiled path of :func:`agents.base.run_iteration`: one compiled call for many control
steps when every component of the chain provides its compiled part.

A chain is fusable when the env is a :class:`~panda_ilc_env.env.PandaILCEnv` (its own step),
every wrapper between the caller and it is step-transparent (gymnasium's ``OrderEnforcing`` and
``PassiveEnvChecker``, or a wrapper class that declares ``step_transparent = True`` and has an
``episode_ended()`` hook, such as :class:`~panda_ilc_env.wrappers.TaskSampler`) or is the safety
filter on the numba backend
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
import time
from collections.abc import Mapping
from typing import Any, Literal, NamedTuple, SupportsFloat

import gymnasium as gym
import numpy as np

from agents.errors import AgentError
from agents.law import PLAN_ONLY, FeedbackLaw
from panda_ilc_env.wrappers import DecisionRate, DecisionTotals
from safety_filter import fastpath
from safety_filter.backends import FAST_EXTRA, numba_available
from safety_filter.paper_step import PaperArrays
from safety_filter.state import N_COUNTERS, PLAN_FIELDS, StepResult, StepTables

__all__ = [
    "LOOP_BACKENDS",
    "CompiledDecisionRate",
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


def _load_kernel(explicit: bool = False) -> str | None:
    global _kernel, _kernel_error
    if _kernel is None and (_kernel_error is None or explicit):
        _kernel_error = None
        if not numba_available():
            _kernel_error = f"numba is not installed (the optional extra {FAST_EXTRA})"
            return _kernel_error
        # fastpath hook: a cold cache is compiled in the background; until it is ready the
        # reason does not last (asked again at the next iteration)
        ready = fastpath.gate(explicit)
        if not ready.ok and not ready.lasting:
            return f"the compiled loop is not ready: {ready.reason}"
        if not ready.ok:
            _kernel_error = f"the compiled loop is not used: {ready.reason}"
            return _kernel_error
        try:
            _kernel = importlib.import_module("agents.loop_kernel")
        except ImportError as exc:
            _kernel_error = f"the compiled loop fails to load: {type(exc).__name__}: {exc}"
    return _kernel_error


class _Chain(NamedTuple):
    filters: list[Any]
    """The safety-filter wrappers, outermost first."""
    base: Any
    """The PandaILCEnv (None when the chain has no compiled loop)."""
    observers: list[Any]
    """Step-transparent wrappers (``step_transparent = True``): told of an episode that ends
    inside compiled code (``episode_ended()``)."""
    why: str | None
    """Why the chain has no compiled loop (None: it has one)."""


def _chain(env: gym.Env[Any, Any]) -> _Chain:
    """The filter wrappers of ``env``, its base env and observers, or why the chain has no
    compiled loop (the kernel, a wrapper, the env or the filter's backend)."""
    from panda_ilc_env.env import PandaILCEnv
    from safety_filter.wrapper import SafetyFilterWrapper

    reason = _load_kernel()
    if reason is not None:
        return _Chain([], None, [], reason)
    filters: list[Any] = []
    observers: list[Any] = []
    e: Any = env
    while isinstance(e, gym.Wrapper):
        if "step" in vars(e):  # a step set on the instance: it must run
            return _Chain(filters, None, [], f"wrapper {type(e).__name__} has a step of its own")
        if isinstance(e, SafetyFilterWrapper):
            filters.append(e)
        elif getattr(type(e), "step_transparent", False) is True and callable(
            getattr(e, "episode_ended", None)
        ):
            observers.append(e)
        elif (
            type(e).__name__ not in _TRANSPARENT or type(e).__module__.split(".")[0] != "gymnasium"
        ):
            return _Chain(filters, None, [], f"wrapper {type(e).__name__} has no compiled step")
        e = e.env
    if type(e) is not PandaILCEnv:
        return _Chain(filters, None, [], f"env {type(e).__name__} has no compiled step")
    if {"step", "_advance"} & vars(e).keys():
        return _Chain(filters, None, [], "the env has a step set on the instance")
    if len(filters) > 1:
        return _Chain(filters, None, [], "more than one safety filter in the chain")
    if filters and filters[0].filter_backend != "numba":
        fb = filters[0].filter_backend
        if fb is None:
            return _Chain(filters, None, [], "the safety filter's core has no compiled step")
        return _Chain(filters, None, [], f"the safety filter runs on its {fb} backend")
    return _Chain(filters, e, observers, None)


def loop_backend(env: gym.Env[Any, Any], agent: Any, backend: LoopBackend = "auto") -> LoopChoice:
    """The path :func:`~agents.base.run_iteration` takes for ``env`` and ``agent`` with
    ``backend`` ("auto": compiled when it can be; "python": never; "numba": compiled or
    :class:`~agents.errors.AgentError`). Decided from the components' types and options; the
    per-iteration stages are checked again at each iteration's start."""
    if backend not in LOOP_BACKENDS:
        raise AgentError(f"unknown loop backend {backend!r}; valid: {', '.join(LOOP_BACKENDS)}")
    if backend == "python":
        return LoopChoice("python", 'backend="python" was asked for')
    if backend == "numba":  # fastpath hook: compiled here if the cache is cold
        _load_kernel(explicit=True)
    reason = _chain(env).why
    if reason is None and not callable(getattr(agent, "feedback_law", None)):
        reason = f"agent {type(agent).__name__} has no feedback_law()"
    if reason is None and "act" in vars(agent):
        reason = f"agent {type(agent).__name__} has an act set on the instance"
    if reason is None:
        return LoopChoice("numba", "every component has a compiled part")
    if backend == "numba":
        raise AgentError(f'loop backend "numba" is not possible here: {reason}')
    return LoopChoice("python", reason)


class _Run:
    """One compiled run over the stages of an env, an agent's law and maybe a filter: the
    kernel's arguments, and the Python work between its calls (the filter's refits and
    re-tunes, the first step's warning check)."""

    def __init__(
        self,
        es: Any,
        law: FeedbackLaw,
        fs: Any,
        trace: IterationTrace | None = None,
        observers: list[Any] | tuple[Any, ...] = (),
    ) -> None:
        K = _kernel
        arr = es.arrays
        n = arr.joint_index.shape[0]
        self.es, self.law, self.fs = es, law, fs
        self.observers = observers
        self.sim = K.Physics(es.model_address, es.data_address, es.dt, np.zeros(1))
        self.u_nom = np.zeros(n)
        # the paper's readings (safety_filter.paper) run their own step on their own arrays
        arrays = getattr(fs.core, "arrays", None) if fs is not None else None
        self.paper = arrays if isinstance(arrays, PaperArrays) else None
        # a filter model read before each step in compiled code (the oracle)
        self.oracle = getattr(fs.core, "model_arrays", None) if fs is not None else None
        if self.paper is not None:
            self.flat, self.active = self.paper.flat, self.paper.active
        else:
            self.flat = np.zeros(9 * n)
            self.active = np.zeros((2, n), dtype=np.bool_)
        if trace is None:
            self.trace = K.TraceArrays(
                False, np.zeros((1, n)), np.zeros((1, n)), np.zeros(1, np.bool_),
                np.zeros(1, np.bool_),
            )  # fmt: skip
        else:
            self.trace = K.TraceArrays(
                True, trace.nominal, trace.correction, trace.active, trace.fallback
            )
        self.infeasible = 0
        self.last: Any = None  # the filter's StepResult of the last step run
        self.excess = 0.0  # the last step's excess over the box (N·m)
        self.compiled_ns = 0  # wall time inside the kernel's calls

    def _filter_args(self) -> Any:
        K, es, fs = _kernel, self.es, self.fs
        cols = es.arrays.q_columns, es.arrays.qd_columns
        if fs is None:
            d2, d1 = np.zeros((1, 1)), np.zeros(1)
            d3 = np.zeros((1, 1, 1))
            tables = StepTables(
                d3, d3, d2, np.zeros((2, PLAN_FIELDS, 1)), np.zeros(1, np.int64),
                np.zeros((2, 1, 1, 1)),
            )  # fmt: skip
            return K.FilterArgs(
                False, False, *cols, d2, np.zeros(N_COUNTERS, np.int64), d2, tables, d2, d1,
                self.flat, self.active,
            )  # fmt: skip
        # the wrappers in between are step-transparent: the filter sees the env's observation
        if self.paper is not None:
            return K.PaperFilterArgs(True, cols[0], fs.core.prepare(), self.flat, self.active)
        args = K.FilterArgs(
            True, fs.core.measured_velocity, *cols, *fs.core.prepare(), self.flat, self.active
        )
        if self.oracle is not None:
            return K.OracleFilterArgs(True, args, self.oracle, self.flat, self.active)
        return args

    def until(self, k: int, stop: int, pending: bool = False) -> tuple[int, int]:
        """Run from step k to sample ``stop`` (``pending``: sample k is not recorded yet);
        ``(k, exit)`` on EXITS.stop, EXITS.diverged or EXITS.nonfinite."""
        K, es, fs = _kernel, self.es, self.fs
        while True:
            args = self._filter_args()
            k_in = k
            t0 = time.perf_counter_ns()
            steps = (
                K.run_steps_paper
                if self.paper is not None
                else K.run_steps_oracle
                if self.oracle is not None
                else K.run_steps_compiled
            )
            out = steps(
                k, stop, pending, self.sim, es.arrays, self.law, args, self.trace, self.u_nom
            )
            self.compiled_ns += time.perf_counter_ns() - t0
            k, why = int(out.k), int(out.reason)
            self.infeasible += out.infeasible
            if k > k_in:  # a step ran in this call: its result and excess are the last ones
                self.excess = out.excess
                if out.worst >= 0:
                    self.last = StepResult(out.worst, out.tune_due, out.refit_due, out.changed)
                    fs.core.absorb(self.last)
            if why == K.EXITS.first and es.did_diverge(k):
                return k, K.EXITS.diverged
            if why in (K.EXITS.first, K.EXITS.filter):
                pending = True  # sample k is recorded when the kernel goes on
                continue
            return k, why

    def record(self) -> dict[str, Any]:
        """The filter's ``info`` entry of the last step run (as the wrapper's)."""
        return self.fs.core.record(self.flat.copy(), self.active.copy(), self.last).as_info()

    def hand_back(self, k: int) -> Any:
        """Return the components to their own steps from step k; the observation there."""
        self.es.resume(k)
        obs = self.es.arrays.observation[k].copy()
        if self.fs is not None:
            self.fs.resume(k, obs.copy(), self.infeasible)
        return obs

    def end_diverged(self, k: int) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        """End the iteration that diverged in step k - 1, as the components' steps would; that
        step's result."""
        obs, reward, terminated, truncated, info = self.es.diverged(k, self.excess)
        if self.fs is not None:
            self.fs.resume(k, obs, self.infeasible)
            self.fs.stepped(k, obs, terminated or truncated)
        if terminated or truncated:
            for w in self.observers:
                w.episode_ended()
        return obs, reward, terminated, truncated, info


def run_fused(
    env: gym.Env[Any, Any], agent: Any, trace: IterationTrace | None = None
) -> dict[str, float] | None:
    """Run the current iteration (``env`` just reset, ``agent.start_iteration`` done) on the
    compiled path, filling ``trace`` if given; None, with nothing run, when a component
    declines this iteration."""
    filters, base, observers, reason = _chain(env)
    if reason is not None:
        return None
    es = base.fusion_stage()
    law = agent.feedback_law()
    fs = filters[0].fusion_stage() if filters else None
    if es is None or law is None or (filters and fs is None):
        return None
    run = _Run(es, law, fs, trace, observers)
    k, why = run.until(0, es.horizon - 1)
    if why == _kernel.EXITS.diverged:
        info = run.end_diverged(k)[4]
        if trace is not None:  # the diverged step's sample is not kept: violation 0
            trace.violation[: k - 1] = es.arrays.violation[1:k]
            trace.steps = k
        return _end(env, agent, info)
    # EXIT_STOP at T - 1, or EXIT_NONFINITE at k: the components' own step takes over
    obs = run.hand_back(k)
    if trace is not None:
        trace.violation[:k] = es.arrays.violation[1 : k + 1]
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


class CompiledDecisionRate(DecisionRate):
    """:class:`~panda_ilc_env.wrappers.DecisionRate` whose held plant steps run as one compiled
    loop when the chain under it allows: an optional
    :class:`~panda_ilc_env.wrappers.TrackingReward`, an optional
    :class:`~agents.residual.ResidualAction` of the ``"residual_pd"`` formulation, at most one
    safety filter on its numba backend, step-transparent wrappers (gymnasium's checkers, a
    :class:`~panda_ilc_env.wrappers.TaskSampler`) and a :class:`~panda_ilc_env.env.PandaILCEnv`.
    It returns what :class:`DecisionRate` returns (observation, summed reward, flags, the last
    plant step's ``info`` with the aggregates), bit for bit for one joint
    (``tests/test_loop_fused.py``, ``tests/test_vec_env.py``); the iteration's last plant step,
    and any chain it cannot compile, run through the wrappers' own ``step``. The chain is looked
    at once per iteration. :attr:`compiled_steps` counts the plant steps it ran compiled and
    :attr:`compiled_ns` the wall time (ns) of the compiled calls that ran them (the rest of a
    decision is Python: the filter's re-tunes and refits, the reward terms, the records);
    ``use_compiled = False`` runs :class:`DecisionRate`'s loop.
    """

    def __init__(self, env: gym.Env[Any, Any], repeat: int = 20) -> None:
        super().__init__(env, repeat)
        self.compiled_steps = 0
        self.compiled_ns = 0
        self.use_compiled = True
        self._plan: Any = None
        self._ready: tuple[Any, Any, int] | None = None

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        """The inner reset; the chain is looked at again at the next decision."""
        self._ready = None
        return super().reset(**kwargs)

    def _stage(self) -> tuple[Any, Any] | None:
        """The chain's layers and the env's stage of this iteration (found at its first
        decision and kept while the env's iteration is the same; its ``step_index`` is stale:
        read the env's)."""
        ready = self._ready
        if ready is not None and ready[0][3].iteration == ready[2]:
            return ready[0], ready[1]
        layers = self._layers()
        es = layers[3].fusion_stage() if layers is not None else None
        if layers is None or es is None:
            self._ready = None
            return None
        self._ready = (layers, es, layers[3].iteration)
        return layers, es

    def _layers(self) -> tuple[Any, Any, list[Any], Any, list[Any]] | None:
        from agents.residual import ResidualAction
        from panda_ilc_env.wrappers import TrackingReward

        e: Any = self.env
        reward = residual = None
        if type(e) is TrackingReward:
            reward, e = e, e.env
        if type(e) is ResidualAction:
            residual, e = e, e.env
        filters, base, observers, why = _chain(e)
        return None if why is not None else (reward, residual, filters, base, observers)

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """Apply ``action`` for up to ``repeat`` plant steps (compiled where it can)."""
        held = np.array(action, copy=True)
        ok = self.use_compiled and np.isfinite(held).all()
        ready = self._stage() if ok else None
        if ready is None:
            return super().step(action)
        layers, es = ready
        reward_w, residual, filters, base, observers = layers
        k0 = base.step_index
        m = min(self.repeat, es.horizon - 1 - k0)  # the iteration's last step: the env's own
        fs = filters[0].fusion_stage() if filters else None
        n = es.arrays.joint_index.shape[0]
        if residual is not None:
            law = residual.law.feedback_law(held, k0, m) if m > 0 else None
        else:
            if self._plan is None or self._plan.shape != (es.horizon, n):
                self._plan = np.zeros((es.horizon, n))
            self._plan[k0 : k0 + max(m, 0)] = held.astype(np.float64).reshape(n)
            # the held torque as a plan (PLAN_ONLY reads nothing else: the other fields are fillers
            # of the right types)
            a = es.arrays
            law = FeedbackLaw(
                PLAN_ONLY, self._plan, self._plan, self._plan, a.torque_limit, a.torque_limit,
                a.torque_limit, self._plan, a.q_columns, a.qd_columns,
            )  # fmt: skip
        if m <= 0 or law is None or (filters and (fs is None or fs.k != k0)):
            return super().step(action)
        run = _Run(es, law, fs, observers=observers)
        k, why = run.until(k0, k0 + m)
        totals = DecisionTotals()

        def reward_of(env_r: float, info: dict[str, Any]) -> float:
            return env_r if reward_w is None else reward_w.rewrite(env_r, info)

        info: dict[str, Any] = {}
        last = k - (1 if why == _kernel.EXITS.diverged else 0)  # the last sample kept
        if last > k0:
            # the held steps' terms at once; the last one's info as the env's step gives it
            terms = es.span_terms(k0 + 1, last)
            env_r = terms.reward_tracking + terms.reward_effort
            rewards = env_r if reward_w is None else reward_w.rewards(terms.reward_tracking)
            totals.add_span(rewards, terms)
            r_last, _, _, info = es.step_info(last, run.excess if last == k else 0.0)
            if reward_w is not None:
                reward_w.annotate(r_last, info)
        self.compiled_steps += totals.steps
        self.compiled_ns += run.compiled_ns
        if why == _kernel.EXITS.diverged:
            obs, env_r, terminated, truncated, info = run.end_diverged(k)
            if fs is not None:
                info["safety_filter"] = run.record()
            info = dict(info)
            if residual is not None:
                residual.resume(k, obs)
            totals.add(reward_of(float(env_r), info), info)
            return obs, totals.total, terminated, truncated, totals.info(info)
        obs = run.hand_back(k)
        if fs is not None:
            info["safety_filter"] = run.record()
        if residual is not None:
            residual.resume(k, obs)
        return self.hold(held, totals, obs, info)  # the rest through the wrappers' own step
