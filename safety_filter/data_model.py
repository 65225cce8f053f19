"""Data models that make the barrier affine in u, built only from data the filter records itself.

Model-free means: measured positions (rad) and velocities (rad/s), the torques the filter applied
(N·m), time, the bounds, and what it recorded in earlier steps and iterations. Nothing here sees
a dynamics model.

* :class:`PPDEstimator` and :class:`IterationDataModel`: the paper's eq. 3,
  ``y_i(k+1) = y_{i-1}(k+1) + Ψ_i(k) Δu_i(k)`` along the iteration axis, with Ψ estimated by
  eq. 17 (and the reset of eq. 22) from the two previous iterations.
* :class:`AccelerationDataModel`: the time-domain model of the reading that works,
  ``y(k+1) = y(k) + dt·v(k) + dt²·(b·u(k) + c(k))`` (the semi-implicit Euler step of a torque-driven
  joint: torque sets the acceleration). ``b`` (rad/s² per N·m) is identified online by
  exponentially weighted least squares on differenced data ``Δa = b·Δu``, regularised toward a
  prior; ``c`` (rad/s², friction,
  damping, coupling, disturbance) is the last step's residual ``a(k-1) - b·u(k-1)``; the measured
  one-step prediction error sets a robustness margin.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from safety_filter.errors import ConfigurationError
from safety_filter.ppd import ppd_reset, ppd_update

__all__ = ["LIST_JOINTS", "AccelerationDataModel", "IterationDataModel", "PPDEstimator"]

LIST_JOINTS = 16
"""Up to this many joints :class:`AccelerationDataModel` keeps its state in Python lists and
updates it joint by joint: on arrays this small each numpy call costs far more than its
arithmetic (about 1 µs against a few tens of ns per float operation)."""


class PPDEstimator:
    """Pseudo-partial-derivative estimate Ψ(k) per time index and joint (paper eq. 17, eq. 22).

    ``Ψ_i(k) = Ψ_{i-1}(k) + η Δu/(μ + Δu²) · (Δy(k+1) - Ψ_{i-1}(k) Δu)``, Δ between the two
    previous iterations; reset to ``psi_initial`` where ``|Ψ| ≤ φ`` or ``|Δu| ≤ φ`` or Ψ is not
    finite (:mod:`safety_filter.ppd`, the implementation the MFIPC agent shares).

    Args:
        horizon: T (steps per iteration).
        n_joints: n.
        psi_initial: Ψ_1 (rad per N·m); the paper's Table I: 0.1.
        eta, mu: step size and regulariser of eq. 17 (paper: 0.65, 0.1).
        phi: reset threshold φ of eq. 22 (the paper gives no value).
    """

    def __init__(
        self,
        horizon: int,
        n_joints: int,
        *,
        psi_initial: float = 0.1,
        eta: float = 0.65,
        mu: float = 0.1,
        phi: float = 1e-5,
    ) -> None:
        if not (psi_initial > 0 and eta > 0 and mu > 0 and phi >= 0):
            raise ConfigurationError(
                "PPD settings must satisfy psi_initial > 0, eta > 0, mu > 0, phi >= 0; got "
                f"{psi_initial}, {eta}, {mu}, {phi}"
            )
        self.psi_initial = float(psi_initial)
        self.eta, self.mu, self.phi = float(eta), float(mu), float(phi)
        self.psi = np.full((horizon, n_joints), self.psi_initial)

    def update(
        self,
        y_prev: NDArray[np.float64],
        u_prev: NDArray[np.float64],
        y_prev2: NDArray[np.float64],
        u_prev2: NDArray[np.float64],
    ) -> None:
        """One iteration of eq. 17 from iterations i-1 (``*_prev``) and i-2 (``*_prev2``);
        outputs ``(T+1, n)`` rad, inputs ``(T, n)`` N·m."""
        du = u_prev - u_prev2
        dy = y_prev[1:] - y_prev2[1:]
        psi = ppd_update(self.psi, du, dy, self.eta, self.mu)
        self.psi = ppd_reset(psi, du, self.psi_initial, self.phi)


class IterationDataModel:
    """Eq. 3: predicts ``y_i(k+j)`` from iteration i-1 with ``Ψ`` from :class:`PPDEstimator`.

    ``y_i(k+j) = y_{i-1}(k+j) + Ψ(k+j-1)·(u - u_{i-1}(k+j-1))``, the current input u held over
    the j steps (the only reading of eq. 3 that makes a j-step prediction affine in u(k)).
    """

    def __init__(self, horizon: int, n_joints: int, **ppd: float) -> None:
        self.horizon, self.n = int(horizon), int(n_joints)
        self.ppd = PPDEstimator(horizon, n_joints, **ppd)
        self.y_prev: NDArray[np.float64] | None = None
        self.u_prev: NDArray[np.float64] | None = None
        self._older: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None

    def start_iteration(self, y0: NDArray[np.float64]) -> None:
        """Before the first iteration the "previous iteration" is the start pose held at rest."""
        if self.y_prev is None:
            self.y_prev = np.broadcast_to(y0, (self.horizon + 1, self.n)).copy()
            self.u_prev = np.zeros((self.horizon, self.n))

    def end_iteration(self, y: NDArray[np.float64], u: NDArray[np.float64]) -> None:
        """Store the finished iteration (measured outputs, applied inputs) and run eq. 17."""
        if self.y_prev is None or self.u_prev is None:
            raise RuntimeError("IterationDataModel.end_iteration() before start_iteration()")
        y = np.where(np.isfinite(y), y, self.y_prev)
        u = np.where(np.isfinite(u), u, self.u_prev)
        self.ppd.update(y, u, self.y_prev, self.u_prev)
        self._older = (self.y_prev, self.u_prev)
        self.y_prev, self.u_prev = y.copy(), u.copy()

    def predict(self, k: int, j: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(y0, g)`` with ``ŷ_i(k+j) = y0 + g·u`` (rad, rad per N·m), shape ``(n,)`` each."""
        if self.y_prev is None or self.u_prev is None:
            raise RuntimeError("IterationDataModel.predict() before start_iteration()")
        kk = min(k + j, self.horizon)
        ku = min(k + j - 1, self.horizon - 1)
        g = self.ppd.psi[ku]
        return self.y_prev[kk] - g * self.u_prev[ku], g


