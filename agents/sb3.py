"""Stable-Baselines3 policies as agents of the common protocol, and the RL training env.

A policy is trained on a lower decision rate (see :mod:`panda_ilc_env.wrappers`)::

    TrackingFeatures(NormalizedAction(DecisionRate([DHICBFSafetyFilter](PandaILCEnv), repeat)))
    -> Monitor -> DummyVecEnv / SubprocVecEnv -> VecNormalize

and run by :class:`SB3Agent` directly on the 1 kHz env (plain or filtered), the way MFIPC runs:
every ``repeat`` plant steps the agent maps the current observation through the same features and
the same frozen normalisation statistics, asks the model for a deterministic action in [-1, 1]
(a numpy forward pass of its weights where :mod:`agents.numpy_policy` covers the policy, else
``model.predict``), maps it onto the torque box it was trained with, and holds that torque until
the next decision. Its torques at 1 kHz therefore equal those of the training chain in evaluation
mode (to float32 rounding with the numpy pass).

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
from typing import Any, Literal

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from agents.loop import CompiledDecisionRate
from agents.numpy_policy import numpy_policy
from agents.residual import FORMULATIONS, ResidualAction, ResidualLaw
from panda_ilc_env.env import PandaILCEnv
from panda_ilc_env.errors import PandaILCError
from panda_ilc_env.wrappers import (
    REWARDS,
    FeatureMap,
    NormalizedAction,
    TaskSampler,
    TrackingFeatures,
    TrackingReward,
    action_to_torque,
    random_task,
)

__all__ = [
    "ALGORITHMS",
    "CONFIG_NAME",
    "FILTERS",
    "FORWARDS",
    "MODEL_NAME",
    "NORMALIZER_NAME",
    "TASK_SETS",
    "TRAIN_SCENARIOS",
    "CheckpointError",
    "Forward",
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
"""The filters of :data:`agents.registry.FILTERS` that can sit under the decision-rate wrapper
during training."""

TASK_SETS = ("fixed", "mixed")
"""Training tasks: the config's scenario only, or a mix of library scenarios and random ones."""

TRAIN_SCENARIOS = ("paper", "moving_boundary", "conflict_at_start", "no_conflict")
"""Library scenarios of the ``"mixed"`` task set (``two_sided`` is kept for evaluation)."""

