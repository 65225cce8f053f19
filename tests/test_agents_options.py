"""The shared iterative-agent options (agents.options), the estimator-frozen MFIPC ablation and
PDFeedback's public observation layout."""

from __future__ import annotations

import dataclasses
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import panda_ilc_env  # noqa: F401  (registers PandaILC-v0)
from agents import ILCAgent, InvalidAgentConfigError, MFIPCAgent, PDAgent, run_iteration
from agents.options import IterativeOptions, PDOptions


@pytest.fixture(scope="module")
def env() -> Any:
    e = gym.make("PandaILC-v0")
    yield e
    e.close()


def test_options_are_frozen_and_normalise_sequences() -> None:
    opts = IterativeOptions(inertia=[0.5], target_fraction=[0.4, 0.8])
    assert opts.inertia == (0.5,) and opts.target_fraction == (0.4, 0.8)
    with pytest.raises(dataclasses.FrozenInstanceError):
        opts.bandwidth = 3.0  # type: ignore[misc]
    assert hash(opts) == hash(IterativeOptions(inertia=(0.5,), target_fraction=(0.4, 0.8)))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"target": "bound"}, r"target must be one of \('desired', 'safe', 'feasible'\)"),
        ({"inertial_feedforward": "always"}, r"one of \('auto', 'exit'\)"),
        ({"inertial_feedforward": "exit"}, "needs target='feasible'"),
        ({"q_cutoff": "fast"}, "q_cutoff must be a frequency in Hz, 'auto' or None"),
        ({"bandwidth": 0.0}, "bandwidth must be a positive rad/s value"),
        ({"damping_ratio": -1.0}, "damping_ratio must be positive"),
        ({"feedforward_cutoff": -5.0}, "feedforward_cutoff must be a positive Hz value or None"),
        ({"lead": 2.5}, "lead must be an integer number of steps or None"),
        ({"feedback": "yes"}, "feedback must be True, False or None"),
        ({"inertia": "guess"}, "inertia must be 'identify' or a joint inertia"),
        ({"target_fraction": 1.5}, r"target_fraction must be a fraction in \(0, 1\]"),
    ],
)
def test_options_validate_their_choices(kwargs: dict[str, Any], match: str) -> None:
    with pytest.raises(InvalidAgentConfigError, match=match):
        IterativeOptions(**kwargs)


def test_pd_options_reject_iterative_fields_and_unknown_keywords(env: Any) -> None:
    with pytest.raises(TypeError, match=r"unexpected keyword argument\(s\) \['lead'\]"):
        PDAgent(env, lead=3)
    with pytest.raises(TypeError, match="its options are"):
        MFIPCAgent(env, bandwith=12.0)


def test_keywords_and_options_object_build_the_same_agent(env: Any) -> None:
    by_kw = MFIPCAgent(env, "lead", bandwidth=15.0, target="safe", q_cutoff=3.0)
    opts = IterativeOptions(bandwidth=15.0, target="safe", q_cutoff=3.0)
    by_obj = MFIPCAgent(env, "lead", options=opts)
    assert by_kw.options == by_obj.options
    np.testing.assert_array_equal(by_kw.pd.kp, by_obj.pd.kp)
    assert by_kw.q_filter is not None and by_kw.q_filter.cutoff_hz == 3.0
    # Keywords override the object's fields.
    mixed = ILCAgent(env, options=opts, bandwidth=10.0)
    assert mixed.options.bandwidth == 10.0 and mixed.options.target == "safe"


def test_variant_defaults_are_resolved_into_the_agents_options(env: Any) -> None:
    paper = MFIPCAgent(env, "paper")
    assert paper.options.lead == 1 and paper.options.feedback is False
    assert paper.options.q_cutoff is None and paper.q_filter is None
    lead = MFIPCAgent(env)
    assert lead.options.feedback is True and lead.use_feedback
    assert lead.options.lead is None and lead.lead == 167  # 2ζ/ω_n = 1/6 s at dt = 1 ms


def test_pd_agent_takes_the_loop_options(env: Any) -> None:
    a = PDAgent(env, options=PDOptions(bandwidth=10.0, inertia=0.5))
    b = PDAgent(env, bandwidth=10.0, inertia=0.5)
    np.testing.assert_array_equal(a.kp, [0.5 * 10.0**2])
    np.testing.assert_array_equal(a.kd, b.kd)
    # An IterativeOptions is a PDOptions: its loop fields are used, the rest dropped.
    c = PDAgent(env, options=IterativeOptions(bandwidth=10.0, inertia=0.5, lead=5))
    np.testing.assert_array_equal(c.kp, a.kp)


def test_pd_feedback_exposes_the_observation_layout(env: Any) -> None:
    agent = MFIPCAgent(env)
    lay = env.unwrapped.observation_layout
    assert agent.pd.q_slice == lay["q"] and agent.pd.qd_slice == lay["qd"]
    obs, _ = env.reset(seed=0)
    np.testing.assert_array_equal(obs[agent.pd.q_slice], obs[lay["q"]])


# ------------------------------------------------------------------ estimator ablation


def test_estimator_choice_is_validated(env: Any) -> None:
    with pytest.raises(
        InvalidAgentConfigError, match=r"estimator must be one of \('adaptive', 'frozen'\)"
    ):
        MFIPCAgent(env, estimator="off")  # type: ignore[arg-type]


def _psi_after(agent: MFIPCAgent, e: Any, iterations: int) -> list[np.ndarray]:
    seen = []
    for i in range(iterations):
        run_iteration(e, agent, seed=0 if i == 0 else None)
        seen.append(agent.psi_history[0].copy())
    return seen


def test_frozen_estimator_keeps_psi_at_its_initial_value(env: Any) -> None:
    # A known inertia: Ψ̂_1 = 1/kp is fixed for the whole trial (no identification).
    agent = MFIPCAgent(env, estimator="frozen", inertia=0.5)
    psi1 = agent.psi_init.copy()
    np.testing.assert_array_equal(psi1, 1.0 / (0.5 * 12.0**2))
    seen = _psi_after(agent, env, 5)
    assert agent.update_count == 4
    for psi in seen:
        np.testing.assert_array_equal(psi, np.broadcast_to(psi1, psi.shape))
    np.testing.assert_array_equal(agent.psi_history, np.broadcast_to(psi1, agent.psi_history.shape))
    assert agent.reset_fraction == 0.0


def test_frozen_estimator_with_identification_freezes_the_identified_psi(env: Any) -> None:
    agent = MFIPCAgent(env, estimator="frozen")
    seen = _psi_after(agent, env, 4)
    psi1 = agent.psi_init  # re-derived from the inertia identified after iteration 0
    for psi in seen[1:]:
        np.testing.assert_array_equal(psi, np.broadcast_to(psi1, psi.shape))


def test_adaptive_estimator_moves_psi_where_frozen_does_not(env: Any) -> None:
    adaptive = MFIPCAgent(env, estimator="adaptive", inertia=0.5)
    last = _psi_after(adaptive, env, 4)[-1]
    assert not np.array_equal(last, np.broadcast_to(adaptive.psi_init, last.shape))
