"""The component registry: every named agent, safety filter and scenario the scripts and the
``panda-ilc`` command know, with a one-line description, a factory and its availability here.

::

    from agents.registry import AGENTS, FILTERS, SCENARIOS, available, make_agent, make_filter

    env = make_filter("dhi-cbf", make_env("paper"))
    agent = make_agent("mfipc", env)
    ok, why = available(AGENTS["rl-td3_raw"])   # (False, "needs stable_baselines3 ...") on a
                                               # core-only install

Factories import their component only when they are called, so listing the registry imports
neither a component's optional dependency (stable-baselines3, torch) nor the component itself;
:func:`available` checks an optional dependency with :func:`importlib.util.find_spec`.

Agents are built as ``spec.build(env, seed, **options)`` (the options are keyword arguments of
the agent's class), filters as ``spec.build(env, seed, **options)`` returning the wrapped env
(``"none"`` returns ``env``), scenarios as ``spec.build(seed, **env_kwargs)`` returning a
:class:`~panda_ilc_env.PandaILCEnv`; ``seed`` is the trial seed, which no built-in component uses
at build time (the env is seeded by its first reset).
"""

from __future__ import annotations

import importlib
import importlib.util
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import gymnasium as gym

from agents.errors import (
    ComponentUnavailableError,
    IncompatibleComponentError,
    UnknownComponentError,
)

__all__ = [
    "AGENTS",
    "CHECKPOINTS",
    "FILTERS",
    "SCENARIOS",
    "ComponentKind",
    "ComponentSpec",
    "available",
    "get",
    "make_agent",
    "make_env",
    "make_filter",
]

ComponentKind = Literal["agent", "filter", "scenario"]

CHECKPOINTS = Path(__file__).resolve().parent.parent / "checkpoints"
"""Directory whose ``**/model.zip`` SB3 checkpoints become the ``rl-<dir>`` agents."""


def _nothing() -> None:
    """The probe of a component that needs nothing."""


@dataclass(frozen=True)
class ComponentSpec:
    """A named component: ``build(env, seed, **options)`` makes it (see the module docstring)."""

    name: str
    description: str
    build: Callable[..., Any]
    probe: Callable[[], None] = _nothing
    """Raises (ImportError, AttributeError, ...) if the component cannot be built here."""
    requires: tuple[str, ...] = ()
    """Top-level modules of optional dependencies the component imports only when it is built
    (e.g. ``stable_baselines3``); :func:`available` checks each with ``find_spec``."""
    extra: str = ""
    """The pyproject extra that installs :attr:`requires` (named in the "not available" reason)."""
    details: str = ""
    """A short note ``panda-ilc list`` shows next to the description (a scenario's joints)."""


def _attr(module: str, name: str) -> Any:
    return getattr(importlib.import_module(module), name)


def _probe(module: str, name: str) -> Callable[[], None]:
    def probe() -> None:
        _attr(module, name)

    return probe


def _agent(name: str, description: str, cls: str, **fixed: Any) -> ComponentSpec:
    """An agent of :mod:`agents` (class ``cls``) with the keyword arguments ``fixed``."""

    def build(env: gym.Env[Any, Any], seed: int | None = None, **options: Any) -> Any:
        return _attr("agents", cls)(env, **{**fixed, **options})

    return ComponentSpec(name, description, build, _probe("agents", cls))


def _wrapper(name: str, description: str, **fixed: Any) -> ComponentSpec:
    """:class:`safety_filter.DHICBFSafetyFilter` with the keyword arguments ``fixed``."""

    def build(env: gym.Env[Any, Any], seed: int | None = None, **options: Any) -> Any:
        return _attr("safety_filter", "DHICBFSafetyFilter")(env, **{**fixed, **options})

    return ComponentSpec(name, description, build, _probe("safety_filter", "DHICBFSafetyFilter"))


def _core(name: str, description: str, module: str, factory: str, **fixed: Any) -> ComponentSpec:
    """A filter core made by ``module.factory(**fixed, **options)`` behind the generic wrapper."""

    def build(env: gym.Env[Any, Any], seed: int | None = None, **options: Any) -> Any:
        core = _attr(module, factory)(**{**fixed, **options})
        return _attr("safety_filter", "SafetyFilterWrapper")(env, core)

    return ComponentSpec(name, description, build, _probe(module, factory))


