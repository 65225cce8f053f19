"""The previous filter design (:mod:`safety_filter.v1`, kept for the paper-literal readings).

Core safety-filter tests: invariance on an exact plant, the QP, pass-through, bad input."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st

from safety_filter import (
    ConfigurationError,
    InvalidMeasurementError,
    InvalidNominalError,
)
from safety_filter.barrier import node_coefficients
from safety_filter.qp import ProxQPSolver, solve_separable
from safety_filter.v1 import DHICBFFilterV1 as DHICBFFilter
from safety_filter.v1 import FilterRecord

DT = 1e-3


def run_double_integrator(
    f: DHICBFFilter, y0: float, v0: float, b: float, nominal: list[float], c: float = 0.0
) -> tuple[np.ndarray, np.ndarray, list[FilterRecord]]:
    """Semi-implicit Euler double integrator y'' = b u + c: the predictive model is exact.
    Returns the positions (T+1,), the applied inputs (T,) and the filter's records."""
    y, v = np.array([y0]), np.array([v0])
    ys, us, recs = [y0], [], []
    for k, un in enumerate(nominal):
        u, rec = f.filter(k, np.array([un]), y, v)
        v = v + DT * (b * u + c)
        y = y + DT * v
        ys.append(float(y[0]))
        us.append(float(u[0]))
        recs.append(rec)
    return np.array(ys), np.array(us), recs


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    y0=st.floats(-0.25, 0.09),
    v0=st.floats(-0.3, 0.3),
    b=st.floats(0.5, 5.0),
    nominal=st.lists(st.floats(-3.0, 3.0), min_size=50, max_size=400),
    order=st.sampled_from([2, 3]),
)
# On the edge of C_1 moving at 0.3 rad/s with the weakest gain: the box cannot hold Γ_m >= 0,
# the fallback from the first step (order 2) or after a few feasible steps (order 3).
@example(y0=0.0, v0=0.3, b=0.5, nominal=[3.0] * 200, order=2)
@example(y0=0.0, v0=0.3, b=0.5, nominal=[-3.0] * 200, order=3)
def test_forward_invariance_on_exact_plant(y0, v0, b, nominal, order):
    upper, lower, a1 = 0.1, -0.3, 3.0
    # The theorem's premise, not a filter on outcomes: start inside C_0 ∩ C_1 for both rows
    # (Γ_1 = ḣ + α_1 h ≥ 0); about a tenth of the draws are outside and rejected.
    assume(-v0 + a1 * (upper - y0) >= 0 and v0 + a1 * (y0 - lower) >= 0)
    f = DHICBFFilter(
        1, DT, -0.7, 0.7, order=order, alpha=a1, model_options={"b_prior": b, "identify": False}
    )
    T = len(nominal)
    f.start_iteration(np.full((T + 1, 1), upper), np.full((T + 1, 1), lower))
    ys, us, recs = run_double_integrator(f, y0, v0, b, nominal)
    fb = np.array([r.fallback for r in recs])
    enforced = np.array([np.nanmin(r.gammas[-1]) for r in recs])  # Γ_m at the applied input
    free = np.array([r.status == "unconstrained" for r in recs])
    # Every example counts (no example is discarded for hitting the fallback). The theorem holds
    # while the QP is feasible: positions 0..first (the first fallback step's input not yet
    # applied) are inside the bounds.
    first = int(np.concatenate([np.flatnonzero(fb), [T]])[0])
    assert ys[: first + 1].max() <= upper + 1e-9
    assert ys[: first + 1].min() >= lower - 1e-9
    # The filter's record: a step it solved enforces Γ_m >= 0; it falls back only when no input
    # in the box does (the max-min input leaves a row negative); and a step where no row binds
    # forwards the nominal (clipped into the box by hand), not some other input in the box.
    assert (enforced[~fb] >= -1e-9).all()
    assert (enforced[fb] < 0).all()
    np.testing.assert_array_equal(us[free], np.clip(nominal, -0.7, 0.7)[free])


