"""Gymnasium wrappers that put a safety filter between any policy and PandaILC-v0.

``DHICBFSafetyFilter(env)`` filters every action with :class:`~safety_filter.core.DHICBFFilter`
and :class:`SafetyFilterWrapper` does the same for any core with the same interface (the
paper's method as printed and IL-CBF, the privileged oracle). The measurement is read
from the observation (``q``, ``qd``), the bounds from ``env.unwrapped.task``; the safe action goes
to ``env.step`` and ``info["safety_filter"]`` says what the filter did. Wall-clock timings are kept
out of ``info`` (determinism) and exposed by :meth:`SafetyFilterWrapper.timing_stats`.
"""

from __future__ import annotations

import difflib
import inspect
import time
from collections.abc import Callable, Mapping
from typing import Any, NamedTuple, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from safety_filter.constraints import Constraint, validate_constraints
from safety_filter.core import DHICBFFilter, FilterFactory, FilterStage
from safety_filter.errors import ConfigurationError, InvalidNominalError
from safety_filter.options import OPTION_NAMES

__all__ = [
    "ConstrainedFilterFactory",
    "DHICBFSafetyFilter",
    "SafetyFilterWrapper",
    "WrapperStage",
    "env_kinematics",
]

_perf_counter = time.perf_counter  # bound once: step() calls it twice per step

CoreFactory = Callable[[gym.Env[Any, Any]], Any]


class WrapperStage(NamedTuple):
    """:meth:`SafetyFilterWrapper.fusion_stage`: the core's stage and the wrapper's hooks. The
    filter reads q and qd from the observation as the env lays it out (the env's stage has the
    columns)."""

    k: int
    """The next step of the wrapper (and of its core)."""
    core: FilterStage
    resume: Callable[[int, Any, int], None]
    """Hand back at step k with observation ``obs`` and the kernel's infeasible-step count."""
    stepped: Callable[[int, Any, bool], None]
    """After the env's own step k1 - 1 (its observation, whether the iteration ended)."""