class AccelerationDataModel:
    """``ŷ(k+1) = y(k) + dt·v(k) + dt²·(b̂·u(k) + ĉ)`` per joint, from measured data only.

    Args:
        n_joints: n.
        dt: control period (s).
        b_prior: prior input gain b (rad/s² per N·m), one value or one per joint; a low prior
            is conservative (the filter then brakes harder than needed).
        b_range: identified b is clamped to ``[b_range[0]·b_prior, b_range[1]·b_prior]``.
        forgetting: per-step forgetting factor of the least-squares estimate of b.
        prior_weight: weight (N·m)² of the prior in that estimate (ridge toward ``b_prior``).
        batch: above :data:`LIST_JOINTS` joints, b is updated every ``batch`` steps from
            buffered data (the same sums, fewer numpy calls per step); up to it, every step.
        margin_gain: the margin on ŷ(k+1) is ``margin_gain`` times the recent largest one-step
            prediction error (rad).
        margin_decay: per-step decay of that running maximum.
        residual_decay: per-step decay of the running maximum of |ĉ| (rad/s²) that bounds the
            deceleration the braking barrier may ask for (:attr:`residual_max`).
        identify: identify b online (else b = b_prior).
        iteration_fit: after each complete iteration, also fit b per joint from the whole
            recorded iteration by windowed integrals (:meth:`refit`); an accepted fit becomes
            the prior of the per-step estimator. Experimental, off by default: it identifies a
            single joint well (b̂ within 5 %, later braking), but with seven coupled Panda joints
            under bang-bang on all of them it measured 0.63 mrad past a bound; see
            docs/method_filter.md.
        fit_window: window (s) of that fit.
    """

    def __init__(
        self,
        n_joints: int,
        dt: float,
        *,
        b_prior: float | NDArray[np.float64] = 1.0,
        b_range: tuple[float, float] = (0.2, 20.0),
        forgetting: float = 0.999,
        prior_weight: float = 0.1,
        batch: int = 10,
        margin_gain: float = 2.0,
        margin_decay: float = 0.999,
        residual_decay: float = 0.9999,
        identify: bool = True,
        iteration_fit: bool = False,
        fit_window: float = 0.05,
    ) -> None:
        prior = np.broadcast_to(np.asarray(b_prior, dtype=np.float64), (n_joints,)).copy()
        if not (np.isfinite(prior).all() and (prior > 0).all()):
            raise ConfigurationError(f"b_prior must be finite and > 0, got {b_prior!r}")
        if not (0 < b_range[0] <= 1.0 <= b_range[1]):
            raise ConfigurationError(f"b_range must satisfy 0 < lo <= 1 <= hi, got {b_range!r}")
        if not (
            0 < forgetting <= 1
            and margin_gain >= 0
            and 0 <= margin_decay <= 1
            and 0 <= residual_decay <= 1
        ):
            raise ConfigurationError(
                "need 0 < forgetting <= 1, margin_gain >= 0, 0 <= margin_decay <= 1, "
                "0 <= residual_decay <= 1"
            )
        self.residual_decay = float(residual_decay)
        if not (np.isfinite(fit_window) and fit_window > 0):
            raise ConfigurationError(f"fit_window must be > 0 s, got {fit_window!r}")
        self.iteration_fit, self.fit_window = bool(iteration_fit), float(fit_window)
        # running maxima of +ĉ and -ĉ (what works against braking away from an upper / a lower
        # bound)
        self._cul = np.zeros((2, n_joints))
        self.n, self.dt = int(n_joints), float(dt)
        self._inv_dt = 1.0 / self.dt
        self._dt2 = self.dt * self.dt
        self.b_prior = prior
        self.b_lo, self.b_hi = prior * b_range[0], prior * b_range[1]
        self.forgetting = float(forgetting)
        self.margin_gain, self.margin_decay = float(margin_gain), float(margin_decay)
        self.identify = bool(identify)
        if not (prior_weight > 0 and int(batch) >= 1):
            raise ConfigurationError(
                f"need prior_weight > 0 and batch >= 1, got {prior_weight}, {batch}"
            )
        self.prior_weight = float(prior_weight)
        self._b = prior.copy()
        # Sufficient statistics of the weighted least squares: Σ λ^age Δu², Σ λ^age Δu Δa.
        self._sxx = np.zeros(n_joints)
        self._sxy = np.zeros(n_joints)
        self.batch = int(batch)
        # samples of the batch: rows u(k-1), a(k-1), v(k), and the same one step earlier
        self._cur = np.zeros((3, self.batch, n_joints))
        self._prv = np.zeros((3, self.batch, n_joints))
        self._nbuf = 0
        self._decay = self.forgetting ** np.arange(self.batch - 1, -1, -1)[:, None]
        self._batch_views()
        self._au_buf = np.zeros((2, 3, n_joints))  # double buffer of (u(k-1), a(k-1), v(k))
        self._au_prev = self._au_buf[1]
        self._flip = 0
        self._e_buf = np.zeros(n_joints)
        self._sc_buf = np.zeros((2, 2, n_joints))  # double buffer of (ĉ, -ĉ)
        self._inv_dt_n = np.full(n_joints, self._inv_dt)
        self._rdecay_2n = np.full((2, n_joints), self.residual_decay)
        self.max_error = 0.0
        # Up to LIST_JOINTS joints: the same model on Python floats, joint by joint.
        self._lists = self.n <= LIST_JOINTS
        if self._lists:
            self._bL = prior.tolist()
            self._sxxL = [0.0] * self.n
            self._sxyL = [0.0] * self.n
            self._bloL, self._bhiL = self.b_lo.tolist(), self.b_hi.tolist()
            self._bpL = prior.tolist()
            self._cupL = [0.0] * self.n
            self._cloL = [0.0] * self.n
        self.start_iteration()

    def _batch_views(self) -> None:
        # per-step views of the batch buffer for observe() (no indexing per step)
        self._cur_i = [self._cur[:, i] for i in range(self.batch)]
        self._prv_i = [self._prv[:, i] for i in range(self.batch)]

    def __setstate__(self, state: dict[str, object]) -> None:
        # pickling and deepcopy copy views as separate arrays: point them at the buffer again
        self.__dict__.update(state)
        self._batch_views()

    @property
    def b(self) -> NDArray[np.float64]:
        """Identified input gain b̂ (rad/s² per N·m), per joint."""
        return np.array(self._bL) if self._lists else self._b

    @property
    def residual_max(self) -> NDArray[np.float64]:
        """Running maximum of |ĉ| (rad/s², ~10 s memory), per joint: what the box must overcome
        besides the inertia when braking."""
        # max(λ·max(p, m), |c|) = max(λp, c, λm, -c): the two signed maxima hold the unsigned one
        return np.max(self.residual_signed_max, axis=0)

    @property
    def residual_signed_max(self) -> NDArray[np.float64]:
        """``(2, n)``: running maxima (≥ 0, same memory as :attr:`residual_max`) of +ĉ and of
        -ĉ (rad/s²): the residual acceleration toward an upper / a lower bound, which the box
        must overcome when braking away from it."""
        if self._lists:
            return np.array([self._cupL, self._cloL])
        return self._cul.copy()

    @property
    def c(self) -> NDArray[np.float64]:
        """Residual acceleration ĉ (rad/s²) used for the next prediction, per joint."""
        # a copy: the model's array is a buffer it overwrites two steps later
        return np.array(self._cL) if self._lists else self._c.copy()

    def start_iteration(self) -> None:
        """Forget the within-iteration state (b̂ and the error statistics are kept)."""
        n = self.n
        self._c = np.zeros(n)
        self._cL = [0.0] * n
        nan_n = [math.nan] * n  # replaced, never mutated in place: one list serves all five
        self._yL = self._vL = self._aL = self._uL = self._predL = nan_n
        self._y = np.full(n, np.nan)
        self._v = np.full(n, np.nan)
        self._pred = np.full(n, np.nan)
        self._has_prev = self._has_a = False

    @property
    def margin(self) -> float:
        """Robustness margin (rad) subtracted from every predicted ``h(k+1)``."""
        return self.margin_gain * self.max_error

    def observe(
        self, y: NDArray[np.float64], v: NDArray[np.float64], u_applied: NDArray[np.float64] | None
    ) -> None:
        """Measurement y(k), v(k) after ``u_applied`` = u(k-1) (None at the first step)."""
        if self._lists:
            self.observe_list(
                y.tolist(), v.tolist(), None if u_applied is None else u_applied.tolist()
            )
            return
        # On these (n,) arrays each numpy call costs far more than its arithmetic: results go
        # to preallocated (double) buffers and the scalars are (n,) arrays (a Python-float
        # operand costs 1.5x an array one).
        self.max_error *= self.margin_decay
        flip = self._flip
        au = self._au_buf[flip]  # rows: u(k-1) (N·m), a(k-1) (rad/s²), v(k) (rad/s)
        au[2] = v
        if u_applied is not None and self._has_prev:
            # max |ŷ - y| on Python floats; a NaN anywhere skips the update (as np.max would)
            el = np.subtract(y, self._pred, out=self._e_buf).tolist()
            err = max(map(abs, el))
            if err == err and err > self.max_error and not any(x != x for x in el):
                self.max_error = err
            au[0] = u_applied
            a = np.subtract(v, self._v, out=au[1])
            np.multiply(a, self._inv_dt_n, out=a)
            if self.identify and self._has_a:
                i = self._nbuf
                # the differences are taken per batch (_rls_batch): two copies per step here
                self._cur_i[i][...] = au
                self._prv_i[i][...] = self._au_prev
                self._nbuf = i = i + 1
                if i == self.batch:
                    self._nbuf = 0
                    self._rls_batch()
            sc = self._sc_buf[flip]  # rows +ĉ, -ĉ
            c = self._c = np.subtract(a, self._b * u_applied, out=sc[0])
            np.negative(c, out=sc[1])
            cul = self._cul
            np.multiply(cul, self._rdecay_2n, out=cul)
            np.maximum(cul, sc, out=cul)
            self._has_a = True
        else:  # u(k-1), a(k-1) of the last step that had them
            au[:2] = self._au_prev[:2]
        self._au_prev = au
        self._flip = 1 - flip
        self._y = y
        self._v = v
        self._has_prev = True

    def _rls_batch(self) -> None:
        """Fold the full batch buffer into the least-squares statistics and update b̂."""
        cur, prv = self._cur, self._prv
        du_b, da_b = cur[:2] - prv[:2]
        # Dry friction makes a stuck joint's Δa = 0 whatever Δu: learn only while it moves.
        mv = np.minimum(np.abs(cur[2]), np.abs(prv[2]))
        w = self._decay * ((np.abs(du_b) > 1e-3) & (mv > 1e-3))
        lam_n = self.forgetting**self.batch
        self._sxx = lam_n * self._sxx + (w * du_b * du_b).sum(axis=0)
        self._sxy = lam_n * self._sxy + (w * du_b * da_b).sum(axis=0)
        r = self.prior_weight
        b = (self._sxy + r * self.b_prior) / (self._sxx + r)
        # a new array (never in place): the filter core caches b̂-terms by identity
        self._b = np.minimum(np.maximum(b, self.b_lo), self.b_hi)

    def predict(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(y0, g)`` with ``ŷ(k+1) = y0 + g·u``; call after :meth:`observe`."""
        if self._lists:
            dt, dt2 = self.dt, self._dt2
            yvc = zip(self._yL, self._vL, self._cL, strict=True)
            return np.array([y + dt * v + dt2 * c for y, v, c in yvc]), dt2 * np.array(self._bL)
        y0 = self._y + self.dt * self._v + self._dt2 * self._c
        return y0, self._dt2 * self._b

    def remember(self, y_pred: NDArray[np.float64]) -> None:
        """The prediction of y(k+1) for the input actually applied (for the error statistics)."""
        if self._lists:
            self._predL = y_pred.tolist()
        self._pred = y_pred

    # ---- up to LIST_JOINTS joints, Python floats: the same equations as observe/_rls_batch
    def refit(
        self, y: NDArray[np.float64], u: NDArray[np.float64], max_relative_error: float = 0.1
    ) -> NDArray[np.bool_]:
        """Fit b per joint from one recorded iteration: positions ``y`` (T+1, n) (rad) and the
        applied inputs ``u`` (T, n) (N·m).

        Velocities are position differences (v(k) = (y(k) - y(k-1))/dt, exact for the
        semi-implicit Euler step), and over windows of :attr:`fit_window` s the velocity change
        is regressed on the torque impulses of all joints, ∫v and ∫sign(v) (b and the coupling
        gains, viscous and Coulomb terms): integrals carry the information that one-step
        differences of a smooth input do not, and the other joints' impulses keep what they
        did out of b. A joint's fit is accepted when b > 0, its relative standard error is below
        ``max_relative_error`` and it lies in the ``b_range`` box; then it replaces b̂ and the
        prior of the per-step estimator, whose statistics restart, and the running maxima of ±ĉ
        are replayed over the iteration with the new b̂ (the same decay as per step). Returns
        which joints were accepted.
        """
        y = np.asarray(y, dtype=np.float64)
        u = np.asarray(u, dtype=np.float64)
        n, dt = self.n, self.dt
        ok = np.zeros(n, dtype=bool)
        if y.ndim != 2 or y.shape[1] != n or u.shape != (y.shape[0] - 1, n):
            raise ConfigurationError(f"refit needs y (T+1, {n}) and u (T, {n})")
        if not (np.isfinite(y).all() and np.isfinite(u).all()):
            return ok  # an incomplete record: nothing fitted
        v = np.diff(y, axis=0) / dt  # v[k - 1] = v(k), k = 1..T
        W = max(1, round(self.fit_window / dt))
        # v(k+1) - v(k) = dt·a(k): windows over k = 1..T-1 of a = b·u + residual
        uu, vv = u[1:], v[:-1]
        nw = uu.shape[0] // W
        if nw < 10:
            return ok
        starts = np.arange(nw) * W
        dv = v[starts + W] - v[starts]
        # Every joint's torque impulse is a regressor of every joint's Δv: with coupled joints
        # the others' torques act too, and a fit on the own torque alone credits the joint
        # with what they did whenever they push together (b̂ too large: unsafe).
        imp = np.add.reduceat(uu[: nw * W], starts, axis=0) * dt  # (nw, n)
        vint = -np.add.reduceat(vv[: nw * W], starts, axis=0) * dt
        sint = -np.add.reduceat(np.sign(vv[: nw * W]), starts, axis=0) * dt
        p = n + 2
        b_new = self.b.copy()
        for j in range(n):
            A = np.column_stack([imp, vint[:, j], sint[:, j]])
            beta, _, rank, _ = np.linalg.lstsq(A, dv[:, j], rcond=None)
            if rank < p or not beta[j] > 0 or nw <= 5 * p:
                continue
            resid = dv[:, j] - A @ beta
            cov = float(resid @ resid) / (nw - p) * np.linalg.inv(A.T @ A)
            rel = float(np.sqrt(max(cov[j, j], 0.0))) / float(beta[j])
            if rel < max_relative_error and self.b_lo[j] <= beta[j] <= self.b_hi[j]:
                ok[j] = True
                b_new[j] = float(beta[j])
        if not ok.any():
            return ok
        # ĉ over the iteration with the new b̂, and the running maxima of ±ĉ it would have left
        # at the end (the same decayed maximum the per-step estimator keeps)
        a = np.diff(v, axis=0) / dt  # a(k), k = 1..T-1
        c = a - b_new * u[1:]
        decay = self.residual_decay ** np.arange(c.shape[0] - 1, -1, -1)[:, None]
        c_up = np.maximum((c * decay).max(axis=0), 0.0)
        c_lo = np.maximum((-c * decay).max(axis=0), 0.0)
        self.b_prior = np.where(ok, b_new, self.b_prior)
        if self._lists:
            for j in np.flatnonzero(ok).tolist():
                self._bL[j] = self._bpL[j] = float(b_new[j])
                self._sxxL[j] = self._sxyL[j] = 0.0
                self._cupL[j] = float(c_up[j])
                self._cloL[j] = float(c_lo[j])
        else:
            self._b = np.where(ok, b_new, self._b)
            self._sxx = np.where(ok, 0.0, self._sxx)
            self._sxy = np.where(ok, 0.0, self._sxy)
            self._cul = np.where(ok, np.stack([c_up, c_lo]), self._cul)
        return ok

    def observe_list(self, y: list[float], v: list[float], u: list[float] | None) -> None:
        """:meth:`observe` on lists of floats (the model keeps the lists: pass fresh ones)."""
        self.max_error *= self.margin_decay
        if u is not None and self._has_prev:
            n = self.n
            inv_dt, d = self._inv_dt, self.residual_decay
            pred, vp, up, ap = self._predL, self._vL, self._uL, self._aL
            b, cup, clo = self._bL, self._cupL, self._cloL
            ident = self.identify and self._has_a
            if ident:
                lam, r = self.forgetting, self.prior_weight
                sxx, sxy, bp, blo, bhi = self._sxxL, self._sxyL, self._bpL, self._bloL, self._bhiL
            err = 0.0
            a_new = [0.0] * n
            c = [0.0] * n
            for j in range(n):  # one pass: a loop per quantity costs more at these sizes
                e = y[j] - pred[j]
                if e < 0.0:
                    e = -e
                if e > err or e != e:
                    err = e  # NaN sticks: NaN > x and x > NaN are both false
                vj, uj = v[j], u[j]
                aj = a_new[j] = (vj - vp[j]) * inv_dt
                if ident:
                    sx = sxx[j] * lam
                    sy = sxy[j] * lam
                    du = uj - up[j]
                    # Dry friction makes a stuck joint's Δa = 0 whatever Δu: learn while it moves.
                    if abs(du) > 1e-3 and abs(vj) > 1e-3 and abs(vp[j]) > 1e-3:
                        sx += du * du
                        sy += du * (aj - ap[j])
                    sxx[j] = sx
                    sxy[j] = sy
                    bj = (sy + r * bp[j]) / (sx + r)
                    b[j] = bj = blo[j] if bj < blo[j] else (bhi[j] if bj > bhi[j] else bj)
                else:
                    bj = b[j]
                cj = c[j] = aj - bj * uj
                x = cup[j] * d
                cup[j] = x if x > cj else cj
                x = clo[j] * d
                clo[j] = x if x > -cj else -cj
            if err > self.max_error:  # a NaN prediction (none yet) leaves it unchanged
                self.max_error = err
            self._cL = c
            self._aL = a_new
            self._uL = u
            self._has_a = True
        self._yL = y
        self._vL = v
        self._has_prev = True

    def predict1(self) -> tuple[float, float]:
        """:meth:`predict` of joint 0 as floats ``(y0, g)``."""
        dt = self.dt
        return self._yL[0] + dt * self._vL[0] + self._dt2 * self._cL[0], self._dt2 * self._bL[0]
