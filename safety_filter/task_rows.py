"""The discrete second-order barrier rows of constrained points, robust over the data model.

A row keeps a scalar coordinate φ of the arm below a bound: ``h = e(t) − φ ≥ 0``, with e the
look-ahead envelope of the bound β(t) (:func:`safety_filter.envelope.upper_envelope`). For a
task-space constraint φ = φ(p_site(q)) (:mod:`safety_filter.constraints`); for a joint bound
φ = ±q_j. Per step, from the joint observer's state (q, v, a: the acceleration under the input
applied last) and its margins:

* the rate and acceleration of φ: ``φ̇ = c·v``, ``φ̈ = c·a + ∇φ·J̇v + ṗᵀ∇²φṗ`` with
  ``c = ∇φ·J`` (n,);
* the worst state the data allow: ``φ_w = max(φ(q̂) + |c|·m_q, φ(y) + |c|·m_y)``,
  ``φ̇_w = φ̇ + |c|·m_v`` (the joint observer's margins mapped through |∇φ·J|);
* the prediction ``φ(k+1) = φ_w + dt φ̇_w + dt² (φ̈ + g·Δu)``, g in the data model's interval
  (:meth:`~safety_filter.coupled_model.CoupledGainModel.row_interval`), Δu the change from the
  input sent last;
* the barrier of the joint filter: ``Γ_1 = ė − φ̇_w + α_1(h)``, α_1 the braking curve
  (:class:`~safety_filter.barrier.BrakingCurve`, ``braking_fraction`` of the capacity, slope κ);
  ``Γ_2(k) = (Γ_1(k+1) − Γ_1(k))/dt + α_2 Γ_1(k) ≥ 0`` is monotone in h(k+1), so it is the linear
  row ``g·Δu ≤ room`` (:func:`barrier_room`); outside the safe set (Γ_1 < 0) it asks for
  Γ_1(k+1) ≥ 0 at once;
* the capacity the row can rely on: the worst-case deceleration of φ the torque box gives along
  the row, ``Σ_j max(0, g_lo,j·|u_min,j|, −g_hi,j·u_max,j)``, less the residual that may push
  toward the bound (the identified joint residual mapped through c, J̇v and the curvature term).
  For a joint row (c = e_j) it is the joint filter's ``b_lo·|u_min| − c_max``;
* the pull row: the velocity-product acceleration ``P = ∇φ·J̇v + ṗᵀ∇²φṗ`` grows with the speed
  (quadratically) and, toward the constraint, eats the capacity the braking curve was planned
  with; the row keeps ``P ≤ P_max`` (the spare share ``1 − braking − envelope`` of the certain
  deceleration) as a first-order barrier, ``dP/dt ≤ α_2 (P_max − P)`` with
  ``dP/dt ≈ c_P·(a + GΔu)``, ``c_P = 2∇φ·J̇`` (the gradient of J̇v in v). It neglects the change of
  P with the configuration at fixed v and the curvature term's own gradient: a mitigation, not
  a proof.

At the data model's prior the rows' coefficient intervals are on a rotated input change
``z = QᵀΔu`` whose first axis is the most critical row's ĉ
(:meth:`~safety_filter.coupled_model.CoupledGainModel.row_model`); the QP takes the basis.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from typing import NamedTuple, Protocol

import numpy as np
from numpy.typing import NDArray

from safety_filter.barrier import BrakingCurve
from safety_filter.constraints import Constraint, validate_constraints
from safety_filter.envelope import upper_envelope
from safety_filter.errors import ConfigurationError
from safety_filter.kinematics import Kinematics

__all__ = ["GainBounds", "RowSet", "TaskSpaceRows", "barrier_room"]


class GainBounds(Protocol):
    """What the rows need from a data model (e.g.
    :class:`~safety_filter.coupled_model.CoupledGainModel`)."""

    def row_model(
        self,
        c: NDArray[np.float64],
        u_min: NDArray[np.float64],
        u_max: NDArray[np.float64],
        critical: int | None = None,
    ) -> tuple[
        NDArray[np.float64], NDArray[np.float64], NDArray[np.float64] | None, NDArray[np.float64]
    ]:
        """``(g_lo, g_hi, basis, decel)`` for rows c (R, n): the coefficient intervals (on
        ``basisᵀΔu``, or Δu when basis is None) and the certain deceleration per row."""
        ...

    def residual_upper(self, c: NDArray[np.float64]) -> NDArray[np.float64]:
        """Upper bound of ``c·r`` (R,) over the residual acceleration's interval."""
        ...