Forward = Literal["auto", "numpy", "predict"]
FORWARDS: tuple[str, ...] = ("auto", "numpy", "predict")
"""How :class:`SB3Agent` runs the network: ``"numpy"`` (:mod:`agents.numpy_policy`, the same
action to float32 rounding, about 30x faster per decision), ``"predict"`` (``model.predict``),
``"auto"`` (numpy where it covers the policy, else predict)."""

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
        formulation: what the action is (:data:`agents.residual.FORMULATIONS`): the full
            torque (``"torque"``), a correction on a PD tracker (``"residual_pd"``) or an
            ILC-like correction on the previous iteration's torque (``"iteration_residual"``).
        residual_scale: half-width s of the residual box (None: the formulation's default,
            :data:`agents.residual.DEFAULT_RESIDUAL_SCALE`); unused for ``"torque"``.
        reward: ``"env"`` (the env's quadratic reward) or ``"log_error"``
            (:class:`~panda_ilc_env.wrappers.TrackingReward`).
        tasks: ``"fixed"`` (``scenario`` only) or ``"mixed"``: each drawn task is, with
            probability 1/2, one of :data:`TRAIN_SCENARIOS`, else
            :func:`~panda_ilc_env.wrappers.random_task` (training only; evaluation runs on a
            named task).
        iterations_per_task: ILC iterations on each drawn task (``"mixed"`` only).
        memory_features: feed the iteration-memory features (``prev_input``, ``prev_error``,
            its previews); off for a policy trained on first iterations only, which would
            otherwise see them leave its training distribution on later iterations.
    """

    scenario: str = "paper"
    env_kwargs: Mapping[str, Any] = field(default_factory=dict)
    filter: str = "none"
    filter_kwargs: Mapping[str, Any] = field(default_factory=dict)
    repeat: int = 20
    features: bool = True
    formulation: str = "torque"
    residual_scale: float | None = None
    reward: str = "env"
    tasks: str = "fixed"
    iterations_per_task: int = 1
    memory_features: bool = True

    def __post_init__(self) -> None:
        if self.filter not in FILTERS:
            raise CheckpointError(f"unknown filter {self.filter!r}; valid: {', '.join(FILTERS)}")
        for name, value, valid in (
            ("formulation", self.formulation, FORMULATIONS),
            ("reward", self.reward, REWARDS),
            ("tasks", self.tasks, TASK_SETS),
        ):
            if value not in valid:
                raise CheckpointError(f"unknown {name} {value!r}; valid: {', '.join(valid)}")
        if (
            isinstance(self.iterations_per_task, bool)
            or not isinstance(self.iterations_per_task, int)
            or self.iterations_per_task < 1
        ):
            raise CheckpointError(
                f"iterations_per_task must be an integer >= 1, got {self.iterations_per_task!r}"
            )
        if self.residual_scale is not None and not self.residual_scale > 0:
            raise CheckpointError(f"residual_scale must be > 0, got {self.residual_scale!r}")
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

    def law(self) -> ResidualLaw | None:
        """The residual law of the formulation (None for ``"torque"``)."""
        if self.formulation == "torque":
            return None
        return ResidualLaw(self.formulation, self.residual_scale)


def wrap_filter(env: gym.Env[Any, Any], name: str, kwargs: Mapping[str, Any]) -> gym.Env[Any, Any]:
    """Put the named safety filter of :data:`agents.registry.FILTERS` on ``env`` at the plant
    rate (``"none"`` returns ``env``); ``name`` must be one of :data:`FILTERS`."""
    from agents.errors import ComponentUnavailableError
    from agents.registry import make_filter

    if name not in FILTERS:
        raise CheckpointError(f"unknown filter {name!r}; valid: {', '.join(FILTERS)}")
    try:
        return make_filter(name, env, **dict(kwargs))
    except ComponentUnavailableError as exc:
        raise CheckpointError(f"{exc}; use filter='none'") from exc


def _draw_task(config: RLEnvConfig, rng: np.random.Generator) -> gym.Env[Any, Any]:
    """One filtered env of the ``"mixed"`` task set."""
    kw = dict(config.env_kwargs)
    if rng.random() < 0.5:
        scenario = TRAIN_SCENARIOS[int(rng.integers(len(TRAIN_SCENARIOS)))]
        env: gym.Env[Any, Any] = PandaILCEnv(scenario, **kw)
    else:
        duration = float(kw.pop("duration", 10.0))
        env = PandaILCEnv("paper", **{**kw, **random_task(rng, duration)})
    return wrap_filter(env, config.filter, config.filter_kwargs)


def make_rl_env(config: RLEnvConfig, seed: int = 0) -> gym.Env[Any, Any]:
    """The training env of ``config``::

        features(normalised action(decision rate([log-error reward](
            [residual law](filter(env | task sampler))))))

    ``seed`` seeds the task draws of ``tasks="mixed"`` until the first seeded reset.
    """
    env: gym.Env[Any, Any]
    if config.tasks == "mixed":
        env = TaskSampler(
            lambda rng: _draw_task(config, rng), config.iterations_per_task, seed=seed
        )
    else:
        env = PandaILCEnv(config.scenario, **dict(config.env_kwargs))
        env = wrap_filter(env, config.filter, config.filter_kwargs)
    law = config.law()
    if law is not None:
        env = ResidualAction(env, law)
    if config.reward == "log_error":
        env = TrackingReward(env)
    # the held plant steps run compiled where the chain allows (the same numbers)
    env = CompiledDecisionRate(env, config.repeat)
    env = NormalizedAction(env)
    if config.features:
        env = TrackingFeatures(env, memory=config.memory_features)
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
        memory_features: whether those features include the iteration memory.
        normalize: optional observation normaliser (e.g. ``VecNormalize.normalize_obs``).
        obs_size: the policy's input size, checked against the env at each iteration start.
        law: a residual law (:class:`agents.residual.ResidualLaw`): the mapped action is then
            the held residual and the torque is ``law(obs, step, residual)`` at every plant
            step; ``torque_low`` / ``torque_high`` are the law's box.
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
        law: ResidualLaw | None = None,
        memory_features: bool = True,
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
        self.memory_features = bool(memory_features)
        self.normalize = normalize
        self.obs_size = obs_size
        self.law = law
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
            self._feature_map = FeatureMap.from_env(env, self.memory_features)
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
        if self.law is not None:
            self.law.start(env)

    def decide(self, observation: NDArray[np.floating[Any]]) -> NDArray[np.float64]:
        """The mapped action for this observation (no holding): the torque (N·m), or the
        residual when a ``law`` is set."""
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
        if self.law is not None:
            return self.law(observation, step, self._held)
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
        forward: how the network runs (:data:`FORWARDS`); :attr:`forward` and
            :attr:`forward_reason` say which and why.

    Raises:
        CheckpointError: ``forward="numpy"`` for a policy the numpy pass does not cover, or an
            unknown ``forward``.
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
        forward: Forward = "auto",
    ) -> None:
        self.model = model
        self.config = config
        self.normalizer = normalizer
        self.deterministic = bool(deterministic)
        self.metadata = dict(metadata or {})
        if forward not in FORWARDS:
            raise CheckpointError(f"unknown forward {forward!r}; valid: {', '.join(FORWARDS)}")
        fast, why = (None, "model.predict was asked for")
        if forward != "predict":
            fast, why = numpy_policy(model, self.deterministic)
            if fast is None and forward == "numpy":
                raise CheckpointError(f'forward="numpy": {why}; use forward="auto" or "predict"')
        self.forward: str = "numpy" if fast is not None else "predict"
        """How the network runs: ``"numpy"`` or ``"predict"``."""
        self.forward_reason: str = why
        """What runs it, or why not the numpy pass."""
        super().__init__(
            self._predict if fast is None else fast,
            repeat=config.repeat,
            torque_low=torque_low,
            torque_high=torque_high,
            features=config.features,
            normalize=None if normalizer is None else normalizer.normalize_obs,
            obs_size=int(np.prod(model.observation_space.shape)),
            law=config.law(),
            memory_features=config.memory_features,
        )

    def _predict(self, x: NDArray[Any]) -> NDArray[Any]:
        action, _ = self.model.predict(x, deterministic=self.deterministic)
        return np.asarray(action)

    @property
    def algorithm(self) -> str:
        """``"ppo"``, ``"sac"`` or ``"td3"``."""
        return str(self.metadata.get("algo", type(self.model).__name__.lower()))

    @classmethod
    def load(
        cls,
        path: str | Path,
        *,
        deterministic: bool = True,
        device: str = "cpu",
        forward: Forward = "auto",
    ) -> SB3Agent:
        """Load a checkpoint directory (or its ``model.zip``) written by ``scripts.train_rl``
        (``forward``: how the network runs, :data:`FORWARDS`).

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
            # The box the [-1, 1] action maps onto (the residual's for residual formulations);
            # older checkpoints only have the torque box, which is the same thing for them.
            low = np.asarray(meta.get("action_low", meta["torque_low"]), dtype=np.float64)
            high = np.asarray(meta.get("action_high", meta["torque_high"]), dtype=np.float64)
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
            forward=forward,
        )