class SafetyFilterWrapper(gym.Wrapper[Any, Any, Any, Any]):
    """Filter every action of ``env`` through a safety-filter core.

    Args:
        env: a PandaILC-v0 environment (possibly wrapped); its action space must be a Box.
        core_factory: builds the core from the *unwrapped* env, lazily at the first reset (so
            the wrapper pickles for vector envs before the core exists). The core must offer
            ``start_iteration(upper, lower)``, ``filter(k, nominal, position, velocity)`` ->
            ``(u, record)`` with ``record.as_info()``, and ``end_iteration()``.
    """

    TIMING_WINDOW: int = 100_000
    """Steps kept for :meth:`timing_stats` (800 kB)."""

    def __init__(self, env: gym.Env[Any, Any], core_factory: CoreFactory) -> None:
        super().__init__(env)
        if not isinstance(env.action_space, spaces.Box):
            raise ConfigurationError(
                f"the safety filter needs a Box action space (torques), got {env.action_space}"
            )
        base: Any = env.unwrapped
        for attr in ("observation_layout", "task", "dt"):
            if not hasattr(base, attr):
                raise ConfigurationError(
                    f"the wrapped env has no {attr!r}: the safety filter needs a PandaILC-v0 env"
                )
        self._factory = core_factory
        self._pass_state = getattr(core_factory, "core_class", None) is DHICBFFilter
        self.core: Any = None
        lay = base.observation_layout
        self._q, self._qd = lay["q"], lay["qd"]
        self._obs: NDArray[Any] | None = None
        self._k = 0
        self._elapsed = 1
        self._in_iteration = False
        self._iteration_started = -1
        self._times = np.zeros(self.TIMING_WINDOW)
        self._n_times = 0

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        """Reset the env and start a filter iteration (a new trial also resets the filter)."""
        obs, info = self.env.reset(seed=seed, options=options)
        base: Any = self.env.unwrapped
        env_it = getattr(base, "iteration", None)
        if self.core is None or env_it == 0:
            self.core = self._factory(base)
        elif self._in_iteration:
            if env_it == self._iteration_started and hasattr(self.core, "abandon_iteration"):
                # Abandoned mid-way: the env discards it and runs the same index again, so the
                # filter drops it too (no eq.-17 update on a partial run, same counter).
                self.core.abandon_iteration()
            else:
                self.core.end_iteration()
        if self._pass_state:
            self.core.start_iteration(
                base.task.upper,
                base.task.lower,
                position=obs[self._q],
                velocity=obs[self._qd],
                horizon=base.horizon,
            )
        else:
            self.core.start_iteration(base.task.upper, base.task.lower)
        self._in_iteration = True
        self._iteration_started = -1 if env_it is None else int(env_it)
        self._obs = obs
        self._k = 0
        self._elapsed = 1
        return obs, info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """Filter ``action`` (N·m) and step the env with the safe input."""
        obs = self._obs
        if obs is None or not self._in_iteration:
            raise RuntimeError("call reset() before step()")
        k = self._k
        t0 = _perf_counter()
        try:
            if self._elapsed > 1:
                u, rec = self.core.filter(
                    k, action, obs[self._q], obs[self._qd], elapsed=self._elapsed
                )
            else:
                u, rec = self.core.filter(k, action, obs[self._q], obs[self._qd])
        except InvalidNominalError as exc:
            raise InvalidNominalError(self._action_error(action, exc)) from None
        t1 = _perf_counter()
        n = self._n_times
        self._times[n % self.TIMING_WINDOW] = t1 - t0
        self._n_times = n + 1
        obs, reward, terminated, truncated, info = self.env.step(u)
        info["safety_filter"] = rec.as_info()
        # a robot loop's late cycle: the state came that many periods after the last one, the
        # torque held meanwhile (the first step's gap is the start of the motion, not a hold)
        gap = info.get("cycle_gap", 1)
        self._elapsed = int(gap) if self._pass_state and "start_cycles" not in info else 1
        self._stepped(k + 1, obs, terminated or truncated)
        return obs, reward, terminated, truncated, info

    def _action_error(self, action: Any, exc: Exception) -> str:
        """The core's complaint about its nominal input in the words of the one who called
        ``step``: it is the action they passed (nothing was applied)."""
        base: Any = self.env.unwrapped
        n = int(base.n_joints)
        joints = getattr(base, "joint_ids", None)
        which = ""
        if joints is not None:
            ids = tuple(int(j) for j in joints)
            which = f" for joint {ids[0]}" if len(ids) == 1 else f" for joints {ids}"
        try:
            shape: Any = np.shape(action)
        except Exception:  # a ragged sequence has no shape: the core's words say what it is
            shape = None
        if shape is not None and shape not in ((n,), ()) and not (n == 1 and shape == ()):
            return (
                f"action must have shape ({n},) (torques in N·m{which}), got shape {shape}; "
                "nothing was applied"
            )
        words = str(exc).replace("nominal action", "action").replace("nominal", "action")
        return f"{words}; nothing was applied"

    def _stepped(self, k1: int, obs: Any, ended: bool) -> None:
        """The env has taken step k1 - 1 and observes ``obs``; ``ended``: the iteration is over."""
        self._k = k1
        self._obs = obs
        if ended:
            if self._pass_state:
                self.core.observe_next(obs[self._q])
            self.core.end_iteration()
            self._in_iteration = False

    @property
    def filter_backend(self) -> str | None:
        """The implementation of the core's step ("python" or "numba"; None for a core that
        does not say), known before the first reset builds the core."""
        if self.core is not None:
            return getattr(self.core, "backend", None)
        return getattr(self, "_probe_backend", getattr(self._factory, "backend", None))

    def fusion_stage(self) -> WrapperStage | None:
        """This wrapper's part of a compiled control loop (:mod:`agents.loop`) from its next step
        on (``stage.k``): the core's compiled step and the wrapper's own bookkeeping, or None (a
        core on the Python backend or of another class, a subclass with its own ``step``).

        The loop's steps are not timed (:meth:`timing_stats` counts the steps this wrapper ran)
        and carry no ``info``."""
        if type(self).step is not SafetyFilterWrapper.step or not self._in_iteration:
            return None
        if "step" in vars(self):  # a step set on the instance
            return None
        stage_of = getattr(self.core, "fusion_stage", None)
        core_stage = stage_of() if callable(stage_of) else None
        if core_stage is None or core_stage.k != self._k:
            return None

        def resume(k: int, obs: Any, infeasible: int) -> None:
            core_stage.resume(k, infeasible)
            self._k = k
            self._obs = obs

        return WrapperStage(self._k, core_stage, resume, self._stepped)

    def timing_stats(self, reset: bool = False) -> dict[str, float]:
        """Per-step filter wall time: count (all steps so far), median, p99, max (µs) over the
        last :attr:`TIMING_WINDOW` steps (a fixed ring buffer: memory does not grow with RL
        training)."""
        t = self._times[: min(self._n_times, self.TIMING_WINDOW)] * 1e6
        out = {
            "count": float(self._n_times),
            "median_us": float(np.median(t)) if t.size else float("nan"),
            "p99_us": float(np.percentile(t, 99)) if t.size else float("nan"),
            "max_us": float(t.max()) if t.size else float("nan"),
        }
        if reset:
            self._n_times = 0
        return out

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_times"] = None  # timings are per process; the ring is rebuilt on unpickling
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._times = np.zeros(self.TIMING_WINDOW)
        self._n_times = 0


