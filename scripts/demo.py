"""The main job: a few ILC iterations of an agent on PandaILC-v0, printed and plotted.

    python -m scripts.demo [--agent NAME] [--iterations N]
                           [--scenario paper] [--filter] [--out PATH]

Prints per-iteration RMSE, RMSE outside the conflict window, violation count and largest
violation, and saves the learning curve and the last iteration's trajectory against the
reference and the bounds, with the samples past a bound marked, to ``results/demo.png``
(``results/demo_filtered.png`` with ``--filter``, so the two runs do not overwrite each
other). The figure needs matplotlib (the ``plot`` extra,
``pip install -e '.[plot]'``); without it the demo prints the table and a hint, and exits 0.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

import panda_ilc_env
from agents.base import run_iteration
from agents.errors import UnknownComponentError
from agents.registry import make_agent, make_filter

__all__ = [
    "default_out",
    "figure",
    "filter_label",
    "main",
    "make_env",
    "save_figure",
    "violation_mask",
]


DEFAULT_AGENT = "mfipc"


def default_out(use_filter: bool) -> Path:
    """Where the figure goes without ``--out``: one file per filter setting."""
    return Path("results/demo_filtered.png" if use_filter else "results/demo.png")


def filter_label(use_filter: bool) -> str:
    """The filter setting as the figure's title and the header line name it."""
    return "DHI-CBF filter" if use_filter else "no filter"


def make_env(scenario: str, use_filter: bool) -> gym.Env[Any, Any]:
    """``PandaILC-v0`` for ``scenario``, behind the DHI-CBF safety filter if ``use_filter``."""
    env = gym.make(panda_ilc_env.ENV_ID, scenario=scenario)
    return make_filter("dhi-cbf", env) if use_filter else env


PLOT_HINT = "no figure: matplotlib is not installed; pip install -e '.[plot]' for the figure"
"""The line printed instead of saving the figure on a core-only install."""


def _have_matplotlib() -> bool:
    """Whether matplotlib can be imported (it is the optional ``plot`` extra)."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return False
    return True


def violation_mask(env: gym.Env[Any, Any]) -> NDArray[np.bool_]:
    """Samples of the last iteration past a bound by more than the env's violation tolerance
    (rad), shape ``(T + 1, n)``: the samples the env counts in ``violation_count``.

    Uses the recorded (measured) output; the demo's env is noise-free, so it is the true one.
    """
    u: Any = env.unwrapped
    rec = u.memory.last(complete_only=False)
    y = np.asarray(rec.output)
    past = np.maximum(y - np.asarray(rec.upper), np.asarray(rec.lower) - y)
    with np.errstate(invalid="ignore"):  # NaN samples after a divergence are not violations
        return np.asarray(past > u.violation_tolerance)


def figure(env: gym.Env[Any, Any], history: list[dict[str, float]], title: str) -> Any:
    """The demo's figure (a matplotlib ``Figure``): learning curve, last iteration's output
    against reference and bounds with the violating samples marked, and tracking error."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    u: Any = env.unwrapped
    rec = u.memory.last(complete_only=False)
    task = u.task
    fig, (ax0, ax1, ax2) = plt.subplots(1, 3, figsize=(16, 4.2))
    it = np.arange(len(history))
    for key, label in (("rmse", "RMSE"), ("rmse_outside_conflict", "RMSE outside conflict")):
        ax0.semilogy(it, [max(h[key], 1e-12) for h in history], marker=".", label=label)
    ax0.set_xlabel("iteration")
    ax0.set_ylabel("rad")
    ax0.set_title("learning curve")
    ax0.grid(True, which="both", alpha=0.3)
    ax0.legend()
    t = task.time
    past = violation_mask(env)
    for j, jid in enumerate(u.joint_ids):
        ax1.plot(t, task.reference[:, j], "--", lw=1, label=f"y_d joint {jid}")
        ax1.plot(t, rec.output[:, j], lw=1.2, label=f"y joint {jid}")
        for bound, name in ((task.upper[:, j], "upper"), (task.lower[:, j], "lower")):
            if np.isfinite(bound).any():
                ax1.plot(t, bound, ":", color="k", lw=1, label=f"{name} bound {jid}")
        if past[:, j].any():
            # Red dots on the offending samples: without a filter the violations are the point
            # of the figure, and a thin line a few mrad above a dotted bound hides them.
            ax1.scatter(
                t[past[:, j]],
                rec.output[past[:, j], j],
                s=4,
                color="red",
                zorder=3,
                label=f"past the bound, joint {jid} ({int(past[:, j].sum())} samples)",
            )
    ax1.set_xlabel("t (s)")
    ax1.set_ylabel("rad")
    n_past = int(past.any(axis=1).sum())
    ax1.set_title(f"iteration {rec.iteration}: {n_past} samples past a bound")
    ax1.grid(True, alpha=0.3)
    ax1.legend(fontsize=7)
    err = np.abs(np.asarray(task.reference) - np.asarray(rec.output))
    for j, jid in enumerate(u.joint_ids):
        ax2.semilogy(t, np.maximum(err[:, j], 1e-9), lw=0.8, label=f"joint {jid}")
    conflict = np.asarray(task.conflict).any(axis=1)
    if conflict.any():
        ax2.fill_between(t, 1e-9, 1.0, where=conflict, color="0.85", label="conflict")
    ax2.set_ylim(1e-9, 1.0)
    ax2.set_xlabel("t (s)")
    ax2.set_ylabel("|y_d - y| (rad)")
    ax2.set_title(f"tracking error, iteration {rec.iteration}")
    ax2.grid(True, which="both", alpha=0.3)
    ax2.legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def _save(fig: Any, out: Path) -> None:
    import matplotlib.pyplot as plt

    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)


