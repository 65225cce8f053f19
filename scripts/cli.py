"""The ``panda-ilc`` command: ``reproduce`` (the paper's Fig. 3), ``compare`` (the comparison
table), ``robot`` (filtered iterations on a Franka through franky, or on franky-sim with
``--sim``), ``report`` (the README's results section from the committed result files),
``ablation`` (the filter's ingredients one at a time) and ``list`` (the scenarios, and which
agents and filters can run here).

Each subcommand lives in its own module (:mod:`scripts.reproduce`, :mod:`scripts.compare`),
imported only when it is used, so ``panda-ilc --help`` stays fast.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from scripts.errors import ReportError
from scripts.sweep import SweepError

__all__ = ["build_parser", "main"]


def _list(args: argparse.Namespace) -> int:
    """Print every scenario, agent and filter of :mod:`agents.registry` with whether it can be
    built here."""
    from agents.registry import AGENTS, FILTERS, SCENARIOS, available

    width = max(len(n) for n in (*SCENARIOS, *AGENTS, *FILTERS))
    for title, registry in (("scenarios", SCENARIOS), ("agents", AGENTS), ("filters", FILTERS)):
        print(f"{title}:")
        for name, spec in registry.items():
            ok, why = available(spec)
            state = "available" if ok else f"not available: {why}"
            details = f"{spec.details}, " if spec.details else ""
            print(f"  {name:<{width}} {spec.description}  [{details}{state}]")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``panda-ilc`` with its subcommands."""
    from scripts import ablation, compare, report, reproduce, robot, robustness

    parser = argparse.ArgumentParser(
        prog="panda-ilc", description="Benchmarks and figures of the panda-ilc project."
    )
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser(
        "reproduce",
        help="the paper's Fig. 3 (trajectory, torque, time per cycle) and the learning curve",
    )
    reproduce.add_arguments(p)
    p.set_defaults(func=reproduce.main)
    p = sub.add_parser("compare", help="agents x filters x scenarios x seeds comparison table")
    compare.add_arguments(p)
    p.set_defaults(func=compare.main)
    p = sub.add_parser(
        "robustness",
        help="filters x perturbed plants and sensors x nominals: violations on the true position",
    )
    robustness.add_arguments(p)
    p.set_defaults(func=robustness.main)
    p = sub.add_parser(
        "ablation",
        help="which ingredient of the filter keeps the joint inside: barrier order, α_1, "
        "look-ahead, data model, on the Panda",
    )
    ablation.add_arguments(p)
    p.set_defaults(func=ablation.main)
    p = sub.add_parser(
        "robot",
        help="filtered ILC iterations on a Franka via franky (--sim: franky-sim on 127.0.0.1)",
    )
    robot.add_arguments(p)
    p.set_defaults(func=robot.main)
    p = sub.add_parser(
        "report",
        help="rewrite README.md's results section from docs/benchmarks (--check: only compare)",
    )
    report.add_arguments(p)
    p.set_defaults(func=report.main)
    p = sub.add_parser(
        "list", help="the scenarios, the named agents and filters, and whether each can run"
    )
    p.set_defaults(func=_list)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``panda-ilc`` console script; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    args.argv = argv
    try:
        status: int = args.func(args)
    except (SweepError, ReportError) as exc:
        print(f"panda-ilc: {exc}", file=sys.stderr)
        return 2
    except (LookupError, ImportError) as exc:
        # agents.errors is imported here, not at the top: it imports every agent.
        from agents.errors import ComponentUnavailableError, UnknownComponentError

        if not isinstance(exc, UnknownComponentError | ComponentUnavailableError):
            raise
        print(f"panda-ilc: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        # Every finished cell is already on disk: say so instead of printing a traceback.
        print(
            "\ninterrupted: finished cells are kept; rerun the same command to resume",
            file=sys.stderr,
        )
        return 130
    return status


if __name__ == "__main__":
    sys.exit(main())