def env_kinematics(base: Any, constraints: tuple[Constraint, ...]) -> Any:
    """The kinematics of an unwrapped PandaILC env's MuJoCo model for the constraints' sites
    (:class:`panda_ilc_env.kinematics.MujocoKinematics`; the joints the env does not control at
    its holding pose ``initial_qpos``).

    Raises:
        ConfigurationError: a site the model does not have (the message lists the model's
            sites), an env without a MuJoCo model.
    """
    model = getattr(base, "model", None)
    if model is None or not hasattr(model, "nsite"):
        raise ConfigurationError(
            f"task-space constraints need the env's MuJoCo model; {type(base).__name__} has "
            "none: build safety_filter.DHICBFFilter(..., constraints=..., kinematics=...) with "
            "the arm's own kinematics"
        )
    sites = [model.site(i).name for i in range(model.nsite)]
    for c in constraints:
        if c.site not in sites:
            raise ConfigurationError(
                f"{c!r}: the env's model has no site {c.site!r}; its sites: "
                + ", ".join(s for s in sites if s)
            )
    from panda_ilc_env.kinematics import MujocoKinematics

    joints = [f"joint{j}" for j in base.joint_ids]
    needed = tuple(dict.fromkeys(c.site for c in constraints))
    return MujocoKinematics(model, joints, base.initial_qpos, needed)


class ConstrainedFilterFactory(FilterFactory):
    """:class:`~safety_filter.core.FilterFactory` of a :class:`DHICBFFilter` with task-space
    constraints and the env's kinematics (:func:`env_kinematics`).

    Args:
        constraints: the constraints; None: the scenario's (``env.unwrapped.task.constraints``,
            none for most scenarios); ``[]``: none, even where the scenario has some.
        **kwargs: options of the core.
    """

    def __init__(self, constraints: Any = None, **kwargs: Any) -> None:
        super().__init__(DHICBFFilter, **kwargs)
        self.constraints = None if constraints is None else validate_constraints(constraints)

    def constraints_of(self, base: Any) -> tuple[Constraint, ...]:
        """The constraints a core for ``base`` keeps (given, else the scenario's)."""
        if self.constraints is not None:
            return self.constraints
        return validate_constraints(getattr(getattr(base, "task", None), "constraints", ()) or ())

    def extra(self, base: Any) -> dict[str, Any]:
        cons = self.constraints_of(base)
        if not cons:
            return {}
        return {"constraints": cons, "kinematics": env_kinematics(base, cons)}


