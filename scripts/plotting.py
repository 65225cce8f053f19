"""Figures of ``panda-ilc reproduce``: the paper's Fig. 3 (a)-(c) and the learning curve.

Every function takes plain arrays (the data written next to the PNG), draws with matplotlib's
Agg backend (no display needed) and saves one PNG. matplotlib is the optional ``[plot]`` extra and
is imported only here.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "plot_execution_time",
    "plot_learning_curve",
    "plot_torque",
    "plot_trajectory",
]

_COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:purple")


def _pyplot() -> Any:
    try:
        import matplotlib
    except ImportError:
        raise SystemExit("figures need matplotlib: pip install 'panda-ilc[plot]'") from None
    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _shade_conflicts(ax: Any, time: NDArray[np.float64], conflict: NDArray[np.bool_]) -> None:
    mask = np.asarray(conflict).reshape(len(time), -1).any(axis=1).astype(np.int8)
    edges = np.flatnonzero(np.diff(np.concatenate(([0], mask, [0]))))
    for n, (a, b) in enumerate(zip(edges[::2], edges[1::2], strict=True)):
        ax.axvspan(
            time[a], time[b - 1], color="0.9", zorder=0, label="conflict" if n == 0 else None
        )


def plot_trajectory(
    path: Path,
    time: NDArray[np.float64],
    reference: NDArray[np.float64],
    upper: NDArray[np.float64],
    lower: NDArray[np.float64],
    conflict: NDArray[np.bool_],
    outputs: Mapping[str, NDArray[np.float64]],
    *,
    joint: int = 0,
    title: str = "",
) -> None:
    """Fig. 3(a): joint position (rad) of each method against the reference and the bound(s)."""
    plt = _pyplot()
    fig, (ax, axz) = plt.subplots(2, 1, figsize=(8, 6.5), height_ratios=(2, 1))
    for a in (ax, axz):
        _shade_conflicts(a, time, conflict)
        a.plot(time, reference[:, joint], "k--", lw=1.2, label="reference $y_d$")
        if np.isfinite(upper[:, joint]).any():
            a.plot(time, upper[:, joint], "r-", lw=1.2, label="upper bound $w_d$")
        if np.isfinite(lower[:, joint]).any():
            a.plot(time, lower[:, joint], "m-", lw=1.2, label="lower bound")
        for (name, y), c in zip(outputs.items(), _COLORS, strict=False):
            a.plot(time, y[:, joint], color=c, lw=1.4, label=name)
    ax.set_ylabel("joint position (rad)")
    ax.set_title(title or "Fig. 3(a): trajectory under a time-varying bound")
    ax.legend(loc="best", fontsize=8)
    # Zoom on the bound during the conflict: riding the bound is a sub-millimetre-scale affair.
    mask = np.asarray(conflict).reshape(len(time), -1)[:, joint]
    if mask.any():
        idx = np.flatnonzero(mask)
        margin = round(0.5 / float(time[1] - time[0]))
        lo, hi = max(idx[0] - margin, 0), min(idx[-1] + margin, len(time) - 1)
        ref_bound = np.where(
            reference[:, joint] > upper[:, joint], upper[:, joint], lower[:, joint]
        )
        b = ref_bound[idx]
        span = max(float(b.max() - b.min()), 1e-3)
        axz.set_xlim(time[lo], time[hi])
        axz.set_ylim(float(b.min()) - 2.0 * span, float(b.max()) + 1.0 * span)
    axz.set_xlabel("time (s)")
    axz.set_ylabel("zoom (rad)")
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def plot_torque(
    path: Path,
    time: NDArray[np.float64],
    inputs: Mapping[str, NDArray[np.float64]],
    torque_limit: float,
    *,
    joint: int = 0,
) -> None:
    """Fig. 3(b): applied torque (N·m) of each method with the bounds ±u_max."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 3.5))
    for (name, u), c in zip(inputs.items(), _COLORS, strict=False):
        ax.plot(time[: len(u)], u[:, joint], color=c, lw=1.0, label=name)
    for s in (1, -1):
        ax.axhline(
            s * torque_limit,
            color="r",
            ls="--",
            lw=1.0,
            label="$u_{max}$, $u_{min}$" if s == 1 else None,
        )
    ax.set_xlabel("time (s)")
    ax.set_ylabel("torque (N·m)")
    ax.set_ylim(-1.15 * torque_limit, 1.15 * torque_limit)
    ax.set_title("Fig. 3(b): control torque and its bounds")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def plot_execution_time(
    path: Path,
    time: NDArray[np.float64],
    cycle_us: Mapping[str, NDArray[np.float64]],
    bare_step_us: float,
    *,
    bare_by_method: Mapping[str, float] | None = None,
    machine: str = "",
    budget_us: float = 500.0,
) -> None:
    """Fig. 3(c): agent + filter wall time per control cycle (µs): over time and its histogram.

    ``bare_step_us`` (the dotted line) is the median bare env step over all runs;
    ``bare_by_method`` gives each run's own, timed in the same steps, for its ratio.
    """
    plt = _pyplot()
    fig, (ax, axh) = plt.subplots(1, 2, figsize=(10, 3.8), width_ratios=(2, 1))
    for (name, c_us), c in zip(cycle_us.items(), _COLORS, strict=False):
        med = float(np.median(c_us))
        bare = (bare_by_method or {}).get(name, bare_step_us)
        ax.plot(
            time[: len(c_us)],
            c_us,
            ".",
            ms=1.0,
            color=c,
            alpha=0.5,
            label=f"{name}: median {med:.0f} µs = {med / bare:.2f}× its bare step",
        )
        pos = c_us[c_us > 0]
        bins = np.geomspace(max(pos.min(), 0.1), pos.max() * 1.01, 80) if pos.size else 10
        axh.hist(pos, bins=bins, color=c, alpha=0.6, label=name)
    for a in (ax,):
        a.axhline(budget_us, color="r", ls="--", lw=1.0, label=f"paper: {budget_us:.0f} µs")
        a.axhline(
            bare_step_us, color="k", ls=":", lw=1.0, label=f"bare env step {bare_step_us:.0f} µs"
        )
    ax.set_yscale("log")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("agent + filter time per cycle (µs)")
    ax.set_title("Fig. 3(c): execution time per control cycle")
    ax.legend(loc="upper right", fontsize=7, markerscale=8)
    axh.set_xscale("log")
    axh.set_xlabel("µs per cycle")
    axh.set_ylabel("cycles")
    axh.set_yscale("log")
    axh.legend(fontsize=7)
    if machine:
        fig.text(0.01, 0.01, machine, fontsize=6, color="0.4")
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    fig.savefig(path, dpi=130)
    plt.close(fig)