def test_infeasible_start_uses_fallback_and_brakes():
    # Moving fast toward a near bound: no admissible input satisfies Γ_2 ≥ 0.
    b = 1.0
    f = DHICBFFilter(1, DT, -0.7, 0.7, model_options={"b_prior": b, "identify": False})
    f.start_iteration(np.full((101, 1), 0.1), None)
    u, rec = f.filter(0, np.array([0.7]), np.array([0.09]), np.array([1.0]))
    assert rec.fallback and rec.status == "infeasible"
    assert u[0] == pytest.approx(-0.7)  # the input that best restores safety: full braking
    assert np.isfinite(rec.gammas[-1, 0, 0]) and np.isnan(rec.gammas[-1, 1, 0])


def test_fast_and_general_paths_agree():
    rng = np.random.default_rng(3)
    nominal = list(rng.uniform(-1.5, 1.5, 300))
    out = []
    for fast in (True, False):
        f = DHICBFFilter(1, DT, -0.7, 0.7, model_options={"b_prior": 2.0, "identify": False})
        if not fast:
            f._fast_eligible = lambda: False  # type: ignore[method-assign]
        f.start_iteration(np.full((301, 1), 0.02), np.full((301, 1), -0.02))
        out.append(run_double_integrator(f, 0.0, 0.0, 2.0, nominal, c=0.0)[1])
    assert np.max(np.abs(out[0] - out[1])) < 1e-9


@given(
    nominal=st.lists(st.floats(-2, 2), min_size=3, max_size=3),
    a=st.lists(st.floats(0.1, 5.0), min_size=6, max_size=6),
    b=st.lists(st.floats(-1.0, 3.0), min_size=6, max_size=6),
)
@settings(max_examples=60, deadline=None)
def test_closed_form_matches_proxsuite(nominal, a, b):
    n = 3
    aa = np.array(a).reshape(2, n) * np.array([[-1.0], [1.0]])  # upper rows push u down
    bb = np.array(b).reshape(2, n)
    umin, umax = np.full(n, -0.7), np.full(n, 0.7)
    en = np.ones((2, n), dtype=bool)
    exact = solve_separable(np.array(nominal), aa, bb, umin, umax, en)
    assume(not exact.fallback)
    a3 = aa[:, :, None] * np.eye(n)[None]
    prox = ProxQPSolver(n).solve(np.array(nominal), a3, bb, umin, umax, en)
    assert prox.solver == "proxsuite" and not prox.fallback
    # Feasible intervals narrower than 1e-3 N·m are a known proxsuite accuracy limit (it
    # returned the midpoint of a 4e-5 N·m interval, 2e-5 from the optimum): there the point is
    # only required to be feasible (it is verified against the rows).
    hi = np.minimum(umax, np.where(aa[0] < 0, -bb[0] / aa[0], np.inf))
    lo = np.maximum(umin, np.where(aa[1] > 0, -bb[1] / aa[1], -np.inf))
    wide = (hi - lo) > 1e-3
    assert np.max(np.abs(prox.u - exact.u)[wide], initial=0.0) < 1e-5
    assert (prox.u >= lo - 1e-9).all() and (prox.u <= hi + 1e-9).all()
    assert (exact.residual >= -1e-12).all()


def test_proxsuite_infeasible_is_capped_and_verified():
    n = 2
    aa = np.array([[-1.0, -1.0], [1.0, 1.0]])
    bb = np.array([[-5.0, 0.0], [0.0, 0.0]])  # joint 0 upper row needs u <= -5: impossible
    a3 = aa[:, :, None] * np.eye(n)[None]
    sol = ProxQPSolver(n, max_iter=50).solve(
        np.zeros(n), a3, bb, np.full(n, -0.7), np.full(n, 0.7), np.ones((2, n), bool)
    )
    assert sol.fallback and sol.solver == "exact-diag"
    assert sol.u[0] == pytest.approx(-0.7)  # max-min of -u-5 and u: crossing -2.5, clipped
    # joint 1 (rows -u >= 0 and u >= 0, so u = 0 only) is solved, not just kept in the box
    assert sol.u[1] == pytest.approx(0.0, abs=1e-9)
    np.testing.assert_allclose(sol.residual, [[-4.3, 0.0], [-0.7, 0.0]], atol=1e-9)  # a u + b


