"""Inertia identification: exact on a known plant, rejected without excitation, close to the
Panda's true inertia, and no agent ever reads the simulator's model."""

from __future__ import annotations

import ast
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from conftest import run_recording_actions
from hypothesis import given, settings
from hypothesis import strategies as st

import agents
from agents import ILCAgent, MFIPCAgent, PDAgent, run_iteration
from agents.identification import InertiaSource, identify_joint_dynamics
from panda_ilc_env import PandaILCEnv
from scripts.bench_mfipc import true_inertia

DT = 1e-3


def _simulate(J: float, b: float, c: float, u: np.ndarray) -> np.ndarray:
    """``J v̇ = u - b v - c sgn(v)`` by explicit Euler; returns v, shape ``(T + 1,)``."""
    v = np.zeros(u.size + 1)
    for k in range(u.size):
        v[k + 1] = v[k] + DT * (u[k] - b * v[k] - c * np.sign(v[k])) / J
    return v


def _torque(T: int = 4000) -> np.ndarray:
    t = np.arange(T) * DT
    return 0.3 * np.sin(2 * np.pi * 0.7 * t) + 0.1 * np.sin(2 * np.pi * 3.1 * t)


@settings(max_examples=25, deadline=None)
@given(
    J=st.floats(0.05, 3.0),
    b=st.floats(0.0, 0.5),
    c=st.floats(0.0, 0.05),
)
def test_recovers_inertia_damping_and_friction_of_a_known_plant(
    J: float, b: float, c: float
) -> None:
    u = _torque()
    v = _simulate(J, b, c, u)
    est = identify_joint_dynamics(v[:, None], u[:, None], DT, np.array([1.0]))
    assert est.accepted[0], est.reasons
    # Windows average the model over 50 ms, so the sign switches are smeared slightly.
    assert est.inertia[0] == pytest.approx(J, rel=0.02)
    assert est.damping[0] == pytest.approx(b, abs=0.02 * J + 0.01)
    assert est.friction[0] == pytest.approx(c, abs=0.01 * J + 0.005)


def test_windows_remove_the_bias_of_noisy_closed_loop_velocities() -> None:
    # Closed loop: the torque feeds back the *measured* (noisy) velocity, the situation of the
    # agents' iteration 0; sample-by-sample differencing (window = dt) is then badly biased.
    rng = np.random.default_rng(0)
    J, T = 0.63, 10_000
    t = np.arange(T + 1) * DT
    ref_v = 0.05 * np.sin(2 * np.pi * 0.2 * t)
    v, v_meas, u = np.zeros(T + 1), np.zeros(T + 1), np.zeros(T)
    for k in range(T):
        v_meas[k] = v[k] + rng.normal(0.0, 1e-3)
        u[k] = 24.0 * (ref_v[k] - v_meas[k]) + J * 0.05 * 2 * np.pi * 0.2 * np.cos(
            2 * np.pi * 0.2 * t[k]
        )
        v[k + 1] = v[k] + DT * (u[k] - 0.1 * v[k]) / J
    v_meas[T] = v[T] + rng.normal(0.0, 1e-3)
    fallback = np.array([1.0])
    windowed = identify_joint_dynamics(v_meas[:, None], u[:, None], DT, fallback)
    per_sample = identify_joint_dynamics(v_meas[:, None], u[:, None], DT, fallback, window=DT)
    assert windowed.estimate[0] == pytest.approx(J, rel=0.05)
    assert abs(per_sample.estimate[0] - J) > 0.2 * J


def test_no_excitation_keeps_the_fallback_and_says_why() -> None:
    u = np.zeros((3000, 1))
    est = identify_joint_dynamics(np.zeros((3001, 1)), u, DT, np.array([0.8]))
    assert not est.accepted[0] and est.inertia[0] == 0.8
    assert "no excitation" in est.reasons[0]
    short = identify_joint_dynamics(np.zeros((101, 1)), np.zeros((100, 1)), DT, np.array([0.8]))
    assert "windows" in short.reasons[0] and short.inertia[0] == 0.8


def test_inertia_source_prior_then_estimate_then_prior_again() -> None:
    src = InertiaSource("identify", 1.0, 1)
    assert src.pending and src.current[0] == 1.0
    u = _torque()[:, None]
    rec = type("Rec", (), {"input": u, "velocity": _simulate(0.4, 0.1, 0.0, u[:, 0])[:, None]})
    assert src.update(rec, DT) and src.current[0] == pytest.approx(0.4, rel=0.01)
    assert not src.update(rec, DT)  # once per trial
    assert src.reset()[0] == 1.0 and src.pending
    known = InertiaSource([0.5, 0.7], 1.0, 2)
    assert not known.pending and not known.update(rec, DT)
    np.testing.assert_array_equal(known.current, [0.5, 0.7])