class DHICBFSafetyFilter(SafetyFilterWrapper, gym.utils.RecordConstructorArgs):
    """The DHI-CBF safety filter as a gymnasium wrapper; the box is the env's action space.

    Args:
        env: a PandaILC-v0 env (possibly wrapped).
        constraints: task-space constraints kept beside the task's joint bounds
            (:class:`~safety_filter.constraints.HalfSpace`, ``Sphere``, ``Box``; sites of the
            env's MJCF, "tcp" by default); None: the scenario's (``"wall"``, ``"table"``), ``[]``:
            none. ``info["safety_filter"]["task_space"]`` then reports each constraint's margin
            (m) and which rows acted.
        reading: None (default) for :class:`~safety_filter.core.DHICBFFilter`; "time"
            (eq. 26 as printed) or "iteration" (Δ along iterations) for the paper's method as
            printed, :class:`~safety_filter.paper.PaperFilter`, kept for comparison (no
            task-space constraints).
        **kwargs: options of the chosen core (see their docstrings); unknown ones raise
            :class:`~safety_filter.errors.ConfigurationError` listing the valid ones.
    """

    def __init__(
        self,
        env: gym.Env[Any, Any],
        constraints: Any = None,
        *,
        reading: str | None = None,
        **kwargs: Any,
    ) -> None:
        gym.utils.RecordConstructorArgs.__init__(
            self, constraints=constraints, reading=reading, **kwargs
        )
        if reading is None:
            _check_options(OPTION_NAMES, kwargs, env)
            factory: Any = ConstrainedFilterFactory(constraints, **kwargs)
        else:
            if constraints:
                raise ConfigurationError(
                    "task-space constraints need the default filter (reading=None), not the "
                    f"paper's method as printed (reading={reading!r})"
                )
            from safety_filter.paper import READINGS, PaperFilter, PaperFilterFactory

            if reading not in READINGS:
                raise ConfigurationError(
                    f"unknown reading {reading!r}; valid readings: None (the default filter), "
                    + ", ".join(READINGS)
                )
            _check_options(_keyword_options(PaperFilter, ("reading",)), kwargs, env)
            factory = PaperFilterFactory(reading=reading, **kwargs)
        super().__init__(env, factory)
        # Validate against this env too (joints, box) so mistakes surface here.
        self._probe_backend = getattr(factory(env.unwrapped), "backend", None)


_SIZED = ("n_joints", "dt", "u_min", "u_max")
"""Arguments of a core that the wrapper takes from the env (joints, period, torque box)."""


def _keyword_options(core_class: type, fixed: tuple[str, ...] = ()) -> tuple[str, ...]:
    """The keyword options ``DHICBFSafetyFilter`` passes to ``core_class`` (its constructor's
    arguments less those the wrapper fills from the env and ``fixed``)."""
    params = inspect.signature(core_class).parameters
    skip = {*_SIZED, *fixed}
    return tuple(p for p in params if p not in skip)


def _check_options(
    valid: tuple[str, ...], options: Mapping[str, Any], env: gym.Env[Any, Any]
) -> None:
    """Refuse options the filter does not have, saying where a bound or another env option goes
    and what the filter's options are (:class:`ConfigurationError`)."""
    unknown = [k for k in options if k not in valid]
    if not unknown:
        return
    name = unknown[0]
    env_class = type(env.unwrapped)
    env_options = [p for p in inspect.signature(env_class).parameters if p != "scenario"]
    listed = ", ".join(valid)
    if name in env_options:
        env_id = getattr(getattr(env.unwrapped, "spec", None), "id", None) or "PandaILC-v0"
        raise ConfigurationError(
            f"{name!r} is an option of the env, not of the filter: give it to the env, "
            f'env = gym.make("{env_id}", {name}=...), then DHICBFSafetyFilter(env); the '
            f"filter's options: {listed}"
        )
    near = difflib.get_close_matches(name, valid, n=1, cutoff=0.6)
    hint = f"; did you mean {near[0]!r}?" if near else ";"
    raise ConfigurationError(
        f"DHICBFSafetyFilter has no option {name!r}{hint} the filter's options: {listed}"
    )
