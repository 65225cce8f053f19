"""Agent construction: bad configuration fails at once with a message that says what is valid."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from conftest import run_recording_actions

from agents import (
    Agent,
    AgentError,
    CallableAgent,
    ILCAgent,
    InvalidAgentConfigError,
    MFIPCAgent,
    PDAgent,
    UnsupportedEnvError,
    run_iteration,
)
from agents.qfilter import ZeroPhaseLowPass
from agents.residual import ResidualLaw


@pytest.fixture
def env() -> Any:
    e = gym.make("PandaILC-v0", duration=0.5, reference=lambda t: 0.02 * (1 - np.cos(4 * t)))
    yield e
    e.close()


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"lam": -1.0}, r"lam \(λ\) must be > 0"),
        ({"lam": 0.0}, r"lam \(λ\) must be > 0"),
        ({"rho": 0.0}, r"rho must be in \(0, 1\]"),
        ({"rho": 1.5}, r"rho must be in \(0, 1\]"),
        ({"theta": (0.6, 0.4), "ar_order": 3}, "theta has 2 coefficients but ar_order n_p = 3"),
        ({"theta": ()}, "theta must be a non-empty list"),
        ({"eta": 0.0}, r"eta must be in \(0, 2\)"),
        ({"mu": -0.1}, "mu must be > 0"),
        ({"delta": 2.0}, r"delta \(δ\) must be in \(0, 1\]"),
        ({"prediction_horizon": 0}, "prediction_horizon N must be an integer >= 1"),
        ({"variant": "fast"}, r"variant must be one of \('paper', 'lead'\)"),
        ({"control_law": "exact"}, "control_law must be 'simplified'"),
        ({"lead": 0}, r"lead must be an integer number of steps in \[1, 499\]"),
        ({"psi_init": -0.1}, "psi_init must be > 0"),
        ({"psi_init": [0.1, 0.2]}, r"psi_init must be one number or 1 \(one per joint\)"),
        ({"theta_bound": 0.0}, r"theta_bound \(M\) must be > 0"),
        ({"reset_threshold": 0.0}, "reset_threshold must be > 0"),
        ({"q_cutoff": 600.0}, "below the Nyquist frequency 500.0 Hz"),
        ({"bandwidth": -1.0}, "bandwidth must be a positive rad/s value"),
        ({"inertia": "guess"}, "inertia must be 'identify' or a joint inertia in kg·m²"),
        ({"inertia": 0.0}, r"inertia must be one finite number > 0 or 1 of them"),
        ({"inertia_prior": -1.0}, r"inertia_prior must be one finite number > 0"),
    ],
)
def test_bad_mfipc_configuration_fails_at_construction(
    env: Any, kwargs: dict[str, Any], match: str
) -> None:
    with pytest.raises(InvalidAgentConfigError, match=match):
        MFIPCAgent(env, **kwargs)


def test_config_error_is_a_value_error(env: Any) -> None:
    with pytest.raises(ValueError):
        MFIPCAgent(env, rho=2.0)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"learning_rate": 2.5}, r"learning_rate must be in \(0, 2\)"),
        ({"gain_p": -1.0}, "gain_p must be one finite number >= 0"),
        ({"gain_d": [1.0, 2.0]}, r"or 1 of them \(one per joint\)"),
        ({"q_cutoff": "fast"}, "q_cutoff must be a frequency in Hz, 'auto' or None"),
    ],
)
def test_bad_ilc_configuration(env: Any, kwargs: dict[str, Any], match: str) -> None:
    with pytest.raises(InvalidAgentConfigError, match=match):
        ILCAgent(env, **kwargs)


def test_bad_pd_and_filter_configuration(env: Any) -> None:
    with pytest.raises(InvalidAgentConfigError, match="kp must be one finite number"):
        PDAgent(env, kp=-3.0)
    with pytest.raises(InvalidAgentConfigError, match="damping_ratio must be positive"):
        PDAgent(env, damping_ratio=0.0)
    with pytest.raises(InvalidAgentConfigError, match="order must be a positive integer"):
        ZeroPhaseLowPass(1.0, 1e-3, order=0)
    with pytest.raises(InvalidAgentConfigError, match="policy must be callable"):
        CallableAgent(3.0)  # type: ignore[arg-type]


def test_table_one_defaults_and_derived_choices(env: Any) -> None:
    paper = MFIPCAgent(env, variant="paper")
    assert (paper.N, paper.n_p, paper.eta, paper.rho, paper.mu) == (3, 3, 0.65, 0.7, 0.1)
    np.testing.assert_array_equal(paper.theta_init, [0.6, 0.4, 0.4])
    assert paper.lead == 1
    np.testing.assert_allclose([paper.psi_init, paper.lam, paper.delta], [[0.1], [0.01], [0.01]])
    assert paper.q_filter is None and not paper.use_feedback
    lead = MFIPCAgent(env)
    # Before any data: gains from the 1 kg·m² prior (J ω_n²), Ψ̂_1 = 1/kp.
    assert float(lead.pd.kp[0]) == pytest.approx(144.0)
    np.testing.assert_allclose(lead.psi_init, [1.0 / 144.0])
    assert lead.lead == 167 and lead.use_feedback
    assert lead.q_filter is not None and lead.q_filter.cutoff_hz == pytest.approx(3.55, abs=0.05)
    run_iteration(env, lead, seed=0)
    kp = float(lead.pd.kp[0])
    # identified J ≈ 0.627 kg·m² (within 10 %: this iteration is only 0.5 s long)
    assert kp == pytest.approx(0.627 * 144.0, rel=0.1)
    np.testing.assert_allclose(lead.psi_init, [1.0 / kp])
    np.testing.assert_allclose(lead.lam, [1.0 / kp**2])
    assert lead.q_filter.cutoff_hz == pytest.approx(3.55, abs=0.05)  # J cancels in the band


def test_every_agent_follows_the_protocol(env: Any) -> None:
    agents = [
        PDAgent(env),
        ILCAgent(env),
        MFIPCAgent(env),
        MFIPCAgent(env, variant="paper"),
        CallableAgent(lambda obs, k: np.zeros(1)),
    ]
    for agent in agents:
        assert isinstance(agent, Agent)
        m, asked = run_recording_actions(env, agent, seed=0)
        # What the agent asks for, not the env's record (the env clips into the box anyway).
        assert np.abs(asked).max() <= 0.7 + 1e-12
        assert set(m) >= {"rmse", "rmse_outside_conflict", "violation_count"}


@pytest.mark.parametrize(
    "make_agent",
    [
        pytest.param(PDAgent, id="pd"),
        pytest.param(ILCAgent, id="ilc"),
        pytest.param(MFIPCAgent, id="mfipc-lead"),
        pytest.param(lambda e: MFIPCAgent(e, variant="paper"), id="mfipc-paper"),
    ],
)
def test_agents_clip_their_own_torque_into_the_box(make_agent: Any) -> None:
    # y_d = 0.2 sin(4πt) needs ~20 N·m: every agent asks for the limit, so "inside the box" is
    # the agent's own clipping (its output before the env), not the env's.
    env = gym.make(
        "PandaILC-v0", duration=0.5, reference=lambda t: 0.2 * np.sin(4 * np.pi * t),
        no_upper_bound=True, no_lower_bound=True,
    )  # fmt: skip
    agent = make_agent(env)
    peak = 0.0
    for i in range(3):  # the paper variant (feedforward only) reaches the limit in iteration 2
        _, asked = run_recording_actions(env, agent, seed=0 if i == 0 else None)
        peak = max(peak, float(np.abs(asked).max()))
    assert peak == pytest.approx(0.7, abs=1e-12)
    env.close()


def test_callable_agent_calls_hooks(env: Any) -> None:
    seen: list[str] = []
    agent = CallableAgent(
        lambda obs, k: [0.01],
        on_start=lambda e: seen.append("start"),
        on_end=lambda e, m: seen.append(f"end {m['max_abs_torque']:.2f}"),
    )
    run_iteration(env, agent, seed=0)
    assert seen == ["start", "end 0.01"]


def test_act_is_a_lookup_of_the_planned_iteration(env: Any) -> None:
    agent = MFIPCAgent(env, variant="paper")
    run_iteration(env, agent, seed=0)
    obs, _ = env.reset()
    agent.start_iteration(env)
    for k in (0, 10, 499):
        np.testing.assert_array_equal(agent.act(obs, k), agent.plan[k])
    assert np.abs(agent.plan).max() > 0  # it learned from iteration 0


def test_an_abandoned_iteration_is_not_learned_twice(env: Any) -> None:
    agent = MFIPCAgent(env)
    run_iteration(env, agent, seed=0)
    run_iteration(env, agent)
    plan = agent.plan.copy()
    obs, _ = env.reset()  # start iteration 2 ...
    agent.start_iteration(env)
    for k in range(5):  # ... and abandon it
        obs, *_ = env.step(agent.act(obs, k))
    run_iteration(env, agent)  # iteration 2 again
    assert agent.update_count == 2
    assert not np.array_equal(agent.plan, plan)  # planned from iteration 1's record once


def test_safe_target_is_the_reference_clipped_into_the_bounds() -> None:
    env = gym.make("PandaILC-v0", duration=1.0, reference=lambda t: 0.2 * np.sin(np.pi * t) ** 2,
                   upper_bound=0.1, lower_bound=-0.05)  # fmt: skip
    ref = np.asarray(env.unwrapped.task.reference)
    safe = MFIPCAgent(env, target="safe")
    np.testing.assert_array_equal(safe.target_output, np.clip(ref, -0.05, 0.1))
    np.testing.assert_array_equal(MFIPCAgent(env).target_output, ref)
    assert ILCAgent(env, target="safe").pd.reference.max() == pytest.approx(0.1)
    with pytest.raises(InvalidAgentConfigError, match=r"target must be one of \('desired'"):
        PDAgent(env, target="bound")


@pytest.mark.parametrize(
    "build",
    [
        MFIPCAgent,
        lambda env: MFIPCAgent(env, variant="paper"),
        ILCAgent,
        PDAgent,
        lambda env: ResidualLaw("residual_pd").start(env),
    ],
    ids=["mfipc", "mfipc-paper", "ilc", "pd", "residual-pd"],
)
def test_iteration_agents_reject_a_vector_env_with_their_own_error(build: Any) -> None:
    envs = gym.make_vec("PandaILC-v0", num_envs=2, vectorization_mode="sync", duration=0.05)
    try:
        with pytest.raises(UnsupportedEnvError, match="do not support vector envs") as exc:
            build(envs)
        assert "SyncVectorEnv" in str(exc.value)
        assert isinstance(exc.value, AgentError)
    finally:
        envs.close()
