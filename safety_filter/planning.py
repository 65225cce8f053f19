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

import numpy as np
from numpy.typing import NDArray

from safety_filter.envelope import upper_envelope

__all__ = ["EnvelopeCache"]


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
