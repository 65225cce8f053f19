"""RL formulations (full torque, residual on PD, iteration residual), the log-error reward and
the task distribution: short training runs, reload, and training chain == 1 kHz agent."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from conftest import run_recording_actions
from hypothesis import given, settings
from hypothesis import strategies as st

import panda_ilc_env  # noqa: F401  (registers PandaILC-v0)
from agents import PDAgent, run_iteration
from agents.errors import InvalidAgentConfigError
from agents.residual import ResidualAction, ResidualLaw
from agents.sb3 import CheckpointError, RLEnvConfig, SB3Agent, make_rl_env
from panda_ilc_env import PandaILCEnv
from panda_ilc_env.errors import InvalidOptionError, InvalidTaskError
from panda_ilc_env.wrappers import TaskSampler, TrackingReward, random_task
from scripts.train_rl import build_parser, train

_TINY = ["--duration", "0.5", "--repeat", "10", "--no-progress", "--seed", "3"]
_CACHE: dict[str, tuple[Path, Any, dict]] = {}


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory):
    """One tiny SAC run per formulation (log-error reward, mixed tasks, 2 iterations each)."""

    def get(form: str) -> tuple[Path, Any, dict]:
        if form not in _CACHE:
            out = tmp_path_factory.mktemp(f"f_{form}") / form
            argv = ["--algo", "sac", "--timesteps", "300", "--learning-starts", "100"]
            argv += ["--formulation", form, "--reward", "log_error", "--tasks", "mixed"]
            argv += ["--iterations-per-task", "2", "--out", str(out), *_TINY]
            if form == "residual_pd":
                argv.append("--no-memory-features")
            model, config = train(build_parser().parse_args(argv), argv)
            _CACHE[form] = (out, model, config)
        return _CACHE[form]

    return get


FORMS = ["torque", "residual_pd", "iteration_residual"]


@pytest.mark.parametrize("form", FORMS)
def test_short_training_saves_reloads_and_predicts_identically(trained, form: str) -> None:
    out, model, _ = trained(form)
    saved = json.loads((out / "config.json").read_text())
    assert saved["env"]["formulation"] == form and saved["env"]["tasks"] == "mixed"
    assert saved["training_decisions"] >= 300
    # 300 decisions of 10 plant steps on 0.5 s iterations: 6 finished iterations
    assert saved["training_iterations"] == 300 * 10 // 500
    expected = {"torque": 0.7, "residual_pd": 0.1, "iteration_residual": 1.0}[form]
    assert saved["action_high"] == pytest.approx([expected], rel=1e-6)
    agent = SB3Agent.load(out)
    assert (agent.law is None) == (form == "torque")
    x = np.random.default_rng(0).normal(size=(32, *model.observation_space.shape))
    x = x.astype(np.float32)
    np.testing.assert_array_equal(
        model.predict(x, deterministic=True)[0], agent.model.predict(x, deterministic=True)[0]
    )


def _replay_chain(agent: SB3Agent, seed: int, iterations: int, filt: str = "none") -> list:
    """Inputs of the training chain (on the fixed evaluation task) in evaluation mode, the
    network run by the agent's own forward pass."""
    cfg = dataclasses.replace(agent.config, tasks="fixed", filter=filt)
    env = make_rl_env(cfg)
    inputs = []
    for i in range(iterations):
        obs, _ = env.reset(seed=seed) if i == 0 else env.reset()
        while True:
            a = agent.policy(agent.normalizer.normalize_obs(obs))
            obs, _, te, tr, _ = env.step(a)
            if te or tr:
                break
        inputs.append(env.unwrapped.memory.last().input.copy())
    return inputs


@pytest.mark.parametrize("form", FORMS)
def test_agent_on_1khz_env_equals_training_chain(trained, form: str) -> None:
    agent = SB3Agent.load(trained(form)[0])
    chain = _replay_chain(agent, seed=5, iterations=3)
    env = gym.make("PandaILC-v0", duration=0.5)
    for i in range(3):
        run_iteration(env, agent, seed=5 if i == 0 else None)
        np.testing.assert_array_equal(env.unwrapped.memory.last().input, chain[i])
    assert agent.decisions == 50


