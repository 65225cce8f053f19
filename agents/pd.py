"""A plain joint-space PD tracker: no learning, the baseline that shows what learning buys."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from agents.config import per_joint
from agents.errors import InvalidAgentConfigError
from agents.identification import (
    INERTIA_PRIOR,
    InertiaFollower,
    InertiaSource,
)
from agents.law import FEEDBACK_ONLY, FeedbackLaw, feedback, law_input
from agents.options import PDOptions, build_options
from agents.plant import (
    DEFAULT_TARGET_FRACTION,
    TARGETS,
    available_deceleration,
    base_env,
    target_fractions,
    tracking_target,
)

__all__ = ["PDAgent", "PDFeedback", "PDOptions", "pd_gains"]


def pd_gains(
    inertia: NDArray[np.float64], bandwidth: float, damping_ratio: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Gains placing the poles of ``J s² + kd s + kp`` at natural frequency ``bandwidth`` (rad/s)
    with ``damping_ratio``: ``kp = J ω²`` (N·m/rad), ``kd = 2 ζ J ω`` (N·m·s/rad)."""
    if not (math.isfinite(bandwidth) and bandwidth > 0):
        raise InvalidAgentConfigError(f"bandwidth must be a positive rad/s value, got {bandwidth}")
    if not (math.isfinite(damping_ratio) and damping_ratio > 0):
        raise InvalidAgentConfigError(f"damping_ratio must be positive, got {damping_ratio}")
    return inertia * bandwidth**2, 2.0 * damping_ratio * inertia * bandwidth


