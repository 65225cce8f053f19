"""Vector envs for SB3: N RL chains stepped in one call, and SB3's view of the native vector env.

:class:`BatchedRLVecEnv` is stable-baselines3's ``DummyVecEnv`` over chains built by
:func:`agents.sb3.make_rl_env` (features → normalised action → decision rate → ...), with the
per-env Python work of a decision moved out of the envs and done once for all of them: the
normalised actions are mapped onto torques for all envs in one numpy call, each env's held plant
steps run on its :class:`~agents.loop.CompiledDecisionRate` (one compiled call per env and
decision, where the chain allows), the features of all envs' observations are computed in one
call, and the ``info`` dicts, which the compiled path builds fresh, are not deep-copied (SB3's
``DummyVecEnv`` copies every step's). An env whose chain has any other shape (another wrapper, a
``Monitor``, a step set on an instance) steps through its own wrappers, as in ``DummyVecEnv``.

It returns what ``DummyVecEnv`` over the same chains returns: observations and dones exactly,
rewards and ``info`` entries to rounding (one joint: exactly; ``tests/test_vec_env.py``).
``scripts/bench_vec_env.py`` measures it against N separate envs in a ``DummyVecEnv``.

:class:`NativeVecEnv` is SB3's ``VecEnv`` over :class:`panda_ilc_env.vector.PandaILCVectorEnv`
(the 1 kHz env, N at a time, each optionally behind its own filter): what ``DummyVecEnv`` over N
such envs returns, from one vector step.

The held plant steps of different envs are not fused into one compiled call: the kernel call of
one env and decision costs a few µs against the ~100 µs of its 20 plant steps
(``bench_vec_env.json``'s ``kernel_call_us``), so a call across envs would save little more.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from copy import deepcopy
from typing import Any, NamedTuple, cast

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecMonitor
from stable_baselines3.common.vec_env.base_vec_env import VecEnvStepReturn

from agents.errors import AgentError
from panda_ilc_env.wrappers import (
    DecisionRate,
    FeatureMap,
    NormalizedAction,
    TrackingFeatures,
    action_to_torque,
)

__all__ = [
    "BatchedRLVecEnv",
    "NativeVecEnv",
    "decision_rates",
    "make_native_vec_env",
    "make_rl_vec_env",
]


class _Lane(NamedTuple):
    """The parts of one env's chain that the vector env runs itself."""

    features: FeatureMap | None
    low: NDArray[np.float64]
    high: NDArray[np.float64]
    rate: DecisionRate


def _lane(env: gym.Env[Any, Any]) -> _Lane | None:
    """The lane of ``[TrackingFeatures](NormalizedAction(DecisionRate(...)))``, or None."""

    def plain(w: Any, cls: type) -> bool:
        return type(w) is cls and "step" not in vars(w)

    e: Any = env
    features = None
    if plain(e, TrackingFeatures):
        features, e = e.feature_map, e.env
    if not plain(e, NormalizedAction):
        return None
    low, high, e = e.torque_low, e.torque_high, e.env
    if not isinstance(e, DecisionRate) or "step" in vars(e):
        return None
    return _Lane(features, low, high, e)


def _feature_key(fm: FeatureMap) -> tuple[Any, ...]:
    layout = tuple((k, v.start, v.stop) for k, v in sorted(fm.layout.items()))
    return (layout, fm.n, fm.torque_limit.tobytes(), fm.preview_steps, fm.dt, fm.memory)