def _checkpoint(ckpt: Path) -> ComponentSpec:
    """The SB3 checkpoint directory ``ckpt`` as agent ``rl-<dir>``, loaded when built."""
    stem = ckpt.relative_to(CHECKPOINTS).as_posix().replace("/", "-") or "model"

    def build(env: gym.Env[Any, Any], seed: int | None = None, **options: Any) -> Any:
        sb3 = importlib.import_module("agents.sb3")
        try:
            agent = sb3.SB3Agent.load(ckpt, **options)
            # start_iteration is where SB3Agent checks the joint count and the observation size
            # against the env; calling it here makes a mismatch a build-time finding.
            agent.start_iteration(env)
        except sb3.CheckpointError as exc:
            raise IncompatibleComponentError(f"checkpoint {ckpt.name}: {exc}") from exc
        return agent

    return ComponentSpec(
        f"rl-{stem}",
        f"SB3 checkpoint {ckpt.relative_to(CHECKPOINTS.parent).as_posix()}",
        build,
        _probe("agents.sb3", "SB3Agent"),
        requires=("stable_baselines3", "torch"),
        extra="rl",
    )


def _checkpoints() -> list[ComponentSpec]:
    root = CHECKPOINTS
    return (
        [_checkpoint(p.parent) for p in sorted(root.glob("**/model.zip"))] if root.is_dir() else []
    )


def _scenario(name: str, description: str, details: str) -> ComponentSpec:
    def build(seed: int | None = None, **env_kwargs: Any) -> Any:
        return _attr("panda_ilc_env", "PandaILCEnv")(name, **env_kwargs)

    return ComponentSpec(name, description, build, details=details)


def _scenarios() -> list[ComponentSpec]:
    from panda_ilc_env import SCENARIOS as library

    return [
        _scenario(
            name,
            s.description,
            f"joints {','.join(str(j) for j in s.joints)}, {s.duration:g} s",
        )
        for name, s in library.items()
    ]


def _zero(env: gym.Env[Any, Any], seed: int | None = None, **options: Any) -> Any:
    return _attr("agents.callable", "ZeroAgent")(env, **options)


def _no_filter(env: gym.Env[Any, Any], seed: int | None = None, **options: Any) -> Any:
    return env


AGENTS: dict[str, ComponentSpec] = {
    s.name: s
    for s in (
        ComponentSpec("zero", "zero torque (needs nothing)", _zero),
        _agent("pd", "PD tracker of the reference, no learning", "PDAgent"),
        _agent("mfipc-paper", "MFIPC, paper-literal (Table I)", "MFIPCAgent", variant="paper"),
        _agent("mfipc", "MFIPC, the variant that converges on this plant", "MFIPCAgent"),
        _agent(
            "mfipc-safe",
            "MFIPC (converging variant) learning y_d clipped into the bounds",
            "MFIPCAgent",
            target="safe",
        ),
        _agent(
            "mfipc-feasible",
            "MFIPC (converging variant) learning the torque-feasible target (clipped y_d, "
            "rounded corners)",
            "MFIPCAgent",
            target="feasible",
        ),
        _agent("ilc", "classical P-type ILC (phase lead, zero-phase Q-filter)", "ILCAgent"),
        _agent(
            "ilc-safe",
            "classical P-type ILC learning y_d clipped into the bounds",
            "ILCAgent",
            target="safe",
        ),
        _agent(
            "ilc-feasible",
            "classical P-type ILC learning the torque-feasible target",
            "ILCAgent",
            target="feasible",
        ),
        # Ablations (docs/method_mfipc.md): the targets named explicitly whatever the default is
        _agent("mfipc-ff", "MFIPC's lead without the PD loop", "MFIPCAgent", feedback=False),
        _agent(
            "mfipc-frozen",
            "MFIPC (converging variant) with the PPD estimator frozen at Ψ̂_1",
            "MFIPCAgent",
            estimator="frozen",
        ),
        _agent("mfipc-desired", "MFIPC learning y_d itself", "MFIPCAgent", target="desired"),
        _agent(
            "mfipc-feasible-noff",
            "MFIPC, feasible target without its exit-corner torque pulses",
            "MFIPCAgent",
            target="feasible",
            inertial_feedforward=False,
        ),
        _agent(
            "mfipc-feasible-ffall",
            "MFIPC, feasible target with J·ÿ_target everywhere (entry corners too)",
            "MFIPCAgent",
            target="feasible",
            inertial_feedforward=True,
        ),
        _agent(
            "mfipc-feasible-raw",
            "MFIPC, feasible target with the exit pulses unsmoothed (torque steps)",
            "MFIPCAgent",
            target="feasible",
            feedforward_cutoff=None,
        ),
        _agent(
            "ilc-desired", "classical P-type ILC learning y_d itself", "ILCAgent", target="desired"
        ),
        _agent("pd-desired", "PD tracker of y_d itself", "PDAgent", target="desired"),
        _agent(
            "pd-feasible", "PD tracker of the torque-feasible target", "PDAgent", target="feasible"
        ),
        ComponentSpec(
            "pd-fixed",
            "PD tracker with the prior's gains (no identification)",
            lambda env, seed=None, **options: _attr("agents", "PDAgent")(
                env, inertia=_attr("agents.identification", "INERTIA_PRIOR"), **options
            ),
            _probe("agents.identification", "INERTIA_PRIOR"),
        ),
        *_checkpoints(),
    )
}
"""Named agents; ``available(AGENTS[name])`` says whether one can be built here."""