def test_safe_nominal_passes_unchanged():
    f = DHICBFFilter(1, DT, -0.7, 0.7, model_options={"b_prior": 1.0, "identify": False})
    T = 500
    f.start_iteration(np.full((T + 1, 1), 1.0), np.full((T + 1, 1), -1.0))
    _, us, _ = run_double_integrator(f, 0.0, 0.0, 1.0, [0.1 * np.sin(0.01 * k) for k in range(T)])
    assert np.max(np.abs(us - [0.1 * np.sin(0.01 * k) for k in range(T)])) <= 1e-9


def test_literal_forward_reading_inverts_the_input_sign():
    # Γ_2 = h(k+2) - (2 - α1 - α2) h(k+1) + ...: with eq. 3 (u held over both steps) the input
    # enters through h(k+1) + h(k+2) with weight 1 - (2 - α1 - α2) = α1 + α2 - 1 < 0 for the
    # paper's α: pushing toward the bound *raises* Γ_2 (docs/method_filter.md).
    c = node_coefficients("forward", (0.4, 0.35), 1.0)[-1]
    assert c[1] + c[2] == pytest.approx(0.4 + 0.35 - 1.0)
    assert c[1] + c[2] < 0


@pytest.mark.parametrize(
    "kwargs",
    [
        {"reading": "bogus"},
        {"order": 4},
        {"order": 0},
        {"alpha": -1.0},
        {"alpha": (1.0, 2.0, 3.0)},
        {"alpha": float("nan")},
        {"solver": "cvxpy"},
        {"margin_cap": -1.0},
        {"proxsuite_max_iter": -5},
        {"proxsuite_max_iter": 0.5},
        {"proxsuite_max_iter": 0},
        {"ppd_options": {"eta": -1.0}},
        {"model_options": {"b_prior": 0.0}},
        {"model_options": [("b_prior", 1.0)]},
    ],
)
def test_bad_configuration(kwargs):
    with pytest.raises(ConfigurationError):
        DHICBFFilter(1, DT, -0.7, 0.7, **kwargs)


def test_bad_configuration_lists_valid_choices():
    with pytest.raises(ConfigurationError, match="predictive, time, iteration"):
        DHICBFFilter(1, DT, -0.7, 0.7, reading="x")
    # unknown option keys: a ConfigurationError naming the valid keys, at construction (the
    # literal readings build their PPD estimator only at the first start_iteration)
    with pytest.raises(ConfigurationError, match="valid keys: b_prior, b_range"):
        DHICBFFilter(1, DT, -0.7, 0.7, model_options={"bprior": 1.0})
    with pytest.raises(ConfigurationError, match="valid keys: psi_initial, eta, mu, phi"):
        DHICBFFilter(1, DT, -0.7, 0.7, reading="time", ppd_options={"psi": 0.1})


@pytest.mark.parametrize("alpha", [None, (3.0, 3.0)], ids=["braking", "constant"])
@pytest.mark.parametrize("n", [1, 2, 7])
@pytest.mark.parametrize("bad", [float("nan"), float("inf"), "wrong-shape", None, "text"], ids=str)
def test_bad_nominal(n, bad, alpha):
    f = DHICBFFilter(n, DT, -0.7, 0.7, alpha=alpha)
    f.start_iteration(np.full((11, n), 0.1), None)
    if bad == "wrong-shape":
        bad = np.zeros(n + 2)
    elif isinstance(bad, float):
        bad = np.full(n, bad)
    with pytest.raises(InvalidNominalError):
        f.filter(0, bad, np.zeros(n), np.zeros(n))


