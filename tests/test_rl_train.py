"""Tiny training runs of scripts.train_rl: checkpoint contents, reload, identical predictions."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import panda_ilc_env  # noqa: F401  (registers PandaILC-v0)
from agents.base import run_iteration
from agents.sb3 import CheckpointError, SB3Agent, make_rl_env
from scripts.train_rl import build_parser, train

_TINY = ["--duration", "0.5", "--repeat", "10", "--no-progress", "--seed", "3"]


def _train(tmp: Path, algo: str, *extra: str):
    argv = ["--algo", algo, "--timesteps", "300", "--out", str(tmp / algo), *_TINY, *extra]
    if algo != "ppo":
        argv += ["--learning-starts", "100"]
    else:
        argv += ["--n-steps", "100"]
    return train(build_parser().parse_args(argv), argv)


_CACHE: dict[str, tuple[Path, Any, dict]] = {}


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory):
    """Train each algorithm at most once per module (tiny runs, a few seconds each)."""

    def get(algo: str) -> tuple[Path, Any, dict]:
        if algo not in _CACHE:
            root = tmp_path_factory.mktemp(f"ckpt_{algo}")
            model, config = _train(root, algo)
            _CACHE[algo] = (root / algo, model, config)
        return _CACHE[algo]

    return get


def _replay_training_chain(agent: SB3Agent, seed: int) -> tuple[np.ndarray, dict]:
    """Run the training wrapper chain in evaluation mode (frozen stats, mean action by the
    agent's own forward pass: the numpy one or model.predict)."""
    env = make_rl_env(agent.config)
    obs, _ = env.reset(seed=seed)
    while True:
        x = agent.normalizer.normalize_obs(obs) if agent.normalizer is not None else obs
        a = agent.policy(x)
        obs, _, te, tr, info = env.step(a)
        if te or tr:
            return env.unwrapped.memory.last().input.copy(), info["episode_metrics"]


@pytest.mark.parametrize("algo", ["ppo", "sac", "td3"])
def test_tiny_training_saves_reloads_and_predicts_identically(trained, algo: str) -> None:
    out, model, config = trained(algo)
    for name in ("model.zip", "config.json", "vecnormalize.pkl", "logs/progress.csv"):
        assert (out / name).is_file(), name
    assert any((out / "logs").glob("events.out.tfevents*"))
    saved = json.loads((out / "config.json").read_text())
    assert saved == json.loads(json.dumps(config))
    assert saved["algo"] == algo and saved["args"]["seed"] == 3
    assert saved["timesteps_done"] >= 300
    assert saved["versions"]["stable-baselines3"] != "not installed"
    assert saved["command"].startswith("python -m scripts.train_rl --algo " + algo)

    agent = SB3Agent.load(out)
    assert agent.algorithm == algo and agent.repeat == 10
    rng = np.random.default_rng(0)
    x = rng.normal(size=(64, *model.observation_space.shape)).astype(np.float32)
    a0, _ = model.predict(x, deterministic=True)
    a1, _ = agent.model.predict(x, deterministic=True)
    np.testing.assert_array_equal(a0, a1)
    # The reloaded model is a different object with the same weights.
    assert agent.model is not model


@pytest.mark.parametrize("forward", ["numpy", "predict"])
def test_agent_on_1khz_env_equals_training_chain(trained, forward: str) -> None:
    agent = SB3Agent.load(trained("td3")[0], forward=forward)  # type: ignore[arg-type]
    assert agent.forward == forward
    u_chain, m_chain = _replay_training_chain(agent, seed=5)
    env = gym.make("PandaILC-v0", duration=0.5)
    metrics = run_iteration(env, agent, seed=5)
    u_agent = env.unwrapped.memory.last().input
    np.testing.assert_array_equal(u_agent, u_chain)
    assert metrics == m_chain
    # held for `repeat` steps: 50 decisions of 10 identical torques
    assert agent.decisions == 50
    blocks = u_agent.reshape(50, 10)
    assert (blocks == blocks[:, :1]).all()
    assert np.unique(blocks[:, 0]).size > 1  # the policy's decisions do vary


def test_load_errors_are_clear(trained, tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match=r"model\.zip"):
        SB3Agent.load(tmp_path)
    shutil.copytree(trained("ppo")[0], tmp_path / "ppo")
    agent = SB3Agent.load(tmp_path / "ppo" / "model.zip")  # the zip path works too
    env = gym.make("PandaILC-v0", scenario="multi_joint", duration=0.5)
    env.reset(seed=0)
    with pytest.raises(CheckpointError, match="joint"):
        agent.start_iteration(env)
    cfg = json.loads((tmp_path / "ppo" / "config.json").read_text())
    cfg["algo"] = "dqn"
    (tmp_path / "ppo" / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match="ppo, sac, td3"):
        SB3Agent.load(tmp_path / "ppo")


def test_training_with_filter(tmp_path: Path) -> None:
    try:
        from safety_filter import DHICBFSafetyFilter  # noqa: F401
    except ImportError as exc:
        pytest.skip(f"safety_filter.DHICBFSafetyFilter is not importable yet: {exc}")
    _, config = _train(tmp_path, "sac", "--filter", "dhi-cbf")
    assert config["env"]["filter"] == "dhi-cbf"
    agent = SB3Agent.load(tmp_path / "sac")
    from agents.sb3 import wrap_filter

    # The filter sits under the decision rate in training; the agent behind the same filter at
    # 1 kHz applies exactly the torques of the training chain.
    u_chain, _ = _replay_training_chain(agent, seed=1)
    env = wrap_filter(gym.make("PandaILC-v0", duration=0.5), "dhi-cbf", {})
    run_iteration(env, agent, seed=1)
    np.testing.assert_array_equal(env.unwrapped.memory.last().input, u_chain)


def test_eval_script_on_tiny_checkpoint(trained, tmp_path: Path) -> None:
    from scripts.eval_rl import main

    ckpt = trained("ppo")[0]
    out = tmp_path / "eval"
    argv = ["--checkpoints", str(ckpt), "--scenarios", "paper", "--seeds", "0", "--iterations"]
    argv += ["2", "--filters", "none", "--baselines", "pd", "--baseline-iterations", "1"]
    argv += ["--duration", "0.5", "--held-out-references", "1", "--out", str(out), "--no-progress"]
    assert main(argv) == 0
    import csv
    import json

    meta = json.loads((out / "meta.json").read_text())
    (held,) = meta["held_out_scenarios"]
    assert held == f"random:{int(meta['commit'][:8], 16)}"
    rows = list(csv.DictReader((out / "rows.csv").read_text().splitlines()))
    assert [(r["agent"], r["scenario"], r["iteration"]) for r in rows] == [
        ("ppo", "paper", "0"), ("ppo", "paper", "1"), ("ppo", held, "0"), ("ppo", held, "1"),
        ("pd", "paper", "0"), ("pd", held, "0"),
    ]  # fmt: skip
    for r in rows:
        # (Not u_min >= -0.7 and u_max <= 0.7: the columns come from the env's clipped record.)
        assert float(r["u_min"]) < float(r["u_max"])  # a real, varying torque was recorded
        assert float(r["rmse"]) > 0
    assert any(f.endswith("model.zip") for f in meta["fingerprint"]["files"])  # what it loaded


def test_subproc_vec_env_training(tmp_path: Path) -> None:
    argv = ["--algo", "ppo", "--timesteps", "200", "--n-steps", "50", "--n-envs", "2"]
    argv += ["--subproc", "--out", str(tmp_path / "sub"), *_TINY]
    model, config = train(build_parser().parse_args(argv), argv)
    from stable_baselines3.common.vec_env import SubprocVecEnv, VecNormalize

    venv = model.get_env()
    assert isinstance(venv, VecNormalize) and isinstance(venv.venv, SubprocVecEnv)
    assert config["args"]["n_envs"] == 2 and config["timesteps_done"] >= 200
    assert config["torch_threads"] == 1
    assert SB3Agent.load(tmp_path / "sub").repeat == 10


def test_training_closes_its_log_files(trained) -> None:
    path, model, _ = trained("ppo")
    formats = model.logger.output_formats
    csv_out = [f for f in formats if type(f).__name__ == "CSVOutputFormat"]
    assert len(csv_out) == 1
    # Closed, and flushed: the CSV has its header and at least one row of values.
    assert csv_out[0].file.closed
    lines = (path / "logs" / "progress.csv").read_text().splitlines()
    assert len(lines) >= 2 and "time/total_timesteps" in lines[0]


def test_a_checkpoint_re_trained_from_its_config_is_the_same_checkpoint(
    trained, tmp_path: Path
) -> None:
    """The step budget and the recorded seeds reproduce the training: the same decisions, the
    same weights."""
    import torch

    from scripts.train_rl import main

    ckpt, _, config = trained("sac")
    assert config["timesteps_done"] == 300 and config["seeds"]["sb3"] == 3
    assert len(config["commit"]) == 40 and isinstance(config["clean_tree"], bool)
    assert "stopped_by_wall_clock" not in config and "max_minutes" not in config["args"]
    out = tmp_path / "again"
    assert main(["--from-config", str(ckpt / "config.json"), "--out", str(out),
                 "--no-progress"]) == 0  # fmt: skip
    again = json.loads((out / "config.json").read_text())
    assert again["timesteps_done"] == 300
    assert {k: v for k, v in again["args"].items() if k not in ("out", "from_config")} == {
        k: v for k, v in config["args"].items() if k not in ("out", "from_config")
    }
    first = SB3Agent.load(ckpt).model.policy.state_dict()
    second = SB3Agent.load(out).model.policy.state_dict()
    assert all(torch.equal(first[k], second[k]) for k in first)