class BatchedRLVecEnv(DummyVecEnv):
    """``DummyVecEnv`` over RL chains whose decision work runs once for all envs (see the module).

    Args:
        env_fns: factories of the envs, each a :func:`agents.sb3.make_rl_env` chain (any other
            env is stepped through its own wrappers).
    """

    def __init__(self, env_fns: Sequence[Callable[[], gym.Env[Any, Any]]]) -> None:
        super().__init__(list(env_fns))
        self._lanes = [_lane(e) for e in self.envs]
        batched = [i for i, lane in enumerate(self._lanes) if lane is not None]
        self._batched = np.array(batched, dtype=np.intp)
        if batched:
            self._low = np.stack([self._lanes[i].low for i in batched])  # type: ignore[union-attr]
            self._high = np.stack([self._lanes[i].high for i in batched])  # type: ignore[union-attr]
        maps = [self._lanes[i].features for i in batched]  # type: ignore[union-attr]
        # one feature call for all lanes when their maps agree (the same task layout and box)
        self._one_map = (
            maps[0]
            if maps and all(m is not None for m in maps)
            and len({_feature_key(m) for m in maps}) == 1  # type: ignore[arg-type]
            else None
        )  # fmt: skip

    @property
    def batched_envs(self) -> int:
        """How many of the envs step by the batched path (the rest through their wrappers)."""
        return int(self._batched.shape[0])

    def step_wait(self) -> VecEnvStepReturn:
        """One decision of every env (SB3's ``VecEnv`` contract: auto-reset, the final
        observation in ``info["terminal_observation"]``)."""
        actions = np.asarray(self.actions)
        if actions.shape[0] != self.num_envs:
            raise AgentError(
                f"expected actions for {self.num_envs} envs, got an array of shape {actions.shape}"
            )
        torques = (
            action_to_torque(actions[self._batched], self._low, self._high)
            if self.batched_envs
            else None
        )
        raw: list[Any] = []
        done: list[int] = []  # positions in self._batched
        for j, i in enumerate(self._batched):
            rate: Any = cast(_Lane, self._lanes[i]).rate
            before = getattr(rate, "compiled_steps", None)
            obs, reward, terminated, truncated, info = rate.step(cast(Any, torques)[j])
            if before is None or rate.compiled_steps - before != info.get("plant_steps"):
                info = deepcopy(info)  # a step ran through the wrappers: its objects may be kept
            if self._finish(i, reward, terminated, truncated, info):
                done.append(j)
            raw.append(obs)
        if raw:
            self._features(raw, done)
        for i, env in enumerate(self.envs):
            if self._lanes[i] is None:
                obs, reward, terminated, truncated, info = env.step(self.actions[i])
                info = deepcopy(info)
                if self._finish(i, reward, terminated, truncated, info):
                    info["terminal_observation"] = obs
                    obs, self.reset_infos[i] = env.reset()
                self._save_obs(i, obs)
        return (
            self._obs_from_buf(), np.copy(self.buf_rews), np.copy(self.buf_dones),
            list(self.buf_infos),
        )  # fmt: skip

    def _finish(
        self,
        i: int,
        reward: Any,
        terminated: bool,
        truncated: bool,
        info: dict[str, Any],
    ) -> bool:
        """Env i's step into the buffers (SB3's conventions); whether its episode ended."""
        self.buf_rews[i] = reward
        self.buf_dones[i] = done = terminated or truncated
        info["TimeLimit.truncated"] = truncated and not terminated
        self.buf_infos[i] = info
        return bool(done)

    def _features(self, raw: list[Any], done: list[int]) -> None:
        """Observations of the batched envs into the buffer; those at positions ``done`` of
        the batched envs reset."""
        if self._one_map is not None:
            featured: Any = self._one_map(np.stack(raw))
        else:
            lanes = [cast(_Lane, self._lanes[i]) for i in self._batched]
            featured = [
                lane.features(o) if lane.features is not None else o
                for lane, o in zip(lanes, raw, strict=True)
            ]
        buf = self.buf_obs[None]  # type: ignore[index]  # SB3 keys a Box space's buffer by None
        for j, i in enumerate(self._batched):
            buf[i] = featured[j]
        for j in done:
            i = int(self._batched[j])
            self.buf_infos[i]["terminal_observation"] = np.array(featured[j], copy=True)
            obs, self.reset_infos[i] = self.envs[i].reset()
            self._save_obs(i, obs)


def decision_rates(venv: VecEnv) -> list[DecisionRate]:
    """The decision-rate wrapper of each env of ``venv`` (a vector env whose envs live in this
    process: a ``DummyVecEnv``, a :class:`BatchedRLVecEnv`, either under ``VecEnvWrapper``s), to
    read its counters or set ``use_compiled``.

    Raises:
        AgentError: an env without a :class:`~panda_ilc_env.wrappers.DecisionRate`.
    """
    envs = getattr(venv.unwrapped, "envs", None)
    if envs is None:
        raise AgentError(
            f"{type(venv.unwrapped).__name__} keeps its envs in other processes: "
            "use a DummyVecEnv or a BatchedRLVecEnv"
        )
    rates = []
    for i, env in enumerate(envs):
        w: Any = env
        while not isinstance(w, DecisionRate):
            if not isinstance(w, gym.Wrapper):
                raise AgentError(f"env {i} of the vector env has no DecisionRate wrapper")
            w = w.env
        rates.append(w)
    return rates


