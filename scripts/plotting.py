"""Figures of ``panda-ilc reproduce`` (the paper's Fig. 3 (a)-(c) and the learning curve) and of
``panda-ilc demo`` / ``panda-ilc robot`` (:func:`plot_demo`: learning curve, violations per
iteration and the last iteration, one small panel per joint).

Every function takes plain arrays (the data written next to the PNG), draws with matplotlib's
Agg backend (no display needed) and saves one PNG. matplotlib is the optional ``[plot]`` extra and
is imported only here.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "DemoRun",
    "demo_figure",
    "plot_demo",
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
    _integer_ticks(axv)
    axv.set_xlabel("iteration")
    axv.set_ylabel("violations (samples)")
    axv.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def _num(x: Any) -> float:
    return float("nan") if x is None else float(x)


def _integer_ticks(ax: Any) -> None:
    """Iterations are whole numbers: no 2.5 on an iteration axis."""
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))


@dataclass(frozen=True)
class DemoRun:
    """One run of the demo's agent: behind one filter (or none), ``iterations`` iterations."""

    label: str
    """The filter as the legend names it ("no filter", "DHI-CBF filter", ...)."""
    history: Sequence[Mapping[str, float]]
    """``episode_metrics`` of every iteration, iteration 0 first."""
    position: NDArray[np.float64]
    """The last iteration's recorded position, shape ``(T + 1, n)`` (rad): the true one in
    simulation, the robot's measured one on a robot."""
    past_bound: NDArray[np.bool_] = field(default_factory=lambda: np.zeros((0, 0), bool))
    """Samples of :attr:`position` past a bound by more than the env's tolerance, ``(T + 1, n)``
    (drawn as red dots; empty: none)."""


_RUN_COLORS = ("tab:orange", "tab:blue", "tab:green", "tab:purple", "tab:brown")
"""Run colours: the unfiltered run (listed first by the demo) orange, the default filter blue."""


def _series(history: Sequence[Mapping[str, float]], *keys: str) -> NDArray[np.float64]:
    """The first of ``keys`` each iteration has (older histories lack the newer names)."""
    out = []
    for m in history:
        v = next((m[k] for k in keys if k in m), None)
        out.append(_num(v))
    return np.asarray(out, dtype=np.float64)


def _demo_joint(
    ax: Any,
    j: int,
    time: NDArray[np.float64],
    reference: NDArray[np.float64],
    upper: NDArray[np.float64],
    lower: NDArray[np.float64],
    conflict: NDArray[np.bool_],
    runs: Sequence[DemoRun],
    colors: Mapping[str, str],
) -> None:
    """Joint ``j`` of the last iteration of every run on ``ax``: conflict, reference, bounds,
    the runs' positions and their samples past a bound."""
    _shade_conflicts(ax, time, np.asarray(conflict)[:, j])
    ax.plot(time, reference[:, j], "k--", lw=1.0, label="reference")
    for bound, name in ((upper[:, j], "upper bound"), (lower[:, j], "lower bound")):
        if np.isfinite(bound).any():
            ax.plot(time, bound, "-", color="0.3", lw=1.0, label=name)
    for r in runs:
        ax.plot(time, r.position[:, j], color=colors[r.label], lw=1.4, label=r.label)
        past = r.past_bound
        if past.size and past[:, j].any():
            ax.plot(time[past[:, j]], r.position[past[:, j], j], ".", ms=2.5, color="red",
                    zorder=3, label="past a bound")  # fmt: skip
    ax.set_xlabel("time (s)", fontsize=9)
    ax.tick_params(labelsize=8)
    ax.grid(True, alpha=0.3)


