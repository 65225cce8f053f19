"""The look-ahead envelopes of :class:`~safety_filter.core.DHICBFFilter`'s plan, rebuilt only where
something changed.

The filter re-plans at every :meth:`~safety_filter.core.DHICBFFilter.start_iteration` and after
every identification that moved the estimates (in ``end_iteration`` and inside the first trial).
An envelope (:func:`~safety_filter.envelope.upper_envelope`, a convex hull over the whole
horizon in Python, milliseconds per joint and bound) depends only on its bound column and its
deceleration, and across iterations of a trial both are usually the same: the columns are
cached per joint and bound and recomputed only when the bound or the deceleration differs
(compared exactly, so a reused envelope is the one a recomputation would give).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from safety_filter.envelope import upper_envelope
from safety_filter.errors import ConfigurationError

__all__ = ["EnvelopeCache", "bounds_array", "recedes", "slope_table"]


class EnvelopeCache:
    """Envelopes of the upper and lower bounds per joint, reused while their inputs repeat."""

    def __init__(self) -> None:
        # (row, joint) -> (deceleration rad/s², bound column as given, envelope column)
        self._columns: dict[tuple[int, int], tuple[float, NDArray[np.float64], NDArray[np.float64]]]
        self._columns = {}
        self._last: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None
        self.recomputed = 0
        """Envelope columns computed so far (the rest were reused): for tests and benchmarks."""

    def envelopes(
        self,
        upper: NDArray[np.float64],
        lower: NDArray[np.float64],
        a_env: Sequence[Sequence[float]],
        dt: float,
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], bool]:
        """The envelopes ``(e_up, e_lo)`` (rad, shaped like ``upper``/``lower``) and whether
        they differ from the last call's (False: the same arrays are returned again).

        Args:
            upper, lower: the bounds (T+1, n) in rad (+inf / -inf where none).
            a_env: per row (upper, lower) and joint, the curvature the envelope allows (rad/s²).
            dt: control period (s).
        """
        n = upper.shape[1]
        cols: list[list[NDArray[np.float64]]] = [[], []]
        changed = self._last is None or self._last[0].shape != upper.shape
        for row, bound, sign in ((0, upper, 1.0), (1, lower, -1.0)):
            for j in range(n):
                w = bound[:, j]
                a = float(a_env[row][j])
                hit = self._columns.get((row, j))
                if hit is not None and hit[0] == a and hit[1].shape == w.shape:
                    if np.array_equal(hit[1], w):
                        cols[row].append(hit[2])
                        continue
                env = sign * upper_envelope(sign * w, a, dt)
                self._columns[(row, j)] = (a, w.copy(), env)
                self.recomputed += 1
                cols[row].append(env)
                changed = True
        if not changed and self._last is not None:
            return self._last[0], self._last[1], False
        e_up, e_lo = np.stack(cols[0], axis=1), np.stack(cols[1], axis=1)
        self._last = (e_up, e_lo)
        return e_up, e_lo, True


def recedes(bound: NDArray[np.float64], sign: float) -> NDArray[np.bool_]:
    """Per joint: whether the bound table (T+1, n) moves in direction ``sign`` (-1: falls, for
    an upper bound; +1: rises, for a lower one) anywhere, so the joint must move away from it."""
    with np.errstate(invalid="ignore"):
        step = sign * np.diff(bound, axis=0)
    return np.any(step > 0.0, axis=0)


def slope_table(e: NDArray[np.float64], dt: float) -> NDArray[np.float64]:
    """The backward slope (rad/s) of a bound table; 0 where it is not finite."""
    with np.errstate(invalid="ignore"):
        s = np.diff(e, axis=0, prepend=e[:1]) / dt
    s[~np.isfinite(s)] = 0.0
    return s


def bounds_array(value: Any, n: int, what: str, fill: float) -> NDArray[np.float64]:
    """A bound as a (T+1, n) array (or (1, n) for constants); bad forms raise
    :class:`~safety_filter.errors.ConfigurationError`."""
    if value is None:
        return np.full((1, n), fill)
    if isinstance(value, str | bytes | bool):
        raise ConfigurationError(f"{what} must be None, numbers or an array, got {value!r}")
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ConfigurationError(
            f"{what} must be None, a number, ({n},) constants or an array (T+1, {n}); got {value!r}"
        ) from None
    if arr.ndim == 0:
        arr = np.full((1, n), float(arr))
    elif arr.shape == (n,) and n > 1:
        arr = arr[None, :]
    elif arr.ndim == 1 and n == 1:
        arr = arr[:, None]
    if arr.ndim != 2 or arr.shape[1] != n or arr.shape[0] < 1:
        raise ConfigurationError(
            f"{what} must be None, a number, ({n},) constants or an array (T+1, {n}); got "
            f"shape {arr.shape}"
        )
    if np.isnan(arr).any():
        raise ConfigurationError(f"{what} contains NaN (use +inf/-inf for 'no bound')")
    if (fill > 0 and np.isneginf(arr).any()) or (fill < 0 and np.isposinf(arr).any()):
        raise ConfigurationError(f"{what} has an infinity of the wrong sign")
    return arr
