"""Eqs. (17) and (22) have one implementation (safety_filter.ppd), used by the MFIPC agent and by
the filter's iteration-domain data model; its NaN rule is tested here."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import agents.mfipc_equations as eqs
import panda_ilc_env  # noqa: F401  (registers PandaILC-v0)
from agents import MFIPCAgent
from safety_filter import ppd
from safety_filter.data_model import PPDEstimator


def test_agent_equations_are_the_filter_ones() -> None:
    assert eqs.ppd_update is ppd.ppd_update
    assert eqs.ppd_reset is ppd.ppd_reset


def test_nan_in_the_input_difference_resets_to_psi_init() -> None:
    psi_prev = np.array([0.3, 0.3])
    du = np.array([np.nan, 0.2])
    dy = np.array([0.01, 0.01])
    psi = ppd.ppd_update(psi_prev, du, dy, eta=0.65, mu=0.1)
    assert np.isnan(psi[0])  # (17) itself does not mask
    got = ppd.ppd_reset(psi, du, psi_init=0.1, phi=1e-5)
    # 0.3 + 0.65 * 0.2 / (0.1 + 0.04) * (0.01 - 0.3 * 0.2), computed by hand
    assert got[0] == 0.1
    assert got[1] == pytest.approx(0.3 + 0.13 / 0.14 * (0.01 - 0.06), rel=1e-12)


def test_nan_or_inf_in_the_output_difference_resets_to_psi_init() -> None:
    psi_prev = np.array([0.3, 0.3, 0.3])
    du = np.array([0.2, 0.2, 0.2])
    dy = np.array([np.nan, np.inf, 0.05])
    got = ppd.ppd_reset(ppd.ppd_update(psi_prev, du, dy, 0.65, 0.1), du, 0.1, 1e-5)
    assert got[0] == 0.1 and got[1] == 0.1
    assert got[2] == pytest.approx(0.3 + 0.13 / 0.14 * (0.05 - 0.06), rel=1e-12)
    mask = ppd.ppd_reset_mask(np.array([np.nan, -np.inf, 0.5, 1e-7]), np.ones(4), 1e-5)
    np.testing.assert_array_equal(mask, [True, True, False, True])


class _Record:
    def __init__(self, output: np.ndarray) -> None:
        self.output = output


def test_agent_and_filter_estimate_the_same_psi_on_the_same_data() -> None:
    # The paper variant pairs Δu(k) with Δy(k+1), like the filter's data model (eq. 3), and both
    # default to Table I's η, μ, Ψ̂_1 and φ = 1e-5.
    env = gym.make("PandaILC-v0")
    agent = MFIPCAgent(env, "paper")
    T, n = agent.horizon_steps, agent.n_joints
    rng = np.random.default_rng(3)
    u1, u2 = rng.normal(0, 0.5, (T, n)), rng.normal(0, 0.5, (T, n))
    u2[:5] = u1[:5]  # Δu = 0: reset (22)
    y1, y2 = rng.normal(0, 1e-3, (T + 1, n)), rng.normal(0, 1e-3, (T + 1, n))
    y2[10, 0] = np.nan  # a NaN output: Ψ̂ at k = 9 is reset to Ψ̂_1 by both
    u2[20, 0] = np.inf  # an infinite input: reset at k = 20
    agent.plan_next(_Record(y1), u1)
    agent.plan_next(_Record(y2), u2)
    est = PPDEstimator(T, n)
    est.update(y2, u2, y1, u1)
    np.testing.assert_array_equal(agent.psi_history[0], est.psi)
    assert est.psi[9, 0] == 0.1 and est.psi[20, 0] == 0.1 and (est.psi[:5] == 0.1).all()
    # Both now call the same ppd_update, so their agreement alone would pass for a wrong (17):
    # one ordinary sample by hand, from Ψ̂_1 = 0.1 with Δu(k) paired with Δy(k+1).
    k = 30
    du, dy = u2[k, 0] - u1[k, 0], y2[k + 1, 0] - y1[k + 1, 0]
    assert est.psi[k, 0] == pytest.approx(0.1 + 0.65 * du / (0.1 + du**2) * (dy - 0.1 * du))
    assert np.isfinite(est.psi).all()
    env.close()