def test_policy_without_memory_features_acts_the_same_every_iteration(trained) -> None:
    agent = SB3Agent.load(trained("residual_pd")[0])
    assert not agent.config.memory_features
    env = gym.make("PandaILC-v0", duration=0.5)
    inputs = []
    for i in range(3):
        run_iteration(env, agent, seed=1 if i == 0 else None)
        inputs.append(env.unwrapped.memory.last().input.copy())
    np.testing.assert_array_equal(inputs[0], inputs[2])
    # with memory features, the same kind of policy does change across iterations
    mem = SB3Agent.load(trained("iteration_residual")[0])
    run_iteration(env, mem, seed=1)
    u0 = env.unwrapped.memory.last().input.copy()
    run_iteration(env, mem)
    assert not np.array_equal(u0, env.unwrapped.memory.last().input)


def test_residual_agent_behind_filter_equals_training_chain(trained) -> None:
    from agents.sb3 import wrap_filter

    agent = SB3Agent.load(trained("residual_pd")[0])
    chain = _replay_chain(agent, seed=2, iterations=2, filt="dhi-cbf")
    env = wrap_filter(gym.make("PandaILC-v0", duration=0.5), "dhi-cbf", {})
    for i in range(2):
        run_iteration(env, agent, seed=2 if i == 0 else None)
        np.testing.assert_array_equal(env.unwrapped.memory.last().input, chain[i])


def _zero_chain(form: str, duration: float = 0.5) -> gym.Env:
    """The residual law alone (action 0) at the plant rate."""
    return ResidualAction(PandaILCEnv("paper", duration=duration), ResidualLaw(form))


def test_residual_pd_with_zero_residual_is_the_pd_tracker() -> None:
    env = _zero_chain("residual_pd")
    env.reset(seed=0)
    while not env.step(np.zeros(1))[3]:
        pass
    u_law = env.unwrapped.memory.last().input.copy()
    ref = gym.make("PandaILC-v0", duration=0.5)
    run_iteration(ref, PDAgent(ref, inertia=1.0), seed=0)  # the same fixed-inertia gains
    np.testing.assert_array_equal(u_law, ref.unwrapped.memory.last().input)
    assert np.abs(u_law).max() > 0.01  # the PD did act


def test_iteration_residual_adds_previous_torque_and_scaled_previous_error() -> None:
    env = _zero_chain("iteration_residual")
    law: ResidualLaw = env.law
    env.reset(seed=0)
    while not env.step(np.array([0.5]))[3]:  # iteration 0: no previous iteration, PD only
        pass
    prev = env.unwrapped.memory.last()
    ref_env = gym.make("PandaILC-v0", duration=0.5)
    run_iteration(ref_env, PDAgent(ref_env, inertia=1.0), seed=0)
    np.testing.assert_array_equal(prev.input, ref_env.unwrapped.memory.last().input)
    env.reset()  # iteration 1 with a constant a = 0.5
    pd1 = []
    k = 0
    while True:
        pd1.append(law.pd(env._obs, k)[0])  # the PD part (checked against PDAgent above)
        k += 1
        if env.step(np.array([0.5]))[3]:
            break
    u1 = env.unwrapped.memory.last().input[:, 0]
    T = u1.size
    lead = env.unwrapped.preview_steps[-1]
    ahead = np.minimum(np.arange(T) + lead, T)  # previews past T repeat the last sample
    e0 = (env.unwrapped.task.reference[:, 0] - prev.output[:, 0])[ahead]
    f32 = lambda x: np.asarray(x, np.float32).astype(np.float64)  # noqa: E731 (obs is float32)
    kp = law.pd.kp[0]
    expected = np.clip(f32(prev.input[:, 0]) + np.array(pd1) + 0.5 * kp * f32(e0), -0.7, 0.7)
    np.testing.assert_allclose(u1, expected, rtol=0, atol=1e-12)
    assert kp == pytest.approx(144.0)  # J = 1 kg·m², 12 rad/s
    assert np.abs(0.5 * kp * e0).max() > 1e-3  # the learned term is not negligible here


