"""The numpy forward pass of SB3 policies (agents.numpy_policy) against ``model.predict(...,
deterministic=True)``: every shipped checkpoint (PPO, SAC, TD3), on observations the agent
really feeds it (featured and normalised, from whole iterations) and on wide random ones that
push the actions into the clip and the squash; whole iterations of SB3Agent with either forward;
what is not covered falls back to ``predict`` and says why."""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("stable_baselines3", reason="SB3 agents need the optional extra [rl]")

import gymnasium as gym

import panda_ilc_env
from agents import SB3Agent, run_iteration
from agents.numpy_policy import numpy_policy
from agents.sb3 import CheckpointError

CHECKPOINTS = sorted(
    p.parent for p in (Path(__file__).parents[1] / "checkpoints").glob("*/config.json")
)
RTOL, ATOL = 1e-5, 1e-5
"""float32 rounding: the matrix products sum in another order than torch's (the normalised
action is in [-1, 1]: 1e-5 of its range; a pre-activation of terms of order 1 that cancel to
1e-3 keeps an absolute rounding error of a few 1e-6)."""


def _observations(agent: SB3Agent, n: int) -> np.ndarray:
    """``n`` inputs of the policy as the agent forms them on the paper task (features,
    normalisation), from one iteration of the agent itself."""
    seen: list[np.ndarray] = []
    policy = agent.policy

    def spy(x: Any) -> Any:
        seen.append(np.array(x, copy=True))
        return policy(x)

    agent.policy = spy
    scenario = agent.config.scenario
    env = gym.make(panda_ilc_env.ENV_ID, scenario=scenario, duration=n * agent.repeat / 1000)
    run_iteration(env, agent, seed=0)
    env.close()
    agent.policy = policy
    return np.stack(seen)


@pytest.mark.skipif(not CHECKPOINTS, reason="no committed checkpoints under checkpoints/")
@pytest.mark.parametrize("path", CHECKPOINTS, ids=lambda p: p.name)
def test_numpy_forward_equals_predict_on_every_shipped_checkpoint(path: Path) -> None:
    agent = SB3Agent.load(path)
    assert agent.forward == "numpy", agent.forward_reason
    fast = agent.policy
    model = agent.model
    real = _observations(agent, 200)
    rng = np.random.default_rng(0)
    wide = rng.normal(0.0, 4.0, (300, real.shape[1]))  # far outside: clip / squash at work
    for x in np.concatenate([real, wide]):
        want, _ = model.predict(x, deterministic=True)
        got = fast(x)
        assert got.dtype == want.dtype and got.shape == want.shape
        np.testing.assert_allclose(got, want, rtol=RTOL, atol=ATOL)
    # the wide inputs reach the box's edges, where SB3 clips (PPO) or squashes (SAC, TD3)
    edge = np.array([np.abs(fast(x)).max() for x in wide])
    assert edge.max() > 0.99


@pytest.mark.skipif(not CHECKPOINTS, reason="no committed checkpoints under checkpoints/")
@pytest.mark.parametrize("name", ["ppo_dhicbf", "sac_raw", "td3_raw"])
def test_a_whole_iteration_is_the_same_with_either_forward(name: str) -> None:
    path = Path(__file__).parents[1] / "checkpoints" / name
    if not path.is_dir():
        pytest.skip(f"{name} is not shipped")
    metrics = {}
    torques = {}
    for forward in ("numpy", "predict"):
        agent = SB3Agent.load(path, forward=forward)
        assert agent.forward == forward
        env = gym.make(panda_ilc_env.ENV_ID, duration=2.0)
        metrics[forward] = run_iteration(env, agent, seed=0)
        torques[forward] = env.unwrapped.memory.last().input.copy()
        env.close()
    np.testing.assert_allclose(torques["numpy"], torques["predict"], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(metrics["numpy"]["rmse"], metrics["predict"]["rmse"], rtol=1e-4)


def test_what_is_not_covered_falls_back_to_predict_and_says_why() -> None:
    from stable_baselines3 import PPO, SAC

    env = gym.make("Pendulum-v1")
    sde = SAC("MlpPolicy", env, use_sde=True, device="cpu")
    fast, why = numpy_policy(sde)
    assert fast is None and "gSDE" in why
    gelu = PPO(
        "MlpPolicy", env, device="cpu", policy_kwargs={"activation_fn": __import__("torch").nn.GELU}
    )
    fast, why = numpy_policy(gelu)
    assert fast is None and "GELU" in why
    ppo = PPO("MlpPolicy", env, device="cpu")
    fast, why = numpy_policy(ppo, deterministic=False)
    assert fast is None and "stochastic" in why
    fast, _ = numpy_policy(ppo)
    assert fast is not None
    x = env.observation_space.sample()
    np.testing.assert_allclose(fast(x), ppo.predict(x, deterministic=True)[0], rtol=RTOL, atol=ATOL)
    env.close()


def test_the_numpy_pass_follows_in_place_training_and_pickles() -> None:
    import torch
    from stable_baselines3 import TD3

    env = gym.make("Pendulum-v1")
    model = TD3("MlpPolicy", env, device="cpu")
    fast, _ = numpy_policy(model)
    assert fast is not None
    x = env.observation_space.sample()
    with torch.no_grad():  # as an optimiser step does: in place
        for p in model.policy.actor.parameters():
            p.add_(0.05)
    np.testing.assert_allclose(
        fast(x), model.predict(x, deterministic=True)[0], rtol=RTOL, atol=ATOL
    )
    again = pickle.loads(pickle.dumps(fast))
    np.testing.assert_array_equal(again(x), fast(x))
    env.close()


@pytest.mark.skipif(not CHECKPOINTS, reason="no committed checkpoints under checkpoints/")
def test_forward_numpy_where_it_is_not_covered_is_an_error_and_bad_names_list_the_choices() -> None:
    with pytest.raises(CheckpointError, match="valid: auto, numpy, predict"):
        SB3Agent.load(CHECKPOINTS[0], forward="torch")  # type: ignore[arg-type]
    with pytest.raises(CheckpointError, match="stochastic"):
        SB3Agent.load(CHECKPOINTS[0], forward="numpy", deterministic=False)
    agent = SB3Agent.load(CHECKPOINTS[0], deterministic=False)
    assert agent.forward == "predict" and "stochastic" in agent.forward_reason