def barrier_room(
    phi_w: NDArray[np.float64],
    phid_w: NDArray[np.float64],
    phidd: NDArray[np.float64],
    e0: NDArray[np.float64],
    e1: NDArray[np.float64],
    slope0: NDArray[np.float64],
    a_brake: NDArray[np.float64],
    kappa: float,
    alpha2: float,
    dt: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """The second-order rows ``g·Δu ≤ room`` of the upper bounds ``φ ≤ e`` (all arrays (R,)).

    Args:
        phi_w, phid_w: φ and φ̇ at the worst state (row units, per s).
        phidd: φ̈ under the input applied last (row units/s²).
        e0, e1: the envelope at steps k and k+1; slope0 its backward slope at k (units/s).
        a_brake: the braking curve's deceleration (units/s², > 0).
        kappa: the braking curve's slope at the bound (1/s).
        alpha2: α_2 (1/s).
        dt: control period (s).

    Returns:
        ``(h, Γ_1, room)``: h = e0 − φ_w, Γ_1, and the room (units/s²) for ``g·Δu``.
    """
    h = e0 - phi_w
    base = phi_w + dt * phid_w + dt * dt * phidd
    g1 = np.empty_like(h)
    need = np.empty_like(h)
    a2 = 1.0 - alpha2 * dt
    for r in range(h.shape[0]):  # a few rows: the joint filter's scalar curve, one source
        curve = BrakingCurve.make(float(a_brake[r]), kappa)
        g = float(slope0[r] - phid_w[r]) + curve.alpha(float(h[r]))
        g1[r] = g
        # inside the safe set the exponential decay of Γ_1; outside it Γ_1(k+1) >= 0 at once
        need[r] = curve.inverse((a2 * g if g > 0.0 else 0.0) + float(h[r]) / dt, dt)
    return h, g1, (e1 - need - base) / (dt * dt)


class RowSet(NamedTuple):
    """The rows of one step: R barrier rows of the active constraints (constraint-major), and
    for the QP those R rows followed by their R pull rows.

    Attributes:
        c: (R, n) ``∇φ·J`` (m/rad).
        g_lo, g_hi: (2R, n) the coefficient intervals of the QP's rows on Δu (or z = QᵀΔu):
            ``cᵀG`` (m/s² per N·m) for the barrier rows, ``c_Pᵀ G`` (m/s³ per N·m) for the pull
            rows.
        room: (2R,) their right-hand sides (m/s², m/s³).
        h: (R,) the envelope minus φ at the worst state (m).
        gamma1: (R,) Γ_1 (m/s).
        capacity: (R,) the deceleration relied on (m/s²).
        margin: (R,) β(t_k) − φ(p(y)) at the measured position (m): how far each row's
            constraint is (negative: past it).
        basis: the orthonormal Q the intervals are on (``z = QᵀΔu``), or None (on Δu).
    """

    c: NDArray[np.float64]
    g_lo: NDArray[np.float64]
    g_hi: NDArray[np.float64]
    room: NDArray[np.float64]
    h: NDArray[np.float64]
    gamma1: NDArray[np.float64]
    capacity: NDArray[np.float64]
    margin: NDArray[np.float64]
    basis: NDArray[np.float64] | None


class TaskSpaceRows:
    """The rows of a list of task-space constraints.

    Args:
        constraints: the constraints (:class:`~safety_filter.constraints.HalfSpace`,
            :class:`~safety_filter.constraints.Sphere`, :class:`~safety_filter.constraints.Box`).
        kinematics: a :class:`~safety_filter.kinematics.Kinematics` serving their sites.
        dt: control period (s).
        u_min, u_max: the torque box (N·m), (n,).
        braking_fraction, envelope_fraction: shares of each row's capacity for α_1 and the
            envelope (as in the joint filter).
        slope: κ, α_1's slope at the bound (1/s).
        alpha2: α_2 (1/s).
        deceleration_floor: the smallest planned deceleration (m/s²).

    Raises:
        ConfigurationError: a constraint's site that the kinematics does not serve (the message
            lists its sites), bad options.
    """

    def __init__(
        self,
        constraints: Sequence[Constraint],
        kinematics: Kinematics,
        dt: float,
        u_min: NDArray[np.float64],
        u_max: NDArray[np.float64],
        *,
        braking_fraction: float = 0.5,
        envelope_fraction: float = 0.3,
        slope: float = 30.0,
        alpha2: float = 30.0,
        deceleration_floor: float = 1e-3,
    ) -> None:
        self.constraints = validate_constraints(constraints)
        if not isinstance(kinematics, Kinematics):
            raise ConfigurationError(
                "kinematics must be callable (q, v, sites) -> {site: SitePoint} with `sites`, "
                f"`n` and `reach(site)` (safety_filter.kinematics.Kinematics), got {kinematics!r}"
            )
        served = tuple(kinematics.sites)
        for c in self.constraints:
            if c.site not in served:
                raise ConfigurationError(
                    f"{c!r}: unknown site {c.site!r}; the kinematics' sites: {', '.join(served)}"
                )
        for name, val in (
            ("braking_fraction", braking_fraction),
            ("envelope_fraction", envelope_fraction),
        ):
            if not 0.0 < val <= 1.0:
                raise ConfigurationError(f"{name} must be in (0, 1], got {val!r}")
        if braking_fraction + envelope_fraction > 1.0:
            raise ConfigurationError("braking_fraction + envelope_fraction must be <= 1")
        self.kinematics = kinematics
        self.n = int(kinematics.n)
        self.dt = float(dt)
        self.u_min = np.asarray(u_min, dtype=np.float64).reshape(self.n)
        self.u_max = np.asarray(u_max, dtype=np.float64).reshape(self.n)
        self.braking_fraction, self.envelope_fraction = (
            float(braking_fraction),
            float(envelope_fraction),
        )
        self.slope, self.alpha2, self.floor = float(slope), float(alpha2), float(deceleration_floor)
        self.sites = tuple(dict.fromkeys(c.site for c in self.constraints))
        counts = [c.n_rows for c in self.constraints]
        self.n_rows = int(sum(counts))
        self.row_of = np.repeat(np.arange(len(self.constraints)), counts)
        """The constraint index of each row."""
        starts = np.concatenate([[0], np.cumsum(counts)])
        self._slices = [slice(int(a), int(b)) for a, b in itertools.pairwise(starts)]
        self._beta = np.zeros((self.n_rows, 1))
        self._env = self._beta
        self._env_slope = np.zeros_like(self._beta)
        self._constant = np.ones(self.n_rows, dtype=bool)
        self._last = 0

    # ------------------------------------------------------------------ per iteration
    def start_iteration(self, horizon: int) -> None:
        """Sample every row's bound β on t_k = k·dt, k = 0…horizon; the envelope is β until
        :meth:`plan` gives the rows' capacities."""
        times = np.arange(horizon + 1, dtype=np.float64) * self.dt
        self._beta = np.concatenate([c.bound(times) for c in self.constraints], axis=0)
        self._constant = (self._beta == self._beta[:, :1]).all(axis=1)
        self._last = horizon
        self._env = self._beta.copy()
        self._env_slope = np.zeros_like(self._beta)

    def plan(self, capacity: NDArray[np.float64]) -> None:
        """The look-ahead envelopes of the moving rows for the capacities (R,) relied on."""
        env = self._beta.copy()
        for r in np.flatnonzero(~self._constant):
            a_env = max(self.floor, self.envelope_fraction * float(capacity[r]))
            env[r] = upper_envelope(self._beta[r], a_env, self.dt)
        self._env = env
        self._env_slope = np.diff(env, axis=1, prepend=env[:, :1]) / self.dt

    # ------------------------------------------------------------------ per step
    def evaluate(
        self,
        k: int,
        y: NDArray[np.float64],
        q: NDArray[np.float64],
        v: NDArray[np.float64],
        a: NDArray[np.float64],
        margin_q: NDArray[np.float64],
        margin_v: NDArray[np.float64],
        margin_y: NDArray[np.float64],
        model: GainBounds,
        rows: NDArray[np.bool_] | None = None,
    ) -> RowSet:
        """The rows at step k from the measured position y and the joint observer's state
        (q, v, a) and margins (all (n,), rad, rad/s, rad/s²); ``rows`` selects the constraints
        (None: all)."""
        sel = np.ones(len(self.constraints), dtype=bool) if rows is None else rows
        pts = self.kinematics(y, v, self.sites)
        phi_l, curv_l, c_l, jd_l, margin_l, cp_l = [], [], [], [], [], []
        i0 = min(k, self._last)
        for i, con in enumerate(self.constraints):
            if not sel[i]:
                continue
            sp = pts[con.site]
            jac = sp.jac
            pdot = jac @ v
            pdot_margin = float(np.linalg.norm(jac, axis=0) @ margin_v)
            geo = con.geometry(sp.p, pdot, pdot_margin)
            phi_l.append(geo.phi)
            curv_l.append(geo.curvature)
            c_l.append(geo.grad @ jac)
            jd_l.append(geo.grad @ sp.jdot_v)
            cp_l.append(2.0 * (geo.grad @ sp.jdot))
            margin_l.append(self._beta[self._slices[i], i0] - geo.phi)
        if not phi_l:
            z = np.zeros(0)
            zz = np.zeros((0, self.n))
            return RowSet(zz, zz, zz, z, z, z, z, z, None)
        phi_y = np.concatenate(phi_l)
        c = np.vstack(c_l)
        curv = np.concatenate(curv_l)
        jd = np.concatenate(jd_l)
        ac = np.abs(c)
        phi_w = np.maximum(phi_y + c @ (q - y) + ac @ margin_q, phi_y + ac @ margin_y)
        phid_w = c @ v + ac @ margin_v
        phidd = c @ a + jd + curv
        # the certain deceleration does not depend on the basis: rooms first, then the basis of
        # the most critical row
        _l, _h, _b, decel = model.row_model(c, self.u_min, self.u_max, 0)
        cap = decel - np.maximum(model.residual_upper(c) + jd + curv, 0.0)
        a_brake = np.maximum(self.floor, self.braking_fraction * cap)
        idx = np.flatnonzero(np.repeat(sel, [c_.n_rows for c_ in self.constraints]))
        i1 = min(k + 1, self._last)
        h, g1, room = barrier_room(
            phi_w, phid_w, phidd, self._env[idx, i0], self._env[idx, i1], self._env_slope[idx, i0],
            a_brake, self.slope, self.alpha2, self.dt,
        )  # fmt: skip
        # the pull rows: P = J̇v + curvature term toward the bound, kept below the spare share
        c_p = np.vstack(cp_l)
        pull = jd + curv
        spare = 1.0 - self.braking_fraction - self.envelope_fraction
        room_p = self.alpha2 * (spare * np.maximum(decel, 0.0) - pull) - c_p @ a
        c_all = np.vstack([c, c_p])
        room_all = np.concatenate([room, room_p])
        # the critical row: the smallest room per unit of its coefficients
        critical = int(np.argmin(room_all / (np.linalg.norm(c_all, axis=1) + 1e-12)))
        g_lo, g_hi, basis, _d = model.row_model(c_all, self.u_min, self.u_max, critical)
        return RowSet(c, g_lo, g_hi, room_all, h, g1, cap, np.concatenate(margin_l), basis)