def test_log_error_reward_is_log_of_the_recorded_error() -> None:
    env = TrackingReward(PandaILCEnv("paper", duration=0.2), scale=1e-4)
    env.reset(seed=0)
    rewards, env_rewards = [], []
    while True:
        _, r, _, tr, info = env.step(np.array([0.2]))
        rewards.append(r)
        env_rewards.append(info["reward_env"])
        if tr:
            break
    rec = env.unwrapped.memory.last()
    e = env.unwrapped.task.reference[1:, 0] - rec.output[1:, 0]
    np.testing.assert_allclose(rewards, -np.log1p(e**2 / 1e-8), rtol=1e-9, atol=1e-12)
    effort = -0.01 * (0.2 / 0.7) ** 2
    np.testing.assert_allclose(env_rewards, -100.0 * e**2 + effort, rtol=1e-9, atol=1e-12)


def test_task_sampler_swaps_every_n_iterations_and_reseeds() -> None:
    draws: list[float] = []

    def make(rng: np.random.Generator) -> gym.Env:
        kw = random_task(rng, duration=0.05)
        draws.append(float(kw["reference"].coefficients[0]))
        return PandaILCEnv("paper", **kw)

    env = TaskSampler(make, iterations_per_task=2, seed=0)
    iterations, refs = [], []
    for i in range(6):
        env.reset(seed=7) if i == 0 else env.reset()
        iterations.append(env.unwrapped.iteration)
        refs.append(env.unwrapped.task.reference.copy())
        while not env.step(np.zeros(1))[3]:
            pass
    assert iterations == [0, 1, 0, 1, 0, 1]
    assert np.array_equal(refs[0], refs[1]) and not np.array_equal(refs[1], refs[2])
    first = draws[1:]
    draws.clear()
    env.reset(seed=7)
    assert draws[0] == first[0]  # a seeded reset repeats the draws


@given(st.integers(0, 10_000))
@settings(max_examples=25, deadline=None)
def test_random_tasks_start_at_rest_stay_smooth_and_meet_their_bounds(seed: int) -> None:
    kw = random_task(np.random.default_rng(seed))
    env = PandaILCEnv("paper", **kw)  # builds and validates the task (start inside, y_d(0)=0)
    t, y = env.task.time, env.task.reference[:, 0]
    v = np.gradient(y, t)
    assert np.abs(y).max() <= 0.5 + 1e-9 and np.abs(v).max() <= 0.3 + 1e-3
    assert np.abs(np.gradient(v, t)).max() <= 0.15 + 1e-3
    # A bound that is there is crossed by y_d (the conflict to learn), one that is not is not.
    assert bool((y > env.task.upper[:, 0]).any()) == (not kw["no_upper_bound"])
    assert bool((y < env.task.lower[:, 0]).any()) == (not kw["no_lower_bound"])
    assert env.task.conflict.any() == (not (kw["no_upper_bound"] and kw["no_lower_bound"]))


def test_bad_formulation_options_are_clear_errors() -> None:
    with pytest.raises(CheckpointError, match="formulation"):
        RLEnvConfig(formulation="velocity")
    with pytest.raises(CheckpointError, match="reward"):
        RLEnvConfig(reward="sparse")
    with pytest.raises(CheckpointError, match="tasks"):
        RLEnvConfig(tasks="all")
    with pytest.raises(CheckpointError, match="iterations_per_task"):
        RLEnvConfig(iterations_per_task=0)
    with pytest.raises(CheckpointError, match="residual_scale"):
        RLEnvConfig(residual_scale=-1.0)
    with pytest.raises(InvalidAgentConfigError, match="formulation"):
        ResidualLaw("torque")
    with pytest.raises(InvalidAgentConfigError, match="scale"):
        ResidualLaw("residual_pd", math.nan)
    with pytest.raises(InvalidAgentConfigError, match="start"):
        ResidualLaw("residual_pd")(np.zeros(30, np.float32), 0, np.zeros(1))
    with pytest.raises(InvalidAgentConfigError, match="reset"):
        _zero_chain("residual_pd").step(np.zeros(1))
    with pytest.raises(InvalidOptionError, match="scale"):
        TrackingReward(PandaILCEnv("paper", duration=0.1), scale=0.0)
    with pytest.raises(InvalidOptionError, match="tracking_weight"):
        TrackingReward(PandaILCEnv("paper", duration=0.1, tracking_weight=0.0))
    with pytest.raises(InvalidOptionError, match="iterations_per_task"):
        TaskSampler(lambda rng: PandaILCEnv("paper", duration=0.1), iterations_per_task=0)
    from scripts.eval_rl import make_eval_env

    with pytest.raises(InvalidTaskError, match="random"):
        make_eval_env("random:abc")