def plot_learning_curve(
    path: Path,
    curves: Mapping[str, Sequence[Mapping[str, Any]]],
    *,
    target: float = 1e-3,
) -> None:
    """RMSE (all samples and outside conflicts, rad) and violations per iteration, per method."""
    plt = _pyplot()
    fig, (ax, axv) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for (name, per_iter), c in zip(curves.items(), _COLORS, strict=False):
        it = np.arange(1, len(per_iter) + 1)
        out = [_num(m.get("rmse_outside_conflict")) for m in per_iter]
        allr = [_num(m.get("rmse")) for m in per_iter]
        ax.semilogy(it, out, "-o", ms=3, color=c, label=f"{name}: outside conflict")
        ax.semilogy(it, allr, ":", color=c, label=f"{name}: all samples")
        axv.plot(
            it, [_num(m.get("violation_count")) for m in per_iter], "-o", ms=3, color=c, label=name
        )
    ax.axhline(target, color="0.5", ls="--", lw=1.0, label=f"target {target:g} rad")
    ax.set_ylabel("RMSE (rad)")
    ax.set_title("Learning curve")
    ax.legend(fontsize=7)
    from matplotlib.ticker import MaxNLocator

    axv.xaxis.set_major_locator(MaxNLocator(integer=True))
    axv.set_xlabel("iteration")
    axv.set_ylabel("violations (samples)")
    axv.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def _num(x: Any) -> float:
    return float("nan") if x is None else float(x)
