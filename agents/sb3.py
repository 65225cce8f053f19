"""Stable-Baselines3 policies as agents of the common protocol, and the RL training env.

A policy is trained on a lower decision rate (see :mod:`panda_ilc_env.wrappers`)::

    TrackingFeatures(NormalizedAction(DecisionRate([DHICBFSafetyFilter](PandaILCEnv), repeat)))
    -> Monitor -> DummyVecEnv / SubprocVecEnv -> VecNormalize

and run by :class:`SB3Agent` directly on the 1 kHz env (plain or filtered), the way MFIPC runs:
every ``repeat`` plant steps the agent maps the current observation through the same features and
the same frozen normalisation statistics, asks the model for a deterministic action in [-1, 1],
maps it onto the torque box it was trained with, and holds that torque until the next decision.
Its torques at 1 kHz therefore equal those of the training chain in evaluation mode.

A checkpoint directory holds ``model.zip`` (SB3), ``config.json`` (the algorithm, the env and
wrapper settings, the exact command, seed and package versions) and, when normalisation was on,
``vecnormalize.pkl``. Loading needs no network.
"""

from __future__ import annotations

import json
import pickle
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from panda_ilc_env.env import PandaILCEnv
from panda_ilc_env.errors import PandaILCError
from panda_ilc_env.wrappers import (
    DecisionRate,
    FeatureMap,
    NormalizedAction,
    TrackingFeatures,
    action_to_torque,
)

__all__ = [
    "ALGORITHMS",
    "CONFIG_NAME",
    "FILTERS",
    "MODEL_NAME",
    "NORMALIZER_NAME",
    "CheckpointError",
    "PolicyAgent",
    "RLEnvConfig",
    "SB3Agent",
    "algorithm_class",
    "make_rl_env",
    "wrap_filter",
]

ALGORITHMS = ("ppo", "sac", "td3")
"""Stable-Baselines3 algorithms the training script and the loader know."""

FILTERS = ("none", "dhi-cbf")
"""Safety filters that can sit under the decision-rate wrapper during training."""

MODEL_NAME = "model.zip"
CONFIG_NAME = "config.json"
NORMALIZER_NAME = "vecnormalize.pkl"


class CheckpointError(PandaILCError, ValueError):
    """A checkpoint that is missing, incomplete, or does not fit the env it is run on."""


def algorithm_class(algo: str) -> Any:
    """The SB3 class of ``algo`` (one of :data:`ALGORITHMS`); imports SB3 lazily."""
    name = algo.lower()
    if name not in ALGORITHMS:
        raise CheckpointError(f"unknown algorithm {algo!r}; valid: {', '.join(ALGORITHMS)}")
    import stable_baselines3 as sb3

    return {"ppo": sb3.PPO, "sac": sb3.SAC, "td3": sb3.TD3}[name]


