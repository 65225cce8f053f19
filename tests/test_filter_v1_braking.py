"""The previous filter design (:mod:`safety_filter.v1`, kept for the paper-literal readings).

The braking-curve class-K default: exact inversion, invariance, data-driven deceleration,
fast paths, and the fast-nominal case that the constant α = (3, 3)/s let through."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

import panda_ilc_env  # noqa: F401
from safety_filter import ConfigurationError, DHICBFSafetyFilter
from safety_filter.barrier import BrakingClassK, braking_alpha, braking_inverse
from safety_filter.v1 import CONSTANT_ALPHA
from safety_filter.v1 import DHICBFFilterV1 as DHICBFFilter

DT = 1e-3


def _v1_wrapper(env, **kwargs):
    kwargs.setdefault("reading", "predictive")
    return DHICBFSafetyFilter(env, **kwargs)


@given(q=st.floats(-1e4, 1e4), a=st.floats(0.01, 20.0), slope=st.floats(1.0, 1000.0))
def test_braking_inverse_solves_the_implicit_equation(q, a, slope):
    h0 = BrakingClassK(slope=slope).offset(np.array(a))
    h = braking_inverse(np.array(q), np.array(a), h0, DT)
    back = h / DT + braking_alpha(h, np.array(a), h0)
    assert abs(float(back) - q) <= 1e-9 * max(1.0, abs(q))


def test_braking_alpha_shape():
    a, h0 = np.array(0.5), BrakingClassK(slope=30.0).offset(np.array(0.5))
    h = np.array([1e-7, 0.5])
    alpha = braking_alpha(h, a, h0)
    assert alpha[0] / h[0] == pytest.approx(30.0, rel=1e-4)  # slope κ at the bound
    assert alpha[1] == pytest.approx(np.sqrt(2 * 0.5 * 0.5), rel=0.03)  # stopping curve far away
    assert braking_alpha(-h, a, h0) == pytest.approx(-alpha)  # odd: extended class K


def _double_integrator(f, y0, v0, b, c, nominal, upper, lower):
    """Semi-implicit Euler ``y'' = b u + c`` (the predictive model is exact on it)."""
    T = len(nominal)
    f.start_iteration(np.full((T + 1, 1), upper), np.full((T + 1, 1), lower))
    y, v = y0, v0
    ys, fbs = [y0], []
    for k, un in enumerate(nominal):
        u, rec = f.filter(k, np.array([un]), np.array([y]), np.array([v]))
        v = v + DT * (b * float(u[0]) + c)
        y = y + DT * v
        ys.append(y)
        fbs.append(rec.fallback)
    return np.array(ys), fbs


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    y0=st.floats(-0.25, 0.09),
    v0=st.floats(-0.5, 0.5),
    b=st.floats(0.5, 5.0),
    frac=st.floats(0.1, 0.9),
    nominal=st.lists(st.floats(-3.0, 3.0), min_size=50, max_size=600),
)
def test_braking_barrier_is_invariant_and_feasible_on_exact_plant(y0, v0, b, frac, nominal):
    # a below the available deceleration b·0.7: the QP must stay feasible, and the bounds hold.
    upper, lower, a = 0.1, -0.3, frac * b * 0.7
    # Start inside C_0 ∩ C_1 of both rows: speed toward a bound ≤ α_1(distance to it).
    br = BrakingClassK(deceleration=a)
    a1 = lambda h: float(braking_alpha(np.array(h), np.array(a), br.offset(np.array(a))))  # noqa: E731
    assume(v0 <= a1(upper - y0) and -v0 <= a1(y0 - lower))
    f = DHICBFFilter(
        1,
        DT,
        -0.7,
        0.7,
        alpha=(br, 30.0),
        model_options={"b_prior": b, "identify": False},
    )
    ys, fbs = _double_integrator(f, y0, v0, b, 0.0, nominal, upper, lower)
    assert not any(fbs)
    assert ys.max() <= upper + 1e-9
    assert ys.min() >= lower - 1e-9


def test_bang_bang_rides_the_bound_without_chattering():
    # Full torque into the bound from 0.5 rad below on a double integrator (b = 1.6, a
    # friction-like c) that the filter must identify (prior b̂ = 1): the output stops on the
    # bound (gap < 0.1 mrad), crosses it by less than the env's 1e-6 rad tolerance, and the
    # torque settles on the holding value instead of switching between the box ends.
    b, c = 1.6, -0.05
    f = DHICBFFilter(1, DT, -0.7, 0.7, model_options={"b_prior": 1.0})
    T = 4000
    ys, fbs = _double_integrator(f, -0.5, 0.0, b, c, [0.7] * T, 0.0, -np.inf)
    us = np.array([f._traj_u[k, 0] for k in range(T)])
    assert ys.max() <= 1e-6 and not any(fbs)
    assert -ys[-1] < 1e-4
    tail = us[-1000:]
    assert np.abs(np.diff(tail)).max() < 1e-3  # no bang-bang chattering on the bound
    assert abs(tail.mean() - (-c / b)) < 0.01  # holds the bound with u = -c/b


def test_plain_sqrt_chatters_on_the_bound():
    # Why α_1 has a finite slope κ at the bound: with κ → ∞ (the plain sqrt(2 a h)) the same
    # ride as above switches the input by ~0.3 N·m every step.
    f = DHICBFFilter(
        1, DT, -0.7, 0.7, alpha=(BrakingClassK(slope=1e6), 30.0), model_options={"b_prior": 1.0}
    )
    T = 4000
    _double_integrator(f, -0.5, 0.0, 1.6, -0.05, [0.7] * T, 0.0, -np.inf)
    assert np.abs(np.diff(f._traj_u[T - 1000 : T, 0])).max() > 0.1


def test_deceleration_is_data_driven():
    f = DHICBFFilter(1, DT, -0.7, 0.7, model_options={"b_prior": 1.0})
    nominal = list(np.random.default_rng(0).uniform(-0.7, 0.7, 3000))
    # Iteration 0 starts from the prior b̂ = 1 and no residual yet: a = 0.5 · 1.0 · 0.7.
    f.start_iteration(0.0, -1.0)
    assert f.braking_deceleration() == pytest.approx(np.full((2, 1), 0.35))
    f.end_iteration()
    decs = []
    T = len(nominal)
    f.start_iteration(np.zeros((T + 1, 1)), np.full((T + 1, 1), -1.0))
    y, v = -0.5, 0.0
    for k, un in enumerate(nominal):
        u, _ = f.filter(k, np.array([un]), np.array([y]), np.array([v]))
        v += DT * (2.0 * float(u[0]) + 0.1)
        y += DT * v
        decs.append(f.braking_deceleration()[0, 0])
    assert np.all(np.diff(decs) <= 0)  # within an iteration a only shrinks
    f.end_iteration()
    b_hat, c_up_lo = f.model.b[0], f.model.residual_signed_max[:, 0]
    assert b_hat == pytest.approx(2.0, rel=0.05)  # identified from the data
    assert c_up_lo[0] >= 0.1 - 1e-6  # at least the constant push toward the upper bound
    f.start_iteration(0.0, -1.0)  # the next iteration starts from the identified model
    expect = 0.5 * (b_hat * 0.7 - c_up_lo)
    assert f.braking_deceleration()[:, 0] == pytest.approx(expect)


def test_deceleration_floor_and_fraction():
    f = DHICBFFilter(1, DT, -0.7, 0.7, alpha=(BrakingClassK(fraction=0.2, floor=0.3), 30.0))
    f.start_iteration(0.1, -0.1)
    assert f.braking_deceleration() == pytest.approx(np.full((2, 1), 0.3))  # 0.2·0.7 < floor


@pytest.mark.parametrize(
    "alpha",
    [BrakingClassK(), ("braking", "braking"), (3.0, BrakingClassK()), "braking"],
)
def test_braking_only_as_first_order_of_two(alpha):
    with pytest.raises(ConfigurationError, match=r"first order|α_1"):
        DHICBFFilter(1, DT, -0.7, 0.7, alpha=alpha)


def test_braking_needs_the_predictive_reading():
    with pytest.raises(ConfigurationError, match="predictive"):
        DHICBFFilter(1, DT, -0.7, 0.7, alpha=("braking", 0.35), reading="time", order=2)


@pytest.mark.parametrize(
    "kwargs",
    [{"fraction": 0.0}, {"fraction": 1.5}, {"floor": -1.0}, {"deceleration": float("nan")}],
)
def test_braking_options_validated(kwargs):
    with pytest.raises(ConfigurationError):
        BrakingClassK(**kwargs)


@pytest.mark.parametrize("n", [1, 3, 7])
def test_fast_and_general_braking_paths_agree(n):
    rng = np.random.default_rng(n)
    T = 1500
    up = 0.05 + 0.02 * np.sin(np.arange(T + 1) * 0.004)[:, None] * np.ones(n)
    lo = np.full((T + 1, n), -0.08)
    if n > 1:
        up[:, 1] = np.inf  # a joint with a lower bound only
        lo[:, 0] = -np.inf  # and one with an upper bound only
    fast = DHICBFFilter(n, DT, -0.7, 0.7)
    slow = DHICBFFilter(n, DT, -0.7, 0.7)
    for f in (fast, slow):
        f.start_iteration(up, lo)
    assert fast._brake_list
    slow._brake_list = False  # force the general (QP-assembling) array path
    y, v = np.zeros(n), np.zeros(n)
    active = fallbacks = 0
    for k in range(T):
        nom = rng.uniform(-0.7, 0.7, n) + 0.5 * rng.choice([-1.0, 1.0], n)
        if k % 300 == 150:  # kicked past the bounds: infeasible rows, the fallback
            v = v + rng.choice([-3.0, 3.0], n)
        u1, r1 = fast.filter(k, nom, y, v)
        u2, r2 = slow.filter(k, nom, y, v)
        np.testing.assert_allclose(u1, u2, rtol=0, atol=1e-9)  # N·m
        # the paths round differently; Γ_j carries 1/dt^j (rad/s^j): float noise grows with j
        for j, tol in enumerate((1e-12, 1e-9, 1e-6)):
            np.testing.assert_allclose(r1.gammas[j], r2.gammas[j], rtol=1e-9, atol=tol)
        np.testing.assert_allclose(r1.correction, u1 - nom, rtol=0, atol=1e-15)
        np.testing.assert_array_equal(r1.nominal, nom)
        assert r1.status == r2.status and r1.fallback == r2.fallback
        np.testing.assert_array_equal(r1.active, r2.active)
        active += int(r1.active.any())
        fallbacks += int(r1.fallback)
        v = v + DT * (1.5 * u1 - 0.02)
        y = y + DT * v
    assert active > 100  # the comparison covered the constrained case
    assert fallbacks > 0  # and the infeasible one
    np.testing.assert_allclose(fast.model.b, slow.model.b, rtol=1e-12)


def test_fast_nominal_toward_a_moving_bound():
    """Synthetic reproduction of the td3_raw / moving_boundary miss: full torque toward a bound
    that starts 2 rad above and comes down at 0.5 rad/s. The constant α = (3, 3)/s lets the joint
    build up speed and then cannot brake in the box (mrad violations, many fallbacks); the
    braking curve starts braking where it has to and keeps the bound."""

    def run(alpha):
        env = _v1_wrapper(
            gym.make(
                "PandaILC-v0",
                upper_bound=lambda t: 2.0 - 0.5 * t,
                lower_bound=-np.inf,
                reference=0.0,
                duration=3.0,
            ),
            alpha=alpha,
        )
        env.reset(seed=0)
        viol = []
        for _ in range(env.unwrapped.horizon):
            _, _, _, _, info = env.step(np.array([0.7], dtype=np.float32))
            viol.append(info["violation"])
        return np.array(viol)

    const = run(CONSTANT_ALPHA)
    braking = run(None)
    assert const.max() > 1e-3  # the case is real: the old default misses it
    assert braking.max() <= 1e-6


def test_list_and_array_data_models_agree():
    """Up to LIST_JOINTS joints the data model runs on floats and updates b̂ every step; above,
    on arrays in batches: the same sums, so equal b̂ at every batch boundary."""
    from safety_filter.data_model import LIST_JOINTS, AccelerationDataModel

    n_big = LIST_JOINTS + 1
    small = AccelerationDataModel(3, DT, b_prior=1.0)
    big = AccelerationDataModel(n_big, DT, b_prior=1.0)
    assert small._lists and not big._lists
    rng = np.random.default_rng(1)
    y, v, u_prev = np.zeros(n_big), np.full(n_big, 0.05), None
    checked = 0
    for k in range(2001):
        for m in (small, big):
            m.observe(y[: m.n], v[: m.n], None if u_prev is None else u_prev[: m.n])
        y0s, gs = small.predict()
        y0b, gb = big.predict()
        u = rng.uniform(-0.7, 0.7, n_big)
        small.remember(y0s + gs * u[:3])
        big.remember(y0b + gb * u)
        if big._nbuf == 0 and k > 2:  # big folded a batch in this step: same b̂, same ĉ
            np.testing.assert_allclose(small.b, big.b[:3], rtol=1e-9)
            np.testing.assert_allclose(small.c, big.c[:3], rtol=1e-6, atol=1e-9)  # rad/s²
            checked += 1
        v = v + DT * (2.5 * u - 0.3 + 0.1 * np.sin(k * 0.01))
        y = y + DT * v
        u_prev = u
    assert checked > 150
    np.testing.assert_allclose(small.b, 2.5, rtol=0.05)
    # (ĉ between boundaries, hence its running maxima, differ: the batch holds an older b̂)
    assert (small.residual_signed_max >= np.stack([small.c, -small.c]) - 1e-12).all()


def _smooth_plant_run(f, T=10_000, b_true=2.5, damping=0.5, coulomb=0.3):
    """One iteration of a joint with viscous and Coulomb friction driven by a smooth input
    through the filter (bounds far away): semi-implicit Euler, as MuJoCo steps."""
    t = np.arange(T) * DT
    nominal = 0.3 * np.sin(2 * np.pi * 0.5 * t) + 0.1 * np.sin(2 * np.pi * 1.3 * t)
    f.start_iteration(np.full((T + 1, 1), 10.0), np.full((T + 1, 1), -10.0))
    y, v = 0.0, 0.0
    for k in range(T):
        u, _ = f.filter(k, np.array([nominal[k]]), np.array([y]), np.array([v]))
        a = b_true * float(u[0]) - damping * v - coulomb * np.sign(v)
        v = v + DT * a
        y = y + DT * v
    f.end_iteration()


def test_iteration_fit_identifies_b_from_a_smooth_input():
    """The per-step estimator cannot see b in a smooth input (Σ Δu² ≈ 1e-7 (N·m)² against a
    ridge of 0.1): b̂ stays at the prior; the opt-in windowed fit of the recorded iteration finds
    it, with viscous and Coulomb friction in the data, and the braking deceleration follows."""
    plain = DHICBFFilter(1, DT, -0.7, 0.7)
    fitted = DHICBFFilter(1, DT, -0.7, 0.7, model_options={"iteration_fit": True})
    for f in (plain, fitted):
        _smooth_plant_run(f)
    assert plain.model.b[0] == pytest.approx(1.0, abs=0.02)
    assert fitted.last_fit.tolist() == [True]
    assert fitted.model.b[0] == pytest.approx(2.5, rel=0.01)
    for f in (plain, fitted):
        f.start_iteration(np.full((11, 1), 10.0), None)
    # a = fraction·(b̂·u_lim - max ĉ): the fitted b̂ and the recomputed residuals (friction)
    a_fit = fitted.braking_deceleration()[0, 0]
    assert a_fit == pytest.approx(0.5 * (2.5 * 0.7 - 0.3 - 0.5 * 0.6), abs=0.15)
    assert a_fit > 1.5 * plain.braking_deceleration()[0, 0]


def test_iteration_fit_rejects_what_it_cannot_fit():
    from safety_filter.data_model import AccelerationDataModel

    m = AccelerationDataModel(2, DT, iteration_fit=True)
    T = 2000
    y = np.cumsum(np.full((T + 1, 2), 1e-4), axis=0)
    assert not m.refit(y, np.zeros((T, 2))).any()  # no input: no excitation
    y_nan = y.copy()
    y_nan[5, 0] = np.nan
    assert not m.refit(y_nan, np.ones((T, 2))).any()  # incomplete record
    with pytest.raises(ConfigurationError):
        m.refit(y, np.zeros((T + 3, 2)))
    with pytest.raises(ConfigurationError):
        AccelerationDataModel(1, DT, fit_window=0.0)
    np.testing.assert_array_equal(m.b, [1.0, 1.0])


@pytest.mark.parametrize(
    ("synchronous", "accepted", "b_expected"),
    [(False, True, [2.0, 3.0]), (True, False, [1.0, 1.0])],  # diag(B); the prior
    ids=["independent", "synchronous"],
)
def test_iteration_fit_keeps_coupling_out_of_b(synchronous, accepted, b_expected):
    """Two coupled joints, a = B·u - friction: the fit regresses on both impulses, so b̂_j is
    B_jj (a fit on the own torque alone would credit joint j with B_jk·u_k). Identical torques
    on both joints cannot tell B_jj from B_jk: the fit is refused, the prior stays."""
    from safety_filter.data_model import AccelerationDataModel

    B = np.array([[2.0, 0.8], [0.8, 3.0]])
    T = 10_000
    t = np.arange(T) * DT
    u = np.stack([0.3 * np.sin(2 * np.pi * 0.5 * t), 0.25 * np.sin(2 * np.pi * 1.3 * t + 1.0)], 1)
    u[:, 1] = u[:, 0] if synchronous else u[:, 1]
    y = np.zeros((T + 1, 2))
    v = np.zeros(2)
    for k in range(T):
        v = v + DT * (B @ u[k] - 0.4 * v - 0.2 * np.sign(v))
        y[k + 1] = y[k] + DT * v
    m = AccelerationDataModel(2, DT, iteration_fit=True)
    ok = m.refit(y, u)
    np.testing.assert_array_equal(ok, [accepted, accepted])
    np.testing.assert_allclose(m.b, b_expected, rtol=0.02)  # the refused fit keeps the prior