@pytest.mark.parametrize("alpha", [None, (3.0, 3.0)], ids=["braking", "constant"])
@pytest.mark.parametrize("n", [1, 3, 7])
def test_bad_measurement(n, alpha):
    f = DHICBFFilter(n, DT, -0.7, 0.7, alpha=alpha)
    f.start_iteration(np.full((11, n), 0.1), None)
    with pytest.raises(InvalidMeasurementError):
        f.filter(0, np.zeros(n), np.full(n, np.nan), np.zeros(n))
    with pytest.raises(InvalidMeasurementError):
        f.filter(0, np.zeros(n), np.zeros(n), np.full(n, np.inf))


def test_bad_bounds_and_steps():
    f = DHICBFFilter(2, DT, -0.7, 0.7)
    with pytest.raises(ConfigurationError):
        f.start_iteration(np.zeros((11, 3)), None)
    with pytest.raises(ConfigurationError):
        f.start_iteration(np.full((11, 2), -1.0), np.full((11, 2), 1.0))
    with pytest.raises(ConfigurationError):
        f.start_iteration(np.full((11, 2), np.nan), None)
    f.start_iteration(np.full((11, 2), 1.0), None)
    with pytest.raises(ConfigurationError, match="consecutive"):
        f.filter(3, np.zeros(2), np.zeros(2), np.zeros(2))
    with pytest.raises(ConfigurationError):
        DHICBFFilter(1, DT, -0.7, 0.7, reading="iteration").start_iteration(0.1, None)


@pytest.mark.parametrize("reading", ["time", "iteration"])
def test_literal_readings_do_what_their_record_says(reading):
    """Not "the output is in the box" (the filter clamps it there whatever it computed): the
    record's Γ_m at the applied input is >= 0 on every step it solved, negative on every
    fallback step (no input in the box met the rows), and a step where no row binds forwards
    the nominal clipped into the box."""
    f = DHICBFFilter(1, DT, -0.7, 0.7, reading=reading)
    rng = np.random.default_rng(0)
    noms, us, recs = [], [], []
    for _ in range(3):
        f.start_iteration(np.full((101, 1), 0.05), np.full((101, 1), -0.05))
        y, v = np.zeros(1), np.zeros(1)
        for k in range(100):
            nom = rng.uniform(-5, 5, 1)
            u, rec = f.filter(k, nom, y, v)
            noms.append(nom[0])
            us.append(u[0])
            recs.append(rec)
            v = v + DT * 1.5 * u
            y = y + DT * v
        f.end_iteration()
    u, nom = np.array(us), np.array(noms)
    fb = np.array([r.fallback for r in recs])
    enforced = np.array([np.nanmin(r.gammas[-1]) for r in recs])
    free = np.array([r.status == "unconstrained" for r in recs])
    assert np.isfinite(u).all()
    assert (enforced[~fb] >= -1e-12).all()
    assert (enforced[fb] < 0).all()
    assert free.any() and (~free).any()  # both kinds of step occur
    np.testing.assert_array_equal(u[free], np.clip(nom, -0.7, 0.7)[free])


def test_callable_alpha_matches_constant():
    outs = []
    for alpha in ((3.0, 3.0), (lambda r: 3.0 * r, lambda r: 3.0 * r)):
        f = DHICBFFilter(1, DT, -0.7, 0.7, alpha=alpha, model_options={"identify": False})
        f.start_iteration(np.full((201, 1), 0.01), None)
        outs.append(run_double_integrator(f, 0.0, 0.0, 1.0, [0.7] * 200)[1])
    assert np.max(np.abs(outs[0] - outs[1])) < 1e-6
    assert outs[0].min() < 0.7  # the constraint did act


