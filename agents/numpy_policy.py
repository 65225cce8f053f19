"""The deterministic action of a Stable-Baselines3 policy as a numpy forward pass.

``model.predict(obs, deterministic=True)`` of a small MLP costs about 190 µs per call, mostly
torch's per-call overhead (the network itself is a few 64-wide layers); the same arithmetic in
float32 numpy costs a few µs. :func:`numpy_policy` builds that forward pass from the model's own
weights (views of its CPU parameters, so training in place keeps it current) for the policies it
covers, and says why for the others:

* PPO / A2C (``ActorCriticPolicy``): flattened observation, the actor's MLP
  (``mlp_extractor.policy_net``), ``action_net``; the Gaussian's mean, clipped into the action
  space (SB3 clips when it does not squash).
* SAC (``SACPolicy``): the actor's ``latent_pi`` and ``mu``; ``tanh`` (the squashed Gaussian's
  mode), then rescaled from [-1, 1] onto the action space (``unscale_action``).
* TD3 (``TD3Policy``): the actor's ``mu`` (ending in ``tanh``), rescaled onto the action space.

Covered layers: ``Linear``, ``ReLU``, ``Tanh``, ``LeakyReLU``, ``ELU``, ``Identity``. Not covered
(``model.predict`` runs): stochastic actions (``deterministic=False``), gSDE (``use_sde``),
features extractors other than ``FlattenExtractor`` (CNNs, dict observations), non-Box spaces,
parameters on a GPU, and any other layer. The observation goes in as SB3 feeds it (reshaped to
the observation space, cast to float32); the result equals ``predict`` to float32 rounding (the
matrix products sum in another order: tested to 1e-5 on the shipped checkpoints).
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agents.errors import AgentError

__all__ = ["NumpyPolicy", "UnsupportedPolicy", "numpy_policy"]

Array = NDArray[np.float32]


class UnsupportedPolicy(AgentError):
    """The policy is not one :func:`numpy_policy` covers (the message says what is not)."""


def _relu(x: Array) -> Array:
    return np.maximum(x, np.float32(0.0))


def _identity(x: Array) -> Array:
    return x


def _leaky_relu(x: Array, slope: np.float32) -> Array:
    return np.where(x >= 0, x, slope * x)


def _elu(x: Array, alpha: np.float32) -> Array:
    return np.where(x > 0, x, alpha * np.expm1(x))


def _activation(module: Any) -> Callable[[Array], Array] | None:
    """The numpy function of an activation module, or None for one not covered."""
    from torch import nn

    if isinstance(module, nn.ReLU):
        return _relu
    if isinstance(module, nn.Tanh):
        return np.tanh
    if isinstance(module, nn.Identity):
        return _identity
    # partials of module functions, not lambdas: the policy pickles (process pools)
    if isinstance(module, nn.LeakyReLU):
        return functools.partial(_leaky_relu, slope=np.float32(module.negative_slope))
    if isinstance(module, nn.ELU):
        return functools.partial(_elu, alpha=np.float32(module.alpha))
    return None


class NumpyPolicy:
    """A deterministic MLP policy in float32 numpy: ``ops`` in order (``("linear", W, b)``
    computes ``W x + b``; ``("act", f)`` applies ``f``), then ``tanh`` if ``squash``, then the
    map onto ``[low, high]`` (``rescale``: from [-1, 1], as SB3's ``unscale_action``; else a
    clip into the box).

    Call it with one observation (the observation space's shape); it returns the action as
    ``model.predict`` does (float32, the action space's shape).
    """

    def __init__(
        self,
        ops: Sequence[tuple[Any, ...]],
        *,
        obs_shape: tuple[int, ...],
        action_shape: tuple[int, ...],
        low: NDArray[Any],
        high: NDArray[Any],
        squash: bool,
        rescale: bool,
    ) -> None:
        self.ops = tuple(ops)
        self.obs_shape = obs_shape
        self.obs_size = int(np.prod(obs_shape))
        self.action_shape = action_shape
        self.low = np.asarray(low, dtype=np.float32)
        self.high = np.asarray(high, dtype=np.float32)
        self.squash = squash
        self.rescale = rescale

    def __call__(self, observation: NDArray[Any]) -> Array:
        """The deterministic action (float32) for one observation."""
        x = np.asarray(observation)
        if x.size != self.obs_size:
            raise ValueError(
                f"the policy takes an observation of shape {self.obs_shape}, got {x.shape}"
            )
        # as SB3: reshaped to the space, then .float() (float32), then flattened
        h = x.reshape(self.obs_size).astype(np.float32)
        for op in self.ops:
            if op[0] == "linear":
                h = op[1] @ h + op[2]
            else:
                h = op[1](h)
        if self.squash:
            h = np.tanh(h)
        h = h.reshape(self.action_shape)
        if self.rescale:
            return self.low + (np.float32(0.5) * (h + np.float32(1.0)) * (self.high - self.low))
        return np.clip(h, self.low, self.high)


def _ops(modules: Sequence[Any], where: str) -> list[tuple[Any, ...]]:
    """The ops of a sequence of torch modules (Linear and covered activations)."""
    from torch import nn

    ops: list[tuple[Any, ...]] = []
    for m in modules:
        if isinstance(m, nn.Sequential):
            ops.extend(_ops(list(m), where))
        elif isinstance(m, nn.Linear):
            w, b = m.weight, m.bias
            if w.device.type != "cpu":
                raise UnsupportedPolicy(f"{where}: parameters on {w.device}, not the CPU")
            # views of the parameters (not copies): an in-place training step shows here too
            wn = w.detach().numpy()
            bn = np.zeros(wn.shape[0], np.float32) if b is None else b.detach().numpy()
            if wn.dtype != np.float32:
                raise UnsupportedPolicy(f"{where}: {wn.dtype} parameters (SB3 runs float32)")
            ops.append(("linear", wn, bn))
        else:
            f = _activation(m)
            if f is None:
                raise UnsupportedPolicy(f"{where}: layer {type(m).__name__} is not covered")
            ops.append(("act", f))
    return ops


def _flatten_only(extractor: Any, where: str) -> None:
    from stable_baselines3.common.torch_layers import FlattenExtractor

    if type(extractor) is not FlattenExtractor:
        raise UnsupportedPolicy(
            f"{where}: features extractor {type(extractor).__name__} (only FlattenExtractor)"
        )


def _build(model: Any) -> NumpyPolicy:
    from gymnasium import spaces
    from stable_baselines3.common.distributions import (
        DiagGaussianDistribution,
        SquashedDiagGaussianDistribution,
    )
    from stable_baselines3.common.policies import ActorCriticPolicy
    from stable_baselines3.sac.policies import SACPolicy
    from stable_baselines3.td3.policies import TD3Policy

    policy = model.policy
    name = type(policy).__name__
    obs_space, act_space = policy.observation_space, policy.action_space
    if not isinstance(obs_space, spaces.Box) or not isinstance(act_space, spaces.Box):
        raise UnsupportedPolicy(f"{name}: non-Box spaces ({obs_space}, {act_space})")
    if getattr(policy, "use_sde", False) or getattr(getattr(policy, "actor", None), "use_sde", 0):
        raise UnsupportedPolicy(f"{name}: gSDE (use_sde=True)")
    if isinstance(policy, ActorCriticPolicy):
        if type(policy.action_dist) is not DiagGaussianDistribution:
            raise UnsupportedPolicy(f"{name}: {type(policy.action_dist).__name__} actions")
        _flatten_only(policy.pi_features_extractor, name)
        modules = [policy.mlp_extractor.policy_net, policy.action_net]
        squash = False
    elif isinstance(policy, SACPolicy):
        actor = policy.actor
        if type(actor.action_dist) is not SquashedDiagGaussianDistribution:
            raise UnsupportedPolicy(f"{name}: {type(actor.action_dist).__name__} actions")
        _flatten_only(actor.features_extractor, name)
        modules = [actor.latent_pi, actor.mu]
        squash = True  # the squashed Gaussian's mode: tanh of its mean
    elif isinstance(policy, TD3Policy):
        _flatten_only(policy.actor.features_extractor, name)
        modules = [policy.actor.mu]  # ends in tanh
        squash = False
    else:
        raise UnsupportedPolicy(f"policy {name} (covered: PPO/A2C, SAC, TD3 MLP policies)")
    return NumpyPolicy(
        _ops(modules, name),
        obs_shape=tuple(obs_space.shape),
        action_shape=tuple(act_space.shape),
        low=act_space.low,
        high=act_space.high,
        squash=squash,
        rescale=bool(policy.squash_output),
    )


def numpy_policy(model: Any, deterministic: bool = True) -> tuple[NumpyPolicy | None, str]:
    """The numpy forward pass of SB3 ``model``'s deterministic action, or None; and why not /
    what it is (for messages and reports)."""
    if not deterministic:
        return None, "stochastic actions (deterministic=False) are sampled by model.predict"
    try:
        return _build(model), f"numpy forward pass of {type(model.policy).__name__}"
    except UnsupportedPolicy as exc:
        return None, f"not covered by the numpy forward pass: {exc}"
