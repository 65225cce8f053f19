"""The compiled paths a user runs, once each on tiny problems: what fills the compile cache.

``python -m agents.warm_up`` runs :func:`run` (numba compiles and caches every step with the
argument types these paths call it with); ``--background`` does so as the background process
of :mod:`safety_filter.fastpath` (one at a time, low priority, the marker written when done).
The list of paths is here and nowhere else: a new compiled path gets a line in :func:`run`.
"""

from __future__ import annotations

import sys

import gymnasium as gym
import numpy as np

import panda_ilc_env
from agents.base import run_iteration
from agents.mfipc import MFIPCAgent
from agents.pd import PDAgent
from agents.sb3 import RLEnvConfig, make_rl_env
from safety_filter import fastpath
from safety_filter.comparators import OracleModelFactory
from safety_filter.core import DHICBFFilter
from safety_filter.wrapper import DHICBFSafetyFilter, SafetyFilterWrapper

__all__ = ["main", "run"]


def run() -> None:
    """The filter's step alone, the fused loop with and without the filter (MFIPC, PD), the
    filter's compiled step in the Python loop, the fused loop with the paper's readings and
    with the oracle, and the RL env's compiled decision rate (plain torque behind the filter,
    and the residual-PD law)."""
    f = DHICBFFilter(1, 1e-3, -1.0, 1.0, backend="numba")
    f.start_iteration(1.0, -1.0)
    for k in range(3):
        f.filter(k, np.zeros(1), np.zeros(1), np.zeros(1))
    f.end_iteration()
    # two iterations of each: the first iteration's law reads the task's (read-only) arrays,
    # later ones the agent's own, another argument type
    env = DHICBFSafetyFilter(gym.make(panda_ilc_env.ENV_ID, duration=0.2), backend="numba")
    agent = MFIPCAgent(env)
    for i in range(2):
        run_iteration(env, agent, seed=0 if i == 0 else None, backend="numba")
    run_iteration(env, agent, backend="python")
    env.close()
    # the paper's readings as printed (one step for every reading and order): the fused loop's
    # variant and the step called from Python (the iteration's last step)
    env = DHICBFSafetyFilter(
        gym.make(panda_ilc_env.ENV_ID, duration=0.2), reading="time", backend="numba"
    )
    agent = MFIPCAgent(env)
    for i in range(2):
        run_iteration(env, agent, seed=0 if i == 0 else None, backend="numba")
    env.close()
    # the default filter on the privileged oracle: its read of MuJoCo before each step
    oracle = SafetyFilterWrapper(
        gym.make(panda_ilc_env.ENV_ID, duration=0.2), OracleModelFactory(backend="numba")
    )
    agent = MFIPCAgent(oracle)
    for i in range(2):
        run_iteration(oracle, agent, seed=0 if i == 0 else None, backend="numba")
    oracle.close()
    plain = gym.make(panda_ilc_env.ENV_ID, duration=0.2)
    for make in (MFIPCAgent, PDAgent):
        a = make(plain)
        for i in range(2):
            run_iteration(plain, a, seed=0 if i == 0 else None, backend="numba")
    plain.close()
    for config in (
        RLEnvConfig(env_kwargs={"duration": 0.2}, filter="dhi-cbf"),
        RLEnvConfig(env_kwargs={"duration": 0.2}, formulation="residual_pd"),
    ):
        rl = make_rl_env(config)
        rl.reset(seed=0)
        for _ in range(3):
            rl.step(np.zeros(rl.action_space.shape, dtype=np.float32))
        rl.close()


def main(argv: list[str] | None = None) -> int:
    """``python -m agents.warm_up [--background]``; the exit code."""
    args = sys.argv[1:] if argv is None else argv
    if args == ["--background"]:
        return fastpath.fill_cache(run)
    if args:
        print("usage: python -m agents.warm_up [--background]", file=sys.stderr)
        return 2
    run()
    return 0


if __name__ == "__main__":
    sys.exit(main())