def test_eval_and_table_on_tiny_checkpoints(trained, tmp_path: Path) -> None:
    from scripts.eval_rl import main as eval_main
    from scripts.rl_table import main as table_main

    ckpts = [str(trained(f)[0]) for f in ("residual_pd", "iteration_residual")]
    out = tmp_path / "eval"
    argv = ["--checkpoints", *ckpts, "--scenarios", "paper", "random:1000", "--seeds", "0"]
    argv += ["--iterations", "1", "--iterations-iteration-residual", "2", "--filters", "none"]
    argv += ["--baselines", "ilc", "--baseline-iterations", "2", "--duration", "0.5"]
    argv += ["--out", str(out), "--no-progress"]
    assert eval_main(argv) == 0
    meta = json.loads((out / "meta.json").read_text())
    for key in ("command", "commit", "clean_tree", "machine", "versions"):
        assert key in meta
    assert meta["checkpoints"]["residual_pd"]["training_iterations"] == 6
    assert table_main(["--runs", str(out), "--out", str(tmp_path / "t")]) == 0
    table = json.loads((tmp_path / "t" / "meta.json").read_text())
    assert "residual_pd / SAC" in table["tables"]["main"]
    rows = list(
        __import__("csv").DictReader((tmp_path / "t" / "table.csv").read_text().splitlines())
    )
    ir = [r for r in rows if r["agent"].startswith("iteration_residual") and r["tasks"] == "paper"]
    assert ir and ir[0]["eval_iterations"] == "2"
    ilc = [r for r in rows if r["agent"] == "ilc"]
    # the random references of the development seed and those drawn from the held-out seed
    assert {r["tasks"] for r in ilc} == {"paper", "random", "held-out random"}


_SHIPPED = sorted(Path(__file__).resolve().parents[1].glob("checkpoints/residual_pd_sac_s*"))


@pytest.mark.skipif(len(_SHIPPED) < 3, reason="the residual_pd checkpoints are not shipped")
def test_shipped_residual_checkpoints_load_offline_and_record_their_training(monkeypatch) -> None:
    import socket

    def no_network(*args: Any, **kwargs: Any) -> None:
        raise OSError("network access during checkpoint loading")

    monkeypatch.setattr(socket, "socket", no_network)
    seeds = set()
    for path in _SHIPPED:
        cfg = json.loads((path / "config.json").read_text())
        assert cfg["command"].startswith("python -m scripts.train_rl ")
        assert cfg["env"]["formulation"] == "residual_pd" and cfg["env"]["tasks"] == "mixed"
        assert cfg["training_decisions"] > 0 and cfg["training_iterations"] > 0
        assert cfg["wall_time_s"] <= 30 * 60 + 60
        seeds.add(cfg["args"]["seed"])
        agent = SB3Agent.load(path)
        env = gym.make("PandaILC-v0", duration=0.5)
        # The agent's own torques (the law's clip), before the env clips into the box.
        m, asked = run_recording_actions(env, agent, seed=0)
        assert asked.shape == (500, 1) and np.abs(asked).max() <= 0.7
        assert math.isfinite(m["rmse"])
    assert len(seeds) >= 3
