"""What one iteration of PandaILC-v0 scores: errors, violations (of the true and of the measured
position) and the largest torque (:data:`METRIC_KEYS`)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from panda_ilc_env.stage import EnvArrays

__all__ = ["METRIC_KEYS", "ConstraintRows", "iteration_metrics", "measured_violation"]

METRIC_KEYS = (
    "rmse",
    "rmse_outside_conflict",
    "max_abs_error",
    "true_violation_count",
    "true_max_violation",
    "measured_violation_count",
    "measured_max_violation",
    "violation_count",
    "max_violation",
    "max_abs_torque",
)
"""Keys of ``info["episode_metrics"]``, given at the end of every iteration.

Violations are named by the position they are measured on (docs/method_env.md, "Words"):
``true_*`` on the plant's true position (MuJoCo's state; NaN on a robot, where the env has no
such thing), ``measured_*`` on the measured one (what the observation, the agent and the filter
see: the true position plus ``measurement_noise``, or the robot's joint sensors). A count is the
number of samples past a bound by more than ``violation_tolerance`` (rad); a max is the largest
distance past a bound (rad, 0 if none). ``violation_count`` and ``max_violation`` are the names
the committed result files use: the violations of the position the env records as its output,
the true one in ``PandaILC-v0`` (= ``true_*``) and the measured one in ``PandaILCFranka-v0``."""


def measured_violation(arrays: EnvArrays, k1: int) -> float:
    """How far (rad, 0 inside) the measured position of sample ``k1`` is past a bound."""
    y = arrays.measured_position[k1]
    return max(float((y - arrays.upper[k1]).max()), float((arrays.lower[k1] - y).max()), 0.0)


def iteration_metrics(
    arrays: EnvArrays,
    reference: NDArray[np.float64],
    conflict: NDArray[np.bool_],
    length: int,
    tolerance: float,
    records_true: bool,
) -> dict[str, float]:
    """:data:`METRIC_KEYS` over samples 1..``length`` of the iteration in ``arrays``: errors and
    ``violation_count`` on the recorded position (the true one when ``records_true``),
    ``measured_*`` on the measured one; ``tolerance`` (rad) is what a sample must pass a bound
    by to count, ``conflict`` (T+1, n) where the reference lies outside the bounds."""
    L = length
    y = arrays.position[1 : L + 1]
    ok = np.isfinite(y).all(axis=1)
    y = y[ok]
    e = reference[1 : L + 1][ok] - y
    outside = ~conflict[1 : L + 1][ok]
    viol = arrays.violation[1 : L + 1][ok]
    u = arrays.applied[:L]
    count = int(np.count_nonzero(viol > tolerance))
    largest = float(viol.max()) if viol.size else 0.0
    if records_true and arrays.noisy:
        ym = arrays.measured_position[1 : L + 1][ok]
        up, low = arrays.upper[1 : L + 1][ok], arrays.lower[1 : L + 1][ok]
        mv = np.maximum(np.maximum(ym - up, low - ym).max(axis=1, initial=0.0), 0.0)
        measured = (int(np.count_nonzero(mv > tolerance)), float(mv.max()) if mv.size else 0.0)
    else:  # the measured position is the recorded one
        measured = (count, largest)
    true = (count, largest) if records_true else (math.nan, math.nan)
    return {
        "rmse": float(np.sqrt(np.mean(e**2))) if e.size else float("nan"),
        "rmse_outside_conflict": (
            float(np.sqrt(np.mean(e[outside] ** 2))) if outside.any() else float("nan")
        ),
        "max_abs_error": float(np.abs(e).max()) if e.size else float("nan"),
        "true_violation_count": true[0],
        "true_max_violation": true[1],
        "measured_violation_count": measured[0],
        "measured_max_violation": measured[1],
        "violation_count": count,
        "max_violation": largest,
        "max_abs_torque": float(np.abs(u).max()),
    }


class ConstraintRows(NamedTuple):
    """The rows of ``info["constraint_values"]`` (safe-control-gym's convention): one per bound a
    joint has (upper rows first), ``g = sign · y[joint] − bound[k]``, so that ``g ≤ 0`` inside
    and ``−inf`` where a bound is absent at that time."""

    names: tuple[str, ...]
    """What each row is, e.g. ``"joint1 - upper"``, ``"lower - joint4"``."""
    joint: NDArray[np.intp]
    """The column of y each row reads."""
    sign: NDArray[np.float64]
    """+1 for an upper bound, −1 for a lower one."""
    bound: NDArray[np.float64]
    """(T+1, rows): the bound (negated for a lower one), rad."""

    @classmethod
    def of(
        cls, upper: NDArray[np.float64], lower: NDArray[np.float64], joint_ids: Sequence[int]
    ) -> ConstraintRows:
        """The rows of the bounds ``upper``, ``lower`` (T+1, n) of the joints ``joint_ids``."""
        n = upper.shape[1]
        ups = [j for j in range(n) if np.isfinite(upper[:, j]).any()]
        lows = [j for j in range(n) if np.isfinite(lower[:, j]).any()]
        names = tuple(
            [f"joint{joint_ids[j]} - upper" for j in ups]
            + [f"lower - joint{joint_ids[j]}" for j in lows]
        )
        return cls(
            names,
            np.asarray(ups + lows, dtype=np.intp),
            np.asarray([1.0] * len(ups) + [-1.0] * len(lows)),
            np.concatenate((upper[:, ups], -lower[:, lows]), axis=1),
        )

    def values(self, y: NDArray[np.float64], k: int) -> NDArray[np.float64]:
        """The rows' values (rad) at sample ``k`` of the position ``y`` (n,)."""
        return np.multiply(y[self.joint], self.sign) - self.bound[k]