def _margin_panel(
    ax: Any,
    time: NDArray[np.float64],
    upper: NDArray[np.float64],
    lower: NDArray[np.float64],
    conflict: NDArray[np.bool_],
    runs: Sequence[DemoRun],
    colors: Mapping[str, str],
) -> None:
    """Each run's margin to the nearer bound (mrad; < 0: past it) of joint 0 during the first
    conflict and half a second either side: riding a bound is a sub-millimetre affair that a
    plot of the position cannot show."""
    mask = np.asarray(conflict).reshape(len(time), -1)[:, 0]
    if not mask.any():
        ax.set_axis_off()
        ax.text(0.5, 0.5, "no conflict in this task", ha="center", va="center")
        return
    idx = np.flatnonzero(mask)
    margin_steps = round(0.5 / float(time[1] - time[0]))
    lo, hi = max(idx[0] - margin_steps, 0), min(idx[-1] + margin_steps, len(time) - 1)
    sel = slice(lo, hi + 1)
    _shade_conflicts(ax, time[sel], mask[sel])
    inside = []
    for r in runs:
        y = r.position[sel, 0]
        with np.errstate(invalid="ignore"):
            m = 1e3 * np.fmin(upper[sel, 0] - y, y - lower[sel, 0])
        ax.plot(time[sel], m, color=colors[r.label], lw=1.4, label=r.label)
        ok = m[mask[sel]]
        if not (ok < 0).any():
            inside.append(float(np.median(ok)))
    ax.axhline(0.0, color="0.3", lw=1.0, label="the bound")
    top = max(3.0 * max(inside), 1.0) if inside else 5.0
    ax.set_ylim(-0.5 * top, top)
    ax.set_xlim(time[lo], time[hi])
    ax.set_xlabel("time (s)", fontsize=9)
    ax.set_ylabel("margin to the bound (mrad)", fontsize=9)
    ax.tick_params(labelsize=8)
    ax.grid(True, alpha=0.3)