@pytest.mark.parametrize("n", [1, 2])
def test_input_gain_is_identified_from_data(n):
    # Exact double integrator with b = 2.5 (prior 1.0) plus a constant residual acceleration.
    from safety_filter.data_model import AccelerationDataModel

    b_true, c_true = 2.5, -0.3
    model = AccelerationDataModel(n, DT, b_prior=1.0)
    rng = np.random.default_rng(0)
    y, v, u_prev = np.zeros(n), np.full(n, 0.05), None
    for _ in range(3000):
        model.observe(y, v, u_prev)
        u = rng.uniform(-0.7, 0.7, n)
        v = v + DT * (b_true * u + c_true)
        y = y + DT * v
        u_prev = u
    np.testing.assert_allclose(model.b, b_true, rtol=0.05)
    # and the one-step prediction is then accurate to a small fraction of dt²·b·u
    model.observe(y, v, u_prev)
    y0, g = model.predict()
    u = np.full(n, 0.3)
    v1 = v + DT * (b_true * u + c_true)
    assert np.max(np.abs(y0 + g * u - (y + DT * v1))) < 0.05 * DT * DT * b_true


@pytest.mark.parametrize("order", [2, 3])
def test_multi_joint_fast_path_matches_general_path(order):
    n, T = 3, 300
    rng = np.random.default_rng(5)
    nominal = rng.uniform(-1.5, 1.5, (T, n))
    b = np.array([1.0, 2.0, 4.0])
    outs = []
    for fast in (True, False):
        f = DHICBFFilter(
            n, DT, -0.7, 0.7, order=order, model_options={"b_prior": b, "identify": False}
        )
        if not fast:
            f._fast_eligible = lambda: False  # type: ignore[method-assign]
        f.start_iteration(np.full((T + 1, n), 0.01), np.full((T + 1, n), [-0.01, -np.inf, -0.02]))
        y, v, us = np.zeros(n), np.zeros(n), []
        for k in range(T):
            u, rec = f.filter(k, nominal[k], y, v)
            us.append(u)
            v = v + DT * b * u
            y = y + DT * v
        outs.append((np.array(us), rec.gammas))
    assert np.max(np.abs(outs[0][0] - outs[1][0])) < 1e-9
    np.testing.assert_allclose(outs[0][1], outs[1][1], rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("n", [1, 3])
def test_non_numeric_nominal_array(n):
    f = DHICBFFilter(n, DT, -0.7, 0.7)
    f.start_iteration(np.full((11, n), 0.1), None)
    with pytest.raises(InvalidNominalError):
        f.filter(0, np.array(["a"] * n, dtype=object), np.zeros(n), np.zeros(n))


@pytest.mark.parametrize("n", [1, 7])
def test_input_forms_are_equivalent(n):
    """float32, int, list and (n, 1) inputs give the float64-array result; velocity=None is the
    backward difference of the positions (rest at k = 0) on every path."""
    rng = np.random.default_rng(3)
    up, lo = np.full((41, n), 0.02), np.full((41, n), -0.02)
    filters = [DHICBFFilter(n, DT, -0.7, 0.7) for _ in range(6)]
    for f in filters:
        f.start_iteration(up, lo)
    filters[-1]._brake_list = False  # the array path
    y_prev = np.zeros(n)
    y = np.zeros(n)
    for k in range(40):
        nom = rng.integers(-1, 2, n)  # int N·m, some past the box
        v = (y - y_prev) / DT if k else np.zeros(n)
        u_ref, rec_ref = filters[0].filter(k, nom.astype(np.float64), y, v)
        forms = [
            (nom.astype(np.float32), y, v),
            (nom, y, v),
            (nom.tolist(), y.tolist(), v.tolist()),
        ]
        for f, args in zip(filters[1:4], forms, strict=True):
            u, rec = f.filter(k, *args)
            np.testing.assert_allclose(u, u_ref, rtol=0, atol=1e-12)
            np.testing.assert_allclose(rec.gammas, rec_ref.gammas, rtol=1e-12, atol=1e-9)
            assert u.dtype == np.float64 and u.shape == (n,)
        for f in filters[4:]:  # list path, array path
            u_none, _ = f.filter(k, nom.reshape(n, 1), y, None)
            np.testing.assert_allclose(u_none, u_ref, rtol=0, atol=1e-9)
        y_prev, y = y, y + DT * (y - y_prev) + DT * DT * 1.5 * u_ref
