"""The paper's model-free iterative predictive controller (MFIPC, section III.A) as an agent.

Two variants of the same scheme (docs/method_mfipc.md has the derivation and the numbers):

``variant="paper"``
    Eqs. (8)-(25) as written, Table I values: pure feedforward along iterations, the scalar PPD
    pairs ``Δu(k)`` with ``Δy(k+1)`` (eq. 3). On this plant ``Δu(k)`` moves ``y(k+1)`` by only
    ``dt²/J ≈ 1.6e-6 rad`` per N·m and the open-loop plant is a near-double integrator, on
    which this update does not converge; it is kept as the paper states it.
``variant="lead"`` (default)
    The same equations, made to converge on a near-double integrator: (a) a current-iteration
    PD loop (gains from the joint inertia, :class:`agents.pd.PDFeedback`) makes the plant seen by
    the learner well damped, with time constant ``2ζ/ω_n``; (b) the PPD pairs ``Δu(k)`` with
    ``Δy(k+L)`` for a phase lead ``L = 2ζ/ω_n`` (the loop's low-frequency delay, 167 ms by
    default); (c) the new feedforward is zero-phase low-pass filtered (Q-filter at the edge of
    the band where the lead-compensated loop keeps a positive real part, 3.55 Hz on joint 1);
    (d) ``Ψ̂_1`` is the loop's static gain ``1/kp``; ``λ, δ`` scale with ``Ψ̂_1²``.

Either way the learner updates from the torque that was actually applied (the env's memory
records it after any safety filter), minus its own feedback, so the filter and the learner do not
fight: a clipped sample is learned as clipped (anti-windup along iterations).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any, Literal, get_args

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from agents.errors import InvalidAgentConfigError
from agents.iterative import IterativeFeedforwardAgent
from agents.mfipc_equations import (
    ar_coefficient_update,
    ar_predict,
    control_increment,
    control_increment_full,
    ppd_reset,
    ppd_reset_mask,
    ppd_update,
    theta_reset,
)
from agents.options import IterativeOptions, build_options

__all__ = ["ESTIMATORS", "VARIANTS", "Estimator", "MFIPCAgent", "Variant"]

Variant = Literal["paper", "lead"]
"""The two readings of the scheme (module docstring)."""

VARIANTS: tuple[str, ...] = get_args(Variant)
"""Valid values of ``MFIPCAgent(variant=...)``."""

Estimator = Literal["adaptive", "frozen"]
"""How ``Ψ̂`` evolves along iterations: ``"adaptive"`` by eqs. (17)/(22), ``"frozen"`` not at all
(``Ψ̂ = Ψ̂_1`` throughout: the ablation without the PPD estimator)."""

ESTIMATORS: tuple[str, ...] = get_args(Estimator)
"""Valid values of ``MFIPCAgent(estimator=...)``."""


def _check(cond: bool, message: str) -> None:
    if not cond:
        raise InvalidAgentConfigError(message)


def _finite_pos(value: float) -> bool:
    return isinstance(value, (int, float)) and math.isfinite(value) and value > 0


class MFIPCAgent(IterativeFeedforwardAgent):
    """MFIPC (eqs. 8-25) for every controlled joint, each joint with its own scalar PPD.

    Args:
        env: the (possibly filtered) PandaILC env.
        variant: ``"paper"`` (literal) or ``"lead"`` (default; converges on this plant).
        prediction_horizon: ``N``, iterations predicted ahead (Table I: 3).
        theta: initial AR coefficients ``θ_1`` (Table I: [0.6, 0.4, 0.4]); its length is ``n_p``.
        ar_order: ``n_p`` (Table I: 3); if given it must equal ``len(theta)``.
        eta: PPD step ``η`` in (0, 2) (Table I: 0.65).
        rho: control step ``ρ`` in (0, 1] (Table I: 0.7).
        mu: PPD change weight ``μ > 0`` in (N·m)² (Table I: 0.1).
        psi_init: ``Ψ̂_1`` in rad/(N·m), one or one per joint; default 0.1 (Table I) for
            "paper", ``1/kp`` of each joint for "lead".
        lam: input weight ``λ > 0`` in rad²/(N·m)² (not in the paper); default ``Ψ̂_1²`` (per
            joint).
        delta: AR-update regulariser ``δ`` in (0, 1] (not in the paper); default
            ``min(1, Ψ̂_1²)`` (per joint).
        reset_threshold: ``φ > 0`` of reset (22) (not in the paper); default 1e-5.
        theta_bound: ``M > 0`` of reset (24) (not in the paper); default ``10 ||θ_1||``.
        control_law: ``"simplified"`` (eq. 14, with ρ; default) or ``"full"`` (eq. 13).
        estimator: ``"adaptive"`` (default): ``Ψ̂`` follows eqs. (17)/(22); ``"frozen"``: the
            PPD estimator is off and ``Ψ̂_i = Ψ̂_1`` at every iteration of the trial (``Ψ̂_1``
            as above: with ``inertia="identify"`` it is re-derived once, after iteration 0,
            like every constant that follows J); the AR update (23)/(24), the predictions
            (19) and the control law run unchanged on that constant history.
        options: the shared iterative-agent options (:class:`agents.options.IterativeOptions`:
            PD loop, target, inertia, lead, Q-filter, inertial feedforward); ``None``: defaults.
            Its variant-dependent defaults: ``lead`` 1 ("paper") or ``round(2ζ/(ω_n dt))``
            ("lead"); ``feedback`` False ("paper") / True ("lead"); ``q_cutoff="auto"`` is no
            Q-filter for "paper". With ``inertia="identify"`` (default) the PD gains,
            ``Ψ̂_1 = 1/kp``, λ and δ come from ``inertia_prior`` in iteration 0 and from the
            identified inertia afterwards; "paper" does not use it (no PD loop, Ψ̂_1 = 0.1).
        **overrides: any field of :class:`agents.options.IterativeOptions` by name
            (``bandwidth=15.0``, ``target="feasible"``, ...), replacing that field of
            ``options``.
    """

    def __init__(
        self,
        env: gym.Env[Any, Any],
        variant: Variant = "lead",
        *,
        prediction_horizon: int = 3,
        theta: Sequence[float] = (0.6, 0.4, 0.4),
        ar_order: int | None = None,
        eta: float = 0.65,
        rho: float = 0.7,
        mu: float = 0.1,
        psi_init: float | Sequence[float] | None = None,
        lam: float | None = None,
        delta: float | None = None,
        reset_threshold: float = 1e-5,
        theta_bound: float | None = None,
        control_law: Literal["simplified", "full"] = "simplified",
        estimator: Estimator = "adaptive",
        options: IterativeOptions | None = None,
        **overrides: Any,
    ) -> None:
        _check(variant in VARIANTS, f"variant must be one of {VARIANTS}, got {variant!r}")
        paper = variant == "paper"
        _check(
            isinstance(prediction_horizon, (int, np.integer)) and prediction_horizon >= 1,
            f"prediction_horizon N must be an integer >= 1, got {prediction_horizon!r}",
        )
        th = np.asarray(theta, dtype=np.float64)
        _check(
            th.ndim == 1 and th.size >= 1 and bool(np.isfinite(th).all()),
            f"theta must be a non-empty list of finite AR coefficients, got {theta!r}",
        )
        n_p = th.size if ar_order is None else ar_order
        _check(
            isinstance(n_p, (int, np.integer)) and n_p >= 1,
            f"ar_order n_p must be an integer >= 1, got {ar_order!r}",
        )
        _check(
            th.size == n_p,
            f"theta has {th.size} coefficients but ar_order n_p = {n_p}: give n_p values",
        )
        _check(_finite_pos(eta) and eta < 2.0, f"eta must be in (0, 2), got {eta!r}")
        _check(_finite_pos(rho) and rho <= 1.0, f"rho must be in (0, 1], got {rho!r}")
        _check(_finite_pos(mu), f"mu must be > 0, got {mu!r}")
        _check(
            control_law in ("simplified", "full"),
            f"control_law must be 'simplified' (eq. 14) or 'full' (eq. 13), got {control_law!r}",
        )
        _check(
            _finite_pos(reset_threshold), f"reset_threshold must be > 0, got {reset_threshold!r}"
        )
        if psi_init is not None:
            p0 = np.asarray(psi_init, dtype=np.float64)
            _check(
                p0.ndim <= 1 and p0.size >= 1 and bool(np.isfinite(p0).all() and (p0 > 0).all()),
                f"psi_init must be > 0 rad/(N·m) (one or one per joint), got {psi_init!r}",
            )
        if lam is not None:
            _check(_finite_pos(lam), f"lam (λ) must be > 0, got {lam!r}")
        if delta is not None:
            _check(
                _finite_pos(delta) and delta <= 1.0, f"delta (δ) must be in (0, 1], got {delta!r}"
            )
        if theta_bound is not None:
            _check(_finite_pos(theta_bound), f"theta_bound (M) must be > 0, got {theta_bound!r}")
        _check(estimator in ESTIMATORS, f"estimator must be one of {ESTIMATORS}, got {estimator!r}")
        opts = build_options(IterativeOptions, options, overrides, type(self).__name__)
        # The variant's defaults for the options left at None / "auto".
        opts = dataclasses.replace(
            opts,
            lead=(1 if paper else None) if opts.lead is None else opts.lead,
            feedback=(not paper) if opts.feedback is None else opts.feedback,
            q_cutoff=None if paper and opts.q_cutoff == "auto" else opts.q_cutoff,
        )
        super().__init__(env, opts)
        self.estimator: Estimator = estimator
        self.variant = variant
        self.N = int(prediction_horizon)
        self.n_p = int(n_p)
        self.theta_init = th.copy()
        self.eta, self.rho, self.mu = float(eta), float(rho), float(mu)
        self._psi_given = None if psi_init is None else np.asarray(psi_init, dtype=np.float64)
        if self._psi_given is not None:
            _check(
                self._psi_given.size in (1, self.n_joints),
                f"psi_init must be one number or {self.n_joints} (one per joint), got "
                f"{self._psi_given.size} values",
            )
        self._lam_given, self._delta_given = lam, delta
        self._set_psi_constants()
        self.reset_threshold = float(reset_threshold)
        self.theta_bound = (
            10.0 * float(np.linalg.norm(th)) if theta_bound is None else float(theta_bound)
        )
        self.control_law = control_law
        self.new_trial()

    def _set_psi_constants(self) -> None:
        n = self.n_joints
        # "lead": the static gain of each joint's PD loop from input torque to output, 1/kp.
        default_psi = np.array([0.1]) if self.variant == "paper" else 1.0 / self.pd.kp
        p0 = default_psi if self._psi_given is None else self._psi_given
        self.psi_init = np.broadcast_to(p0.reshape(-1), (n,)).copy()
        lam, delta = self._lam_given, self._delta_given
        self.lam = self.psi_init**2 if lam is None else np.full(n, float(lam))
        self.delta = (
            np.minimum(1.0, self.psi_init**2) if delta is None else np.full(n, float(delta))
        )

    def on_inertia_changed(self) -> None:
        """``Ψ̂_1 = 1/kp`` (and λ, δ) follow the identified inertia; the PPD memory restarts.

        Identification happens after iteration 0, before any PPD update (17), so restarting the
        PPD and AR memories from the new ``Ψ̂_1`` loses nothing. The PD gains changed between
        the iteration just finished and the next one, so the output difference of those two
        iterations is not caused by the input difference alone: that pair is not used by (17).
        """
        self._set_psi_constants()
        T, n = self.horizon_steps, self.n_joints
        self.psi_history = np.broadcast_to(self.psi_init, (self.n_p, T, n)).copy()
        self.psi_prediction = np.broadcast_to(self.psi_init, (self.N, T, n)).copy()
        self._skip_ppd_update = True

    def new_trial(self) -> None:
        """Back to ``Ψ̂_1``, ``θ_1`` and a zero feedforward."""
        super().new_trial()
        T, n = self.horizon_steps, self.n_joints
        # Iteration-domain memories, newest first: Ψ̂_{i-1}, Ψ̂_{i-2}, ... and θ(k) per sample.
        self.psi_history = np.broadcast_to(self.psi_init, (self.n_p, T, n)).copy()
        self.theta = np.broadcast_to(self.theta_init[:, None, None], (self.n_p, T, n)).copy()
        self.psi_prediction = np.broadcast_to(self.psi_init, (self.N, T, n)).copy()
        self._prev_base: NDArray[np.float64] | None = None
        self._prev_output: NDArray[np.float64] | None = None
        self._skip_ppd_update = False
        self.reset_fraction = 0.0
        self.theta_reset_fraction = 0.0

    def plan_next(self, rec: Any, base: NDArray[np.float64]) -> NDArray[np.float64]:
        """Eqs. (17), (22), (20)/(23), (24), (19), (9), (13)/(14), (15)/(25) at every sample."""
        y = np.asarray(rec.output, dtype=np.float64)
        y_ahead = y[self.ahead]
        if self._prev_base is not None and self._prev_output is not None:
            du = base - self._prev_base
            dy = y_ahead - self._prev_output[self.ahead]
            if self.estimator == "adaptive":
                psi = ppd_update(self.psi_history[0], du, dy, self.eta, self.mu)  # (17)
                phi = self.reset_threshold
                self.reset_fraction = float(ppd_reset_mask(psi, du, phi).mean())
                psi = ppd_reset(psi, du, self.psi_init, phi)  # (22)
            else:  # "frozen": no PPD estimation, Ψ̂_i = Ψ̂_{i-1} = Ψ̂_1
                psi = self.psi_history[0].copy()
            theta = ar_coefficient_update(self.theta, psi, self.psi_history, self.delta)  # (23)
            init = self.theta_init[:, None, None]
            self.theta_reset_fraction = float(
                (np.linalg.norm(theta, axis=0) >= self.theta_bound).mean()
            )
            self.theta = theta_reset(theta, init, self.theta_bound)  # (24)
            self.psi_history = np.concatenate([psi[None], self.psi_history[:-1]], axis=0)
        # Ψ̂_i and the AR predictions Ψ̂_{i+1..i+N-1} (19) make A (9).
        preds = ar_predict(self.psi_history, self.theta, self.N - 1)
        self.psi_prediction = np.concatenate([self.psi_history[:1], preds], axis=0)
        error = self.target_output[self.ahead] - y_ahead
        if self.control_law == "simplified":
            step = control_increment(self.psi_prediction, error, self.rho, self.lam)  # (14)
        else:
            step = control_increment_full(self.psi_prediction, error, self.lam)  # (13)
        # A record made under gains that have since changed is not paired with the next one.
        old_gains, self._skip_ppd_update = self._skip_ppd_update, False
        self._prev_base = None if old_gains else base
        self._prev_output = None if old_gains else y
        return base + step  # (15)/(25)