def make_rl_vec_env(
    config: Any,
    n_envs: int,
    seed: int = 0,
    *,
    batched: bool = True,
    monitor: bool = True,
) -> VecEnv:
    """N training envs of ``config`` (:class:`~agents.sb3.RLEnvConfig`) as SB3 seeds them in
    ``make_vec_env`` (env i's action space and first reset from ``seed + i``).

    ``batched``: a :class:`BatchedRLVecEnv` (else a ``DummyVecEnv``); ``monitor``: episode
    returns and lengths in ``info["episode"]`` (``VecMonitor``), which SB3's logger reads.
    """
    from agents.sb3 import make_rl_env

    if isinstance(n_envs, bool) or not isinstance(n_envs, int | np.integer) or n_envs < 1:
        raise AgentError(f"n_envs must be an integer >= 1, got {n_envs!r}")

    def factory(rank: int) -> Callable[[], gym.Env[Any, Any]]:
        def make() -> gym.Env[Any, Any]:
            env = make_rl_env(config, seed=seed + rank)
            env.action_space.seed(seed + rank)
            return env

        return make

    fns = [factory(i) for i in range(int(n_envs))]
    venv: VecEnv = BatchedRLVecEnv(fns) if batched else DummyVecEnv(fns)
    venv.seed(seed)
    return VecMonitor(venv) if monitor else venv


class NativeVecEnv(VecEnv):
    """SB3's ``VecEnv`` over a :class:`~panda_ilc_env.vector.PandaILCVectorEnv` (built with
    SAME_STEP autoreset): the observations, rewards, dones and per-env infos (with
    ``terminal_observation`` and ``TimeLimit.truncated``) that ``DummyVecEnv`` over the same
    envs returns; seeds and options as SB3 hands them to ``reset``.

    Args:
        venv: the vector env; its autoreset mode must be SAME_STEP (SB3 resets an ended env in
            the step that ended it).

    Raises:
        AgentError: another autoreset mode.
    """

    def __init__(self, venv: Any) -> None:
        from gymnasium.vector import AutoresetMode

        if venv.autoreset_mode is not AutoresetMode.SAME_STEP:
            raise AgentError(
                f"NativeVecEnv needs autoreset_mode SAME_STEP, got {venv.autoreset_mode}: build "
                "it with make_native_vec_env"
            )
        self.venv = venv
        super().__init__(venv.num_envs, venv.single_observation_space, venv.single_action_space)
        self._actions: Any = None

    def reset(self) -> Any:
        """Reset every env (the seeds and options set by ``seed`` / ``set_options``)."""
        rows = []
        for i in range(self.num_envs):  # each env its own seed and options
            o, self.reset_infos[i] = self.venv.reset_env(
                i, seed=self._seeds[i], options=self._options[i] or None
            )
            rows.append(o)
        self._reset_seeds()
        self._reset_options()
        return np.stack(rows)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self) -> VecEnvStepReturn:
        """One step of every env (SB3's contract: auto-reset in the step, the final observation
        in ``info["terminal_observation"]``)."""
        step = self.venv.step_unbatched(self._actions)
        dones = step.terminated | step.truncated
        infos: list[dict[str, Any]] = []
        for i in range(self.num_envs):
            final = step.finals[i]
            if final is None:
                info = dict(step.infos[i])
            else:  # the ended step's info, as DummyVecEnv keeps it; the reset's aside
                info = dict(final[1])
                info["terminal_observation"] = final[0]
                self.reset_infos[i] = step.infos[i]
            info["TimeLimit.truncated"] = bool(step.truncated[i] and not step.terminated[i])
            infos.append(info)
        # float32 rewards, as DummyVecEnv keeps them
        return step.observation, step.reward.astype(np.float32), dones, infos

    def close(self) -> None:
        self.venv.close()

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        return [self.venv.envs[i].get_wrapper_attr(attr_name) for i in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        for i in self._get_indices(indices):
            self.venv.envs[i].set_wrapper_attr(attr_name, value)

    def env_method(
        self, method_name: str, *method_args: Any, indices: Any = None, **method_kwargs: Any
    ) -> list[Any]:
        return [
            self.venv.envs[i].get_wrapper_attr(method_name)(*method_args, **method_kwargs)
            for i in self._get_indices(indices)
        ]

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: Any = None) -> list[bool]:
        from stable_baselines3.common import env_util

        return [
            env_util.is_wrapped(self.venv.envs[i], wrapper_class)
            for i in self._get_indices(indices)
        ]


def make_native_vec_env(
    num_envs: int, *, safety_filter: bool | Mapping[str, Any] = False, **env_kwargs: Any
) -> NativeVecEnv:
    """SB3's ``VecEnv`` of ``num_envs`` PandaILC-v0 envs (``env_kwargs``), each behind its own
    DHI-CBF filter when ``safety_filter`` is True or a mapping of its options: one native vector
    step per SB3 step (:class:`NativeVecEnv`)."""
    from gymnasium.vector import AutoresetMode

    from panda_ilc_env.vector import PandaILCVectorEnv

    venv = PandaILCVectorEnv(
        num_envs, safety_filter=safety_filter, autoreset_mode=AutoresetMode.SAME_STEP, **env_kwargs
    )
    return NativeVecEnv(venv)