def plot_demo(path: Path, *args: Any, **kwargs: Any) -> None:
    """:func:`demo_figure` saved to ``path`` (PNG)."""
    plt = _pyplot()
    fig = demo_figure(*args, **kwargs)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def demo_figure(
    time: NDArray[np.float64],
    reference: NDArray[np.float64],
    upper: NDArray[np.float64],
    lower: NDArray[np.float64],
    conflict: NDArray[np.bool_],
    joint_ids: Sequence[int],
    runs: Sequence[DemoRun],
    *,
    title: str = "",
    caption: str = "",
) -> Any:
    """The demo's figure (a matplotlib ``Figure``): the learning curve (RMSE outside the
    conflict per iteration), the violations per iteration (true and measured position, when
    they differ) of every run, and the last iteration of every run against the reference and
    the bounds, one small panel per joint, the samples past a bound in red; one joint also gets
    the margin to the bound around the conflict."""
    plt = _pyplot()
    from matplotlib.gridspec import GridSpec

    n = len(joint_ids)
    cols = 1 if n == 1 else min(n, 4)
    rows = 1 if n == 1 else -(-n // cols)
    height = 3.0 + (3.2 if n == 1 else 2.1 * rows) + (0.5 if caption else 0.0)
    fig = plt.figure(figsize=(12.5, height))
    top = 3.0 / height
    gs = GridSpec(
        2, 1, figure=fig, height_ratios=(top, 1.0 - top), hspace=0.35,
        top=0.915 if title else 0.97, bottom=(0.07 + 0.4 / height) if caption else 0.07,
    )  # fmt: skip
    head = gs[0].subgridspec(1, 2, wspace=0.25)
    ax_e, ax_v = fig.add_subplot(head[0]), fig.add_subplot(head[1])
    colors = {r.label: _RUN_COLORS[i % len(_RUN_COLORS)] for i, r in enumerate(runs)}
    for r in runs:
        c = colors[r.label]
        it = np.arange(len(r.history))
        ax_e.semilogy(it, _series(r.history, "rmse_outside_conflict"), "-o", ms=4, color=c,
                      label=r.label)  # fmt: skip
        true = _series(r.history, "true_violation_count", "violation_count")
        measured = _series(r.history, "measured_violation_count")
        same = np.isnan(measured).all() or np.array_equal(true, measured)
        if np.isfinite(true).any():
            which = "true position" + (" (= measured)" if same else "")
            ax_v.plot(it, true, "-o", ms=4, color=c, label=f"{r.label}: {which}")
        if not same:
            ax_v.plot(it, measured, "--s", ms=3.5, mfc="none", color=c,
                      label=f"{r.label}: measured position")  # fmt: skip
    ax_e.set_title("tracking error per iteration")
    ax_e.set_ylabel("RMSE outside the conflict (rad)")
    ax_v.set_title("samples past a bound per iteration")
    ax_v.set_ylabel("samples")
    top_v = max(ax_v.get_ylim()[1], 1.0)
    ax_v.set_ylim(-0.04 * top_v, top_v)  # a run with none sits visibly on the zero line
    for ax in (ax_e, ax_v):
        _integer_ticks(ax)
        ax.set_xlabel("iteration")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)

    if n == 1:  # one joint: the whole iteration and a zoom on the bound during the conflict
        grid = gs[1].subgridspec(1, 2, width_ratios=(2.3, 1.0), wspace=0.18)
        axes = [fig.add_subplot(grid[0, 0])]
        zoom = fig.add_subplot(grid[0, 1])
    else:
        grid = gs[1].subgridspec(rows, cols, hspace=0.6, wspace=0.25)
        axes = [fig.add_subplot(grid[j // cols, j % cols]) for j in range(n)]
        zoom = None
    last = max((len(r.history) for r in runs), default=1) - 1
    for j, (ax, jid) in enumerate(zip(axes, joint_ids, strict=True)):
        _demo_joint(ax, j, time, reference, upper, lower, conflict, runs, colors)
        n_past = {r.label: int(r.past_bound[:, j].sum()) for r in runs if r.past_bound.size}
        past_txt = ", ".join(f"{k} {v}" for k, v in n_past.items())
        if n == 1:
            ax.set_title(f"joint {jid}, iteration {last}; samples past a bound: {past_txt}",
                         fontsize=10)  # fmt: skip
            ax.set_ylabel("joint position (rad)")
        else:
            ax.set_title(f"joint {jid}", fontsize=9, pad=3)
            if j % cols == 0:
                ax.set_ylabel("rad", fontsize=9)
        # finite values only: an absent bound (inf) must not set the scale
        vals = [reference[:, j], *(r.position[:, j] for r in runs)]
        vals += [b[:, j] for b in (upper, lower) if np.isfinite(b[:, j]).any()]
        v = np.concatenate([x[np.isfinite(x)] for x in vals])
        pad = 0.08 * max(float(v.max() - v.min()), 1e-3)
        ax.set_ylim(float(v.min()) - pad, float(v.max()) + pad)
    if zoom is not None:
        _margin_panel(zoom, time, upper, lower, conflict, runs, colors)
        zoom.set_title("margin to the bound around the conflict (< 0: past it)", fontsize=10)
    seen: dict[str, Any] = {}
    for ax in axes:  # a label only some joints have (past a bound) still gets an entry
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            seen.setdefault(lab, h)
    if n == 1:
        axes[0].legend(seen.values(), seen.keys(), fontsize=8, loc="lower center", ncol=3)
    elif rows * cols > n:  # the free cell of the grid holds the legend
        spare = fig.add_subplot(grid[rows - 1, cols - 1])
        spare.axis("off")
        spare.legend(seen.values(), seen.keys(), fontsize=8, loc="center")
    else:
        fig.legend(seen.values(), seen.keys(), fontsize=8, loc="lower right")
    if title:
        fig.suptitle(title, fontsize=12, y=0.995)
    if caption:
        fig.text(0.01, 0.008, caption, fontsize=8, color="0.25", wrap=True, va="bottom")
    return fig
