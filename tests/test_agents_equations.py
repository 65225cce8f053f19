"""Each MFIPC equation (eqs. 13-24) and the Q-filter against small hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agents.iterative import default_lead_steps, monotone_band_hz
from agents.mfipc_equations import (
    ar_coefficient_update,
    ar_predict,
    control_increment,
    control_increment_full,
    ppd_reset,
    ppd_update,
    prediction_matrix,
    theta_reset,
)
from agents.pd import pd_gains
from agents.qfilter import ZeroPhaseLowPass


def test_ppd_update_eq17_hand_case() -> None:
    # 0.1 + 0.65 * 0.2 / (0.1 + 0.04) * (0.05 - 0.1 * 0.2) = 0.1 + 0.13 / 0.14 * 0.03
    got = ppd_update(np.array([0.1]), np.array([0.2]), np.array([0.05]), eta=0.65, mu=0.1)
    assert got[0] == pytest.approx(0.1 + 0.13 / 0.14 * 0.03, rel=1e-12)


def test_ppd_update_moves_towards_the_measured_ratio() -> None:
    psi = np.array([0.1])
    du, dy = np.array([1.0]), np.array([0.5])  # true PPD 0.5
    for _ in range(200):
        psi = ppd_update(psi, du, dy, eta=0.65, mu=0.1)
    assert psi[0] == pytest.approx(0.5, rel=1e-6)


def test_ppd_update_zero_increment_keeps_estimate() -> None:
    got = ppd_update(np.array([0.3]), np.array([0.0]), np.array([0.7]), eta=0.65, mu=0.1)
    assert got[0] == 0.3


def test_ppd_reset_eq22() -> None:
    psi = np.array([0.5, 1e-7, 0.5, -0.2])
    du = np.array([0.1, 0.1, 1e-9, 0.1])
    got = ppd_reset(psi, du, psi_init=0.1, phi=1e-5)
    np.testing.assert_array_equal(got, [0.5, 0.1, 0.1, -0.2])


def test_ar_predict_eq19_hand_case() -> None:
    history = np.array([1.0, 2.0, 3.0])  # Ψ_i, Ψ_{i-1}, Ψ_{i-2}
    theta = np.array([0.6, 0.4, 0.4])
    got = ar_predict(history, theta, steps=2)
    # Ψ_{i+1} = 0.6*1 + 0.4*2 + 0.4*3 = 2.6;  Ψ_{i+2} = 0.6*2.6 + 0.4*1 + 0.4*2 = 2.76
    np.testing.assert_allclose(got, [2.6, 2.76], rtol=1e-12)
    assert ar_predict(history, theta, steps=0).shape == (0,)


def test_ar_predict_is_vectorised_over_samples() -> None:
    history = np.array([[1.0, 2.0], [2.0, 0.0], [3.0, 1.0]])
    theta = np.array([0.6, 0.4, 0.4])
    got = ar_predict(history, theta, steps=1)
    np.testing.assert_allclose(got[0], [2.6, 1.6])


def test_ar_coefficient_update_eq20_hand_case() -> None:
    theta = np.array([0.6, 0.4, 0.4])
    regressor = np.array([1.0, 2.0, 3.0])
    # prediction 2.6, target 2.0: err = -0.6; step = Φ / (1 + 14) * err
    got = ar_coefficient_update(theta, np.array(2.0), regressor, delta=1.0)
    np.testing.assert_allclose(got, [0.56, 0.32, 0.28], rtol=1e-12)
    # The NLMS step removes the fraction ||Φ||²/(δ + ||Φ||²) = 14/15 of the prediction error.
    assert float(got @ regressor) == pytest.approx(2.6 - 14 / 15 * 0.6)


def test_theta_reset_eq24() -> None:
    theta = np.array([[0.6, 5.0], [0.4, 5.0], [0.4, 5.0]])
    init = np.array([[0.6], [0.4], [0.4]])
    got = theta_reset(theta, init, bound=2.0)
    np.testing.assert_allclose(got[:, 0], [0.6, 0.4, 0.4])
    np.testing.assert_allclose(got[:, 1], [0.6, 0.4, 0.4])  # ||(5, 5, 5)|| >= 2: reset
    kept = theta_reset(np.array([[1.0], [1.0], [1.0]]), init, bound=2.0)
    np.testing.assert_allclose(kept[:, 0], [1.0, 1.0, 1.0])  # norm 1.73 < 2


def test_prediction_matrix_eq9() -> None:
    got = prediction_matrix(np.array([1.0, 2.0, 3.0]))
    np.testing.assert_array_equal(got, [[1, 0, 0], [1, 2, 0], [1, 2, 3]])


def test_control_increment_eq14_hand_case() -> None:
    # A = [[1,0,0],[1,2,0],[1,2,3]]: (A^T E)[0] = 3, ||A||_F^2 = 20; 0.7*3*0.5/(20+1) = 0.05
    got = control_increment(np.array([1.0, 2.0, 3.0]), np.array(0.5), rho=0.7, lam=1.0)
    assert float(got) == pytest.approx(0.05, rel=1e-12)


def test_control_increment_eq13_matches_explicit_solve() -> None:
    psi = np.array([1.0, 2.0, 3.0])
    a = np.array([[1.0, 0, 0], [1, 2, 0], [1, 2, 3]])
    expected = np.linalg.solve(a.T @ a + 0.5 * np.eye(3), a.T @ np.ones(3))[0] * 0.2
    assert float(control_increment_full(psi, np.array(0.2), lam=0.5)) == pytest.approx(expected)


def test_control_increment_eq13_scalar_hand_case() -> None:
    # N = 1: ΔU = Ψ e / (Ψ² + λ) = 2 * 0.3 / 5
    got = control_increment_full(np.array([2.0]), np.array(0.3), lam=1.0)
    assert float(got) == pytest.approx(0.12)


@settings(max_examples=60, deadline=None)
@given(
    psi=st.floats(1e-4, 10.0),
    err=st.floats(-1.0, 1.0),
    lam=st.floats(1e-6, 10.0),
)
def test_full_and_simplified_laws_agree_for_one_step_horizon(
    psi: float, err: float, lam: float
) -> None:
    p = np.array([psi])
    full = control_increment_full(p, np.array(err), lam=lam)
    simple = control_increment(p, np.array(err), rho=1.0, lam=lam)
    assert float(full) == pytest.approx(float(simple), rel=1e-9, abs=1e-15)


@settings(max_examples=40, deadline=None)
@given(psi=st.floats(1e-3, 10.0), err=st.floats(-1.0, 1.0))
def test_full_law_is_deadbeat_on_a_static_gain_as_lambda_vanishes(psi: float, err: float) -> None:
    # y = Ψ u: the increment that removes the error is e / Ψ (N = 1, λ -> 0).
    du = float(control_increment_full(np.array([psi]), np.array(err), lam=1e-12))
    assert psi * du == pytest.approx(err, rel=1e-6, abs=1e-12)


def test_control_increment_has_the_sign_of_the_error_and_shrinks_with_lambda() -> None:
    psi = np.full((3, 4), 0.1)
    e = np.array([0.01, -0.01, 0.02, 0.0])
    small = control_increment(psi, e, rho=0.7, lam=1e-3)
    big = control_increment(psi, e, rho=0.7, lam=1.0)
    np.testing.assert_array_equal(np.sign(small), np.sign(e))
    assert (np.abs(big) <= np.abs(small)).all()


def test_q_filter_keeps_slow_signals_and_cuts_fast_ones() -> None:
    dt = 1e-3
    t = np.arange(5000) * dt
    q = ZeroPhaseLowPass(3.0, dt)
    slow = np.sin(2 * np.pi * 0.2 * t)
    np.testing.assert_allclose(q(slow), slow, atol=1e-3)
    fast = np.sin(2 * np.pi * 60.0 * t) * np.sin(np.pi * t / t[-1]) ** 2  # zero at both ends
    assert np.abs(q(fast)).max() < 1e-3
    two = np.stack([slow, 2 * slow], axis=1)
    np.testing.assert_allclose(q(two)[:, 1], 2 * q(slow), atol=1e-12)


def test_q_filter_is_zero_phase() -> None:
    dt = 1e-3
    t = np.arange(4001) * dt
    pulse = np.exp(-(((t - 2.0) / 0.05) ** 2))
    out = ZeroPhaseLowPass(5.0, dt)(pulse)
    assert int(np.argmax(out)) == 2000  # the peak does not move: no phase lag
    np.testing.assert_allclose(out, out[::-1], atol=1e-9)  # symmetric input, symmetric output


def test_lead_and_band_from_the_pd_loop() -> None:
    # 2ζ/ω_n = 2/12 s = 167 steps; for ζ = 1 the loop with that lead keeps a positive real
    # part up to ω ≈ 1.87 ω_n (hand computation: 2r - atan2(2r, 1 - r²) = π/2 at r ≈ 1.87).
    assert default_lead_steps(12.0, 1.0, 1e-3) == 167
    inertia = np.array([0.63])
    kp, kd = pd_gains(inertia, 12.0, 1.0)
    band = monotone_band_hz(inertia, kp, kd, 2.0 / 12.0)
    assert band == pytest.approx(1.87 * 12.0 / (2 * np.pi), rel=0.02)


def test_q_filter_padding_to_a_fast_length_leaves_the_kept_samples():
    """The padded FFT (a length of 2, 3 and 5 only) filters as the unpadded extension does."""
    from agents.qfilter import ZeroPhaseLowPass, fast_length

    rng = np.random.default_rng(3)
    T = 2000  # 3T - 2 = 5998 = 2 * 2999: not a fast length, so the padding is exercised
    assert fast_length(3 * T - 2) > 3 * T - 2
    x = np.cumsum(rng.normal(size=(T, 3)), axis=0)
    q = ZeroPhaseLowPass(5.0, 1e-3)
    head = 2.0 * x[0] - x[T - 1 : 0 : -1]
    tail = 2.0 * x[-1] - x[-2::-1]
    ext = np.concatenate([head, x, tail])
    spec = np.fft.rfft(ext, axis=0) * q.gain(ext.shape[0])[:, None]
    unpadded = np.fft.irfft(spec, n=ext.shape[0], axis=0)[T - 1 : 2 * T - 1]
    np.testing.assert_allclose(q(x), unpadded, rtol=0, atol=1e-9 * np.abs(x).max())
