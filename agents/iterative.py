"""Common machinery of the iteration-domain learners (MFIPC, classical ILC).

A learner plans a feedforward ``u_ff,i(k)`` for a whole iteration in :meth:`start_iteration`
from the env's memory; :meth:`act` is then a table lookup, plus an optional current-iteration
PD loop (:class:`agents.pd.PDFeedback`). The learner's update starts from the feedforward that
was *actually* realised: the applied torque the memory recorded (after the env's clipping and any
safety filter) minus the agent's own feedback; a sample the filter cut back is learned as cut
back, so filter and learner do not fight.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from agents.errors import InvalidAgentConfigError
from agents.identification import InertiaFollower, InertiaSource
from agents.law import PLAN_AND_FEEDBACK, PLAN_ONLY, FeedbackLaw, law_input
from agents.options import FEEDFORWARD_CUTOFF, INERTIAL_FEEDFORWARD, IterativeOptions, build_options
from agents.pd import PDFeedback
from agents.plant import EXIT, base_env
from agents.qfilter import ZeroPhaseLowPass

__all__ = [
    "FEEDFORWARD_CUTOFF",
    "INERTIAL_FEEDFORWARD",
    "IterativeFeedforwardAgent",
    "IterativeOptions",
    "default_lead_steps",
    "monotone_band_hz",
]


def default_lead_steps(bandwidth: float, damping_ratio: float, dt: float) -> int:
    """Phase lead (steps) = the low-frequency delay ``2ζ/ω_n`` (s) of the PD loop.

    ``1 / (J s² + kd s + kp)`` has phase ``≈ -ω · kd/kp = -ω · 2ζ/ω_n`` at low frequency; learning
    from ``e(k + L)`` with that ``L`` cancels it, so the update is in phase with its effect.
    """
    return max(1, round(2.0 * damping_ratio / bandwidth / dt))


def monotone_band_hz(
    inertia: NDArray[np.float64], kp: NDArray[np.float64], kd: NDArray[np.float64], lead_s: float
) -> float:
    """Lowest frequency (Hz) where the nominal lead-compensated loop leaves ±90° of phase.

    Below it ``e^{jωL} / (J (jω)² + kd jω + kp)`` has a positive real part, so a small enough
    learning gain contracts the error at every such frequency (monotone learning); above it the
    Q-filter must cut. Damping and friction are left out (only the identified or given J is
    used, as for the PD gains); the smallest band over the joints is returned. With the default
    gains ``kp = J ω_n²``, ``kd = 2ζJω_n`` J cancels: the band depends on ω_n, ζ and L only.
    """
    w = np.linspace(1e-3, 2000.0, 200_000)[:, None]
    ps = 1.0 / (inertia * (1j * w) ** 2 + kd * 1j * w + kp)
    bad = np.real(np.exp(1j * w * lead_s) * ps) <= 0.0
    first = np.argmax(bad, axis=0)
    first = np.where(bad.any(axis=0), first, w.shape[0] - 1)
    return float(w[first.min(), 0] / (2.0 * math.pi))


class IterativeFeedforwardAgent(InertiaFollower):
    """Planned feedforward + optional PD feedback; subclasses implement :meth:`plan_next`.

    Args:
        env: the (possibly filtered) PandaILC env.
        options: the shared options (:class:`agents.options.IterativeOptions`: the PD loop, the
            target, the inertia, lead, Q-filter, inertial feedforward); ``None``: the defaults.
        **overrides: any field of :class:`agents.options.IterativeOptions` by name, replacing
            that field of ``options``.
    """

    def __init__(
        self,
        env: gym.Env[Any, Any],
        options: IterativeOptions | None = None,
        **overrides: Any,
    ) -> None:
        opts = build_options(IterativeOptions, options, overrides, type(self).__name__)
        self.options: IterativeOptions = opts
        """The options this agent was built from (after the subclass's variant defaults)."""
        u: Any = base_env(env)
        cutoff = opts.feedforward_cutoff
        self._ff_filter = None if cutoff is None else ZeroPhaseLowPass(cutoff, u.dt)
        self.inertial_feedforward: bool | str = opts.resolved_inertial_feedforward()
        self.dt = float(u.dt)
        self.horizon_steps = int(u.horizon)
        self.n_joints = int(u.n_joints)
        self.inertia_source = InertiaSource(opts.inertia, opts.inertia_prior, self.n_joints)
        self.pd = PDFeedback.from_options(env, opts, inertia=self.inertia_source.current)
        self.target = opts.target
        self.use_feedback = True if opts.feedback is None else bool(opts.feedback)
        lead = opts.lead
        if lead is None:
            lead = default_lead_steps(opts.bandwidth, opts.damping_ratio, self.dt)
        if not 1 <= lead < self.horizon_steps:
            raise InvalidAgentConfigError(
                f"lead must be an integer number of steps in [1, {self.horizon_steps - 1}], "
                f"got {lead!r}"
            )
        self.lead = int(lead)
        q_cutoff = opts.q_cutoff
        self._q_auto = q_cutoff == "auto"
        self.q_filter: ZeroPhaseLowPass | None = None
        if isinstance(q_cutoff, (int, float)):
            self.q_filter = ZeroPhaseLowPass(float(q_cutoff), self.dt)
        self.model_feedforward = np.zeros((self.horizon_steps, self.n_joints))
        self._apply_inertia(hook=False)
        self._hi = np.asarray(u.torque_limit, dtype=np.float64)
        self._lo = -self._hi
        T, n = self.horizon_steps, self.n_joints
        self.ahead = np.minimum(np.arange(T) + self.lead, T)
        self.plan = np.zeros((T, n))
        self._fb_log = np.zeros((T, n))
        self._fb_iteration = -1
        self._learned_from = -1
        self.update_count = 0
        self._law = self._make_law()

    # ------------------------------------------------------------------ inertia
    @property
    def target_output(self) -> NDArray[np.float64]:
        """What the learner drives y to (rad, ``(T + 1, n)``): the PD loop's reference (for
        ``target="feasible"`` it follows the inertia, like the gains)."""
        return self.pd.reference

    def _apply_inertia(self, hook: bool = True) -> None:
        self.pd.set_inertia(self.inertia, self.inertia_source.estimate)
        if self._q_auto:
            band = monotone_band_hz(self.inertia, self.pd.kp, self.pd.kd, self.lead * self.dt)
            self.q_filter = ZeroPhaseLowPass(band, self.dt)
        if self.inertial_feedforward:
            ref = self.pd.reference
            acc = np.gradient(np.gradient(ref, self.dt, axis=0), self.dt, axis=0)
            if self.inertial_feedforward == "exit" and self.pd.target_corners is not None:
                acc = np.where(self.pd.target_corners & EXIT, acc, 0.0)
            ff = self.inertia * acc[: self.horizon_steps]
            ff = ff if self._ff_filter is None else self._ff_filter(ff)
            # Only with an inertia that is known or identified: the prior is a guess, and a
            # torque pulse J_prior·ÿ on a joint 5-9× lighter (Panda joints 5-7) shakes the
            # whole arm in iteration 0, the very iteration the identification learns from.
            src = self.inertia_source
            known = np.ones(self.n_joints, dtype=bool)
            if src.identify:
                est = src.estimate
                known = np.zeros_like(known) if est is None else np.asarray(est.accepted, bool)
            self.model_feedforward = np.where(known, ff, 0.0)
        if hook:
            self.on_inertia_changed()

    def _identify(self, rec: Any) -> None:
        if self.inertia_source.update(rec, self.dt):
            self._apply_inertia()
            self._law = self._make_law()

    # ------------------------------------------------------------------ to override
    def on_inertia_changed(self) -> None:
        """Re-derive the subclass's constants that follow the inertia (gains, Ψ̂_1, ...)."""

    def new_trial(self) -> None:
        """Forget everything learned (a new trial starts with iteration 0): the plan is the
        inertial feedforward (zero unless ``inertial_feedforward``)."""
        self.plan = self.model_feedforward.copy()

    def plan_next(self, rec: Any, base: NDArray[np.float64]) -> NDArray[np.float64]:
        """The next feedforward (N·m, ``(T, n)``, before Q-filter and clipping) from the finished
        iteration ``rec`` and the feedforward ``base`` that was realised in it."""
        raise NotImplementedError

    # ------------------------------------------------------------------ helpers
    def realised_feedforward(self, rec: Any) -> NDArray[np.float64]:
        """Applied torque of ``rec`` minus this agent's feedback in it (N·m, ``(T, n)``)."""
        applied = np.array(rec.input, dtype=np.float64)
        if not self.use_feedback:
            return applied
        if self._fb_iteration == rec.iteration:
            return applied - self._fb_log
        # Not run by this agent (or its log is gone): recompute the feedback from the record
        # (with the current gains: exact unless the record predates the identification).
        return applied - self.pd.on_record(rec.output, rec.velocity)

    # ------------------------------------------------------------------ protocol
    def start_iteration(self, env: gym.Env[Any, Any]) -> None:
        """Plan this iteration's feedforward from the env's memory (vectorised over time)."""
        u: Any = base_env(env)
        rec = u.memory.last()
        if u.iteration == 0 or rec is None:
            if self.inertia_source.identify:
                self.inertia_source.reset()  # a new trial starts from the prior again
                self._apply_inertia()
            self.new_trial()
            self._learned_from = -1
        elif rec.iteration != self._learned_from:  # else: an abandoned iteration is re-run
            self._identify(rec)  # no-op unless end_iteration was skipped
            plan = self.plan_next(rec, self.realised_feedforward(rec))
            if self.q_filter is not None:
                # The inertial feedforward (zero unless enabled) bypasses the Q-filter.
                m = self.model_feedforward
                q = self.q_filter
                plan = m + q(plan - m) if self.inertial_feedforward else q(plan)
            # With feedback the planned feedforward may exceed the torque box: where the filter
            # held the output, base = applied - feedback is what makes the *total* request equal
            # the safe torque. Only the total is clipped (in act).
            self.plan = plan if self.use_feedback else np.clip(plan, self._lo, self._hi)
            self._learned_from = rec.iteration
            self.update_count += 1
        self._fb_iteration = int(u.iteration)
        self._law = self._make_law()

    def act(self, observation: NDArray[np.float32], step: int) -> NDArray[np.float64]:
        """Planned feedforward at ``step`` (N·m), plus the PD feedback if enabled, clipped
        (:func:`agents.law.law_input`, the compiled loop's law too)."""
        out = np.empty(self.n_joints)
        law_input(self._current_law(), observation, step, out)
        return out

    def _make_law(self) -> FeedbackLaw:
        mode = PLAN_AND_FEEDBACK if self.use_feedback else PLAN_ONLY
        return self.pd.law(mode, self.plan, self._fb_log, self._hi)

    def _current_law(self) -> FeedbackLaw:
        """The law over the agent's current arrays (rebuilt when the plan or the gains were
        replaced, e.g. by a subclass after ``start_iteration``)."""
        law = self._law
        pd = self.pd
        if law.plan is not self.plan or law.kp is not pd.kp or law.reference is not pd.reference:
            law = self._law = self._make_law()
        return law

    def feedback_law(self) -> FeedbackLaw | None:
        """This iteration's law (:mod:`agents.law`): the plan, plus the logged PD feedback when
        enabled; valid after :meth:`start_iteration`. None for a subclass with its own act."""
        if type(self).act is not IterativeFeedforwardAgent.act or "act" in vars(self):
            return None  # an act of its own (a subclass's, or one set on the instance)
        return self._current_law()

    def end_iteration(self, env: gym.Env[Any, Any], metrics: Mapping[str, float]) -> None:
        """After iteration 0 of a trial: identify the inertia and re-derive what follows from it.

        The learning itself happens in :meth:`start_iteration`, from the env's memory.
        """
        u: Any = base_env(env)
        self._identify(u.memory.last())
