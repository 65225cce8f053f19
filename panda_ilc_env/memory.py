"""The learning memory: what the robot did in each finished iteration.

An ILC agent learns from the previous iterations at the same time index, so the environment keeps
them. Records are immutable: every array is read-only, and :meth:`IterationMemory.last` hands out
the stored record itself (no copy is needed because nobody can write to it).
"""

from __future__ import annotations

import dataclasses
from collections import deque
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

import numpy as np
from numpy.typing import NDArray

from panda_ilc_env.errors import InvalidOptionError

__all__ = ["IterationMemory", "IterationRecord"]


@dataclass(frozen=True)
class IterationRecord:
    """One finished iteration, sampled at ``t_k = k * dt``.

    Attributes:
        iteration: index of the iteration in its trial (0-based).
        status: ``"complete"`` (ran to t = T) or ``"unstable"`` (the simulation diverged at step
            ``length``; samples after it are NaN).
        length: number of control steps executed.
        output: measured joint positions y(k) in rad, shape ``(T + 1, n)``.
        velocity: measured joint velocities in rad/s, shape ``(T + 1, n)``.
        input: applied joint torques u(k) in N·m (after clipping to the action space),
            shape ``(T, n)``; u(k) acts on [t_k, t_k+1).
        reference: y_d(k) in rad, shape ``(T + 1, n)``.
        upper: upper bound in rad (``+inf`` where none), shape ``(T + 1, n)``.
        lower: lower bound in rad (``-inf`` where none), shape ``(T + 1, n)``.
        error: reference minus measured output in rad, shape ``(T + 1, n)``.
        metrics: the iteration's ``episode_metrics`` (read-only mapping).
    """

    iteration: int
    status: str
    length: int
    output: NDArray[np.float64]
    velocity: NDArray[np.float64]
    input: NDArray[np.float64]
    reference: NDArray[np.float64]
    upper: NDArray[np.float64]
    lower: NDArray[np.float64]
    error: NDArray[np.float64]
    metrics: Mapping[str, float]

    @property
    def complete(self) -> bool:
        """Whether the iteration ran to t = T (not cut short by a divergence)."""
        return self.status == "complete"

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        # MappingProxyType does not pickle, and unpickled arrays would come back writeable.
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        fields["metrics"] = dict(self.metrics)
        return (_restore_record, (fields,))


def _restore_record(fields: dict[str, Any]) -> IterationRecord:
    """Rebuild a pickled record, read-only again."""
    for value in fields.values():
        if isinstance(value, np.ndarray):
            value.flags.writeable = False
    fields["metrics"] = MappingProxyType(dict(fields["metrics"]))
    return IterationRecord(**fields)


def _frozen(a: NDArray[np.float64]) -> NDArray[np.float64]:
    a = np.array(a, dtype=np.float64, copy=True)
    a.flags.writeable = False
    return a


def make_record(
    *,
    iteration: int,
    status: str,
    length: int,
    output: NDArray[np.float64],
    velocity: NDArray[np.float64],
    input: NDArray[np.float64],
    reference: NDArray[np.float64],
    upper: NDArray[np.float64],
    lower: NDArray[np.float64],
    metrics: Mapping[str, float],
) -> IterationRecord:
    """Copy the buffers of a finished iteration into an immutable record."""
    out = _frozen(output)
    ref = reference if not reference.flags.writeable else _frozen(reference)
    err = ref - out
    err.flags.writeable = False
    return IterationRecord(
        iteration=iteration,
        status=status,
        length=length,
        output=out,
        velocity=_frozen(velocity),
        input=_frozen(input),
        reference=ref,
        upper=upper if not upper.flags.writeable else _frozen(upper),
        lower=lower if not lower.flags.writeable else _frozen(lower),
        error=err,
        metrics=MappingProxyType(dict(metrics)),
    )


class IterationMemory:
    """The finished iterations of the current trial, oldest first, at most ``capacity`` kept.

    ``memory[i]`` is the record of iteration ``i`` (``KeyError`` if it was dropped or never ran);
    ``memory[-1]`` is the latest. The per-iteration metrics of every iteration of the trial are
    kept in :attr:`metrics_history` even after their trajectories are dropped.
    """

    def __init__(self, capacity: int = 64) -> None:
        if isinstance(capacity, bool) or not isinstance(capacity, int | np.integer) or capacity < 1:
            raise InvalidOptionError(
                f"memory_capacity must be an integer >= 1 (iterations), got {capacity!r}"
            )
        self.capacity = int(capacity)
        self._records: deque[IterationRecord] = deque(maxlen=self.capacity)
        self._metrics: list[Mapping[str, float]] = []

    def clear(self) -> None:
        """Forget every record and metric (a new trial)."""
        self._records.clear()
        self._metrics.clear()

    def append(self, record: IterationRecord) -> None:
        """Store a finished iteration (the oldest is dropped beyond ``capacity``)."""
        self._records.append(record)
        self._metrics.append(record.metrics)

    def __len__(self) -> int:
        return len(self._records)

    def __iter__(self) -> Iterator[IterationRecord]:
        return iter(tuple(self._records))

    def __getitem__(self, iteration: int) -> IterationRecord:
        if iteration < 0:
            return self._records[iteration]
        for rec in self._records:
            if rec.iteration == iteration:
                return rec
        raise KeyError(
            f"iteration {iteration} is not in memory (kept: "
            f"{[r.iteration for r in self._records]}; capacity {self.capacity})"
        )

    def last(self, complete_only: bool = True) -> IterationRecord | None:
        """The latest (complete, by default) record, or None in the first iteration."""
        for rec in reversed(self._records):
            if rec.complete or not complete_only:
                return rec
        return None

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_metrics"] = [dict(m) for m in self._metrics]  # MappingProxyType does not pickle
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._metrics = [MappingProxyType(m) for m in self._metrics]

    @property
    def metrics_history(self) -> tuple[Mapping[str, float], ...]:
        """``episode_metrics`` of every finished iteration of the trial, in order."""
        return tuple(self._metrics)
