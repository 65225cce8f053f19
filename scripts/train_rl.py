"""Train a Stable-Baselines3 agent (PPO, SAC or TD3) on PandaILC-v0, raw or behind the filter.

    python -m scripts.train_rl --algo sac --filter none --timesteps 30000 --seed 0 --out DIR
        [--formulation torque|residual_pd|iteration_residual] [--reward env|log_error]
        [--tasks fixed|mixed] [--iterations-per-task N]
    python -m scripts.train_rl --from-config checkpoints/residual_pd_sac_s0/config.json --out DIR

Training stops after exactly ``--timesteps`` decisions (a step budget, not a wall-clock limit),
so a seed and a config reproduce a checkpoint up to the floating-point order of the machine.

``--formulation`` says what the action is (:mod:`agents.residual`): the full torque (default,
the ablation), a held correction on a 1 kHz PD tracker (``residual_pd``, the recommended
baseline) or an ILC-like correction on the previous iteration's torque
(``iteration_residual``). ``--reward log_error`` replaces the env's quadratic reward by
:class:`panda_ilc_env.wrappers.TrackingReward`; ``--tasks mixed`` trains on library scenarios
and random smooth references (:func:`panda_ilc_env.wrappers.random_task`).

Decisions are taken every ``--repeat`` plant steps (default 20 = 50 Hz) through
:class:`panda_ilc_env.wrappers.DecisionRate`; the safety filter (``--filter dhi-cbf``) runs under
it at 1 kHz. Actions are in [-1, 1]; observations are tracking-error features normalised by
VecNormalize (its statistics are saved). ``DIR`` receives ``model.zip``, ``vecnormalize.pkl``,
``config.json`` (all arguments, the exact command, commit, clean-tree flag, seeds, package
versions, steps done, wall time) and
``logs/`` (SB3's CSV ``progress.csv`` and TensorBoard events). Load the result with
``agents.SB3Agent.load(DIR)``.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from agents.residual import FORMULATIONS
from agents.sb3 import (
    ALGORITHMS,
    CONFIG_NAME,
    FILTERS,
    MODEL_NAME,
    NORMALIZER_NAME,
    TASK_SETS,
    RLEnvConfig,
    algorithm_class,
    make_rl_env,
)
from panda_ilc_env.wrappers import REWARDS, NormalizedAction

__all__ = ["build_parser", "main", "train"]


def build_parser() -> argparse.ArgumentParser:
    """The command-line interface."""
    p = argparse.ArgumentParser(
        prog="python -m scripts.train_rl", description=__doc__.split("\n\n")[0]
    )
    p.add_argument(
        "--from-config",
        type=Path,
        default=None,
        metavar="CONFIG",
        help="re-train a checkpoint: every argument from its config.json (an option given here "
        "wins), for its recorded number of decisions unless --timesteps",
    )
    p.add_argument(
        "--algo", choices=ALGORITHMS, default=None, help="required without --from-config"
    )
    p.add_argument("--filter", choices=FILTERS, default="none")
    p.add_argument(
        "--timesteps",
        type=int,
        default=None,
        help="the step budget: decisions (agent steps) to train, exactly; required without "
        "--from-config",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--repeat", type=int, default=20, help="plant steps (1 ms) per decision")
    p.add_argument("--n-envs", type=int, default=1)
    p.add_argument(
        "--vec-env",
        choices=("batched", "dummy", "subproc"),
        default="batched",
        help="agents.vec_env.BatchedRLVecEnv, SB3's DummyVecEnv or SubprocVecEnv (same numbers)",
    )
    p.add_argument("--subproc", action="store_true", help="the same as --vec-env subproc")
    p.add_argument("--out", type=Path, default=None, help="the checkpoint's directory (required)")
    p.add_argument("--scenario", default="paper")
    p.add_argument("--duration", type=float, default=None, help="iteration length (s)")
    p.add_argument("--net-arch", default="64,64", help="hidden layer sizes, comma-separated")
    p.add_argument("--gamma", type=float, default=0.99)
    p.add_argument("--learning-rate", type=float, default=3e-4)
    p.add_argument("--buffer-size", type=int, default=200_000, help="SAC/TD3 replay size")
    p.add_argument("--learning-starts", type=int, default=1000, help="SAC/TD3 random steps")
    p.add_argument("--n-steps", type=int, default=1000, help="PPO rollout per env")
    p.add_argument(
        "--log-std-init",
        type=float,
        default=-1.0,
        help="PPO: initial log std of the Gaussian policy (in [-1, 1] action units)",
    )
    p.add_argument(
        "--action-noise",
        type=float,
        default=0.1,
        help="TD3: std of Gaussian exploration noise (in [-1, 1] action units)",
    )
    p.add_argument("--formulation", choices=FORMULATIONS, default="torque")
    p.add_argument(
        "--residual-scale",
        type=float,
        default=None,
        help="half-width of the residual box (N·m for residual_pd, x kp for iteration_residual)",
    )
    p.add_argument("--reward", choices=REWARDS, default="env")
    p.add_argument("--tasks", choices=TASK_SETS, default="fixed")
    p.add_argument("--iterations-per-task", type=int, default=1, help="with --tasks mixed")
    p.add_argument(
        "--no-memory-features",
        action="store_true",
        help="drop the iteration-memory features (for policies trained on first iterations)",
    )
    p.add_argument("--raw-obs", action="store_true", help="raw observation, no features")
    p.add_argument("--no-normalize", action="store_true", help="no VecNormalize")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--verbose", type=int, default=0)
    return p


def _make_callbacks() -> list[Any]:
    from stable_baselines3.common.callbacks import BaseCallback

    class IterationMetrics(BaseCallback):  # type: ignore[misc]
        """Log each finished iteration's env metrics (rmse, violations, ...) under ``ilc/``
        and count the iterations (robot time spent practising)."""

        iterations = 0

        def _on_step(self) -> bool:
            for info in self.locals.get("infos", ()):
                m = info.get("episode_metrics")
                if m:
                    self.iterations += 1
                    for key, value in m.items():
                        self.logger.record_mean(f"ilc/{key}", float(value))
            return True

    return [IterationMetrics()]


def train(
    args: argparse.Namespace, argv: Sequence[str] | None = None
) -> tuple[Any, dict[str, Any]]:
    """Train per ``args``, write the checkpoint to ``args.out``; return the model and config."""
    import torch
    from stable_baselines3.common.callbacks import CallbackList
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.logger import configure
    from stable_baselines3.common.utils import set_random_seed
    from stable_baselines3.common.vec_env import SubprocVecEnv, VecNormalize

    from agents.vec_env import make_rl_vec_env

    if args.algo is None or args.timesteps is None or args.out is None:
        raise SystemExit("--algo, --timesteps and --out are required (or --from-config CONFIG)")
    if args.timesteps < 1 or args.n_envs < 1:
        raise SystemExit("--timesteps and --n-envs must be >= 1")
    from scripts.provenance import provenance

    cmd = argv if argv is not None else sys.argv[1:]
    prov = provenance(["python", "-m", "scripts.train_rl", *(shlex.quote(a) for a in cmd)])
    # Two cores shared by several processes: one intra-op thread per process (the subprocess
    # workers are pure MuJoCo/numpy and do not use torch).
    torch.set_num_threads(1)
    set_random_seed(args.seed)

    env_kwargs: dict[str, Any] = {}
    if args.duration is not None:
        env_kwargs["duration"] = args.duration
    env_cfg = RLEnvConfig(
        scenario=args.scenario,
        env_kwargs=env_kwargs,
        filter=args.filter,
        repeat=args.repeat,
        features=not args.raw_obs,
        formulation=args.formulation,
        residual_scale=args.residual_scale,
        reward=args.reward,
        tasks=args.tasks,
        iterations_per_task=args.iterations_per_task,
        memory_features=not args.no_memory_features,
    )
    vec_env = "subproc" if args.subproc else args.vec_env
    venv: Any
    if vec_env == "subproc":
        venv = make_vec_env(
            make_rl_env,
            n_envs=args.n_envs,
            seed=args.seed,
            vec_env_cls=SubprocVecEnv,
            env_kwargs={"config": env_cfg},
        )
    else:
        venv = make_rl_vec_env(env_cfg, args.n_envs, seed=args.seed, batched=vec_env == "batched")
    normalize = not args.no_normalize
    if normalize:
        venv = VecNormalize(venv, norm_obs=True, norm_reward=True, gamma=args.gamma)

    probe = make_rl_env(env_cfg)
    base_space = probe.unwrapped.action_space
    torque_low = np.asarray(base_space.low, dtype=np.float64)
    torque_high = np.asarray(base_space.high, dtype=np.float64)
    w: Any = probe
    while not isinstance(w, NormalizedAction):
        w = w.env
    action_low, action_high = w.torque_low.copy(), w.torque_high.copy()
    probe.close()

    arch = [int(s) for s in str(args.net_arch).split(",") if s.strip()]
    algo_cls = algorithm_class(args.algo)
    kwargs: dict[str, Any] = {
        "gamma": args.gamma,
        "learning_rate": args.learning_rate,
        "seed": args.seed,
        "device": "cpu",
        "verbose": args.verbose,
    }
    if args.algo == "ppo":
        # SB3's default log std 0 means torque noise of +-u_max every decision, which throws
        # the joint radians away from a reference that needs ~0.2 u_max: start at std e^-1.
        kwargs.update(
            n_steps=args.n_steps,
            batch_size=min(100, args.n_steps * args.n_envs),
            policy_kwargs={"net_arch": arch, "log_std_init": args.log_std_init},
        )
    else:
        kwargs.update(
            buffer_size=args.buffer_size,
            learning_starts=args.learning_starts,
            policy_kwargs={"net_arch": arch},
        )
    if args.algo == "td3":
        from stable_baselines3.common.noise import NormalActionNoise

        n_act = int(np.prod(venv.action_space.shape))
        # SB3's TD3 explores with no noise unless given some.
        kwargs["action_noise"] = NormalActionNoise(
            np.zeros(n_act), np.full(n_act, args.action_noise)
        )
    model = algo_cls("MlpPolicy", venv, **kwargs)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    logger = configure(str(out / "logs"), ["stdout", "csv", "tensorboard"])
    model.set_logger(logger)

    callbacks = _make_callbacks()
    t0 = time.perf_counter()
    try:
        model.learn(
            total_timesteps=args.timesteps,
            callback=CallbackList(callbacks),
            progress_bar=not args.no_progress,
        )
    finally:
        # SB3 never closes a logger it was handed: without this progress.csv and the
        # TensorBoard event file stay open (a ResourceWarning at exit, a truncated CSV if the
        # process is killed before the garbage collector runs).
        logger.close()
    wall = time.perf_counter() - t0

    model.save(str(out / MODEL_NAME))
    if normalize:
        assert isinstance(venv, VecNormalize)  # internal invariant, not user input
        venv.save(str(out / NORMALIZER_NAME))
    config: dict[str, Any] = {
        "algo": args.algo,
        "command": prov["command"],
        "commit": prov["commit"],
        "clean_tree": prov["clean_tree"],
        "date": prov["date"],
        "seeds": {"sb3": args.seed, "env": args.seed, "torch": args.seed},
        "args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "env": env_cfg.to_dict(),
        "normalize": normalize,
        "torque_low": torque_low.tolist(),
        "torque_high": torque_high.tolist(),
        "action_low": action_low.tolist(),
        "action_high": action_high.tolist(),
        "hyperparameters": {
            k: (repr(v) if k == "action_noise" else v)
            for k, v in kwargs.items()
            if k not in ("verbose", "device")
        },
        "timesteps_done": int(model.num_timesteps),
        "training_decisions": int(model.num_timesteps),
        "training_iterations": int(callbacks[0].iterations),
        "plant_steps_done": int(model.num_timesteps) * args.repeat,
        "wall_time_s": round(wall, 1),
        "torch_threads": torch.get_num_threads(),
        "versions": prov["versions"],
        "python": prov["python"],
        "machine": prov["machine"],
    }
    (out / CONFIG_NAME).write_text(json.dumps(config, indent=2) + "\n")
    venv.close()
    return model, config


def _from_config(args: argparse.Namespace, argv: Sequence[str] | None) -> argparse.Namespace:
    """``args`` with every option not given on the command line taken from the config.json of
    ``--from-config``, and its decisions done as the budget unless ``--timesteps``."""
    parser = build_parser()
    config = json.loads(Path(args.from_config).read_text())
    given = vars(parser.parse_args(list(argv if argv is not None else sys.argv[1:])))
    defaults = vars(parser.parse_args([]))
    known = set(defaults)
    out = dict(defaults)
    out.update({k: v for k, v in config["args"].items() if k in known})
    out.update({k: v for k, v in given.items() if v != defaults[k]})
    if given["timesteps"] is None:
        out["timesteps"] = int(config["timesteps_done"])
    out["out"] = Path(out["out"]) if out["out"] is not None else None
    return argparse.Namespace(**out)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point."""
    args = build_parser().parse_args(argv)
    if args.from_config is not None:
        args = _from_config(args, argv)
    _, config = train(args, argv)
    print(
        f"saved {args.out}: {config['timesteps_done']} decisions "
        f"({config['plant_steps_done']} plant steps, {config['training_iterations']} "
        f"iterations) in {config['wall_time_s']} s"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