@dataclass(frozen=True)
class RLEnvConfig:
    """Everything that defines the env a policy is trained on (and that the agent must redo).

    Attributes:
        scenario: named scenario of PandaILC-v0.
        env_kwargs: further keyword arguments of :class:`~panda_ilc_env.env.PandaILCEnv`
            (e.g. ``{"duration": 2.0}``); must be JSON-serialisable.
        filter: ``"none"`` or ``"dhi-cbf"`` (the filter runs at the plant rate under the
            decision-rate wrapper).
        filter_kwargs: keyword arguments of ``safety_filter.DHICBFSafetyFilter``.
        repeat: plant steps per decision (1 ms each).
        features: feed :class:`~panda_ilc_env.wrappers.FeatureMap` features (True) or the raw
            observation (False).
    """

    scenario: str = "paper"
    env_kwargs: Mapping[str, Any] = field(default_factory=dict)
    filter: str = "none"
    filter_kwargs: Mapping[str, Any] = field(default_factory=dict)
    repeat: int = 20
    features: bool = True

    def __post_init__(self) -> None:
        if self.filter not in FILTERS:
            raise CheckpointError(f"unknown filter {self.filter!r}; valid: {', '.join(FILTERS)}")
        if isinstance(self.repeat, bool) or not isinstance(self.repeat, int) or self.repeat < 1:
            raise CheckpointError(f"repeat must be an integer >= 1, got {self.repeat!r}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        d = asdict(self)
        d["env_kwargs"] = dict(self.env_kwargs)
        d["filter_kwargs"] = dict(self.filter_kwargs)
        return d

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> RLEnvConfig:
        """Inverse of :meth:`to_dict`; unknown keys are an error."""
        known = {f for f in cls.__dataclass_fields__}
        extra = set(data) - known
        if extra:
            raise CheckpointError(
                f"unknown env config keys {sorted(extra)}; valid: {sorted(known)}"
            )
        return cls(**dict(data))


def wrap_filter(env: gym.Env[Any, Any], name: str, kwargs: Mapping[str, Any]) -> gym.Env[Any, Any]:
    """Put the named safety filter on ``env`` at the plant rate (``"none"`` returns ``env``)."""
    if name == "none":
        return env
    if name == "dhi-cbf":
        try:
            from safety_filter import DHICBFSafetyFilter
        except ImportError as exc:
            raise CheckpointError(
                f"filter 'dhi-cbf' needs safety_filter.DHICBFSafetyFilter, which cannot be "
                f"imported ({exc}); use filter='none'"
            ) from exc
        return DHICBFSafetyFilter(env, **dict(kwargs))
    raise CheckpointError(f"unknown filter {name!r}; valid: {', '.join(FILTERS)}")


def make_rl_env(config: RLEnvConfig) -> gym.Env[Any, Any]:
    """The training env of ``config``: features(normalised action(decision rate(filter(env))))."""
    env: gym.Env[Any, Any] = PandaILCEnv(config.scenario, **dict(config.env_kwargs))
    env = wrap_filter(env, config.filter, config.filter_kwargs)
    env = DecisionRate(env, config.repeat)
    env = NormalizedAction(env)
    if config.features:
        env = TrackingFeatures(env)
    return env


class PolicyAgent:
    """Run any policy trained at a lower decision rate on the 1 kHz env (the common protocol).

    Every ``repeat`` steps (at steps 0, repeat, 2·repeat, ...) the current observation goes
    through the feature map (if ``features``), then ``normalize`` (if given), then ``policy``,
    which returns a normalised action in [-1, 1]; it is mapped onto ``[torque_low,
    torque_high]`` (N·m) and held for the next ``repeat`` steps.

    Args:
        policy: callable from the (featured, normalised) observation to an action in [-1, 1].
        repeat: plant steps per decision.
        torque_low, torque_high: the torque box (N·m) the actions were trained against.
        features: whether the policy expects :class:`~panda_ilc_env.wrappers.FeatureMap` input.
        normalize: optional observation normaliser (e.g. ``VecNormalize.normalize_obs``).
        obs_size: the policy's input size, checked against the env at each iteration start.
    """

    def __init__(
        self,
        policy: Callable[[NDArray[Any]], NDArray[Any]],
        *,
        repeat: int,
        torque_low: NDArray[np.floating[Any]] | float,
        torque_high: NDArray[np.floating[Any]] | float,
        features: bool = True,
        normalize: Callable[[NDArray[Any]], NDArray[Any]] | None = None,
        obs_size: int | None = None,
    ) -> None:
        if isinstance(repeat, bool) or not isinstance(repeat, int | np.integer) or repeat < 1:
            raise ValueError(f"repeat must be an integer >= 1 (plant steps), got {repeat!r}")
        self.policy = policy
        self.repeat = int(repeat)
        self.torque_low = np.atleast_1d(np.asarray(torque_low, dtype=np.float64)).copy()
        self.torque_high = np.atleast_1d(np.asarray(torque_high, dtype=np.float64)).copy()
        if (self.torque_low >= self.torque_high).any():
            raise ValueError(f"torque_low {self.torque_low} must be below torque_high")
        self.features = bool(features)
        self.normalize = normalize
        self.obs_size = obs_size
        self._feature_map: FeatureMap | None = None
        self._held: NDArray[np.float64] | None = None
        self.decisions = 0

    def start_iteration(self, env: gym.Env[Any, Any]) -> None:
        """Check the env fits the policy and forget the held torque."""
        u: Any = env.unwrapped
        n = int(u.n_joints)
        if self.torque_low.size not in (1, n):
            raise CheckpointError(
                f"the policy controls {self.torque_low.size} joint(s); this env controls {n} "
                f"(joints {u.joint_ids})"
            )
        if self.features:
            self._feature_map = FeatureMap.from_env(env)
            size = self._feature_map.size
        else:
            self._feature_map = None
            size = int(np.prod(u.observation_space.shape))
        if self.obs_size is not None and size != self.obs_size:
            raise CheckpointError(
                f"the policy expects {self.obs_size} inputs; this env gives {size} (joints "
                f"{u.joint_ids}, preview_steps {u.preview_steps}): use the scenario's joint "
                "count and preview steps it was trained with"
            )
        self._held = None
        self.decisions = 0

    def decide(self, observation: NDArray[np.floating[Any]]) -> NDArray[np.float64]:
        """Torque (N·m) the policy chooses for this observation (no holding)."""
        x: NDArray[Any] = np.asarray(observation)
        if self._feature_map is not None:
            x = self._feature_map(x)
        if self.normalize is not None:
            x = self.normalize(x)
        return action_to_torque(self.policy(x), self.torque_low, self.torque_high)

    def act(self, observation: NDArray[np.float32], step: int) -> NDArray[np.float64]:
        """Torque (N·m) for step ``step``: a new decision every ``repeat`` steps, else held."""
        if self._held is None or step % self.repeat == 0:
            self._held = self.decide(observation)
            self.decisions += 1
        return self._held.copy()

    def end_iteration(self, env: gym.Env[Any, Any], metrics: Mapping[str, float]) -> None:
        """RL policies do not learn between iterations: nothing to do."""


class SB3Agent(PolicyAgent):
    """A trained SB3 model (PPO, SAC or TD3) as an agent; build it with :meth:`load`.

    Args:
        model: the SB3 model.
        config: the env/wrapper settings it was trained under.
        torque_low, torque_high: the torque box (N·m) of its training env.
        normalizer: frozen ``VecNormalize`` whose observation statistics are applied, or None.
        deterministic: use the policy's mean action (True) or sample from it.
        metadata: the checkpoint's ``config.json`` contents.
    """

    def __init__(
        self,
        model: Any,
        config: RLEnvConfig,
        *,
        torque_low: NDArray[np.floating[Any]] | float,
        torque_high: NDArray[np.floating[Any]] | float,
        normalizer: Any = None,
        deterministic: bool = True,
        metadata: Mapping[str, Any] | None = None,
    ) -> None:
        self.model = model
        self.config = config
        self.normalizer = normalizer
        self.deterministic = bool(deterministic)
        self.metadata = dict(metadata or {})
        super().__init__(
            self._predict,
            repeat=config.repeat,
            torque_low=torque_low,
            torque_high=torque_high,
            features=config.features,
            normalize=None if normalizer is None else normalizer.normalize_obs,
            obs_size=int(np.prod(model.observation_space.shape)),
        )

    def _predict(self, x: NDArray[Any]) -> NDArray[Any]:
        action, _ = self.model.predict(x, deterministic=self.deterministic)
        return np.asarray(action)

    @property
    def algorithm(self) -> str:
        """``"ppo"``, ``"sac"`` or ``"td3"``."""
        return str(self.metadata.get("algo", type(self.model).__name__.lower()))

    @classmethod
    def load(cls, path: str | Path, *, deterministic: bool = True, device: str = "cpu") -> SB3Agent:
        """Load a checkpoint directory (or its ``model.zip``) written by ``scripts.train_rl``.

        Raises:
            CheckpointError: missing files, an unknown algorithm, or an inconsistent config.
        """
        p = Path(path)
        root = p.parent if p.suffix == ".zip" else p
        cfg_path = root / CONFIG_NAME
        model_path = root / MODEL_NAME
        for f in (cfg_path, model_path):
            if not f.is_file():
                raise CheckpointError(
                    f"{f} not found: a checkpoint directory holds {MODEL_NAME}, {CONFIG_NAME} "
                    f"and optionally {NORMALIZER_NAME}"
                )
        meta = json.loads(cfg_path.read_text())
        try:
            algo = meta["algo"]
            env_cfg = RLEnvConfig.from_dict(meta["env"])
            low = np.asarray(meta["torque_low"], dtype=np.float64)
            high = np.asarray(meta["torque_high"], dtype=np.float64)
        except KeyError as exc:
            raise CheckpointError(f"{cfg_path} lacks the key {exc}") from None
        model = algorithm_class(algo).load(str(model_path), device=device)
        normalizer = None
        norm_path = root / NORMALIZER_NAME
        if meta.get("normalize", False):
            if not norm_path.is_file():
                raise CheckpointError(f"{cfg_path} says normalize=true but {norm_path} is missing")
            # Our own checkpoint files (VecNormalize.save pickles the stats without the env).
            with norm_path.open("rb") as fh:
                normalizer = pickle.load(fh)
            normalizer.training = False
            normalizer.norm_reward = False
        return cls(
            model,
            env_cfg,
            torque_low=low,
            torque_high=high,
            normalizer=normalizer,
            deterministic=deterministic,
            metadata=meta,
        )
