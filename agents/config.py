"""Validation of per-joint configuration values shared by every agent."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from agents.errors import InvalidAgentConfigError

__all__ = ["per_joint"]


def per_joint(
    value: float | Sequence[float] | NDArray[np.float64],
    n: int,
    name: str,
    *,
    positive: bool = False,
) -> NDArray[np.float64]:
    """``value`` as ``n`` finite per-joint numbers (one number is broadcast to every joint).

    Raises :class:`InvalidAgentConfigError` unless every entry is finite and ``>= 0`` (``> 0``
    with ``positive``); the message says what is valid.
    """
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        arr = np.full(n + 1, np.nan)  # falls through to the error below
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    bad_sign = (arr <= 0).any() if positive else (arr < 0).any()
    if arr.shape != (n,) or not np.isfinite(arr).all() or bad_sign:
        rule = "> 0" if positive else ">= 0"
        raise InvalidAgentConfigError(
            f"{name} must be one finite number {rule} or {n} of them (one per joint), got {value!r}"
        )
    return arr.copy()
