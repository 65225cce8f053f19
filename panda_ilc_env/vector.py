"""PandaILC-v0 as a native vector env (gymnasium's ``vector_entry_point``).

``gym.make_vec("PandaILC-v0", num_envs=N)`` (``vectorization_mode="vector_entry_point"``, the
default for this id) builds :class:`PandaILCVectorEnv`: N envs of the same settings stepped in
one call, each optionally behind its own DHI-CBF safety filter (``safety_filter=True``, or a
mapping of :class:`~safety_filter.DHICBFSafetyFilter` options). It is gymnasium's
``SyncVectorEnv`` (its reset, seeding, ``reset_mask``, ``call`` / ``get_attr`` / ``set_attr``,
render and close) with a step for this env's spaces: the actions are rows of one array, the
observations are written into one array, and the ``info`` dicts of the N envs are batched key
by key into the arrays gymnasium's vector ``info`` convention asks for (``info[key]`` of shape
``(N, ...)``, ``info["_key"]`` the mask of the envs that have it, nested dicts nested), once per
step rather than env by env. Observations, rewards, flags and infos are those of
``SyncVectorEnv`` over the same envs, in every autoreset mode (``tests/test_env_vector.py``).

An episode is one ILC iteration: the autoreset starts the trial's next iteration (``reset()``
without a seed), so each env keeps learning along its own iterations.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, SyncVectorEnv
from numpy.typing import NDArray

from panda_ilc_env.errors import InvalidOptionError

__all__ = ["PandaILCVectorEnv", "UnbatchedStep", "batch_infos"]


_SCALARS = (int, float, bool)


def _is_scalar(value: Any) -> bool:
    """gymnasium batches these into an array of their own type (np.bool_ is not one of them:
    it gets an object array)."""
    return type(value) in _SCALARS or isinstance(value, np.number)


def _column(first: Any, n: int) -> Any:
    """The batch array of one info key, of the type gymnasium gives it (the first value's)."""
    if _is_scalar(first):
        return np.zeros(n, dtype=type(first))
    if isinstance(first, np.ndarray):
        return np.zeros((n, *first.shape), dtype=first.dtype)
    return np.full(n, None, dtype=object)


def batch_infos(infos: Sequence[Mapping[str, Any] | None], n: int) -> dict[str, Any]:
    """The vector ``info`` of N envs' infos (None: that env gives none this step), as
    gymnasium's ``VectorEnv._add_info`` builds it env by env: for each key an array over the
    envs (of the first giving env's type; object arrays for other values, ``final_obs`` always),
    its mask ``_key``, nested mappings batched recursively.

    When every env gives the same keys (the common step), the arrays are the fields of one
    structured array built in one call, and the masks (all True) one read-only array."""
    fast = _batch_same_keys(infos, n)
    if fast is not None:
        return fast
    out: dict[str, Any] = {}
    keys: dict[str, None] = {}
    for info in infos:
        if info:
            keys.update(dict.fromkeys(info))
    for key in keys:
        present = [(i, info[key]) for i, info in enumerate(infos) if info and key in info]
        first = present[0][1]
        mask = np.zeros(n, dtype=np.bool_)
        if isinstance(first, dict):
            sub: list[Mapping[str, Any] | None] = [None] * n
            for i, v in present:
                sub[i] = v if isinstance(v, dict) else None
            value: Any = batch_infos(sub, n)
        else:
            value = np.full(n, None, dtype=object) if key == "final_obs" else _column(first, n)
            for i, v in present:
                value[i] = v
        for i, _ in present:
            mask[i] = True
        out[key], out[f"_{key}"] = value, mask
    return out


class _Record(NamedTuple):
    """How one info layout (keys, value types) is batched."""

    dtype: np.dtype[Any]
    """The structured dtype of the non-dict entries."""
    names: tuple[str, ...]
    """Its fields (in the info's order)."""
    dicts: tuple[str, ...]
    """The entries that are dicts (batched recursively)."""
    masks: tuple[str, ...]
    """``_key`` of every key."""
    arrays: tuple[tuple[int, np.dtype[Any], tuple[int, ...]], ...]
    """The array entries' positions, dtypes and shapes (part of the layout)."""


_RECORDS: dict[tuple[Any, ...], _Record] = {}
_TRUE: dict[int, NDArray[np.bool_]] = {}


def _all_true(n: int) -> NDArray[np.bool_]:
    """One read-only all-True mask per N, shared by every key and step."""
    mask = _TRUE.get(n)
    if mask is None:
        mask = _TRUE[n] = np.ones(n, dtype=np.bool_)
        mask.flags.writeable = False
    return mask


def _record(keys: tuple[str, ...], values: list[Any]) -> _Record | None:
    """The batching of an info of these keys and values (each field of the type gymnasium
    gives the key); None when an entry is batched otherwise (``final_obs``)."""
    cache_key = (keys, tuple(map(type, values)))
    found = _RECORDS.get(cache_key)
    if found is not None and all(
        values[j].dtype == dt and values[j].shape == shape for j, dt, shape in found.arrays
    ):
        return found
    if "final_obs" in keys:
        return None
    fields: list[Any] = []
    dicts: list[str] = []
    arrays = []
    for j, (key, v) in enumerate(zip(keys, values, strict=True)):
        if type(v) is dict:
            dicts.append(key)
        elif _is_scalar(v):
            fields.append((key, type(v)))
        elif type(v) is np.ndarray:
            fields.append((key, v.dtype, v.shape))
            arrays.append((j, v.dtype, v.shape))
        else:
            fields.append((key, object))
    found = _Record(
        np.dtype(fields),
        tuple(f[0] for f in fields),
        tuple(dicts),
        tuple("_" + k for k in keys),
        tuple(arrays),
    )
    if len(_RECORDS) < 256:
        _RECORDS[cache_key] = found
    return found


def _batch_same_keys(infos: Sequence[Mapping[str, Any] | None], n: int) -> dict[str, Any] | None:
    """:func:`batch_infos` of infos that all have the same keys in the same order, or None."""
    first = infos[0]
    if first is None:
        return None
    keys = tuple(first)
    for info in infos:
        if info is None or tuple(info) != keys:
            return None
    rec = _record(keys, list(first.values()))
    if rec is None:
        return None
    if rec.dicts:
        skip = set(rec.dicts)
        rows = [tuple(v for k, v in info.items() if k not in skip) for info in infos]  # type: ignore[union-attr]
    else:
        rows = [tuple(info.values()) for info in infos]  # type: ignore[union-attr]
    try:  # the other envs' values are cast to the first's types, as gymnasium assigns them
        table = np.array(rows, dtype=rec.dtype)
    except (TypeError, ValueError):  # e.g. arrays of other shapes: entry by entry
        return None
    out: dict[str, Any] = {name: table[name] for name in rec.names}
    for key in rec.dicts:
        out[key] = batch_infos([info[key] for info in infos], n)  # type: ignore[index]
    out.update(dict.fromkeys(rec.masks, _all_true(n)))
    return out


class UnbatchedStep(NamedTuple):
    """One step of :class:`PandaILCVectorEnv` with the envs' own infos."""

    observation: NDArray[Any]
    """(N, ...) the observations (after a SAME_STEP reset: the reset's)."""
    reward: NDArray[np.float64]
    terminated: NDArray[np.bool_]
    truncated: NDArray[np.bool_]
    infos: list[dict[str, Any]]
    """Each env's info (after a SAME_STEP reset: the reset's; NEXT_STEP: the reset's for the
    envs reset in this step)."""
    finals: list[tuple[Any, dict[str, Any]] | None]
    """SAME_STEP: the last observation and info of each env whose episode ended here."""


class PandaILCVectorEnv(SyncVectorEnv):
    """N PandaILC-v0 envs of the same settings, stepped in one call (see the module).

    Args:
        num_envs: how many envs (>= 1).
        safety_filter: False (no filter), True (each env behind its own
            :class:`~safety_filter.DHICBFSafetyFilter` with its defaults) or a mapping of that
            wrapper's options.
        autoreset_mode: gymnasium's :class:`~gymnasium.vector.AutoresetMode` (or its value):
            ``NEXT_STEP`` (default), ``SAME_STEP`` or ``DISABLED``.
        copy: return copies of the observation array (as ``SyncVectorEnv``).
        **env_kwargs: options of every :class:`~panda_ilc_env.env.PandaILCEnv` (``scenario``,
            ``duration``, ...).

    Raises:
        InvalidOptionError: ``num_envs`` below 1, a ``safety_filter`` that is neither a bool
            nor a mapping, an unknown autoreset mode.
    """

    def __init__(
        self,
        num_envs: int = 1,
        *,
        safety_filter: bool | Mapping[str, Any] = False,
        autoreset_mode: str | AutoresetMode = AutoresetMode.NEXT_STEP,
        copy: bool = True,
        **env_kwargs: Any,
    ) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, int | np.integer) or num_envs < 1:
            raise InvalidOptionError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        if not isinstance(safety_filter, bool | Mapping):
            raise InvalidOptionError(
                "safety_filter must be True, False or a mapping of DHICBFSafetyFilter options, "
                f"got {safety_filter!r}"
            )
        try:
            mode = AutoresetMode(autoreset_mode)
        except ValueError:
            raise InvalidOptionError(
                f"unknown autoreset_mode {autoreset_mode!r}; valid: "
                + ", ".join(m.value for m in AutoresetMode)
            ) from None
        env_kwargs.pop("max_episode_steps", None)  # the env truncates itself at t = T
        super().__init__(
            [self._factory(env_kwargs, safety_filter)] * int(num_envs),
            copy=copy,
            autoreset_mode=mode,
        )
        self.safety_filter = safety_filter is not False
        """Whether each env is behind its own safety filter."""
        self._pending = False  # whether some env ended at the last step (NEXT_STEP, DISABLED)

    @staticmethod
    def _factory(
        env_kwargs: Mapping[str, Any], safety_filter: bool | Mapping[str, Any]
    ) -> Callable[[], gym.Env[Any, Any]]:
        def make() -> gym.Env[Any, Any]:
            from panda_ilc_env.env import PandaILCEnv

            env: gym.Env[Any, Any] = PandaILCEnv(**dict(env_kwargs))
            if safety_filter is not False:
                from safety_filter.wrapper import DHICBFSafetyFilter

                options = {} if safety_filter is True else dict(safety_filter)
                env = DHICBFSafetyFilter(env, **options)
            return env

        return make

    def _own_buffers(self) -> None:
        """Copies of the arrays the last step returned: a reset writes into its buffers in
        place, which must not change what the caller holds."""
        self._observations = np.array(self._observations, copy=True)
        self._terminations = self._terminations.copy()
        self._truncations = self._truncations.copy()
        self._autoreset_envs = self._autoreset_envs.copy()

    def reset(
        self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        """SyncVectorEnv's reset (``seed`` int: env i gets ``seed + i``; ``options`` may hold a
        ``reset_mask``)."""
        self._own_buffers()
        out = super().reset(seed=seed, options=options)
        self._pending = bool(self._autoreset_envs.any())
        return out

    def reset_env(
        self, index: int, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        """Reset env ``index`` alone (its own seed and options); its observation and info."""
        self._own_buffers()
        obs, info = self.envs[index].reset(seed=seed, options=options)
        self._observations[index] = obs
        self._env_obs[index] = obs
        self._autoreset_envs[index] = False
        self._terminations[index] = self._truncations[index] = False
        self._pending = bool(self._autoreset_envs.any())
        return obs, info

    def step(self, actions: Any) -> tuple[Any, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Step every env (autoreset per :attr:`autoreset_mode`); the batched results (fresh
        arrays every step)."""
        step = self.step_unbatched(actions)
        n = self.num_envs
        info = {}
        if any(f is not None for f in step.finals):
            finals = [
                None if f is None else {"final_obs": f[0], "final_info": f[1]} for f in step.finals
            ]
            info = batch_infos(finals, n)
        info.update(batch_infos(step.infos, n))
        return step.observation, step.reward, step.terminated, step.truncated, info

    def step_unbatched(self, actions: Any) -> UnbatchedStep:
        """:meth:`step` with each env's ``info`` as the env gave it (for adapters that want
        per-env dicts, such as :class:`agents.vec_env.NativeVecEnv`)."""
        n = self.num_envs
        acts = np.asarray(actions)
        if acts.shape[:1] != (n,):
            raise InvalidOptionError(
                f"expected actions for {n} envs (shape ({n}, ...)), got shape {acts.shape}"
            )
        mode = self.autoreset_mode
        finals: list[Any] = [None] * n
        if self._pending:
            results = self._step_pending(acts, mode)
        else:  # the common step: every env steps
            results = [env.step(a) for env, a in zip(self.envs, acts, strict=True)]
        obs_t, rew_t, term_t, trunc_t, info_t = zip(*results, strict=True)
        infos = list(info_t)
        rows = list(obs_t)
        ended = any(term_t) or any(trunc_t)
        if ended and mode is AutoresetMode.SAME_STEP:
            for i, env in enumerate(self.envs):
                if term_t[i] or trunc_t[i]:
                    finals[i] = (rows[i], infos[i])
                    rows[i], infos[i] = env.reset()
        obs = np.array(rows)
        flags = np.array((term_t, trunc_t), dtype=np.bool_)
        self._observations = obs
        self._rewards = np.array(rew_t, dtype=np.float64)
        self._terminations, self._truncations = flags[0], flags[1]
        # NEXT_STEP: the ended envs reset at the next step; SAME_STEP: they were reset here
        self._pending = ended and mode is not AutoresetMode.SAME_STEP
        self._autoreset_envs = flags[0] | flags[1] if self._pending else np.zeros(n, np.bool_)
        # fresh arrays every step: nothing the caller keeps is written again (copy=True's aim)
        return UnbatchedStep(
            obs, self._rewards, self._terminations, self._truncations, infos, finals
        )

    def _step_pending(self, acts: NDArray[Any], mode: AutoresetMode) -> list[tuple[Any, ...]]:
        """A step where some envs ended at the last one: NEXT_STEP resets them (reward 0, no
        flags, the reset's info); DISABLED refuses to step them."""
        out: list[tuple[Any, ...]] = []
        for i, (env, a) in enumerate(zip(self.envs, acts, strict=True)):
            if self._autoreset_envs[i]:
                if mode is AutoresetMode.NEXT_STEP:
                    o, info = env.reset()
                    out.append((o, 0.0, False, False, info))
                    continue
                raise InvalidOptionError(
                    f"env {i} ended its episode: reset it (options={{'reset_mask': ...}}) "
                    "before stepping it (autoreset_mode DISABLED)"
                )
            out.append(env.step(a))
        return out
