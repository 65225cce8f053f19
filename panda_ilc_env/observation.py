"""The observation of PandaILC-v0: its layout and the task part of every row of an iteration.

Observation (float32, flat; ``env.unwrapped.observation_layout`` maps names to slices)
----------------------------------------------------------------------------------------
For ``n`` controlled joints and ``P = len(preview_steps)``, at step ``k`` (before action u(k)):

==================== ======== ==============================================================
name                 size     meaning
==================== ======== ==============================================================
q                    n        measured joint position y(k) (rad)
qd                   n        measured joint velocity (rad/s)
reference            n        y_d(k) (rad)
upper                n        upper bound w_d(k) (rad); the joint's upper range limit if none
lower                n        lower bound (rad); the joint's lower range limit if none
reference_preview    P·n      y_d(k + p) for p in preview_steps (rad), joint-major per p
upper_preview        P·n      upper bound at k + p (rad)
lower_preview        P·n      lower bound at k + p (rad)
phase                1        k / T
prev_output          n        y_{i-1}(k) of the previous iteration (rad)
prev_input           n        u_{i-1}(k) (N·m)
prev_error           n        e_{i-1}(k) = y_d(k) - y_{i-1}(k) (rad)
prev_error_preview   P·n      e_{i-1}(k + p) (rad)
==================== ======== ==============================================================

Previews past t = T repeat the last sample. In iteration 0 the "previous iteration" is the
start pose held with zero input: prev_output = start pose, prev_input = 0. Every entry lies in
``observation_space``: q and qd are clipped to +-2 pi rad and +-20 rad/s there (reachable only
with torque limits far above the paper's 0.7 N·m); the memory keeps the unclipped measurement.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

__all__ = [
    "OBS_POSITION_LIMIT",
    "OBS_VELOCITY_LIMIT",
    "TaskRows",
    "fill_task_rows",
    "observation_layout",
]

OBS_POSITION_LIMIT = 2.0 * np.pi
"""|q| in the observation is clipped here (rad)."""
OBS_VELOCITY_LIMIT = 20.0
"""|qd| in the observation is clipped here (rad/s)."""


def observation_layout(
    n: int, preview_steps: Sequence[int], torque_limit: NDArray[np.float64]
) -> tuple[dict[str, slice], NDArray[np.float32], NDArray[np.float32]]:
    """The layout (name -> slice) and the box (low, high) of the observation of ``n`` joints
    with previews ``preview_steps`` and the box ``torque_limit`` (N·m)."""
    p = len(preview_steps)
    sizes = [
        ("q", n), ("qd", n), ("reference", n), ("upper", n), ("lower", n),
        ("reference_preview", p * n), ("upper_preview", p * n), ("lower_preview", p * n),
        ("phase", 1), ("prev_output", n), ("prev_input", n), ("prev_error", n),
        ("prev_error_preview", p * n),
    ]  # fmt: skip
    layout: dict[str, slice] = {}
    start = 0
    for name, size in sizes:
        layout[name] = slice(start, start + size)
        start += size
    low = np.full(start, -OBS_POSITION_LIMIT, dtype=np.float32)
    high = np.full(start, OBS_POSITION_LIMIT, dtype=np.float32)
    low[layout["qd"]], high[layout["qd"]] = -OBS_VELOCITY_LIMIT, OBS_VELOCITY_LIMIT
    low[layout["phase"]], high[layout["phase"]] = 0.0, 1.0
    tl = np.asarray(torque_limit).astype(np.float32)
    low[layout["prev_input"]], high[layout["prev_input"]] = -tl, tl
    return layout, low, high


class TaskRows(NamedTuple):
    """What the task part of the rows shows, per sample ``(T+1, n)``."""

    reference: NDArray[np.float64]
    """y_d (rad)."""
    upper: NDArray[np.float64]
    """The upper bound, the joint's range limit where there is none (rad)."""
    lower: NDArray[np.float64]
    """The lower bound, likewise (rad)."""
    start: NDArray[np.float64]
    """(n,) the start pose: the previous output of iteration 0 (rad)."""


def fill_task_rows(
    rows: NDArray[np.float32],
    layout: dict[str, slice],
    box: spaces.Box,
    preview_steps: Sequence[int],
    task: TaskRows,
    prev_output: NDArray[np.float64] | None,
    prev_input: NDArray[np.float64] | None,
) -> None:
    """Write the task part of every row of ``rows`` ``(T+1, m)`` (clipped into ``box``) and zero
    the measured part (a step writes it). ``prev_output`` ``(T+1, n)`` and ``prev_input``
    ``(T, n)`` are the previous iteration's (None in iteration 0: the start pose held with zero
    input)."""
    T = rows.shape[0] - 1
    n = task.reference.shape[1]
    off = 2 * n
    buf = rows[:, off:]
    k = np.arange(T + 1)
    ahead = [np.minimum(k + p, T) for p in preview_steps]

    def put(name: str, values: NDArray[np.float64]) -> None:
        s = layout[name]
        buf[:, s.start - off : s.stop - off] = values

    ref = task.reference
    put("reference", ref)
    put("upper", task.upper)
    put("lower", task.lower)
    put("reference_preview", np.concatenate([ref[a] for a in ahead], axis=1))
    put("upper_preview", np.concatenate([task.upper[a] for a in ahead], axis=1))
    put("lower_preview", np.concatenate([task.lower[a] for a in ahead], axis=1))
    put("phase", (k / T)[:, None])
    u_prev = np.zeros((T + 1, n))
    if prev_output is None or prev_input is None:
        y_prev = np.broadcast_to(task.start, ref.shape)
    else:
        y_prev = prev_output
        u_prev[:T] = np.nan_to_num(prev_input)
        u_prev[T] = u_prev[T - 1]
    e_prev = ref - y_prev
    put("prev_output", y_prev)
    put("prev_input", u_prev)
    put("prev_error", e_prev)
    put("prev_error_preview", np.concatenate([e_prev[a] for a in ahead], axis=1))
    np.clip(buf, box.low[off:], box.high[off:], out=buf)
    rows[:, :off] = 0.0