FILTERS: dict[str, ComponentSpec] = {
    s.name: s
    for s in (
        ComponentSpec("none", "no filter", _no_filter),
        _wrapper("dhi-cbf", "DHI-CBF, the project's default filter (safety_filter.DHICBFFilter)"),
        _wrapper(
            "dhi-cbf-no-identify",
            "DHI-CBF without identification (the prior's range throughout)",
            identify=False,
        ),
        _wrapper(
            "dhi-cbf-time", "DHI-CBF as printed: eq. 26 along time, α per sample", reading="time"
        ),
        _wrapper(
            "dhi-cbf-iteration",
            "DHI-CBF as printed, differences along the iteration axis",
            reading="iteration",
        ),
        _core(
            "il-cbf",
            "IL-CBF as printed (iteration-domain first-order CBF on eq. 3)",
            "safety_filter.paper",
            "PaperFilterFactory",
            il_cbf=True,
        ),
        _wrapper(
            "il-cbf-data-model",
            "IL-CBF (first order along iterations, α = 0.5) on the default filter's data model",
            order=1,
            axis="iteration",
            alpha1=0.5,
        ),
        _core(
            "oracle",
            "the default filter on the true MuJoCo state and gain (privileged)",
            "safety_filter.comparators",
            "OracleModelFactory",
        ),
    )
}
"""Named safety filters; "none" passes the env through."""

SCENARIOS: dict[str, ComponentSpec] = {s.name: s for s in _scenarios()}
"""The scenarios of :data:`panda_ilc_env.SCENARIOS`, each built as a PandaILCEnv."""

_REGISTRIES: Mapping[str, dict[str, ComponentSpec]] = {
    "agent": AGENTS,
    "filter": FILTERS,
    "scenario": SCENARIOS,
}


def available(spec: ComponentSpec) -> tuple[bool, str]:
    """Whether a component can be built here, and if not, why (the missing optional dependency or
    the import error)."""
    for module in spec.requires:
        try:
            found = importlib.util.find_spec(module) is not None
        except (ImportError, ValueError):  # a broken parent package / a module without a spec
            found = False
        if not found:
            hint = f" (pip install -e '.[{spec.extra}]')" if spec.extra else ""
            return False, f"needs {module}, which is not installed{hint}"
    try:
        spec.probe()
    except Exception as exc:
        return False, f"{type(exc).__name__}: {exc}"
    return True, ""


def get(kind: ComponentKind, name: str) -> ComponentSpec:
    """The registered ``kind`` called ``name``.

    Raises:
        UnknownComponentError: no such name (the message lists the valid ones).
    """
    registry = _REGISTRIES[kind]
    try:
        return registry[name]
    except KeyError:
        raise UnknownComponentError(kind, name, list(registry)) from None


def _build(kind: ComponentKind, name: str, *args: Any, **options: Any) -> Any:
    spec = get(kind, name)
    ok, why = available(spec)
    if not ok:
        raise ComponentUnavailableError(f"{kind} {name!r} is not available here: {why}")
    return spec.build(*args, **options)


def make_agent(name: str, env: gym.Env[Any, Any], seed: int | None = None, **options: Any) -> Any:
    """The agent ``name`` for ``env``; ``options`` are keyword arguments of its class.

    Raises:
        UnknownComponentError: no such agent.
        ComponentUnavailableError: its optional dependency is not installed.
        IncompatibleComponentError: a checkpoint that cannot serve ``env``.
    """
    return _build("agent", name, env, seed, **options)


def make_filter(
    name: str, env: gym.Env[Any, Any], seed: int | None = None, **options: Any
) -> gym.Env[Any, Any]:
    """``env`` behind the safety filter ``name`` (``"none"``: ``env`` itself); ``options`` are
    keyword arguments of the filter (e.g. ``braking_fraction=0.7``).

    Raises:
        UnknownComponentError: no such filter.
        ComponentUnavailableError: it cannot be imported here.
    """
    wrapped: gym.Env[Any, Any] = _build("filter", name, env, seed, **options)
    return wrapped


def make_env(scenario: str, seed: int | None = None, **env_kwargs: Any) -> gym.Env[Any, Any]:
    """A PandaILC-v0 env (:class:`~panda_ilc_env.PandaILCEnv`) of the named scenario;
    ``env_kwargs`` are its keyword arguments (``duration`` in s, noise levels, ...).

    Raises:
        UnknownComponentError: no such scenario.
    """
    env: gym.Env[Any, Any] = _build("scenario", scenario, seed, **env_kwargs)
    return env