# ------------------------------------------------------------------ the Panda
@pytest.mark.parametrize("env_kw", [{}, {"measurement_noise": 1e-4}], ids=["clean", "noisy"])
def test_identified_inertia_of_joint_1_is_close_to_the_truth(env_kw: dict[str, Any]) -> None:
    env = gym.make("PandaILC-v0", scenario="paper", duration=4.0, **env_kw)
    agent = MFIPCAgent(env)
    run_iteration(env, agent, seed=0)
    est = agent.identification
    assert est is not None and est.accepted[0], est
    assert est.inertia[0] == pytest.approx(true_inertia(env)[0], rel=0.05)  # 0.627 kg·m²
    assert est.damping[0] == pytest.approx(0.1, abs=0.03)  # the model's joint damping
    assert est.friction[0] == pytest.approx(0.05, abs=0.01)  # its frictionloss
    np.testing.assert_allclose(agent.pd.kp, est.inertia * 144.0)


class _ModelHiddenFromAgents(PandaILCEnv):
    """PandaILCEnv whose ``model``/``data`` raise when code in the ``agents`` package reads them."""

    @staticmethod
    def _guard(name: str) -> None:
        caller = sys._getframe(2).f_globals.get("__name__", "")
        if caller == "agents" or caller.startswith("agents."):
            raise AttributeError(f"{caller} read env.{name}: agents must be model-free")

    @property  # type: ignore[override]
    def model(self) -> Any:
        self._guard("model")
        return self.__dict__["_hidden_model"]

    @model.setter
    def model(self, value: Any) -> None:
        self.__dict__["_hidden_model"] = value

    @property  # type: ignore[override]
    def data(self) -> Any:
        self._guard("data")
        return self.__dict__["_hidden_data"]

    @data.setter
    def data(self, value: Any) -> None:
        self.__dict__["_hidden_data"] = value


def test_the_guard_catches_a_read_from_the_agents_package() -> None:
    env = _ModelHiddenFromAgents(scenario="paper", duration=0.5)
    assert env.model.nv == 7  # from a test: allowed
    sneaky = compile("def peek(env):\n    return env.unwrapped.model\n", "agents/x.py", "exec")
    namespace: dict[str, Any] = {"__name__": "agents.sneaky"}
    exec(sneaky, namespace)
    with pytest.raises(AttributeError, match="agents must be model-free"):
        namespace["peek"](env)


@pytest.mark.parametrize(
    "make_agent",
    [
        pytest.param(lambda env: PDAgent(env), id="pd"),
        pytest.param(lambda env: ILCAgent(env), id="ilc"),
        pytest.param(lambda env: MFIPCAgent(env), id="mfipc-lead"),
        pytest.param(lambda env: MFIPCAgent(env, variant="paper"), id="mfipc-paper"),
    ],
)
def test_agents_never_read_the_simulator_model(make_agent: Any) -> None:
    env = _ModelHiddenFromAgents(scenario="multi_joint", duration=1.0)
    agent = make_agent(env)
    for i in range(3):  # iteration 0 on the prior, identification, learning
        _, asked = run_recording_actions(env, agent, seed=0 if i == 0 else None)
        assert np.abs(asked).max() <= 0.7 + 1e-12  # the agent's own output, before the env


def test_no_agent_module_imports_mujoco() -> None:
    for path in Path(agents.__file__).parent.glob("*.py"):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                names = [node.module or ""]
            assert not any(n.split(".")[0] == "mujoco" for n in names), path


def test_known_inertia_skips_identification_and_a_new_trial_returns_to_the_prior() -> None:
    env = gym.make("PandaILC-v0", scenario="paper", duration=1.0)
    known = ILCAgent(env, inertia=0.5)
    run_iteration(env, known, seed=0)
    run_iteration(env, known)
    assert known.identification is None and known.pd.kp[0] == pytest.approx(0.5 * 144.0)
    agent = ILCAgent(env, inertia_prior=2.0)
    run_iteration(env, agent, seed=0)
    assert agent.identification is not None and agent.pd.kp[0] != pytest.approx(2.0 * 144.0)
    assert agent.gain_p[0] == pytest.approx(0.5 * agent.pd.kp[0])
    env.reset(seed=1)  # a new trial: back to the prior until its iteration 0 ends
    agent.start_iteration(env)
    assert agent.pd.kp[0] == pytest.approx(2.0 * 144.0) and agent.identification is None