class PDFeedback:
    """The current-iteration PD law ``kp (y_d - y) + kd (ẏ_d - ẏ)`` (N·m, unclipped).

    Shared by :class:`PDAgent` and by the learning agents that run a stabilising feedback loop
    under their iteration-domain feedforward. Gains not given explicitly follow the joint
    inertia ``inertia`` (kg·m²) through :func:`pd_gains`; :meth:`set_inertia` re-derives them.
    """

    def __init__(
        self,
        env: gym.Env[Any, Any],
        kp: float | Sequence[float] | None = None,
        kd: float | Sequence[float] | None = None,
        *,
        inertia: float | Sequence[float] | NDArray[np.float64] = INERTIA_PRIOR,
        bandwidth: float = 12.0,
        damping_ratio: float = 1.0,
        velocity_feedforward: bool = True,
        target: str = "desired",
        target_fraction: float | Sequence[float] = DEFAULT_TARGET_FRACTION,
    ) -> None:
        u: Any = base_env(env)
        n = u.n_joints
        self.bandwidth = float(bandwidth)
        self.damping_ratio = float(damping_ratio)
        self._kp_given = None if kp is None else per_joint(kp, n, "kp")
        self._kd_given = None if kd is None else per_joint(kd, n, "kd")
        if target not in TARGETS:
            raise InvalidAgentConfigError(f"target must be one of {TARGETS}, got {target!r}")
        self.target = target
        self.target_fraction = target_fractions(target_fraction)
        self._env = env
        self._torque_limit = np.asarray(u.torque_limit, dtype=np.float64)
        self._desired_speed = np.abs(
            np.gradient(np.asarray(u.task.reference, dtype=np.float64), u.task.dt, axis=0)
        ).max(axis=0)
        self.velocity_feedforward = bool(velocity_feedforward)
        lay = u.observation_layout
        self._q, self._qd = lay["q"], lay["qd"]
        self._cols = [np.arange(s.start, s.stop, dtype=np.intp) for s in (self._q, self._qd)]
        self.target_deceleration: NDArray[np.float64] | None = None
        """``(2, n)`` corner decelerations (rad/s², rows: entry, exit) of the feasible target."""
        self.target_corners: NDArray[np.int8] | None = None
        """:data:`agents.plant.ENTRY` / :data:`agents.plant.EXIT` labels of its corner samples."""
        self.set_inertia(per_joint(inertia, n, "inertia", positive=True))

    @classmethod
    def from_options(
        cls,
        env: gym.Env[Any, Any],
        options: PDOptions,
        *,
        inertia: NDArray[np.float64],
        kp: float | Sequence[float] | None = None,
        kd: float | Sequence[float] | None = None,
        velocity_feedforward: bool = True,
    ) -> PDFeedback:
        """The loop an agent's :class:`agents.options.PDOptions` describe, with gains for
        ``inertia`` (kg·m², per joint: the agent's current J, given or identified)."""
        return cls(
            env,
            kp,
            kd,
            inertia=inertia,
            bandwidth=options.bandwidth,
            damping_ratio=options.damping_ratio,
            velocity_feedforward=velocity_feedforward,
            target=options.target,
            target_fraction=options.target_fraction,
        )

    @property
    def q_slice(self) -> slice:
        """Where the measured joint positions q (rad) lie in the observation vector."""
        return self._q

    @property
    def qd_slice(self) -> slice:
        """Where the measured joint velocities qd (rad/s) lie in the observation vector."""
        return self._qd

    def set_inertia(self, inertia: NDArray[np.float64], estimate: Any = None) -> None:
        """Re-derive the gains that were not given explicitly from ``inertia`` (kg·m²), and for
        ``target="feasible"`` the target's corner decelerations (from the inertia, the torque box
        and, if ``estimate`` (a :class:`JointDynamicsEstimate`) is given, its friction and
        damping: :func:`agents.plant.available_deceleration`) and the target itself."""
        self.inertia = np.asarray(inertia, dtype=np.float64).copy()
        kp0, kd0 = pd_gains(self.inertia, self.bandwidth, self.damping_ratio)
        self.kp = kp0 if self._kp_given is None else self._kp_given
        self.kd = kd0 if self._kd_given is None else self._kd_given
        decel = exit_decel = corners = None
        if self.target == "feasible":
            friction = damping = None
            if estimate is not None:
                ok = np.asarray(estimate.accepted, dtype=bool)
                friction = np.where(ok, estimate.friction, 0.0)
                damping = np.where(ok, estimate.damping, 0.0)
            avail = available_deceleration(
                self.inertia, self._torque_limit, friction=friction, damping=damping,
                speed=self._desired_speed,
            )  # fmt: skip
            # A joint the box cannot move (avail 0) gets a tiny a: its corners become very wide.
            avail = np.maximum(avail, 1e-6)
            fin, fout = self.target_fraction
            decel, exit_decel = fin * avail, fout * avail
            self.target_deceleration = np.stack([decel, exit_decel])
            corners = np.zeros(np.shape(base_env(self._env).task.reference), dtype=np.int8)
        self.reference = tracking_target(self._env, self.target, decel, exit_decel, corners)
        self.target_corners = corners
        vref = np.gradient(self.reference, float(base_env(self._env).task.dt), axis=0)
        self.reference_velocity = vref if self.velocity_feedforward else np.zeros_like(vref)

    def __call__(self, observation: NDArray[np.float32], step: int) -> NDArray[np.float64]:
        """Feedback torque (N·m, unclipped) at ``step`` from the measured q, qd in
        ``observation`` (:func:`agents.law.feedback`)."""
        law = self.law(FEEDBACK_ONLY, self.reference, self.reference, self.kp)
        return np.array([feedback(law, observation, step, j) for j in range(self.kp.shape[0])])

    def law(
        self,
        mode: int,
        plan: NDArray[np.float64],
        log: NDArray[np.float64],
        torque_limit: NDArray[np.float64],
    ) -> FeedbackLaw:
        """This law with a feedforward ``plan`` (N·m) as a :class:`~agents.law.FeedbackLaw`."""
        q_cols, qd_cols = self._cols
        return FeedbackLaw(
            mode, plan, self.reference, self.reference_velocity, self.kp, self.kd,
            torque_limit, log, q_cols, qd_cols,
        )  # fmt: skip

    def on_record(
        self, output: NDArray[np.float64], velocity: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        """The feedback (N·m, shape ``(T, n)``) the law gave along a recorded iteration."""
        T = output.shape[0] - 1
        return self.kp * (self.reference[:T] - output[:T]) + self.kd * (
            self.reference_velocity[:T] - velocity[:T]
        )


class PDAgent(InertiaFollower):
    """``u = kp (r - y) + kd (ṙ - ẏ)``, clipped to the action space (N·m).

    It does not learn the task, but its default gains need the joint inertia: with
    ``inertia="identify"`` iteration 0 runs on gains from ``inertia_prior`` and every later
    iteration of the trial on gains from the inertia identified from iteration 0's data
    (:class:`agents.identification.InertiaSource`).

    Args:
        env: the (possibly wrapped) PandaILC env.
        kp: position gain (N·m/rad), one or one per joint; default from ``bandwidth``.
        kd: velocity gain (N·m·s/rad); default from ``bandwidth`` and ``damping_ratio``.
        velocity_feedforward: use the reference velocity ṙ in the D term (else ṙ = 0, which
            adds a lag error of about ``kd/kp · ṙ``).
        options: the loop's options (:class:`agents.options.PDOptions`: bandwidth,
            damping_ratio, target, target_fraction, inertia, inertia_prior); ``None``: defaults.
        **overrides: any field of :class:`agents.options.PDOptions` by name, replacing that
            field of ``options``.
    """

    def __init__(
        self,
        env: gym.Env[Any, Any],
        kp: float | Sequence[float] | None = None,
        kd: float | Sequence[float] | None = None,
        *,
        velocity_feedforward: bool = True,
        options: PDOptions | None = None,
        **overrides: Any,
    ) -> None:
        opts = build_options(PDOptions, options, overrides, type(self).__name__)
        self.options: PDOptions = opts
        """The options this agent was built from."""
        u: Any = base_env(env)
        self.dt = float(u.dt)
        self.inertia_source = InertiaSource(opts.inertia, opts.inertia_prior, int(u.n_joints))
        self.feedback = PDFeedback.from_options(
            env,
            opts,
            inertia=self.inertia_source.current,
            kp=kp,
            kd=kd,
            velocity_feedforward=velocity_feedforward,
        )
        self.kp, self.kd = self.feedback.kp, self.feedback.kd
        self._hi = np.asarray(base_env(env).torque_limit, dtype=np.float64)
        self._lo = -self._hi
        self._no_plan = np.zeros((1, int(u.n_joints)))
        self._law = self._make_law()

    def _make_law(self) -> FeedbackLaw:
        return self.feedback.law(FEEDBACK_ONLY, self._no_plan, self._no_plan, self._hi)

    def _set_gains(self) -> None:
        self.feedback.set_inertia(self.inertia_source.current, self.inertia_source.estimate)
        self.kp, self.kd = self.feedback.kp, self.feedback.kd
        self._law = self._make_law()

    def start_iteration(self, env: gym.Env[Any, Any]) -> None:
        """A new trial goes back to the prior gains; otherwise identify if still pending."""
        u: Any = base_env(env)
        if u.iteration == 0:
            self.inertia_source.reset()
            self._set_gains()
        elif self.inertia_source.update(u.memory.last(), self.dt):
            self._set_gains()

    def act(self, observation: NDArray[np.float32], step: int) -> NDArray[np.float64]:
        """PD torque (N·m) at step ``step`` from the measured q, qd in ``observation``, clipped
        (:func:`agents.law.law_input`, the compiled loop's law too)."""
        out = np.empty(self._hi.shape[0])
        law_input(self._law, observation, step, out)
        return out

    def feedback_law(self) -> FeedbackLaw | None:
        """This iteration's law (:mod:`agents.law`): PD feedback, clipped, nothing logged.
        None for a subclass with its own act."""
        if type(self).act is not PDAgent.act or "act" in vars(self):
            return None  # an act of its own (a subclass's, or one set on the instance)
        return self._law

    def end_iteration(self, env: gym.Env[Any, Any], metrics: Mapping[str, float]) -> None:
        """After iteration 0: identify the inertia and re-derive the gains (nothing else)."""
        if self.inertia_source.update(base_env(env).memory.last(), self.dt):
            self._set_gains()