def save_figure(
    env: gym.Env[Any, Any], history: list[dict[str, float]], title: str, out: Path
) -> None:
    """Write :func:`figure` to ``out`` (PNG; parent directories are created). Needs matplotlib."""
    _save(figure(env, history, title), out)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the demo; returns the process exit code."""
    p = argparse.ArgumentParser(prog="python -m scripts.demo", description=__doc__.split("\n")[0])
    p.add_argument(
        "--agent",
        default=DEFAULT_AGENT,
        help=f"an agent of `panda-ilc list` (default {DEFAULT_AGENT}; pd, ilc, mfipc-paper, ...)",
    )
    p.add_argument("--iterations", type=int, default=10, help="ILC iterations (default 10)")
    p.add_argument("--scenario", default="paper", choices=sorted(panda_ilc_env.SCENARIOS))
    p.add_argument("--filter", action="store_true", help="put the DHI-CBF safety filter in front")
    p.add_argument("--seed", type=int, default=0, help="seed of the trial")
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help="figure file (default: results/demo.png, or results/demo_filtered.png with --filter)",
    )
    args = p.parse_args(argv)
    if args.iterations < 1:
        p.error("--iterations must be at least 1")

    env = make_env(args.scenario, args.filter)
    try:
        agent = make_agent(args.agent, env)
    except UnknownComponentError as exc:
        env.close()
        p.error(str(exc))
    out: Path = args.out if args.out is not None else default_out(args.filter)
    title = f"{args.agent}, {filter_label(args.filter)}, scenario {args.scenario}"
    print(f"{title}, {args.iterations} iterations")
    print(f"{'iter':>4} {'rmse':>11} {'rmse_out':>11} {'viol':>6} {'max_viol':>10} {'|u|max':>7}")
    history: list[dict[str, float]] = []
    start = time.perf_counter()
    for i in range(args.iterations):
        m = run_iteration(env, agent, seed=args.seed if i == 0 else None)
        history.append(m)
        print(
            f"{i:4d} {m['rmse']:11.3e} {m['rmse_outside_conflict']:11.3e} "
            f"{int(m['violation_count']):6d} {m['max_violation']:10.2e} {m['max_abs_torque']:7.3f}"
        )
        est = getattr(agent, "identification", None)
        if i == 0 and est is not None:
            base: Any = env.unwrapped
            ids = base.joint_ids
            joints = ", ".join(
                f"joint {jid}: {J:.3f} kg·m² ({why})"
                for jid, J, why in zip(ids, est.inertia, est.reasons, strict=True)
            )
            print(f"     inertia identified from iteration 0 (gains re-derived): {joints}")
    elapsed = time.perf_counter() - start
    if _have_matplotlib():
        _save(figure(env, history, title), out)
        print(f"{args.iterations} iterations in {elapsed:.1f} s; plot saved to {out}")
    else:
        print(f"{args.iterations} iterations in {elapsed:.1f} s; {PLOT_HINT}")
    env.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
